"""A minimal protobuf wire-format reader, with a batched decoder for repeated records.

WOMD scenarios hold thousands of small repeated messages (object states, map
points, lane signal states). Decoding them one by one in Python costs several
times what the C protobuf parser spends on the whole record, so occsim reads
them in two phases: a Python walk over the few hundred structural fields that
collects the byte spans of the repeated records, then :func:`decode_records`,
which decodes all records of one message type at once with numpy. Records of
one length almost always share one field layout; the layout of the first is
learnt and checked against all the others, and any record that differs is
decoded field by field.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5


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


def signed(value: int) -> int:
    """Two's-complement reading of a varint that holds an int32 or int64."""
    return value - (1 << 64) if value >= 1 << 63 else value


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


def iter_fields(buf: bytes, pos: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """Yield ``(field, wire_type, a, b)`` for each field of the message in ``buf[pos:end]``."""
    while pos < end:
        key, a, b, pos = next_field(buf, pos, end)
        yield key >> 3, key & 7, a, b
    if pos != end:
        raise WireError("a field runs past the end of its message")


def run_length(buf: bytes, first: int, header: bytes, stride: int, end: int) -> int:
    """Count the fields of ``stride`` bytes that start at ``first`` with the same ``header``.

    Consecutive repeated fields with one key and one length each start
    ``stride`` bytes after the previous one, so their headers are checked with
    C-speed slicing rather than a Python step per field.
    """
    limit = (end - first) // stride
    count = limit
    for j, byte in enumerate(header):
        column = buf[first + j : first + limit * stride : stride]
        count = min(count, len(column) - len(column.lstrip(bytes([byte]))))
        if count <= 1:
            return max(count, 1)
    return count


def packed_varints(buf: bytes, start: int, end: int) -> list[int]:
    """The signed values of a packed repeated int32/int64 field."""
    values = []
    pos = start
    while pos < end:
        value, pos = read_varint(buf, pos)
        values.append(signed(value))
    return values


def _varint_size(value: int) -> int:
    size = 1
    while value >= 0x80:
        value >>= 7
        size += 1
    return size


def encode_varint(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


@dataclass(frozen=True)
class Field:
    """One scalar field of a record type: its name and how it is encoded.

    ``kind`` is ``"f64"`` (double), ``"f32"`` (float), ``"int"`` (int32/int64
    varint), ``"enum"`` or ``"bool"``, or ``"records"`` for a repeated message
    field whose records are not decoded here but returned as byte spans, to be
    decoded in turn; ``nested`` maps the fields of a nested message (such as a
    ``MapPoint``) that the record holds once.
    """

    name: str
    kind: str
    nested: dict[int, Field] | None = None


_DTYPES = {"f64": np.float64, "f32": np.float32, "int": np.int64, "enum": np.int64, "bool": np.bool_}
_WIRE = {"f64": FIXED64, "f32": FIXED32, "int": VARINT, "enum": VARINT, "bool": VARINT}


def _leaves(layout: dict[int, Field], prefix: str = "") -> Iterator[tuple[str, str]]:
    for spec in layout.values():
        if spec.kind == "records":
            continue
        if spec.nested is not None:
            yield from _leaves(spec.nested, prefix + spec.name + ".")
        else:
            yield prefix + spec.name, spec.kind


def _decode_one(buf: bytes, start: int, end: int, layout: dict[int, Field], out: dict, row: int, prefix: str = ""):
    """Decode one record field by field into row ``row`` of ``out``."""
    for field, wire, a, b in iter_fields(buf, start, end):
        spec = layout.get(field)
        if spec is None:
            continue
        name = prefix + spec.name
        if spec.kind == "records":
            if wire != LEN:
                raise WireError(f"field {name} has wire type {wire}, expected a message")
            out[name].append((row, a, b - a))
            continue
        if spec.nested is not None:
            if wire != LEN:
                raise WireError(f"field {name} has wire type {wire}, expected a message")
            _decode_one(buf, a, b, spec.nested, out, row, name + ".")
            continue
        if wire != _WIRE[spec.kind]:
            raise WireError(f"field {name} has wire type {wire}, expected {_WIRE[spec.kind]}")
        if spec.kind == "f64":
            out[name][row] = np.frombuffer(buf, "<f8", 1, a)[0]
        elif spec.kind == "f32":
            out[name][row] = np.frombuffer(buf, "<f4", 1, a)[0]
        else:
            out[name][row] = signed(a)


def _learn(buf: bytes, start: int, end: int, layout: dict[int, Field], prefix: str = "") -> list[tuple]:
    """The byte layout of one record: ``(offset, key_bytes, name, kind, width)`` per field.

    Offsets are relative to the record's start. Nested messages contribute their
    header (key and length) as checked bytes, and their fields as leaves.
    """
    steps = []
    for field, wire, a, b in iter_fields(buf, start, end):
        spec = layout.get(field)
        key = encode_varint(field << 3 | wire)
        if spec is None:
            return []  # an unknown field: leave such records to the field-by-field path
        name = prefix + spec.name
        if spec.kind == "records":
            header = key + encode_varint(b - a)
            steps.append((a - len(header) - start, header, name, "records", b - a))
            continue
        if spec.nested is not None:
            header = key + encode_varint(b - a)
            steps.append((a - len(header) - start, header, None, None, 0))
            inner = _learn(buf, a, b, spec.nested, name + ".")
            if not inner and b > a:
                return []
            steps.extend((off + a - start, k, n, kind, w) for off, k, n, kind, w in inner)
            continue
        if wire != _WIRE[spec.kind]:
            raise WireError(f"field {name} has wire type {wire}, expected {_WIRE[spec.kind]}")
        value_start = a if wire != VARINT else b - _varint_size(a)
        steps.append((value_start - len(key) - start, key, name, spec.kind, b - value_start))
    return steps


def _matches(records: np.ndarray, steps: list[tuple]) -> np.ndarray:
    """(n,) bool: which records of a (n, length) byte matrix follow the learnt layout.

    The key bytes must match at every field's offset, and a varint must have
    the same width (continuation bits on all bytes but its last).
    """
    key_at, key_value, more_at, last_at = [], [], [], []
    for off, key, _, kind, width in steps:
        key_at.extend(range(off, off + len(key)))
        key_value.extend(key)
        if kind in ("int", "enum", "bool"):
            at = off + len(key)
            more_at.extend(range(at, at + width - 1))
            last_at.append(at + width - 1)
    good = (records[:, key_at] == np.asarray(key_value, np.uint8)).all(axis=1)
    if more_at:
        good &= (records[:, more_at] >= 0x80).all(axis=1)
    if last_at:
        good &= (records[:, last_at] < 0x80).all(axis=1)
    return good


MAX_LAYOUTS = 8
"""Layouts learnt per record length before the rest are decoded field by field."""
FEW = 4
"""Groups of fewer records than this are decoded field by field: learning a layout costs more."""


def decode_records(
    buf: bytes, starts: np.ndarray, lengths: np.ndarray, layout: dict[int, Field]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Decode many records of one message type at once.

    Records are grouped by length. Within a group, the layout of the first
    record is learnt and every record that follows it is decoded at once; the
    next record that does not is learnt in turn, up to :data:`MAX_LAYOUTS`
    layouts, and whatever is left is decoded field by field.

    Args:
        buf: the serialized bytes that hold the records.
        starts: (N,) int64 byte offset of each record's payload in ``buf``.
        lengths: (N,) int64 payload length of each record.
        layout: the fields to read; fields not in it are skipped.

    Returns:
        ``values``: one (N,) array per leaf field (nested names joined by "."),
        in record order; a field a record does not hold reads as 0 (proto2's
        default). ``spans``: for each ``"records"`` field, the ``(starts,
        lengths, owners)`` of its sub-records, ordered by owning record.
    """
    n = len(starts)
    values = {name: np.zeros(n, _DTYPES[kind]) for name, kind in _leaves(layout)}
    found = {spec.name: [] for spec in layout.values() if spec.kind == "records"}
    data = np.frombuffer(buf, np.uint8)
    if n and lengths.min() == lengths.max():
        groups = [(int(lengths[0]), np.arange(n))]
    else:
        unique, inverse = np.unique(lengths, return_inverse=True)
        groups = [(length, np.flatnonzero(inverse == g)) for g, length in enumerate(unique.tolist())]
    slow = []
    for length, rows in groups:
        if length == 0:
            continue
        if len(rows) < FEW:
            slow.extend(rows)
            continue
        # one gather of every record of this length: a (rows, length) byte matrix
        records = sliding_window_view(data, length)[starts[rows]]
        pending = np.ones(len(rows), bool)
        for _ in range(MAX_LAYOUTS):
            first = int(np.argmax(pending))
            start = int(starts[rows[first]])
            steps = _learn(buf, start, start + length, layout)
            if not steps:
                slow.append(rows[first])
                pending[first] = False
            else:
                good = pending & _matches(records, steps)
                _extract(
                    records[good] if not good.all() else records,
                    rows[good],
                    starts,
                    steps,
                    values,
                    found,
                    whole=bool(good.all()) and len(rows) == n,
                )
                pending &= ~good
            if not pending.any():
                break
        slow.extend(rows[pending])
    extra = {name: [] for name in found}
    for row in slow:
        s = int(starts[row])
        _decode_one(buf, s, s + int(lengths[row]), layout, values | extra, int(row))
    for name, rows_found in extra.items():
        if rows_found:
            found[name].append(np.asarray(rows_found, np.int64))
    spans = {}
    for name, parts in found.items():
        table = np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)
        table = table[np.lexsort((table[:, 1], table[:, 0]))]
        spans[name] = (table[:, 1], table[:, 2], table[:, 0])
    return values, spans


def _extract(
    matched: np.ndarray,
    rows: np.ndarray,
    starts: np.ndarray,
    steps: list[tuple],
    values: dict,
    found: dict,
    whole: bool,
) -> None:
    """Decode the (k, length) byte matrix of records that follow one learnt layout into ``rows``."""
    target = slice(None) if whole else rows
    fixed = [(name, kind, off + len(key)) for off, key, name, kind, _ in steps if kind in ("f64", "f32")]
    if fixed:
        view = matched.view(
            np.dtype(
                {
                    "names": [name for name, _, _ in fixed],
                    "formats": ["<f8" if kind == "f64" else "<f4" for _, kind, _ in fixed],
                    "offsets": [at for _, _, at in fixed],
                    "itemsize": matched.shape[1],
                }
            )
        )[:, 0]
    for off, key, name, kind, width in steps:
        at = off + len(key)
        if name is None:
            continue
        if kind in ("f64", "f32"):
            values[name][target] = view[name]
        elif kind == "records":
            found[name].append(np.stack([rows, starts[rows] + at, np.full(len(rows), width)], 1))
        elif width == 1:
            values[name][target] = matched[:, at]
        else:
            weights = np.left_shift(np.uint64(1), np.arange(width, dtype=np.uint64) * np.uint64(7))
            raw = (matched[:, at : at + width] & 0x7F).astype(np.uint64)
            values[name][target] = (raw * weights).sum(axis=1).view(np.int64)
