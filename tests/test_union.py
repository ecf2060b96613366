"""shadow_union against shapely.union_all(shadow_polygons(...)) and against the exact point test."""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from occsim.config import GEOMETRY
from occsim.geometry import box_corners, in_shadow, shadow_polygons, to_box_frame
from occsim.geometry import union as union_module
from occsim.geometry.union import shadow_union

STEP = GEOMETRY.arc_step_rad
ROUNDING_M2 = 1e-6
"""Area the two constructions may differ by away from the range circle (float rounding, merged breakpoints)."""
MARGIN_M = 0.005
"""Points this close to the union's boundary are not compared with the exact point test."""
PROPERTY = settings(max_examples=300, deadline=None)
metres = partial(st.floats, allow_nan=False, allow_infinity=False, allow_subnormal=False)


GRID_M = 1e-10
"""Snap-rounding grid for the overlays that GEOS's floating-point overlay cannot do: it moves no vertex
by more than 1e-10 m, so areas by far less than ROUNDING_M2."""


def overlay(operation, *geometries):
    """A shapely overlay, snap-rounded where the floating-point one fails (degenerate edges in line)."""
    try:
        return operation(*geometries)
    except shapely.errors.GEOSException:
        return operation(*geometries, grid_size=GRID_M)


def reference(ego, boxes, range_m=GEOMETRY.range_m):
    # GEOS's union can drop a shadow when the same polygon comes twice; a union needs each box once
    shadows = shadow_polygons(ego, np.unique(np.asarray(boxes, float).reshape(-1, 5), axis=0), range_m)
    # With the ego in line with an edge to within rounding, a shadow polygon can come out folded: mend it.
    broken = ~shapely.is_valid(shadows)
    shadows[broken] = shapely.make_valid(shadows[broken])
    return overlay(shapely.union_all, shadows)


def covered_bearings(ego, boxes, range_m) -> float:
    """An upper bound on the angle (rad) that the shadows cover: the sum of the casting boxes' spans, at most 2 pi."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    gap = np.maximum(np.abs(to_box_frame(ego, boxes)) - 0.5 * boxes[:, 3:5], 0.0)
    distance = np.hypot(gap[:, 0], gap[:, 1])
    casting = boxes[(distance > 0.0) & (distance < range_m)]
    if len(casting) == 0:
        return 0.0
    # Corner bearings from the bearing of the box's centre: the ego is outside, so they span less than pi.
    rays = box_corners(casting) - ego
    towards = casting[:, None, :2] - ego
    cross = towards[..., 0] * rays[..., 1] - towards[..., 1] * rays[..., 0]
    bearing = np.arctan2(cross, np.einsum("...i,...i->...", towards, rays))
    return min(2.0 * math.pi, float((bearing.max(axis=1) - bearing.min(axis=1)).sum()))


def arc_allowance(ego, boxes, range_m) -> float:
    """How much area two correct arc samplings of the union may differ by (m^2).

    Both polygons lie inside the exact union U (their arc vertices are on the range circle, so
    every chord is inside it, and all other edges are exact), and along each bearing either one
    misses only the part of U beyond the chord of its arc at that bearing. A chord spanning
    d <= STEP cuts off a circular segment of area R^2 (d - sin d) / 2, which per radian of bearing
    grows with d, so each polygon misses at most R^2 (STEP - sin STEP) / (2 STEP) per radian of
    covered bearing, and their symmetric difference is at most twice that. Everything it holds
    lies between the circle and its chords, beyond R cos(STEP / 2) (checked separately).
    """
    return covered_bearings(ego, boxes, range_m) * range_m**2 * (STEP - math.sin(STEP)) / STEP


def inner_disk(ego, range_m) -> shapely.Polygon:
    """A polygon inside the disk of radius ``range_m cos(STEP / 2)``, inside every chord of the arcs."""
    theta = np.linspace(0.0, 2.0 * math.pi, 4096, endpoint=False)
    radius = range_m * math.cos(0.5 * STEP)
    return shapely.Polygon(np.asarray(ego, dtype=float) + radius * np.stack([np.cos(theta), np.sin(theta)], axis=-1))


def assert_same_region(ego, boxes, range_m=GEOMETRY.range_m) -> shapely.Geometry:
    got = shadow_union(ego, boxes, range_m)
    assert shapely.is_valid(got), shapely.is_valid_reason(got)
    assert shapely.get_type_id(got) in (shapely.GeometryType.POLYGON, shapely.GeometryType.MULTIPOLYGON)
    want = reference(ego, boxes, range_m)
    assert (
        shapely.area(overlay(shapely.symmetric_difference, got, want))
        <= arc_allowance(ego, boxes, range_m) + ROUNDING_M2
    )
    # Inside every chord the two agree. Clip each first: GEOS cuts the slivers of a difference unreliably.
    disk = inner_disk(ego, range_m)
    inner = [overlay(shapely.intersection, polygon, disk) for polygon in (got, want)]
    assert shapely.area(overlay(shapely.symmetric_difference, *inner)) <= ROUNDING_M2
    return got


def assert_points_agree(got, ego, boxes, range_m, seed=0, count=2000) -> None:
    """Random points inside every arc chord and away from the boundary: in ``got`` exactly when in_shadow says so."""
    rng = np.random.default_rng(seed)
    ego = np.asarray(ego, dtype=float)
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    radius = (range_m * math.cos(0.5 * STEP) - MARGIN_M) * np.sqrt(rng.random(count))
    theta = rng.uniform(-math.pi, math.pi, count)
    points = ego + radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    exact = in_shadow(ego, points[:, None, :], boxes[None], range_m).any(axis=-1)
    inside = shapely.contains_xy(got, points[:, 0], points[:, 1])
    if got.is_empty:
        assert not exact.any()
        return
    clear = shapely.distance(shapely.boundary(got), shapely.points(points)) > MARGIN_M
    assert np.array_equal(exact[clear], inside[clear])


def arc_gaps(geometry, ego, range_m) -> np.ndarray:
    """Bearing gaps (rad) between consecutive ring vertices that both lie on the range circle."""
    gaps = [np.zeros(0)]
    for polygon in shapely.get_parts(geometry):
        for ring in [polygon.exterior, *polygon.interiors]:
            xy = shapely.get_coordinates(ring) - ego
            on = np.abs(np.hypot(xy[:, 0], xy[:, 1]) - range_m) <= 1e-9 * range_m
            bearing = np.arctan2(xy[:, 1], xy[:, 0])
            gaps.append(np.abs((np.diff(bearing) + math.pi) % (2.0 * math.pi) - math.pi)[on[1:] & on[:-1]])
    return np.concatenate(gaps)


@st.composite
def scenes(draw):
    """An ego and 0-30 boxes of road-user sizes: anywhere, near the ego, across the range circle,
    over other boxes, copies of them, on a grid (edges in line with the ego and with each other),
    or over the ego."""
    range_m = draw(st.sampled_from([GEOMETRY.range_m, GEOMETRY.range_m, 25.0, 80.0]))
    grid = draw(st.booleans())
    far = draw(st.sampled_from([0.0, 0.0, 0.0, 5000.0]))
    if grid:
        ego = np.array([draw(st.integers(-3, 3)), draw(st.integers(-3, 3))], dtype=float) + far
    else:
        ego = np.array([draw(metres(-50.0, 50.0)), draw(metres(-50.0, 50.0))]) + far
    boxes = []
    for _ in range(draw(st.integers(0, 30))):
        kind = draw(st.sampled_from(["anywhere", "near", "range", "over", "copy", "grid", "ego"]))
        heading = draw(metres(-math.pi, math.pi))
        size = [draw(metres(0.5, 8.0)), draw(metres(0.5, 3.0))]
        if kind in ("over", "copy") and boxes:
            base = draw(st.sampled_from(boxes))
            if kind == "copy":
                boxes.append(list(base))
                continue
            offset = np.array(base[:2]) - ego + [draw(metres(-2.0, 2.0)), draw(metres(-2.0, 2.0))]
        elif kind == "grid":
            offset = np.array([draw(st.integers(-20, 20)), draw(st.integers(-20, 20))], dtype=float)
            heading = draw(st.sampled_from([0.0, 0.5 * math.pi]))
            size = [float(draw(st.sampled_from([1, 2, 4]))), float(draw(st.sampled_from([1, 2])))]
        elif kind in ("near", "range"):
            reach = draw(metres(0.0, 4.0)) if kind == "near" else range_m + draw(metres(-4.0, 4.0))
            angle = draw(metres(-math.pi, math.pi))
            offset = reach * np.array([math.cos(angle), math.sin(angle)])
        elif kind == "ego":
            offset = np.array([draw(metres(-0.5, 0.5)), draw(metres(-0.5, 0.5))])
        else:
            offset = np.array([draw(metres(-70.0, 70.0)), draw(metres(-70.0, 70.0))])
        boxes.append([*(ego + offset), heading, *size])
    return ego, np.array(boxes, dtype=float).reshape(-1, 5), range_m


@pytest.mark.slow
@PROPERTY
@given(scenes())
def test_the_union_is_the_shapely_union_and_agrees_with_the_point_test(scene):
    ego, boxes, range_m = scene
    got = assert_same_region(ego, boxes, range_m)
    assert_points_agree(got, ego, boxes, range_m)
    # Where no box comes near the circle, consecutive vertices on it are the ends of an arc chord.
    if (np.hypot(*np.moveaxis(box_corners(boxes) - ego, -1, 0)) < range_m * math.cos(STEP)).all():
        assert (arc_gaps(got, ego, range_m) <= STEP * (1.0 + 1e-9)).all()


def no_fallback(monkeypatch):
    """Make the shapely fallback fail, so that a test sees the fast path do all the work."""

    def refuse(*args, **kwargs):
        raise AssertionError("shadow_union fell back to shapely")

    monkeypatch.setattr(union_module, "shadow_polygons", refuse)


def car(x, y, heading=0.0, length=4.5, width=1.9):
    return [x, y, heading, length, width]


def test_no_boxes_or_no_casting_box_gives_an_empty_polygon(monkeypatch):
    no_fallback(monkeypatch)
    ego = np.zeros(2)
    for boxes in (np.zeros((0, 5)), [car(0.5, 0.0)], [car(80.0, 0.0)], [car(0.0, 61.0)]):
        got = shadow_union(ego, boxes)
        assert got.is_empty and got.geom_type == "Polygon"


def test_one_car_ahead_gives_one_polygon_out_to_the_arc(monkeypatch):
    got = assert_same_region([0.0, 0.0], [car(10.0, 0.0)])
    no_fallback(monkeypatch)
    got = shadow_union([0.0, 0.0], [car(10.0, 0.0)])
    assert got.geom_type == "Polygon" and not got.interiors
    reach = np.hypot(*shapely.get_coordinates(got).T)
    assert reach.max() == pytest.approx(GEOMETRY.range_m, rel=1e-12) and reach.min() == pytest.approx(
        math.hypot(7.75, 0.95)
    )
    assert (arc_gaps(got, np.zeros(2), GEOMETRY.range_m) <= STEP * (1 + 1e-9)).all()


def test_separate_shadows_give_a_multipolygon_and_a_box_across_the_back_wraps(monkeypatch):
    boxes = [car(10.0, 0.0), car(0.0, 15.0, 1.0), car(-12.0, 0.0, 0.3)]  # the last spans bearing +-pi
    got = assert_same_region([0.0, 0.0], boxes)
    assert got.geom_type == "MultiPolygon" and len(got.geoms) == 3
    no_fallback(monkeypatch)
    assert shadow_union([0.0, 0.0], boxes).equals(got)


def test_shadows_all_round_give_a_disk_with_a_hole(monkeypatch):
    angle = np.linspace(0.0, 2.0 * math.pi, 10, endpoint=False)
    boxes = [car(8.0 * math.cos(a), 8.0 * math.sin(a), a + 0.5 * math.pi, 6.0, 2.0) for a in angle]
    got = assert_same_region([0.0, 0.0], boxes)
    assert got.geom_type == "Polygon" and len(got.interiors) == 1
    assert not shapely.intersects_xy(got, 0.0, 0.0)
    assert_points_agree(got, [0.0, 0.0], boxes, GEOMETRY.range_m)
    no_fallback(monkeypatch)
    shadow_union([0.0, 0.0], boxes)


def test_overlapping_boxes_and_boxes_across_the_circle_take_the_fast_path(monkeypatch):
    ego = np.array([3.0, -2.0])
    boxes = np.array(
        [
            car(13.0, -2.0, 0.3),
            car(14.0, -1.0, -0.8),  # crosses the first, so their far sides cross
            car(13.5, -2.5, 1.2, 3.0, 1.0),
            car(62.0, 5.0, 0.2, 8.0, 2.5),  # across the range circle
            car(3.0, 58.5, 0.1, 8.0, 3.0),  # an edge that crosses the circle twice
            car(-20.0, -20.0, 2.0),
        ]
    )
    got = assert_same_region(ego, boxes)
    assert_points_agree(got, ego, boxes, GEOMETRY.range_m)
    no_fallback(monkeypatch)
    assert shadow_union(ego, boxes).equals(got)


def test_degenerate_cases_still_give_the_union():
    # Boxes edge to edge in line with the ego, an exact copy, and one the ego sits on the edge of.
    boxes = [car(10.0, 0.0, 0.0, 4.0, 2.0), car(14.0, 0.0, 0.0, 4.0, 2.0), car(10.0, 0.0, 0.0, 4.0, 2.0)]
    boxes += [car(0.0, 3.0, 0.0, 4.0, 2.0), car(2.0, -6.0, 0.5 * math.pi, 4.0, 2.0), car(-3.0, 0.0, 0.0, 2.0, 2.0)]
    got = assert_same_region([0.0, 1.0], boxes)
    assert_points_agree(got, [0.0, 1.0], boxes, GEOMETRY.range_m)


def test_the_real_scene_in_world_coordinates_without_falling_back(real_record, monkeypatch):
    from occsim.womd.scenario import decode_scenario

    tracks = decode_scenario(real_record).tracks
    rng = np.random.default_rng(0)
    no_fallback(monkeypatch)
    columns = (tracks.x, tracks.y, tracks.heading, tracks.length, tracks.width)
    for ego in range(0, len(tracks), 5):
        for t in (10, 30, 50):
            if not tracks.valid[ego, t]:
                continue
            centre = np.array([tracks.x[ego, t], tracks.y[ego, t]], dtype=float)
            others = tracks.valid[:, t] & (np.hypot(tracks.x[:, t] - centre[0], tracks.y[:, t] - centre[1]) <= 60.0)
            others[ego] = False
            boxes = np.stack([c[others, t] for c in columns], axis=-1).astype(float)
            for p in (0.5, 1.0):
                assert_same_region(centre, boxes[rng.random(len(boxes)) < p])


def test_boxes_of_zero_size_fall_back_to_shapely():
    boxes = [car(10.0, 0.0), car(0.0, 12.0, 0.3, 4.0, 0.0)]  # the second is a line
    got = shadow_union([0.0, 0.0], boxes)
    assert shapely.is_valid(got) and got.equals(reference([0.0, 0.0], boxes))


def test_many_boxes():
    rng = np.random.default_rng(5)
    boxes = np.column_stack(
        [
            rng.uniform(-60, 60, (120, 2)),
            rng.uniform(-math.pi, math.pi, 120),
            rng.uniform(0.5, 8, 120),
            rng.uniform(0.5, 3, 120),
        ]
    )
    got = assert_same_region([0.0, 0.0], boxes)
    assert_points_agree(got, [0.0, 0.0], boxes, GEOMETRY.range_m)
