"""A brute-force reference for the line-of-sight engine, written without any of its code.

Where the engine tests points against each box's silhouette rays and chord and
draws shadows from its silhouette corners, this module builds each box
with shapely's affine transforms and each shadow as a convex hull: seen from an
ego e outside a convex box B, the set ``{e + l (q - e) : q in B, 1 <= l <= k}``
is convex (a convex combination of two such points is another), so it is the
convex hull of B and of B scaled about e by k. With k large enough to put the
scaled copy beyond twice the range, that hull minus B, cut at the range, is the
shadow. Point tests use shapely's exact predicates and an exact distance to e;
only the areas of the ``fraction`` rule use a polygonal circle (shapely's buffer,
vertices about 0.35 degrees apart, so a different approximation from the
engine's), and snap-rounded overlays.

Everything loops in Python over agents, steps and points, and reports, next to
each answer, whether it lies within ``margin`` of a boundary where float rounding
may decide it either way, so that tests compare only the unambiguous answers.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import Point

SLIVER_M2 = 1e-9
"""Parts of a reference shadow smaller than this (square metres) are rounding slivers."""
NEAR_CIRCLE_TOLERANCE = 0.02
"""How far the reference's area fraction may be from the engine's for a box that
reaches the range circle, which both cut with chords of different lengths
(sagittas up to ~2 mm at 60 m). Elsewhere both are exact up to rounding."""
GRID = 1e-11
"""Snap-rounding grid of the reference's overlays (m): floating-point overlays can
fail silently where edges of different boxes are collinear, which hypothesis finds."""
ROUNDING_TOLERANCE = 1e-8
FRACTION_SLACK = 1e-6
"""As the engine documents: a fraction this close below the threshold reaches it."""


def box_polygon(box) -> shapely.Polygon:
    """The oriented box ``[x, y, heading, length, width]`` as a shapely polygon."""
    x, y, heading, length, width = (float(v) for v in box)
    upright = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
    return affinity.translate(affinity.rotate(upright, heading, origin=(0, 0), use_radians=True), x, y)


def box_corner_points(box) -> list[tuple[float, float]]:
    """The four corners of a box, in any order."""
    return list(box_polygon(box).exterior.coords)[:4]


class Shadow:
    """The shadow of one box seen from one ego, out to ``range_m``."""

    def __init__(self, ego, box, range_m: float):
        self.ego = Point(float(ego[0]), float(ego[1]))
        self.range_m = float(range_m)
        self.box = box_polygon(box)
        self.ego_gap = self.box.distance(self.ego)
        if self.ego_gap == 0.0:
            self.hull = None
            return
        scale = 2.0 * self.range_m / self.ego_gap + 1.0
        far = affinity.scale(self.box, scale, scale, origin=self.ego)
        self.hull = shapely.union(self.box, far).convex_hull

    def test(self, point, margin: float) -> tuple[bool, bool]:
        """``(in shadow, ambiguous)`` for one point ``(x, y)``."""
        if self.hull is None:
            return False, self.ego_gap < margin
        p = Point(float(point[0]), float(point[1]))
        distance = p.distance(self.ego)
        inside = self.hull.covers(p) and not self.box.covers(p) and distance <= self.range_m
        edge = min(
            self.hull.boundary.distance(p),
            self.box.boundary.distance(p),
            abs(distance - self.range_m),
            self.ego_gap,
        )
        return inside, edge < margin

    def polygon(self) -> shapely.Geometry:
        if self.hull is None:
            return shapely.Polygon()
        disk = self.ego.buffer(self.range_m, quad_segs=256)
        shadow = self.hull.intersection(disk, grid_size=GRID).difference(self.box, grid_size=GRID)
        # snap rounding can leave slivers of no area along the box's near edge: they are not shadow
        parts = shapely.get_parts(shadow)
        return shapely.union_all(parts[shapely.area(parts) > SLIVER_M2])


def in_shadow(ego, point, box, range_m: float, margin: float = 1e-6) -> tuple[bool, bool]:
    """``(in shadow, ambiguous)`` for one point, one box and one ego."""
    return Shadow(ego, box, range_m).test(point, margin)


def shadow_polygon(ego, box, range_m: float) -> shapely.Geometry:
    return Shadow(ego, box, range_m).polygon()


def _casters(ego, boxes, valid, active, step: int, range_m: float, margin: float):
    """``(agent, Shadow)`` for each caster at a step, and whether some agent is near the range cut."""
    casters, ambiguous = [], False
    ego_point = Point(float(ego[0]), float(ego[1]))
    for j in range(len(boxes)):
        if not (active[j] and valid[j, step]):
            continue
        distance = Point(float(boxes[j, step, 0]), float(boxes[j, step, 1])).distance(ego_point)
        ambiguous |= abs(distance - range_m) < margin
        if distance <= range_m:
            casters.append((j, Shadow(ego, boxes[j, step], range_m)))
    return casters, ambiguous


def ego_on_a_caster(ego_xy, boxes, valid, active, margin: float = 1e-6) -> bool:
    """Whether the ego lies within ``margin`` of an active box: whether it casts may go either way."""
    for s in range(len(ego_xy)):
        ego = Point(float(ego_xy[s][0]), float(ego_xy[s][1]))
        for j in range(len(boxes)):
            if active[j] and valid[j, s] and box_polygon(boxes[j, s]).exterior.distance(ego) < margin:
                return True
    return False


def fraction_tolerance(ego_xy, boxes, range_m: float) -> np.ndarray:
    """``(A, T)`` how far the engine's area fraction may be from :func:`hidden_fraction`'s."""
    agents, steps = np.shape(boxes)[:2]
    tolerance = np.full((agents, steps), ROUNDING_TOLERANCE)
    for i in range(agents):
        for s in range(steps):
            reach = max(math.dist(ego_xy[s], corner) for corner in box_corner_points(boxes[i, s]))
            if reach > range_m - 0.01:
                tolerance[i, s] = NEAR_CIRCLE_TOLERANCE
    return tolerance


def hidden_fraction(ego_xy, boxes, valid, active, range_m: float) -> np.ndarray:
    """``(A, T)`` share of each valid box inside the union of the other agents' shadows."""
    agents, steps = np.shape(valid)
    fraction = np.zeros((agents, steps))
    for s in range(steps):
        casters, _ = _casters(ego_xy[s], boxes, valid, active, s, range_m, 0.0)
        polygons = {j: shadow.polygon() for j, shadow in casters}
        for i in range(agents):
            if not valid[i, s]:
                continue
            box = box_polygon(boxes[i, s])
            union = shapely.union_all([polygon for j, polygon in polygons.items() if j != i], grid_size=GRID)
            fraction[i, s] = box.intersection(union, grid_size=GRID).area / box.area
    return fraction


def hidden_mask(ego_xy, boxes, valid, active, rule: str, range_m: float, margin: float = 1e-6):
    """``(hidden, ambiguous)``, both ``(A, T)`` bool, for the text form of a visibility rule."""
    ego_xy, boxes = np.asarray(ego_xy, float), np.asarray(boxes, float)
    valid, active = np.asarray(valid, bool), np.asarray(active, bool)
    agents, steps = valid.shape
    hidden = np.zeros((agents, steps), dtype=bool)
    ambiguous = np.zeros((agents, steps), dtype=bool)
    if rule.startswith("fraction:"):
        threshold = float(rule.split(":")[1]) - FRACTION_SLACK
        fraction = hidden_fraction(ego_xy, boxes, valid, active, range_m)
        near = np.abs(fraction - threshold) < fraction_tolerance(ego_xy, boxes, range_m)
        return valid & (fraction >= threshold), valid & near
    for s in range(steps):
        casters, near_cut = _casters(ego_xy[s], boxes, valid, active, s, range_m, margin)
        for i in range(agents):
            if not valid[i, s]:
                continue
            points = [boxes[i, s, :2]] if rule == "center" else box_corner_points(boxes[i, s])
            covered = []
            for point in points:
                tests = [shadow.test(point, margin) for j, shadow in casters if j != i]
                covered.append(any(inside for inside, _ in tests))
                ambiguous[i, s] |= any(edge for _, edge in tests)
            hidden[i, s] = all(covered) if rule == "all-corners" else any(covered)
            ambiguous[i, s] |= near_cut
    return hidden, ambiguous


def arc_sagitta(range_m: float, step_rad: float) -> float:
    """Largest gap between an arc of the circle and its chords ``step_rad`` apart (m)."""
    return range_m * (1.0 - math.cos(step_rad / 2))
