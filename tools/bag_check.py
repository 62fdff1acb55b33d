#!/usr/bin/env python3
"""Check edam's rosbag2 files against an independent implementation (rosbags 0.11.9).

  bag_check.py read BAG     Open BAG (a rosbag2 folder, .mcap or .db3) twice: with
                            rosbags.highlevel.AnyReader, which builds its types from the message
                            definitions stored in the bag (so it checks edam's MCAP schemas), and
                            with rosbags.rosbag2.Reader plus the Jazzy type store and edam_msgs.
                            Deserializes every message with both, requires the two to agree and
                            prints a JSON summary: topics, counts, times and every message as a
                            JSON object in the field layout of edam's serde structs (uint8
                            arrays over 256 bytes as {"len": n, "crc32": c}).
  bag_check.py write OUT    Write two bags with rosbags.rosbag2.Writer, OUT/sqlite (storage
                            sqlite3, metadata version 9) and OUT/mcap (storage mcap, version 8),
                            with the same fixed messages, and print them as JSON.

Used by tests/integration/bag.rs; run with the project venv (.venv/bin/python).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import zlib
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ROOT = Path(__file__).resolve().parent.parent

# uint8[] fields longer than this are summarised as {len, crc32}.
BYTES_IN_FULL = 256


def typestore():
    """Jazzy's standard types plus edam_msgs from msgs/msg."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted((ROOT / 'msgs' / 'msg').glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'edam_msgs/msg/{path.stem}'))
    store.register(types)
    return store


def to_json(value, fielddefs):
    """A rosbags message as plain JSON values: its wire fields (not its constants), named as in
    the .msg files."""
    if dataclasses.is_dataclass(value):
        _, fields = fielddefs[value.__msgtype__]
        return {name: to_json(getattr(value, name), fielddefs) for name, _ in fields}
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint8 and value.size > BYTES_IN_FULL:
            # Large byte arrays (image data) as length and CRC-32, to keep the JSON small.
            return {'len': int(value.size), 'crc32': zlib.crc32(value.tobytes())}
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [to_json(v, fielddefs) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def read(bag: Path) -> dict:
    messages = []
    topics = {}
    with AnyReader([bag]) as reader:
        for conn in reader.connections:
            topics.setdefault(conn.topic, {'type': conn.msgtype, 'count': 0})
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            messages.append(
                {
                    'topic': conn.topic,
                    'log_time_ns': timestamp,
                    'msg': to_json(msg, reader.typestore.fielddefs),
                }
            )
            topics[conn.topic]['count'] += 1
        start, end = reader.start_time, reader.end_time
    # Second opinion: the plain rosbag2 reader with rosbags' own Jazzy definitions, which do
    # not come from the bag.
    if bag.is_dir():
        store = typestore()
        plain = []
        with Reader(bag) as reader:
            qos = {c.topic: len(c.ext.offered_qos_profiles) for c in reader.connections}
            for conn, timestamp, raw in reader.messages():
                msg = store.deserialize_cdr(raw, conn.msgtype)
                plain.append(
                    {
                        'topic': conn.topic,
                        'log_time_ns': timestamp,
                        'msg': to_json(msg, store.fielddefs),
                    }
                )
        key = lambda m: (m['log_time_ns'], m['topic'])  # noqa: E731
        for a, b in zip(sorted(plain, key=key), sorted(messages, key=key), strict=True):
            if a != b:
                sys.exit(
                    f'{a["topic"]} at {a["log_time_ns"]}: AnyReader (the definitions in the bag) '
                    f'decodes {json.dumps(b["msg"])[:2000]}, Reader (rosbags\' Jazzy store) '
                    f'{json.dumps(a["msg"])[:2000]}'
                )
        for name, n in qos.items():
            topics[name]['qos_profiles'] = n
    return {
        'topics': topics,
        'message_count': len(messages),
        'start_time_ns': start,
        # rosbags reports one past the last message.
        'end_time_ns': end - 1 if messages else None,
        'messages': messages,
    }


def header(sec: int, nanosec: int, frame_id: str) -> dict:
    return {'stamp': {'sec': sec, 'nanosec': nanosec}, 'frame_id': frame_id}


def samples() -> list[tuple[str, str, int, dict]]:
    """(topic, type, log time ns, message) for the bags rosbags writes."""
    out = []
    t0 = 1_700_000_000_000_000_000
    for i in range(6):
        t = t0 + i * 33_333_333
        sec, nanosec = divmod(t, 1_000_000_000)
        width, height = 4, 3
        out.append(
            (
                '/endoscope/image_raw',
                'sensor_msgs/msg/Image',
                t,
                {
                    'header': header(sec, nanosec, 'endoscope_optical'),
                    'height': height,
                    'width': width,
                    'encoding': 'rgb8',
                    'is_bigendian': 0,
                    'step': width * 3,
                    'data': [(i * 7 + k) % 256 for k in range(width * height * 3)],
                },
            )
        )
        out.append(
            (
                '/edam/pose',
                'geometry_msgs/msg/PoseStamped',
                t + 1000,
                {
                    'header': header(sec, nanosec, 'map'),
                    'pose': {
                        'position': {'x': 0.001 * i, 'y': -0.5, 'z': 0.25 + i},
                        'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0},
                    },
                },
            )
        )
    out.append(
        (
            '/endoscope/camera_info',
            'sensor_msgs/msg/CameraInfo',
            t0,
            {
                'header': header(t0 // 1_000_000_000, 0, 'endoscope_optical'),
                'height': 3,
                'width': 4,
                'distortion_model': 'plumb_bob',
                'd': [0.0, 0.0, 0.0, 0.0, 0.0],
                'k': [2.0, 0.0, 1.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0],
                'r': [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                'p': [2.0, 0.0, 1.5, 0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                'binning_x': 0,
                'binning_y': 0,
                'roi': {
                    'x_offset': 0,
                    'y_offset': 0,
                    'height': 0,
                    'width': 0,
                    'do_rectify': False,
                },
            },
        )
    )
    return out


def build(store, typename: str, value):
    _, fields = store.fielddefs[typename]
    kwargs = {}
    for name, (kind, rest) in fields:
        v = value[name]
        if kind.name == 'NAME':
            kwargs[name] = build(store, rest, v)
        elif kind.name in ('ARRAY', 'SEQUENCE'):
            (sub_kind, sub_rest), _ = rest
            if sub_kind.name == 'BASE':
                dtypes = {'uint8': np.uint8, 'float64': np.float64, 'float32': np.float32}
                dtype = dtypes[sub_rest[0]]
                kwargs[name] = np.array(v, dtype=dtype)
            else:
                kwargs[name] = [build(store, sub_rest, x) for x in v]
        else:
            kwargs[name] = v
    return store.types[typename](**kwargs)


def write(out: Path) -> dict:
    store = typestore()
    latched = Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        QosTime(0, 0),
        QosTime(0, 0),
        QosLiveliness.AUTOMATIC,
        QosTime(0, 0),
        False,
    )
    written = {}
    bags = (('sqlite', StoragePlugin.SQLITE3, 9), ('mcap', StoragePlugin.MCAP, 8))
    for name, plugin, version in bags:
        path = out / name
        with Writer(path, version=version, storage_plugin=plugin) as writer:
            conns = {}
            for topic, typename, _, _ in samples():
                if topic not in conns:
                    qos = [latched] if topic.endswith('camera_info') else []
                    conns[topic] = writer.add_connection(
                        topic, typename, typestore=store, offered_qos_profiles=qos
                    )
            for topic, typename, t, value in sorted(samples(), key=lambda s: s[2]):
                data = store.serialize_cdr(build(store, typename, value), typename)
                writer.write(conns[topic], t, data)
        files = sorted(p.name for p in path.iterdir() if p.name != 'metadata.yaml')
        written[name] = {'path': str(path), 'files': files, 'version': version}
    return {
        'bags': written,
        'messages': [
            {'topic': topic, 'type': typename, 'log_time_ns': t, 'msg': value}
            for topic, typename, t, value in samples()
        ],
    }


def main() -> int:
    if len(sys.argv) != 3 or sys.argv[1] not in ('read', 'write'):
        print(__doc__, file=sys.stderr)
        return 2
    path = Path(sys.argv[2])
    result = read(path) if sys.argv[1] == 'read' else write(path)
    json.dump(result, sys.stdout)
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
