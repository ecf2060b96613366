"""Oriented boxes of agents: corners, local frames and range checks.

A box is ``[x, y, heading, length, width]``: centre in metres, heading in radians
(counter-clockwise from the frame's x axis, along the box's length), full length
and width in metres. Any frame works (world or ego) as long as every array a
function receives is in the same one.
"""

from __future__ import annotations

import numpy as np
import shapely

from occsim.config import GEOMETRY

# Corners in units of the half length and half width: front-left, rear-left,
# rear-right, front-right, which is counter-clockwise.
UNIT_CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes, counter-clockwise.

    Args:
        boxes: ``(..., 5)`` float, ``[x, y, heading, length, width]`` (m, rad).

    Returns:
        ``(..., 4, 2)`` float, in the boxes' frame: front-left, rear-left,
        rear-right, front-right.
    """
    boxes = np.asarray(boxes, dtype=float)
    if boxes.shape[-1:] != (5,):
        raise ValueError(f"boxes must have shape (..., 5) [x, y, heading, length, width], got {boxes.shape}")
    cos, sin = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    half = 0.5 * boxes[..., None, 3:5] * UNIT_CORNERS  # (..., 4, 2) along (length, width)
    along, across = half[..., 0], half[..., 1]
    x = boxes[..., None, 0] + cos[..., None] * along - sin[..., None] * across
    y = boxes[..., None, 1] + sin[..., None] * along + cos[..., None] * across
    return np.stack([x, y], axis=-1)


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Shapely polygons of oriented boxes.

    Args:
        boxes: ``(..., 5)`` float, ``[x, y, heading, length, width]`` (m, rad).

    Returns:
        ``(...)`` object array of ``shapely.Polygon``, in the boxes' frame.
    """
    return shapely.polygons(box_corners(boxes))


def to_box_frame(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points expressed in each box's own frame (origin at its centre, x along its heading).

    Args:
        points: ``(..., 2)`` float, metres, in the boxes' frame; broadcast against ``boxes``.
        boxes: ``(..., 5)`` float, ``[x, y, heading, length, width]``.

    Returns:
        ``(..., 2)`` float, metres, along and across each box.
    """
    points = np.asarray(points, dtype=float)
    boxes = np.asarray(boxes, dtype=float)
    cos, sin = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    dx = points[..., 0] - boxes[..., 0]
    dy = points[..., 1] - boxes[..., 1]
    return np.stack([cos * dx + sin * dy, cos * dy - sin * dx], axis=-1)


def in_box(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether points lie in boxes, boundary included.

    Args:
        points: ``(..., 2)`` float, metres; broadcast against ``boxes``.
        boxes: ``(..., 5)`` float, ``[x, y, heading, length, width]``, same frame.

    Returns:
        ``(...)`` bool.
    """
    local = to_box_frame(points, boxes)
    boxes = np.asarray(boxes, dtype=float)
    return (np.abs(local[..., 0]) <= 0.5 * boxes[..., 3]) & (np.abs(local[..., 1]) <= 0.5 * boxes[..., 4])


def in_range(ego_xy: np.ndarray, xy: np.ndarray, range_m: float = GEOMETRY.range_m) -> np.ndarray:
    """Whether points lie within ``range_m`` of the ego centre, the circle included.

    Args:
        ego_xy: ``(..., 2)`` float, the ego centre (m); broadcast against ``xy``.
        xy: ``(..., 2)`` float, points in the same frame (m).
        range_m: radius (m).

    Returns:
        ``(...)`` bool.
    """
    delta = np.asarray(xy, dtype=float) - np.asarray(ego_xy, dtype=float)
    return np.einsum("...i,...i->...", delta, delta) <= range_m * range_m
