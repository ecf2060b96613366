"""The ``occsim`` command line: a thin typer layer over the library.

Each command parses its options and calls one library function with the same
names, so everything here works from Python too. Heavy imports (pyarrow,
shapely, TensorFlow) happen inside the commands, so ``occsim --help`` answers
at once.
"""

from __future__ import annotations

import json
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from occsim.config import STORAGE

app = typer.Typer(
    name="occsim",
    help="Occlusion-aware datasets from the Waymo Open Motion Dataset, "
    "and the Scene Informer model that learns from them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


class OnError(StrEnum):
    """What ``convert`` does at a bad record."""

    fail = "fail"
    skip = "skip"


Workers = Annotated[
    int | None, typer.Option("--workers", "-w", min=1, help="Local worker processes (default: all cores).")
]
Resume = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run with the same inputs and options.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace the dataset already in the output folder.")]


def _fail(message: str, code: int = 1) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _run(fn, *args, **kwargs):
    """Call a library function; report a user error in one line instead of a traceback."""
    from occsim.errors import OccsimError

    try:
        return fn(*args, **kwargs)
    except OccsimError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        _fail("interrupted; finished shards are kept, and the same command with --resume continues", 130)


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


@app.command()
def convert(
    inputs: Annotated[list[str], typer.Argument(help="Scenario TFRecord files, globs or folders (plain or GZIP).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the scenes dataset to write.")],
    shard_size: Annotated[int, typer.Option(min=1, help="Scenarios per Parquet shard.")] = STORAGE.scenes_per_shard,
    workers: Workers = None,
    limit: Annotated[int | None, typer.Option(min=1, help="Convert at most N scenarios.")] = None,
    resume: Resume = False,
    overwrite: Overwrite = False,
    on_error: Annotated[
        OnError, typer.Option(help="At a bad record: stop (fail) or count it and go on (skip).")
    ] = OnError.fail,
):
    """Convert WOMD Scenario TFRecords into a sharded Parquet scenes dataset, one row per scenario."""
    from occsim.convert import convert as run

    summary = _run(
        run,
        inputs,
        out,
        shard_size=shard_size,
        workers=workers,
        limit=limit,
        resume=resume,
        overwrite=overwrite,
        on_error=on_error.value,
    )
    t = summary.tally
    rate = t.scenarios / summary.seconds if summary.seconds else 0.0
    lines = [
        f"wrote {out}: {t.scenarios} scenarios in {summary.shards} shards"
        + (f" ({summary.shards_resumed} kept from the interrupted run)" if summary.shards_resumed else ""),
        f"  tracks        {t.tracks} (" + ", ".join(f"{k} {v}" for k, v in t.tracks_by_type.items() if v) + ")",
        f"  map features  {t.map_features} ("
        + ", ".join(f"{k} {v}" for k, v in t.map_features_by_kind.items() if v)
        + ")",
        f"  bytes         {_size(t.bytes_in)} in, {_size(summary.bytes_out)} out"
        + (f" ({summary.bytes_out / t.bytes_in:.2f}x)" if t.bytes_in else ""),
        f"  time          {summary.seconds:.1f} s ({rate:.0f} scenarios/s)",
    ]
    odd = {
        "without map features": t.no_map,
        "with track gaps": t.track_gaps,
        "with the SDC invalid at the current step": t.sdc_invalid_at_current,
    }
    notes = [f"{v} {k}" for k, v in odd.items() if v]
    if t.single_point_polylines:
        notes.append(f"{t.single_point_polylines} single-point polylines")
    if notes:
        lines.append("  converted as they are: scenarios " + "; ".join(notes))
    if t.skipped:
        lines.append(f"  skipped       {len(t.skipped)} records:")
        lines += [f"    {s['path']}, record {s['record']}: {s['reason']}" for s in t.skipped[:20]]
        if len(t.skipped) > 20:
            lines.append(f"    ... and {len(t.skipped) - 20} more (listed in the manifest)")
    typer.echo("\n".join(lines))


@app.command()
def info(
    dataset: Annotated[Path, typer.Argument(help="An occsim dataset folder (scenes or samples).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    ids: Annotated[bool, typer.Option("--ids", help="List the scenario ids, one per line.")] = False,
):
    """Counts, schema version and provenance of a dataset."""
    from occsim.info import dataset_info, format_info, scenario_ids

    if ids:
        typer.echo("\n".join(_run(scenario_ids, dataset)))
        return
    facts = _run(dataset_info, dataset)
    typer.echo(json.dumps(facts, indent=2) if as_json else format_info(facts))


def main() -> None:
    """Entry point of the ``occsim`` console script."""
    app(prog_name="occsim")


if __name__ == "__main__":
    sys.exit(main())
