#!/usr/bin/env python3
"""A bounced copy of a Hamlyn-layout folder, made of symbolic links (no image is copied).

Frames FIRST..LAST are played forward, back, forward, ... (as `edam bench pipeline --bounce`
replays them) for PASSES half-passes, numbered 0, 1, 2, ... in OUT: OUT/image01, OUT/depth01
(and OUT/image02 when the source has it) link to the source's files, and intrinsics.txt is
linked too. With --depth DIR (a folder of depth PNGs named like the frames, `edam depth`
output) OUT-depth gets the same bounced links, for `edam track-live --depth OUT-depth` or
`edam track --depth`. Then `tools/revisit_drift.py TRAJECTORY --frames (LAST-FIRST+1)` scores
a trajectory of OUT. Pure standard library.

    tools/bounce_folder.py SRC OUT --first 0 --last 249 --passes 6 [--depth DIR]
"""
import argparse
import os
import sys

# The replay order is the one revisit_drift.py scores (the same directory).
from revisit_drift import bounce_index


def frame_files(folder):
    """Frame number -> file name, for the numbered images of a folder."""
    out = {}
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if stem.isdigit() and ext.lower() in (".png", ".jpg", ".jpeg"):
            out[int(stem)] = name
    return out


def link_bounced(src, dst, first, n, steps):
    files = frame_files(src)
    missing = [first + i for i in range(n) if first + i not in files]
    if missing:
        sys.exit(f"bounce_folder: {src}: frames {missing[:5]}... missing (expected {first}..{first + n - 1})")
    os.makedirs(dst, exist_ok=False)
    for k in range(steps):
        name = files[first + bounce_index(k, n)]
        ext = os.path.splitext(name)[1]
        os.symlink(os.path.abspath(os.path.join(src, name)), os.path.join(dst, f"{k:010d}{ext}"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", help="Hamlyn-layout folder (image01/, depth01/, intrinsics.txt)")
    ap.add_argument("out", help="new folder (must not exist)")
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--last", type=int, required=True, help="last frame, inclusive")
    ap.add_argument("--passes", type=int, default=6, help="half-passes (forward or back)")
    ap.add_argument("--depth", help="folder of depth PNGs named like the frames")
    a = ap.parse_args()
    n = a.last - a.first + 1
    if n < 2 or a.passes < 1:
        sys.exit("bounce_folder: need --last > --first and --passes >= 1")
    if os.path.exists(a.out):
        sys.exit(f"bounce_folder: {a.out} exists; give a new folder")
    steps = n + (a.passes - 1) * (n - 1)
    os.makedirs(a.out)
    for sub in ("image01", "image02", "depth01"):
        src = os.path.join(a.src, sub)
        if os.path.isdir(src):
            link_bounced(src, os.path.join(a.out, sub), a.first, n, steps)
        elif sub != "image02":
            sys.exit(f"bounce_folder: {src}: not a folder (expected the Hamlyn layout)")
    intrinsics = os.path.join(a.src, "intrinsics.txt")
    if not os.path.isfile(intrinsics):
        sys.exit(f"bounce_folder: {intrinsics}: missing")
    os.symlink(os.path.abspath(intrinsics), os.path.join(a.out, "intrinsics.txt"))
    if a.depth:
        link_bounced(a.depth, a.out.rstrip("/") + "-depth", a.first, n, steps)
    print(f"{a.out}: {steps} frames ({a.first}..{a.last} bounced, {a.passes} half-passes)")


if __name__ == "__main__":
    main()
