"""The batched wire decoder against the official protos, value by value."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from occsim.scene import Undecoded
from occsim.types import MapKind
from occsim.womd.scenario import decode_scenario
from occsim.womd.wire import LEN, VARINT, WireError
from tests.factories import NEWER_FIELDS, field, small_scenario, varint, with_sensor_fields
from tests.womd_reference import STATE_FIELDS, from_scene, reference, scenarios

scenario_pb2 = pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")
map_pb2 = pytest.importorskip("waymo_open_dataset.protos.map_pb2")


def test_field_numbers_match_the_official_descriptors():
    from occsim.womd import kernel as k

    def number(message, name):
        return message.DESCRIPTOR.fields_by_name[name].number

    def numbers(message):
        return [f.number for f in message.DESCRIPTOR.fields]

    sc = scenario_pb2.Scenario
    assert (
        k.SCENARIO_TIMESTAMPS,
        k.SCENARIO_TRACKS,
        k.SCENARIO_INTEREST,
        k.SCENARIO_ID,
        k.SCENARIO_SDC,
        k.SCENARIO_DYNAMIC,
        k.SCENARIO_MAP,
        k.SCENARIO_CURRENT,
        k.SCENARIO_PREDICT,
    ) == tuple(
        number(sc, name)
        for name in (
            "timestamps_seconds",
            "tracks",
            "objects_of_interest",
            "scenario_id",
            "sdc_track_index",
            "dynamic_map_states",
            "map_features",
            "current_time_index",
            "tracks_to_predict",
        )
    )
    track = scenario_pb2.Track
    assert (k.TRACK_ID, k.TRACK_TYPE, k.TRACK_STATES) == tuple(
        number(track, n) for n in ("id", "object_type", "states")
    )
    state = scenario_pb2.ObjectState
    assert numbers(state) == list(range(k.STATE_CENTER_X, k.STATE_VALID + 1))
    assert [number(state, n) for n in ("center_x", "length", "velocity_y", "valid")] == [
        k.STATE_CENTER_X,
        k.STATE_LENGTH,
        k.STATE_HEADING_LAST,
        k.STATE_VALID,
    ]
    assert [number(state, n) for n in STATE_FIELDS] == list(range(k.STATE_CENTER_X, k.STATE_VALID + 1))
    assert [number(map_pb2.MapPoint, n) for n in "xyz"] == [k.POINT_X, k.POINT_X + 1, k.POINT_X + 2]
    kinds = {f.number: f.name for f in map_pb2.MapFeature.DESCRIPTOR.oneofs_by_name["feature_data"].fields}
    assert {n: MapKind(code).name.lower() for n, code in k.FEATURE_KINDS.items()} == kinds
    assert number(map_pb2.MapFeature, "id") == k.FEATURE_ID
    lane = map_pb2.LaneCenter
    assert (
        k.LANE_SPEED,
        k.LANE_TYPE,
        k.LANE_INTERPOLATING,
        k.LANE_POLYLINE,
        k.LANE_ENTRY,
        k.LANE_EXIT,
        k.LANE_LEFT_NEIGHBORS,
        k.LANE_RIGHT_NEIGHBORS,
        k.LANE_LEFT_BOUNDARIES,
        k.LANE_RIGHT_BOUNDARIES,
    ) == tuple(
        number(lane, n)
        for n in (
            "speed_limit_mph",
            "type",
            "interpolating",
            "polyline",
            "entry_lanes",
            "exit_lanes",
            "left_neighbors",
            "right_neighbors",
            "left_boundaries",
            "right_boundaries",
        )
    )
    for message in (map_pb2.RoadLine, map_pb2.RoadEdge):
        assert (number(message, "type"), number(message, "polyline")) == (k.LINE_TYPE, k.LINE_POLYLINE)
    assert (number(map_pb2.StopSign, "lane"), number(map_pb2.StopSign, "position")) == (k.STOP_LANE, k.STOP_POSITION)
    for message in (map_pb2.Crosswalk, map_pb2.SpeedBump, map_pb2.Driveway):
        assert number(message, "polygon") == k.POLYGON
    # the kernel reads these small messages' fields 1..n in declaration order
    assert [f.name for f in map_pb2.BoundarySegment.DESCRIPTOR.fields] == [
        "lane_start_index",
        "lane_end_index",
        "boundary_feature_id",
        "boundary_type",
    ]
    assert numbers(map_pb2.BoundarySegment) == [1, 2, 3, 4]
    assert [f.name for f in map_pb2.LaneNeighbor.DESCRIPTOR.fields] == [
        "feature_id",
        "self_start_index",
        "self_end_index",
        "neighbor_start_index",
        "neighbor_end_index",
        "boundaries",
    ]
    assert numbers(map_pb2.LaneNeighbor) == [1, 2, 3, 4, 5, k.NEIGHBOR_BOUNDARIES]
    dynamic = sc.DESCRIPTOR.fields_by_name["dynamic_map_states"].message_type
    assert dynamic.fields_by_name["lane_states"].number == k.DYNAMIC_LANE_STATES
    lane_state = map_pb2.TrafficSignalLaneState
    assert (k.LANE_STATE_LANE, k.LANE_STATE_STATE, k.LANE_STATE_STOP_POINT) == tuple(
        number(lane_state, n) for n in ("lane", "state", "stop_point")
    )
    predict = scenario_pb2.RequiredPrediction
    assert (k.PREDICT_INDEX, k.PREDICT_DIFFICULTY) == (number(predict, "track_index"), number(predict, "difficulty"))


def test_enum_ranges_match_the_official_enums():
    from occsim.womd import kernel as k

    def codes(message, name):
        return sorted(v.number for v in message.DESCRIPTOR.fields_by_name[name].enum_type.values)

    # each enum's codes run from 0 to its largest without gaps, so the kernel's range check is a membership check
    for largest, message, name in (
        (k.MAX_OBJECT_TYPE, scenario_pb2.Track, "object_type"),
        (k.MAX_DIFFICULTY, scenario_pb2.RequiredPrediction, "difficulty"),
        (k.MAX_LANE_TYPE, map_pb2.LaneCenter, "type"),
        (k.MAX_ROAD_LINE_TYPE, map_pb2.RoadLine, "type"),
        (k.MAX_ROAD_LINE_TYPE, map_pb2.BoundarySegment, "boundary_type"),
        (k.MAX_ROAD_EDGE_TYPE, map_pb2.RoadEdge, "type"),
        (k.MAX_SIGNAL_STATE, map_pb2.TrafficSignalLaneState, "state"),
    ):
        assert codes(message, name) == list(range(largest + 1)), f"{message.DESCRIPTOR.name}.{name}"


def test_the_unread_messages_are_checked_as_their_descriptors_say():
    from google.protobuf.descriptor import FieldDescriptor

    from occsim.womd import kernel as k

    fields = scenario_pb2.Scenario.DESCRIPTOR.fields_by_name
    assert fields["compressed_frame_laser_data"].number == k.SCENARIO_LIDAR
    assert fields["frame_camera_tokens"].number == k.SCENARIO_CAMERA_TOKENS
    fixed64 = (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FIXED64, FieldDescriptor.TYPE_SFIXED64)
    varints = (
        FieldDescriptor.TYPE_INT32,
        FieldDescriptor.TYPE_INT64,
        FieldDescriptor.TYPE_UINT32,
        FieldDescriptor.TYPE_UINT64,
        FieldDescriptor.TYPE_SINT32,
        FieldDescriptor.TYPE_SINT64,
        FieldDescriptor.TYPE_BOOL,
        FieldDescriptor.TYPE_ENUM,
    )
    found, todo = {}, [fields["compressed_frame_laser_data"].message_type, fields["frame_camera_tokens"].message_type]
    while todo:
        message = todo.pop()
        checks = found.setdefault(message.name, {})
        for f in message.fields:
            if f.message_type is not None:
                checks[f.number] = f.message_type.name
                todo.append(f.message_type)
            elif f.is_repeated and f.type in fixed64:
                checks[f.number] = k.PACKED_FIXED64
            elif f.is_repeated and f.type in varints:
                checks[f.number] = k.PACKED_VARINTS
            else:  # a repeated float or fixed32 would need its own check
                assert not f.is_repeated or f.type in (FieldDescriptor.TYPE_STRING, FieldDescriptor.TYPE_BYTES)
    assert found == k.UNREAD


def test_real_scene_decodes_to_exactly_what_the_official_protos_give(real_record):
    proto = scenario_pb2.Scenario.FromString(real_record)
    scene = decode_scenario(real_record)
    scene.validate()
    assert from_scene(scene) == reference(proto)
    assert scene.scenario_id == "637f20cafde22ff8"
    assert scene.tracks.x.shape == (83, 91)
    assert len(scene.map) == 301


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_random_scenarios_decode_like_the_official_protos(proto):
    data = proto.SerializeToString()
    scene = decode_scenario(data)
    scene.validate()
    assert from_scene(scene) == reference(scenario_pb2.Scenario.FromString(data))


def test_many_equal_records_with_one_odd_layout_still_decode_exactly():
    s = scenario_pb2.Scenario(scenario_id="odd", timestamps_seconds=[0.0, 0.1, 0.2, 0.3])
    t = s.tracks.add(id=7, object_type=1)
    for i in range(4):
        t.states.add(
            center_x=float(i),
            center_y=2.0,
            center_z=3.0,
            length=4.0,
            width=2.0,
            height=1.5,
            heading=0.5,
            velocity_x=1.0,
            velocity_y=0.0,
            valid=True,
        )
    # same length as the others, different fields: the decoder must not take it for the common layout
    t.states[2].ClearField("center_z")
    t.states[2].velocity_y = 9.0
    t.states[2].ClearField("heading")
    t.states[2].height = 2.5
    scene = decode_scenario(s.SerializeToString())
    assert from_scene(scene) == reference(s)


def test_bytes_that_are_not_a_scenario_are_refused():
    with pytest.raises(WireError):
        decode_scenario(b"\x0a\x05hello\xff\xff")
    with pytest.raises(WireError, match="scenario_id"):
        decode_scenario(b"")


def test_a_track_with_too_few_states_is_refused():
    s = scenario_pb2.Scenario(scenario_id="short", timestamps_seconds=[0.0, 0.1])
    s.tracks.add(id=1).states.add(valid=True)
    with pytest.raises(WireError, match="1 states but the scenario has 2 steps"):
        decode_scenario(s.SerializeToString())


def test_decoded_arrays_have_documented_dtypes(real_record):
    scene = decode_scenario(real_record)
    t = scene.tracks
    assert t.x.dtype == np.float64 and t.length.dtype == np.float32 and t.valid.dtype == bool
    assert t.id.dtype == np.int64 and t.type.dtype == np.int8
    assert scene.map.points.values.dtype == np.float64 and scene.map.points.values.shape[1] == 3


def test_a_larger_scenario_than_any_before_still_decodes_whole(real_record, monkeypatch):
    from occsim.womd import kernel
    from occsim.womd import scenario as module

    monkeypatch.setattr(module, "_capacity", np.zeros(kernel.COUNTS, np.int64))
    small = scenario_pb2.Scenario(scenario_id="small", timestamps_seconds=[0.0])
    small.tracks.add(id=1).states.add(center_x=1.0, valid=True)
    assert from_scene(decode_scenario(small.SerializeToString())) == reference(small)
    # the real scene holds far more of every record than the room the small one left
    assert from_scene(decode_scenario(real_record)) == reference(scenario_pb2.Scenario.FromString(real_record))


def test_lidar_camera_tokens_and_unknown_fields_are_kept_byte_for_byte_in_record_order():
    proto = with_sensor_fields(small_scenario(0, steps=11, tracks=2))
    early = field(14, LEN, b"before the tracks")
    data = early + proto.SerializeToString()
    scene = decode_scenario(data)
    assert scene.undecoded.lidar == [f.SerializeToString() for f in proto.compressed_frame_laser_data]
    assert scene.undecoded.camera_tokens == [f.SerializeToString() for f in proto.frame_camera_tokens]
    assert scene.undecoded.unknown_fields == early + NEWER_FIELDS
    assert scene.undecoded.lidar_frames() == list(proto.compressed_frame_laser_data)
    assert scene.undecoded.camera_frames() == list(proto.frame_camera_tokens)
    assert [n for n, _, _ in scene.undecoded.unknown_field_set()] == [14, 15, 200]
    assert from_scene(scene) == reference(scenario_pb2.Scenario.FromString(data))


def test_every_field_number_scenario_proto_leaves_undefined_is_kept_and_no_other():
    defined = {f.number for f in scenario_pb2.Scenario.DESCRIPTOR.fields}
    base = small_scenario(1, steps=2, tracks=1, features=1).SerializeToString()
    for number in range(1, 40):
        if number in defined:
            continue
        scene = decode_scenario(base + field(number, VARINT, varint(number)))
        assert scene.undecoded.unknown_field_set() == [(number, VARINT, number)], number
    assert decode_scenario(base).undecoded == Undecoded()


def test_the_real_scene_keeps_which_fields_each_state_left_unset(real_record):
    presence = decode_scenario(real_record).presence
    center_z_and_valid = 1 << 2 | 1 << 9  # ObjectState fields 4 and 11
    assert (presence.states == center_z_and_valid).sum() == 2877
    assert (presence.states == 0x3FF).sum() == 7553 - 2877
    lanes = decode_scenario(real_record).map.kind == MapKind.LANE
    assert (presence.map[lanes] == 0b0111).all()  # id, speed limit and type; interpolating left unset
