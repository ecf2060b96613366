"""Scenarios and TFRecord files made for tests, through the official protos."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occsim.womd.tfrecord import frame, write_records


def protos():
    import pytest

    return pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")


def small_scenario(i: int, steps: int = 91, tracks: int = 4, features: int = 3, seed: int = 0):
    """A small but complete Scenario: moving boxes, a lane, a road edge, signals."""
    scenario_pb2 = protos()
    rng = np.random.default_rng([seed, i])
    s = scenario_pb2.Scenario(scenario_id=f"{seed:04x}{i:012x}", current_time_index=10, sdc_track_index=0)
    s.timestamps_seconds.extend(np.arange(steps) * 0.1)
    for k in range(tracks):
        t = s.tracks.add(id=100 + k, object_type=int(rng.integers(1, 4)))
        x0, y0, v = rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(0, 10)
        for step in range(steps):
            t.states.add(
                center_x=x0 + v * 0.1 * step,
                center_y=y0,
                center_z=0.5,
                length=4.5,
                width=2.0,
                height=1.6,
                heading=0.0,
                velocity_x=v,
                velocity_y=0.0,
                valid=True,
            )
    s.tracks_to_predict.add(track_index=min(1, tracks - 1), difficulty=1)
    for k in range(features):
        f = s.map_features.add(id=1000 + k)
        if k % 2 == 0:
            f.lane.speed_limit_mph = 25.0
            f.lane.type = 2
            f.lane.entry_lanes.append(1000 + k + 2)
            for x in np.arange(-40, 40, 1.0):
                f.lane.polyline.add(x=float(x), y=float(k), z=0.0)
        else:
            f.road_edge.type = 1
            for x in np.arange(-40, 40, 2.0):
                f.road_edge.polyline.add(x=float(x), y=float(k) + 5, z=0.0)
    for _ in range(steps):
        s.dynamic_map_states.add().lane_states.add(lane=1000, state=6).stop_point.x = 1.0
    return s


def write_scenarios(path: Path, scenarios, compress: bool = False) -> Path:
    write_records(path, [s.SerializeToString() for s in scenarios], compress=compress)
    return path


def tf_example_record() -> bytes:
    """A serialized tf.train.Example with one float feature, built byte by byte."""

    def field(number: int, payload: bytes) -> bytes:
        return bytes([number << 3 | 2, len(payload)]) + payload

    float_list = field(1, b"\x00\x00\x80\x3f")  # packed [1.0]
    feature = field(2, float_list)  # Feature.float_list
    entry = field(1, b"state/x") + field(2, feature)
    return field(1, field(1, entry))  # Example.features.feature[...]


def framed(records: list[bytes]) -> bytes:
    return b"".join(frame(r) for r in records)
