"""Union of the shadows of boxes seen from one ego, built from their polar envelope.

Along the ray from the ego at bearing t, a box's shadow is ``(far(t), R]``, beyond the point where
the ray leaves the box through its far-side chain, so the union of all shadows along it is
``(min far(t), R]``: the union is bounded by the lower envelope of the far chains, radial segments
where coverage starts or ends or the nearest chain changes, and arcs of the range circle. The
bearings of every chain vertex and of every crossing of a chain with the range circle or with
another box's chain cut the circle into elementary intervals, on each of which one chain edge is
nearest and stays on one side of the circle; it is found by evaluating every chain at the
interval's middle bearing (dense numpy, intervals x boxes). Each run of covered intervals becomes a
polygon, the envelope one way and the arc back with vertices at every breakpoint and at most
``GEOMETRY.arc_step_rad`` apart (so no chord of the arc cuts the envelope); coverage all the way
round gives the disk with a hole. The few configurations this does not build cleanly (the envelope
touching the circle inside a run, boxes of zero size, a result GEOS finds invalid) go to
``shapely.union_all(shadow_polygons(...))``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import shapely

from occsim.config import GEOMETRY
from occsim.geometry.boxes import UNIT_CORNERS
from occsim.geometry.shadows import SILHOUETTE_EDGES, SILHOUETTE_RIGHT, shadow_polygons, silhouette_region

_EMPTY = shapely.Polygon()
_TWO_PI = 2.0 * math.pi
# Breakpoints closer than this (rad) are merged, so that every interval has room for a middle
# bearing and rays on either side of it are told apart; it moves the envelope by < 1e-8 m at 60 m.
_MERGE_RAD = 1e-10
# Envelope points within this share of the range of the circle are put on it, bit for bit where the
# arc has a vertex at the same bearing (< 1e-7 m at 60 m).
_SNAP = 1e-9
# The two envelope points at a breakpoint within this share of their distance from the ego are one
# point (the same chain, or two that cross there), not a spike of rounding.
_JOIN = 1e-9
# Per silhouette region (see shadows.py): the chain corners from the clockwise-most silhouette
# corner on, then the near one, and which of them are vertices of the chain and which edges far.
_CHAIN = UNIT_CORNERS[(SILHOUETTE_RIGHT[:, None] + np.arange(4)) % 4]  # (9, 4, 2)
_CHAIN_X, _CHAIN_Y = _CHAIN[..., 0], _CHAIN[..., 1]
_IS_VERTEX = np.arange(4) <= SILHOUETTE_EDGES[:, None]  # (9, 4)
_IS_FAR = np.arange(3) < SILHOUETTE_EDGES[:, None]  # (9, 3)
_PLUS_MINUS = np.array([-1.0, 1.0])[:, None, None]
_any, _all = np.logical_or.reduce, np.logical_and.reduce  # without the wrappers of .any(), .all()
_min, _max = np.minimum.reduce, np.maximum.reduce
_ZERO_ONE = np.array([0, 1])
_TRUE = np.array([True])


def shadow_union(ego_xy: np.ndarray, boxes: np.ndarray, range_m: float = GEOMETRY.range_m) -> shapely.Geometry:
    """Union of the shadows of boxes seen from one ego; ``union_all(shadow_polygons(...))``, faster.

    Args:
        ego_xy: ``(2,)`` float, the ego centre (m).
        boxes: ``(N, 5)`` float, ``[x, y, heading, length, width]`` (m, rad), same frame as ``ego_xy``.
        range_m: radius of the range circle (m).

    Returns:
        A valid ``Polygon`` (with a hole where shadows surround the ego), ``MultiPolygon``, or empty
        ``Polygon``. A box that contains the ego or lies wholly beyond the range casts nothing. Arc
        vertices lie on the circle, at most ``GEOMETRY.arc_step_rad`` apart.
    """
    ego = np.asarray(ego_xy, dtype=float).reshape(2)
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    if len(boxes) == 0:
        return _EMPTY
    with np.errstate(divide="ignore", invalid="ignore"):
        union = _envelope_union(ego, boxes, float(range_m))
    if union is None:
        # GEOS's union can drop a shadow when the same polygon comes twice: give it each box once
        return shapely.union_all(shadow_polygons(ego, np.unique(boxes, axis=0), range_m))
    return union


class _Chains(NamedTuple):
    """The casting boxes' far chains, relative to the ego: ``(M, 4)`` corners, ``(M, 3)`` edges."""

    rows: np.ndarray
    """``(M,)``: 0 .. M - 1."""
    centre: np.ndarray
    """``(M,)`` complex: each box's centre."""
    diagonal: np.ndarray
    """``(M,)``: each box's half diagonal, the radius of its circumcircle."""
    corner: np.ndarray
    """``(M, 4)`` complex: from the clockwise-most silhouette corner counter-clockwise to the other, padded with
    the near corner."""
    vertex: np.ndarray
    """``(M, 4)`` bool: which corners are vertices of the chain."""
    bearing: np.ndarray
    """``(M, 4)``: the corners' bearings in [0, 2 pi)."""
    rel: np.ndarray
    """``(M, 4)``: the corners' bearings relative to the first corner, in (-pi, pi]."""
    span: np.ndarray
    """``(M,)``: the relative bearing of each chain's last corner."""
    start: np.ndarray
    """``(M, 3)`` complex: each edge's start."""
    step: np.ndarray
    """``(M, 3)`` complex: each edge's step, NaN for the near edge that pads a two-edge chain."""
    start_flat: np.ndarray
    step_flat: np.ndarray
    offset_flat: np.ndarray
    """``(3M,)``: cross(start, step), where each edge's line is."""


class _Runs(NamedTuple):
    """The covered intervals, run by run (a run starts after an uncovered interval), S of them."""

    sel: np.ndarray
    """``(S,)``: the covered intervals, in ring order."""
    ends: np.ndarray
    """``(S, 2)``: each interval's start and end breakpoint."""
    first: np.ndarray
    """``(S,)`` bool: the interval starts a run."""
    last: np.ndarray
    """``(S,)`` bool: the interval ends a run."""
    steps: np.ndarray
    """``(S,)``: how many arc steps of at most ``GEOMETRY.arc_step_rad`` each interval takes."""
    whole: bool
    """Coverage goes all the way round: one run, without a start."""


class _Envelope(NamedTuple):
    """The envelope at both ends of each covered interval, on the breakpoints' rays: ``(S, 2)`` arrays."""

    radius: np.ndarray
    rays: np.ndarray
    """Unit complex numbers, the breakpoints' bearings."""
    snapped: np.ndarray
    """Bool: the point was put on the range circle."""
    any_snapped: bool
    jumps: np.ndarray
    """The radial segments between two chains, and where the hole's ring closes if it does not join there."""


def _envelope_union(ego: np.ndarray, boxes: np.ndarray, range_m: float) -> shapely.Geometry | None:
    """The union for ``(2,)`` ego and ``(N, 5)`` boxes, or ``None`` where it must fall back to shapely.

    Points are complex numbers ``x + iy`` relative to the ego: ``cross(a, b) = (conj(a) b).imag``.
    """
    casting = _casting(ego, boxes, range_m)
    if casting is None:
        return _EMPTY
    cos, sin, cx, cy, lx, ly, hl, hw = casting
    if not _all(np.minimum(hl, hw) > 0.0):
        return None
    chains = _far_chains(cos, sin, cx, cy, lx, ly, hl, hw)
    phi, width, middle = _intervals(_breakpoints(chains, range_m))
    flat, nearest, covered = _nearest_edges(chains, middle, range_m)
    if not _any(covered):
        return _EMPTY
    runs = _covered_runs(covered, width)
    ray = np.exp(1j * phi)
    envelope = _envelope(chains, flat[runs.sel, nearest[runs.sel]], ray[runs.ends], runs, range_m)
    if envelope is None:
        return None  # the envelope touches the circle inside a run, or the hole touches it
    if envelope.any_snapped:
        # A run of one interval whose envelope is the chord of its arc has no area.
        flat_run = runs.first & runs.last & _all(envelope.snapped, axis=1) & (runs.steps == 1)
        if _any(flat_run):
            if _all(flat_run):
                return _EMPTY
            runs, envelope = _without(runs, envelope, ~flat_run)
    arc, arc_count = _arcs(phi, width, runs, range_m)
    origin = complex(ego[0], ego[1])
    check = _needs_check(width, envelope, range_m, origin)
    lower = (envelope.radius * envelope.rays).ravel()  # (2S,), ascending bearing
    if runs.whole:  # the disk, less the envelope's hole (rings close themselves)
        coords = np.concatenate([arc, lower]) + origin
        return _polygons(coords, (np.array([0, len(arc), len(coords)]), np.array([0, 2])), check)
    return _rings(lower, arc, arc_count, runs.first, origin, check)


def _casting(ego: np.ndarray, boxes: np.ndarray, range_m: float) -> tuple[np.ndarray, ...] | None:
    """The boxes that cast a shadow: their heading's cos and sin, their centre from the ego, the ego in their
    frame (as to_box_frame) and their half length and width; ``None`` where none does.

    A box casts when its distance from the ego (as shadow_polygons measures it) is above 0 and below the range.
    """
    cos, sin = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    cx, cy = boxes[:, 0] - ego[0], boxes[:, 1] - ego[1]
    lx, ly = -(cos * cx + sin * cy), sin * cx - cos * cy
    hl, hw = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
    distance = np.hypot(np.maximum(np.abs(lx) - hl, 0.0), np.maximum(np.abs(ly) - hw, 0.0))
    casting = (distance > 0.0) & (distance < range_m)
    if _all(casting):
        return cos, sin, cx, cy, lx, ly, hl, hw
    if not _any(casting):
        return None
    return tuple(a[casting] for a in (cos, sin, cx, cy, lx, ly, hl, hw))


def _far_chains(
    cos: np.ndarray,
    sin: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    lx: np.ndarray,
    ly: np.ndarray,
    hl: np.ndarray,
    hw: np.ndarray,
) -> _Chains:
    """The far chains of the casting boxes (``_casting``'s arrays), their bearings and their edges."""
    rows = np.arange(len(cx))
    region = silhouette_region(lx, ly, hl, hw)
    centre = cx + 1j * cy
    along = (cos + 1j * sin) * hl
    across = 1j * (hw / hl) * along
    corner = centre[:, None] + (_CHAIN_X[region] * along[:, None] + _CHAIN_Y[region] * across[:, None])
    bearing = np.arctan2(corner.imag, corner.real) % _TWO_PI
    turn = corner * corner[:, :1].conj()
    rel = np.arctan2(turn.imag, turn.real)
    start = corner[:, :3]
    step = np.where(_IS_FAR[region], corner[:, 1:] - start, np.nan)
    start_flat, step_flat = start.ravel(), step.ravel()
    span = rel[rows, SILHOUETTE_EDGES[region]]
    offset_flat = (start_flat.conj() * step_flat).imag
    diagonal = np.hypot(hl, hw)
    vertex = _IS_VERTEX[region]
    return _Chains(
        rows, centre, diagonal, corner, vertex, bearing, rel, span, start, step, start_flat, step_flat, offset_flat
    )


def _breakpoints(chains: _Chains, range_m: float) -> np.ndarray:
    """The bearings, unsorted, of every chain vertex and every crossing of a chain with the range circle or
    with another chain."""
    breaks = [chains.bearing[chains.vertex]]
    start, step = chains.start, chains.step
    # Crossings with the range circle, of the chains with a corner beyond it.
    reach = np.abs(chains.corner)
    beyond = _any(reach > range_m, axis=1)
    if _any(beyond):
        s, d = start[beyond], step[beyond]
        a, b = (d * d.conj()).real, (s.conj() * d).real
        root = np.sqrt(b * b - a * (reach[beyond, :3] ** 2 - range_m * range_m))  # NaN where it misses
        lam = (_PLUS_MINUS * root - b) / a  # (2, m, 3)
        hits = (s + lam * d)[np.abs(lam - 0.5) < 0.5]
        breaks.append(np.arctan2(hits.imag, hits.real) % _TWO_PI)
    # Crossings of two chains, which needs the boxes to overlap: of pairs whose circumcircles meet.
    centre, rows = chains.centre, chains.rows
    reach = chains.diagonal * (1.0 + 1e-9) + 1e-9
    near = np.abs(centre[:, None] - centre) <= reach[:, None] + reach
    near &= rows[:, None] < rows  # each pair once
    first, second = near.nonzero()
    if first.size:
        a, da = start[first, :, None], step[first, :, None]  # (P, 3, 1)
        b, db = start[second, None, :], step[second, None, :]  # (P, 1, 3)
        det = (da.conj() * db).imag
        gap = (b - a).conj()
        t, u = (gap * db).imag / det, (gap * da).imag / det
        hit = (np.minimum(t, u) >= 0.0) & (np.maximum(t, u) <= 1.0)
        if _any(hit, axis=None):
            hits = (a + t * da)[hit]
            breaks.append(np.arctan2(hits.imag, hits.real) % _TWO_PI)
    return np.concatenate(breaks)


def _intervals(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The elementary intervals ``[phi[k], phi[k + 1])``, cyclic, between the breakpoints, close ones merged:
    ``(phi, width, middle bearing)``, K each."""
    phi.sort()
    gaps = phi[1:] - phi[:-1]
    if _any(gaps <= _MERGE_RAD):
        phi = phi[np.concatenate(([True], gaps > _MERGE_RAD))]
        gaps = phi[1:] - phi[:-1]
    if len(phi) > 1 and phi[-1] - phi[0] >= _TWO_PI - _MERGE_RAD:
        phi, gaps = phi[:-1], gaps[:-1]
    width = np.concatenate((gaps, (phi[0] + _TWO_PI - phi[-1],)))
    middle = phi + 0.5 * width
    if middle[-1] >= _TWO_PI:
        middle[-1] -= _TWO_PI
    return phi, width, middle


def _nearest_edges(chains: _Chains, middle: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest chain edge at each interval's middle bearing, ``(K, M)`` dense: ``(flat, nearest, covered)``.

    ``flat[k, m]`` is the flat index of box m's edge at interval k's middle, ``nearest[k]`` the box whose edge
    is nearest, and ``covered[k]`` whether that edge is inside the range.
    """
    at = middle[:, None] - chains.bearing[:, 0]
    np.add(at, _TWO_PI, out=at, where=at < 0.0)  # from each chain's first corner, [0, 2 pi)
    rel = chains.rel
    flat = np.add(rel[:, 1] < at, rel[:, 2] < at, dtype=np.intp)
    flat += 3 * chains.rows
    r = chains.offset_flat[flat] / (np.exp(-1j * middle)[:, None] * chains.step_flat[flat]).imag
    r[at >= chains.span] = np.inf
    return flat, r.argmin(axis=1), _min(r, axis=1) < range_m


def _covered_runs(covered: np.ndarray, width: np.ndarray) -> _Runs:
    """The covered intervals, run by run from the first that starts one, and the arc steps each takes."""
    intervals = len(covered)
    starts = covered.copy()
    starts[1:] &= ~covered[:-1]
    starts[0] &= not covered[-1]
    whole = not _any(starts)
    if whole:
        sel = np.arange(intervals)
    else:
        begin = int(starts.argmax())
        order = np.arange(begin, begin + intervals)
        order[intervals - begin :] -= intervals
        sel = order[covered[order]]
    ends = sel[:, None] + _ZERO_ONE
    ends[ends == intervals] = 0
    first = starts[sel]
    last = np.concatenate((first[1:], _TRUE))
    steps = np.ceil(width[sel] * (1.0 / GEOMETRY.arc_step_rad)).astype(np.intp)
    return _Runs(sel, ends, first, last, steps, whole)


def _envelope(chains: _Chains, chosen: np.ndarray, rays: np.ndarray, runs: _Runs, range_m: float) -> _Envelope | None:
    """The envelope on the ``(S, 2)`` rays at both ends of each covered interval, along its nearest edge
    (``chosen``, flat), snapped to the circle and joined where two points are one; ``None`` where it touches
    the circle inside a run, or where the hole touches it."""
    s, d = chains.start_flat[chosen, None], chains.step_flat[chosen, None]
    lam = np.fmin(np.fmax((s.conj() * rays).imag / (rays.conj() * d).imag, 0.0), 1.0)  # NaN -> 0
    radius = np.abs(s + lam * d)
    snapped = radius >= range_m * (1.0 - _SNAP)
    any_snapped = _any(snapped, axis=None)
    inner = ~runs.first[1:]  # breakpoints inside a run (all of them, when the run goes all the way round)
    if any_snapped:
        if runs.whole or _any((snapped[:-1, 1] | snapped[1:, 0]) & inner):
            return None
        radius[snapped] = range_m
    end, begin = radius[:-1, 1], radius[1:, 0]
    jump = np.abs(begin - end)
    join = inner & (jump <= _JOIN * end)
    radius[1:, 0][join] = end[join]
    jumps = jump[inner & ~join]  # the radial segments between two chains
    if runs.whole:  # the hole's ring closes at the first breakpoint
        wrap = abs(radius[0, 0] - radius[-1, 1])
        if wrap <= _JOIN * radius[-1, 1]:
            radius[0, 0] = radius[-1, 1]
        else:
            jumps = np.concatenate((jumps, (wrap,)))
    return _Envelope(radius, rays, snapped, any_snapped, jumps)


def _without(runs: _Runs, envelope: _Envelope, keep: np.ndarray) -> tuple[_Runs, _Envelope]:
    """The runs and their envelope, of the intervals ``keep`` holds only."""
    runs = runs._replace(
        sel=runs.sel[keep], ends=runs.ends[keep], first=runs.first[keep], last=runs.last[keep], steps=runs.steps[keep]
    )
    envelope = envelope._replace(radius=envelope.radius[keep], rays=envelope.rays[keep], snapped=envelope.snapped[keep])
    return runs, envelope


def _arcs(phi: np.ndarray, width: np.ndarray, runs: _Runs, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The arc over each covered interval, ascending: equal steps from its start, and its end where a run
    ends. ``(points, count per interval)``."""
    sel, steps = runs.sel, runs.steps
    closing = runs.last if not runs.whole else np.zeros(len(sel), dtype=bool)
    arc_count = steps + closing
    arc_end = arc_count.cumsum()
    owner = np.arange(len(sel)).repeat(arc_count)
    theta = (np.arange(arc_end[-1]) - (arc_end - arc_count)[owner]) * (width[sel] / steps)[owner] + phi[sel][owner]
    theta[arc_end[closing] - 1] = phi[runs.ends[closing, 1]]
    return range_m * np.exp(1j * theta), arc_count


def _needs_check(width: np.ndarray, envelope: _Envelope, range_m: float, origin: complex) -> bool:
    """Whether rounding may have broken the polygon, so that GEOS must check it.

    Rounding can only break it where two of its features come within a few ulps: check with GEOS only
    where the narrowest wedge, the smallest radial jump or the closest approach of the envelope to the
    circle is under a million ulps of the coordinates.
    """
    radius, jumps = envelope.radius, envelope.jumps
    if envelope.any_snapped:
        inside = _max(np.where(envelope.snapped, 0.0, radius), axis=None)
    else:
        inside = _max(radius, axis=None)
    fine = min(_min(width) * _min(radius, axis=None), range_m - inside, _min(jumps) if jumps.size else np.inf)
    return fine < 2e-10 * (abs(origin) + range_m)


def _rings(
    lower: np.ndarray, arc: np.ndarray, arc_count: np.ndarray, first: np.ndarray, origin: complex, check: bool
) -> shapely.Geometry | None:
    """One ring per run, its envelope out (``lower``) and its arc back (rings close themselves): a
    ``Polygon``, or a ``MultiPolygon`` of several."""
    run_start = first.nonzero()[0]
    runs = len(run_start)
    run_arc = np.add.reduceat(arc_count, run_start)
    arc_before = run_arc.cumsum() - run_arc
    run_end = np.concatenate((run_start[1:], (len(first),)))
    ring_end = 2 * run_end + arc_before + run_arc
    coords = np.empty(ring_end[-1], dtype=complex)
    coords[np.arange(len(lower)) + arc_before.repeat(2 * (run_end - run_start))] = lower
    coords[(ring_end + arc_before - 1).repeat(run_arc) - np.arange(len(arc))] = arc  # the arc runs back
    coords += origin
    rings = np.concatenate(([0], ring_end))
    if runs == 1:
        return _polygons(coords, (rings, np.array([0, 1])), check)
    return _polygons(coords, (rings, np.arange(runs + 1), np.array([0, runs])), check)


def _polygons(coords: np.ndarray, offsets: tuple[np.ndarray, ...], check: bool) -> shapely.Geometry | None:
    """A ``Polygon`` (two offset arrays) or ``MultiPolygon`` (three) from complex ``coords``.

    ``None`` where ``check`` and GEOS finds it invalid.
    """
    kind = shapely.GeometryType.POLYGON if len(offsets) == 2 else shapely.GeometryType.MULTIPOLYGON
    union = shapely.from_ragged_array(kind, coords.view(float).reshape(-1, 2), offsets)[0]
    return None if check and not shapely.is_valid(union) else union
