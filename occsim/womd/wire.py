"""Protobuf's wire format, read once for occsim: the compiled field reader the WOMD walk inlines, and its Python face.

``read_varint`` and ``read_field`` are compiled with numba. ``occsim.womd.kernel`` inlines them at every
field of its walk over a Scenario; ``next_field`` calls the same code from Python, for the odd look at a
record that is not a Scenario (a tf.Example, say). A malformed field is refused as protobuf's own parser
refuses it, with the reason (``WIRE_ERRORS``) and the position of the field at fault.

numba's cache keys the kernel's machine code on ``kernel.py`` alone: after a change here, delete the
``*.nbi`` and ``*.nbc`` files under ``occsim/womd/__pycache__`` so that the walk is compiled again.
"""

from __future__ import annotations

import numpy as np
from numba import njit

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5
"""Protobuf's wire types."""

# why a field could not be read (a walk's error codes go on from these, in occsim.womd.kernel)
E_NONE, E_TRUNCATED, E_VARINT, E_GROUP, E_END_GROUP, E_UNDEFINED_WIRE = 0, 1, 2, 3, 4, 5
E_FIELD_NUMBER, E_LONG_KEY, E_LONG_LENGTH = 6, 7, 8
WIRE_ERRORS = {
    E_TRUNCATED: "a field runs past the end of its message",
    E_VARINT: "a varint is longer than 10 bytes",
    E_GROUP: "the record uses protobuf groups, which WOMD's protos do not",
    E_END_GROUP: "a group ends that never started",
    E_UNDEFINED_WIRE: "a field has wire type 6 or 7, which protobuf does not define",
    E_FIELD_NUMBER: "a field number is 0 or above 2^29 - 1, outside what protobuf allows",
    E_LONG_KEY: "a field key is longer than 5 bytes",
    E_LONG_LENGTH: "a length is longer than 5 bytes",
}
_MAX_KEY = 0xFFFFFFFF
"""The largest key protobuf reads: field number 2^29 - 1, wire type 7. A key and a length take at most 5 bytes."""


class WireError(ValueError):
    """The bytes are not a well-formed protobuf message of the expected type."""


@njit(cache=True, inline="always")
def read_varint(data, pos, end):
    """``(value, next position, error)`` of the varint at ``pos``: int64, two's complement, E_NONE when sound.

    Bits past the 64th are dropped, as protobuf drops them; an 11th byte is an error. The loop has
    one exit inside it and is a ``while``: a ``range`` loop or a second exit, inlined at every field,
    made the whole walk three to seven times slower on the real scene.
    """
    if pos < end and data[pos] < 0x80:  # the common case: keys, small lengths and values
        return np.int64(data[pos]), pos + 1, E_NONE
    start = pos
    result = 0
    shift = 0
    while pos < end and shift < 70:
        b = np.int64(data[pos])
        pos += 1
        result |= (b & 0x7F) << (shift & 63)
        shift += 7
        if b < 0x80:
            return result, pos, E_NONE
    return 0, start, E_VARINT if shift == 70 else E_TRUNCATED


@njit(cache=True, inline="always")
def read_field(data, pos, end):
    """The field at ``pos`` of the message that ends at ``end``: ``(number, wire type, a, b, next position)``.

    For a varint ``a`` is its value; otherwise ``data[a:b]`` holds the value.
    On malformed bytes the number is -1, the wire type slot holds the reason (E_*),
    and the position is where the field starts.
    """
    start = pos
    key, pos, error = read_varint(data, pos, end)
    if error != E_NONE:
        return -1, error, 0, 0, start
    if key < 8 or key > _MAX_KEY:
        return -1, E_FIELD_NUMBER, 0, 0, start
    if pos - start > 5:
        return -1, E_LONG_KEY, 0, 0, start
    number, wire = key >> 3, key & 7
    if wire == VARINT:
        value, after, error = read_varint(data, pos, end)
        if error != E_NONE:
            return -1, error, 0, 0, start
        return number, wire, value, after, after
    if wire == LEN:
        n, after, error = read_varint(data, pos, end)
        if error != E_NONE:
            return -1, error, 0, 0, start
        if after - pos > 5:
            return -1, E_LONG_LENGTH, 0, 0, start
        if n > end - after:  # not after + n > end, which a length near 2^63 would overflow
            return -1, E_TRUNCATED, 0, 0, start
        return number, wire, after, after + n, after + n
    if wire == FIXED64:
        if pos + 8 > end:
            return -1, E_TRUNCATED, 0, 0, start
        return number, wire, pos, pos + 8, pos + 8
    if wire == FIXED32:
        if pos + 4 > end:
            return -1, E_TRUNCATED, 0, 0, start
        return number, wire, pos, pos + 4, pos + 4
    return -1, E_GROUP if wire == 3 else E_END_GROUP if wire == 4 else E_UNDEFINED_WIRE, 0, 0, start


def next_field(buf: bytes, pos: int, end: int) -> tuple[int, int, int, int]:
    """``read_field`` from Python: the field at ``pos``, ``(key, a, b, next position)``, of a message that ends at
    ``end`` (at most ``len(buf)``).

    ``key`` is ``field << 3 | wire_type``. For a varint, ``a`` is its value (int64, two's complement) and
    ``b`` the position after it; for the other wire types ``buf[a:b]`` holds the value (the payload, for LEN).

    Raises:
        WireError: the field is malformed, with the reason and where it starts.
    """
    if not 0 <= pos <= end <= len(buf):
        raise ValueError(f"no field at {pos} of a message that ends at {end}, in {len(buf)} bytes")
    number, wire, a, b, after = read_field(np.frombuffer(buf, np.uint8), pos, end)
    if number < 0:
        raise WireError(f"{WIRE_ERRORS[wire]} (at byte {after})")
    return number << 3 | wire, a, b, after
