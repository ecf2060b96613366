"""Reading a few protobuf fields in Python: enough to tell what kind of record a file holds.

The decoding of Scenario records is compiled (``occsim.womd.kernel``); this is
for the odd look at a record that is not one (a tf.Example, say).
"""

from __future__ import annotations

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5
"""Protobuf's wire types."""


class WireError(ValueError):
    """The bytes are not a well-formed protobuf message of the expected type."""


def read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    """The unsigned varint at ``pos`` and the position after it."""
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    result = b & 0x7F
    shift = 7
    pos += 1
    while True:
        b = buf[pos]
        result |= (b & 0x7F) << shift
        pos += 1
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise WireError("varint longer than 10 bytes")


def next_field(buf: bytes, pos: int, end: int) -> tuple[int, int, int, int]:
    """Read the field at ``pos``: ``(key, a, b, next_pos)``.

    ``key`` is ``field << 3 | wire_type``. For a varint, ``a`` is its value and
    ``b`` the position after it; for the other wire types ``buf[a:b]`` holds the
    value (the payload, for LEN).
    """
    try:
        key = buf[pos]
        if key < 0x80:
            pos += 1
        else:
            key, pos = read_varint(buf, pos)
        wire = key & 7
        if wire == VARINT:
            b = buf[pos]
            if b < 0x80:
                return key, b, pos + 1, pos + 1
            value, pos = read_varint(buf, pos)
            return key, value, pos, pos
        if wire == LEN:
            n = buf[pos]
            if n < 0x80:
                pos += 1
            else:
                n, pos = read_varint(buf, pos)
            if pos + n > end:
                raise WireError(f"field {key >> 3} runs past the end of its message")
            return key, pos, pos + n, pos + n
        if wire == FIXED64:
            if pos + 8 > end:
                raise WireError(f"field {key >> 3} runs past the end of its message")
            return key, pos, pos + 8, pos + 8
        if wire == FIXED32:
            if pos + 4 > end:
                raise WireError(f"field {key >> 3} runs past the end of its message")
            return key, pos, pos + 4, pos + 4
        raise WireError(f"unsupported wire type {wire} for field {key >> 3}")
    except IndexError:
        raise WireError("the message ends inside a field") from None
