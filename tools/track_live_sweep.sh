#!/usr/bin/env bash
# Sweeps `edam track-live` over simulated load and prints, per run, the lost count and the
# GT-free consistency medians (k = 12, 24, 60, 120 frames apart, in mm), one line per run.
#
#   tools/track_live_sweep.sh DATASET DEPTH_DIR OUT LAST "FIRSTS" "CONFIG=ARGS" ...
#
#   DATASET    a Hamlyn rectified folder        DEPTH_DIR  `edam depth` output for it
#   OUT        folder for trajectories          LAST       last frame of the block
#   FIRSTS     start frames (several starts of one block: the live timing is chaotic, one
#              start frame is one sample)
#   CONFIG=ARGS  a name and the track-live arguments that make it, e.g.
#              "off=--carry-keyframe-depth false" "on=--carry-keyframe-depth true"
#   TRACK_EVERY (default "1 3") and LATENCIES (default "3 8 15 25 30 45 60 90") set the grid.
#
# ARCHITECTURE.md ("Depth starved") shows the commands it ran and what they gave.
set -euo pipefail
[ $# -ge 6 ] || { sed -n 2,16p "$0"; exit 2; }
dataset=$1; depth=$2; out=$3; last=$4; firsts=$5; shift 5
edam=${EDAM:-target/release/edam}
mkdir -p "$out"
for config in "$@"; do
  name=${config%%=*}; args=${config#*=}
  for first in $firsts; do for n in ${TRACK_EVERY:-1 3}; do for l in ${LATENCIES:-3 8 15 25 30 45 60 90}; do
    base="$out/$name-f$first-n$n-l$l"
    # shellcheck disable=SC2086
    "$edam" track-live --dataset "$dataset" --depth "$depth" --depth-scale 1000 \
      --first "$first" --last "$last" --track-every "$n" --depth-latency-frames "$l" \
      --out "$base.txt" --json $args > "$base.json" 2>/dev/null
    "$edam" eval consistency --dataset "$dataset" --trajectory "$base.txt" --k 12,24,60,120 \
      --every 12 --first "$first" --last "$last" --json 2>/dev/null > "$base.consistency.json"
    python3 - "$name" "$first" "$n" "$l" "$base.json" "$base.consistency.json" <<'PY'
import json, sys
name, first, n, l, summary, consistency = sys.argv[1:]
s = json.load(open(summary))
gaps = json.load(open(consistency))["rows"][1]["gaps"]
med = " ".join("-" if g["median_m"] is None else "%.2f" % (1000 * g["median_m"]) for g in gaps)
print(f"{name} first={first} every={n} late={l} lost={s['lost']} carried={s['carried']} "
      f"keyframes={s['keyframes']} k12/24/60/120_mm= {med}")
PY
  done; done; done
done
