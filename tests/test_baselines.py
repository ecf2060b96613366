"""The baselines that learn nothing: constant velocity and the lane follower, against paths worked out by hand."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from occsim.model.baselines import SPEEDS, constant_velocity, lane_follower
from occsim.types import MapKind

STEPS = np.arange(1, 41) * 0.1


def _sample(observed, history):
    return SimpleNamespace(observed=np.asarray(observed, bool), history=np.asarray(history, np.float32))


def _example(anchors, agents, targeted, lanes=(), kinds=None):
    count = len(anchors)
    points = np.zeros((len(lanes), max([len(lane) for lane in lanes], default=1), 2), np.float32)
    mask = np.zeros(points.shape[:2], bool)
    for i, lane in enumerate(lanes):
        points[i, : len(lane)], mask[i, : len(lane)] = lane, True
    return {
        "anchors": np.asarray(anchors, np.float32),
        "anchor_agent": np.asarray(agents),
        "occupied": np.asarray(targeted, bool),
        "target_mask": np.repeat(np.asarray(targeted, bool)[:, None], 40, axis=1),
        "target": np.zeros((count, 40, 2), np.float32),
        "map_points": points,
        "map_mask": mask,
        "map_kind": np.asarray(kinds if kinds is not None else [MapKind.LANE] * len(lanes), np.int32),
    }


def test_constant_velocity_moves_each_agent_on_from_its_last_observed_state():
    """Agent 0 is observed at t at (1, 2) moving at (3, 0) m/s; agent 1 was last observed two steps
    before t, at (0, 5) moving at (0, -1); agent 2 was never observed; anchor 3 is free."""
    observed = np.zeros((3, 11), bool)
    observed[0], observed[1, :9] = True, True
    history = np.zeros((3, 11, 5))
    history[0, -1] = [1, 2, 0, 3, 0]
    history[1, 8] = [0, 5, 0, 0, -1]
    found = constant_velocity(
        _sample(observed, history), _example([[1, 2], [4, 4], [9, 9], [7, 7]], [0, 1, 2, -1], [1, 1, 1, 0])
    )
    paths = found["trajectories"][:, 0]
    np.testing.assert_allclose(paths[0], np.stack([1 + 3 * STEPS, np.full(40, 2.0)], -1), atol=1e-5)
    np.testing.assert_allclose(paths[1], np.stack([np.zeros(40), 5 - (STEPS + 0.2)], -1), atol=1e-5)
    assert np.isnan(paths[2]).all() and not paths[3].any()
    assert found["mode_probs"].shape == (4, 1)


def test_the_lane_follower_runs_along_the_nearest_lane_in_its_direction_at_each_speed():
    """A lane runs along +x at y = 0, another along -x at y = 10: a point 1 m above the first follows it,
    1 m to its side, at each speed; a point near the second goes the other way."""
    lanes = [[[0, 0], [50, 0], [100, 0]], [[100, 10], [0, 10]]]
    found = lane_follower(_example([[10, 1], [60, 9]], [0, 0], [1, 1], lanes))
    speeds = np.asarray(SPEEDS)[:, None]
    np.testing.assert_allclose(found["trajectories"][0, ..., 0], 10 + speeds * STEPS, atol=1e-4)
    np.testing.assert_allclose(found["trajectories"][0, ..., 1], 1.0, atol=1e-4)
    np.testing.assert_allclose(found["trajectories"][1, ..., 0], 60 - speeds * STEPS, atol=1e-4)
    np.testing.assert_allclose(found["mode_probs"], 1 / len(SPEEDS))


def test_the_lane_follower_turns_onto_the_lane_that_continues_its_own():
    """The nearest lane ends at (10, 0); one lane goes on straight from there and one turns left: it takes the
    straight one (the smaller turn), then runs on straight past the end of the map."""
    lanes = [[[0, 0], [10, 0]], [[10, 0], [10, 30]], [[10, 0], [20, 0]], [[50, 50], [60, 50]]]
    found = lane_follower(_example([[5, 0]], [0], [1], lanes))
    fastest = found["trajectories"][0, -1]
    np.testing.assert_allclose(fastest, np.stack([5 + SPEEDS[-1] * STEPS, np.zeros(40)], -1), atol=1e-4)


def test_the_lane_follower_follows_a_turning_lane_and_ignores_other_kinds_of_polyline():
    """The lane turns left at (10, 0); a road edge lies nearer the point but is not a lane."""
    lanes = [[[0, 0], [10, 0], [10, 40]], [[0, 0.5], [40, 0.5]]]
    found = lane_follower(_example([[5, 0.4]], [0], [1], lanes, [MapKind.LANE, MapKind.ROAD_EDGE]))
    at_3m_s = found["trajectories"][0, SPEEDS.index(3.0)]
    # 3 m/s: 5 m along the lane to the corner after 1.667 s, then up
    np.testing.assert_allclose(at_3m_s[9], [8.0, 0.4], atol=1e-4)
    np.testing.assert_allclose(at_3m_s[39], [10.0, 0.4 + 12 - 5], atol=1e-4)


@pytest.mark.parametrize("kinds", [[], [MapKind.ROAD_LINE]])
def test_with_no_lane_every_mode_stays_at_the_query_point(kinds):
    lanes = [[[0, 0], [10, 0]]] if kinds else []
    found = lane_follower(_example([[3, 4], [0, 0]], [0, -1], [1, 0], lanes, kinds))
    np.testing.assert_allclose(found["trajectories"][0], np.broadcast_to([3.0, 4.0], (len(SPEEDS), 40, 2)))
    assert not found["trajectories"][1].any()


def test_an_anchor_is_told_the_nearest_lane_point_and_its_direction():
    from occsim.model.lanes import anchor_lanes

    example = _example(
        [[5, 1], [12, 3], [0, 0]],
        [0, 0, 0],
        [1, 1, 1],
        [[[0, 0], [10, 0], [10, 20]], [[0, 5], [4, 5]]],
        [MapKind.LANE, MapKind.ROAD_LINE],
    )
    found = anchor_lanes(example["anchors"], example["map_points"], example["map_mask"], example["map_kind"])
    np.testing.assert_allclose(found, [[0, -1, 1, 0], [-2, 0, 0, 1], [0, 0, 1, 0]], atol=1e-6)
    assert not anchor_lanes(example["anchors"], example["map_points"], example["map_mask"], np.zeros(2)).any()
