"""``occsim table``: every row of Table I built from one scenes dataset, resumable, the same for the same seed."""

from __future__ import annotations

import json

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
