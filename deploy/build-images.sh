#!/usr/bin/env bash
# Builds the `vsn-learner` and `vsn-actor` images FROM scratch, from statically linked binaries built on this host.
#
# No image registry is needed (none is reachable on the project's machines): the images hold nothing but one
# binary each. The binaries are built with the gnu target and `+crt-static`, into target/x86_64-unknown-linux-gnu,
# beside the normal dynamic build. With a registry elsewhere, tag and push the two images as usual, e.g.
#   docker tag vsn-learner:latest registry.example.com/vsn-learner:0.1 && docker push registry.example.com/vsn-learner:0.1
set -euo pipefail
cd "$(dirname "$0")/.."
target=x86_64-unknown-linux-gnu
RUSTFLAGS="-C target-feature=+crt-static" cargo build --release --locked --target "$target" --bin learner --bin actor
stage=target/docker-context
rm -rf "$stage" && mkdir -p "$stage"
cp "target/$target/release/learner" "target/$target/release/actor" "$stage/"
# The images need no debug line tables (the host build keeps them for profiling).
if command -v strip >/dev/null 2>&1; then strip "$stage/learner" "$stage/actor"; fi
docker build --quiet -f deploy/learner.Dockerfile -t vsn-learner:latest "$stage"
docker build --quiet -f deploy/actor.Dockerfile -t vsn-actor:latest "$stage"
echo "built images vsn-learner:latest and vsn-actor:latest"
