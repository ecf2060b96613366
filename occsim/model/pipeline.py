"""``occsim train`` and ``occsim eval``: models trained on samples datasets, and the paper's metrics.

A run folder holds the model's configs and checkpoints (``occsim.model.training``),
the manifest of the samples it trained on, and, for the occupancy prior, its
counts. Evaluation reports, for each samples dataset (one per observability
level), ACC_OCC and ACC_FREE over the occlusion anchors, minADE and minFDE for
the occluded agents (at their occupied anchor) and for the observed agents,
the AUROC of occupancy, the miss rate at 2 m and Brier-minFDE.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occsim.datasets.manifest import MANIFEST, Manifest
from occsim.datasets.samples import SAMPLES_SCHEMA_VERSION, read_samples
from occsim.errors import OccsimError
from occsim.model import backend, metrics
from occsim.model.prior import OccupancyPrior
from occsim.sample import Sample

VARIANTS = ("scene-informer", "vanilla", "occ-only", "prior")
RUN_INFO = "run.json"
SAMPLES_MANIFEST = "samples-manifest.json"


def _samples(path: str | Path):
    Manifest.require(path, "samples", SAMPLES_SCHEMA_VERSION, "train and eval")
    return read_samples(path)


def model_config_of(config: str, variant: str):
    """A named model config (``default``, ``tiny``) or a JSON file of one, for a variant."""
    import dataclasses

    from occsim.model.config import ModelConfig

    path = Path(config)
    try:
        base = (
            ModelConfig.from_dict(json.loads(path.read_text())) if path.suffix == ".json" else ModelConfig.named(config)
        )
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        raise OccsimError(f"--config {config}: {exc}") from None
    return dataclasses.replace(base, variant=variant)


def parameter_count(config: str = "default", variant: str = "scene-informer") -> int:
    """Trainable parameters of a model config (``occsim train --dry-run``)."""
    backend.load()
    from occsim.model.network import build_model

    model = build_model(model_config_of(config, variant))
    return int(sum(np.prod(v.shape) for v in model.trainable_variables))


@dataclass
class TrainSummary:
    out: str
    variant: str
    steps: int
    samples: int
    samples_per_second: float
    loss: dict


def train_on_samples(
    samples: str | Path,
    out: str | Path,
    config: str = "tiny",
    variant: str = "scene-informer",
    steps: int | None = None,
    epochs: int | None = None,
    resume: bool = False,
    progress: bool = True,
    **train_options,
) -> TrainSummary:
    """Train a variant on a samples dataset, streaming it, into the run folder ``out``."""
    if variant not in VARIANTS:
        raise OccsimError(f"--variant must be one of {', '.join(VARIANTS)} (got {variant!r})")
    dataset = _samples(samples)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(samples) / MANIFEST, out / SAMPLES_MANIFEST)
    (out / RUN_INFO).write_text(
        json.dumps({"variant": variant, "samples": str(Path(samples).resolve()), "config": config}, indent=2) + "\n"
    )
    if variant == "prior":
        prior = OccupancyPrior.fit(dataset)
        prior.save(out)
        return TrainSummary(str(out), variant, 0, len(dataset), 0.0, {})
    backend.load()
    from occsim.model.config import TrainConfig
    from occsim.model.training import train

    try:
        train_config = TrainConfig(**train_options)
    except (TypeError, ValueError) as exc:
        raise OccsimError(str(exc)) from None
    try:
        result = train(
            lambda: (s.to_example() for s in dataset),
            out,
            model_config_of(config, variant),
            train_config,
            steps=steps,
            epochs=epochs,
            resume=resume,
            progress=progress,
        )
    except FileExistsError as exc:
        raise OccsimError(f"{exc}; pass --resume to continue it") from None
    except ValueError as exc:
        raise OccsimError(str(exc)) from None
    return TrainSummary(str(out), variant, result.steps, result.samples, result.samples_per_second, result.loss)


def _occluded_query(sample: Sample) -> dict:
    """The vanilla baseline's view: observed agents' anchors plus one at each hidden agent's true position."""
    example = sample.to_example()
    labelled = np.unique(sample.anchor_agent[sample.anchor_is_occlusion & sample.occupied])
    observed = ~sample.anchor_is_occlusion
    anchors = np.concatenate([sample.anchors[observed], sample.history[labelled, -1, :2]]).astype(np.float32)
    target, mask = sample.targets()
    future = np.where(sample.future_valid[labelled][..., None], sample.future[labelled], 0.0)
    example.update(
        anchors=anchors,
        anchor_is_occlusion=np.concatenate([np.zeros(observed.sum(), bool), np.ones(len(labelled), bool)]),
        occupied=np.ones(len(anchors), bool),
        target=np.concatenate([target[observed], future]).astype(np.float32),
        target_mask=np.concatenate([mask[observed], sample.future_valid[labelled]]),
    )
    return example


def _nan_mean(values: list[np.ndarray]) -> float | None:
    flat = np.concatenate(values) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    return float(flat.mean()) if len(flat) else None


def evaluate(
    run: str | Path,
    datasets: list[str | Path],
    save_predictions: str | Path | None = None,
    batch_size: int = 16,
    progress: bool = True,
) -> dict:
    """The metrics of a run on each samples dataset, keyed by the dataset's path."""
    from tqdm import tqdm

    run = Path(run)
    if not (run / RUN_INFO).exists():
        raise OccsimError(f"{run} is not an occsim run folder (occsim train writes one)")
    variant = json.loads((run / RUN_INFO).read_text())["variant"]
    model = None
    prior = None
    if variant == "prior":
        prior = OccupancyPrior.load(run)
    else:
        backend.load()
        from occsim.model.training import load_run

        try:
            model = load_run(run)
        except FileNotFoundError as exc:
            raise OccsimError(str(exc)) from None
    results = {}
    for path in datasets:
        dataset = _samples(path)
        samples = list(tqdm(dataset, desc=f"eval {Path(path).name}", unit=" samples", disable=not progress))
        examples = [_occluded_query(s) if variant == "vanilla" else s.to_example() for s in samples]
        if prior is not None:
            outputs = [{"p_occ": prior.p_occ(s, e["anchors"])} for s, e in zip(samples, examples)]
        else:
            from occsim.model.training import predict

            outputs = list(predict(model, examples, batch_size))
        results[str(path)] = _metrics(examples, outputs, Manifest.read(path).config.get("prob"), variant)
        if save_predictions and prior is None:
            Path(save_predictions).mkdir(parents=True, exist_ok=True)
            write_predictions(Path(save_predictions) / f"{Path(path).name}.npz", samples, examples, outputs)
    return results


def write_predictions(path: Path, samples: list[Sample], examples: list[dict], outputs: list[dict]) -> None:
    """The arrays ``occsim render --predictions`` reads (docs/format.md, "Predictions")."""
    counts = [len(e["anchors"]) for e in examples]
    k = outputs[0]["mode_probs"].shape[1] if outputs else 1

    def joined(name, shape):
        parts = [o[name] for o in outputs]
        return np.concatenate(parts).astype(np.float32) if parts else np.zeros(shape, np.float32)

    np.savez_compressed(
        path,
        scenario_id=np.array([s.scenario_id for s in samples], dtype=str),
        ego_id=np.array([s.ego_id for s in samples], np.int64),
        t=np.array([s.t for s in samples], np.int32),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        anchors=np.concatenate([e["anchors"] for e in examples]).astype(np.float32)
        if examples
        else np.zeros((0, 2), np.float32),
        p_occ=joined("p_occ", (0,)),
        mode_probs=joined("mode_probs", (0, k)),
        trajectories=joined("trajectories", (0, k, 40, 5)),
    )


def _metrics(examples: list[dict], outputs: list[dict], prob, variant: str) -> dict:
    occ_scores, occ_labels = [], []
    groups = {
        "occluded": {"ade": [], "fde": [], "miss": [], "brier": []},
        "observed": {"ade": [], "fde": [], "miss": [], "brier": []},
    }
    for ex, out in zip(examples, outputs):
        is_occ = ex["anchor_is_occlusion"]
        if variant != "vanilla":
            occ_scores.append(out["p_occ"][is_occ])
            occ_labels.append(ex["occupied"][is_occ])
        if "trajectories" not in out:
            continue
        for name, sel in (("occluded", is_occ & ex["occupied"]), ("observed", ~is_occ)):
            sel &= ex["target_mask"].any(axis=1)
            if not sel.any():
                continue
            traj, target, mask = out["trajectories"][sel], ex["target"][sel], ex["target_mask"][sel]
            g = groups[name]
            g["ade"].append(metrics.min_ade(traj, target, mask))
            fde = metrics.min_fde(traj, target, mask)
            g["fde"].append(fde)
            g["miss"].append((fde > 2.0).astype(float))
            g["brier"].append(metrics.brier_min_fde(traj, out["mode_probs"][sel], target, mask))
    scores = np.concatenate(occ_scores) if occ_scores else np.zeros(0)
    labels = np.concatenate(occ_labels) if occ_labels else np.zeros(0, bool)
    ones = np.ones(len(scores), bool)
    result = {
        "prob": prob,
        "samples": len(examples),
        "acc_occ": metrics.acc_occ(scores, labels, ones) if labels.any() else None,
        "acc_free": metrics.acc_free(scores, labels, ones) if (~labels).any() else None,
        "auroc": metrics.auroc(scores, labels) if labels.any() and (~labels).any() else None,
    }
    for name, g in groups.items():
        result[name] = {
            "min_ade": _nan_mean(g["ade"]),
            "min_fde": _nan_mean(g["fde"]),
            "miss_rate_2m": _nan_mean(g["miss"]),
            "brier_min_fde": _nan_mean(g["brier"]),
            "agents": int(sum(len(a) for a in g["ade"])),
        }
    return result


def _num(x) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _cell(a, b) -> str:
    return f"{_num(a)} / {_num(b)}"


def markdown_table(results: dict, name: str) -> str:
    """The metrics laid out like the paper's Table I: one column per observability level."""
    items = sorted(results.items(), key=lambda kv: (kv[1]["prob"] is None, kv[1]["prob"]))
    header = "| | " + " | ".join(_level(r["prob"]) for _, r in items) + " |"
    rule = "| --- |" + " --- |" * len(items)
    rows = [
        "**Occlusion classification accuracy (ACC_OCC / ACC_FREE)**",
        header,
        rule,
        f"| {name} | " + " | ".join(_cell(r["acc_occ"], r["acc_free"]) for _, r in items) + " |",
        "",
        "**Occluded agents' trajectory prediction (minADE / minFDE, m)**",
        header,
        rule,
        f"| {name} | " + " | ".join(_cell(r["occluded"]["min_ade"], r["occluded"]["min_fde"]) for _, r in items) + " |",
        "",
        "**Observed agents' trajectory prediction (minADE / minFDE, m)**",
        header,
        rule,
        f"| {name} | " + " | ".join(_cell(r["observed"]["min_ade"], r["observed"]["min_fde"]) for _, r in items) + " |",
        "",
        "**Also: AUROC of occupancy, miss rate at 2 m and Brier-minFDE (occluded / observed)**",
        header,
        rule,
        "| AUROC | " + " | ".join(_num(r["auroc"]) for _, r in items) + " |",
        "| miss rate | "
        + " | ".join(_cell(r["occluded"]["miss_rate_2m"], r["observed"]["miss_rate_2m"]) for _, r in items)
        + " |",
        "| Brier-minFDE | "
        + " | ".join(_cell(r["occluded"]["brier_min_fde"], r["observed"]["brier_min_fde"]) for _, r in items)
        + " |",
    ]
    return "\n".join(rows) + "\n"


def _level(prob) -> str:
    if prob is None:
        return "?"
    return {0.0: "Full", 1.0: "Limited"}.get(float(prob), f"{100 * float(prob):.0f}%")


def plot_metrics(results: dict, out: str | Path, name: str) -> Path:
    """Each metric against observability, one panel per metric."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = sorted((r["prob"], r) for r in results.values() if r["prob"] is not None)
    probs = [p for p, _ in items]
    panels = [
        ("ACC_OCC", lambda r: r["acc_occ"]),
        ("ACC_FREE", lambda r: r["acc_free"]),
        ("occluded minADE (m)", lambda r: r["occluded"]["min_ade"]),
        ("occluded minFDE (m)", lambda r: r["occluded"]["min_fde"]),
        ("observed minADE (m)", lambda r: r["observed"]["min_ade"]),
        ("observed minFDE (m)", lambda r: r["observed"]["min_fde"]),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(10, 5.5))
    for ax, (title, get) in zip(axes.ravel(), panels):
        values = [get(r) for _, r in items]
        ax.plot(probs, [np.nan if v is None else v for v in values], marker="o", label=name)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("probability of an occlusion")
        ax.set_xticks([0, 0.25, 0.5, 0.75, 1.0])
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def write_report(results: dict, out: str | Path, name: str) -> dict[str, Path]:
    """metrics.json, table.md and metrics.png in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "metrics.json", "table": out / "table.md", "plot": out / "metrics.png"}
    paths["json"].write_text(json.dumps(results, indent=2) + "\n")
    paths["table"].write_text(markdown_table(results, name))
    plot_metrics(results, paths["plot"], name)
    return paths
