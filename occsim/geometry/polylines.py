"""The map polylines a sample keeps: the map within range, in the ego frame, thinned.

Each run of consecutive points of a feature within range of the ego is one
polyline. A polyline keeps its first and last points and every point at least
``spacing`` metres from the last point kept before it (DESIGN.md, "Map"). The
rule is greedy along each polyline, so one compiled pass over the map's points
crops, moves to the ego frame, splits and thins them all.
"""

from __future__ import annotations

import numpy as np
from numba import njit


# Compiled (or loaded from numba's cache) when this module is imported, for the one signature it
# is called with: worker processes forked after that inherit it instead of each loading it again.
@njit("(float64[:, :], int64[:], float64, float64, float64, float64, float64, float64, float64)", cache=True)
def _in_range(world, offsets, x0, y0, c, s, range_m, range2, spacing2):
    """The kept points, their polylines' offsets and features; arguments as :func:`polylines_in_range`'s.

    The ego frame's arithmetic is :func:`occsim.geometry.frames.to_ego`'s, in its order, so that
    the points and the range test agree with it to the bit.
    """
    n = len(world)
    kept = np.empty((n, 2), np.float32)
    starts = np.zeros(n + 1, np.int64)
    feature = np.empty(n, np.int64)
    k = 0
    runs = 0
    f = 0
    previous = -2  # the last point within range
    kx = ky = 0.0  # the last point kept
    lx = ly = 0.0  # the last point of the run, while it is not kept
    pending = False
    for i in range(n):
        while offsets[f + 1] <= i:
            f += 1
        dx = world[i, 0] - x0
        dy = world[i, 1] - y0
        if not (abs(dx) <= range_m and abs(dy) <= range_m):
            continue
        x = c * dx + s * dy
        y = -s * dx + c * dy
        if not (x * x + y * y <= range2):
            continue
        if previous == i - 1 and feature[runs - 1] == f:
            ex, ey = x - kx, y - ky
            pending = not (ex * ex + ey * ey >= spacing2)
            if pending:
                lx, ly = x, y
        else:
            if pending:
                kept[k, 0], kept[k, 1] = lx, ly
                k += 1
                starts[runs] = k
                pending = False
            feature[runs] = f
            runs += 1
        if not pending:
            kept[k, 0], kept[k, 1] = x, y
            k += 1
            starts[runs] = k
            kx, ky = x, y
        previous = i
    if pending:
        kept[k, 0], kept[k, 1] = lx, ly
        k += 1
        starts[runs] = k
    return kept[:k].copy(), starts[: runs + 1].copy(), feature[:runs].copy()


def polylines_in_range(
    points: np.ndarray, offsets: np.ndarray, pose: np.ndarray, range_m: float, spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thinned runs of the features' points within ``range_m`` of ``pose``, in its frame.

    Args:
        points: (P, 2 or 3) float64 world positions of every feature's points, concatenated, metres.
        offsets: (F + 1,) int64; feature f's points are ``points[offsets[f]:offsets[f + 1]]``.
        pose: (3,) the ego's x, y (m) and heading (rad), world frame.
        range_m: radius around the ego, metres; points at exactly that distance are in range.
        spacing: minimum distance from the last kept point, metres.

    Returns:
        ``(kept, starts, feature)``: (K, 2) float32 kept points in the ego frame; (R + 1,) int64
        offsets of the R polylines into them; (R,) int64 feature of each polyline.
    """
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return _in_range(
        np.asarray(points, np.float64),
        np.asarray(offsets, np.int64),
        float(pose[0]),
        float(pose[1]),
        float(c),
        float(s),
        float(range_m),
        float(range_m**2),
        float(spacing * spacing),
    )
