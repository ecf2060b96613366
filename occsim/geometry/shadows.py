"""Shadows of boxes seen from the ego, and which agents they hide.

The shadow of a box B seen from the ego centre e, out to a range R, is the set of
points p with ``||p - e|| <= R`` whose segment e->p meets B (B closed) while p
itself lies outside B. A box that contains e casts no shadow. As a polygon, the
shadow is bounded by B's far-side chain between its two extreme silhouette
corners, the two silhouette rays, and an arc of the range circle.

Point tests (:func:`in_shadow`, and :func:`hidden_mask` for the point rules) are
exact: a point outside B is in its shadow when it lies between the two
silhouette rays and past the chord joining the silhouette corners, three cross
products in ego-relative coordinates. The silhouette corners follow from which
of the nine regions around B (in B's frame) holds the ego (the farther of two
corners in line with the ego, so that a silhouette ray never runs back along an
edge of B), and the arc between them is the angle between the two silhouette
rays, which never exceeds pi. Polygons (:func:`shadow_polygons`) sample the
arc every ``GEOMETRY.arc_step_rad``, so they agree with the point test to within
the arc's sagitta (about 2 mm at 60 m and 1 degree). The ``fraction`` rule's
areas are exact too: ``fraction.py`` integrates them about the ego.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from occsim.config import GEOMETRY
from occsim.geometry.boxes import box_corners, in_range, to_box_frame
from occsim.geometry.fraction import covered_fraction

_POINT_KINDS = ("center", "all-corners", "any-corner")
_VALID_FORMS = "'center' (the default), 'all-corners', 'any-corner', or 'fraction:F' with 0 < F <= 1"
_EMPTY = shapely.Polygon()
# Point-rule pairs (occluder state x agent x test point) handled per numpy pass at
# most, which bounds the temporaries to some tens of MB whatever the scene size.
_PAIRS_PER_CHUNK = 1 << 18
# Fractions within this of the threshold count as reaching it, so that a box
# fully in shadow is hidden under 'fraction:1' despite rounding in the areas.
_FRACTION_SLACK = 1e-6


@dataclass(frozen=True)
class VisibilityRule:
    """When an agent counts as hidden.

    Attributes:
        kind: ``"center"`` (its centre is in a shadow), ``"all-corners"`` (each of
            its four corners is in some shadow), ``"any-corner"`` (one corner is),
            or ``"fraction"`` (at least ``fraction`` of its box area is in the
            union of the shadows).
        fraction: the threshold for ``kind == "fraction"``, in (0, 1]; ``None`` otherwise.

    ``str(rule)`` gives the text form that :func:`parse_visibility` reads back.
    """

    kind: str = "center"
    fraction: float | None = None

    def __post_init__(self) -> None:
        if self.kind in _POINT_KINDS:
            if self.fraction is not None:
                raise ValueError(f"visibility rule {self.kind!r} takes no fraction; valid forms: {_VALID_FORMS}")
        elif self.kind == "fraction":
            if self.fraction is None or not 0.0 < self.fraction <= 1.0:
                raise ValueError(f"visibility fraction {self.fraction!r} is not in (0, 1]; valid forms: {_VALID_FORMS}")
            object.__setattr__(self, "fraction", float(self.fraction))
        else:
            raise ValueError(f"unknown visibility rule kind {self.kind!r}; valid forms: {_VALID_FORMS}")

    def __str__(self) -> str:
        if self.kind == "fraction":
            return f"fraction:{self.fraction!r}"
        return self.kind


def parse_visibility(text: str) -> VisibilityRule:
    """Read a visibility rule from its text form (``--visibility`` on the CLI, the manifest).

    Args:
        text: ``"center"``, ``"all-corners"``, ``"any-corner"`` or ``"fraction:F"``
            with 0 < F <= 1; surrounding whitespace and case are ignored.

    Raises:
        ValueError: for any other text, listing the valid forms.
    """
    form = str(text).strip().lower()
    if form in _POINT_KINDS:
        return VisibilityRule(form)
    if form.startswith("fraction:"):
        try:
            value = float(form.removeprefix("fraction:"))
        except ValueError:
            raise ValueError(
                f"visibility rule {text!r}: the fraction is not a number; valid forms: {_VALID_FORMS}"
            ) from None
        return VisibilityRule("fraction", value)
    raise ValueError(f"unknown visibility rule {text!r}; valid forms: {_VALID_FORMS}")


# The silhouette of a box by where the ego lies in the box's frame, indexed by
# 3 * (sx + 1) + (sy + 1) for sx, sy in {-1, 0, 1} (behind, beside, ahead of the
# box; right of, between, left of its sides): the clockwise-most silhouette corner
# (an index into UNIT_CORNERS), and how many far-side edges run counter-clockwise
# from it to the other, the counter-clockwise-most. An ego in line with an edge
# counts as in the corner region, which picks the farther of the two corners in
# line with it: the nearer one would send the silhouette ray back along the
# box's edge, and the polygon would cross itself there. Index 4 (inside) casts nothing.
SILHOUETTE_RIGHT = np.array([3, 2, 2, 3, 0, 1, 0, 0, 1])
SILHOUETTE_EDGES = np.array([2, 3, 2, 3, 0, 3, 2, 3, 2])


def silhouette_region(
    along: np.ndarray, across: np.ndarray, half_length: np.ndarray, half_width: np.ndarray
) -> np.ndarray:
    """``(...)`` the index into :data:`SILHOUETTE_RIGHT` of egos at ``(along, across)`` in their boxes' frames."""
    sx = (along >= half_length).view(np.int8) - (along <= -half_length).view(np.int8)
    sy = (across >= half_width).view(np.int8) - (across <= -half_width).view(np.int8)
    return 3 * sx + sy + 4


def _silhouette(
    ego_xy: np.ndarray, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Corners seen from the ego, and the extreme silhouette corners (see :data:`SILHOUETTE_RIGHT`).

    Args:
        ego_xy: ``(..., 2)`` and boxes ``(..., 5)``, same leading shape.

    Returns:
        ``corners`` ``(..., 4, 2)``, counter-clockwise (exactly :func:`box_corners`, so
        that shadows share the box's edges bit for bit); ``right`` and ``left``
        ``(...)`` int, the indices of the clockwise-most and the counter-clockwise-most
        silhouette corners; ``right_ray`` and ``left_ray`` ``(..., 2)``, those two
        corners relative to the ego.
    """
    corners = box_corners(boxes)
    local = to_box_frame(ego_xy, boxes)
    region = silhouette_region(local[..., 0], local[..., 1], 0.5 * boxes[..., 3], 0.5 * boxes[..., 4])
    right = SILHOUETTE_RIGHT[region]
    left = right + SILHOUETTE_EDGES[region]
    left %= 4
    pick = np.stack([right, left], axis=-1)[..., None]  # (..., 2, 1)
    rays = np.take_along_axis(corners, pick, axis=-2) - ego_xy[..., None, :]
    return corners, right, left, rays[..., 0, :], rays[..., 1, :]


def _span(towards: np.ndarray, right_ray: np.ndarray, left_ray: np.ndarray) -> np.ndarray:
    """``(...)`` the angle (rad) from the clockwise-most silhouette ray to the other.

    Bearings are taken relative to ``towards``, the box centre relative to the ego:
    a box the ego is outside of spans less than pi around it, so they never wrap
    around, not even for a box whose edge runs within rounding of the ego.
    """

    def bearing(ray):
        return np.arctan2(
            towards[..., 0] * ray[..., 1] - towards[..., 1] * ray[..., 0],
            towards[..., 0] * ray[..., 0] + towards[..., 1] * ray[..., 1],
        )

    return np.maximum(bearing(left_ray) - bearing(right_ray), 0.0)


class _Casters:
    """What the point test needs of each shadow, packed in one array so that pairs gather it at once.

    ``table`` is ``(16, ...)`` float, one row per quantity (metres, the vectors
    relative to the ego): ego x, y; the clockwise-most silhouette corner x, y; the
    counter-clockwise-most one x, y; the chord between them x, y; cross(chord,
    clockwise corner), which places the chord's line; the box centre x, y; cos and
    sin of its heading; its half length and half width; 1 where the ego is outside
    the box (it casts a shadow), else 0.
    """

    ROWS = 16

    def __init__(self, table: np.ndarray):
        self.table = table

    @classmethod
    def of(cls, ego_xy: np.ndarray, boxes: np.ndarray) -> _Casters:
        """From ``(..., 2)`` egos and ``(..., 5)`` boxes of the same leading shape."""
        *_, right_ray, left_ray = _silhouette(ego_xy, boxes)
        table = np.empty((cls.ROWS, *boxes.shape[:-1]))
        ego = np.moveaxis(ego_xy, -1, 0)
        table[0:2] = ego
        table[2:4] = np.moveaxis(right_ray, -1, 0)
        table[4:6] = np.moveaxis(left_ray, -1, 0)
        np.subtract(table[4:6], table[2:4], out=table[6:8])  # the chord
        table[8] = table[6] * table[3] - table[7] * table[2]
        centre = table[9:11]
        np.subtract(np.moveaxis(boxes[..., :2], -1, 0), ego, out=centre)
        np.cos(boxes[..., 2], out=table[11, ...])
        np.sin(boxes[..., 2], out=table[12, ...])
        np.multiply(np.moveaxis(boxes[..., 3:5], -1, 0), 0.5, out=table[13:15])
        cos, sin, half_length, half_width = table[11:15]
        # the ego in the box's frame is minus the centre there: the test of :func:`in_box`
        table[15] = (np.abs(cos * centre[0] + sin * centre[1]) > half_length) | (
            np.abs(cos * centre[1] - sin * centre[0]) > half_width
        )
        return cls(table)

    def cover(self, points: np.ndarray, range_m: float) -> np.ndarray:
        """Whether ``(..., 2)`` points, broadcast against the casters, lie in their shadows."""
        table = self.table
        x = points[..., 0] - table[0]
        y = points[..., 1] - table[1]
        # Between the silhouette rays and past the chord joining their corners, a point's
        # segment crosses that chord, which lies in the (convex) box; and a segment that
        # meets the box leaves it through the far side, which lies past the chord. The
        # first test rules out most pairs; the others run on the pairs it leaves.
        between = (table[2] * y - table[3] * x >= 0.0) & (x * table[5] - y * table[4] >= 0.0)
        shape = between.shape
        where = np.flatnonzero(between)
        x, y = x.reshape(-1)[where], y.reshape(-1)[where]
        chord_x, chord_y, offset, centre_x, centre_y, cos, sin, half_length, half_width, casts = _at(
            table[6:], where, shape
        )
        past = chord_x * y - chord_y * x <= offset
        near = x * x + y * y <= range_m * range_m
        dx, dy = x - centre_x, y - centre_y
        outside = (np.abs(cos * dx + sin * dy) > half_length) | (np.abs(cos * dy - sin * dx) > half_width)
        covered = np.zeros(between.size, dtype=bool)
        covered[where[past & near & outside & (casts > 0.0)]] = True
        return covered.reshape(shape)


def _at(table: np.ndarray, where: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``(rows, m)``: the columns of a ``(rows, ...)`` table, broadcast to ``shape``, at flat indices ``where``."""
    own = table.shape[1:]
    if own != shape and where.size:
        index = np.unravel_index(where, shape)[len(shape) - len(own) :]
        where = np.ravel_multi_index([i if n > 1 else 0 for i, n in zip(index, own)], own) if own else 0
    return table.reshape(len(table), -1)[:, where]


def in_shadow(
    ego_xy: np.ndarray, points: np.ndarray, boxes: np.ndarray, range_m: float = GEOMETRY.range_m
) -> np.ndarray:
    """Whether points lie in the shadows of boxes seen from the ego centre (exact point test).

    Args:
        ego_xy: ``(..., 2)`` float, the ego centre (m).
        points: ``(..., 2)`` float, the points tested (m).
        boxes: ``(..., 5)`` float, the occluding boxes ``[x, y, heading, length, width]``.
            All three broadcast together and share one frame (world or ego).
        range_m: how far shadows reach from the ego (m).

    Returns:
        ``(...)`` bool: ``||p - e|| <= range_m``, the segment e->p meets the box,
        p is outside the box, and e is outside the box.
    """
    ego_xy = np.asarray(ego_xy, dtype=float)
    boxes = np.asarray(boxes, dtype=float)
    shape = np.broadcast_shapes(ego_xy.shape[:-1], boxes.shape[:-1])
    casters = _Casters.of(np.broadcast_to(ego_xy, (*shape, 2)), np.broadcast_to(boxes, (*shape, 5)))
    return casters.cover(np.asarray(points, dtype=float), range_m)


def _sectors(ego_xy: np.ndarray, start: np.ndarray, span: np.ndarray, range_m: float) -> np.ndarray:
    """``(N,)`` polygons: the range circle's sector from each bearing ``start`` over ``span``, a step wider each way.

    The arc's vertices are those of the circle drawn with one vertex every whole
    arc step of bearing, so that within the sector it is that circle, and
    cutting a shadow by the sector is cutting it by the circle, with fewer
    vertices for GEOS to go through.
    """
    count = math.ceil(2.0 * math.pi / GEOMETRY.arc_step_rad)
    step = 2.0 * math.pi / count
    first = np.floor(start / step).astype(np.int64) - 1
    vertices = np.ceil((start + span) / step).astype(np.int64) + 2 - first  # the arc's, and the centre
    owner = np.repeat(np.arange(len(start)), vertices)
    index = np.arange(owner.size) - np.repeat(np.cumsum(vertices) - vertices, vertices)
    theta = (first[owner] + index) * step
    radius = np.where(index < vertices[owner] - 1, range_m, 0.0)
    coords = ego_xy[owner] + radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return shapely.polygons(shapely.linearrings(coords, indices=owner))


def shadow_polygons(ego_xy: np.ndarray, boxes: np.ndarray, range_m: float = GEOMETRY.range_m) -> np.ndarray:
    """Shadow of each box seen from the ego, as a polygon closed by an arc of the range circle.

    Args:
        ego_xy: ``(2,)`` float, the ego centre (m); or ``(N, 2)``, one ego per box.
        boxes: ``(N, 5)`` float, ``[x, y, heading, length, width]``, same frame as ``ego_xy``.
        range_m: radius of the range circle (m).

    Returns:
        ``(N,)`` object array of ``shapely.Polygon``, empty for a box that contains
        the ego or lies wholly beyond the range, and a ``MultiPolygon`` where the
        range circle cuts a shadow in pieces. Arc vertices are at most
        ``GEOMETRY.arc_step_rad`` apart and lie on the circle.
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    ego = np.broadcast_to(np.asarray(ego_xy, dtype=float), (len(boxes), 2))
    out = np.full(len(boxes), _EMPTY, dtype=object)

    # Nearest distance from the ego to each box: 0 when the ego is inside.
    local = to_box_frame(ego, boxes)
    gap = np.maximum(np.abs(local) - 0.5 * boxes[:, 3:5], 0.0)
    distance = np.hypot(gap[:, 0], gap[:, 1])
    casting = np.flatnonzero((distance > 0.0) & (distance < range_m))
    if casting.size == 0:
        return out
    ego, boxes = ego[casting], boxes[casting]
    corners, right, left, right_ray, left_ray = _silhouette(ego, boxes)
    span = _span(boxes[:, :2] - ego, right_ray, left_ray)
    rows = np.arange(len(boxes))
    start = np.arctan2(right_ray[:, 1], right_ray[:, 0])

    # A corner beyond the arc's chords would fold the polygon: draw those shadows
    # out past the box, then clip them to the range circle.
    reach = np.linalg.norm(corners - ego[:, None], axis=-1).max(axis=1)
    cos_half_step = math.cos(0.5 * GEOMETRY.arc_step_rad)
    clip = reach >= range_m * cos_half_step
    radius = np.where(clip, reach / cos_half_step + 1.0, range_m)

    arc_segments = np.maximum(np.ceil(span / GEOMETRY.arc_step_rad), 1).astype(np.int64)
    chain = (left - right) % 4 + 1  # far-side corners from the left silhouette back to the right
    counts = arc_segments + 1 + chain
    owner = np.repeat(rows, counts)
    position = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    on_arc = position <= arc_segments[owner]
    theta = start[owner] + span[owner] * np.minimum(position / arc_segments[owner], 1.0)
    arc_xy = ego[owner] + radius[owner, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    corner = (left[owner] - (position - arc_segments[owner] - 1)) % 4
    chain_xy = corners[owner, corner]
    coords = np.where(on_arc[:, None], arc_xy, chain_xy)
    polygons = shapely.polygons(shapely.linearrings(coords, indices=owner))
    if clip.any():
        clipped = shapely.intersection(polygons[clip], _sectors(ego[clip], start[clip], span[clip], range_m))
        # Where the circle only grazes the box, the cut also leaves lines and points: keep the area.
        mixed = shapely.get_type_id(clipped) == shapely.GeometryType.GEOMETRYCOLLECTION
        clipped[mixed] = shapely.buffer(clipped[mixed], 0.0)
        polygons[clip] = clipped
    out[casting] = polygons
    return out


def _check_scene(
    ego_xy: np.ndarray, boxes: np.ndarray, valid: np.ndarray, active: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ego_xy = np.asarray(ego_xy, dtype=float)
    boxes = np.asarray(boxes, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    active = np.asarray(active, dtype=bool)
    if boxes.ndim != 3 or boxes.shape[-1] != 5:
        raise ValueError(f"boxes must have shape (A, T, 5) [x, y, heading, length, width], got {boxes.shape}")
    agents, steps = boxes.shape[:2]
    if ego_xy.shape != (steps, 2):
        raise ValueError(f"ego_xy must have shape (T, 2) = ({steps}, 2) to match boxes, got {ego_xy.shape}")
    if valid.shape != (agents, steps):
        raise ValueError(f"valid must have shape (A, T) = ({agents}, {steps}) to match boxes, got {valid.shape}")
    if active.shape != (agents,):
        raise ValueError(f"active must have shape (A,) = ({agents},) to match boxes, got {active.shape}")
    return ego_xy, boxes, valid, active


def _occluder_states(
    ego_xy: np.ndarray, boxes: np.ndarray, valid: np.ndarray, active: np.ndarray, range_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(K,)`` step and agent indices of the shadows that are on, sorted by step."""
    casting = active[:, None] & valid & in_range(ego_xy[None], boxes[..., :2], range_m)
    step, agent = np.nonzero(casting.T)
    return step, agent


def hidden_fraction(
    ego_xy: np.ndarray,
    boxes: np.ndarray,
    valid: np.ndarray,
    active: np.ndarray,
    range_m: float = GEOMETRY.range_m,
) -> np.ndarray:
    """Share of each agent's box area inside the union of the active shadows at its step.

    Arguments as for :func:`hidden_mask`. The areas are exact (see ``fraction.py``): the range
    circle is not drawn with chords, as :func:`shadow_polygons` draws it.

    Returns:
        ``(A, T)`` float in [0, 1]; 0 where ``valid`` is false or the box has no area.
    """
    return _fractions([_check_scene(ego_xy, boxes, valid, active)], range_m)[0]


def _fractions(scenes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], range_m: float) -> list[np.ndarray]:
    """:func:`hidden_fraction` of checked scenes in one pass, each step of each scene a frame."""
    first_frame = np.cumsum([0] + [len(ego_xy) for ego_xy, *_ in scenes])
    states = [np.nonzero(valid) for _, _, valid, _ in scenes]  # (agent, step) of each valid state
    frame = np.concatenate([np.zeros(0, np.int64)] + [f + step for f, (_, step) in zip(first_frame, states)])
    ego = np.concatenate([np.zeros((0, 2))] + [scene[0][step] for scene, (_, step) in zip(scenes, states)])
    boxes = np.concatenate([np.zeros((0, 5))] + [scene[1][agent, step] for scene, (agent, step) in zip(scenes, states)])
    casts = np.concatenate([np.zeros(0, bool)] + [scene[3][agent] for scene, (agent, _) in zip(scenes, states)])
    casts &= in_range(ego, boxes[:, :2], range_m)
    share = covered_fraction(frame, ego, boxes, casts, boxes[:, 3] * boxes[:, 4] > 0.0, range_m)
    fractions = []
    for (_, _, valid, _), (agent, step), end in zip(scenes, states, np.cumsum([len(a) for a, _ in states])):
        fraction = np.zeros(valid.shape)
        fraction[agent, step] = share[end - len(agent) : end]
        fractions.append(fraction)
    return fractions


def _hidden_points(
    ego_xy: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    step: np.ndarray,
    agent: np.ndarray,
    table: np.ndarray,
    range_m: float,
) -> np.ndarray:
    """``(A, T, P)`` bool: point p of agent i at step s lies in the shadow of some listed occluder j != i.

    ``points`` is ``(A, T, P, 2)``; ``step`` and ``agent`` list the occluder states,
    and ``table`` is their :class:`_Casters` table. Only valid agent states with a
    point in range are tested: no other can be hidden.
    """
    agents, steps, per_agent = points.shape[:3]
    hidden = np.zeros((agents, steps, per_agent), dtype=bool)
    if step.size == 0:
        return hidden
    tested = valid & in_range(ego_xy[None, :, None, :], points, range_m).any(axis=-1)
    seen = np.flatnonzero(tested.any(axis=1))  # the agents with a state that may be hidden
    tested, points = tested[seen], points[seen]
    chunk = max(1, _PAIRS_PER_CHUNK // max(1, seen.size * per_agent))
    for begin in range(0, step.size, chunk):
        window = slice(begin, begin + chunk)
        at = step[window]
        # every such agent against every occluder state of the window, at that state's step: (A', k, P)
        shadowed = _Casters(table[:, None, window, None]).cover(points[:, at], range_m)
        shadowed &= (tested[:, at] & (agent[None, window] != seen[:, None]))[..., None]
        # the states are sorted by step: fold each step's run of them into that step
        first = np.flatnonzero(np.concatenate([[True], at[1:] != at[:-1]]))
        hidden[seen[:, None], at[first]] |= np.logical_or.reduceat(shadowed, first, axis=1)
    return hidden


def hidden_mask(
    ego_xy: np.ndarray,
    boxes: np.ndarray,
    valid: np.ndarray,
    active: np.ndarray,
    rule: VisibilityRule | str = "center",
    range_m: float = GEOMETRY.range_m,
) -> np.ndarray:
    """Which agents the active shadows hide from the ego, at each step.

    Agent j casts a shadow at step s when ``active[j]``, ``valid[j, s]`` and its
    centre is within ``range_m`` of the ego. Agent i is hidden at step s when
    ``valid[i, s]`` and its test points (by ``rule``) lie in the shadow of some
    caster j != i; hidden agents still cast. Exclude the ego by setting its
    ``active`` entry false and ignoring its row.

    Args:
        ego_xy: ``(T, 2)`` float, the ego centre at each step (m).
        boxes: ``(A, T, 5)`` float, ``[x, y, heading, length, width]`` of every agent, same frame.
        valid: ``(A, T)`` bool, which states exist.
        active: ``(A,)`` bool, whose shadows are on for the whole sample.
        rule: a :class:`VisibilityRule` or its text form (see :func:`parse_visibility`).
        range_m: how far shadows reach and how near a caster must be (m).

    Returns:
        ``(A, T)`` bool; false wherever ``valid`` is false.
    """
    return hidden_masks([(ego_xy, boxes, valid, active)], rule, range_m)[0]


def hidden_masks(
    scenes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    rule: VisibilityRule | str = "center",
    range_m: float = GEOMETRY.range_m,
) -> list[np.ndarray]:
    """:func:`hidden_mask` of several scenes, ``(ego_xy, boxes, valid, active)`` each, in one pass.

    The shadows of all the scenes' occluder states are set up together, which
    spares the fixed cost of the numpy calls per scene: a batch of samples costs
    less than the same samples one by one.
    """
    if not isinstance(rule, VisibilityRule):
        rule = parse_visibility(rule)
    scenes = [_check_scene(*scene) for scene in scenes]
    if rule.kind == "fraction":
        fractions = _fractions(scenes, range_m)
        return [valid & (f >= rule.fraction - _FRACTION_SLACK) for (_, _, valid, _), f in zip(scenes, fractions)]
    states = [_occluder_states(*scene, range_m) for scene in scenes]
    counts = [len(step) for step, _ in states]
    table = np.zeros((_Casters.ROWS, 0))
    if sum(counts):
        table = _Casters.of(
            np.concatenate([ego_xy[step] for (ego_xy, *_), (step, _) in zip(scenes, states)]),
            np.concatenate([boxes[agent, step] for (_, boxes, *_), (step, agent) in zip(scenes, states)]),
        ).table
    ends = np.cumsum(counts)
    masks = []
    for (ego_xy, boxes, valid, _), (step, agent), end, count in zip(scenes, states, ends, counts):
        points = boxes[..., None, :2] if rule.kind == "center" else box_corners(boxes)
        hidden = _hidden_points(ego_xy, points, valid, step, agent, table[:, end - count : end], range_m)
        masks.append(valid & (hidden.all(axis=-1) if rule.kind == "all-corners" else hidden.any(axis=-1)))
    return masks
