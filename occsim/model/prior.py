"""The non-learned occupancy prior: a floor that ACC_OCC and ACC_FREE must beat.

It is the share of occupied occlusion anchors in the training samples, binned
by the anchor's distance from the ego and its distance to the nearest lane
point. Fitting it is one pass of counting; it predicts occupancy only.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occsim.sample import Sample
from occsim.types import MapKind

EGO_EDGES_M = np.array([0.0, 5, 10, 15, 20, 30, 40, 50, 60])
LANE_EDGES_M = np.array([0.0, 0.75, 1.5, 3.0, 6.0])
PRIOR_FILE = "prior.json"


def anchor_bins(sample: Sample, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bin indices of anchors by distance to the ego and to the nearest lane point."""
    ego = np.searchsorted(EGO_EDGES_M, np.linalg.norm(anchors, axis=1), side="right") - 1
    lanes = sample.map_points.values[np.repeat(sample.map_kind == MapKind.LANE, sample.map_points.lengths())]
    if len(lanes) and len(anchors):
        nearest = np.full(len(anchors), np.inf)
        for start in range(0, len(lanes), 2048):
            chunk = lanes[start : start + 2048]
            d = np.linalg.norm(anchors[:, None, :] - chunk[None], axis=-1).min(axis=1)
            nearest = np.minimum(nearest, d)
    else:
        nearest = np.full(len(anchors), np.inf)
    lane = np.searchsorted(LANE_EDGES_M, nearest, side="right") - 1
    return np.clip(ego, 0, len(EGO_EDGES_M) - 1), np.clip(lane, 0, len(LANE_EDGES_M) - 1)


@dataclass
class OccupancyPrior:
    """Occupied and total counts of occlusion anchors per (ego distance, lane distance) bin."""

    occupied: np.ndarray
    total: np.ndarray

    @classmethod
    def fit(cls, samples: Iterable[Sample]) -> OccupancyPrior:
        occupied = np.zeros((len(EGO_EDGES_M), len(LANE_EDGES_M)))
        total = np.zeros_like(occupied)
        for sample in samples:
            sel = sample.anchor_is_occlusion
            if not sel.any():
                continue
            e, lane = anchor_bins(sample, sample.anchors[sel])
            np.add.at(total, (e, lane), 1)
            np.add.at(occupied, (e, lane), sample.occupied[sel])
        return cls(occupied, total)

    def p_occ(self, sample: Sample, anchors: np.ndarray) -> np.ndarray:
        """(N,) the prior's occupancy probability of each anchor (Laplace-smoothed share)."""
        e, lane = anchor_bins(sample, anchors)
        return (self.occupied[e, lane] + 1.0) / (self.total[e, lane] + 2.0)

    def save(self, run: Path) -> None:
        data = {
            "ego_edges_m": EGO_EDGES_M.tolist(),
            "lane_edges_m": LANE_EDGES_M.tolist(),
            "occupied": self.occupied.tolist(),
            "total": self.total.tolist(),
        }
        (run / PRIOR_FILE).write_text(json.dumps(data, indent=2) + "\n")

    @classmethod
    def load(cls, run: Path) -> OccupancyPrior:
        data = json.loads((run / PRIOR_FILE).read_text())
        return cls(np.array(data["occupied"]), np.array(data["total"]))
