#!/usr/bin/env bash
# Benchmark of encrypted inference of the navigation model at 128-bit secure parameters.
#
#   bench/navigation/run.sh [--model MODEL.onnx] [--frames N] [--schedule parallel|sequential]
#                           [--input FRAMES.npy] [--calibration CAL.npy] [--preset NAME] [--out FILE.json]
#                           [--precision BITS]
#
# Defaults: models/full/navigation.onnx, 1 frame (the first of the model's test.npy), parallel
# schedule, preset BOOT_N16_L14 (the compiler's default), the compiler's per-activation error budget
# (--precision BITS gives every approximation BITS instead, the older rule; docs/compiler.md), output
# bench/navigation/result-<model variant>-<frames>f.json.
# --preset TEST_INSECURE_BOOT_N11 (with --allow-insecure passed on) only checks the script quickly.
# 1. `fhec compile MODEL --bootstrap-preset BOOT_N16_L14` (N = 2^16, 128-bit secure, bootstrapping;
#    calibration.npy next to the model), timed;
# 2. `fhec infer PLAN --input test.npy --frames N --json` under /usr/bin/time (wall and peak RSS of the
#    whole process: key generation, encryption, the server run, decryption, the f64 reference);
# 3. writes one JSON: model, preset, frames, seconds (wall of step 2), compile_seconds,
#    keygen_seconds, run_seconds_per_frame, peak_rss_bytes, max_abs_error, r2 (null for one frame),
#    blocks [{name, mae, seconds}], params, keys, and the issue-7 targets with pass/fail.
# Needs jq. Check `free -g` first: N = 2^16 with bootstrapping keys takes several GiB.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
MODEL="$ROOT/models/full/navigation.onnx"
FRAMES=1
SCHEDULE=parallel
OUT=""
INPUT=""
CALIBRATION=()
PRESET=BOOT_N16_L14
PRECISION=()
INSECURE=()
while [ $# -gt 0 ]; do
  case "$1" in
    --model) MODEL="$(cd "$(dirname "$2")" && pwd)/$(basename "$2")"; shift 2 ;;
    --frames) FRAMES="$2"; shift 2 ;;
    --schedule) SCHEDULE="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --input) INPUT="$2"; shift 2 ;;
    --calibration) CALIBRATION=(--calibration "$2"); shift 2 ;;
    --preset) PRESET="$2"; shift 2 ;;
    --precision) PRECISION=(--precision "$2"); shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
case "$PRESET" in TEST_INSECURE_*) INSECURE=(--allow-insecure) ;; esac
INPUT="${INPUT:-$(dirname "$MODEL")/test.npy}"
VARIANT="$(basename "$(dirname "$MODEL")")"
OUT="${OUT:-$ROOT/bench/navigation/result-$VARIANT-${FRAMES}f.json}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
FHEC="$TARGET/release/fhec"
cargo build --release -q -j 2 -p fhec-cli --bin fhec --manifest-path "$ROOT/Cargo.toml"

PLAN="$WORK/navigation.fhecplan"
start=$(date +%s.%N)
if ! "$FHEC" compile "$MODEL" --bootstrap-preset "$PRESET" "${PRECISION[@]}" "${CALIBRATION[@]}" "${INSECURE[@]}" \
    -o "$PLAN" > "$WORK/compile.txt" 2>&1; then
  echo "compile failed:" >&2
  tail -n 5 "$WORK/compile.txt" >&2
  jq -n --arg model "$MODEL" --arg preset "$PRESET" --arg why "$(tail -n 1 "$WORK/compile.txt")" \
    '{model: $model, preset: $preset, status: "compile failed", message: $why}' > "$OUT"
  cat "$OUT"
  exit 1
fi
compile_seconds=$(echo "$(date +%s.%N) - $start" | bc)

/usr/bin/time -f '%e %M' -o "$WORK/time" \
  "$FHEC" infer "$PLAN" --input "$INPUT" --frames "$FRAMES" "${INSECURE[@]}" \
    --schedule "$SCHEDULE" --json > "$WORK/report.json" 2> "$WORK/infer.err" || {
  echo "fhec infer failed:" >&2; tail -n 5 "$WORK/infer.err" >&2; exit 1; }
read -r wall rss_kb < "$WORK/time"
cp "$WORK/report.json" "${OUT%.json}.infer.json"

jq --arg model "$MODEL" --arg preset "$PRESET" --argjson frames "$FRAMES" --arg schedule "$SCHEDULE" \
   --argjson wall "$wall" --argjson rss "$((rss_kb * 1024))" --argjson compile "$compile_seconds" '
  {
    model: $model, preset: $preset, frames: $frames, schedule: $schedule, status: "ok",
    seconds: $wall, compile_seconds: $compile, infer_seconds: .seconds,
    keygen_seconds, run_seconds_per_frame, peak_rss_bytes: $rss,
    max_abs_error, r2,
    blocks: [.blocks[] | {name, mae, seconds}],
    params, keys, run,
    targets: {
      "seconds <= 60": ($wall <= 60), "peak_rss <= 8 GiB": ($rss <= 8 * 1073741824),
      "max_abs_error <= 2e-3": (.max_abs_error <= 2e-3),
      "block mae <= 1e-3": ([.blocks[].mae] | all(. <= 1e-3)),
      "r2 >= 0.9999": (if .r2 == null then null else .r2 >= 0.9999 end)
    }
  }' "$WORK/report.json" > "$OUT"
cat "$OUT"
