#!/usr/bin/env bash
# A/B of two edam builds on the live pipeline: `edam bench pipeline` with each binary in turn,
# PAIRS times (the order alternates between pairs, so a drift of the machine's load does not
# favour either side), one JSON report per run in OUT, and a summary of both sides' medians.
#
#   tools/bench_ab.sh BEFORE_BIN AFTER_BIN [PAIRS] [OUT] -- [edam bench pipeline options]
#   e.g. tools/bench_ab.sh /tmp/edam-old target/release/edam 6 out/ab -- \
#        --dataset ../shared/data/hamlyn/rectified01 --depth network --bounce --duration-s 20
#
# Needs /usr/bin/time (Debian package `time`). Each run isolates itself in a loopback-only
# network namespace (bench pipeline does).
set -euo pipefail
before=${1:?BEFORE_BIN}
after=${2:?AFTER_BIN}
pairs=${3:-6}
out=${4:-out/bench_ab}
shift $(( $# < 4 ? $# : 4 ))
[ "${1:-}" = "--" ] && shift
mkdir -p "$out"
for i in $(seq 1 "$pairs"); do
  if (( i % 2 )); then order="before after"; else order="after before"; fi
  for side in $order; do
    bin=$before; [ "$side" = after ] && bin=$after
    # CPU seconds of the whole run (bench, replay and the nodes it waits for): a build that
    # burns more CPU for the same work shows here even when the pose figures are noisy.
    /usr/bin/time -f '%U %S' -o "$out/${side}_$i.cpu" \
      "$bin" bench pipeline --json --out "$out/run_${side}_$i" "$@" > "$out/${side}_$i.json" 2> "$out/${side}_$i.log"
    echo "pair $i: $side done"
  done
done
python3 - "$out" "$pairs" <<'PY'
import json, statistics as st, sys
out, pairs = sys.argv[1], int(sys.argv[2])
keys = ["pose_ratio", "image_to_pose_ms_p50", "image_to_pose_ms_p99"]
def track(r, k):
    return float(r["status"]["edam/tracker"].get(k, "nan"))
rows = {}
for side in ["before", "after"]:
    rs = [json.load(open(f"{out}/{side}_{i}.json")) for i in range(1, pairs + 1)]
    vals = {k: [r[k] for r in rs] for k in keys}
    vals["track_ms_p50"] = [track(r, "track_ms_p50") for r in rs]
    vals["lost"] = [track(r, "lost") for r in rs]
    cpu = [open(f"{out}/{side}_{i}.cpu").read().split()[-2:] for i in range(1, pairs + 1)]
    vals["cpu_s"] = [float(u) + float(s) for u, s in cpu]
    rows[side] = vals
print("| | " + " | ".join(rows["before"]) + " |")
print("|---" * (len(rows["before"]) + 1) + "|")
for side, vals in rows.items():
    cells = [f"{st.median(v):.3g} ({min(v):.3g}-{max(v):.3g})" for v in vals.values()]
    print(f"| {side} (median, range) | " + " | ".join(cells) + " |")
worse = sum(a < b for a, b in zip(rows["after"]["pose_ratio"], rows["before"]["pose_ratio"]))
print(f"pairs with fewer poses after: {worse} of {pairs}")
PY
