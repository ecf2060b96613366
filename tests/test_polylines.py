"""The map within range: cropping, the ego frame, the split into runs and the greedy thinning."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from occsim.geometry.frames import to_ego
from occsim.geometry.polylines import polylines_in_range

PROPERTY = settings(max_examples=200, deadline=None)


def reference(points, offsets, pose, range_m, spacing):
    """One point at a time: each run of a feature's consecutive points in range, thinned greedily."""
    xy = to_ego(points[:, :2], pose)
    runs = []
    for f in range(len(offsets) - 1):
        previous = None
        for i in range(offsets[f], offsets[f + 1]):
            x, y = xy[i]
            dx, dy = points[i, 0] - pose[0], points[i, 1] - pose[1]
            if not (abs(dx) <= range_m and abs(dy) <= range_m and x**2 + y**2 <= range_m**2):
                continue
            if previous != i - 1:
                runs.append((f, []))
            runs[-1][1].append((x, y))
            previous = i
    kept, starts, feature = [], [0], []
    for f, run in runs:
        last = run[0]
        kept.append(last)
        for j, p in enumerate(run[1:], 1):
            if j == len(run) - 1 or (p[0] - last[0]) ** 2 + (p[1] - last[1]) ** 2 >= spacing**2:
                kept.append(p)
                last = p
        starts.append(len(kept))
        feature.append(f)
    return np.array(kept, np.float32).reshape(-1, 2), np.array(starts), np.array(feature)


@st.composite
def maps(draw):
    """Features of 0 to 30 points, random walks with steps of 0 to 3 m (some repeated points), near the origin."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    lengths = rng.integers(0, 31, draw(st.integers(0, 8)))
    lengths[rng.random(len(lengths)) < 0.2] = 1
    starts = rng.uniform(-40, 40, (len(lengths), 2))
    parts = []
    for start, n in zip(starts, lengths):
        angle = rng.uniform(-math.pi, math.pi) + np.cumsum(rng.normal(0, 0.3, n))
        step = rng.choice([0.0, 0.5, 1.0, 3.0], n) * rng.random(n)
        walk = start + np.cumsum(np.stack([np.cos(angle), np.sin(angle)], -1) * step[:, None], axis=0)
        parts.append(np.concatenate([walk, rng.normal(0, 1, (n, 1))], axis=1))
    points = np.concatenate(parts) if parts else np.zeros((0, 3))
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return points, offsets


@PROPERTY
@given(
    map_=maps(),
    pose=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-math.pi, math.pi)),
    range_m=st.floats(1, 60),
    spacing=st.sampled_from([0.0, 0.7, 1.5, 4.0]),
)
def test_matches_a_point_by_point_reference(map_, pose, range_m, spacing):
    points, offsets = map_
    pose = np.array(pose)
    got = polylines_in_range(points, offsets, pose, range_m, spacing)
    want = reference(points, offsets, pose, range_m, spacing)
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)
    assert got[0].dtype == np.float32 and got[1].dtype == got[2].dtype == np.int64


def test_a_feature_that_leaves_range_and_returns_is_two_polylines_each_thinned():
    x = [-3.0, 0.0, 1.0, 1.3, 2.0, 2.6, 30.0, 5.0, 5.5, 7.0]
    points = np.stack([x, np.zeros(len(x))], axis=1)
    offsets = np.array([0, 0, 1, 10])  # an empty feature, a single point, then the rest
    kept, starts, feature = polylines_in_range(points, offsets, np.array([0.0, 0.0, 0.0]), 10.0, 1.2)
    # 1.0 is nearer than 1.2 to 0.0 and 2.0 to 1.3; 2.6 ends the first run, 7.0 the second
    np.testing.assert_array_equal(kept[:, 0], np.float32([-3.0, 0.0, 1.3, 2.6, 5.0, 7.0]))
    assert starts.tolist() == [0, 1, 4, 6] and feature.tolist() == [1, 2, 2]


def test_the_range_includes_its_boundary_and_points_are_in_the_ego_frame():
    points = np.array([[10.0, 20.0], [10.0, 25.0], [10.0, 26.0]])
    kept, starts, feature = polylines_in_range(points, np.array([0, 3]), np.array([10.0, 20.0, np.pi / 2]), 5.0, 1.0)
    np.testing.assert_allclose(kept, [[0, 0], [5, 0]], atol=1e-6)
    assert starts.tolist() == [0, 2] and feature.tolist() == [0]
