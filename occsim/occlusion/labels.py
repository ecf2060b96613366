"""Labels: which occlusion anchors the hidden agents occupy.

Anchors are placed without knowledge of the hidden agents; only the labels use the truth.
Each labeller marks the anchors that hidden agents occupy, in the anchors' frame (m).
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.optimize import linear_sum_assignment

from occsim.geometry.boxes import in_box
from occsim.occlusion.config import LABEL_REACH, Interest, Label, OccludeConfig, Query


def _check_points(name: str, xy: np.ndarray, columns: int) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.size == 0:
        xy = xy.reshape(0, columns)
    if xy.ndim != 2 or xy.shape[1] != columns:
        raise ValueError(f"{name} must have shape (N, {columns}), got {xy.shape}")
    if not np.isfinite(xy).all():
        raise ValueError(f"{name} holds values that are not finite; pass only valid states")
    return xy


def _free(count: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(count, dtype=bool), np.full(count, -1, dtype=np.int64)


def label_matched(anchors: np.ndarray, hidden_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy by an optimal one-to-one matching of hidden agents to anchors.

    Each hidden agent owns one anchor of its own: of all matchings, the one with the
    least total centre-to-anchor distance (the assignment problem, solved by
    ``scipy.optimize.linear_sum_assignment``). So a crowd whose members share a
    nearest anchor still gives each member an anchor near it, rather than one label
    for all. Only with more agents than anchors are some agents left without one.

    Args:
        anchors: ``(N, 2)`` float, anchor positions (m).
        hidden_xy: ``(H, 2)`` float, centres of the hidden agents at t (m), same frame.

    Returns:
        ``occupied`` ``(N,)`` bool and ``owner`` ``(N,)`` int64, the row of
        ``hidden_xy`` that occupies each anchor, -1 where free.
    """
    anchors = _check_points("anchors", anchors, 2)
    hidden_xy = _check_points("hidden_xy", hidden_xy, 2)
    occupied, owner = _free(len(anchors))
    if len(anchors) == 0 or len(hidden_xy) == 0:
        return occupied, owner
    gap = hidden_xy[:, None, :] - anchors[None, :, :]
    agents, chosen = linear_sum_assignment(np.sqrt(np.einsum("hni,hni->hn", gap, gap)))
    owner[chosen] = agents
    occupied[chosen] = True
    return occupied, owner


def label_footprint(anchors: np.ndarray, hidden_boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy by footprint: every anchor inside a hidden agent's box (boundary included).

    An anchor inside several boxes belongs to the agent whose centre is nearest
    (ties go to the lower index).

    Args:
        anchors: ``(N, 2)`` float, anchor positions (m).
        hidden_boxes: ``(H, 5)`` float, ``[x, y, heading, length, width]`` of the hidden
            agents at t, same frame.

    Returns:
        ``occupied`` ``(N,)`` bool and ``owner`` ``(N,)`` int64, the row of
        ``hidden_boxes`` that occupies each anchor, -1 where free.
    """
    anchors = _check_points("anchors", anchors, 2)
    hidden_boxes = _check_points("hidden_boxes", hidden_boxes, 5)
    occupied, owner = _free(len(anchors))
    if len(anchors) == 0 or len(hidden_boxes) == 0:
        return occupied, owner
    inside = in_box(anchors[None, :, :], hidden_boxes[:, None, :])  # (H, N)
    gap = anchors[None, :, :] - hidden_boxes[:, None, :2]
    squared = np.where(inside, np.einsum("hni,hni->hn", gap, gap), np.inf)
    occupied = inside.any(axis=0)
    owner[occupied] = np.argmin(squared[:, occupied], axis=0)
    return occupied, owner


def occluded_targets(
    boxes_t: np.ndarray, hidden_t: np.ndarray, seen: np.ndarray, interest: shapely.Geometry, config: OccludeConfig
) -> np.ndarray:
    """The agents hidden at t inside the occlusion of interest, that occlusion anchors are labelled for.

    An agent with an observed-agent anchor (a coasting track under ``--observed last-seen``) is
    not one: no agent stands for two targets. Agents hidden elsewhere are simply missing.
    """
    inside = hidden_t.copy()
    inside[seen] = False
    if interest.is_empty:
        return np.zeros(0, np.int64)
    if not (config.interest == Interest.union and config.query == Query.all and config.visibility == "center"):
        # an agent hidden by the centre rule has its centre in the union by definition; otherwise test it
        inside &= shapely.intersects_xy(interest, boxes_t[:, 0], boxes_t[:, 1])
    return np.flatnonzero(inside)


def label_anchors(
    anchors: np.ndarray, spacing: float, boxes: np.ndarray, rule: Label
) -> tuple[np.ndarray, int, int, float]:
    """Each occlusion anchor's agent (a row of ``boxes``, -1 when free), and the agents the labels miss.

    Returns:
        ``(owner (N,), unmatched, far, reach)``: ``unmatched`` agents own no anchor (there were
        fewer anchors than agents, or none in an agent's box); ``far`` agents' nearest own anchor
        lies beyond ``LABEL_REACH`` spacings of their centre; ``reach`` is the farthest any agent
        lies from its nearest own anchor (m, 0 without agents).
    """
    if rule == Label.matched:
        _, owner = label_matched(anchors, boxes[:, :2])
    else:
        _, owner = label_footprint(anchors, boxes)
    owned = owner >= 0
    reach = np.full(len(boxes), np.inf)
    np.minimum.at(reach, owner[owned], np.linalg.norm(anchors[owned] - boxes[owner[owned], :2], axis=1))
    found = np.isfinite(reach)
    far = int((reach[found] > LABEL_REACH * spacing).sum())
    return owner, int((~found).sum()), far, float(reach[found].max(initial=0.0))
