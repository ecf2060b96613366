"""``occsim table``: every row of the paper's Table I, trained and scored the same way.

From one scenes dataset it makes, by a hash of the scenario ids, a training split and a
validation split, and from them:

- the training sets: occ. inf. (p = 0 with the single occlusion of interest, the paper's
  training variant), full observability and limited observability (both without occlusion
  anchors);
- the validation sets: the paper's sweep (p = 0, 0.25, 0.5, 0.75, 1, each with the single
  occlusion of interest) and plain full observability, which the observed rows' "Full"
  column is scored on.

It trains every row (:data:`ROWS`), scores each on every validation set, and writes
``table.md`` laid out like Table I with the paper's WOMD numbers beside it, ``metrics.json``
and ``metrics.png``. Every stage resumes: a finished samples set, model or evaluation is not
redone, and the same scenes, options and seed give the same table. The scenes and the table
folder may be in a bucket: the samples sets are written there as occlude writes them, each run
as train writes one (marked finished once its upload is complete), and the other files whole.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from occsim import storage
from occsim.config import RUNS
from occsim.datasets.manifest import MANIFEST, Manifest
from occsim.errors import OccsimError
from occsim.occlusion.config import Ego, Interest, OccludeConfig, parse_times

SWEEP = (0.0, 0.25, 0.5, 0.75, 1.0)
"""The paper's observability levels."""
TABLE_FILE = "table.json"
"""The options a table folder was built with: a rerun with others is refused."""
FINISHED = "finished"
"""Marks a run folder whose training ended."""
OWN = {TABLE_FILE, "samples", "runs", "table.md", "metrics.json", "metrics.png"}
"""What a table folder holds: all occsim writes there, and all it removes at ``--overwrite``."""
TIMES = ("random:1",)
"""The sample times of each scenario and ego: one drawn in 10..50, as the paper's code draws them."""


@dataclass(frozen=True)
class Row:
    """One trained row of the table: a variant of the model (or the prior) on a training set."""

    name: str
    run: str
    variant: str
    train_set: str


ROWS = (
    Row("Scene Informer", "scene-informer", "scene-informer", "train-occinf"),
    Row("Traj. pred. (full obs)", "vanilla-full", "vanilla", "train-full"),
    Row("Traj. pred. (limited obs)", "vanilla-limited", "vanilla", "train-limited"),
    Row("Occlusion inference only", "occ-only", "occ-only", "train-occinf"),
    Row("Occupancy prior (binned by distance to ego and lane)", "prior", "prior", "train-occinf"),
)
"""Scene Informer; vanilla trajectory prediction (observed-agent anchors only, queried at the hidden
agents' true positions for the occluded rows) trained on full and on limited observability; the
model trained on occlusion anchors only; and the non-learned prior, where the paper has K-means
PaS, GMM PaS and MAVOI."""

FULL = "val-full"


def sweep_set(p: float) -> str:
    return f"val-p{round(100 * p):03d}"


def sample_sets(
    seed: int, val_share: float = RUNS.val_share, ego: Ego = Ego.all, times: tuple[str, ...] = TIMES
) -> dict[str, OccludeConfig]:
    """Every samples set of a table, by name: the training sets and the validation sweep.

    ``ego`` and ``times`` (``--times`` values) say which samples each scenario gives, in every set
    alike; the default is the paper's code's draw: every ego (the SDC and the tracks to predict)
    at one time in 10..50.
    """
    train, val = (0.0, 1.0 - val_share), (1.0 - val_share, 1.0)
    steps, random_times = parse_times(list(times))
    common = dict(seed=seed, ego=ego, times=steps, random_times=random_times)
    sets = {
        "train-occinf": OccludeConfig(prob=0.0, split=train, **common),
        "train-full": OccludeConfig(prob=0.0, interest=Interest.none, split=train, **common),
        "train-limited": OccludeConfig(prob=1.0, interest=Interest.none, split=train, **common),
        FULL: OccludeConfig(prob=0.0, interest=Interest.none, split=val, **common),
    }
    sets.update({sweep_set(p): OccludeConfig(prob=p, split=val, **common) for p in SWEEP})
    return sets


PAPER = {
    "occupancy": {
        "K-means PaS": [(65.7, 40.6), (65.5, 41.3), (65.8, 41.0), (66.1, 40.8), (66.5, 40.7)],
        "GMM PaS": [(61.3, 47.5), (58.1, 50.4), (56.0, 51.6), (54.4, 52.8), (53.0, 53.9)],
        "MAVOI": [(67.9, 58.6), (65.5, 55.7), (67.1, 56.1), (67.3, 55.4), (66.7, 55.0)],
        "Ours": [(78.4, 75.6), (79.8, 74.0), (80.4, 73.4), (80.7, 72.6), (80.5, 72.8)],
    },
    "occluded": {
        "Traj. Pred.": [(1.94, 2.97), (2.08, 3.22), (2.23, 3.49), (2.37, 3.76), (2.50, 4.00)],
        # the 50 % cell is printed so in the paper, ADE and FDE apparently swapped
        "Occlusion Inf. Only": [(1.15, 1.96), (1.19, 2.02), (2.08, 1.23), (1.26, 2.13), (1.30, 2.19)],
        "Ours": [(0.87, 1.43), (0.91, 1.50), (0.95, 1.54), (0.98, 1.59), (1.00, 1.63)],
    },
    "observed": {
        "Traj. Pred. (Full Obs)": [(0.26, 0.62), (0.35, 0.80), (0.45, 0.97), (0.53, 1.12), (0.60, 1.26)],
        "Traj. Pred. (Limited)": [(0.28, 0.67), (0.33, 0.78), (0.38, 0.88), (0.42, 0.97), (0.45, 1.04)],
        "Ours (Full Obs)": [(0.26, 0.62), (0.31, 0.73), (0.36, 0.83), (0.40, 0.91), (0.43, 0.99)],
    },
}
"""The paper's Table I (WOMD validation, the 11.3M model trained to convergence): ACC in %, errors in m."""


@dataclass
class TableSummary:
    """Where a table's files are (Paths, or URLs in a bucket), its metrics, and how long each stage took (s)."""

    out: str | Path
    table: str | Path
    metrics: str | Path
    plot: str | Path
    results: dict
    seconds: dict[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        text = storage.read_bytes(self.table).decode()
        return f"\n{text}\nwrote {self.table}, {self.metrics} and {self.plot}"


def build_table(
    scenes: str | Path,
    out: str | Path,
    config: str = "default",
    steps: int | None = None,
    seed: int = 0,
    val_share: float = RUNS.val_share,
    ego: Ego = Ego.all,
    times: tuple[str, ...] = TIMES,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    **train_options,
) -> TableSummary:
    """Build the samples sets, train every row, score each on the sweep, and write the table into ``out``.

    ``config``, ``steps`` and ``train_options`` (as for :func:`occsim.model.pipeline.train_on_samples`)
    apply to every learned row alike; ``ego`` and ``times`` to every samples set (:func:`sample_sets`).

    Raises:
        OccsimError: ``out`` holds a table built with other options (pass ``overwrite``), or a
            stage fails on bad input.
    """
    from occsim.model.pipeline import evaluate, train_on_samples
    from occsim.occlusion.occlude import occlude

    scenes, out = storage.location(scenes), storage.location(out)
    if not 0.0 < val_share < 1.0:
        raise OccsimError(f"--val-share must lie strictly between 0 and 1 (got {val_share})")
    options = {
        "scenes": storage.absolute(scenes),
        "config": config,
        "steps": steps,
        "seed": seed,
        "val_share": val_share,
        "ego": str(ego),
        "times": list(times),
        "train": train_options,
    }
    _claim(out, options, overwrite)
    summary_seconds: dict[str, float] = {}

    started = time.perf_counter()
    sets = sample_sets(seed, val_share, ego, tuple(times))
    for name, occlude_config in sets.items():
        path = storage.join(out, f"samples/{name}")
        if storage.exists(storage.join(path, MANIFEST)) and Manifest.read(path).config == occlude_config.as_dict():
            continue  # finished by an earlier run of the same table: not even its inputs are hashed again
        _say(progress, f"samples {name}: {_describe(occlude_config)}")
        occlude(scenes, path, occlude_config, workers=workers, resume=True, progress=progress)
    summary_seconds["samples"] = time.perf_counter() - started

    results: dict[str, dict[str, dict]] = {}
    for row in ROWS:
        started = time.perf_counter()
        run = storage.join(out, f"runs/{row.run}")
        if not storage.exists(storage.join(run, FINISHED)):
            _say(progress, f"train {row.run}: {row.name}, on {row.train_set}")
            train_on_samples(
                storage.join(out, f"samples/{row.train_set}"),
                run,
                config=config,
                variant=row.variant,
                steps=steps,
                resume=True,
                progress=progress,
                seed=seed,
                **train_options,
            )
            storage.write_bytes(storage.join(run, FINISHED), b"")
        summary_seconds[f"train {row.run}"] = time.perf_counter() - started
        started = time.perf_counter()
        scored = storage.join(run, "eval.json")
        if not storage.exists(scored):
            _say(progress, f"eval {row.run} on the validation sets")
            names = [FULL, *(sweep_set(p) for p in SWEEP)]
            found = evaluate(run, [storage.join(out, f"samples/{n}") for n in names], progress=progress)
            storage.write_bytes(scored, _json(dict(zip(names, found.values()))))
        results[row.run] = json.loads(storage.read_bytes(scored))
        summary_seconds[f"eval {row.run}"] = time.perf_counter() - started

    paths = {name: storage.join(out, name) for name in ("table.md", "metrics.json", "metrics.png")}
    storage.write_bytes(paths["metrics.json"], _json(results))
    storage.write_bytes(paths["table.md"], table_markdown(results, config, steps).encode())
    plot_table(results, paths["metrics.png"])
    table, metrics, plot = (storage.as_path(paths[n]) for n in ("table.md", "metrics.json", "metrics.png"))
    return TableSummary(storage.as_path(out), table, metrics, plot, results, summary_seconds)


def _claim(out: str, options: dict, overwrite: bool) -> None:
    """Make ``out`` a table folder for ``options``; an earlier table's finished stages stay if they match."""
    record = storage.join(out, TABLE_FILE)
    if storage.is_file(out):
        raise OccsimError(f"{out} is a file; --out takes a folder for the table")
    held = storage.names(out)
    if held:
        foreign = [name for name in held if name not in OWN]
        if foreign or TABLE_FILE not in held:
            raise OccsimError(
                f"{out} holds files that are not an occsim table's ({', '.join(foreign[:3]) or 'no ' + TABLE_FILE}); "
                "occsim removes none of them: write the table to an empty or new folder"
            )
        if json.loads(storage.read_bytes(record)) != options:
            if not overwrite:
                raise OccsimError(
                    f"{out} holds a table built with other scenes or options; rerun with the same ones to resume "
                    "it, or pass --overwrite to start again"
                )
            for name in held:
                storage.remove_tree(storage.join(out, name))
    storage.make_folder(out)
    storage.write_bytes(record, _json(options))


def _json(data: dict) -> bytes:
    return (json.dumps(data, indent=2) + "\n").encode()


def _describe(config: OccludeConfig) -> str:
    lo, hi = config.split
    return f"p = {config.prob:g}, interest {config.interest}, scenarios {lo:g}..{hi:g} of the hash range"


def _say(progress: bool, line: str) -> None:
    if progress:
        print(line, flush=True)


def _num(x, scale: float = 1.0) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{scale * x:.2f}"


def _pair(a, b, scale: float = 1.0) -> str:
    return f"{_num(a, scale)} / {_num(b, scale)}"


def _paper_rows(group: str) -> list[str]:
    return [
        f"| *paper: {name}* | " + " | ".join(f"*{a:.2f} / {b:.2f}*" for a, b in cells) + " |"
        for name, cells in PAPER[group].items()
    ]


def table_markdown(results: dict[str, dict[str, dict]], config: str = "default", steps: int | None = None) -> str:
    """Table I from :func:`build_table`'s results (run -> validation set -> metrics), with the paper's numbers."""
    names = {row.run: row.name for row in ROWS}
    levels = [sweep_set(p) for p in SWEEP]
    header = "| | Full (0 %) | 25 % | 50 % | 75 % | Limited (100 %) |"
    rule = "| --- | --- | --- | --- | --- | --- |"

    def row(run: str, cell, observed_full: bool = False) -> str:
        sets = [FULL if observed_full and i == 0 else s for i, s in enumerate(levels)]
        return f"| {names[run]} | " + " | ".join(cell(results[run][s]) for s in sets) + " |"

    occupancy = lambda r: _pair(r["acc_occ"], r["acc_free"], 100)  # noqa: E731
    occluded = lambda r: _pair(r["occluded"]["min_ade"], r["occluded"]["min_fde"])  # noqa: E731
    observed = lambda r: _pair(r["observed"]["min_ade"], r["observed"]["min_fde"])  # noqa: E731
    model = f"the {config} model" + (f", {steps} steps" if steps else "")
    lines = [
        f"Table I as occsim builds it: {model}, scored on held-out scenarios. Rows in *italics* are the paper's "
        "(WOMD, its 11.3M model trained to convergence), for reference only: they are not measured here.",
        "",
        "**Occlusion classification accuracy (ACC_OCC / ACC_FREE, %)**",
        "",
        header,
        rule,
        row("prior", occupancy),
        row("scene-informer", occupancy),
        *_paper_rows("occupancy"),
        "",
        '**Occluded agents\' trajectory prediction (minADE / minFDE, m)**; "Full" is full obs with one occlusion '
        "(occ. inf.). Traj. pred. is asked at each hidden agent's true position.",
        "",
        header,
        rule,
        row("vanilla-full", occluded),
        row("occ-only", occluded),
        row("scene-informer", occluded),
        *_paper_rows("occluded"),
        "",
        '**Observed agents\' trajectory prediction (minADE / minFDE, m)**; "Full" is plain full observability.',
        "",
        header,
        rule,
        row("vanilla-full", observed, observed_full=True),
        row("vanilla-limited", observed, observed_full=True),
        row("scene-informer", observed, observed_full=True),
        *_paper_rows("observed"),
        "",
        "**Beyond the paper: MCC of occupancy / duplicate detections per hidden agent**",
        "",
        header,
        rule,
        *(row(run, lambda r: _pair(r["mcc"], r["duplicates"])) for run in ("prior", "occ-only", "scene-informer")),
        "",
        "**Beyond the paper: Scene Informer's occluded agents by type (ACC_OCC %, minADE / minFDE m, agents)**",
        "",
        header,
        rule,
    ]
    for kind in ("vehicle", "pedestrian", "cyclist"):
        by_type = lambda r, kind=kind: (  # noqa: E731
            f"{_num(r['occluded_by_type'][kind]['acc_occ'], 100)}, "
            + _pair(r["occluded_by_type"][kind]["min_ade"], r["occluded_by_type"][kind]["min_fde"])
            + f", {r['occluded_by_type'][kind]['agents']}"
        )
        lines.append(f"| {kind} | " + " | ".join(by_type(results["scene-informer"][s]) for s in levels) + " |")
    lines += [
        "",
        "**Beyond the paper: occluded agents by whether the ego saw them earlier in the history (minADE / minFDE m, "
        "agents)**",
        "",
        header,
        rule,
    ]
    for group, said in (("seen_before", "seen before"), ("never_seen", "never seen")):
        by_history = lambda r, group=group: (  # noqa: E731
            _pair(r["occluded_by_history"][group]["min_ade"], r["occluded_by_history"][group]["min_fde"])
            + f", {r['occluded_by_history'][group]['agents']}"
        )
        lines += [
            f"| {names[run]}, {said} | " + " | ".join(by_history(results[run][s]) for s in levels) + " |"
            for run in ("vanilla-full", "occ-only", "scene-informer")
        ]
    return "\n".join(lines) + "\n"


def plot_table(results: dict[str, dict[str, dict]], out: str | Path) -> str | Path:
    """Each of Table I's metrics against observability, one line per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [sweep_set(p) for p in SWEEP]
    panels = [
        ("ACC_OCC + ACC_FREE", ("prior", "occ-only", "scene-informer"), lambda r: _sum(r["acc_occ"], r["acc_free"])),
        ("occluded minADE (m)", ("vanilla-full", "occ-only", "scene-informer"), lambda r: r["occluded"]["min_ade"]),
        (
            "observed minADE (m)",
            ("vanilla-full", "vanilla-limited", "scene-informer"),
            lambda r: r["observed"]["min_ade"],
        ),
    ]
    names = {row.run: row.name for row in ROWS}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (title, runs, get) in zip(axes, panels):
        for run in runs:
            values = [get(results[run][s]) for s in levels]
            ax.plot(SWEEP, [math.nan if v is None else v for v in values], marker="o", label=names[run])
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("probability of an occlusion")
        ax.set_xticks(SWEEP)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with storage.written(out) as local:
        fig.savefig(local, format="png", dpi=120)
    plt.close(fig)
    return storage.as_path(out)


def _sum(a, b):
    return None if a is None or b is None else a + b
