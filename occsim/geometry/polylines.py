"""Map thinning: the points of every polyline that a sample keeps.

A polyline keeps its first and last points and every point at least
``spacing`` metres from the last point kept before it (DESIGN.md, "Map").
The rule is greedy along each polyline, so it is computed for all polylines
at once by pointer doubling: each point's successor is the first point far
enough from it, and the kept points are those reachable from the polyline's
first point through successors.
"""

from __future__ import annotations

import numpy as np

from occsim.config import GEOMETRY


def _successors(xy: np.ndarray, last: np.ndarray, spacing: float) -> np.ndarray:
    """(P,) index of the first later point of the same polyline at least ``spacing`` away (or its last point)."""
    n = len(xy)
    x, y = xy[:, 0], xy[:, 1]
    nxt = np.arange(n)
    todo = np.flatnonzero(nxt < last)
    limit = spacing * spacing
    step = 1
    # points lie well under ``spacing`` apart, so a few steps ahead settle almost every point
    while len(todo):
        ahead = todo + step
        end = ahead >= last[todo]
        far = (x[ahead] - x[todo]) ** 2 + (y[ahead] - y[todo]) ** 2 >= limit
        settled = far | end
        nxt[todo[settled]] = ahead[settled]
        todo = todo[~settled]
        step += 1
    return nxt


def thin(points: np.ndarray, lengths: np.ndarray, spacing: float = GEOMETRY.map_spacing_m) -> np.ndarray:
    """(P,) bool: which points of the concatenated polylines are kept.

    Args:
        points: (P, 2 or 3) the points of all polylines, concatenated, metres.
        lengths: (F,) number of points of each polyline.
        spacing: minimum distance from the last kept point, metres.
    """
    n = len(points)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    nonempty = lengths > 0
    first, last_of = offsets[:-1][nonempty], offsets[1:][nonempty] - 1
    last = np.repeat(last_of, lengths[nonempty])
    jump = _successors(points[:, :2].astype(np.float64), last, spacing)
    reached = np.zeros(n, bool)
    reached[first] = True
    members = first
    # round k marks the points 2**k to 2**(k+1) - 1 successor steps from a first point
    while True:
        step = jump[members]
        new = np.unique(step[~reached[step]])
        if not len(new):
            break
        reached[new] = True
        members = np.concatenate([members, new])
        jump = jump[jump]
    keep |= reached
    keep[last_of] = True
    return keep
