#!/usr/bin/env python3
"""Side by side of edam's tracker and the Open3D 0.19.0 baselines on one dataset, in one run.

    bench/peers/tracking.py DATASET [--max-frames N] [--corrupt-depth-scale 0.05 --seed S]
    bench/peers/tracking.py --make-synth OUT [--frames N]   # write a synthetic TUM sequence

Methods (all frame-to-frame and chained, except edam which tracks against keyframes):
  static                         reference: identity poses (no motion)
  edam default / edam original   the release binary (`edam track`, RAYON_NUM_THREADS=1)
  o3d color (legacy / tensor)    RGB-D odometry, photometric term (Steinbruecker et al. 2011)
  o3d hybrid (legacy / tensor)   RGB-D odometry, photometric + geometric term (Park et al. 2017)
  o3d icp p2p / p2plane          ICP point to point / point to plane on back-projected depth

Columns of the table:
  ATE (mm)      RMSE of the positions after SE(3) alignment (evo `ape`), via `edam eval traj`.
  RPE           per-frame relative error, translation (mm/frame) and rotation (deg/frame),
                evo's `rpe --delta 1` definition, via `edam eval traj`.
  until failure frames before the first failure: a frame whose position error, with the
                estimate anchored at the ground-truth first pose and no alignment, exceeds
                --failure-mm (10 mm), or that the method itself reports as failed (legacy
                odometry `success == False`, ICP fitness < 0.3, edam status `lost`).
                Without ground truth only the reported failures count.
  warp (mm)     ground-truth-free: depth of frame i warped with the estimated relative pose into
                frame i + 5, median |difference| against frame i + 5's own depth, median over i.
  ms/frame      median time of one frame's tracking with one thread (OMP_NUM_THREADS=1,
                RAYON_NUM_THREADS=1), image decoding excluded, grey conversion / point-cloud
                construction included; as CPU time of the process (all threads; robust to
                other jobs sharing the cores) and as wall time.

With --corrupt-depth-scale, every method receives the same corrupted depth (per-frame scale error
up to +-scale and smooth relative noise, the model of `edam::eval::perturb`, ported here), written
as PNGs once and passed to edam with `--depth DIR`.

Needs the peers venv (bench/peers/setup.sh) and a release build (`cargo build --release`).
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
WARP_GAP = 5


# --------------------------------------------------------------------------------------------
# Small SE(3) helpers (4x4 matrices, world_from_camera)


def quat_from_matrix(r):
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    t = np.trace(r)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def matrix_from_quat(t, q):
    x, y, z, w = q / np.linalg.norm(q)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = t
    return m


def rot_from_axis(v):
    th = np.linalg.norm(v)
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def write_tum(path, stamps, poses):
    with open(path, "w") as f:
        for t, p in zip(stamps, poses):
            q = quat_from_matrix(p[:3, :3])
            f.write(f"{t:.6f} {p[0,3]:.9f} {p[1,3]:.9f} {p[2,3]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def read_tum(path):
    stamps, poses = [], []
    for line in open(path):
        if not line.strip() or line.startswith("#"):
            continue
        v = [float(x) for x in line.split()]
        stamps.append(v[0])
        poses.append(matrix_from_quat(np.array(v[1:4]), np.array(v[4:8])))
    return stamps, poses


# --------------------------------------------------------------------------------------------
# Synthetic sequence with a co-located light (used when `edam synth` is not available)


def make_synth(out, frames=150, width=320, height=256, seed=0):
    """A wavy, textured tissue-like surface 45-75 mm away, lit by a point light at the camera
    (intensity ~ albedo cos(theta) / r^2, so brightness changes as the camera moves), with
    sensor noise of 1 grey level. TUM layout, depth in 1e-5 m units (depth_scale.txt)."""
    rng = np.random.default_rng(seed)
    out = Path(out)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    f = 0.6 * width
    cx, cy = (width - 1) / 2, (height - 1) / 2
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    units = 100000.0

    def surface(x, y):
        z = 0.062 + 0.006 * np.sin(60 * x + 0.5) * np.cos(45 * y) + 0.003 * np.sin(110 * x + 80 * y + 1.0)
        dzx = 0.006 * 60 * np.cos(60 * x + 0.5) * np.cos(45 * y) + 0.003 * 110 * np.cos(110 * x + 80 * y + 1.0)
        dzy = -0.006 * 45 * np.sin(60 * x + 0.5) * np.sin(45 * y) + 0.003 * 80 * np.cos(110 * x + 80 * y + 1.0)
        return z, dzx, dzy

    waves = []
    for octave in range(5):
        wavelength_mm = 12.0 / (1.6 ** octave)
        ang = rng.uniform(0, 2 * np.pi)
        waves.append((2 * np.pi / (wavelength_mm * 1e-3), np.cos(ang), np.sin(ang), rng.uniform(0, 2 * np.pi), 0.8 ** octave))

    def albedo(x, y):
        a = np.zeros_like(x)
        for kk, dx, dy, ph, amp in waves:
            a += amp * np.sin(kk * (dx * x + dy * y) + ph)
        vessels = np.exp(-(np.sin(120 * (x + 0.004 * np.sin(90 * y))) ** 2) / 0.02)
        return np.clip(0.62 + 0.12 * a - 0.25 * vessels, 0.05, 1.0)

    us, vs = np.meshgrid(np.arange(width), np.arange(height))
    rays_cam = np.stack([(us - cx) / f, (vs - cy) / f, np.ones_like(us, dtype=float)], -1)
    rgb_lines, depth_lines, gt_lines = [], [], []
    for i in range(frames):
        s = float(i)
        t = np.array([0.008 * math.sin(0.05 * s), 0.005 * math.sin(0.035 * s + 1.0), 0.008 * (1 - math.cos(0.03 * s))])
        r = rot_from_axis(np.array([0.06 * math.sin(0.04 * s), 0.07 * math.sin(0.03 * s + 0.5), 0.12 * math.sin(0.02 * s)]))
        d = rays_cam @ r.T
        sz = np.full(d.shape[:2], (0.062 - t[2]))
        for _ in range(40):
            px, py = t[0] + sz * d[..., 0], t[1] + sz * d[..., 1]
            z, _, _ = surface(px, py)
            sz = (z - t[2]) / d[..., 2]
        px, py = t[0] + sz * d[..., 0], t[1] + sz * d[..., 1]
        z, dzx, dzy = surface(px, py)
        n = np.stack([-dzx, -dzy, np.ones_like(dzx)], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        ray_len = np.linalg.norm(d, axis=-1)
        cos = np.abs((n * d).sum(-1)) / ray_len
        dist = sz * ray_len
        shade = albedo(px, py) * cos * (0.055 / dist) ** 2
        grey = 235 * shade
        colour = np.stack([grey, 0.62 * grey, 0.5 * grey], -1) + rng.normal(0, 1.0, grey.shape + (3,))
        colour = np.clip(np.round(colour), 0, 255).astype(np.uint8)
        depth = np.round(sz * units).astype(np.uint16)  # z-depth: the ray has unit z in camera
        name = f"{i:06d}.png"
        Image.fromarray(colour).save(out / "rgb" / name)
        Image.fromarray(depth).save(out / "depth" / name)
        stamp = i / 30.0
        rgb_lines.append(f"{stamp:.6f} rgb/{name}")
        depth_lines.append(f"{stamp:.6f} depth/{name}")
        q = quat_from_matrix(r)
        gt_lines.append(f"{stamp:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (out / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("# timestamp filename\n" + "\n".join(depth_lines) + "\n")
    (out / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")
    (out / "intrinsics.txt").write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in k) + "\n")
    (out / "depth_scale.txt").write_text(f"{units}\n")
    (out / "README.md").write_text("Synthetic TUM sequence from bench/peers/tracking.py --make-synth (co-located light).\n")


# --------------------------------------------------------------------------------------------
# Dataset reading (TUM as written by edam synth / --make-synth, Hamlyn rectified)


class Dataset:
    def __init__(self, root, max_frames, first=0):
        self.root = Path(root)
        self.first = first
        k = np.loadtxt(self.root / "intrinsics.txt")
        self.k = k
        self.gt = None
        if (self.root / "rgb.txt").is_file():
            rgb = [l.split() for l in open(self.root / "rgb.txt") if l.strip() and not l.startswith("#")]
            dep = [l.split() for l in open(self.root / "depth.txt") if l.strip() and not l.startswith("#")]
            dep_t = np.array([float(d[0]) for d in dep])
            self.stamps = [float(r[0]) for r in rgb]
            self.color = [self.root / r[1] for r in rgb]
            self.depth = [self.root / dep[int(np.argmin(np.abs(dep_t - t)))][1] for t in self.stamps]
            scale_file = self.root / "depth_scale.txt"
            self.units = float(scale_file.read_text()) if scale_file.is_file() else 5000.0
            if (self.root / "groundtruth.txt").is_file():
                gs, gp = read_tum(self.root / "groundtruth.txt")
                gs = np.array(gs)
                self.gt = [gp[int(np.argmin(np.abs(gs - t)))] for t in self.stamps]
        elif (self.root / "image01").is_dir():
            names = sorted((self.root / "image01").iterdir(), key=lambda p: int(p.stem))
            self.color = names
            self.depth = [self.root / "depth01" / (p.stem + ".png") for p in names]
            self.stamps = [int(p.stem) / 30.0 for p in names]
            self.units = 1000.0
        else:
            sys.exit(f"{root}: expected rgb.txt (TUM) or image01/ (Hamlyn)")
        end = min(len(self.color), first + (max_frames or len(self.color)))
        self.color, self.depth, self.stamps = self.color[first:end], self.depth[first:end], self.stamps[first:end]
        if self.gt is not None:
            self.gt = self.gt[first:end]
        if not self.color:
            sys.exit(f"{root}: no frames from --first {first}")
        first = np.asarray(Image.open(self.color[0]).convert("RGB"))
        self.height, self.width = first.shape[:2]

    def __len__(self):
        return len(self.color)

    def load(self, i, depth_dir=None):
        colour = np.asarray(Image.open(self.color[i]).convert("RGB"))
        path = Path(depth_dir) / (self.color[i].stem + ".png") if depth_dir else self.depth[i]
        depth = np.asarray(Image.open(path)).astype(np.uint16)
        return colour, depth


# --------------------------------------------------------------------------------------------
# Depth corruption, the model of src/eval/perturb.rs (SplitMix64 stream per (seed, frame))

MASK = (1 << 64) - 1


class SplitMix64:
    def __init__(self, state):
        self.state = state & MASK

    def next(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)

    def uniform(self):
        return (self.next() >> 11) / float(1 << 53)


def corrupt(depth_m, frame, scale_error, smooth_noise, seed):
    rng = SplitMix64(seed ^ ((frame * 0xD1B54A32D192ED03) & MASK))
    rng.next()
    scale = 1.0 + scale_error * (2.0 * rng.uniform() - 1.0)
    h, w = depth_m.shape
    x = np.arange(w)[None, :] / w
    y = np.arange(h)[:, None] / h
    n = np.zeros((h, w))
    for _ in range(4):
        cycles = 0.5 + 1.5 * rng.uniform()
        angle = 2 * math.pi * rng.uniform()
        phase = 2 * math.pi * rng.uniform()
        amp = 2.0 * rng.uniform() - 1.0
        n += amp * np.cos(2 * math.pi * (cycles * math.cos(angle) * x + cycles * math.sin(angle) * y) + phase)
    return depth_m * scale * (1.0 + smooth_noise / 2.0 * n)


# --------------------------------------------------------------------------------------------
# Methods


def run_edam(ds, out_dir, config, depth_dir, edam_bin):
    traj = out_dir / f"edam_{config}.txt"
    stats = out_dir / f"edam_{config}.json"
    cmd = [str(edam_bin), "track", "--dataset", str(ds.root), "--config", config, "--out", str(traj),
           "--json", str(stats), "--first", str(ds.first), "--max-frames", str(len(ds)), "--sequential"]
    if depth_dir:
        cmd += ["--depth", str(depth_dir)]
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    _, poses = read_tum(traj)
    doc = json.load(open(stats))
    frames = doc["frames"]
    ms = [f["ms"] for f in frames[1:]]
    cpu = [f["cpu_ms"] for f in frames[1:] if f.get("cpu_ms") is not None]
    failed = [f["status"] == "lost" for f in frames]
    return poses, ms, cpu, failed


def run_open3d(ds, method, depth_dir):
    import open3d as o3d

    fx, fy, cx, cy = ds.k[0, 0], ds.k[1, 1], ds.k[0, 2], ds.k[1, 2]
    intrinsic = o3d.camera.PinholeCameraIntrinsic(ds.width, ds.height, fx, fy, cx, cy)
    k_t = o3d.core.Tensor(ds.k, o3d.core.Dtype.Float64)
    depth_max = 0.3  # the original's Open3D app clamps at 0.3 m
    poses, ms, cpu, failed = [np.eye(4)], [], [], [False]
    prev = None
    motion = np.eye(4)  # previous frame-to-frame motion, the initialisation (constant velocity)
    for i in range(len(ds)):
        colour, depth = ds.load(i, depth_dir)
        start = time.perf_counter()
        cpu_start = time.process_time()
        ok = True
        if method in ("color_legacy", "hybrid_legacy"):
            cur = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(colour)), o3d.geometry.Image(np.ascontiguousarray(depth)),
                depth_scale=ds.units, depth_trunc=depth_max, convert_rgb_to_intensity=True)
            if prev is not None:
                jac = (o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm() if method == "color_legacy"
                       else o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm())
                option = o3d.pipelines.odometry.OdometryOption(depth_diff_max=0.005, depth_min=0.001, depth_max=depth_max)
                # source = current, target = previous: trans = previous_from_current
                ok, trans, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, prev, intrinsic, np.linalg.inv(motion), jac, option)
        elif method in ("color_tensor", "hybrid_tensor"):
            cur = o3d.t.geometry.RGBDImage(
                o3d.t.geometry.Image(np.ascontiguousarray(colour.astype(np.float32) / 255.0)),
                o3d.t.geometry.Image(np.ascontiguousarray(depth)))
            if prev is not None:
                m = (o3d.t.pipelines.odometry.Method.Intensity if method == "color_tensor"
                     else o3d.t.pipelines.odometry.Method.Hybrid)
                crit = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(n) for n in (20, 10, 5)]
                params = o3d.t.pipelines.odometry.OdometryLossParams(depth_outlier_trunc=0.005, depth_huber_delta=0.002,
                                                                     intensity_huber_delta=0.1)
                try:
                    res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                        cur, prev, k_t, o3d.core.Tensor(np.linalg.inv(motion)), ds.units, depth_max, crit, m, params)
                    trans = res.transformation.numpy()
                    ok = res.fitness > 0.0 and np.all(np.isfinite(trans))
                except RuntimeError:  # "Singular 6x6 linear system detected, tracking failed."
                    trans, ok = np.eye(4), False
        else:  # icp
            d = o3d.geometry.Image(np.ascontiguousarray(depth))
            cur = o3d.geometry.PointCloud.create_from_depth_image(d, intrinsic, depth_scale=ds.units, depth_trunc=depth_max)
            cur = cur.voxel_down_sample(0.001)
            if method == "icp_p2plane":
                cur.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.004, max_nn=30))
            if prev is not None:
                est = (o3d.pipelines.registration.TransformationEstimationPointToPoint() if method == "icp_p2p"
                       else o3d.pipelines.registration.TransformationEstimationPointToPlane())
                res = o3d.pipelines.registration.registration_icp(
                    cur, prev, 0.005, np.linalg.inv(motion), est,
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50))
                trans = res.transformation
                ok = res.fitness >= 0.3
        elapsed = (time.perf_counter() - start) * 1e3
        cpu_elapsed = (time.process_time() - cpu_start) * 1e3
        if prev is not None:
            ms.append(elapsed)
            cpu.append(cpu_elapsed)
            if not ok or not np.all(np.isfinite(trans)):
                trans = np.eye(4)
                ok = False
            # trans = previous_from_current; the next initialisation repeats this motion.
            motion = np.linalg.inv(trans) if ok else np.eye(4)
            poses.append(poses[-1] @ trans)
            failed.append(not ok)
        prev = cur
    return poses, ms, cpu, failed


# --------------------------------------------------------------------------------------------
# Metrics


def edam_eval(edam_bin, gt_path, est_path, align, failure_mm):
    """`edam eval traj --json`; NaN metrics where it refuses (e.g. a static trajectory cannot
    be aligned)."""
    out = subprocess.run([str(edam_bin), "eval", "traj", "--gt", str(gt_path), "--est", str(est_path), "--align", align,
                          "--failure-threshold-mm", str(failure_mm), "--json"], capture_output=True, text=True)
    if out.returncode != 0:
        print(f"  edam eval traj --align {align} {est_path.name}: {out.stderr.strip()}", file=sys.stderr)
        return {"ate_rmse_mm": float("nan"), "rpe_translation_rmse_mm": float("nan"),
                "rpe_rotation_rmse_deg": float("nan"), "frames_until_failure": 0}
    return json.loads(out.stdout)


def depth_warp_mm(ds, poses, depth_dir):
    """Median over i of median |Z_{i+gap}(pi(T X_i)) - (T X_i)_z|, T = cam_{i+gap} <- cam_i."""
    fx, fy, cx, cy = ds.k[0, 0], ds.k[1, 1], ds.k[0, 2], ds.k[1, 2]
    vs, us = np.mgrid[0:ds.height:4, 0:ds.width:4]
    medians = []
    for i in range(0, len(ds) - WARP_GAP, WARP_GAP):
        _, d0 = ds.load(i, depth_dir)
        _, d1 = ds.load(i + WARP_GAP, depth_dir)
        z = d0[vs, us] / ds.units
        ok = z > 0
        x = np.stack([(us - cx) / fx * z, (vs - cy) / fy * z, z], -1)[ok]
        t = np.linalg.inv(poses[i + WARP_GAP]) @ poses[i]
        p = x @ t[:3, :3].T + t[:3, 3]
        front = p[:, 2] > 1e-6
        p = p[front]
        u = np.round(fx * p[:, 0] / p[:, 2] + cx).astype(int)
        v = np.round(fy * p[:, 1] / p[:, 2] + cy).astype(int)
        inside = (u >= 0) & (v >= 0) & (u < ds.width) & (v < ds.height)
        zt = d1[v[inside], u[inside]] / ds.units
        valid = zt > 0
        if valid.sum() > 0:
            medians.append(np.median(np.abs(zt[valid] - p[inside][valid][:, 2])) * 1e3)
    return float(np.median(medians)) if medians else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="?")
    ap.add_argument("--make-synth", metavar="OUT", help="write a synthetic TUM sequence to OUT and exit")
    ap.add_argument("--frames", type=int, default=150, help="frames of --make-synth")
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--first", type=int, default=0, help="first frame index (a block of a longer sequence)")
    ap.add_argument("--k", default="5,20,60,120", help="frame gaps of the consistency table")
    ap.add_argument("--every", type=int, default=10, help="a consistency pair every this many frames")
    ap.add_argument("--corrupt-depth-scale", type=float)
    ap.add_argument("--corrupt-depth-noise", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--failure-mm", type=float, default=10.0)
    ap.add_argument("--methods", default="static,edam_default,edam_photometric,edam_original,color_legacy,hybrid_legacy,"
                                         "color_tensor,hybrid_tensor,icp_p2p,icp_p2plane")
    ap.add_argument("--edam", default=str(ROOT / "target" / "release" / "edam"))
    ap.add_argument("--out", help="folder for trajectories and the JSON results (default: a temp dir)")
    args = ap.parse_args()
    if args.make_synth:
        make_synth(args.make_synth, frames=args.frames)
        print(f"wrote {args.frames} frames to {args.make_synth}")
        return
    if not args.dataset:
        ap.error("DATASET is required")
    import open3d as o3d

    ds = Dataset(args.dataset, args.max_frames, args.first)
    out_dir = Path(args.out or tempfile.mkdtemp(prefix="edam-peers-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    depth_dir = None
    if args.corrupt_depth_scale:
        depth_dir = out_dir / "corrupted_depth"
        depth_dir.mkdir(exist_ok=True)
        for i in range(len(ds)):
            _, d = ds.load(i)
            dm = np.where(d > 0, d / ds.units, np.nan)
            c = corrupt(dm, i, args.corrupt_depth_scale, args.corrupt_depth_noise, args.seed)
            c = np.where(np.isfinite(c), np.round(c * ds.units), 0).clip(0, 65535).astype(np.uint16)
            Image.fromarray(c).save(depth_dir / (ds.color[i].stem + ".png"))
    gt_path = None
    if ds.gt is not None:
        gt_path = out_dir / "groundtruth.txt"
        write_tum(gt_path, ds.stamps, ds.gt)
    rows = []
    for method in args.methods.split(","):
        if method == "static":
            # Reference row: the camera never moves. Its depth-warp error is what a method
            # must beat to have explained any motion.
            poses, ms, cpu, failed = [np.eye(4)] * len(ds), [], [], [False] * len(ds)
        elif method.startswith("edam_"):
            poses, ms, cpu, failed = run_edam(ds, out_dir, method[5:], depth_dir, args.edam)
        else:
            poses, ms, cpu, failed = run_open3d(ds, method, depth_dir)
        if ds.gt is not None:
            poses = [ds.gt[0] @ p for p in poses]  # anchor at the ground-truth first pose
        est_path = out_dir / f"{method}.tum.txt"
        write_tum(est_path, ds.stamps[:len(poses)], poses)
        row = {"method": method, "frames": len(poses), "ms_per_frame": float(np.median(ms)) if ms else float("nan"),
               "cpu_ms_per_frame": float(np.median(cpu)) if cpu else float("nan"),
               "warp_mm": depth_warp_mm(ds, poses, depth_dir)}
        reported = next((i for i, f in enumerate(failed) if f), len(failed))
        if gt_path is not None:
            aligned = edam_eval(args.edam, gt_path, est_path, "se3", args.failure_mm)
            anchored = edam_eval(args.edam, gt_path, est_path, "none", args.failure_mm)
            row.update(ate_mm=aligned["ate_rmse_mm"], rpe_mm=aligned["rpe_translation_rmse_mm"],
                       rpe_deg=aligned["rpe_rotation_rmse_deg"],
                       until_failure=min(reported, anchored["frames_until_failure"]))
        else:
            row.update(ate_mm=float("nan"), rpe_mm=float("nan"), rpe_deg=float("nan"), until_failure=reported)
        rows.append(row)
        print(f"  {method}: done", file=sys.stderr)
    # Ground-truth-free consistency of every method's trajectory, in one edam call (so every
    # row is scored on the same pairs): frame i's depth moved by the estimated relative pose
    # into frame i + k against that frame's depth.
    consistency = None
    if not args.corrupt_depth_scale:
        cmd = [args.edam, "eval", "consistency", "--dataset", str(ds.root), "--k", args.k,
               "--every", str(args.every), "--first", str(ds.first), "--last", str(ds.first + len(ds) - 1), "--json"]
        for r in rows:
            if r["method"] != "static":
                cmd += ["--trajectory", f"{r['method']}={out_dir / (r['method'] + '.tum.txt')}"]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode == 0:
            consistency = json.loads(out.stdout)
        else:
            print(f"  edam eval consistency: {out.stderr.strip()}", file=sys.stderr)
    (out_dir / "results.json").write_text(json.dumps({"rows": rows, "consistency": consistency}, indent=2))
    title = f"{ds.root.name}, {len(ds)} frames, {ds.width}x{ds.height}"
    if args.corrupt_depth_scale:
        title += f", depth corrupted (scale +-{args.corrupt_depth_scale:g}, noise {args.corrupt_depth_noise:g}, seed {args.seed})"
    print(f"\n{title}; open3d {o3d.__version__}; one thread\n")
    print("| method | ATE (mm) | RPE (mm/frame) | RPE (deg/frame) | frames until failure | depth-warp (mm) | CPU ms/frame | wall ms/frame |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['ate_mm']:.3f} | {r['rpe_mm']:.4f} | {r['rpe_deg']:.4f} | {r['until_failure']} / {r['frames']} "
              f"| {r['warp_mm']:.3f} | {r['cpu_ms_per_frame']:.2f} | {r['ms_per_frame']:.2f} |")
    if consistency is not None:
        ks = [int(k) for k in args.k.split(",")]
        print(f"\nConsistency, frames {consistency['first']}-{consistency['last']}, a pair every {args.every} frames: "
              "median over pairs of the median |z moved - z| (mm)\n")
        print("| method | " + " | ".join(f"k = {k}" for k in ks) + " |")
        print("|---|" + "---|" * len(ks))
        for r in consistency["rows"]:
            cells = [f"{g['median_m'] * 1e3:.2f}" for g in r["gaps"]]
            print(f"| {r['label']} | " + " | ".join(cells) + " |")
    print(f"\nresults and trajectories: {out_dir}")


if __name__ == "__main__":
    main()
