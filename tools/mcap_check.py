#!/usr/bin/env python3
"""Check an MCAP file the way Foxglove reads it, with the Foxglove `mcap` Python reader (1.6.0)
and `mcap-ros2-support` (0.6.0), which parses each schema's `ros2msg` text (the concatenated
definition, dependencies after `===` separators) to decode the CDR messages.

  mcap_check.py FILE.mcap   Print a JSON summary: header profile and library, whether the
                            summary section has statistics, chunk indexes and message indexes,
                            per channel its message encoding, schema name and encoding, the
                            `MSG:` sections of its schema, the message count in the statistics
                            and how many messages decoded, and the first decoded message's
                            scalar fields (nested ones flattened with dots).
Exits non-zero when the file cannot be read or a message does not decode.

Used by tests/integration/viewers.rs; run with the project venv (.venv/bin/python).
"""

from __future__ import annotations

import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def scalars(value, prefix=''):
    """Scalar fields of a decoded message, flattened (`header.frame_id`); lists as lengths."""
    out = {}
    slots = getattr(value, '__slots__', None)
    if slots is None:
        return out
    for name in slots:
        v = getattr(value, name)
        key = f'{prefix}{name}'
        if isinstance(v, (bool, int, float, str)):
            out[key] = v
        elif isinstance(v, (bytes, bytearray, list, tuple)):
            out[f'{key}.len'] = len(v)
        else:
            out.update(scalars(v, f'{key}.'))
    return out


def main(path: str) -> dict:
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        channels = {}
        counts = {}
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
        for cid, ch in (summary.channels.items() if summary else []):
            schema = summary.schemas.get(ch.schema_id)
            text = schema.data.decode() if schema else ''
            channels[ch.topic] = {
                'message_encoding': ch.message_encoding,
                'schema_name': schema.name if schema else None,
                'schema_encoding': schema.encoding if schema else None,
                'schema_sections': [
                    line[len('MSG: '):] for line in text.splitlines() if line.startswith('MSG: ')
                ],
                'schema_separators': sum(
                    1 for line in text.splitlines() if line == '=' * 80
                ),
                'count': counts.get(cid),
                'decoded': 0,
                'metadata': dict(ch.metadata),
            }
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            c = channels[channel.topic]
            if c['decoded'] == 0:
                c['first'] = scalars(decoded)
            c['decoded'] += 1
        metadata = [m.name for m in reader.iter_metadata()]
        return {
            'profile': header.profile,
            'library': header.library,
            'has_summary': summary is not None,
            'has_statistics': summary is not None and summary.statistics is not None,
            'chunk_indexes': len(summary.chunk_indexes) if summary else 0,
            'message_indexes': sum(
                len(ci.message_index_offsets) for ci in summary.chunk_indexes
            ) if summary else 0,
            'metadata': metadata,
            'channels': channels,
        }


if __name__ == '__main__':
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    print(json.dumps(main(sys.argv[1])))
