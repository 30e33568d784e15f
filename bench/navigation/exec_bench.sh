#!/usr/bin/env bash
# Sequential vs parallel execution of the same multi-ciphertext plan, medians of alternating runs
# (see exec_bench/src/main.rs). Arguments go to the binary, e.g.
#   bench/navigation/exec_bench.sh --preset N16_L30 --chains 4 --depth 6 --reps 5 > exec.json
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
cargo build --release -q -j 2 --manifest-path "$HERE/exec_bench/Cargo.toml"
TARGET="${CARGO_TARGET_DIR:-$HERE/exec_bench/target}"
exec "$TARGET/release/exec-bench" "$@"
