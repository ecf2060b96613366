"""Table I's orderings as margins across seeds: held, failed, or within the spread."""

from __future__ import annotations

import pytest

from occsim.model.table import LEVELS, ORDERINGS, orderings_markdown, verdict


@pytest.mark.parametrize(
    ("margins", "said"),
    [
        ([0.30, 0.31, 0.29], "holds"),
        ([-0.30, -0.28, -0.33], "fails"),
        ([0.10, -0.10, 0.05], "within the spread"),
        ([0.20, 0.0, 0.25], "within the spread"),  # mean 0.15, spread 0.13: not beyond twice it
    ],
)
def test_an_ordering_holds_or_fails_only_beyond_twice_its_spread(margins, said):
    assert verdict(margins) == said


def _seed(informer: float, follower: float) -> dict:
    """One seed's results with Scene Informer's and occlusion inference only's occluded minADE at every level."""
    runs = {}
    for run in ("scene-informer", "occ-only", "vanilla-full", "vanilla-limited", "prior"):
        metrics = {
            "acc_occ": 0.5,
            "acc_free": 0.5,
            "occluded": {"min_ade": informer if run == "scene-informer" else 2.0},
            "observed": {"min_ade": 1.0},
            "baselines": {
                "lane_follower": {"occluded": {"min_ade": follower}, "observed": {"min_ade": 1.2}},
                "constant_velocity": {"observed": {"min_ade": 1.5}},
            },
        }
        runs[run] = {name: metrics for name in ("val-full", *LEVELS)}
    return runs


def test_the_orderings_table_gives_each_claims_margin_across_the_seeds():
    results = {"seed-0": _seed(1.0, 1.4), "seed-1": _seed(1.2, 1.4), "seed-2": _seed(1.1, 1.4)}
    lines = orderings_markdown(results)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines if line.startswith("| ") and "---" not in line}
    assert len([r for r in rows if r]) == len(ORDERINGS)
    # 2.0 - (1.0, 1.2, 1.1): 0.90 ± 0.10, beyond twice its spread
    assert "| 0.90 ± 0.10 (holds) |" in rows["occluded: Scene Informer below occlusion inference only"]
    # 1.4 - (1.0, 1.2, 1.1): 0.30 ± 0.10, beyond twice its spread too
    assert "0.30 ± 0.10 (holds)" in rows["occluded: Scene Informer below the lane follower at its query point"]
    # the observed claims against trajectory prediction are not made at full observability
    assert rows["observed: Scene Informer below traj. pred. (full obs)"].split(" | ")[1] == "–"
    assert "0.50 ± 0.00 (holds)" in rows["observed: Scene Informer below constant velocity"]
    # one seed: its margins, with no spread and no verdict
    single = "\n".join(orderings_markdown({"seed-0": results["seed-0"]}))
    assert "| 1.00 |" in single and "±" not in single and "(holds)" not in single
