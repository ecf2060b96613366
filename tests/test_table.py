"""``occsim table``: every row of Table I built from one scenes dataset, resumable, the same for the same seed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occsim.errors import OccsimError
from occsim.model.table import ROWS, SWEEP, build_table, sample_sets, sweep_set
from occsim.womd.convert import convert
from tests.factories import run_cli

pytest.importorskip("tensorflow")
pytestmark = pytest.mark.slow
TINY = dict(config="tiny", steps=2, batch_size=4, grad_accumulation=1, warmup_steps=1, lr=1e-3)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from occsim.synth import synthesize

    folder = tmp_path_factory.mktemp("table")
    synthesize(folder / "womd", 24, shards=1, seed=4, workers=1, progress=False)
    convert([str(folder / "womd")], folder / "scenes", workers=1, progress=False)
    return folder / "scenes"


@pytest.fixture(scope="module")
def table(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("built") / "table"
    return build_table(scenes, out, workers=1, progress=False, **TINY)


def test_the_sets_split_training_from_validation_by_scenario():
    sets = sample_sets(seed=0)
    assert set(sets) == {"train-occinf", "train-full", "train-limited", "val-full", *(sweep_set(p) for p in SWEEP)}
    assert sets["train-occinf"].split == (0.0, 0.8) and sets["val-p050"].split == (0.8, 1.0)
    assert [sets[sweep_set(p)].prob for p in SWEEP] == list(SWEEP)
    assert all(sets[sweep_set(p)].interest == "single" for p in SWEEP)  # the paper's sweep
    assert sets["val-full"].interest == sets["train-full"].interest == "none" and sets["train-limited"].prob == 1.0


def test_the_table_has_every_row_group_scored_on_every_level(table):
    text = table.table.read_text()
    for heading in (
        "Occlusion classification accuracy",
        "Occluded agents' trajectory",
        "Observed agents' trajectory",
        "MCC of occupancy",
        "occluded agents by type",
    ):
        assert heading in text
    for row in ROWS:
        assert f"| {row.name} |" in text
        assert set(table.results[row.run]) == {"val-full", *(sweep_set(p) for p in SWEEP)}
    assert "*paper: MAVOI*" in text and "*78.40 / 75.60*" in text
    assert table.plot.read_bytes()[:4] == b"\x89PNG"
    assert json.loads(table.metrics.read_text()) == table.results
    # trajectory prediction is asked at the hidden agents' true positions: the same agents as Scene Informer's
    levels = [sweep_set(p) for p in SWEEP]
    occluded = {run: [table.results[run][s]["occluded"]["agents"] for s in levels] for run in table.results}
    assert occluded["vanilla-full"] == occluded["scene-informer"] == occluded["occ-only"] and sum(occluded["occ-only"])
    assert table.results["vanilla-full"][sweep_set(1.0)]["acc_occ"] is None


def test_a_finished_table_is_not_redone_and_other_options_are_refused(table, scenes, monkeypatch):
    import occsim.model.pipeline as pipeline
    import occsim.occlusion.occlude as occlude

    def redone(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(pipeline, "train_on_samples", redone)
    monkeypatch.setattr(pipeline, "evaluate", redone)
    monkeypatch.setattr(occlude, "occlude", redone)
    again = build_table(scenes, table.out, workers=1, progress=False, **TINY)
    assert again.results == table.results
    with pytest.raises(OccsimError, match="other scenes or options"):
        build_table(scenes, table.out, workers=1, progress=False, **{**TINY, "steps": 3})


def test_the_command_line_prints_the_table(table, scenes):
    run = run_cli(
        "table", scenes, "--out", table.out, "--config", "tiny", "--steps", 2, "--batch-size", 4,
        "--grad-accumulation", 1, "--warmup-steps", 1, "--lr", "1e-3", "--workers", 1,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Occlusion classification accuracy" in run.stdout and "wrote" in run.stdout


def test_trajectory_prediction_is_told_the_hidden_agents_position_and_nothing_more(table):
    """The paper queries its vanilla model "by providing an anchor with the ground truth position of the
    occluded agent": that position at t, in the scene every row sees, scored against the agent's future."""
    from occsim.datasets.samples import read_samples
    from occsim.model.pipeline import _scored_example

    asked = partly_seen = 0
    for sample in read_samples(table.out / "samples" / sweep_set(1.0)):
        vanilla, informer = _scored_example(sample, "vanilla"), _scored_example(sample, "scene-informer")
        for name in ("agent_history", "agent_mask", "agent_type", "map_points", "map_mask"):
            np.testing.assert_array_equal(vanilla[name], informer[name])
        occluded = vanilla["anchor_is_occlusion"]
        agents = vanilla["anchor_agent"][occluded]
        hidden = sample.anchor_agent[sample.anchor_is_occlusion & sample.occupied]
        np.testing.assert_array_equal(np.sort(agents), np.sort(hidden))
        np.testing.assert_array_equal(vanilla["anchors"][occluded], sample.history[agents, -1, :2])
        np.testing.assert_array_equal(vanilla["target_mask"][occluded], sample.future_valid[agents])
        # the scene holds a hidden agent's earlier observed steps (as for every row), never its state at t
        rows = np.cumsum(sample.observed.any(axis=1)) - 1
        seen = agents[sample.observed[agents].any(axis=1)]
        assert not vanilla["agent_mask"][rows[seen], -1].any() and not vanilla["agent_history"][rows[seen], -1].any()
        asked, partly_seen = asked + len(agents), partly_seen + len(seen)
    assert asked and partly_seen


@pytest.fixture(scope="module")
def demo_results(tmp_path_factory):
    """The metrics of the demo's own table: its traffic, its training, its seed (about six minutes)."""
    from occsim.demo import run_demo

    summary = run_demo(tmp_path_factory.mktemp("demo") / "demo", workers=2, progress=False)
    return json.loads(summary.metrics.read_text())


def _across(results, run, part):
    """A run's minADE of ``part`` (occluded or observed agents) at each level of the sweep."""
    return np.array([results[run][sweep_set(p)][part]["min_ade"] for p in SWEEP])


def test_the_demos_table_shows_the_papers_ordering_where_the_generated_traffic_does(demo_results):
    """On the demo's data, at every level of the sweep: Scene Informer infers occluded agents' trajectories
    better than occlusion inference alone, and occupancy better than the prior; its observed agents' minADE
    grows as observability falls. The paper's other two orderings, Scene Informer against trajectory
    prediction, hold at some levels, seeds and machines and fail at others (docs/table.md says why);
    their margins are printed only."""
    r = demo_results
    occluded = {run: _across(r, run, "occluded") for run in ("scene-informer", "occ-only", "vanilla-full")}
    accuracy = {
        run: np.array([r[run][sweep_set(p)]["acc_occ"] + r[run][sweep_set(p)]["acc_free"] for p in SWEEP])
        for run in ("scene-informer", "prior")
    }
    # the table's observed columns: plain full observability, then the sweep's partial and limited levels
    shown_levels = ["val-full", *(sweep_set(p) for p in SWEEP[1:])]
    observed = np.array([r["scene-informer"][level]["observed"]["min_ade"] for level in shown_levels])
    margins = {
        "occluded minADE, occlusion inference only - Scene Informer": occluded["occ-only"] - occluded["scene-informer"],
        "ACC_OCC + ACC_FREE, Scene Informer - prior": accuracy["scene-informer"] - accuracy["prior"],
        "observed minADE, each level - the one before (Scene Informer)": np.diff(observed),
        "not asserted: occluded minADE, traj. pred. - Scene Informer": (
            occluded["vanilla-full"] - occluded["scene-informer"]
        ),
        "not asserted: observed minADE at limited, traj. pred. (full obs) - Scene Informer": (
            r["vanilla-full"][sweep_set(1.0)]["observed"]["min_ade"] - observed[-1]
        ),
    }
    shown = "\n".join(f"{name}: {np.round(value, 3)}" for name, value in margins.items())
    print(shown)
    assert (margins["occluded minADE, occlusion inference only - Scene Informer"] > 0.1).all(), shown
    assert (margins["ACC_OCC + ACC_FREE, Scene Informer - prior"] > 0.2).all(), shown
    assert (margins["observed minADE, each level - the one before (Scene Informer)"] > 0).all(), shown
