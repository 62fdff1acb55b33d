#!/usr/bin/env python3
"""Stereo peer: edam's semi-global matcher (`edam depth --stereo`) against OpenCV StereoSGBM on
the same rectified pairs, scored the same way against ground-truth depth.

Both run on one thread in the same invocation (RAYON_NUM_THREADS=1 for edam,
cv2.setNumThreads(1)); times are the matching only (decoding excluded), wall and CPU, ms per
frame. edam's depth is read as float32 metres (`--format npy`, what the depth node publishes as
32FC1; `--edam-output png` reads the uint16 mm PNGs instead, rounded to whole millimetres, as
OpenCV's is not). Scoring: abs_rel per image over pixels with ground truth in (min_mm, max_mm) mm, outside
the left view's black border and with a prediction, no scaling, averaged over images; coverage
= predicted / scorable ground-truth pixels.

Layouts: Hamlyn rectified (image01/, image02/, depth01/ uint16 mm, intrinsics.txt) and the TUM
layout `edam synth --stereo-baseline-mm` writes (rgb/, right/, depth/ with depth_scale.txt,
intrinsics.txt, scene.json with the baseline).

Needs: numpy, opencv-python-headless.
Usage: stereo.py --edam target/release/edam --data DIR [--baseline-mm 5.382236]
                 [--first 0 --last 599 --step 10] [--json out.json]
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def layout(root):
    """(left paths, right paths, gt paths, gt units per mm, fx, baseline_mm or None)."""
    k = np.loadtxt(root / "intrinsics.txt").reshape(-1)
    fx = float(k[0])
    if (root / "image01").is_dir():
        lefts = sorted((root / "image01").glob("*.jpg")) + sorted((root / "image01").glob("*.png"))
        rights = [root / "image02" / p.name for p in lefts]
        gts = [root / "depth01" / (p.stem + ".png") for p in lefts]
        return lefts, rights, gts, 1.0, fx, None
    lefts = sorted((root / "rgb").glob("*.png"))
    rights = [root / "right" / p.name for p in lefts]
    gts = [root / "depth" / p.name for p in lefts]
    scale = float((root / "depth_scale.txt").read_text().split()[0]) if (root / "depth_scale.txt").is_file() else 5000.0
    baseline = None
    if (root / "scene.json").is_file():
        b = json.loads((root / "scene.json").read_text()).get("config", {}).get("stereo_baseline_m")
        baseline = b * 1e3 if b else None
    return lefts, rights, gts, scale / 1000.0, fx, baseline


def black_border(rgb, max_level=12, dilate_px=3):
    """Dark pixels 4-connected to the image edge, grown by dilate_px (as image::black_border_mask)."""
    dark = (rgb.max(axis=2) <= max_level).astype(np.uint8)
    n, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    edge = edge[edge != 0]
    mask = np.isin(labels, edge)
    if dilate_px > 0:
        k = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)
        mask = cv2.dilate(mask.astype(np.uint8), k) > 0
    return mask


def score(pred_mm, gt_mm, border, min_mm, max_mm):
    ok = (gt_mm > min_mm) & (gt_mm < max_mm) & ~border
    have = ok & np.isfinite(pred_mm) & (pred_mm > 0)
    if have.sum() == 0:
        return None, 0.0
    absrel = float(np.mean(np.abs(pred_mm[have] - gt_mm[have]) / gt_mm[have]))
    return absrel, float(have.sum()) / max(int(ok.sum()), 1)


def summary(rows):
    vals = [r for r in rows if r[0] is not None]
    return {
        "abs_rel": float(np.mean([v[0] for v in vals])) if vals else float("nan"),
        "coverage": float(np.mean([r[1] for r in rows])),
        "frames": len(rows),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--edam", required=True)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--baseline-mm", type=float)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--last", type=int)
    ap.add_argument("--step", type=int, default=10)
    ap.add_argument("--num-disparities", type=int, default=64)
    ap.add_argument("--min-mm", type=float, default=1.0)
    ap.add_argument("--max-mm", type=float, default=300.0)
    ap.add_argument("--edam-config", action="append", default=[],
                    help="NAME=JSON_FILE: an extra edam matcher config to run (repeatable)")
    ap.add_argument("--edam-output", choices=["npy", "png"], default="npy",
                    help="what edam's depth is read from: npy (float32 metres, the values the depth "
                         "node publishes as 32FC1) or png (uint16 mm, rounded to whole mm)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    cv2.setNumThreads(1)
    lefts, rights, gts, units_per_mm, fx, rec_baseline = layout(args.data)
    baseline_mm = args.baseline_mm or rec_baseline
    if baseline_mm is None:
        sys.exit("no --baseline-mm and the dataset records none")
    last = len(lefts) - 1 if args.last is None else args.last
    idx = list(range(args.first, last + 1, args.step))
    frames = []
    for i in idx:
        left = cv2.imread(str(lefts[i]), cv2.IMREAD_COLOR)
        right = cv2.imread(str(rights[i]), cv2.IMREAD_COLOR)
        gt = cv2.imread(str(gts[i]), cv2.IMREAD_UNCHANGED).astype(np.float64) / units_per_mm
        frames.append((lefts[i].stem, left, right, gt, black_border(left[:, :, ::-1])))

    results = {}
    # OpenCV: the full 8-path mode (MODE_HH, what edam's default does) and its default 5-path.
    bs = 5
    for name, mode in [("opencv_sgbm_hh", cv2.STEREO_SGBM_MODE_HH), ("opencv_sgbm", cv2.STEREO_SGBM_MODE_SGBM)]:
        sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=args.num_disparities, blockSize=bs,
            P1=8 * 3 * bs * bs, P2=32 * 3 * bs * bs, disp12MaxDiff=1, uniquenessRatio=10,
            speckleWindowSize=100, speckleRange=2, mode=mode)
        rows, wall, cpu = [], 0.0, 0.0
        for stem, left, right, gt, border in frames:
            t0, c0 = time.perf_counter(), time.process_time()
            disp = sgbm.compute(left, right).astype(np.float32) / 16.0
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            with np.errstate(divide="ignore"):
                depth_mm = np.where(disp > 0, fx * baseline_mm / disp, np.nan)
            depth_mm[border] = np.nan
            rows.append(score(depth_mm, gt, border, args.min_mm, args.max_mm))
        results[name] = summary(rows) | {"ms_wall": 1e3 * wall / len(frames), "ms_cpu": 1e3 * cpu / len(frames)}

    configs = [("edam", None)] + [tuple(c.split("=", 1)) for c in args.edam_config]
    for name, cfg in configs:
        with tempfile.TemporaryDirectory() as out:
            cmd = [args.edam, "depth", "--stereo", "--dataset", str(args.data), "--out", out,
                   "--baseline-mm", str(baseline_mm), "--first", str(idx[0]), "--last", str(idx[-1]),
                   "--step", str(args.step), "--format", "npy" if args.edam_output == "npy" else "png-mm"]
            if cfg:
                cmd += ["--stereo-config", cfg]
            env = dict(os.environ, RAYON_NUM_THREADS="1")
            r0 = os.times()
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            r1 = os.times()
            m = re.search(r"\(([0-9.]+) ms per frame matching", proc.stdout)
            rows = []
            for stem, left, right, gt, border in frames:
                if args.edam_output == "npy":
                    pred = np.load(Path(out) / f"{stem}.npy").astype(np.float64) * 1e3
                else:
                    pred = cv2.imread(str(Path(out) / f"{stem}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
                    pred[pred == 0] = np.nan
                rows.append(score(pred, gt, border, args.min_mm, args.max_mm))
            # CPU of the whole run (decoding and PNG writing included), an upper bound.
            cpu = (r1.children_user + r1.children_system - r0.children_user - r0.children_system)
            results[name] = summary(rows) | {
                "ms_wall": float(m.group(1)) if m else float("nan"),
                "ms_cpu_whole_run": 1e3 * cpu / len(frames),
            }

    ref = results["opencv_sgbm_hh"]["ms_wall"]
    print(f"{args.data} frames {idx[0]}-{idx[-1]} step {args.step}, fx {fx:.3f}, baseline {baseline_mm} mm")
    print(f"{'method':18} {'abs_rel':>8} {'coverage':>9} {'ms/frame':>9} {'x HH':>6}")
    for name, r in results.items():
        print(f"{name:18} {r['abs_rel']:8.4f} {100 * r['coverage']:8.1f}% {r['ms_wall']:9.1f} {r['ms_wall'] / ref:6.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
