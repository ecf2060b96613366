"""Output folders and shards: safe to interrupt, resume and replace.

A shard is written under a temporary name and renamed when complete, so a
shard that is visible is whole. ``--resume`` keeps the shards of an unfinished
run that followed the same plan; ``--overwrite`` removes occsim's own files
only, and a folder holding anything else is refused.
"""

from __future__ import annotations

import contextlib
import json
import os
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from occsim.config import STORAGE
from occsim.datasets.manifest import MANIFEST, RUN_FILE, Manifest
from occsim.errors import OccsimError

SHARD_SUFFIX = ".parquet"


def _ours(name: str) -> bool:
    return name in (MANIFEST, RUN_FILE) or name.endswith(SHARD_SUFFIX) or name.endswith(".tmp")


def prepare_output(folder: Path, plan: dict, shard_names: list[str], resume: bool, overwrite: bool) -> set[str]:
    """Make ``folder`` ready for a run that follows ``plan``; return the shards already done.

    Raises:
        OccsimError: the folder holds a dataset or other files and neither flag says what to do.
    """
    if resume and overwrite:
        raise OccsimError("--resume and --overwrite contradict each other; pass one")
    folder.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in folder.iterdir())
    foreign = [n for n in names if not _ours(n)]
    if foreign:
        raise OccsimError(
            f"{folder} holds files that are not occsim's ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); write the dataset to an empty or new folder"
        )
    finished = MANIFEST in names
    unfinished = RUN_FILE in names
    if names and not overwrite and not resume:
        state = "a finished dataset" if finished else "an unfinished run" if unfinished else "occsim shards"
        hint = "--overwrite to replace it" if finished else "--resume to continue it, or --overwrite to start again"
        raise OccsimError(f"{folder} already holds {state}; pass {hint}")
    if overwrite:
        for name in names:
            (folder / name).unlink()
        names = []
    if resume and names:
        if unfinished:
            previous = json.loads((folder / RUN_FILE).read_text())
        elif finished:
            previous = Manifest.read(folder).plan
        else:
            raise OccsimError(f"{folder} holds shards but no record of the run that made them; pass --overwrite")
        if previous != plan:
            raise OccsimError(
                f"{folder} was started with other inputs or options; resume it with the same command, "
                "or pass --overwrite to start again"
            )
    for name in names:
        if name.endswith(".tmp"):
            (folder / name).unlink()  # a shard or manifest that a stopped run left half-written
    write_plan(folder, plan)
    if (folder / MANIFEST).exists():
        (folder / MANIFEST).unlink()
    done = {n for n in names if n in set(shard_names)}
    return done


def write_plan(folder: Path, plan: dict) -> None:
    tmp = folder / f"{RUN_FILE}.tmp"
    tmp.write_text(json.dumps(plan, indent=2) + "\n")
    os.replace(tmp, folder / RUN_FILE)


def finish(folder: Path, manifest: Manifest) -> Path:
    """Write the manifest, which marks the dataset complete, with the run's plan, and drop the run file."""
    run = folder / RUN_FILE
    if run.exists():
        manifest.plan = json.loads(run.read_text())
    path = manifest.write(folder)
    run.unlink(missing_ok=True)
    return path


def _leaf(schema: pa.Schema, name: str) -> str:
    """The Parquet path of a list column's values (``x.list.element``), which is what an encoding applies to."""
    path, type_ = name, schema.field(name).type
    while pa.types.is_list(type_):
        path, type_ = f"{path}.list.element", type_.value_type
    return path


class ShardWriter:
    """Writes one Parquet shard, row group by row group, under a temporary name.

    ``split_columns`` are stored with Parquet's byte-stream-split encoding, which
    puts each byte of the values together and so lets zstd shrink positions well.

    With ``behind``, each row group is encoded and written in a background thread
    while the caller makes the next (Parquet encoding releases the GIL), for
    callers whose own work is mostly Python, as occlude's is.

    ``close()`` renames it into place; a writer dropped without ``close()``
    (an error, a killed process) leaves only the temporary file behind.
    """

    def __init__(self, path: Path, schema: pa.Schema, split_columns: list[str] = (), behind: bool = False):
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp")
        self.rows = 0
        self._behind = ThreadPoolExecutor(1, thread_name_prefix="occsim-write") if behind else None
        self._pending: Future | None = None
        self._writer = pq.ParquetWriter(
            self.tmp,
            schema,
            compression=STORAGE.compression,
            compression_level=STORAGE.compression_level,
            use_dictionary=["scenario_id"] if "scenario_id" in schema.names else False,
            column_encoding={_leaf(schema, name): "BYTE_STREAM_SPLIT" for name in split_columns} or None,
            write_statistics=["scenario_id"] if "scenario_id" in schema.names else False,
        )

    def write(self, table: pa.Table) -> None:
        if self._behind is None:
            self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        else:
            self._finish_pending()
            self._pending = self._behind.submit(self._writer.write_table, table, row_group_size=max(table.num_rows, 1))
        self.rows += table.num_rows

    def _finish_pending(self) -> None:
        """Wait for the row group being written, and raise what its writing raised."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self, metadata: dict[str, str] | None = None) -> int:
        """Finish the shard, with ``metadata`` in its footer, and make it visible; return its size in bytes."""
        self._finish_pending()
        if metadata:
            self._writer.add_key_value_metadata(metadata)
        self._writer.close()
        os.replace(self.tmp, self.path)
        self._stop()
        return self.path.stat().st_size

    def abort(self) -> None:
        with contextlib.suppress(Exception):  # the shard is dropped: why its last write failed matters no more
            self._finish_pending()
        self._writer.close()
        self.tmp.unlink(missing_ok=True)
        self._stop()

    def _stop(self) -> None:
        if self._behind is not None:
            self._behind.shutdown()


def shard_files(folder: str | os.PathLike) -> list[Path]:
    """The dataset's shards, in order, as its manifest lists them."""
    folder = Path(folder)
    manifest = Manifest.read(folder)
    files = [folder / s["file"] for s in manifest.shards]
    missing = [f.name for f in files if not f.exists()]
    if missing:
        raise OccsimError(f"{folder} is missing shards its manifest lists: {', '.join(missing[:3])}")
    return files
