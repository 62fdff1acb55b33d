#!/usr/bin/env bash
# Trains (or resumes) the default stereo model on Hamlyn rectified01 and exports it, in two
# stages, so that every choice is made on frames the model never trained near:
#   1. split A: train on frames 0-349, validate on 400-599 (a 50-frame gap) every 50 steps for
#      350 steps; the checkpoint with the best median-scaled abs_rel there is kept (step 250 in
#      the shipped run). Its validation figures are the honest ones in models/README.md.
#   2. the shipped model: that checkpoint trained on, with the same recipe, on all 600 frames
#      up to step 400 (no validation is left, so the last checkpoint ships).
# The reverse split (train 250-599, validate 0-199) is `SPLIT=B`: it checks that the recipe's
# figures are not a property of one block; it ships nothing.
#
#   training/make_default_model.sh [RUN_DIR]
#
# Environment: THREADS (2), HAMLYN (the data folder), SPLIT (A, default, or B), EMA (0: off,
# the shipped model's recipe; 0.99: the moving average of models/README.md, not shipped). Rerunning
# continues the runs in RUN_DIR (resumable per stage).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
run=${1:-$root/runs/stereo-192x256}
data=${HAMLYN:-$root/../shared/data/hamlyn/rectified01}
py="$root/.venv/bin/python"
"$root/tools/setup.sh"
cd "$root/training"
common=(--data "$data" --loss stereo --height 192 --width 256 --batch 8 --lr 2e-4 --lr-drop-at 1.0
  --val-every 50 --save-every 50 --threads "${THREADS:-2}" --ema "${EMA:-0}")
if [ "${SPLIT:-A}" = B ]; then
  "$py" -m edam_training.train "${common[@]}" --out "$run/B" --steps 250 --train-frames 250:600 --val-frames 0:200
  exit 0
fi
"$py" -m edam_training.train "${common[@]}" --out "$run/A" --steps 350 --train-frames 0:350 --val-frames 400:600
if [ ! -f "$run/all/latest/edam.json" ]; then
  mkdir -p "$run/all"
  cp -a "$run/A/best" "$run/all/latest"
fi
# Validation frames 500-599 are training frames in this stage: its printed figures only show
# that training goes on, they choose nothing.
"$py" -m edam_training.train "${common[@]}" --out "$run/all" --steps 400 --train-frames 0:600 --val-frames 500:600
best="$run/all/latest"
# The metric scale of this sequence: its own baseline, 5.382236 mm / 0.1 units.
mpu=0.05382236
out="$run/export"
mkdir -p "$out"
"$py" -m edam_training.export --checkpoint "$best" --out "$out/endo_depth_fp32.onnx" \
  --fp16 "$out/endo_depth_fp16.onnx" --int8 "$out/endo_depth_int8.onnx" \
  --calibration-dir "$data/image01" --calibration-count 64 --calibration-range 0:600 --metres-per-unit "$mpu" --loss stereo
# The honest table: the split-A checkpoint on its validation block 400-599, fp32 and int8.
"$py" -m edam_training.export --checkpoint "$run/A/best" --out "$out/splitA_fp32.onnx" \
  --int8 "$out/splitA_int8.onnx" --calibration-dir "$data/image01" --calibration-count 64 \
  --calibration-range 0:350 --metres-per-unit "$mpu" --loss stereo
cd "$root"
cargo build --release --quiet
for v in fp32 int8; do
  pred="$out/pred_splitA_$v"
  target/release/edam depth --model "$out/splitA_$v.onnx" --dataset "$data" --out "$pred" \
    --first 400 --last 599 >/dev/null
  for s in median none; do
    echo "== split A ($v), validation frames 400-599, scaling $s"
    target/release/edam eval depth --pred "$pred" --gt "$data" --first 400 --last 599 --scaling "$s"
  done
done
for s in median none; do
  echo "== constant baseline, frames 400-599, scaling $s"
  target/release/edam eval depth --baseline constant --gt "$data" --first 400 --last 599 --scaling "$s"
done
echo "== the shipped model (trained on every frame: these frames are not unseen)"
pred="$out/pred_int8"
target/release/edam depth --model "$out/endo_depth_int8.onnx" --dataset "$data" --out "$pred" \
  --first 400 --last 599 >/dev/null
target/release/edam eval depth --pred "$pred" --gt "$data" --first 400 --last 599 --scaling median
