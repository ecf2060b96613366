"""Output folders and shards: safe to interrupt, resume, replace and read.

A run holds its folder's lock, so that two runs never write into one folder. A
shard is written under a temporary name and renamed when complete, so a shard
that is visible is whole. ``--resume`` keeps the shards of an unfinished run
that followed the same plan; ``--overwrite`` removes the files occsim's manifest
or run file lists, and a folder holding anything else is refused. The manifest
records each shard's size and sha256, and readers check them before they trust
a shard.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from occsim.config import STORAGE
from occsim.datasets.manifest import MANIFEST, RUN_FILE, Manifest, differences, file_digest
from occsim.errors import OccsimError, write_failed

LOCK_FILE = ".occsim-lock"
"""Held (``flock``) by the run writing into a folder, so that a second run into it stops at once."""


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[bool]:
    """Hold ``folder``'s lock for the run, or fail at once, naming the process that holds it.

    Yields whether the lock file was made for this run.
    """
    made = not (folder / LOCK_FILE).exists()
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise OccsimError(
                f"{folder} is being written by another run ({holder}); wait for it to end, or write elsewhere"
            ) from None
        os.ftruncate(fd, 0)
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        os.pwrite(fd, f"process {os.getpid()} on {socket.gethostname()}, since {since}\n".encode(), 0)
        yield made
    finally:
        os.close(fd)  # which releases the lock; the file stays, so that no two runs lock different files


def _listed(folder: Path, names: list[str]) -> set[str]:
    """The files of ``folder`` that occsim wrote: its bookkeeping, and the shards its manifest or run file lists."""
    shards: set[str] = set()
    if MANIFEST in names:
        shards |= {s["file"] for s in Manifest.read(folder).shards}
    if RUN_FILE in names:
        shards |= set(_read_run(folder).get("shards", []))
    own = shards | {MANIFEST, RUN_FILE}
    return own | {LOCK_FILE} | {f".{name}.tmp" for name in own}


def _read_run(folder: Path) -> dict:
    try:
        return json.loads((folder / RUN_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise OccsimError(f"{folder / RUN_FILE} is damaged ({exc}); move the folder aside and start again") from None


@contextlib.contextmanager
def claim_output(
    folder: Path, plan: dict, shard_names: list[str], resume: bool, overwrite: bool
) -> Iterator[set[str]]:
    """Hold ``folder`` for a run that follows ``plan`` and writes ``shard_names``; yield the shards already done.

    The folder is locked for the run. Only files occsim wrote are ever removed:
    those its manifest or run file lists. Anything else makes the folder refused,
    even with ``overwrite``.

    Raises:
        OccsimError: ``folder`` is a file, is held by another run, holds files that are
            not occsim's, or holds a dataset and neither flag says what to do with it.
    """
    if resume and overwrite:
        raise OccsimError("--resume and --overwrite contradict each other; pass one")
    if folder.exists() and not folder.is_dir():
        raise OccsimError(f"{folder} is a file; --out takes a folder for the dataset")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OccsimError(f"{folder}: cannot make the folder ({exc.strerror})") from None
    with _locked(folder) as made:
        try:
            done = _prepare(folder, plan, shard_names, resume, overwrite)
        except OccsimError:
            if made:  # a refused folder is left as it was found
                (folder / LOCK_FILE).unlink()
            raise
        yield done


def _prepare(folder: Path, plan: dict, shard_names: list[str], resume: bool, overwrite: bool) -> set[str]:
    names = sorted(p.name for p in folder.iterdir() if p.name != LOCK_FILE)
    foreign = [n for n in names if n not in _listed(folder, names)]
    if foreign:
        raise OccsimError(
            f"{folder} holds files that occsim did not write ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); occsim removes none of them: write the dataset to an empty "
            "or new folder"
        )
    finished = MANIFEST in names
    unfinished = RUN_FILE in names
    if names and not overwrite and not resume:
        state = "a finished dataset" if finished else "an unfinished run"
        hint = "--overwrite to replace it" if finished else "--resume to continue it, or --overwrite to start again"
        raise OccsimError(f"{folder} already holds {state}; pass {hint}")
    if overwrite:
        for name in names:
            (folder / name).unlink()
        names = []
    if resume and names:
        previous = _read_run(folder).get("plan") if unfinished else Manifest.read(folder).plan
        changed = differences(previous, plan)
        if changed:
            raise OccsimError(
                f"{folder} was made with other inputs or options ({'; '.join(changed[:3])}"
                f"{'; ...' if len(changed) > 3 else ''}); resume it with the same command, or pass --overwrite "
                "to start again"
            )
    for name in names:
        if name.endswith(".tmp"):
            (folder / name).unlink()  # a shard or manifest that a stopped run left half-written
    _write_json(folder / RUN_FILE, {"plan": plan, "shards": shard_names})
    if (folder / MANIFEST).exists():
        (folder / MANIFEST).unlink()
    done = set()
    for name in sorted(set(names) & set(shard_names)):
        damage = _damage(folder / name) if name.endswith(".parquet") else None  # others are whole once named
        if damage:
            print(f"note: {damage}; it is made again", file=sys.stderr)
            (folder / name).unlink()
        else:
            done.add(name)
    return done


def _damage(path: Path) -> str | None:
    """Why a kept shard cannot be trusted (an unreadable footer, a page whose CRC fails), or ``None``."""
    try:
        parquet = parquet_file(path)
        with reading(path):
            for group in range(parquet.num_row_groups):
                parquet.read_row_group(group, use_threads=False)
    except OccsimError as exc:
        return str(exc)
    return None


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_failed(path, exc) from None


def finish(folder: Path, manifest: Manifest) -> Path:
    """Write the manifest, which marks the dataset complete, with the run's plan, and drop the run file."""
    run = folder / RUN_FILE
    if run.exists():
        manifest.plan = _read_run(folder)["plan"]
    path = folder / MANIFEST
    _write_json(path, asdict(manifest))
    run.unlink(missing_ok=True)
    return path


def _leaf(schema: pa.Schema, name: str) -> str:
    """The Parquet path of a list column's values (``x.list.element``), which is what an encoding applies to."""
    path, type_ = name, schema.field(name).type
    while pa.types.is_list(type_):
        path, type_ = f"{path}.list.element", type_.value_type
    return path


@dataclass(frozen=True)
class Written:
    """A finished shard: its size and sha256, which the manifest records and readers check."""

    bytes: int
    sha256: str


class ShardWriter:
    """Writes one Parquet shard, row group by row group, under a temporary name.

    ``split_columns`` are stored with Parquet's byte-stream-split encoding, which
    puts each byte of the values together and so lets zstd shrink positions well.
    Every page carries a CRC, which readers check.

    With ``behind``, each row group is encoded and written in a background thread
    while the caller makes the next (Parquet encoding releases the GIL), for
    callers whose own work is mostly Python, as occlude's is.

    ``close()`` renames it into place; a writer dropped without ``close()``
    (an error, a killed process) leaves only the temporary file behind. A write
    that fails (a full disk) raises :class:`OccsimError` naming the shard.
    """

    def __init__(self, path: Path, schema: pa.Schema, split_columns: list[str] = (), behind: bool = False):
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp")
        self.rows = 0
        self._behind = ThreadPoolExecutor(1, thread_name_prefix="occsim-write") if behind else None
        self._pending: Future | None = None
        with self._naming_failures():
            self._writer = pq.ParquetWriter(
                self.tmp,
                schema,
                compression=STORAGE.compression,
                compression_level=STORAGE.compression_level,
                use_dictionary=["scenario_id"] if "scenario_id" in schema.names else False,
                column_encoding={_leaf(schema, name): "BYTE_STREAM_SPLIT" for name in split_columns} or None,
                write_statistics=["scenario_id"] if "scenario_id" in schema.names else False,
                write_page_checksum=True,
            )

    @contextlib.contextmanager
    def _naming_failures(self) -> Iterator[None]:
        try:
            yield
        except OSError as exc:
            raise write_failed(self.path, exc) from None

    def write(self, table: pa.Table) -> None:
        if self._behind is None:
            with self._naming_failures():
                self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        else:
            self._finish_pending()
            self._pending = self._behind.submit(self._writer.write_table, table, row_group_size=max(table.num_rows, 1))
        self.rows += table.num_rows

    def _finish_pending(self) -> None:
        """Wait for the row group being written, and raise what its writing raised."""
        pending, self._pending = self._pending, None
        if pending is not None:
            with self._naming_failures():
                pending.result()

    def close(self, metadata: dict[str, str] | None = None) -> Written:
        """Finish the shard, with ``metadata`` in its footer, and make it visible."""
        self._finish_pending()
        with self._naming_failures():
            if metadata:
                self._writer.add_key_value_metadata(metadata)
            self._writer.close()
            written = Written(self.tmp.stat().st_size, file_digest(self.tmp))
            os.replace(self.tmp, self.path)
        self._stop()
        return written

    def abort(self) -> None:
        with contextlib.suppress(Exception):  # the shard is dropped: why its last write failed matters no more
            self._finish_pending()
        with contextlib.suppress(OSError):
            self._writer.close()
        self.tmp.unlink(missing_ok=True)
        self._stop()

    def _stop(self) -> None:
        if self._behind is not None:
            self._behind.shutdown()


def shard_files(folder: str | os.PathLike) -> list[Path]:
    """The dataset's shards, in order, as its manifest lists them, each checked to have the size it records.

    Raises:
        OccsimError: a shard is missing, or its size is not the one the manifest records
            (cut short, or replaced); the message names it.
    """
    folder = Path(folder)
    manifest = Manifest.read(folder)
    files = []
    for entry in manifest.shards:
        path = folder / entry["file"]
        if not path.exists():
            raise OccsimError(f"{path} is missing: the manifest of {folder} lists it")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise OccsimError(
                f"{path} is damaged: it holds {size} bytes where the manifest records {entry['bytes']}; "
                "make the dataset again"
            )
        _EXPECTED[str(path)] = entry.get("sha256")
        files.append(path)
    return files


_EXPECTED: dict[str, str | None] = {}
"""The sha256 that the manifest records for each shard that :func:`shard_files` listed."""

_VERIFIED: set[tuple[str, int, int, int]] = set()
"""The shards (path, inode, size, mtime) this process has checked against their manifest's digest."""


def verify_shard(path: str | os.PathLike, expected: str | None = None, digest: str | None = None) -> None:
    """Check a shard against the sha256 its manifest records, once per process for a file left unchanged.

    ``expected`` is that sha256; without it, the one :func:`shard_files` found in this process.
    A task that runs in another process (a fork server's worker, a Dask worker) carries it, since
    that process never read the manifest. ``digest`` is the file's sha256 if the caller has it
    already. A dataset made before occsim recorded digests is checked by size alone.

    Raises:
        OccsimError: the shard's bytes are not the ones written; the message names it.
    """
    path = str(path)
    expected = expected or _EXPECTED.get(path)
    if expected is None:
        return
    stat = os.stat(path)
    key = (path, stat.st_ino, stat.st_size, stat.st_mtime_ns)
    if key in _VERIFIED:
        return
    if (digest or file_digest(path)) != expected:
        raise OccsimError(
            f"{path} is damaged: its sha256 is not the one its manifest records; make the dataset again"
        )
    _VERIFIED.add(key)


@contextlib.contextmanager
def reading(path: str | os.PathLike) -> Iterator[None]:
    """Report a shard that Parquet cannot read (cut short, a page whose CRC fails) as an error naming it."""
    try:
        yield
    except (pa.ArrowException, OSError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise OccsimError(f"{path} cannot be read ({reason}); it is damaged, or changed since it was written") from None


def parquet_file(path: str | os.PathLike) -> pq.ParquetFile:
    """A shard whose pages are checked against their CRCs as they are read."""
    with reading(path):
        return pq.ParquetFile(path, page_checksum_verification=True)


def open_shard(path: str | os.PathLike) -> pq.ParquetFile:
    """A shard of a dataset, checked against its manifest's digest, whose pages are checked as they are read."""
    verify_shard(path)
    return parquet_file(path)
