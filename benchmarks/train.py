"""Training and prediction throughput of the Scene Informer on this machine.

Synthetic examples of realistic size (by default 60 agents, 300 polylines of 20 points and 200
anchors, as a busy WOMD scene within 60 m) are streamed through ``occsim.model.training.train``
for a few steps per model config; the first step, which traces the graph, is not timed. Each
config runs in its own process so that its peak RSS is its own. Prediction throughput is
printed beside training as the baseline it should exceed (a training step also runs the
backward pass and the optimizer).

    python benchmarks/train.py [--configs tiny default] [--steps 4] [--batch-size 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from occsim.config import TIMING  # noqa: E402
from occsim.types import MapKind, ObjectType  # noqa: E402


def synthetic_example(rng: np.random.Generator, agents: int, polylines: int, points: int, anchors: int) -> dict:
    """One example of the training format with the given sizes: agents moving at constant
    velocity, polylines as smooth walks with 1.5 m spacing, anchors at the agents' positions and
    on a 1.5 m grid, a tenth of those occupied."""
    history, future, dt = TIMING.history_steps, TIMING.future_steps, TIMING.step_seconds
    position = rng.uniform(-60, 60, (agents, 2))
    velocity = rng.normal(0, 5, (agents, 2))
    times = (np.arange(history) - (history - 1)) * dt
    xy = position[:, None] + times[None, :, None] * velocity[:, None]
    heading = np.arctan2(velocity[:, 1], velocity[:, 0])
    rows = np.concatenate(
        [
            xy,
            np.broadcast_to(np.stack([np.cos(heading), np.sin(heading)], -1)[:, None], (agents, history, 2)),
            np.broadcast_to(velocity[:, None], (agents, history, 2)),
            np.broadcast_to(np.array([4.5, 2.0]), (agents, history, 2)),
        ],
        axis=-1,
    )
    agent_mask = rng.random((agents, history)) > 0.1

    angle = rng.uniform(-np.pi, np.pi, polylines)[:, None] + np.cumsum(rng.normal(0, 0.05, (polylines, points)), 1)
    steps = 1.5 * np.stack([np.cos(angle), np.sin(angle)], -1)
    map_points = rng.uniform(-60, 60, (polylines, 1, 2)) + np.cumsum(steps, axis=1)
    map_mask = np.arange(points)[None] < rng.integers(2, points + 1, polylines)[:, None]

    grid = anchors - agents
    side = int(np.ceil(np.sqrt(grid)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:grid] * 1.5 + [
        10.0,
        5.0,
    ]
    anchor_xy = np.concatenate([position, cells])
    occupied = np.concatenate([np.ones(agents, bool), rng.random(grid) < 0.1])
    anchor_velocity = np.concatenate([velocity, rng.normal(0, 5, (grid, 2))])
    target = anchor_xy[:, None] + np.arange(1, future + 1)[None, :, None] * dt * anchor_velocity[:, None]
    return {
        "agent_history": (rows * agent_mask[..., None]).astype(np.float32),
        "agent_mask": agent_mask,
        "agent_type": rng.choice([ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST], agents).astype(
            np.int32
        ),
        "map_points": (map_points * map_mask[..., None]).astype(np.float32),
        "map_mask": map_mask,
        "map_kind": rng.choice([MapKind.LANE, MapKind.ROAD_LINE, MapKind.ROAD_EDGE], polylines).astype(np.int32),
        "map_subtype": rng.integers(0, 9, polylines).astype(np.int32),
        "anchors": anchor_xy.astype(np.float32),
        "anchor_is_occlusion": np.arange(anchors) >= agents,
        "occupied": occupied,
        "target": (target * occupied[:, None, None]).astype(np.float32),
        "target_mask": np.broadcast_to(occupied[:, None], (anchors, future)).copy(),
    }


def measure(name: str, args: argparse.Namespace) -> dict:
    """Train ``args.steps`` steps and predict twice; throughput and peak RSS of this process."""
    from occsim.model.config import ModelConfig, TrainConfig
    from occsim.model.training import predict, train

    rng = np.random.default_rng(0)
    examples = [
        synthetic_example(rng, args.agents, args.polylines, args.points, args.anchors)
        for _ in range(args.batch_size * 3)
    ]
    train_config = TrainConfig(batch_size=args.batch_size, grad_accumulation=1, shuffle_buffer=len(examples))
    with tempfile.TemporaryDirectory() as out_dir:
        result = train(
            lambda: examples, out_dir, ModelConfig.named(name), train_config, steps=args.steps, progress=False
        )
    # The clock starts when the first batch, which traces the graph, is out.
    outputs = predict(result.model, examples, args.batch_size)
    for _ in range(args.batch_size):
        next(outputs)
    start = time.perf_counter()
    timed = sum(1 for _ in outputs)
    predict_rate = timed / (time.perf_counter() - start)
    return {
        "config": name,
        "parameters": int(sum(np.prod(v.shape) for v in result.model.trainable_variables)),
        "train_samples_per_s": result.samples_per_second,
        "predict_samples_per_s": predict_rate,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["tiny", "default"])
    parser.add_argument("--steps", type=int, default=4, help="optimizer steps per config (the first untimed)")
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--agents", type=int, default=60)
    parser.add_argument("--polylines", type=int, default=300)
    parser.add_argument("--points", type=int, default=20)
    parser.add_argument("--anchors", type=int, default=200)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.anchors < args.agents:
        parser.error("--anchors must be at least --agents (each observed agent has an anchor)")
    if args.one:
        print(json.dumps(measure(args.one, args)))
        return

    print(
        f"{args.agents} agents, {args.polylines} polylines x {args.points} points, {args.anchors} anchors; "
        f"batch {args.batch_size}, {args.steps} steps, {os.cpu_count()} CPUs"
    )
    print(f"{'config':<8} {'params':>11} {'train/s':>9} {'predict/s':>10} {'train/predict':>14} {'peak RSS':>10}")
    for name in args.configs:
        command = [sys.executable, __file__, "--one", name, *sys.argv[1:]]
        row = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        ratio = row["train_samples_per_s"] / row["predict_samples_per_s"]
        print(
            f"{row['config']:<8} {row['parameters']:>11,} {row['train_samples_per_s']:>9.2f} "
            f"{row['predict_samples_per_s']:>10.2f} {ratio:>14.2f} {row['peak_rss_mib']:>7.0f} MiB"
        )


if __name__ == "__main__":
    main()
