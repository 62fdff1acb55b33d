#!/usr/bin/env python3
"""Write the golden CDR files edam's serialisation is checked against.

An independent implementation (rosbags 0.11.9, pure Python, pinned in tools/requirements.txt)
serializes one fixed sample per wire type from tests/data/cdr/samples.json into
tests/data/cdr/<pkg>__<Type>.cdr (services: <pkg>__srv__<Service>_Request.cdr). The standard
messages come from rosbags' Jazzy type store; edam_msgs are registered from msgs/msg/*.msg and
msgs/srv/*.srv. tests/integration/bag.rs encodes the same samples with edam::msgs::cdr and
compares bytes, so the Rust test needs no Python.

Run from the repository root:  .venv/bin/python tools/make_cdr_golden.py [--check]
With --check nothing is written; the exit status says whether the files are up to date.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / 'tests' / 'data' / 'cdr'

NUMPY_DTYPES = {
    'bool': np.bool_,
    'byte': np.uint8,
    'char': np.uint8,
    'int8': np.int8,
    'uint8': np.uint8,
    'int16': np.int16,
    'uint16': np.uint16,
    'int32': np.int32,
    'uint32': np.uint32,
    'int64': np.int64,
    'uint64': np.uint64,
    'float32': np.float32,
    'float64': np.float64,
}


def edam_types() -> dict:
    """edam_msgs messages and service halves as rosbags type definitions."""
    types: dict = {}
    for path in sorted((ROOT / 'msgs' / 'msg').glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'edam_msgs/msg/{path.stem}'))
    for path in sorted((ROOT / 'msgs' / 'srv').glob('*.srv')):
        request, response = split_srv(path.read_text(), path)
        for half, text in (('Request', request), ('Response', response)):
            if not any(strip_comment(line) for line in text.splitlines()):
                # rosidl gives an empty structure this one placeholder member.
                text = 'uint8 structure_needs_at_least_one_member\n'
            # get_types_from_msg wants a msg-style name; the key is renamed to the srv name
            # (edam_msgs/srv/Name_Request), which is what rosidl calls the type.
            parsed = get_types_from_msg(text, f'edam_msgs/msg/{path.stem}_{half}')
            ((_, definition),) = parsed.items()
            types[f'edam_msgs/srv/{path.stem}_{half}'] = definition
    return types


def strip_comment(line: str) -> str:
    return line.split('#', 1)[0].strip()


def split_srv(text: str, path: Path) -> tuple[str, str]:
    lines = text.splitlines(keepends=True)
    cut = [i for i, line in enumerate(lines) if line.strip() == '---']
    if len(cut) != 1:
        sys.exit(f'{path}: expected exactly one --- line, found {len(cut)}')
    return ''.join(lines[: cut[0]]), ''.join(lines[cut[0] + 1 :])


def build(store, typename: str, value: dict, where: str):
    """A rosbags message object of `typename` from its JSON form."""
    _, fields = store.fielddefs[typename]
    names = [name for name, _ in fields]
    if set(value) != set(names):
        sys.exit(f'{where}: fields {sorted(value)} differ from {typename} fields {names}')
    kwargs = {
        name: convert(store, desc, value[name], f'{where}.{name}') for name, desc in fields
    }
    return store.types[typename](**kwargs)


def convert(store, desc, value, where: str):
    kind, rest = desc
    if kind == Nodetype.BASE:
        return value
    if kind == Nodetype.NAME:
        return build(store, rest, value, where)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        (sub_kind, sub_rest), _count = rest
        if sub_kind == Nodetype.BASE and sub_rest[0] in NUMPY_DTYPES:
            return np.array(value, dtype=NUMPY_DTYPES[sub_rest[0]])
        sub = (sub_kind, sub_rest)
        return [convert(store, sub, v, f'{where}[{i}]') for i, v in enumerate(value)]
    sys.exit(f'{where}: unsupported field kind {kind}')


def golden_name(typename: str) -> str:
    pkg, kind, name = typename.split('/')
    return f'{pkg}__{name}.cdr' if kind == 'msg' else f'{pkg}__{kind}__{name}.cdr'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true', help='compare, do not write')
    args = parser.parse_args()

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(edam_types())
    samples = json.loads((DATA / 'samples.json').read_text())
    stale = []
    for typename, value in samples.items():
        if typename.startswith('_'):
            continue
        msg = build(store, typename, value, typename)
        data = bytes(store.serialize_cdr(msg, typename))
        # The independent decoder must give the sample back, or the sample is not what we think.
        again = store.deserialize_cdr(data, typename)
        if bytes(store.serialize_cdr(again, typename)) != data:
            sys.exit(f'{typename}: rosbags does not round-trip its own bytes')
        path = DATA / golden_name(typename)
        if args.check:
            if not path.exists() or path.read_bytes() != data:
                stale.append(path.name)
        else:
            path.write_bytes(data)
            print(f'{path.relative_to(ROOT)}: {len(data)} bytes')
    if stale:
        print('out of date: ' + ', '.join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
