"""Building nested Arrow columns from flat numpy arrays, and reading them back flat."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def starts_of(lengths: np.ndarray) -> np.ndarray:
    """(n + 1,) int64: where each of n rows with the given lengths begins, and where the last ends."""
    starts = np.zeros(len(lengths) + 1, np.int64)
    np.cumsum(lengths, out=starts[1:])
    return starts


def offsets_of(lengths: np.ndarray) -> np.ndarray:
    """(n + 1,) int32 offsets of rows with the given lengths, as Arrow's lists hold them."""
    offsets = starts_of(lengths)
    if offsets[-1] > np.iinfo(np.int32).max:
        raise ValueError("a row group holds more than 2**31 list items; use smaller row groups")
    return offsets.astype(np.int32)


def list_array(values: pa.Array | np.ndarray, lengths: np.ndarray, type_: pa.DataType | None = None) -> pa.Array:
    """A list array whose row i holds the next ``lengths[i]`` items of ``values``, none of them null."""
    if isinstance(values, np.ndarray):
        values = pa.array(values, type=type_)
    item = pa.field("item", values.type, nullable=False)
    return pa.ListArray.from_arrays(pa.array(offsets_of(lengths)), values, type=pa.list_(item))


def nested_list_array(values: np.ndarray, inner: np.ndarray, outer: np.ndarray, type_: pa.DataType) -> pa.Array:
    """list<list<type_>>: ``outer[i]`` inner lists in row i, inner list j of ``inner[j]`` items."""
    return list_array(list_array(values, inner, type_), outer)


def items(array: pa.Array | pa.ChunkedArray) -> tuple[pa.Array, np.ndarray]:
    """``(values, starts)`` of a list array: its items, and where each row's begin, (rows + 1,) from 0."""
    if isinstance(array, pa.ChunkedArray):
        array = array.chunk(0) if array.num_chunks == 1 else array.combine_chunks()
    offsets = np.asarray(array.offsets, np.int64)
    return array.values.slice(offsets[0], offsets[-1] - offsets[0]), offsets - offsets[0]


def flat(array: pa.Array) -> tuple[pa.Array, np.ndarray]:
    """``(values, lengths)`` of a list array: its items and how many each row holds."""
    values, starts = items(array)
    return values, np.diff(starts)


def numpy_of(array: pa.Array) -> np.ndarray:
    """A primitive Arrow array as numpy (booleans unpacked)."""
    return array.to_numpy(zero_copy_only=False)


def flat_numpy(array: pa.Array, depth: int = 1) -> tuple[np.ndarray, list[np.ndarray]]:
    """Items of a ``depth``-deep list array as numpy, with the lengths at each level, outermost first."""
    lengths = []
    for _ in range(depth):
        array, level = flat(array)
        lengths.append(level)
    return numpy_of(array), lengths
