"""Shard writing and reading: what convert and occlude stand on."""

from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from occsim.datasets.output import ShardWriter, shard_files
from occsim.datasets.scenes import _AHEAD, HEIGHT_COLUMNS, SCENES_SCHEMA, iter_shard
from occsim.occlusion.occlude import GEOMETRY_COLUMNS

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
    written = writer.close({"note": "done"})
    parquet = pq.ParquetFile(tmp_path / "part.parquet")
    assert written.bytes == (tmp_path / "part.parquet").stat().st_size and writer.rows == 48
    assert written.sha256 == hashlib.sha256((tmp_path / "part.parquet").read_bytes()).hexdigest()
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


@pytest.fixture(scope="module")
def scenes_dataset(tmp_path_factory) -> list[str]:
    """Three shards of 40 scenes: three row groups each, the last one short."""
    from occsim.womd.convert import convert
    from tests.factories import small_scenario, write_scenarios

    folder = tmp_path_factory.mktemp("scenes")
    write_scenarios(folder / "in.tfrecord", [small_scenario(i, seed=i) for i in range(120)])
    convert([str(folder / "in.tfrecord")], folder / "out", shard_size=40, workers=1, progress=False)
    return [str(p) for p in shard_files(folder / "out")]


def same_scene(a, b) -> bool:
    return a.scenario_id == b.scenario_id and all(
        np.array_equal(getattr(a.tracks, name), getattr(b.tracks, name), equal_nan=True)
        for name in ("id", "x", "y", "z", "heading", "height", "valid")
    )


@pytest.mark.parametrize("columns", [None, GEOMETRY_COLUMNS])
def test_shards_read_in_turn_with_the_next_read_ahead_give_the_same_scenes(scenes_dataset, columns):
    alone = [scene for shard in scenes_dataset for scene in iter_shard(shard, columns)]
    in_turn = []
    for shard, then in zip(scenes_dataset, [*scenes_dataset[1:], None]):
        in_turn.extend(iter_shard(shard, columns, then))
        assert list(_AHEAD) == ([(then, None if columns is None else tuple(columns))] if then else [])
    assert len(alone) == len(in_turn) == 120
    assert all(same_scene(a, b) for a, b in zip(alone, in_turn))
    # a shard read ahead for a run that went elsewhere is dropped, not served to another shard
    list(iter_shard(scenes_dataset[0], columns, scenes_dataset[2]))
    assert all(same_scene(a, b) for a, b in zip(iter_shard(scenes_dataset[1], columns), alone[40:80]))
    assert not _AHEAD


def test_scenes_read_without_heights_hold_nan_there_and_the_rest_unchanged(scenes_dataset):
    full = list(iter_shard(scenes_dataset[0]))
    plan = list(iter_shard(scenes_dataset[0], [c for c in SCENES_SCHEMA.names if c not in HEIGHT_COLUMNS]))
    for a, b in zip(full, plan, strict=True):
        assert np.isnan(b.tracks.z).all() and np.isnan(b.tracks.height).all()
        assert np.isnan(b.map.points.values[:, 2]).all() and np.isfinite(a.tracks.z).all()
        assert np.array_equal(a.tracks.x, b.tracks.x)
        assert np.array_equal(a.map.points.values[:, :2], b.map.points.values[:, :2])
