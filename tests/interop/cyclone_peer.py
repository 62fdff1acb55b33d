#!/usr/bin/env python3
"""An independent ROS 2 peer on Eclipse Cyclone DDS (PyPI `cyclonedds`) for edam's interop test.

It plays a dataset in the TUM layout that `edam synth` writes (rgb.txt, depth.txt,
intrinsics.txt, depth_scale.txt) as a camera would: `/endoscope/camera_info`,
`/endoscope/image_raw` (rgb8) and `/endoscope/depth` (32FC1 metres, NaN invalid), with the
dataset's stamps. It listens to `/edam/pose` and `/edam/map_chunk` and prints one JSON line
with what it received and checks of the contents.

No ROS 2 installation is involved: the message types are declared here as Cyclone IDL
dataclasses with the names ROS 2 gives them on DDS (`sensor_msgs::msg::dds_::Image_` on
`rt/endoscope/image_raw`), so this talks to edam exactly as a ROS 2 node on rmw_cyclonedds
would. Cyclone is configured for loopback only by a `CYCLONEDDS_URI` file written here.

Exit status: 0 when poses and map chunks arrived, 1 when nothing did, 2 on bad input.
"""

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

# Cyclone reads CYCLONEDDS_URI when the first entity is created; the config must exist before.
CONFIG = """<?xml version="1.0" encoding="UTF-8"?>
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain id="any">
    <General>
      <Interfaces>
        <NetworkInterface name="lo" multicast="true"/>
      </Interfaces>
      <AllowMulticast>true</AllowMulticast>
      <MaxMessageSize>{max_message}B</MaxMessageSize>
      <FragmentSize>{fragment}B</FragmentSize>
    </General>
    <Discovery>
      <Peers>
        <Peer address="127.0.0.1"/>
      </Peers>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>
    </Discovery>
    <Tracing>
      <Verbosity>warning</Verbosity>
      <OutputFile>stderr</OutputFile>
    </Tracing>
  </Domain>
</CycloneDDS>
"""


def fail(message: str, code: int = 2) -> None:
    print(f"cyclone_peer: {message}", file=sys.stderr)
    sys.exit(code)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="TUM-layout folder (as `edam synth` writes)")
    p.add_argument("--rate-hz", type=float, default=15.0, help="frames per second to publish")
    p.add_argument("--max-frames", type=int, default=0, help="publish at most this many (0: all)")
    p.add_argument("--image-readers", type=int, default=1,
                   help="wait until this many readers match /endoscope/image_raw (edam: depth node "
                        "and tracker = 2)")
    p.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0))
    p.add_argument("--match-timeout-s", type=float, default=30.0,
                   help="how long to wait for edam's endpoints to match ours")
    p.add_argument("--settle-s", type=float, default=3.0,
                   help="after the last frame, stop once nothing new arrived for this long")
    p.add_argument("--timeout-s", type=float, default=60.0,
                   help="after the last frame, stop after this long whatever arrives")
    p.add_argument("--gt-mesh", type=Path, default=None,
                   help="PLY whose bounding box (plus --box-margin-m) the map must lie in "
                        "(default: DATASET/mesh_gt.ply when present)")
    p.add_argument("--box-margin-m", type=float, default=0.005)
    p.add_argument("--box-half-m", type=float, default=0.5,
                   help="without a GT mesh: the map must lie within this cube around the origin")
    p.add_argument("--clock", action="store_true",
                   help="also publish /clock (rosgraph_msgs/Clock, as `ros2 bag play --clock`) "
                        "at each frame's stamp, for nodes on use_sim_time")
    p.add_argument("--xcdr2", action="store_true",
                   help="offer XCDR2 instead of XCDR1 (diagnosis only: edam's RustDDS readers accept "
                        "only XCDR1, so the endpoints do not match)")
    p.add_argument("--max-message-bytes", type=int, default=65000,
                   help="Cyclone MaxMessageSize (loopback: large datagrams, few fragments)")
    p.add_argument("--fragment-bytes", type=int, default=16000, help="Cyclone FragmentSize")
    return p.parse_args()


def write_config(args: argparse.Namespace) -> Path:
    fd, name = tempfile.mkstemp(prefix="edam-cyclone-", suffix=".xml")
    with os.fdopen(fd, "w") as f:
        f.write(CONFIG.format(max_message=args.max_message_bytes, fragment=args.fragment_bytes))
    os.environ["CYCLONEDDS_URI"] = "file://" + name
    return Path(name)


# ---------------------------------------------------------------- dataset (TUM layout)

def read_list(path: Path) -> list[tuple[float, str]]:
    """`timestamp filename` lines; '#' comments."""
    if not path.is_file():
        fail(f"{path}: missing (expected 'timestamp filename' lines)")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            fail(f"{path}:{n}: expected 'timestamp filename', got {line!r}")
    return out


def read_intrinsics(path: Path) -> list[float]:
    """Row-major 3x3 K."""
    try:
        values = [float(v) for v in path.read_text().split()]
    except (OSError, ValueError) as e:
        fail(f"{path}: expected a 3x3 matrix of numbers ({e})")
    if len(values) != 9:
        fail(f"{path}: expected 9 numbers (3x3 K), got {len(values)}")
    return values


def read_scale(path: Path) -> float:
    if not path.is_file():
        return 5000.0  # the TUM default
    try:
        v = float(path.read_text().split()[0])
    except (ValueError, IndexError):
        fail(f"{path}: expected a depth scale (units per metre)")
    if not (v > 0 and math.isfinite(v)):
        fail(f"{path}: depth scale {v}: expected a finite number > 0")
    return v


def read_groundtruth(path: Path) -> dict[int, tuple[float, ...]]:
    """Stamp in ns -> (tx, ty, tz, qx, qy, qz, qw), world_from_camera."""
    gt = {}
    if not path.is_file():
        return gt
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 8 or line.startswith("#"):
            continue
        v = [float(x) for x in parts]
        gt[round(v[0] * 1e9)] = tuple(v[1:])
    return gt


def ply_bbox(path: Path) -> tuple[list[float], list[float]]:
    """Bounding box of a binary little-endian (or ASCII) PLY's vertices."""
    import numpy as np

    sizes = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "<i2",
             "ushort": "<u2", "int16": "<i2", "uint16": "<u2", "int": "<i4", "uint": "<u4",
             "int32": "<i4", "uint32": "<u4", "float": "<f4", "float32": "<f4",
             "double": "<f8", "float64": "<f8"}
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if end < 0:
        fail(f"{path}: not a PLY file (no end_header)")
    header = raw[:end].decode("ascii", "replace").splitlines()
    fmt, count, props, in_vertex = None, 0, [], False
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            in_vertex = w[1] == "vertex"
            if in_vertex:
                count = int(w[2])
        elif w[0] == "property" and in_vertex:
            if w[1] == "list":
                fail(f"{path}: list property in the vertex element is not supported")
            props.append((w[2], sizes[w[1]]))
    body = raw[end + len(b"end_header\n"):]
    if fmt == "binary_little_endian":
        v = np.frombuffer(body, dtype=np.dtype(props), count=count)
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    elif fmt == "ascii":
        rows = body.decode().splitlines()[:count]
        xyz = np.array([[float(c) for c in r.split()[:3]] for r in rows])
    else:
        fail(f"{path}: PLY format {fmt} not supported")
    return xyz.min(axis=0).tolist(), xyz.max(axis=0).tolist()


@dataclass
class DatasetFrame:
    stamp_ns: int
    rgb: Path
    depth: Path | None


def load_dataset(root: Path) -> tuple[list[DatasetFrame], list[float], float]:
    rgb = read_list(root / "rgb.txt")
    depth = read_list(root / "depth.txt") if (root / "depth.txt").is_file() else []
    k = read_intrinsics(root / "intrinsics.txt")
    scale = read_scale(root / "depth_scale.txt")
    depth_by_stamp = {round(t * 1e9): root / f for t, f in depth}
    frames = []
    for t, f in rgb:
        ns = round(t * 1e9)
        frames.append(DatasetFrame(ns, root / f, depth_by_stamp.get(ns)))
    if not frames:
        fail(f"{root / 'rgb.txt'}: no frames")
    return frames, k, scale


# ---------------------------------------------------------------- ROS 2 types on DDS

try:
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
except ImportError as e:
    fail(f"cyclonedds is not installed ({e}): pip install cyclonedds==11.0.1", code=3)


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    encoding: str = ""
    is_bigendian: uint8 = 0
    step: uint32 = 0
    data: sequence[uint8] = b""


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32 = 0
    y_offset: uint32 = 0
    height: uint32 = 0
    width: uint32 = 0
    do_rectify: bool = False


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header = field(default_factory=Header)
    height: uint32 = 0
    width: uint32 = 0
    distortion_model: str = ""
    d: sequence[float64] = field(default_factory=list)
    k: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
    r: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
    p: array[float64, 12] = field(default_factory=lambda: [0.0] * 12)
    binning_x: uint32 = 0
    binning_y: uint32 = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class MeshChunk(IdlStruct, typename="edam_msgs::msg::dds_::MeshChunk_"):
    header: Header = field(default_factory=Header)
    chunk_x: int32 = 0
    chunk_y: int32 = 0
    chunk_z: int32 = 0
    chunk_size_m: float32 = 0.0
    version: uint32 = 0
    vertices_m: sequence[float32] = field(default_factory=list)
    normals: sequence[float32] = field(default_factory=list)
    colors: sequence[uint8] = b""
    triangles: sequence[uint32] = field(default_factory=list)


@dataclass
class Clock(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
    clock: Time = field(default_factory=Time)


# ---------------------------------------------------------------- the run

def time_msg(stamp_ns: int) -> Time:
    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def stamp_ns_of(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def main() -> int:
    args = parse_args()
    root = args.dataset
    frames, k, scale = load_dataset(root)
    if args.max_frames > 0:
        frames = frames[: args.max_frames]
    gt = read_groundtruth(root / "groundtruth.txt")
    gt_mesh = args.gt_mesh or (root / "mesh_gt.ply" if (root / "mesh_gt.ply").is_file() else None)
    if gt_mesh is not None:
        lo, hi = ply_bbox(gt_mesh)
        box = ([v - args.box_margin_m for v in lo], [v + args.box_margin_m for v in hi])
        box_from = str(gt_mesh)
    else:
        box = ([-args.box_half_m] * 3, [args.box_half_m] * 3)
        box_from = f"cube of half-size {args.box_half_m} m"

    import numpy as np
    from PIL import Image as PilImage

    # Decode every frame before publishing, so that the schedule is not held up by PNG
    # decoding (a 60-frame 320x256 sequence is about 35 MB).
    first = PilImage.open(frames[0].rgb)
    width, height = first.size
    decoded = []
    for fr in frames:
        rgb = np.asarray(PilImage.open(fr.rgb).convert("RGB"))
        if rgb.shape != (height, width, 3):
            fail(f"{fr.rgb}: {rgb.shape[1]}x{rgb.shape[0]}, expected {width}x{height} like the first frame")
        depth_bytes = None
        if fr.depth is not None:
            d = np.asarray(PilImage.open(fr.depth)).astype(np.float32)
            if d.shape != (height, width):
                fail(f"{fr.depth}: {d.shape[1]}x{d.shape[0]}, expected {width}x{height}")
            d_m = d / np.float32(scale)
            d_m[d == 0] = np.nan  # 0 = no measurement in the TUM layout
            depth_bytes = d_m.astype("<f4").tobytes()
        decoded.append((fr, rgb.tobytes(), depth_bytes))
    messages = []
    for fr, rgb_bytes, depth_bytes in decoded:
        header = Header(stamp=time_msg(fr.stamp_ns), frame_id="endoscope_optical")
        image_msg = Image(header=header, height=height, width=width, encoding="rgb8",
                          is_bigendian=0, step=width * 3, data=rgb_bytes)
        depth_msg = None
        if depth_bytes is not None:
            depth_msg = Image(header=header, height=height, width=width, encoding="32FC1",
                              is_bigendian=0, step=width * 4, data=depth_bytes)
        messages.append((fr, image_msg, depth_msg))
    del decoded

    config_path = write_config(args)
    try:
        return run(args, frames, messages, k, width, height, gt, box, box_from)
    finally:
        try:
            config_path.unlink()
        except OSError:
            pass


def run(args, frames, messages, k, width, height, gt, box, box_from) -> int:
    import numpy as np

    # Imported after the config is written: the library reads CYCLONEDDS_URI on first use.
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    # RustDDS only reads XCDR1 (plain CDR); Cyclone's Python writers default to XCDR2.
    xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
    writer_repr = Policy.DataRepresentation(use_xcdrv2_representation=True) if args.xcdr2 else xcdr1
    reliable = Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1))
    # Ours (src/ros/topics.rs, QosKind::profile).
    qos_sensor = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
                     Policy.History.KeepLast(5), writer_repr)
    qos_latched = Qos(reliable, Policy.Durability.TransientLocal, Policy.History.KeepLast(1),
                      writer_repr)
    # Readers may keep more than the writer's depth without changing matching; polling is
    # coarse, so keep enough not to lose samples between takes.
    qos_pose = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
                   Policy.History.KeepLast(200), xcdr1)
    qos_chunk = Qos(reliable, Policy.Durability.TransientLocal, Policy.History.KeepLast(256), xcdr1)

    dp = DomainParticipant(args.domain)
    t_info = Topic(dp, "rt/endoscope/camera_info", CameraInfo)
    t_image = Topic(dp, "rt/endoscope/image_raw", Image)
    t_depth = Topic(dp, "rt/endoscope/depth", Image)
    t_pose = Topic(dp, "rt/edam/pose", PoseStamped)
    t_chunk = Topic(dp, "rt/edam/map_chunk", MeshChunk)
    w_info = DataWriter(dp, t_info, qos=qos_latched)
    w_image = DataWriter(dp, t_image, qos=qos_sensor)
    w_depth = DataWriter(dp, t_depth, qos=qos_sensor)
    w_clock = None
    if args.clock:
        qos_clock = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
                        Policy.History.KeepLast(1), writer_repr)
        w_clock = DataWriter(dp, Topic(dp, "rt/clock", Clock), qos=qos_clock)
    r_pose = DataReader(dp, t_pose, qos=qos_pose)
    r_chunk = DataReader(dp, t_chunk, qos=qos_chunk)

    # GUIDs as edam's warning about an incompatible writer prints them: 24 hex digits of
    # prefix, `|`, 8 of entity id (vendor/rustdds/EDAM-PATCH.md).
    def guid_text(entity) -> str:
        h = entity.guid.bytes.hex()
        return f"{h[:24]}|{h[24:]}"

    report: dict = {"peer": "cyclonedds", "frames_in_dataset": len(frames),
                    "writer_guids": {"camera_info": guid_text(w_info), "image_raw": guid_text(w_image),
                                     "depth": guid_text(w_depth)}}

    # Wait until edam's nodes are there: depth node reads the three inputs, the tracker
    # writes poses, the fusion node writes chunks.
    t0 = time.monotonic()
    def matched() -> dict:
        return {
            "camera_info_readers": len(w_info.get_matched_subscriptions()),
            "image_readers": len(w_image.get_matched_subscriptions()),
            "depth_readers": len(w_depth.get_matched_subscriptions()),
            "pose_writers": len(r_pose.get_matched_publications()),
            "chunk_writers": len(r_chunk.get_matched_publications()),
        }
    want = {k: 1 for k in matched()}
    want["image_readers"] = args.image_readers
    def short(m: dict) -> bool:
        return any(m[k] < want[k] for k in want)
    m = matched()
    while short(m) and time.monotonic() - t0 < args.match_timeout_s:
        time.sleep(0.1)
        m = matched()
    report["matched"] = m
    report["match_wait_s"] = round(time.monotonic() - t0, 3)
    if short(m):
        print(json.dumps(report), flush=True)
        print(f"cyclone_peer: edam's endpoints did not all match within {args.match_timeout_s} s: "
              f"{m}, wanted {want}",
              file=sys.stderr)
        return 1
    # Matching is seen from our side first; give the remote side a moment to see us too
    # before best-effort frames go out.
    time.sleep(0.5)

    header0 = Header(stamp=time_msg(frames[0].stamp_ns), frame_id="endoscope_optical")
    info = CameraInfo(
        header=header0, height=height, width=width, distortion_model="plumb_bob",
        d=[0.0] * 5, k=k, r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p=[k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0],
    )
    w_info.write(info)

    poses: list = []
    chunks: list = []
    def drain() -> int:
        got = 0
        for s in r_pose.take(N=1000):
            if isinstance(s, PoseStamped):
                poses.append((time.monotonic(), s))
                got += 1
        for s in r_chunk.take(N=1000):
            if isinstance(s, MeshChunk):
                chunks.append(s)
                got += 1
        return got

    sent: dict[int, float] = {}  # stamp -> monotonic publish time
    depths_sent = 0
    period = 1.0 / args.rate_hz
    start = time.monotonic()
    late = 0
    for i, (fr, image_msg, depth_msg) in enumerate(messages):
        due = start + i * period
        # Poll the readers while waiting, so that arrival times (latencies) are fine-grained.
        while True:
            drain()
            now = time.monotonic()
            if now >= due:
                break
            time.sleep(min(0.005, due - now))
        if now - due > period:
            late += 1
        if i % 30 == 0 and i > 0:
            w_info.write(info)
        if w_clock is not None:
            w_clock.write(Clock(clock=time_msg(fr.stamp_ns)))
        # Depth first, as a stereo scope's driver would have it ready with the image.
        if depth_msg is not None:
            w_depth.write(depth_msg)
            depths_sent += 1
        w_image.write(image_msg)
        sent[fr.stamp_ns] = time.monotonic()
    publish_s = time.monotonic() - start

    # Let the pipeline finish: stop when nothing new came for settle_s (after at least one
    # pose), or at timeout_s.
    end_deadline = time.monotonic() + args.timeout_s
    last_new = time.monotonic()
    while time.monotonic() < end_deadline:
        if drain():
            last_new = time.monotonic()
        elif time.monotonic() - last_new > args.settle_s and poses:
            break
        time.sleep(0.05)
    drain()

    # ---- poses
    matched_stamps = [s for _, s in poses if stamp_ns_of(s.header) in sent]
    unmatched = [stamp_ns_of(s.header) for _, s in poses if stamp_ns_of(s.header) not in sent]
    latencies_ms = sorted((t - sent[stamp_ns_of(s.header)]) * 1e3 for t, s in poses
                          if stamp_ns_of(s.header) in sent)
    stamps = [stamp_ns_of(s.header) for _, s in poses]
    order = {ns: i for i, ns in enumerate(sorted(sent))}
    report.update({
        "images_sent": len(sent),
        "depths_sent": depths_sent,
        "publish_s": round(publish_s, 3),
        "publish_rate_hz": round(len(sent) / publish_s, 2) if publish_s > 0 else None,
        "late_frames": late,
        "poses_received": len(poses),
        "poses_distinct_stamps": len(set(stamps)),
        "poses_stamp_matched": len(matched_stamps),
        "poses_stamp_unmatched": unmatched[:10],
        "pose_stamps_increasing": all(a < b for a, b in zip(stamps, stamps[1:])),
        "first_sent_stamp_ns": frames[0].stamp_ns,
        # Which frames (0-based, in publishing order) a pose came back for.
        "pose_frame_indices": sorted(order[ns] for ns in set(stamps) if ns in order),
        "image_to_pose_ms_p50": round(latencies_ms[len(latencies_ms) // 2], 2) if latencies_ms else None,
        "image_to_pose_ms_max": round(latencies_ms[-1], 2) if latencies_ms else None,
    })
    if poses:
        p0 = poses[0][1]
        report["first_pose"] = {
            "stamp_ns": stamp_ns_of(p0.header),
            "frame_id": p0.header.frame_id,
            "position": [p0.pose.position.x, p0.pose.position.y, p0.pose.position.z],
            "orientation_xyzw": [p0.pose.orientation.x, p0.pose.orientation.y,
                                 p0.pose.orientation.z, p0.pose.orientation.w],
        }
        finite = all(math.isfinite(v) for _, s in poses for v in (
            s.pose.position.x, s.pose.position.y, s.pose.position.z, s.pose.orientation.x,
            s.pose.orientation.y, s.pose.orientation.z, s.pose.orientation.w))
        qnorm_err = max(abs(math.sqrt(s.pose.orientation.x ** 2 + s.pose.orientation.y ** 2 +
                                      s.pose.orientation.z ** 2 + s.pose.orientation.w ** 2) - 1.0)
                        for _, s in poses)
        report["poses_finite"] = finite
        report["pose_quaternion_norm_error_max"] = qnorm_err
        report["pose_frame_ids"] = sorted({s.header.frame_id for _, s in poses})
        # Unaligned position error against the ground truth at the same stamp: the map frame
        # is the first camera, which is the GT world here (synth starts at the identity).
        errs = []
        for _, s in poses:
            g = gt.get(stamp_ns_of(s.header))
            if g is not None:
                errs.append(math.dist((s.pose.position.x, s.pose.position.y, s.pose.position.z), g[:3]))
        report["gt_poses_compared"] = len(errs)
        report["gt_position_error_m_max"] = max(errs) if errs else None
        report["gt_position_error_m_mean"] = sum(errs) / len(errs) if errs else None

    # ---- map chunks
    newest: dict[tuple[int, int, int], object] = {}
    bad_index_chunks, max_index_seen, bad_layout, nonfinite, outside = 0, -1, 0, 0, 0
    lo_seen, hi_seen = [math.inf] * 3, [-math.inf] * 3
    triangles_all = 0
    for c in chunks:
        key = (c.chunk_x, c.chunk_y, c.chunk_z)
        if key not in newest or newest[key].version <= c.version:
            newest[key] = c
        nv = len(c.vertices_m) // 3
        if len(c.vertices_m) % 3 or len(c.triangles) % 3 or (c.normals and len(c.normals) != len(c.vertices_m)) \
                or (len(c.colors) and len(c.colors) != len(c.vertices_m)):
            bad_layout += 1
        triangles_all += len(c.triangles) // 3
        if c.triangles:
            # Indices are per chunk: the largest must be below that chunk's vertex count.
            mi = max(c.triangles)
            max_index_seen = max(max_index_seen, mi)
            bad_index_chunks += int(mi >= nv)
        v = np.asarray(c.vertices_m, dtype=np.float64).reshape(-1, 3)
        if v.size:
            fin = np.isfinite(v).all(axis=1)
            nonfinite += int((~fin).sum())
            vf = v[fin]
            if vf.size:
                outside += int(((vf < np.array(box[0])) | (vf > np.array(box[1]))).any(axis=1).sum())
                lo_seen = np.minimum(lo_seen, vf.min(axis=0)).tolist()
                hi_seen = np.maximum(hi_seen, vf.max(axis=0)).tolist()
    total_vertices = sum(len(c.vertices_m) // 3 for c in chunks)
    report.update({
        "chunks_received": len(chunks),
        "chunks_distinct": len(newest),
        "triangles_received": triangles_all,
        "triangles_total": sum(len(c.triangles) // 3 for c in newest.values()),
        "vertices_received": total_vertices,
        "chunks_bad_layout": bad_layout,
        "triangle_indices_valid": bad_index_chunks == 0,
        "chunks_bad_index": bad_index_chunks,
        "triangle_index_max": max_index_seen,
        "vertices_finite": nonfinite == 0,
        "vertices_nonfinite": nonfinite,
        "vertices_outside_box": outside,
        "vertices_in_box": outside == 0 and total_vertices > 0,
        "box_from": box_from,
        "box_min_m": box[0],
        "box_max_m": box[1],
        "vertices_min_m": lo_seen if chunks else None,
        "vertices_max_m": hi_seen if chunks else None,
        "chunk_frame_ids": sorted({c.header.frame_id for c in chunks}),
        "chunk_stamp_ns_min": min((stamp_ns_of(c.header) for c in chunks), default=None),
        "chunk_stamp_ns_max": max((stamp_ns_of(c.header) for c in chunks), default=None),
        "last_sent_stamp_ns": frames[len(messages) - 1].stamp_ns if messages else None,
    })
    print(json.dumps(report), flush=True)
    if not poses and not chunks:
        print("cyclone_peer: received nothing from edam", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
