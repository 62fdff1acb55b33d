#!/usr/bin/env bash
# Depth network timing table of issue 5: Monodepth2 ResNet18 (random weights: speed does not
# depend on the weights) at 256x320 (Hamlyn half resolution 240x320 padded to a multiple of 32)
# and 192x256, fp32 / fp16 / static int8 QDQ (as quantize_static writes it, "plain", and folded by
# edam_training.qdq_fold, the form edam ships), 1 and 2 threads, plus the shipped model. All
# configurations run in interleaved rounds; the ratio column is relative to the first row.
#   bench/depth.sh [OUT_DIR]      (needs tools/setup.sh to have run)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-$root/out/bench-depth}
mkdir -p "$out"
calib="$root/../shared/data/hamlyn/rectified01/image01"
calib_args=()
[ -d "$calib" ] && calib_args=(--calibration-dir "$calib" --calibration-count 32)
for size in 256x320 192x256; do
  h=${size%x*}; w=${size#*x}
  if [ ! -f "$out/r18_${size}_int8.onnx" ]; then
    (cd "$root/training" && "$root/.venv/bin/python" -m edam_training.export --random --height "$h" --width "$w" \
      --out "$out/r18_${size}_fp32.onnx" --fp16 "$out/r18_${size}_fp16.onnx" \
      --int8 "$out/r18_${size}_int8_plain.onnx" --no-fold "${calib_args[@]}" >/dev/null 2>&1 &&
      "$root/.venv/bin/python" -m edam_training.qdq_fold "$out/r18_${size}_int8_plain.onnx" "$out/r18_${size}_int8.onnx")
  fi
done
models=()
for size in 256x320 192x256; do
  for p in fp32 fp16 int8_plain int8; do models+=(--model "$out/r18_${size}_$p.onnx"); done
done
[ -f "$root/models/endo_depth.onnx" ] && models+=(--model "$root/models/endo_depth.onnx")
cargo build --release --quiet
frame="$root/../shared/data/hamlyn/rectified01/image01/0000000000.jpg"
frame_args=()
[ -f "$frame" ] && frame_args=(--frame "$frame")
"$root/target/release/edam" bench depth "${models[@]}" --threads 1,2 --iterations "${ITERATIONS:-20}" "${frame_args[@]}"
