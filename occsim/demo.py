"""``occsim demo``: the whole pipeline on generated traffic, for a newcomer's first run.

synth -> convert -> table (the training sets and the paper's sweep p = 0, 0.25, 0.5,
0.75, 1 on held-out scenarios; every row of Table I trained with the tiny model and
scored) -> render (previews, and Scene Informer's predictions at limited observability).
The generated traffic's truth is known, so the table shows what each row can and cannot
infer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from occsim import storage
from occsim.config import RUNS
from occsim.errors import OccsimError


@dataclass
class DemoSummary:
    """Where the demo put things, and how long each stage took (s)."""

    out: str | Path
    """A Path, or a URL in a bucket; so are the others."""
    images: list[str | Path] = field(default_factory=list)
    table: str | Path | None = None
    metrics: str | Path | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    table_seconds: dict[str, float] = field(default_factory=dict)
    """Where the table's time went: making the samples sets, training the rows, scoring them."""

    def describe(self) -> str:
        stages = ", ".join(f"{k.split(':')[0]} {v:.0f} s" for k, v in self.seconds.items())
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in self.table_seconds.items())
        return "\n".join(
            [
                "",
                storage.read_bytes(self.table).decode(),
                f"time per stage: {stages} (the table's: {parts})",
                "images:  " + "\n         ".join(str(p) for p in self.images),
                f"metrics: {self.table} (table), {self.metrics} (JSON)",
            ]
        )


def _stage(summary: DemoSummary, name: str, number: int, total: int):
    print(f"\n[{number}/{total}] {name}", flush=True)
    summary.seconds[name] = time.perf_counter()


def _done(summary: DemoSummary, name: str) -> None:
    summary.seconds[name] = time.perf_counter() - summary.seconds[name]


MARKER = ".occsim-demo"
"""The file that marks a folder as the demo's own, which a later demo may clear."""


def _claim(out: str, overwrite: bool) -> None:
    """Make ``out`` an empty demo folder: one the demo made before is cleared, any other folder must be empty."""
    if storage.is_file(out):
        raise OccsimError(f"{out} is a file; --out takes a folder for the demo")
    if storage.is_dir(out) and storage.names(out):
        if not storage.exists(storage.join(out, MARKER)):
            raise OccsimError(f"{out} holds files the demo did not make; give the demo an empty or new folder")
        if not overwrite:
            raise OccsimError(f"{out} holds an earlier demo; pass overwrite=True to replace it")
        storage.remove_tree(out)
    storage.make_folder(out)
    storage.write_bytes(
        storage.join(out, MARKER), b"made by occsim demo, which replaces this folder when it runs again\n"
    )


def table_options(steps: int) -> dict:
    """How the demo trains each row of its table in ``steps`` steps: the tiny model at batch 8.

    The tiny model learns in a thousand steps at a larger rate than the paper's 1e-4 over 10k:
    at 1200 steps, Scene Informer's observed minADE on the demo's data is 1.28 m at 3e-3 and 1.54
    at 1e-3.
    """
    return dict(
        config="tiny",
        steps=steps,
        batch_size=8,
        grad_accumulation=1,
        lr=3e-3,
        warmup_steps=max(steps // 10, 1),
        checkpoint_every=steps,
    )


def run_demo(
    out: str | Path = "demo",
    scenarios: int = RUNS.demo_scenarios,
    steps: int = RUNS.demo_steps,
    times: int = 2,
    workers: int | None = None,
    overwrite: bool = True,
    progress: bool = True,
) -> DemoSummary:
    """Run every stage into the folder ``out`` (or a bucket prefix) and return where the results are.

    Each scenario gives samples from every ego at ``times`` times drawn in 10..50.
    """
    from occsim.model.pipeline import evaluate
    from occsim.model.table import build_table, sweep_set
    from occsim.render import render_dataset
    from occsim.synth import synthesize
    from occsim.womd.convert import convert

    out = storage.location(out)
    _claim(out, overwrite)
    summary = DemoSummary(storage.as_path(out))

    def at(*names: str) -> str:
        return storage.join(out, "/".join(names))

    total = 4
    name = "synth: generated WOMD-format traffic"
    _stage(summary, name, 1, total)
    synthesize(at("womd"), scenarios, shards=2, seed=0, workers=workers or 2, progress=progress)
    _done(summary, name)

    name = "convert: TFRecords to scenes"
    _stage(summary, name, 2, total)
    convert([at("womd")], at("scenes"), shard_size=scenarios // 4 or 1, workers=workers, progress=progress)
    _done(summary, name)

    name = f"table: every row of Table I, the tiny model, {steps} steps each"
    _stage(summary, name, 3, total)
    options = dict(times=(f"random:{times}",), workers=workers, progress=progress, **table_options(steps))
    table = build_table(at("scenes"), at("table"), **options)
    summary.table, summary.metrics = table.table, table.metrics
    summary.images.append(table.plot)
    _done(summary, name)
    for part in ("samples", "train", "eval"):
        summary.table_seconds[part] = sum(v for k, v in table.seconds.items() if k.split()[0] == part)

    name = "render: previews"
    _stage(summary, name, 4, total)
    limited, run = at("table", "samples", sweep_set(1.0)), at("table", "runs", "scene-informer")
    predictions = storage.join(run, "predictions")
    evaluate(run, [limited], save_predictions=predictions, progress=progress)
    summary.images += [
        render_dataset(at("scenes"), at("images", "scene.png")),
        render_dataset(limited, at("images", "sample-limited.png")),
        render_dataset(at("scenes"), at("images", "observability.png"), compare=True),
        render_dataset(at("table", "samples", sweep_set(0.5)), at("images", "contact-sheet.png"), grid=9, dpi=80),
        render_dataset(
            limited,
            at("images", "predictions-limited.png"),
            predictions=storage.join(predictions, f"{sweep_set(1.0)}.npz"),
        ),
    ]
    _done(summary, name)
    return summary
