"""Decode WOMD ``Scenario`` protos, straight from their bytes, into :class:`~occsim.scene.Scene`.

The field numbers below are those of ``scenario.proto`` and ``map.proto``;
``tests/test_womd_decode.py`` checks them against the official descriptors and
every decoded value against what the official protos give.
"""

from __future__ import annotations

import numpy as np

from occsim.scene import LaneLinks, LaneNeighbors, MapFeatures, Ragged, Scene, Signals, Tracks
from occsim.types import MapKind
from occsim.womd.wire import (
    FIXED64,
    LEN,
    VARINT,
    Field,
    WireError,
    decode_records,
    next_field,
    packed_varints,
    run_length,
    signed,
)

STATE = {
    2: Field("x", "f64"),
    3: Field("y", "f64"),
    4: Field("z", "f64"),
    5: Field("length", "f32"),
    6: Field("width", "f32"),
    7: Field("height", "f32"),
    8: Field("heading", "f32"),
    9: Field("velocity_x", "f32"),
    10: Field("velocity_y", "f32"),
    11: Field("valid", "bool"),
}
POINT = {1: Field("x", "f64"), 2: Field("y", "f64"), 3: Field("z", "f64")}
BOUNDARY = {
    1: Field("lane_start_index", "int"),
    2: Field("lane_end_index", "int"),
    3: Field("boundary_feature_id", "int"),
    4: Field("boundary_type", "enum"),
}
LANE_STATE = {1: Field("lane", "int"), 2: Field("state", "enum"), 3: Field("stop_point", "f64", POINT)}
NEIGHBOR = {
    1: Field("feature_id", "int"),
    2: Field("self_start_index", "int"),
    3: Field("self_end_index", "int"),
    4: Field("neighbor_start_index", "int"),
    5: Field("neighbor_end_index", "int"),
    6: Field("boundaries", "records"),
}

# Scenario
S_TIMESTAMPS, S_TRACKS, S_INTEREST, S_ID, S_SDC, S_DYNAMIC, S_MAP, S_CURRENT, S_PREDICT = 1, 2, 4, 5, 6, 7, 8, 10, 11
# Track, RequiredPrediction, DynamicMapState
T_ID, T_TYPE, T_STATES = 1, 2, 3
P_INDEX, P_DIFFICULTY = 1, 2
D_LANE_STATES = 1
# MapFeature: the oneof's field number gives the kind
F_ID = 1
FEATURE_KINDS = {
    3: MapKind.LANE,
    4: MapKind.ROAD_LINE,
    5: MapKind.ROAD_EDGE,
    7: MapKind.STOP_SIGN,
    8: MapKind.CROSSWALK,
    9: MapKind.SPEED_BUMP,
    10: MapKind.DRIVEWAY,
}
# LaneCenter
L_SPEED, L_TYPE, L_INTERP, L_POLYLINE, L_ENTRY, L_EXIT = 1, 2, 3, 8, 9, 10
L_LEFT_NEIGHBORS, L_RIGHT_NEIGHBORS, L_LEFT_BOUNDARIES, L_RIGHT_BOUNDARIES = 11, 12, 13, 14
# RoadLine, RoadEdge: type 1, polyline 2. StopSign: lane 1, position 2. Polygons: polygon 1.
LINE_TYPE, LINE_POLYLINE = 1, 2
STOP_LANE, STOP_POSITION = 1, 2
POLYGON = 1


# field keys (field << 3 | wire type), compared as ints in the hot loops
K_D_LANE_STATES_LEN = D_LANE_STATES << 3 | LEN
K_F_ID_VARINT = F_ID << 3 | VARINT
K_LINE_POLYLINE_LEN = LINE_POLYLINE << 3 | LEN
K_LINE_TYPE_VARINT = LINE_TYPE << 3 | VARINT
K_L_ENTRY_LEN = L_ENTRY << 3 | LEN
K_L_ENTRY_VARINT = L_ENTRY << 3 | VARINT
K_L_EXIT_LEN = L_EXIT << 3 | LEN
K_L_EXIT_VARINT = L_EXIT << 3 | VARINT
K_L_INTERP_VARINT = L_INTERP << 3 | VARINT
K_L_LEFT_BOUNDARIES_LEN = L_LEFT_BOUNDARIES << 3 | LEN
K_L_LEFT_NEIGHBORS_LEN = L_LEFT_NEIGHBORS << 3 | LEN
K_L_POLYLINE_LEN = L_POLYLINE << 3 | LEN
K_L_RIGHT_BOUNDARIES_LEN = L_RIGHT_BOUNDARIES << 3 | LEN
K_L_RIGHT_NEIGHBORS_LEN = L_RIGHT_NEIGHBORS << 3 | LEN
K_L_SPEED_FIXED64 = L_SPEED << 3 | FIXED64
K_L_TYPE_VARINT = L_TYPE << 3 | VARINT
K_POLYGON_LEN = POLYGON << 3 | LEN
K_P_DIFFICULTY_VARINT = P_DIFFICULTY << 3 | VARINT
K_P_INDEX_VARINT = P_INDEX << 3 | VARINT
K_STOP_LANE_LEN = STOP_LANE << 3 | LEN
K_STOP_LANE_VARINT = STOP_LANE << 3 | VARINT
K_STOP_POSITION_LEN = STOP_POSITION << 3 | LEN
K_S_CURRENT_VARINT = S_CURRENT << 3 | VARINT
K_S_DYNAMIC_LEN = S_DYNAMIC << 3 | LEN
K_S_ID_LEN = S_ID << 3 | LEN
K_S_INTEREST_LEN = S_INTEREST << 3 | LEN
K_S_INTEREST_VARINT = S_INTEREST << 3 | VARINT
K_S_MAP_LEN = S_MAP << 3 | LEN
K_S_PREDICT_LEN = S_PREDICT << 3 | LEN
K_S_SDC_VARINT = S_SDC << 3 | VARINT
K_S_TIMESTAMPS_FIXED64 = S_TIMESTAMPS << 3 | FIXED64
K_S_TIMESTAMPS_LEN = S_TIMESTAMPS << 3 | LEN
K_S_TRACKS_LEN = S_TRACKS << 3 | LEN
K_T_ID_VARINT = T_ID << 3 | VARINT
K_T_STATES_LEN = T_STATES << 3 | LEN
K_T_TYPE_VARINT = T_TYPE << 3 | VARINT


class _Spans:
    """Byte spans of repeated records, collected run by run and expanded at once."""

    def __init__(self):
        self.first: list[int] = []
        self.count: list[int] = []
        self.stride: list[int] = []
        self.length: list[int] = []
        self.owner: list[int] = []

    def take(self, buf: bytes, key_pos: int, a: int, b: int, end: int, owner: int) -> int:
        """Add the run of records that starts with the LEN field at ``key_pos``; return the position after it."""
        stride = b - key_pos
        count = run_length(buf, key_pos, buf[key_pos:a], stride, end)
        self.first.append(a)
        self.count.append(count)
        self.stride.append(stride)
        self.length.append(b - a)
        self.owner.append(owner)
        return key_pos + count * stride

    def add(self, a: int, b: int, owner: int) -> None:
        """Add the one record ``buf[a:b]``: for fields that rarely repeat, where a run check costs more."""
        self.first.append(a)
        self.count.append(1)
        self.stride.append(0)
        self.length.append(b - a)
        self.owner.append(owner)

    def expand(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N,) payload starts, (N,) payload lengths and (N,) owners of every record."""
        count = np.asarray(self.count, np.int64)
        total = int(count.sum())
        run = np.repeat(np.arange(len(count)), count)
        run_start = np.zeros(len(count), np.int64)
        np.cumsum(count[:-1], out=run_start[1:])
        within = np.arange(total) - run_start[run]
        first = np.asarray(self.first, np.int64)
        stride = np.asarray(self.stride, np.int64)
        starts = first[run] + within * stride[run]
        return starts, np.asarray(self.length, np.int64)[run], np.asarray(self.owner, np.int64)[run]


class _MapWalk:
    """Phase one over the map features: scalars in Python, repeated records as spans."""

    def __init__(self):
        self.ids: list[int] = []
        self.kinds: list[int] = []
        self.subtypes: list[int] = []
        self.speed: list[float] = []
        self.interpolating: list[bool] = []
        self.entry: list[list[int]] = []
        self.exit: list[list[int]] = []
        self.stop_lanes: list[list[int]] = []
        self.points = _Spans()
        self.boundaries = _Spans()  # owner: feature * 2 + side
        self.neighbors = _Spans()  # owner: feature * 2 + side

    def feature(self, buf: bytes, pos: int, end: int) -> None:
        row = len(self.ids)
        feature_id, kind, subtype, speed, interpolating = 0, MapKind.NONE, 0, 0.0, False
        entry, exit_, stop_lanes = [], [], []
        while pos < end:
            key, a, b, pos = next_field(buf, pos, end)
            field = key >> 3
            if key == K_F_ID_VARINT:
                feature_id = signed(a)
            elif field in FEATURE_KINDS and key & 7 == LEN:
                kind = FEATURE_KINDS[field]
                if kind == MapKind.LANE:
                    subtype, speed, interpolating = self._lane(buf, a, b, row, entry, exit_)
                elif kind in (MapKind.ROAD_LINE, MapKind.ROAD_EDGE):
                    subtype = self._line(buf, a, b, row)
                elif kind == MapKind.STOP_SIGN:
                    self._stop_sign(buf, a, b, row, stop_lanes)
                else:
                    self._polygon(buf, a, b, row)
            elif field in FEATURE_KINDS or field == F_ID:
                raise WireError(f"map feature field {field} has the wrong wire type")
        self.ids.append(feature_id)
        self.kinds.append(kind)
        self.subtypes.append(subtype)
        self.speed.append(speed)
        self.interpolating.append(interpolating)
        self.entry.append(entry)
        self.exit.append(exit_)
        self.stop_lanes.append(stop_lanes)

    def _lane(self, buf, pos, end, row, entry, exit_) -> tuple[int, float, bool]:
        lane_type, speed, interpolating = 0, 0.0, False
        while pos < end:
            start = pos
            key, a, b, pos = next_field(buf, pos, end)
            if key == K_L_POLYLINE_LEN:
                pos = self.points.take(buf, start, a, b, end, row)
            elif key == K_L_SPEED_FIXED64:
                speed = float(np.frombuffer(buf, "<f8", 1, a)[0])
            elif key == K_L_TYPE_VARINT:
                lane_type = a
            elif key == K_L_INTERP_VARINT:
                interpolating = bool(a)
            elif key == K_L_ENTRY_LEN:
                entry.extend(packed_varints(buf, a, b))
            elif key == K_L_EXIT_LEN:
                exit_.extend(packed_varints(buf, a, b))
            elif key == K_L_ENTRY_VARINT:
                entry.append(signed(a))
            elif key == K_L_EXIT_VARINT:
                exit_.append(signed(a))
            elif key == K_L_LEFT_BOUNDARIES_LEN:
                self.boundaries.add(a, b, row * 2)
            elif key == K_L_RIGHT_BOUNDARIES_LEN:
                self.boundaries.add(a, b, row * 2 + 1)
            elif key == K_L_LEFT_NEIGHBORS_LEN:
                self.neighbors.add(a, b, row * 2)
            elif key == K_L_RIGHT_NEIGHBORS_LEN:
                self.neighbors.add(a, b, row * 2 + 1)
        return lane_type, speed, interpolating

    def _line(self, buf, pos, end, row) -> int:
        line_type = 0
        while pos < end:
            start = pos
            key, a, b, pos = next_field(buf, pos, end)
            if key == K_LINE_POLYLINE_LEN:
                pos = self.points.take(buf, start, a, b, end, row)
            elif key == K_LINE_TYPE_VARINT:
                line_type = a
        return line_type

    def _stop_sign(self, buf, pos, end, row, lanes) -> None:
        while pos < end:
            start = pos
            key, a, b, pos = next_field(buf, pos, end)
            if key == K_STOP_POSITION_LEN:
                pos = self.points.take(buf, start, a, b, end, row)
            elif key == K_STOP_LANE_VARINT:
                lanes.append(signed(a))
            elif key == K_STOP_LANE_LEN:
                lanes.extend(packed_varints(buf, a, b))

    def _polygon(self, buf, pos, end, row) -> None:
        while pos < end:
            start = pos
            key, a, b, pos = next_field(buf, pos, end)
            if key == K_POLYGON_LEN:
                pos = self.points.take(buf, start, a, b, end, row)

    def build(self, buf: bytes) -> MapFeatures:
        num = len(self.ids)
        starts, lengths, owners = self.points.expand()
        p, _ = decode_records(buf, starts, lengths, POINT)
        points = Ragged.from_lengths(np.stack([p["x"], p["y"], p["z"]], axis=1), np.bincount(owners, minlength=num))
        starts, lengths, owners = self.boundaries.expand()
        bnd, _ = decode_records(buf, starts, lengths, BOUNDARY)
        boundaries = LaneLinks(
            feature=(owners // 2).astype(np.int32),
            side=(owners % 2).astype(np.int8),
            lane_start_index=bnd["lane_start_index"].astype(np.int32),
            lane_end_index=bnd["lane_end_index"].astype(np.int32),
            boundary_feature_id=bnd["boundary_feature_id"],
            boundary_type=bnd["boundary_type"].astype(np.int8),
        )
        starts, lengths, owners = self.neighbors.expand()
        nbr, sub = decode_records(buf, starts, lengths, NEIGHBOR)
        nb, _ = decode_records(buf, *sub["boundaries"][:2], BOUNDARY)
        nb_rows = np.stack([nb[f.name] for f in BOUNDARY.values()], axis=1)
        neighbors = LaneNeighbors(
            feature=(owners // 2).astype(np.int32),
            side=(owners % 2).astype(np.int8),
            feature_id=nbr["feature_id"],
            self_start_index=nbr["self_start_index"].astype(np.int32),
            self_end_index=nbr["self_end_index"].astype(np.int32),
            neighbor_start_index=nbr["neighbor_start_index"].astype(np.int32),
            neighbor_end_index=nbr["neighbor_end_index"].astype(np.int32),
            boundaries=Ragged.from_lengths(nb_rows, np.bincount(sub["boundaries"][2], minlength=len(owners))),
        )
        return MapFeatures(
            id=np.asarray(self.ids, np.int64),
            kind=np.asarray(self.kinds, np.int8),
            subtype=np.asarray(self.subtypes, np.int8),
            points=points,
            speed_limit_mph=np.asarray(self.speed, np.float64),
            interpolating=np.asarray(self.interpolating, bool),
            entry_lanes=_ragged_ints(self.entry),
            exit_lanes=_ragged_ints(self.exit),
            stop_sign_lanes=_ragged_ints(self.stop_lanes),
            boundaries=boundaries,
            neighbors=neighbors,
        )


def _ragged_ints(rows: list[list[int]]) -> Ragged:
    lengths = np.fromiter(map(len, rows), np.int64, len(rows))
    values = np.fromiter((v for row in rows for v in row), np.int64, int(lengths.sum()))
    return Ragged.from_lengths(values, lengths)


def _track(buf, pos, end, index, states: _Spans) -> tuple[int, int]:
    track_id, track_type = 0, 0
    while pos < end:
        start = pos
        key, a, b, pos = next_field(buf, pos, end)
        if key == K_T_STATES_LEN:
            pos = states.take(buf, start, a, b, end, index)
        elif key == K_T_ID_VARINT:
            track_id = signed(a)
        elif key == K_T_TYPE_VARINT:
            track_type = a
    return track_id, track_type


def decode_scenario(buf: bytes) -> Scene:
    """Decode one serialized WOMD ``Scenario``.

    Raises:
        WireError: the bytes are not a Scenario (or are damaged), with a reason.
    """
    end = len(buf)
    pos = 0
    scenario_id, current, sdc = "", 0, 0
    timestamps: list[np.ndarray] = []
    track_ids: list[int] = []
    track_types: list[int] = []
    predict: list[tuple[int, int]] = []
    interest: list[int] = []
    states = _Spans()
    lane_states = _Spans()
    num_dynamic = 0
    walk = _MapWalk()
    data = np.frombuffer(buf, np.uint8)
    while pos < end:
        start = pos
        key, a, b, pos = next_field(buf, pos, end)
        field, wire = key >> 3, key & 7
        if key == K_S_TRACKS_LEN:
            track_id, track_type = _track(buf, a, b, len(track_ids), states)
            track_ids.append(track_id)
            track_types.append(track_type)
        elif key == K_S_MAP_LEN:
            walk.feature(buf, a, b)
        elif key == K_S_DYNAMIC_LEN:
            inner = a
            while inner < b:
                inner_start = inner
                k, c, d, inner = next_field(buf, inner, b)
                if k == K_D_LANE_STATES_LEN:
                    inner = lane_states.take(buf, inner_start, c, d, b, num_dynamic)
            num_dynamic += 1
        elif key == K_S_TIMESTAMPS_FIXED64:
            count = run_length(buf, start, bytes([key]), 9, end)
            timestamps.append(data[a + 9 * np.arange(count)[:, None] + np.arange(8)].view("<f8")[:, 0])
            pos = start + 9 * count
        elif key == K_S_TIMESTAMPS_LEN:
            timestamps.append(np.frombuffer(buf, "<f8", (b - a) // 8, a))
        elif key == K_S_ID_LEN:
            try:
                scenario_id = buf[a:b].decode("utf-8")
            except UnicodeDecodeError:
                raise WireError("scenario_id is not UTF-8 text") from None
        elif key == K_S_CURRENT_VARINT:
            current = signed(a)
        elif key == K_S_SDC_VARINT:
            sdc = signed(a)
        elif key == K_S_PREDICT_LEN:
            index, difficulty = 0, 0
            for k, c, _, _ in _fields(buf, a, b):
                if k == K_P_INDEX_VARINT:
                    index = signed(c)
                elif k == K_P_DIFFICULTY_VARINT:
                    difficulty = c
            predict.append((index, difficulty))
        elif key == K_S_INTEREST_VARINT:
            interest.append(signed(a))
        elif key == K_S_INTEREST_LEN:
            interest.extend(packed_varints(buf, a, b))
        elif field in (S_TIMESTAMPS, S_TRACKS, S_ID, S_SDC, S_DYNAMIC, S_MAP, S_CURRENT, S_PREDICT, S_INTEREST):
            raise WireError(f"Scenario field {field} has wire type {wire}, which scenario.proto does not allow")
    if not scenario_id:
        raise WireError("the record has no scenario_id, so it is not a WOMD Scenario")
    times = np.concatenate(timestamps) if timestamps else np.zeros(0)
    num_steps = len(times)
    tracks = _tracks(buf, states, np.asarray(track_ids, np.int64), np.asarray(track_types, np.int8), num_steps)
    starts, lengths, owners = lane_states.expand()
    ls, _ = decode_records(buf, starts, lengths, LANE_STATE)
    signals = Signals(
        lane=Ragged.from_lengths(ls["lane"], np.bincount(owners, minlength=num_dynamic)),
        state=ls["state"].astype(np.int8),
        stop_point=np.stack([ls["stop_point.x"], ls["stop_point.y"], ls["stop_point.z"]], axis=1),
    )
    predict_arr = np.asarray(predict, np.int64).reshape(-1, 2)
    return Scene(
        scenario_id=scenario_id,
        timestamps=times,
        current_time_index=current,
        sdc_index=sdc,
        predict_index=predict_arr[:, 0].astype(np.int32),
        predict_difficulty=predict_arr[:, 1].astype(np.int8),
        objects_of_interest=np.asarray(interest, np.int64),
        tracks=tracks,
        map=walk.build(buf),
        signals=signals,
    )


def _fields(buf, pos, end):
    while pos < end:
        key, a, b, pos = next_field(buf, pos, end)
        yield key, a, b, pos


def _tracks(buf, states: _Spans, ids: np.ndarray, types: np.ndarray, num_steps: int) -> Tracks:
    starts, lengths, owners = states.expand()
    counts = np.bincount(owners, minlength=len(ids))
    if len(ids) and not (counts == num_steps).all():
        bad = int(np.argmax(counts != num_steps))
        raise WireError(f"track {bad} (id {ids[bad]}) has {counts[bad]} states but the scenario has {num_steps} steps")
    if len(owners) and (np.diff(owners) < 0).any():
        raise WireError("a track's states are interleaved with another track's")
    s, _ = decode_records(buf, starts, lengths, STATE)
    shape = (len(ids), num_steps)
    return Tracks(id=ids, type=types, **{name: s[name].reshape(shape) for name in (f.name for f in STATE.values())})


def looks_like_tf_example(buf: bytes) -> bool:
    """Whether a record is a ``tf.train.Example``: one ``features`` map of named features.

    WOMD ships its data twice, as Scenario protos and as tf.Examples; the two
    are easy to mix up, so occsim says which one it was given.
    """
    try:
        key, a, b, pos = next_field(buf, 0, len(buf))
        if key != (1 << 3 | LEN) or pos != len(buf) or a == b:
            return False
        key, c, d, _ = next_field(buf, a, b)  # the first map entry: key 1 name, key 2 Feature
        if key != (1 << 3 | LEN):
            return False
        k1, e, f, after = next_field(buf, c, d)
        k2, _, _, _ = next_field(buf, after, d)
        buf[e:f].decode("utf-8")
        return k1 == (1 << 3 | LEN) and k2 == (2 << 3 | LEN)
    except (WireError, UnicodeDecodeError, IndexError):
        return False


def describe_bad_record(buf: bytes, error: WireError) -> str:
    """What to tell the user about a record that is not a Scenario."""
    if looks_like_tf_example(buf):
        return (
            "this record is a tf.Example, not a Scenario proto: occsim reads WOMD's Scenario-format files "
            "(the 'scenario' folders of the motion dataset), not its 'tf_example' ones"
        )
    return f"not a WOMD Scenario proto ({error})"
