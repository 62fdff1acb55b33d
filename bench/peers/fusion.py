#!/usr/bin/env python3
"""TSDF fusion side by side: edam fuse, Open3D 0.19 ScalableTSDFVolume and VoxelBlockGrid.

Usage:
    bench/peers/fusion.py DATASET TRAJ [--gt mesh_gt.ply] [--voxel-size-m 0.001]
        [--truncation-m 0.005] [--max-depth-m 0.3] [--every 1] [--max-frames N]
        [--edam target/release/edam]

DATASET is a TUM RGB-D folder (what `edam synth` writes: rgb.txt, depth.txt or
associations.txt, depth_scale.txt, intrinsics.txt); TRAJ a TUM trajectory (world_from_camera),
matched to the frames by time stamp within 0.02 s, exactly as `edam fuse` does. Every method
fuses the same frames with the same poses in the same run, on one thread (OMP_NUM_THREADS=1,
`edam fuse --threads 1`); ms per frame counts only the integration calls (not image decoding),
mesh time only the extraction. Accuracy and completeness come from `edam eval mesh` against
the ground-truth mesh (DATASET/mesh_gt.ply by default) for all three, so the metric is the same.
Prints one markdown table.

Run it with the peers venv: /work/main/.venv-peers/bin/python (bench/peers/setup.sh).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# One thread for Open3D's OpenMP / TBB loops; must be set before the import.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TBB_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import open3d.core as o3c  # noqa: E402

ASSOCIATION_TOLERANCE_S = 0.02


def read_list(path):
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        rows.append(line.split())
    return rows


def read_intrinsics(root):
    rows = [r for r in read_list(root / "intrinsics.txt")]
    k = np.array([[float(x) for x in r[:3]] for r in rows[:3]])
    return k[0, 0], k[1, 1], k[0, 2], k[1, 2]


def read_frames(root):
    """(timestamp, rgb path, depth path) of the frames with depth, in time order."""
    assoc = root / "associations.txt"
    frames = []
    if assoc.exists():
        for r in read_list(assoc):
            frames.append((float(r[0]), root / r[1], root / r[3]))
    else:
        rgb = [(float(r[0]), root / r[1]) for r in read_list(root / "rgb.txt")]
        depth = [(float(r[0]), root / r[1]) for r in read_list(root / "depth.txt")]
        dt = np.array([d[0] for d in depth])
        for t, p in rgb:
            i = int(np.argmin(np.abs(dt - t)))
            if abs(dt[i] - t) <= ASSOCIATION_TOLERANCE_S:
                frames.append((t, p, depth[i][1]))
    frames.sort(key=lambda f: f[0])
    return frames


def quat_to_matrix(qx, qy, qz, qw):
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_tum(path):
    poses = []
    for r in read_list(path):
        t, tx, ty, tz, qx, qy, qz, qw = (float(v) for v in r[:8])
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(qx, qy, qz, qw)
        m[:3, 3] = [tx, ty, tz]
        poses.append((t, m))
    return poses


def match(frames, poses):
    times = np.array([p[0] for p in poses])
    out = []
    for t, rgb, depth in frames:
        i = int(np.argmin(np.abs(times - t)))
        if abs(times[i] - t) > ASSOCIATION_TOLERANCE_S:
            sys.exit(f"frame at t = {t:.6f} s has no pose within {ASSOCIATION_TOLERANCE_S} s")
        out.append((rgb, depth, poses[i][1]))
    return out


def run_edam(args, out_dir, exact_depth=False):
    mesh = out_dir / ("edam_exact.ply" if exact_depth else "edam.ply")
    cmd = [args.edam, "fuse", "--dataset", str(args.dataset), "--trajectory", str(args.traj),
           "--out", str(mesh), "--voxel-size-m", str(args.voxel_size_m),
           "--truncation-m", str(args.truncation_m), "--max-depth-m", str(args.max_depth_m),
           "--every", str(args.every), "--threads", "1", "--json"]
    if args.max_frames:
        cmd += ["--max-frames", str(args.max_frames)]
    if exact_depth:
        cmd += ["--exact-depth"]
    stats = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    return mesh, stats["integration_ms_per_frame"], stats["mesh_extraction_s"], stats["frames_fused"]


def run_scalable(args, items, camera, units_per_m, out_dir):
    w, h, fx, fy, cx, cy = camera
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=args.voxel_size_m, sdf_trunc=args.truncation_m,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    total = 0.0
    for rgb, depth, world_from_camera in items:
        color = o3d.io.read_image(str(rgb))
        depth_img = o3d.io.read_image(str(depth))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth_img, depth_scale=units_per_m, depth_trunc=args.max_depth_m,
            convert_rgb_to_intensity=False)
        extrinsic = np.linalg.inv(world_from_camera)  # camera_from_world
        start = time.perf_counter()
        volume.integrate(rgbd, intrinsic, extrinsic)
        total += time.perf_counter() - start
    start = time.perf_counter()
    mesh = volume.extract_triangle_mesh()
    mesh_s = time.perf_counter() - start
    path = out_dir / "o3d_scalable.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path, 1e3 * total / len(items), mesh_s


def run_vbg(args, items, camera, units_per_m, out_dir):
    w, h, fx, fy, cx, cy = camera
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=args.voxel_size_m, block_resolution=8, block_count=200000, device=device)
    intrinsic = o3c.Tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], o3c.Dtype.Float64)
    multiplier = args.truncation_m / args.voxel_size_m
    total = 0.0
    for rgb, depth, world_from_camera in items:
        depth_img = o3d.t.io.read_image(str(depth)).to(device)
        color = o3d.t.io.read_image(str(rgb)).to(device)
        extrinsic = o3c.Tensor(np.linalg.inv(world_from_camera), o3c.Dtype.Float64)
        start = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(
            depth_img, intrinsic, extrinsic, units_per_m, args.max_depth_m, multiplier)
        vbg.integrate(blocks, depth_img, color, intrinsic, extrinsic, units_per_m,
                      args.max_depth_m, multiplier)
        total += time.perf_counter() - start
    start = time.perf_counter()
    # Default threshold 3 drops voxels seen fewer than 3 times (strictly more is kept); 0.5
    # keeps every observed voxel, the rule of edam and of ScalableTSDFVolume.
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    mesh_s = time.perf_counter() - start
    path = out_dir / "o3d_vbg.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path, 1e3 * total / len(items), mesh_s


def evaluate(args, mesh):
    cmd = [args.edam, "eval", "mesh", "--gt", str(args.gt), "--est", str(mesh),
           "--tolerance-mm", str(args.tolerance_mm), "--json"]
    if args.seen_radius_mm:
        cmd += ["--seen-radius-mm", str(args.seen_radius_mm)]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("traj", type=Path)
    p.add_argument("--gt", type=Path, help="ground-truth mesh (default DATASET/mesh_gt.ply)")
    p.add_argument("--voxel-size-m", type=float, default=0.001)
    p.add_argument("--truncation-m", type=float, default=0.005)
    p.add_argument("--max-depth-m", type=float, default=0.3)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--max-frames", type=int)
    p.add_argument("--tolerance-mm", type=float, default=1.0)
    p.add_argument("--seen-radius-mm", type=float,
                   help="completeness only over GT within this distance of each mesh's vertices")
    p.add_argument("--edam", default=str(Path(__file__).resolve().parents[2] / "target/release/edam"))
    args = p.parse_args()
    args.gt = args.gt or args.dataset / "mesh_gt.ply"

    root = args.dataset
    scale_file = root / "depth_scale.txt"
    units_per_m = float(scale_file.read_text().split()[0]) if scale_file.exists() else 5000.0
    fx, fy, cx, cy = read_intrinsics(root)
    frames = read_frames(root)[:: args.every]
    if args.max_frames:
        frames = frames[: args.max_frames]
    items = match(frames, read_tum(args.traj))
    first = o3d.io.read_image(str(items[0][1]))
    h, w = np.asarray(first).shape[:2]
    camera = (w, h, fx, fy, cx, cy)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rows = []
        mesh, ms, mesh_s, fused = run_edam(args, out)
        assert fused == len(items), f"edam fused {fused} frames, the peers {len(items)}"
        rows.append(("edam fuse", ms, mesh_s, evaluate(args, mesh)))
        # The synthetic depth is exact: edam's exact-depth mode (point-to-plane distance, no
        # noise band) is the setting a user would pick for it; the default assumes stereo or
        # network depth with ~2 % noise.
        mesh, ms, mesh_s, _ = run_edam(args, out, exact_depth=True)
        rows.append(("edam fuse --exact-depth", ms, mesh_s, evaluate(args, mesh)))
        mesh, ms, mesh_s = run_scalable(args, items, camera, units_per_m, out)
        rows.append(("Open3D ScalableTSDFVolume", ms, mesh_s, evaluate(args, mesh)))
        mesh, ms, mesh_s = run_vbg(args, items, camera, units_per_m, out)
        rows.append(("Open3D VoxelBlockGrid", ms, mesh_s, evaluate(args, mesh)))

    print(f"{len(items)} frames {w}x{h}, voxel {1e3 * args.voxel_size_m:g} mm, truncation "
          f"{1e3 * args.truncation_m:g} mm, max depth {args.max_depth_m:g} m, one thread, "
          f"Open3D {o3d.__version__}\n")
    print("| method | ms / frame | mesh extraction (s) | accuracy mean (mm) | median (mm) | p95 (mm) "
          f"| completeness (% within {args.tolerance_mm:g} mm) | Chamfer (mm) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, ms, mesh_s, m in rows:
        print(f"| {name} | {ms:.2f} | {mesh_s:.3f} | {m['accuracy_mean_mm']:.4f} | "
              f"{m['accuracy_median_mm']:.4f} | {m['accuracy_p95_mm']:.4f} | "
              f"{100 * m['completeness']:.2f} | {m['chamfer_mm']:.4f} |")


if __name__ == "__main__":
    main()
