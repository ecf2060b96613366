"""Anchor samplers and occupancy labels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from occsim.anchors import (
    corridor,
    grid_anchors,
    label_footprint,
    label_nearest,
    poisson_anchors,
    uniform_anchors,
)
from occsim.config import ANCHORS
from tests import geometry_reference as ref

PROPERTY = settings(max_examples=100, deadline=None)
EMPTY_REGIONS = [shapely.Polygon(), shapely.MultiPolygon(), shapely.GeometryCollection()]


def rng(seed=0):
    return np.random.default_rng(seed)


def pairwise_min_distance(points):
    gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    return gaps.min()


@st.composite
def regions(draw):
    """A rotated rectangle, a disk, or the union of two of them, within 30 m of the origin."""

    def part():
        x, y = draw(st.floats(-20, 20)), draw(st.floats(-20, 20))
        if draw(st.booleans()):
            return shapely.Point(x, y).buffer(draw(st.floats(0.5, 10)))
        box = [x, y, draw(st.floats(-math.pi, math.pi)), draw(st.floats(0.5, 20)), draw(st.floats(0.5, 8))]
        return ref.box_polygon(box)

    return shapely.union(part(), part()) if draw(st.booleans()) else part()


def inside(region, points):
    return np.array([region.covers(shapely.Point(*p)) for p in points], dtype=bool)


# --- grid ---------------------------------------------------------------------------------------


def test_grid_keeps_the_multiples_of_the_spacing_in_a_closed_region():
    points = grid_anchors(shapely.box(0, 0, 3, 3), 1.5, rng=rng())
    expected = [[x, y] for y in (0, 1.5, 3) for x in (0, 1.5, 3)]
    np.testing.assert_allclose(points, expected)


def test_grid_is_aligned_to_the_frame_not_to_the_region():
    points = grid_anchors(shapely.box(0.2, 0.2, 4.0, 2.0), 1.5, rng=rng())
    np.testing.assert_allclose(points, [[1.5, 1.5], [3.0, 1.5]])


def test_grid_defaults_come_from_the_configuration():
    points = grid_anchors(shapely.Point(0, 0).buffer(60), rng=rng())
    assert len(points) == ANCHORS.max_anchors
    np.testing.assert_allclose(np.round(points / ANCHORS.grid_spacing_m), points / ANCHORS.grid_spacing_m)


def brute_force_grid(region, spacing):
    min_x, min_y, max_x, max_y = region.bounds
    expected = [
        (i * spacing, j * spacing)
        for j in range(math.floor(min_y / spacing) - 1, math.ceil(max_y / spacing) + 2)
        for i in range(math.floor(min_x / spacing) - 1, math.ceil(max_x / spacing) + 2)
        if region.covers(shapely.Point(i * spacing, j * spacing))
    ]
    return np.reshape(expected, (-1, 2))


@PROPERTY
@given(region=regions(), spacing=st.sampled_from([0.7, 1.5, 2.0]))
def test_grid_matches_a_brute_force_scan(region, spacing):
    points = grid_anchors(region, spacing, cap=10**6, rng=rng())
    np.testing.assert_allclose(points, brute_force_grid(region, spacing))


# Regions with vertices, edges and holes on the grid's points and rows, where the scanline
# hands points to the exact test, and geometries it leaves to shapely altogether.
GRID_CASES = {
    "box on the grid": shapely.box(-3.0, -1.5, 4.5, 6.0),
    "triangle with corners on grid points": shapely.Polygon([(0, 0), (9, 3), (3, 7.5)]),
    "horizontal edges along rows": shapely.Polygon([(0, 0), (6, 0), (6, 3), (3, 3), (3, 6), (0, 6)]),
    "local extremes on rows": shapely.Polygon([(0, 0), (3, 3), (6, 0), (6, 6), (3, 4.5), (0, 6)]),
    "holes touching grid points": shapely.Polygon(
        shapely.box(-9, -9, 9, 9).exterior.coords,
        [shapely.box(-6, -6, -1.5, 3).exterior.coords, shapely.Point(3, 3).buffer(2.9).exterior.coords],
    ),
    "pieces touching at a grid point": shapely.MultiPolygon([shapely.box(0, 0, 3, 3), shapely.box(3, 3, 6, 6)]),
    "disk in a hole": shapely.union(
        shapely.difference(shapely.Point(0, 0).buffer(20), shapely.Point(0, 0).buffer(10)),
        shapely.Point(0, 0).buffer(4.5),
    ),
    "sliver": shapely.Polygon([(0, 0), (30, 1e-12), (30, 0)]),
    "far from the origin": shapely.Point(1e5 + 0.3, -2e5).buffer(25),
    "collection": shapely.GeometryCollection(
        [shapely.box(0, 0, 6, 6), shapely.LineString([(-3, -3), (-3, 9)]), shapely.Point(9, 9)]
    ),
    "line": shapely.LineString([(-6, 0), (6, 0), (6, 6)]),
}


@pytest.mark.parametrize("region", GRID_CASES.values(), ids=GRID_CASES.keys())
@pytest.mark.parametrize("spacing", [0.75, 1.5])
def test_grid_takes_the_boundary_of_any_region(region, spacing):
    points = grid_anchors(region, spacing, cap=10**6, rng=rng())
    np.testing.assert_array_equal(points, brute_force_grid(region, spacing))


def test_grid_beyond_the_cap_is_a_sorted_seeded_subset():
    region = shapely.box(-30, -30, 30, 30)
    full = grid_anchors(region, 1.5, cap=10**6, rng=rng())
    capped = grid_anchors(region, 1.5, cap=200, rng=rng(1))
    assert capped.shape == (200, 2)
    rows = np.flatnonzero((full[:, None] == capped[None]).all(-1).any(1))
    assert len(rows) == 200  # every capped point is a grid point, and they keep the grid's order
    assert (capped == full[rows]).all()
    assert (grid_anchors(region, 1.5, cap=200, rng=rng(1)) == capped).all()
    assert not (grid_anchors(region, 1.5, cap=200, rng=rng(2)) == capped).all()


@pytest.mark.parametrize("region", EMPTY_REGIONS)
def test_grid_of_an_empty_region_is_empty(region):
    points = grid_anchors(region, rng=rng())
    assert points.shape == (0, 2) and points.dtype == float


def test_grid_rejects_bad_arguments():
    with pytest.raises(ValueError, match="spacing"):
        grid_anchors(shapely.box(0, 0, 1, 1), 0.0, rng=rng())
    with pytest.raises(ValueError, match="cap"):
        grid_anchors(shapely.box(0, 0, 1, 1), 1.0, -1, rng=rng())
    with pytest.raises(ValueError, match="larger spacing"):
        grid_anchors(shapely.box(0, 0, 1e5, 1e5), 1.0, rng=rng())


# --- uniform ------------------------------------------------------------------------------------


@PROPERTY
@given(region=regions(), count=st.integers(0, 300), seed=st.integers(0, 2**32 - 1))
def test_uniform_draws_the_count_inside_the_region(region, count, seed):
    points = uniform_anchors(region, count, rng(seed))
    assert points.shape == (count, 2)
    assert inside(region, points).all()
    assert (uniform_anchors(region, count, rng(seed)) == points).all()


def test_uniform_spreads_by_area():
    # Two squares, one four times the other's area: the draws split about 4:1, and evenly within each.
    region = shapely.union(shapely.box(0, 0, 2, 2), shapely.box(10, 0, 14, 4))
    points = uniform_anchors(region, 5000, rng())
    big = points[:, 0] >= 10
    assert big.mean() == pytest.approx(0.8, abs=0.02)
    assert points[big].mean(axis=0) == pytest.approx([12, 2], abs=0.1)


@pytest.mark.parametrize("region", [*EMPTY_REGIONS, shapely.LineString([(0, 0), (5, 5)])])
def test_uniform_in_a_region_without_area_is_empty(region):
    points = uniform_anchors(region, 10, rng())
    assert points.shape == (0, 2) and points.dtype == float


def test_uniform_rejects_a_negative_count_and_a_sliver():
    with pytest.raises(ValueError, match="count"):
        uniform_anchors(shapely.box(0, 0, 1, 1), -1, rng())
    sliver = shapely.LineString([(0, 0), (50, 50)]).buffer(1e-5, quad_segs=1)
    with pytest.raises(ValueError, match="bounding box"):
        uniform_anchors(sliver, 10, rng())


# --- poisson ------------------------------------------------------------------------------------


@PROPERTY
@given(region=regions(), spacing=st.sampled_from([1.0, 1.5, 3.0]), seed=st.integers(0, 2**32 - 1))
def test_poisson_points_are_inside_spaced_and_nearly_maximal(region, spacing, seed):
    points = poisson_anchors(region, spacing, cap=10**6, rng=rng(seed))
    assert len(points) >= 1
    assert inside(region, points).all()
    if len(points) > 1:
        assert pairwise_min_distance(points) >= spacing
    probes = uniform_anchors(region, 300, rng(seed + 1))
    gap = np.linalg.norm(probes[:, None] - points[None], axis=-1).min(axis=1)
    assert (gap > 2 * spacing).mean() <= 0.02
    assert (poisson_anchors(region, spacing, cap=10**6, rng=rng(seed)) == points).all()


def test_poisson_reaches_every_piece_of_a_region():
    pieces = [shapely.box(0, 0, 5, 5), shapely.box(40, 0, 42, 2), shapely.Point(-30, 10).buffer(1)]
    points = poisson_anchors(shapely.union_all(pieces), 1.5, rng=rng())
    for piece in pieces:
        assert inside(piece, points).any()


def test_poisson_beyond_the_cap_widens_to_cover_the_region():
    region = shapely.Point(0, 0).buffer(60)
    points = poisson_anchors(region, 1.5, cap=100, rng=rng())
    assert 60 <= len(points) <= 100
    assert pairwise_min_distance(points) >= 1.5
    probes = grid_anchors(region, 5.0, cap=10**6, rng=rng())
    gap = np.linalg.norm(probes[:, None] - points[None], axis=-1).min(axis=1)
    assert gap.max() < 25.0  # a subset crowding one part would leave most of the disk far away


@pytest.mark.parametrize("region", [*EMPTY_REGIONS, shapely.LineString([(0, 0), (5, 5)])])
def test_poisson_in_a_region_without_area_is_empty(region):
    points = poisson_anchors(region, rng=rng())
    assert points.shape == (0, 2) and points.dtype == float


def test_poisson_with_a_zero_cap_is_empty():
    assert poisson_anchors(shapely.box(0, 0, 10, 10), 1.5, 0, rng=rng()).shape == (0, 2)


# --- corridor -----------------------------------------------------------------------------------


def test_corridor_is_a_band_around_the_path():
    band = corridor(np.array([[0, 0], [10, 0], [20, 0]]), 4.0)
    assert band.area == pytest.approx(20 * 4 + math.pi * 4, rel=0.01)
    assert band.covers(shapely.Point(15, 1.9)) and not band.covers(shapely.Point(15, 2.1))


def test_corridor_of_a_stationary_path_is_a_disk():
    for path in ([[3, 4]], [[3, 4]] * 40):
        band = corridor(np.array(path, dtype=float), 2.0)
        assert band.area == pytest.approx(math.pi, rel=0.01)
        assert band.centroid.distance(shapely.Point(3, 4)) < 1e-9


def test_corridor_skips_missing_steps_and_uses_the_configured_width():
    band = corridor(np.array([[0, 0], [np.nan, np.nan], [10, 0]]))
    assert band.area == pytest.approx(
        10 * ANCHORS.corridor_width_m + math.pi * (ANCHORS.corridor_width_m / 2) ** 2, rel=0.01
    )
    assert corridor(np.full((5, 2), np.nan)).is_empty
    assert corridor(np.zeros((0, 2))).is_empty


def test_corridor_rejects_a_width_that_is_not_positive():
    with pytest.raises(ValueError, match="width"):
        corridor(np.zeros((2, 2)), 0.0)


# --- labels -------------------------------------------------------------------------------------

small_points = st.integers(0, 12).flatmap(
    lambda n: arrays(float, (n, 2), elements=st.floats(-10, 10, allow_subnormal=False))
)


@PROPERTY
@given(anchors=small_points, hidden=small_points)
def test_label_nearest_gives_each_anchor_to_the_nearest_of_the_agents_it_is_nearest_to(anchors, hidden):
    occupied, owner = label_nearest(anchors, hidden)
    assert owner.dtype == np.int64 and occupied.dtype == bool
    assert (occupied == (owner >= 0)).all()
    owners = owner[occupied]
    assert len(set(owners.tolist())) == len(owners)  # one anchor per agent at most
    if len(anchors) == 0:
        return
    distance = np.array([[math.dist(h, a) for a in anchors] for h in hidden]).reshape(
        len(hidden), len(anchors)
    )
    # Ties (equal distances) may go either way; everything else is pinned.
    slack = 1e-9
    for n, h in zip(np.flatnonzero(occupied), owners):
        assert distance[h, n] <= distance[h].min() + slack  # it is h's nearest anchor
    for h in range(len(hidden)):
        if h in owners:
            continue
        nearest = np.flatnonzero(distance[h] <= distance[h].min() + slack)
        # h lost its nearest anchor to an agent at least as near.
        assert any(occupied[n] and distance[owner[n], n] <= distance[h, n] + slack for n in nearest)


def test_label_nearest_gives_a_shared_anchor_to_the_nearer_agent():
    anchors = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    hidden = np.array([[3.4, 0.0], [2.9, 0.1], [6.2, 0.0]])
    occupied, owner = label_nearest(anchors, hidden)
    assert occupied.tolist() == [False, True, True]
    assert owner.tolist() == [-1, 1, 2]


@pytest.mark.parametrize("labeller, columns", [(label_nearest, 2), (label_footprint, 5)])
def test_labels_without_anchors_or_agents_are_empty_or_free(labeller, columns):
    occupied, owner = labeller(np.zeros((0, 2)), np.ones((3, columns)))
    assert occupied.shape == owner.shape == (0,)
    assert occupied.dtype == bool and owner.dtype == np.int64
    occupied, owner = labeller(np.ones((4, 2)), np.zeros((0, columns)))
    assert not occupied.any() and (owner == -1).all() and owner.shape == (4,)


@pytest.mark.parametrize("labeller, columns", [(label_nearest, 2), (label_footprint, 5)])
def test_labels_reject_bad_inputs(labeller, columns):
    with pytest.raises(ValueError, match="anchors"):
        labeller(np.ones((4, 3)), np.ones((1, columns)))
    with pytest.raises(ValueError, match="not finite"):
        labeller(np.ones((4, 2)), np.full((1, columns), np.nan))


boxes_strategy = st.integers(0, 5).flatmap(
    lambda n: st.tuples(
        arrays(float, (n, 2), elements=st.floats(-8, 8)),
        arrays(float, (n,), elements=st.floats(-math.pi, math.pi)),
        arrays(float, (n, 2), elements=st.floats(0.5, 6)),
    ).map(lambda parts: np.concatenate([parts[0], parts[1][:, None], parts[2]], axis=1))
)


@PROPERTY
@given(boxes=boxes_strategy)
def test_label_footprint_matches_brute_force(boxes):
    anchors = grid_anchors(shapely.box(-12, -12, 12, 12), 0.75, cap=10**6, rng=rng())
    occupied, owner = label_footprint(anchors, boxes)
    polygons = [ref.box_polygon(box) for box in boxes]
    for n, anchor in enumerate(anchors):
        point = shapely.Point(*anchor)
        holders = [h for h, polygon in enumerate(polygons) if polygon.distance(point) < 1e-9]
        clear = all(polygon.boundary.distance(point) > 1e-9 for polygon in polygons)
        if not clear:
            continue
        assert occupied[n] == bool(holders)
        if holders:
            # The nearest centre owns it; centres equally near may resolve either way in rounding.
            assert owner[n] in holders
            nearest = min(math.dist(anchor, boxes[h, :2]) for h in holders)
            assert math.dist(anchor, boxes[owner[n], :2]) == pytest.approx(nearest, abs=1e-9)
        else:
            assert owner[n] == -1


def test_label_footprint_gives_an_anchor_in_two_boxes_to_the_nearer_centre():
    # The boxes overlap over 0 <= x <= 1.
    anchors = np.array([[0.2, 0.0], [0.8, 0.0], [3.0, 0.0], [10.0, 0.0]])
    boxes = np.array([[-1.0, 0.0, 0.0, 4.0, 2.0], [2.0, 0.0, 0.0, 4.0, 2.0]])
    occupied, owner = label_footprint(anchors, boxes)
    assert occupied.tolist() == [True, True, True, False]
    assert owner.tolist() == [0, 1, 1, -1]
