"""Scenarios and TFRecord files made for tests, through the official protos."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from occsim.womd.tfrecord import frame, write_records
from occsim.womd.wire import LEN, VARINT


def run_cli(*args, env: dict | None = None) -> subprocess.CompletedProcess:
    """``occsim ARGS`` run in this process, as a shell would run it: its exit code, stdout and stderr.

    Anything but a clean exit (a bug's traceback) is raised here, where pytest shows it.
    """
    from typer.testing import CliRunner

    from occsim.cli import app

    words = [str(a) for a in args]
    result = CliRunner().invoke(app, words, prog_name="occsim", env=env, catch_exceptions=False)
    return subprocess.CompletedProcess(["occsim", *words], result.exit_code, result.stdout, result.stderr)


def protos():
    import pytest

    return pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")


def varint(n: int, width: int = 0) -> bytes:
    """``n``, taken as unsigned 64-bit, as a varint; padded with continuation bytes to ``width`` bytes."""
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        out.append(n & 0x7F | 0x80)
        n >>= 7
        if not n and len(out) >= width:
            break
    out[-1] &= 0x7F
    return bytes(out)


def key(number: int, wire: int, width: int = 0) -> bytes:
    return varint(number << 3 | wire, width)


def field(number: int, wire: int, payload: bytes = b"") -> bytes:
    """A field: for LEN, its length then ``payload``; for the others, ``payload`` is the value's bytes."""
    return key(number, wire) + (varint(len(payload)) + payload if wire == LEN else payload)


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


def lidar_frame(step: int, range_image: bytes):
    """A ``CompressedFrameLaserData`` laid out as WOMD's lidar release lays it out: five lasers with two
    returns each (``range_image`` standing for their compressed range images), the top laser's pose image,
    each laser's calibration, and the SDC's pose at ``step``."""
    import pytest

    lidar_pb2 = pytest.importorskip("waymo_open_dataset.protos.compressed_lidar_pb2")
    frame = lidar_pb2.CompressedFrameLaserData()
    for name in range(1, 6):  # TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR
        laser = frame.lasers.add(name=name)
        laser.ri_return1.range_image_delta_compressed = range_image
        laser.ri_return2.range_image_delta_compressed = range_image[::-1]
        calibration = frame.laser_calibrations.add(name=name, beam_inclination_min=-0.31, beam_inclination_max=0.04)
        calibration.extrinsic.transform.extend(np.eye(4).ravel() * (1 + name / 10))
        if name == 1:
            laser.ri_return1.range_image_pose_delta_compressed = range_image[: len(range_image) // 2]
            calibration.beam_inclinations.extend(np.linspace(-0.31, 0.04, 64))
    frame.pose.transform.extend(np.eye(4).ravel() + step * 0.1)
    return frame


NEWER_FIELDS = field(15, VARINT, varint(7)) + field(200, LEN, b"a field from a newer WOMD")
"""Two fields ``scenario.proto`` does not define, as a newer WOMD release might add them."""


def with_sensor_fields(scenario, frames: int = 11, range_image: bytes = b"\x78\x9c" + bytes(range(40))):
    """``scenario`` with ``frames`` lidar frames (field 12), camera tokens for as many steps (field 13), and two
    fields ``scenario.proto`` does not define, all made with the official classes."""
    for step in range(frames):
        scenario.compressed_frame_laser_data.append(lidar_frame(step, range_image))
        tokens = scenario.frame_camera_tokens.add()
        for camera in range(1, 9):
            codes = [(step * 131 + camera * 7 + i) % 8192 for i in range(16)]
            tokens.camera_tokens.add(camera_name=camera, tokens=codes)
    scenario.MergeFromString(NEWER_FIELDS)
    return scenario


def write_scenarios(path: Path, scenarios, compress: bool = False) -> Path:
    write_records(path, [s.SerializeToString() for s in scenarios], compress=compress)
    return path


def tf_example_record() -> bytes:
    """A serialized tf.train.Example with one float feature, built byte by byte."""
    float_list = field(1, LEN, b"\x00\x00\x80\x3f")  # packed [1.0]
    feature = field(2, LEN, float_list)  # Feature.float_list
    entry = field(1, LEN, b"state/x") + field(2, LEN, feature)
    return field(1, LEN, field(1, LEN, entry))  # Example.features.feature[...]


def framed(records: list[bytes]) -> bytes:
    return b"".join(frame(r) for r in records)


def box_scene(boxes, valid=None, types=None, scenario_id: str = "boxes", predict=(), sdc: int = 0):
    """A Scene in memory with no map, from every track's boxes at every step; track ``sdc`` is the SDC.

    ``boxes`` is ``(A, 91, 5)`` ``[x, y, heading, length, width]`` (world frame, m, rad), or
    ``(A, 5)`` for tracks that stand still; ``valid`` ``(A, 91)`` (all by default); ``types``
    ``(A,)`` ObjectType codes (vehicles by default).
    """
    from occsim.scene import LaneLinks, LaneNeighbors, MapFeatures, Ragged, Scene, Signals, Tracks

    boxes = np.asarray(boxes, float)
    if boxes.ndim == 2:
        boxes = np.repeat(boxes[:, None], 91, axis=1)
    count = len(boxes)
    valid = np.ones((count, 91), bool) if valid is None else np.asarray(valid, bool)
    types = np.ones(count, np.int8) if types is None else np.asarray(types, np.int8)
    zi = np.zeros(0, np.int64)
    none = Ragged(zi, np.zeros(1, np.int64))
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    tracks = Tracks(
        np.arange(100, 100 + count, dtype=np.int64),
        types,
        boxes[..., 0],
        boxes[..., 1],
        np.zeros((count, 91)),
        f32(boxes[..., 3]),
        f32(boxes[..., 4]),
        f32(np.full((count, 91), 1.5)),
        f32(boxes[..., 2]),
        f32(np.gradient(boxes[..., 0], 0.1, axis=1)),
        f32(np.gradient(boxes[..., 1], 0.1, axis=1)),
        valid,
    )
    scene = Scene(
        scenario_id=scenario_id,
        timestamps=np.arange(91) * 0.1,
        current_time_index=10,
        sdc_index=sdc,
        predict_index=np.asarray(predict, np.int32),
        predict_difficulty=np.ones(len(predict), np.int8),
        objects_of_interest=zi,
        tracks=tracks,
        map=MapFeatures(
            zi,
            zi.astype(np.int8),
            zi.astype(np.int8),
            Ragged(np.zeros((0, 3)), np.zeros(1, np.int64)),
            np.zeros(0),
            np.zeros(0, bool),
            none,
            none,
            none,
            LaneLinks(*(zi,) * 6),
            LaneNeighbors(*(zi,) * 7, Ragged(np.zeros((0, 4)), np.zeros(1, np.int64))),
        ),
        signals=Signals(Ragged(zi, np.zeros(1, np.int64)), zi.astype(np.int8), np.zeros((0, 3))),
    )
    scene.validate()
    return scene
