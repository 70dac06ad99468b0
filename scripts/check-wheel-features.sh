#!/usr/bin/env bash
# Fails when the Python wheel's build would resolve other features of a shared crate than the workspace's tests do.
#
# maturin builds vsn-python alone, and cargo resolves features over that package's graph only; every crate whose
# features differ there (and everything above it: burn's stack, mostly) is compiled a second time, which cost CI
# about 8 minutes (BENCHMARKS.md, "The Python wheel's build"). python/Cargo.toml and artifacts/Cargo.toml name
# the missing features so both builds agree; this check says which crate drifted when a dependency change breaks
# that.
set -euo pipefail
cd "$(dirname "$0")/.."
features() { cargo tree --locked --prefix none -f '{p} [{f}]' "$@" | sed 's/ (\*)$//' | sort -u; }
workspace="$(features --workspace -e normal,build,dev)"
wheel="$(features -p vsn-python -e normal,build)"
drift="$(comm -23 <(echo "$wheel") <(echo "$workspace"))"
if [ -n "$drift" ]; then
    echo "error: the wheel's build (vsn-python alone) resolves these crates with other features than the workspace:" >&2
    echo "$drift" | sed 's/^/  /' >&2
    echo "the workspace has:" >&2
    for crate in $(echo "$drift" | awk '{print $1}' | sort -u); do grep "^$crate " <<<"$workspace" | sed 's/^/  /' >&2; done
    echo "name the missing features in python/Cargo.toml (target crates) or artifacts/Cargo.toml's build-dependencies" >&2
    exit 1
fi
echo "wheel features: aligned with the workspace's"
