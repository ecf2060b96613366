"""Shard writing and reading: what convert and occlude stand on."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from occsim.datasets.output import ShardWriter

SCHEMA = pa.schema([("scenario_id", pa.string()), ("value", pa.int64())])


def table(first: int, rows: int) -> pa.Table:
    return pa.table(
        {"scenario_id": [f"{i:016x}" for i in range(first, first + rows)], "value": range(first, first + rows)},
        schema=SCHEMA,
    )


@pytest.mark.parametrize("behind", [False, True])
def test_a_shard_appears_whole_only_when_closed(tmp_path, behind):
    writer = ShardWriter(tmp_path / "part.parquet", SCHEMA, behind=behind)
    for first in (0, 16, 32):
        writer.write(table(first, 16))
    assert not (tmp_path / "part.parquet").exists()
    size = writer.close({"note": "done"})
    parquet = pq.ParquetFile(tmp_path / "part.parquet")
    assert size == (tmp_path / "part.parquet").stat().st_size and writer.rows == 48
    assert parquet.read().column("value").to_pylist() == list(range(48)) and parquet.num_row_groups == 3
    assert parquet.metadata.metadata[b"note"] == b"done"
    assert [p.name for p in tmp_path.iterdir()] == ["part.parquet"]


def test_a_failed_write_behind_is_raised_and_abort_leaves_nothing(tmp_path):
    writer = ShardWriter(tmp_path / "part.parquet", SCHEMA, behind=True)
    writer.write(table(0, 16))
    writer.write(pa.table({"other": [1, 2]}))  # not the shard's schema: fails in the background
    with pytest.raises(ValueError, match="schema"):
        writer.close()
    writer.abort()
    assert list(tmp_path.iterdir()) == []
