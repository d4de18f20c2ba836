"""The few MCAP record primitives fleet parses by hand (little-endian integers, strings, string maps).

Shared by ``fleet.record`` (the fast reader) and ``fleet.repair`` (the salvager of a cut-short file),
with no heavy import, so every `fleet` command can load ``fleet.repair`` for its subcommand cheaply.
"""

from __future__ import annotations

import struct

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError("string past the end of its record")
    return bytes(buf[pos : pos + n]).decode(), pos + n


def _string_map(buf: bytes, pos: int) -> dict[str, str]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end, out = pos + n, {}
    while pos < end:
        k, pos = _string(buf, pos)
        out[k], pos = _string(buf, pos)
    return out
