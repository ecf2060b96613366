"""Anchor samplers and occupancy labels."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from occsim.config import ANCHORS
from occsim.occlusion.anchors import corridor, grid_anchors, poisson_anchors, uniform_anchors
from occsim.occlusion.labels import label_footprint, label_matched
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
    points = grid_anchors(shapely.box(0, 0, 3, 3), 1.5)[0]
    expected = [[x, y] for y in (0, 1.5, 3) for x in (0, 1.5, 3)]
    np.testing.assert_allclose(points, expected)


def test_grid_is_aligned_to_the_frame_not_to_the_region():
    points = grid_anchors(shapely.box(0.2, 0.2, 4.0, 2.0), 1.5)[0]
    np.testing.assert_allclose(points, [[1.5, 1.5], [3.0, 1.5]])


def test_grid_defaults_come_from_the_configuration():
    points, step = grid_anchors(shapely.box(0, 0, 6, 6))
    assert step == ANCHORS.grid_spacing_m and len(points) == 25
    points, step = grid_anchors(shapely.Point(0, 0).buffer(60))
    assert 0.95 * ANCHORS.max_anchors <= len(points) <= ANCHORS.max_anchors
    np.testing.assert_allclose(np.round(points / step), points / step, atol=1e-9)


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
    points = grid_anchors(region, spacing, cap=10**6)[0]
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
    points = grid_anchors(region, spacing, cap=10**6)[0]
    np.testing.assert_array_equal(points, brute_force_grid(region, spacing))


def test_grid_beyond_the_cap_coarsens_evenly_and_leaves_no_hole():
    # a region four times what the cap covers at the asked spacing
    region = shapely.Point(0, 0).buffer(math.sqrt(4 * 500 * 1.5**2 / math.pi))
    full, fine = grid_anchors(region, 1.5, cap=10**6)
    capped, step = grid_anchors(region, 1.5, cap=500)
    assert fine == 1.5 and len(full) > 4 * 450
    assert 400 <= len(capped) <= 500
    assert step == pytest.approx(3.0, rel=0.1)
    np.testing.assert_allclose(np.round(capped / step), capped / step, atol=1e-9)  # one regular grid
    probes, _ = grid_anchors(region, 0.5, cap=10**6)
    gap = np.linalg.norm(probes[:, None] - capped[None], axis=-1).min(axis=1)
    # a point whose grid cell lies wholly inside is at most half a diagonal from an anchor
    interior = shapely.intersects_xy(region.buffer(-step * math.sqrt(2)), probes[:, 0], probes[:, 1])
    assert gap[interior].max() <= step / math.sqrt(2) + 1e-9
    assert gap.max() <= step * math.sqrt(2)


@PROPERTY
@given(region=regions(), cap=st.integers(1, 300))
def test_grid_never_exceeds_the_cap_and_reports_its_step(region, cap):
    points, step = grid_anchors(region, 1.5, cap=cap)
    assert len(points) <= cap and step >= 1.5
    np.testing.assert_allclose(points, brute_force_grid(region, step))


@pytest.mark.parametrize("region", EMPTY_REGIONS)
def test_grid_of_an_empty_region_is_empty(region):
    points = grid_anchors(region)[0]
    assert points.shape == (0, 2) and points.dtype == float


def test_grid_rejects_bad_arguments():
    with pytest.raises(ValueError, match="spacing"):
        grid_anchors(shapely.box(0, 0, 1, 1), 0.0)
    with pytest.raises(ValueError, match="cap"):
        grid_anchors(shapely.box(0, 0, 1, 1), 1.0, -1)
    with pytest.raises(ValueError, match="larger spacing"):
        grid_anchors(shapely.box(0, 0, 1e5, 1e5), 1.0, cap=10**9)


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
    points = poisson_anchors(region, spacing, cap=10**6, rng=rng(seed))[0]
    assert len(points) >= 1
    assert inside(region, points).all()
    if len(points) > 1:
        assert pairwise_min_distance(points) >= spacing
    probes = uniform_anchors(region, 300, rng(seed + 1))
    gap = np.linalg.norm(probes[:, None] - points[None], axis=-1).min(axis=1)
    assert (gap > 2 * spacing).mean() <= 0.02
    assert (poisson_anchors(region, spacing, cap=10**6, rng=rng(seed))[0] == points).all()


def test_poisson_reaches_every_piece_of_a_region():
    pieces = [shapely.box(0, 0, 5, 5), shapely.box(40, 0, 42, 2), shapely.Point(-30, 10).buffer(1)]
    points = poisson_anchors(shapely.union_all(pieces), 1.5, rng=rng())[0]
    for piece in pieces:
        assert inside(piece, points).any()


def test_poisson_beyond_the_cap_widens_to_cover_the_region():
    region = shapely.Point(0, 0).buffer(60)
    points = poisson_anchors(region, 1.5, cap=100, rng=rng())[0]
    assert 60 <= len(points) <= 100
    assert pairwise_min_distance(points) >= 1.5
    probes = grid_anchors(region, 5.0, cap=10**6)[0]
    gap = np.linalg.norm(probes[:, None] - points[None], axis=-1).min(axis=1)
    assert gap.max() < 25.0  # a subset crowding one part would leave most of the disk far away


@pytest.mark.parametrize("region", [*EMPTY_REGIONS, shapely.LineString([(0, 0), (5, 5)])])
def test_poisson_in_a_region_without_area_is_empty(region):
    points = poisson_anchors(region, rng=rng())[0]
    assert points.shape == (0, 2) and points.dtype == float


def test_poisson_with_a_zero_cap_is_empty():
    assert poisson_anchors(shapely.box(0, 0, 10, 10), 1.5, 0, rng=rng())[0].shape == (0, 2)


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


def brute_force_matching_cost(distance):
    """The least total distance of a one-to-one matching of min(H, N) agents and anchors."""
    agents, anchors = distance.shape
    if agents <= anchors:
        return min(sum(distance[h, n] for h, n in enumerate(p)) for p in itertools.permutations(range(anchors), agents))
    return min(sum(distance[h, n] for n, h in enumerate(p)) for p in itertools.permutations(range(agents), anchors))


@PROPERTY
@given(
    anchors=st.integers(0, 6).flatmap(
        lambda n: arrays(float, (n, 2), elements=st.floats(-10, 10, allow_subnormal=False))
    ),
    hidden=st.integers(0, 5).flatmap(
        lambda n: arrays(float, (n, 2), elements=st.floats(-10, 10, allow_subnormal=False))
    ),
)
def test_label_matched_is_one_to_one_and_optimal(anchors, hidden):
    occupied, owner = label_matched(anchors, hidden)
    assert owner.dtype == np.int64 and occupied.dtype == bool
    assert (occupied == (owner >= 0)).all()
    owners = owner[occupied]
    assert len(set(owners.tolist())) == len(owners)  # no agent owns two anchors, no anchor has two owners
    assert len(owners) == min(len(anchors), len(hidden))  # every agent has one, while anchors last
    if len(owners):
        distance = np.linalg.norm(hidden[:, None] - anchors[None], axis=-1)
        cost = distance[owners, np.flatnonzero(occupied)].sum()
        assert cost == pytest.approx(brute_force_matching_cost(distance), abs=1e-9)


def test_label_matched_gives_each_of_a_crowd_its_own_anchor():
    # five pedestrians within a metre, whose nearest grid anchor is the same one
    anchors, _ = grid_anchors(shapely.box(-6, -6, 6, 6), 1.5, cap=10**6)
    crowd = np.array([[0.1, 0.1], [0.5, -0.3], [-0.4, 0.2], [0.2, 0.6], [-0.2, -0.5]])
    assert len({int(np.argmin(np.linalg.norm(anchors - c, axis=1))) for c in crowd}) < len(crowd)
    occupied, owner = label_matched(anchors, crowd)
    assert occupied.sum() == 5 and sorted(owner[occupied].tolist()) == [0, 1, 2, 3, 4]
    distance = np.linalg.norm(anchors[occupied] - crowd[owner[occupied]], axis=1)
    assert distance.max() <= 1.5 * 1.5


def test_label_matched_leaves_agents_over_when_anchors_run_out():
    occupied, owner = label_matched(np.array([[0.0, 0.0]]), np.array([[3.0, 0.0], [0.5, 0.0]]))
    assert owner.tolist() == [1]


@pytest.mark.parametrize("labeller, columns", [(label_matched, 2), (label_footprint, 5)])
def test_labels_without_anchors_or_agents_are_empty_or_free(labeller, columns):
    occupied, owner = labeller(np.zeros((0, 2)), np.ones((3, columns)))
    assert occupied.shape == owner.shape == (0,)
    assert occupied.dtype == bool and owner.dtype == np.int64
    occupied, owner = labeller(np.ones((4, 2)), np.zeros((0, columns)))
    assert not occupied.any() and (owner == -1).all() and owner.shape == (4,)


@pytest.mark.parametrize("labeller, columns", [(label_matched, 2), (label_footprint, 5)])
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
    anchors = grid_anchors(shapely.box(-12, -12, 12, 12), 0.75, cap=10**6)[0]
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
