"""Benchmark: the line-of-sight engine against a plain per-occluder shapely loop.

On the real WOMD scene, with the SDC as the ego and every other agent's shadow
active over the 11 history steps, it times :func:`occsim.geometry.hidden_mask`
against a loop that builds one shapely polygon per occluder per step and tests
each agent with ``polygon.contains(Point)``, checks that both give the same mask,
and prints milliseconds per sample and the speed-up, for each visibility rule.

    python benchmarks/los_engine.py [SCENE.tfrecord] [--repeat N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

# Runnable from a checkout without installing occsim.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from occsim.config import GEOMETRY, TIMING  # noqa: E402
from occsim.geometry import box_corners, hidden_mask, in_range  # noqa: E402
from occsim.womd.tfrecord import read_records  # noqa: E402

REAL_SCENE = Path(__file__).resolve().parents[2] / "shared" / "womd" / "motion_data_one_scenario.tfrecord"
RULES = ["center", "all-corners", "any-corner", "fraction:0.5"]


def load_history(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The history of the SDC's scene, world frame.

    Returns ``ego_xy (T, 2)``, ``boxes (A, T, 5)``, ``valid (A, T)`` and ``active (A,)`` (all but the SDC).
    """
    from waymo_open_dataset.protos import scenario_pb2

    scenario = scenario_pb2.Scenario.FromString(next(read_records(path))[1])
    stop = scenario.current_time_index + 1
    steps = slice(stop - TIMING.history_steps, stop)
    fields = [
        [[s.center_x, s.center_y, s.heading, s.length, s.width, s.valid] for s in track.states[steps]]
        for track in scenario.tracks
    ]
    table = np.array(fields, dtype=float)
    boxes, valid = table[..., :5], table[..., 5] > 0
    active = np.ones(len(boxes), dtype=bool)
    active[scenario.sdc_track_index] = False
    return boxes[scenario.sdc_track_index, :, :2], boxes, valid, active


def plain_shadow(ego: np.ndarray, box: np.ndarray, disk: shapely.Polygon) -> shapely.Geometry | None:
    """One occluder's shadow: the hull of its box and of the box pushed far away, cut to the disk."""
    corners = box_corners(box)
    footprint = shapely.Polygon(corners)
    gap = footprint.distance(shapely.Point(ego))
    if gap == 0.0:
        return None
    pushed = ego + (corners - ego) * (1.0 + 2.0 * GEOMETRY.range_m / gap)  # wholly beyond the range
    hull = shapely.MultiPoint(np.concatenate([corners, pushed])).convex_hull
    return hull.intersection(disk).difference(footprint)


def plain_mask(ego_xy, boxes, valid, active, rule: str) -> np.ndarray:
    """The baseline: loops over steps, occluders and agents."""
    agents, steps = valid.shape
    hidden = np.zeros((agents, steps), dtype=bool)
    for s in range(steps):
        ego = ego_xy[s]
        disk = shapely.Point(ego).buffer(GEOMETRY.range_m, quad_segs=90)
        shadows = {}
        for j in range(agents):
            if active[j] and valid[j, s] and np.hypot(*(boxes[j, s, :2] - ego)) <= GEOMETRY.range_m:
                shadow = plain_shadow(ego, boxes[j, s], disk)
                if shadow is not None:
                    shadows[j] = shadow
        if rule.startswith("fraction:"):
            union = shapely.union_all(list(shadows.values()))
            for i in range(agents):
                if valid[i, s]:
                    footprint = shapely.Polygon(box_corners(boxes[i, s]))
                    hidden[i, s] = footprint.intersection(union).area / footprint.area >= float(rule[9:])
            continue
        for i in range(agents):
            if not valid[i, s]:
                continue
            points = [boxes[i, s, :2]] if rule == "center" else list(box_corners(boxes[i, s]))
            covered = [
                any(shadow.contains(shapely.Point(p)) for j, shadow in shadows.items() if j != i)
                for p in points
            ]
            hidden[i, s] = all(covered) if rule == "all-corners" else any(covered)
    return hidden


def median_ms(run, repeat: int) -> float:
    """Median wall time of ``repeat`` runs, in milliseconds."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", type=Path, default=REAL_SCENE)
    parser.add_argument("--repeat", type=int, default=20, help="engine runs per rule (the baseline runs 3)")
    args = parser.parse_args()
    if not args.scene.exists():
        print(f"skipped: the real WOMD scene is not at {args.scene} (it lives in ../shared/womd/)")
        return 0
    ego_xy, boxes, valid, active = load_history(args.scene)
    agents, steps = valid.shape
    casters = int((active[:, None] & valid & in_range(ego_xy[None], boxes[..., :2])).sum())
    print(f"scene {args.scene.name}: {agents} agents x {steps} history steps, {casters} shadows cast")
    print(f"{'rule':<14}{'engine ms':>11}{'loop ms':>11}{'speed-up':>10}{'hidden':>8}  masks")
    agree = True
    for rule in RULES:
        engine = hidden_mask(ego_xy, boxes, valid, active, rule)
        plain = plain_mask(ego_xy, boxes, valid, active, rule)
        engine_ms = median_ms(lambda rule=rule: hidden_mask(ego_xy, boxes, valid, active, rule), args.repeat)
        plain_ms = median_ms(lambda rule=rule: plain_mask(ego_xy, boxes, valid, active, rule), 3)
        differ = int((engine != plain).sum())
        agree &= differ == 0
        verdict = "same" if differ == 0 else f"{differ} differ"
        speed_up = f"{plain_ms / engine_ms:.0f}x"
        print(f"{rule:<14}{engine_ms:>11.2f}{plain_ms:>11.1f}{speed_up:>10}{int(engine.sum()):>8}  {verdict}")
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main())
