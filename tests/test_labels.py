"""Labels: every agent hidden in the occlusion of interest owns one anchor of its own; the paper's protocol."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from occsim.errors import OccsimError
from occsim.occlusion.config import Interest, OccludeConfig, parse_times, resolve_prob
from occsim.occlusion.egos import egos_of, times_of
from occsim.occlusion.samples import make_sample
from occsim.types import ObjectType
from tests.factories import box_scene

SDC = [0.0, 0.0, 0.0, 4.5, 2.0]
BUS = [10.0, 0.0, math.pi / 2, 12.0, 2.5]
"""Across the road 10 m ahead: its shadow spans about 34 degrees either side of the SDC's heading."""
CROWD = [[20.0, 0.0], [20.5, 0.4], [19.6, -0.5], [20.3, -0.6], [19.8, 0.6]]
"""Five pedestrians within a metre of each other, behind the bus."""


def own_anchors(sample, agent):
    """The occlusion anchors agent (a sample row) stands for."""
    return np.flatnonzero(sample.anchor_is_occlusion & (sample.anchor_agent == agent))


def observed_anchor_agents(sample):
    return set(sample.anchor_agent[~sample.anchor_is_occlusion].tolist())


def with_bus_of_interest(scene, **options):
    """The first seed's sample whose single occlusion of interest is the bus's (track 1, sample row 1)."""
    for seed in range(32):
        sample = make_sample(scene, 0, 10, OccludeConfig(seed=seed, **options))
        if sample.interest_occluder == 1:
            return sample
    raise AssertionError("no seed chose the bus")


def crowd_scene():
    pedestrians = [[x, y, 0.0, 0.6, 0.6] for x, y in CROWD]
    types = [ObjectType.VEHICLE, ObjectType.VEHICLE] + [ObjectType.PEDESTRIAN] * 5
    return box_scene([SDC, BUS, *pedestrians], types=types)


@pytest.mark.parametrize("interest", [Interest.single, Interest.union])
def test_a_crowd_behind_a_bus_gives_each_pedestrian_its_own_anchor(interest):
    scene = crowd_scene()
    if interest == Interest.single:
        sample = with_bus_of_interest(scene)
    else:
        sample = make_sample(scene, 0, 10, OccludeConfig(prob=1.0, interest=interest))
    crowd = np.arange(2, 7)
    assert sample.hidden[crowd, -1].all() and sample.interest_hidden == 5
    # the crowd shares nearest anchors: a nearest-anchor rule would merge it
    occlusion = sample.anchors[sample.anchor_is_occlusion]
    nearest = {int(np.argmin(np.linalg.norm(occlusion - c, axis=1))) for c in np.array(CROWD)}
    assert len(nearest) < 5
    owned = [own_anchors(sample, a) for a in crowd]
    assert [len(o) for o in owned] == [1] * 5
    assert len({int(o[0]) for o in owned}) == 5
    reach = [np.linalg.norm(sample.anchors[o[0]] - sample.history[a, -1, :2]) for a, o in zip(crowd, owned)]
    assert max(reach) <= 1.5 * sample.anchor_spacing
    assert sample.label_reach == pytest.approx(max(reach), abs=1e-4)
    assert sample.labels_unmatched == sample.labels_far == 0
    assert (sample.anchor_agent[sample.anchor_is_occlusion] >= 0).sum() == 5


def test_an_occlusion_four_times_the_cap_gets_an_evenly_coarser_grid():
    hidden_cars = [[x, y, 0.0, 4.5, 1.9] for x, y in [(25.0, 3.0), (35.0, -8.0), (48.0, 12.0), (55.0, 0.0)]]
    scene = box_scene([SDC, [5.0, 0.0, math.pi / 2, 12.0, 2.5], *hidden_cars])
    full = with_bus_of_interest(scene, cap=10**6)
    cap = len(full.anchors[full.anchor_is_occlusion]) // 4
    sample = with_bus_of_interest(scene, cap=cap)
    anchors = sample.anchors[sample.anchor_is_occlusion].astype(float)
    assert 0.8 * cap <= len(anchors) <= cap
    step = sample.anchor_spacing
    assert step == pytest.approx(3.0, rel=0.1) and full.anchor_spacing == 1.5
    np.testing.assert_allclose(np.round(anchors / step), anchors / step, atol=1e-3)  # one regular grid
    # no holes: the occlusion of interest is covered to half a grid cell's diagonal, away from its edge
    probe_step = 0.5
    bounds = sample.interest.bounds
    x, y = np.meshgrid(np.arange(bounds[0], bounds[2], probe_step), np.arange(bounds[1], bounds[3], probe_step))
    interior = shapely.buffer(sample.interest, -step * math.sqrt(2))
    inside = shapely.intersects_xy(interior, x.ravel(), y.ravel())
    probes = np.stack([x.ravel()[inside], y.ravel()[inside]], axis=1)
    gap = np.linalg.norm(probes[:, None] - anchors[None], axis=-1).min(axis=1)
    assert len(probes) and gap.max() <= step / math.sqrt(2) + 1e-3
    for agent in range(2, 6):
        (own,) = own_anchors(sample, agent)
        assert np.linalg.norm(sample.anchors[own] - sample.history[agent, -1, :2]) <= 1.5 * step


def seen_then_hidden_scene():
    # crosses from plain sight (y = 30 m at step 0, 17.5 m at step 5) into the bus's shadow (5 m at t = 10)
    steps = np.arange(91)
    walker = np.stack(
        [np.full(91, 20.0), 30.0 - 2.5 * steps, np.full(91, -math.pi / 2), np.full(91, 4.5), np.full(91, 1.9)], 1
    )
    still = np.repeat(np.array([SDC, BUS])[:, None], 91, axis=1)
    return box_scene(np.concatenate([still, walker[None]]))


def test_an_agent_seen_at_t_minus_5_and_hidden_at_t_is_an_occluded_target_only():
    sample = with_bus_of_interest(seen_then_hidden_scene())
    walker = 2
    assert sample.observed[walker, 5] and sample.hidden[walker, -1]  # seen at t-5, hidden at t
    assert walker not in observed_anchor_agents(sample)
    assert len(own_anchors(sample, walker)) == 1
    example = sample.to_example()
    assert example["agent_mask"].sum(axis=1).tolist().count(0) == 0  # its observed steps stay in the history
    assert len(example["agent_history"]) == 3


def test_last_seen_keeps_a_coasting_track_as_an_observed_anchor_and_nothing_more():
    sample = with_bus_of_interest(seen_then_hidden_scene(), observed="last-seen")
    walker = 2
    assert walker in observed_anchor_agents(sample)
    (row,) = np.flatnonzero(~sample.anchor_is_occlusion & (sample.anchor_agent == walker))
    last_seen = np.flatnonzero(sample.observed[walker])[-1]
    np.testing.assert_allclose(sample.anchors[row], sample.history[walker, last_seen, :2], atol=1e-4)
    assert len(own_anchors(sample, walker)) == 0


@st.composite
def crowded_scenes(draw):
    """The SDC at the origin and up to 14 cars and pedestrians within 40 m, some in groups."""
    count = draw(st.integers(1, 14))
    boxes, types = [SDC], [ObjectType.VEHICLE]
    for _ in range(count):
        x, y = draw(st.floats(-40, 40)), draw(st.floats(-40, 40))
        if math.hypot(x, y) < 4:
            x += 6
        walker = draw(st.booleans())
        boxes.append([x, y, draw(st.floats(-math.pi, math.pi)), *((0.6, 0.6) if walker else (4.5, 1.9))])
        types.append(ObjectType.PEDESTRIAN if walker else ObjectType.VEHICLE)
        if walker and draw(st.booleans()):  # a companion within a metre
            boxes.append([x + draw(st.floats(-0.7, 0.7)), y + draw(st.floats(-0.7, 0.7)), 0.0, 0.6, 0.6])
            types.append(ObjectType.PEDESTRIAN)
    return box_scene(boxes, types=types)


@settings(max_examples=60, deadline=None)
@given(
    scene=crowded_scenes(),
    interest=st.sampled_from([Interest.single, Interest.union]),
    prob=st.sampled_from([0.0, 0.5, 1.0]),
    seed=st.integers(0, 1000),
    cap=st.sampled_from([500, 40]),
)
def test_every_hidden_agent_in_the_occlusion_of_interest_owns_one_anchor(scene, interest, prob, seed, cap):
    sample = make_sample(scene, 0, 10, OccludeConfig(prob=prob, interest=interest, seed=seed, cap=cap))
    occlusion = sample.anchor_is_occlusion
    owners = sample.anchor_agent[occlusion]
    owners = owners[owners >= 0]
    assert len(set(owners.tolist())) == len(owners)  # no agent owns two anchors
    assert not set(owners.tolist()) & observed_anchor_agents(sample)  # nor is it also an observed anchor
    hidden_t = sample.hidden[:, -1]
    assert hidden_t[owners].all()
    assert sample.interest_hidden == len(owners) + sample.labels_unmatched
    assert sample.labels_unmatched == max(0, sample.interest_hidden - int(occlusion.sum()))
    # every agent hidden clearly inside the occlusion of interest is one of them
    xy = sample.history[:, -1, :2].astype(float)
    clear = shapely.intersects_xy(shapely.buffer(sample.interest, -1e-6), xy[:, 0], xy[:, 1])
    if sample.labels_unmatched == 0:
        assert set(np.flatnonzero(hidden_t & clear).tolist()) <= set(owners.tolist())


def test_the_defaults_are_the_papers_protocol():
    config = OccludeConfig(prob=0.5)
    assert config.interest == Interest.single and config.label == "matched" and config.observed == "at-t"
    assert config.as_dict()["protocol"] == "paper"
    assert "--interest union" in OccludeConfig(interest="union").as_dict()["protocol"]
    assert resolve_prob(mode="occinf") == 0.0 and resolve_prob(obs="limited") == 1.0 and resolve_prob() == 0.0
    with pytest.raises(OccsimError, match="takes no --prob"):
        resolve_prob(0.5, mode="occinf")


def test_times_all_random_and_every_ego():
    assert parse_times(None) == ((10,), 0)
    assert parse_times(["all"]) == (tuple(range(10, 51)), 0)
    assert parse_times(["random:3"]) == (tuple(range(10, 51)), 3)
    assert parse_times(["10", "30"]) == ((10, 30), 0)
    for bad in (["random:0"], ["all", "10"], ["soon"]):
        with pytest.raises(OccsimError, match="--times"):
            parse_times(bad)
    scene = box_scene([SDC, BUS, [30.0, 5.0, 0.0, 4.5, 1.9]], predict=[2, 0])
    assert egos_of(scene, OccludeConfig(ego="all")) == [0, 2]
    times, k = parse_times(["random:4"])
    config = OccludeConfig(times=times, random_times=k, seed=1)
    drawn = times_of(scene, 0, config)
    assert len(drawn) == 4 and drawn == sorted(set(drawn)) and all(10 <= t <= 50 for t in drawn)
    assert (
        times_of(scene, 0, config) == drawn
        and times_of(scene, 0, OccludeConfig(times=times, random_times=k, seed=2)) != drawn
    )


def test_split_keeps_disjoint_shares_of_the_scenarios():
    ids = [f"{i:016x}" for i in range(2000)]
    train = {i for i in ids if OccludeConfig(split=(0.0, 0.8)).keeps(i)}
    val = {i for i in ids if OccludeConfig(split=(0.8, 1.0)).keeps(i)}
    assert not train & val and len(train | val) == 2000
    assert 0.75 < len(train) / 2000 < 0.85
    with pytest.raises(OccsimError, match="--split"):
        OccludeConfig(split=(0.5, 0.5))
