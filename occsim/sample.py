"""A training sample: one (scenario, ego, t), in the ego frame at t.

Shapes use A for the agents within range (the ego first), H for history steps
(11: t-10..t), F for future steps (40: t+1..t+40), M for map polylines, N for
anchors. Positions are metres in the ego frame (origin at the ego's centre at
t, x along its heading); headings are radians in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from occsim.scene import Ragged


@dataclass
class Sample:
    """One sample of an occsim samples dataset.

    Attributes:
        scenario_id: the WOMD scenario.
        ego_id: track id of the ego; it is agent 0.
        t: the sample's time step in the scenario.
        prob: the observability setting p it was drawn with.
        ego_pose: (3,) float64 the ego's world x, y (m) and heading (rad) at t: the frame's origin.
        agent_ids: (A,) int64 track ids, the ego first.
        agent_type: (A,) int8 :class:`~occsim.types.ObjectType` codes.
        size: (A, 2) float32 box length and width (m), at the agent's last valid history step.
        history: (A, H, 5) float32 ``[x, y, heading, velocity_x, velocity_y]``, zero where not valid.
        valid: (A, H) bool, WOMD has the state.
        hidden: (A, H) bool, valid but inside an active shadow.
        observed: (A, H) bool, valid and not hidden: what the ego sees.
        future: (A, F, 2) float32 true future positions; future_valid (A, F) bool.
        map_points: ragged by polyline, (P, 2) float32 thinned points within range.
        map_kind, map_subtype: (M,) int8 codes; map_feature_id: (M,) int64 WOMD feature id.
        occluders: (O,) int32 agents whose shadows are active.
        shadows: (O,) shapely geometries of those shadows at t (empty where an occluder is not valid at t).
        occlusion: union of the active shadows at t.
        interest: the occlusion of interest, where occlusion anchors were placed.
        interest_occluder: the agent whose shadow is the occlusion of interest (``--interest single``), else -1.
        anchors: (N, 2) float32 anchor positions: observed agents' first, then the occlusion's.
        anchor_is_occlusion: (N,) bool.
        anchor_agent: (N,) int32 the agent an anchor stands for (its target), -1 for a free anchor.
            Observed-agent anchors stand for the agents observed at t (or, with ``--observed last-seen``,
            at their last observed step); each agent hidden at t inside the occlusion of interest owns
            one occlusion anchor. No agent stands behind two anchors.
        anchor_spacing: the occlusion anchors' spacing (m): the grid step, coarser than asked where the
            cap required it.
        interest_hidden: agents hidden at t inside the occlusion of interest (the occluded targets).
        labels_unmatched: of those, agents that own no anchor (fewer anchors than agents).
        labels_far: of those, agents whose anchor lies beyond 1.5 anchor spacings of their centre.
        label_reach: the farthest any of those lies from its own anchor (m), 0 when there is none.
    """

    scenario_id: str
    ego_id: int
    t: int
    prob: float
    ego_pose: np.ndarray
    agent_ids: np.ndarray
    agent_type: np.ndarray
    size: np.ndarray
    history: np.ndarray
    valid: np.ndarray
    hidden: np.ndarray
    observed: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    map_points: Ragged
    map_kind: np.ndarray
    map_subtype: np.ndarray
    map_feature_id: np.ndarray
    occluders: np.ndarray
    shadows: np.ndarray
    occlusion: shapely.Geometry
    interest: shapely.Geometry
    interest_occluder: int
    anchors: np.ndarray
    anchor_is_occlusion: np.ndarray
    anchor_agent: np.ndarray
    anchor_spacing: float
    interest_hidden: int
    labels_unmatched: int
    labels_far: int
    label_reach: float

    @property
    def occupied(self) -> np.ndarray:
        """(N,) bool: the anchor stands for an agent."""
        return self.anchor_agent >= 0

    def targets(self) -> tuple[np.ndarray, np.ndarray]:
        """``(target (N, F, 2) float32, target_mask (N, F) bool)``: each anchor's agent's future; zeros when free."""
        owner = np.maximum(self.anchor_agent, 0)
        mask = self.future_valid[owner] & self.occupied[:, None]
        return np.where(mask[..., None], self.future[owner], 0.0).astype(np.float32), mask

    def to_example(self) -> dict[str, np.ndarray]:
        """The model's view: what the ego observed, and the anchors with their labels.

        Agents never observed in the history are left out, as a real car would not know of them.
        """
        seen = self.observed.any(axis=1)
        h = self.history[seen]
        mask = self.observed[seen]
        features = np.concatenate(
            [
                h[..., :2],
                np.cos(h[..., 2:3]),
                np.sin(h[..., 2:3]),
                h[..., 3:5],
                np.broadcast_to(self.size[seen][:, None, :], (*h.shape[:2], 2)),
            ],
            axis=-1,
        )
        features = np.where(mask[..., None], features, 0.0).astype(np.float32)
        target, target_mask = self.targets()
        lengths = self.map_points.lengths()
        points = np.zeros((len(lengths), max(int(lengths.max(initial=0)), 1), 2), np.float32)
        map_mask = np.arange(points.shape[1]) < lengths[:, None]
        points[map_mask] = self.map_points.values
        return {
            "agent_history": features,
            "agent_mask": mask,
            "agent_type": self.agent_type[seen].astype(np.int32),
            "map_points": points,
            "map_mask": map_mask,
            "map_kind": self.map_kind.astype(np.int32),
            "map_subtype": self.map_subtype.astype(np.int32),
            "anchors": self.anchors.astype(np.float32),
            "anchor_is_occlusion": self.anchor_is_occlusion,
            "occupied": self.occupied,
            "target": target,
            "target_mask": target_mask,
        }
