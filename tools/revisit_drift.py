#!/usr/bin/env python3
"""Drift across revisits of a bounced replay (`edam bench pipeline --bounce`).

A bounced replay plays frames 0..N-1, then N-2..1, and so on, so every pass shows the same
images again and a drift-free tracker puts frame f at the same pose on every pass. This reads
the tracker's TUM trajectory (stamps on the play clock: frame k of the replay at k / fps s)
and reports, for every frame index seen on more than one pass, how far its later estimates
lie from its first-pass one (translation, mm): the median over frames at each pass and
overall, and the worst frame. Pure standard library.

    tools/revisit_drift.py TRAJECTORY --frames N [--fps 30] [--json]
"""
import argparse
import json
import math
import statistics
import sys


def bounce_index(k, n):
    """Frame index shown at replay step k when n frames bounce (0..n-1, n-2..1, ...)."""
    if n < 2:
        return 0
    period = 2 * (n - 1)
    r = k % period
    return r if r < n else period - r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trajectory")
    ap.add_argument("--frames", type=int, required=True, help="frames in the bounced sequence")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    first = {}
    per_pass = {}
    worst = (0.0, None, None)
    try:
        lines = open(a.trajectory).read().splitlines()
    except OSError as e:
        sys.exit(f"revisit_drift: {a.trajectory}: {e}")
    for ln, line in enumerate(lines, 1):
        if not line.strip() or line.startswith("#"):
            continue
        f = line.split()
        if len(f) != 8:
            sys.exit(f"revisit_drift: {a.trajectory}:{ln}: expected 8 TUM fields, got {len(f)}")
        t, x, y, z = (float(v) for v in f[:4])
        k = round(t * a.fps)
        frame = bounce_index(k, a.frames)
        p = k // (a.frames - 1)  # half-passes: 0 forward, 1 back, ...
        pos = (x * 1e3, y * 1e3, z * 1e3)
        if frame not in first:
            first[frame] = (p, pos)
            continue
        p0, pos0 = first[frame]
        if p == p0:
            continue
        d = math.dist(pos, pos0)
        per_pass.setdefault(p, []).append(d)
        if d > worst[0]:
            worst = (d, frame, p)
    if not per_pass:
        sys.exit("revisit_drift: no frame was seen on two passes (too short a run?)")
    passes = {p: statistics.median(v) for p, v in sorted(per_pass.items())}
    allv = [d for v in per_pass.values() for d in v]
    out = {
        "passes": len(passes) + 1,
        "median_mm_by_pass": {str(p): round(m, 2) for p, m in passes.items()},
        "median_mm": round(statistics.median(allv), 2),
        "last_pass_median_mm": round(list(passes.values())[-1], 2),
        "worst_mm": round(worst[0], 2),
        "worst_frame": worst[1],
        "worst_pass": worst[2],
    }
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")


if __name__ == "__main__":
    main()
