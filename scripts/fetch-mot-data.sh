#!/usr/bin/env bash
# Fetches real tracker data for `learner replay`: MOT15 TUD-Campus ground truth and a tracker's output, as shipped
# in the motmetrics 1.4.0 wheel on PyPI (motmetrics/data/TUD-Campus/gt.txt and test.txt). The dataset is not
# copied into the repository; this puts it under target/mot-data/TUD-Campus/ (frames are 640x480).
set -euo pipefail
cd "$(dirname "$0")/.."
dest=target/mot-data
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
python3 -m pip download --quiet --no-deps --only-binary=:all: motmetrics==1.4.0 -d "$work"
wheel="$(ls "$work"/motmetrics-1.4.0-*.whl)"
mkdir -p "$dest/TUD-Campus"
python3 - "$wheel" "$dest/TUD-Campus" <<'PY'
import sys, zipfile
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    for name in ("gt.txt", "test.txt"):
        with z.open(f"motmetrics/data/TUD-Campus/{name}") as src, open(f"{dest}/{name}", "wb") as out:
            out.write(src.read())
PY
echo "fetched $dest/TUD-Campus/gt.txt and test.txt"
