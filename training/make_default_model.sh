#!/usr/bin/env bash
# Trains (or resumes) the default stereo model on Hamlyn rectified01 frames 0-499, exports it,
# and evaluates fp32 / fp16 / int8 on the unseen frames 500-599 with `edam eval depth`.
#
#   training/make_default_model.sh [RUN_DIR]
#
# Environment: STEPS (default 1500), MAX_MINUTES (stop early, resumable), THREADS (2),
# HAMLYN (the data folder). Rerunning continues the run in RUN_DIR.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
run=${1:-$root/runs/stereo-192x256}
data=${HAMLYN:-$root/../shared/data/hamlyn/rectified01}
py="$root/.venv/bin/python"
"$root/tools/setup.sh"
cd "$root/training"
max=()
[ -n "${MAX_MINUTES:-}" ] && max=(--max-minutes "$MAX_MINUTES")
"$py" -m edam_training.train --data "$data" --out "$run" --loss stereo --height 192 --width 256 \
  --batch 8 --steps "${STEPS:-1500}" --lr 2e-4 --lr-drop-at 0.8 --val-every 100 --save-every 50 \
  --threads "${THREADS:-2}" "${max[@]}"
best="$run/best"
[ -f "$best/encoder.pth" ] || best="$run/latest"
# The metric scale of this sequence: its own baseline, 5.382236 mm / 0.1 units.
mpu=0.05382236
out="$run/export"
mkdir -p "$out"
"$py" -m edam_training.export --checkpoint "$best" --out "$out/endo_depth_fp32.onnx" \
  --fp16 "$out/endo_depth_fp16.onnx" --int8 "$out/endo_depth_int8.onnx" \
  --calibration-dir "$data/image01" --calibration-count 64 --calibration-range 0:500 --metres-per-unit "$mpu" --loss stereo
cd "$root"
cargo build --release --quiet
for v in fp32 fp16 int8; do
  pred="$out/pred_$v"
  target/release/edam depth --model "$out/endo_depth_$v.onnx" --dataset "$data" --out "$pred" \
    --first 500 --last 599 >/dev/null
  for s in median none; do
    echo "== $v, scaling $s"
    target/release/edam eval depth --pred "$pred" --gt "$data" --first 500 --last 599 --scaling "$s" \
      --csv "$out/eval_${v}_$s.csv"
  done
done
echo "== constant baseline, scaling median"
target/release/edam eval depth --baseline constant --gt "$data" --first 500 --last 599 --scaling median
