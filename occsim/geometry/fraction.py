"""The share of each box's area inside the union of the shadows, integrated exactly about the ego.

Along the ray from the ego at bearing t, a caster's shadow is the part of the ray past the point where
it leaves the caster, out to the range R, so the union of the shadows along it is ``(env(t), R]`` with
``env`` the nearest such exit (``union.py`` builds its polygon from the same envelope). A box holds
``[near(t), far(t)]`` of the ray, so its area in the union is the integral over its bearings of
``(min(far, R)^2 - max(near, env)^2) / 2`` where positive.

Between two consecutive breakpoints of a frame (the bearings of the boxes' corners, of crossings of
two boxes' edges, and of crossings of an edge with the range circle) each of ``near``, ``far`` and
``env`` lies on one edge and none of them crosses another or the circle, so their order at the
interval's middle bearing holds all across it. The integral of ``r^2 / 2`` along an edge from bearing
a to b is the area of the triangle of the ego and the edge's points there, ``r(a) r(b) sin(b - a) / 2``,
and along the circle ``R^2 (b - a) / 2``. So the areas are exact, up to rounding, where a polygon
overlay would draw the range circle with chords; an agent's own shadow starts where it leaves its
own box, so it never counts.

Everything is numpy over every frame's boxes at once: a frame is one ego position, one step of one scene.
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi
# Bearing keys are frame * _FRAME_KEY + bearing, with bearings below 4 pi: one sorted array for all frames.
_FRAME_KEY = 16.0
# How far (rad) a box's bearings are widened to find the intervals it may cover: the ray test at each
# interval's middle bearing settles it, so this only needs to exceed the keys' rounding.
_WIDEN = 1e-9
# Edge crossings a little outside the edges (a share of their length) are breakpoints too: one too
# many costs nothing, one missed by rounding would leave a sliver of an interval ordered wrongly.
_EDGE_SLACK = 1e-9
_CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # counter-clockwise


class _Boxes:
    """Boxes relative to their frame's ego: ``(N,)`` arrays of what the ray tests and the integrals use."""

    def __init__(self, frame: np.ndarray, ego_xy: np.ndarray, boxes: np.ndarray):
        self.frame = frame
        self.cx, self.cy = boxes[:, 0] - ego_xy[:, 0], boxes[:, 1] - ego_xy[:, 1]
        self.cos, self.sin = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        self.half = 0.5 * boxes[:, 3:5]  # (N, 2) along, across
        # the ego in each box's own frame
        self.ego_local = np.stack(
            [-(self.cos * self.cx + self.sin * self.cy), self.sin * self.cx - self.cos * self.cy], axis=1
        )
        self.holds_ego = (np.abs(self.ego_local) <= self.half).all(axis=1)
        along, across = self.half[:, None, 0] * _CORNERS[:, 0], self.half[:, None, 1] * _CORNERS[:, 1]
        self.corners = np.stack(
            [
                self.cx[:, None] + self.cos[:, None] * along - self.sin[:, None] * across,
                self.cy[:, None] + self.sin[:, None] * along + self.cos[:, None] * across,
            ],
            axis=-1,
        )  # (N, 4, 2) relative to the ego

    def span(self) -> tuple[np.ndarray, np.ndarray]:
        """``(N,)`` the lowest bearing of each box, in [0, 2 pi), and its highest (rad); all round for a box
        that holds the ego."""
        centre = np.arctan2(self.cy, self.cx)
        x, y = self.corners[..., 0], self.corners[..., 1]
        # corners' bearings from the centre's: a box the ego is outside of spans less than pi
        turn = np.arctan2(self.cx[:, None] * y - self.cy[:, None] * x, self.cx[:, None] * x + self.cy[:, None] * y)
        low = np.where(self.holds_ego, 0.0, (centre + turn.min(axis=1) - _WIDEN) % _TWO_PI)
        width = np.where(self.holds_ego, _TWO_PI, turn.max(axis=1) - turn.min(axis=1) + 2.0 * _WIDEN)
        return low, low + width

    def distance(self, which: np.ndarray, bearing: np.ndarray, axis: np.ndarray, side: np.ndarray) -> np.ndarray:
        """How far from the ego the ray at ``bearing`` meets the line of box ``which``'s face ``(axis, side)``."""
        direction = _local_direction(self.cos[which], self.sin[which], bearing)
        pick = axis[:, None]
        along = np.take_along_axis(direction, pick, axis=1)[:, 0]
        start = np.take_along_axis(self.ego_local[which], pick, axis=1)[:, 0]
        return (side * np.take_along_axis(self.half[which], pick, axis=1)[:, 0] - start) / along


def _local_direction(cos: np.ndarray, sin: np.ndarray, bearing: np.ndarray) -> np.ndarray:
    """``(n, 2)`` the direction of the ray at ``bearing`` in the boxes' frames."""
    ux, uy = np.cos(bearing), np.sin(bearing)
    return np.stack([cos * ux + sin * uy, cos * uy - sin * ux], axis=1)


def _breakpoints(boxes: _Boxes, casts: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(K,)`` frame and bearing in [0, 2 pi) of every corner and crossing where the order along a ray may change."""
    n = len(boxes.frame)
    start = boxes.corners
    step = np.roll(boxes.corners, -1, axis=1) - start  # (N, 4, 2) the edges
    frames, points = [np.repeat(boxes.frame, 4)], [start.reshape(-1, 2)]

    # Edges with the range circle: |s + l d| = R for l in [0, 1].
    a = (step**2).sum(-1)
    b = (start * step).sum(-1)
    c = (start**2).sum(-1) - range_m * range_m
    root = np.sqrt(np.maximum(b * b - a * c, 0.0))
    for sign in (-1.0, 1.0):
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (sign * root - b) / a
        on = (b * b >= a * c) & (np.abs(lam - 0.5) <= 0.5 + _EDGE_SLACK)
        box, edge = np.nonzero(on)
        frames.append(boxes.frame[box])
        points.append(start[box, edge] + lam[box, edge, None] * step[box, edge])

    # Edges of two boxes of a frame, which can only cross where the boxes overlap: of pairs with
    # at least one caster (two boxes that cast nothing do not change the envelope) whose circles meet.
    order = np.argsort(boxes.frame, kind="stable")
    frame = boxes.frame[order]
    end = np.searchsorted(frame, frame, side="right")
    count = end - np.arange(n) - 1
    first = np.repeat(np.arange(n), count)
    second = np.arange(first.size) - np.repeat(np.cumsum(count) - count, count) + first + 1
    first, second = order[first], order[second]
    reach = np.hypot(boxes.half[:, 0], boxes.half[:, 1]) * (1.0 + _EDGE_SLACK)
    gap = np.hypot(boxes.cx[first] - boxes.cx[second], boxes.cy[first] - boxes.cy[second])
    near = (gap <= reach[first] + reach[second]) & (casts[first] | casts[second])
    first, second = first[near], second[near]
    if first.size:
        p, dp = start[first, :, None], step[first, :, None]  # (P, 4, 1, 2)
        q, dq = start[second, None], step[second, None]  # (P, 1, 4, 2)
        det = dp[..., 0] * dq[..., 1] - dp[..., 1] * dq[..., 0]
        gap = q - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (gap[..., 0] * dq[..., 1] - gap[..., 1] * dq[..., 0]) / det
            u = (gap[..., 0] * dp[..., 1] - gap[..., 1] * dp[..., 0]) / det
        hit = (np.abs(t - 0.5) <= 0.5 + _EDGE_SLACK) & (np.abs(u - 0.5) <= 0.5 + _EDGE_SLACK)
        pair, i, j = np.nonzero(hit)
        frames.append(boxes.frame[first[pair]])
        points.append(p[pair, i, 0] + t[pair, i, j, None] * dp[pair, i, 0])

    points = np.concatenate(points)
    return np.concatenate(frames), np.arctan2(points[:, 1], points[:, 0]) % _TWO_PI


def _intervals(frame: np.ndarray, bearing: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(I,)`` frame, start and end bearing of each interval between consecutive breakpoints, the last
    of a frame wrapping round to its first; sorted by frame, then bearing, all below 4 pi."""
    order = np.lexsort((bearing, frame))
    frame, low = frame[order], bearing[order]
    high = np.empty_like(low)
    high[:-1] = low[1:]
    last = np.flatnonzero(np.append(frame[1:] != frame[:-1], True))
    first = np.concatenate([[0], last[:-1] + 1])
    high[last] = low[first] + _TWO_PI
    return frame, low, high


def _pairs(boxes: _Boxes, frame: np.ndarray, middle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P,)`` box and interval of each interval whose middle bearing lies within a box's bearings, in its frame."""
    key = frame * _FRAME_KEY + middle
    base = boxes.frame * _FRAME_KEY
    lowest = np.searchsorted(key, base)
    highest = np.searchsorted(key, base + _FRAME_KEY)
    low, high = boxes.span()
    begins, counts = [], []
    # the middles run once round from the frame's first breakpoint, in [0, 4 pi): a box's bearings
    # may meet them a turn down or up
    for turn in (-_TWO_PI, 0.0, _TWO_PI):
        begin = np.clip(np.searchsorted(key, base + low + turn), lowest, highest)
        end = np.clip(np.searchsorted(key, base + high + turn), begin, highest)
        begins.append(begin)
        counts.append(end - begin)
    begin, count = np.concatenate(begins), np.concatenate(counts)
    box = np.tile(np.arange(len(boxes.frame)), 3).repeat(count)
    interval = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count) + begin.repeat(count)
    return box, interval


def covered_fraction(
    frame: np.ndarray,
    ego_xy: np.ndarray,
    boxes: np.ndarray,
    casts: np.ndarray,
    tested: np.ndarray,
    range_m: float,
) -> np.ndarray:
    """Share of each tested box's area inside the union of the shadows its frame's casters cast.

    Args:
        frame: ``(N,)`` int, the frame (ego position) of each box.
        ego_xy: ``(N, 2)`` float, the ego centre of each box's frame (m).
        boxes: ``(N, 5)`` float, ``[x, y, heading, length, width]`` (m, rad), in the same frame as ``ego_xy``.
        casts: ``(N,)`` bool, the box casts a shadow (one that holds its frame's ego casts none).
        tested: ``(N,)`` bool, the box's share is wanted (it must have an area).
        range_m: how far shadows reach from the ego (m).

    Returns:
        ``(N,)`` float in [0, 1]; 0 where not ``tested``.
    """
    frame, ego_xy, boxes = np.asarray(frame, np.int64), np.asarray(ego_xy, float), np.asarray(boxes, float)
    casts, tested = np.asarray(casts, bool), np.asarray(tested, bool)
    fraction = np.zeros(len(frame))
    # Only frames with a caster, and in them only the boxes that cast or come within range, take part.
    reach = np.hypot(*(boxes[:, :2] - ego_xy).T) - 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    keep = np.flatnonzero(np.isin(frame, frame[casts]) & (casts | (tested & (reach < range_m))))
    part = _Boxes(frame[keep], ego_xy[keep], boxes[keep])
    casts, tested = casts[keep] & ~part.holds_ego, tested[keep]
    if not casts.any() or not tested.any():
        return fraction

    frame, low, high = _intervals(*_breakpoints(part, casts, range_m))
    middle = 0.5 * (low + high)
    box, interval = _pairs(part, frame, middle)

    # The ray at each pair's middle bearing through the box: slabs along and across it.
    direction = _local_direction(part.cos[box], part.sin[box], middle[interval])
    start, half = part.ego_local[box], part.half[box]
    with np.errstate(divide="ignore", invalid="ignore"):
        cut = (np.stack([-half, half]) - start) / direction  # (2, P, 2): where it meets each face's line
    rows = np.arange(len(box))
    enter_axis = np.minimum(cut[0], cut[1]).argmax(axis=1)
    leave_axis = np.maximum(cut[0], cut[1]).argmin(axis=1)
    enter = np.minimum(cut[0], cut[1])[rows, enter_axis]
    leave = np.maximum(cut[0], cut[1])[rows, leave_axis]
    hit = (leave >= enter) & (leave > 0.0)
    enter_side = -np.sign(direction[rows, enter_axis])  # the face a ray enters by faces it
    leave_side = np.sign(direction[rows, leave_axis])

    # Each interval's envelope: the pair of the caster that the ray leaves first.
    shadow = np.flatnonzero(hit & casts[box])
    shadow = shadow[np.lexsort((leave[shadow], interval[shadow]))]
    first = shadow[np.append(True, interval[shadow][1:] != interval[shadow][:-1])] if shadow.size else shadow
    envelope = np.full(len(low), -1)
    envelope[interval[first]] = first

    # The tested pairs with a part in the union, on the ray between max(near, env) and min(far, R).
    env = envelope[interval]
    near = np.maximum(enter, 0.0)
    covered = hit & tested[box] & (env >= 0)
    covered[covered] &= np.minimum(leave, range_m)[covered] > np.maximum(near, leave[env])[covered]
    pieces = np.flatnonzero(covered)
    env = env[pieces]
    a, b = low[interval[pieces]], high[interval[pieces]]
    half_sine = 0.5 * np.sin(b - a)

    def triangle(pair: np.ndarray, axis: np.ndarray, side: np.ndarray) -> np.ndarray:
        """Per piece, the area swept from bearing a to b between the ego and a face of ``pair``'s box."""
        which = box[pair]
        return part.distance(which, a, axis, side) * part.distance(which, b, axis, side) * half_sine

    with np.errstate(divide="ignore", invalid="ignore"):
        outer = np.where(
            leave[pieces] < range_m,
            triangle(pieces, leave_axis[pieces], leave_side[pieces]),
            0.5 * range_m * range_m * (b - a),
        )
        # from the envelope where it lies past the box's near face, else from that face (which a box
        # holding the ego has not: its near point is the ego, and the envelope lies past it)
        inner = np.where(
            leave[env] >= near[pieces],
            triangle(env, leave_axis[env], leave_side[env]),
            triangle(pieces, enter_axis[pieces], enter_side[pieces]),
        )
    area = np.bincount(box[pieces], outer - inner, minlength=len(keep))
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.clip(area / (4.0 * part.half[:, 0] * part.half[:, 1]), 0.0, 1.0)
    fraction[keep] = np.where(tested, share, 0.0)
    return fraction
