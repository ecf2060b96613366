"""``occsim demo``: the whole pipeline on generated traffic, for a newcomer's first run.

synth -> convert -> occlude (a training set in the occ. inf. variant, and the
paper's evaluation sweep at p = 0, 0.25, 0.5, 0.75, 1) -> render -> train the
tiny model -> eval. Training and evaluation scenes are generated with
different seeds, so the model is evaluated on traffic it has not seen.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from occsim.errors import OccsimError

SWEEP = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass
class DemoSummary:
    """Where the demo put things, and how long each stage took (s)."""

    out: Path
    images: list[Path] = field(default_factory=list)
    table: Path | None = None
    metrics: Path | None = None
    seconds: dict[str, float] = field(default_factory=dict)


def _stage(summary: DemoSummary, name: str, number: int, total: int):
    print(f"\n[{number}/{total}] {name}", flush=True)
    summary.seconds[name] = time.perf_counter()


def _done(summary: DemoSummary, name: str) -> None:
    summary.seconds[name] = time.perf_counter() - summary.seconds[name]


def run_demo(
    out: str | Path = "demo",
    train_scenarios: int = 240,
    eval_scenarios: int = 60,
    steps: int = 800,
    workers: int | None = None,
    overwrite: bool = True,
    progress: bool = True,
) -> DemoSummary:
    """Run every stage into ``out`` and return where the results are."""
    from occsim.convert import convert
    from occsim.model.pipeline import evaluate, train_on_samples, write_report
    from occsim.observability import OccludeConfig
    from occsim.occlude import occlude
    from occsim.render import render_dataset
    from occsim.synth import synthesize

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OccsimError(f"{out} is not empty; pass --overwrite to replace the demo there")
    summary = DemoSummary(out)
    total = 6
    _stage(summary, "synth: generated WOMD-format traffic", 1, total)
    for split, count, seed in (("train", train_scenarios, 0), ("eval", eval_scenarios, 1)):
        synthesize(out / "womd" / split, count, shards=2, seed=seed, workers=workers or 2, progress=progress)
    _done(summary, "synth: generated WOMD-format traffic")

    _stage(summary, "convert: TFRecords to scenes", 2, total)
    for split in ("train", "eval"):
        convert(
            [str(out / "womd" / split)],
            out / "scenes" / split,
            shard_size=60,
            workers=workers,
            overwrite=True,
            progress=progress,
        )
    _done(summary, "convert: TFRecords to scenes")

    _stage(summary, "occlude: the training set (occ. inf.) and the sweep p = 0 .. 1", 3, total)
    samples = out / "samples"
    occlude(
        out / "scenes" / "train",
        samples / "train-occinf",
        OccludeConfig(interest="single"),
        workers=workers,
        overwrite=True,
        progress=progress,
    )
    sweep = []
    for p in SWEEP:
        path = samples / f"eval-p{int(100 * p):03d}"
        occlude(
            out / "scenes" / "eval",
            path,
            OccludeConfig(prob=p, interest="single"),
            workers=workers,
            overwrite=True,
            progress=progress,
        )
        sweep.append(path)
    _done(summary, "occlude: the training set (occ. inf.) and the sweep p = 0 .. 1")

    _stage(summary, "render: previews", 4, total)
    images = out / "images"
    summary.images = [
        render_dataset(out / "scenes" / "eval", images / "scene.png"),
        render_dataset(sweep[-1], images / "sample-limited.png"),
        render_dataset(out / "scenes" / "eval", images / "observability.png", compare=True),
        render_dataset(sweep[2], images / "contact-sheet.png", grid=9, dpi=80),
    ]
    _done(summary, "render: previews")

    _stage(summary, f"train: the tiny Scene Informer, {steps} steps", 5, total)
    run = out / "run"
    if run.exists() and overwrite:
        import shutil

        shutil.rmtree(run)
    # occupied anchors are about one in a hundred: weigh them up, or the tiny model learns "all free"
    train_on_samples(
        samples / "train-occinf",
        run,
        config="tiny",
        steps=steps,
        progress=progress,
        batch_size=8,
        grad_accumulation=1,
        warmup_steps=max(steps // 10, 1),
        lr=1e-3,
        checkpoint_every=max(steps, 1),
        occupancy_pos_weight=30.0,
    )
    _done(summary, f"train: the tiny Scene Informer, {steps} steps")

    _stage(summary, "eval: the metrics of Table I on the sweep", 6, total)
    results = evaluate(run, sweep, save_predictions=run / "predictions", progress=progress)
    paths = write_report(results, run / "eval", "scene-informer (tiny)")
    summary.table, summary.metrics = paths["table"], paths["json"]
    summary.images.append(paths["plot"])
    summary.images.append(
        render_dataset(
            sweep[-1], images / "predictions-limited.png", predictions=run / "predictions" / f"{sweep[-1].name}.npz"
        )
    )
    _done(summary, "eval: the metrics of Table I on the sweep")
    return summary
