"""The ego frame: world positions and vectors seen from a pose (origin at its centre, x along its heading)."""

from __future__ import annotations

import numpy as np


def rotate(v: np.ndarray, angle: float) -> np.ndarray:
    """(..., 2) vectors turned by ``-angle``: world vectors in a frame whose x axis points at ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def to_ego(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 2) world positions (m) in the frame of ``pose`` = (x, y, heading): world frame to ego frame."""
    return rotate(xy - pose[:2], pose[2])
