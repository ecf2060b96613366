"""Where the lane centres lie from a set of points: the nearest point of the nearest lane, and its direction.

The lane follower (:mod:`occsim.model.baselines`) walks on from there, and the network's anchors may
be told it (``ModelConfig.anchor_lanes``).
"""

from __future__ import annotations

import numpy as np

from occsim.types import MapKind


def lane_lines(points: np.ndarray, mask: np.ndarray, kind: np.ndarray) -> list[np.ndarray]:
    """The lane centres among polylines ``points (M, P, 2)`` (valid where ``mask (M, P)``, of ``kind (M,)``),
    each ``(P', 2)`` float64 with no point repeated in a row; those of at least two points."""
    lanes = []
    for i in np.flatnonzero(kind == MapKind.LANE):
        lane = np.asarray(points[i][mask[i]], np.float64)
        lane = lane[np.concatenate([[True], np.linalg.norm(np.diff(lane, axis=0), axis=1) > 1e-6])]
        if len(lane) >= 2:
            lanes.append(lane)
    return lanes


class Segments:
    """The segments of some lanes, to find the nearest to points."""

    def __init__(self, lanes: list[np.ndarray]):
        self.start = np.concatenate([lane[:-1] for lane in lanes])
        self.vector = np.concatenate([lane[1:] for lane in lanes]) - self.start
        self.length = np.linalg.norm(self.vector, axis=1)
        self.lane = np.concatenate([np.full(len(lane) - 1, i) for i, lane in enumerate(lanes)])
        # each segment's start, in metres along its lane
        self.along = np.concatenate([np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1)) for lane in lanes])
        self.along -= self.length

    def nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each of ``queries (Q, 2)``: the nearest segment ``(Q,)``, the point of it nearest ``(Q, 2)``,
        and how far along its lane that point lies ``(Q,)``."""
        u = np.einsum("qsd,sd->qs", queries[:, None] - self.start[None], self.vector) / self.length**2
        u = np.clip(u, 0.0, 1.0)
        feet = self.start[None] + u[..., None] * self.vector[None]
        nearest = np.argmin(np.einsum("qsd,qsd->qs", feet - queries[:, None], feet - queries[:, None]), axis=1)
        rows = np.arange(len(queries))
        return nearest, feet[rows, nearest], self.along[nearest] + u[rows, nearest] * self.length[nearest]


def anchor_lanes(anchors: np.ndarray, points: np.ndarray, mask: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """``(N, 4)`` float32 for ``anchors (N, 2)``: the offset from each to the nearest point of the nearest lane
    centre among the polylines (as :func:`lane_lines` takes them), and the lane's direction there (a unit
    vector); zeros with no lane."""
    found = np.zeros((len(anchors), 4), np.float32)
    lanes = lane_lines(points, mask, kind)
    if not lanes or not len(anchors):
        return found
    segments = Segments(lanes)
    nearest, foot, _ = segments.nearest(np.asarray(anchors, np.float64))
    found[:, :2] = foot - anchors
    found[:, 2:] = segments.vector[nearest] / segments.length[nearest, None]
    return found
