"""The compiled walk over a serialized WOMD ``Scenario``: every field, at machine speed.

A scenario holds thousands of small messages (object states, map points, lane
signal states, lane links). Walking them in Python costs several times what the
C protobuf parser spends on the whole record, so this walk is compiled with
numba. It fills arrays the caller allocates, and counts everything it finds:
a record that does not fit is counted but not written, and the caller runs the
walk again with room for it (``occsim.womd.scenario`` sizes the arrays by the
largest scenario seen so far, so that is rare). ``occsim.womd.scenario`` turns
the arrays into a :class:`~occsim.scene.Scene`.

Nothing is dropped: besides every value, the walk notes which of each
message's optional fields the record set (WOMD's protos are proto2, where a
field set to its default differs from one left unset), and where the Scenario
fields it does not decode lie: ``compressed_frame_laser_data`` (12),
``frame_camera_tokens`` (13) and any field number ``scenario.proto`` does not
define, whose bytes the caller keeps as they are.

It reads the wire format with ``occsim.womd.wire``'s compiled reader, as
protobuf's own parser does: the bytes it refuses are refused here (with the
position of the field at fault), a singular
message that comes twice is merged, a later member of a oneof replaces an
earlier one, and int32 fields keep the low 32 bits of their varint. It is
stricter in four ways, none of which WOMD's writers produce: a known field of
the wrong wire type, a group, an enum code its proto does not define, and a
field number a message below the Scenario does not define are refused rather
than kept aside as unknown fields (occsim could not put them back where they were).

Field numbers are those of ``scenario.proto`` and ``map.proto``;
``tests/test_womd_decode.py`` checks them against the official descriptors and
every decoded value against the official protos, and ``tests/test_womd_fuzz.py``
checks the walk against the official parser on damaged and crafted records.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from occsim.types import Difficulty, LaneType, MapKind, ObjectType, RoadEdgeType, RoadLineType, SignalState
from occsim.womd.wire import E_NONE, E_TRUNCATED, FIXED32, FIXED64, LEN, VARINT, WIRE_ERRORS, read_field, read_varint

# what the counts array holds; a map feature's own records (N_POINT .. N_STOP_LANE) are contiguous,
# so that a oneof member that a later one replaces can be taken back in one loop
N_TRACK, N_STATE, N_FEATURE, N_DYNAMIC, N_LANE_STATE = 0, 1, 2, 3, 4
N_POINT, N_BOUNDARY, N_NEIGHBOR, N_NEIGHBOR_BOUNDARY, N_ENTRY, N_EXIT, N_STOP_LANE = 5, 6, 7, 8, 9, 10, 11
N_PREDICT, N_INTEREST, N_TIMESTAMP, N_KEPT = 12, 13, 14, 15
COUNTS = 16
FEATURE_RECORDS = N_STOP_LANE + 1 - N_POINT

# what the scalars array holds. S_SET: which of the Scenario's optional scalars the record set (SET_*).
# S_ERROR_MESSAGE, S_ERROR_FIELD: for E_UNKNOWN_FIELD, the message (M_*) and the field number at fault.
# S_PEAK .. S_PEAK + FEATURE_RECORDS - 1: the most of each map feature record there were before a oneof member
# was taken back. A walk needs room for that many: a record past the room is counted but not read, so one
# that is taken back after would go unchecked.
S_ID_START, S_ID_END, S_CURRENT, S_SDC, S_ERROR, S_ERROR_AT, S_SET, S_ERROR_MESSAGE, S_ERROR_FIELD = range(9)
S_PEAK = 9
SCALARS = S_PEAK + FEATURE_RECORDS
SET_CURRENT, SET_SDC = 1, 2
"""S_SET's bits: current_time_index, sdc_track_index (scenario_id is always set: a record without one is refused)."""

# why a walk stopped, past the field reader's own reasons (occsim.womd.wire's E_*); S_ERROR_AT is where the
# field at fault starts
E_WIRE_TYPE, E_PACKED = 9, 10
E_OBJECT_TYPE, E_DIFFICULTY, E_LANE_TYPE, E_ROAD_LINE_TYPE, E_ROAD_EDGE_TYPE, E_SIGNAL_STATE = 11, 12, 13, 14, 15, 16
E_UNKNOWN_FIELD = 17
ERRORS = {
    **WIRE_ERRORS,
    E_WIRE_TYPE: "a field has a wire type its proto does not allow",
    E_PACKED: "a packed field's length is not a whole number of its elements",
    E_OBJECT_TYPE: "an unknown object type code (not a Track.ObjectType)",
    E_DIFFICULTY: "an unknown difficulty code (not a RequiredPrediction.DifficultyLevel)",
    E_LANE_TYPE: "an unknown lane type code (not a LaneCenter.LaneType)",
    E_ROAD_LINE_TYPE: "an unknown road line type code (not a RoadLine.RoadLineType)",
    E_ROAD_EDGE_TYPE: "an unknown road edge type code (not a RoadEdge.RoadEdgeType)",
    E_SIGNAL_STATE: "an unknown signal state code (not a TrafficSignalLaneState.State)",
    E_UNKNOWN_FIELD: "a field its message does not define",
}
MESSAGES = (
    "Scenario",
    "Track",
    "ObjectState",
    "RequiredPrediction",
    "MapFeature",
    "LaneCenter",
    "RoadLine",
    "RoadEdge",
    "StopSign",
    "Crosswalk",
    "SpeedBump",
    "Driveway",
    "MapPoint",
    "BoundarySegment",
    "LaneNeighbor",
    "DynamicMapState",
    "TrafficSignalLaneState",
)
"""The messages the walk decodes, by code (M_*): an unknown field is reported with its message's name."""
M_TRACK, M_STATE, M_PREDICT, M_FEATURE, M_LANE = 1, 2, 3, 4, 5
M_POINT, M_BOUNDARY, M_NEIGHBOR, M_DYNAMIC, M_LANE_STATE = 12, 13, 14, 15, 16
"""A map feature's member of kind k (``occsim.types.MapKind``) is message M_LANE + k - KIND_LANE."""
KIND_NONE, KIND_LANE, KIND_ROAD_LINE, KIND_ROAD_EDGE, KIND_STOP_SIGN, KIND_CROSSWALK, KIND_SPEED_BUMP, KIND_DRIVEWAY = (
    int(kind)
    for kind in (
        MapKind.NONE,
        MapKind.LANE,
        MapKind.ROAD_LINE,
        MapKind.ROAD_EDGE,
        MapKind.STOP_SIGN,
        MapKind.CROSSWALK,
        MapKind.SPEED_BUMP,
        MapKind.DRIVEWAY,
    )
)
"""``occsim.types.MapKind``'s codes, as the compiled walk reads them."""

I64, I32 = -2, -1
"""How an integer field is read: whole (int64), or cut to its low 32 bits (int32). A spec n >= 0 is a closed
enum with codes 0..n, also cut to 32 bits first, as protobuf does."""
MAX_OBJECT_TYPE, MAX_DIFFICULTY, MAX_LANE_TYPE, MAX_ROAD_LINE_TYPE, MAX_ROAD_EDGE_TYPE, MAX_SIGNAL_STATE = (
    int(max(e)) for e in (ObjectType, Difficulty, LaneType, RoadLineType, RoadEdgeType, SignalState)
)
"""The enums' largest codes; WOMD's codes run from 0 up without gaps (tests/test_womd_decode.py checks)."""

# Field numbers, named once; tests/test_womd_decode.py checks each against the official descriptors.
SCENARIO_TIMESTAMPS, SCENARIO_TRACKS, SCENARIO_INTEREST, SCENARIO_ID, SCENARIO_SDC = 1, 2, 4, 5, 6
SCENARIO_DYNAMIC, SCENARIO_MAP, SCENARIO_CURRENT, SCENARIO_PREDICT = 7, 8, 10, 11
SCENARIO_LIDAR, SCENARIO_CAMERA_TOKENS = 12, 13
"""compressed_frame_laser_data and frame_camera_tokens: not decoded, but checked as protobuf parses them, and kept."""
TRACK_ID, TRACK_TYPE, TRACK_STATES = 1, 2, 3
STATE_CENTER_X, STATE_HEADING_LAST, STATE_LENGTH, STATE_VALID = 2, 10, 5, 11
"""ObjectState: center x, y, z are fields 2-4 (doubles); length .. velocity_y are 5-10 (floats)."""
POINT_X = 1
"""MapPoint: x, y, z are fields 1-3."""
FEATURE_ID = 1
FEATURE_LANE, FEATURE_ROAD_LINE, FEATURE_ROAD_EDGE, FEATURE_STOP_SIGN = 3, 4, 5, 7
FEATURE_CROSSWALK, FEATURE_SPEED_BUMP, FEATURE_DRIVEWAY = 8, 9, 10
LANE_SPEED, LANE_TYPE, LANE_INTERPOLATING, LANE_POLYLINE, LANE_ENTRY, LANE_EXIT = 1, 2, 3, 8, 9, 10
LANE_LEFT_NEIGHBORS, LANE_RIGHT_NEIGHBORS, LANE_LEFT_BOUNDARIES, LANE_RIGHT_BOUNDARIES = 11, 12, 13, 14
LINE_TYPE, LINE_POLYLINE = 1, 2
"""RoadLine and RoadEdge."""
STOP_LANE, STOP_POSITION = 1, 2
POLYGON = 1
"""Crosswalk, SpeedBump and Driveway."""
NEIGHBOR_BOUNDARIES = 6
"""LaneNeighbor: feature_id and the four point indices are fields 1-5."""
DYNAMIC_LANE_STATES = 1
LANE_STATE_LANE, LANE_STATE_STATE, LANE_STATE_STOP_POINT = 1, 2, 3
PREDICT_INDEX, PREDICT_DIFFICULTY = 1, 2
"""RequiredPrediction. BoundarySegment's four fields are 1-4."""

_BOUNDARY_INTS = np.array([I32, I32, I64, MAX_ROAD_LINE_TYPE])
"""BoundarySegment's fields 1-4: lane start and end index, boundary feature id, boundary type."""
_NEIGHBOR_INTS = np.array([I64, I32, I32, I32, I32])
"""LaneNeighbor's fields 1-5: feature id, then self and neighbour start and end indices."""
_PREDICT_INTS = np.array([I32, MAX_DIFFICULTY])
"""RequiredPrediction's fields 1-2: track index, difficulty."""

PACKED_VARINTS, PACKED_FIXED64 = -1, -8
UNREAD = {
    "CompressedFrameLaserData": {1: "CompressedLaser", 2: "LaserCalibration", 3: "Transform"},
    "CompressedLaser": {2: "CompressedRangeImage", 3: "CompressedRangeImage"},
    "CompressedRangeImage": {},
    "LaserCalibration": {2: PACKED_FIXED64, 5: "Transform"},
    "Transform": {1: PACKED_FIXED64},
    "FrameCameraTokens": {1: "CameraTokens"},
    "CameraTokens": {2: PACKED_VARINTS},
}
"""The messages below the Scenario fields occsim does not read: for each, the length-delimited fields protobuf
parses (a message, or packed numbers); its other fields are opaque bytes or, with another wire type, kept
aside. tests/test_womd_decode.py checks this against the official descriptors."""
_UNREAD_ROWS = {name: row for row, name in enumerate(UNREAD, start=1)}
_UNREAD = np.zeros((1 + len(UNREAD), 1 + max(n for fields in UNREAD.values() for n in fields)), np.int64)
"""UNREAD as a table: [row, field number] -> the row (from 1) of a message to walk, or PACKED_*; 0 opaque."""
for _name, _fields in UNREAD.items():
    for _number, _check in _fields.items():
        _UNREAD[_UNREAD_ROWS[_name], _number] = _UNREAD_ROWS[_check] if isinstance(_check, str) else _check
_LIDAR_ROW, _CAMERA_TOKENS_ROW = _UNREAD_ROWS["CompressedFrameLaserData"], _UNREAD_ROWS["FrameCameraTokens"]

FEATURE_KINDS = {
    FEATURE_LANE: KIND_LANE,
    FEATURE_ROAD_LINE: KIND_ROAD_LINE,
    FEATURE_ROAD_EDGE: KIND_ROAD_EDGE,
    FEATURE_STOP_SIGN: KIND_STOP_SIGN,
    FEATURE_CROSSWALK: KIND_CROSSWALK,
    FEATURE_SPEED_BUMP: KIND_SPEED_BUMP,
    FEATURE_DRIVEWAY: KIND_DRIVEWAY,
}
"""MapFeature's oneof: field number -> ``occsim.types.MapKind`` code."""
_KIND_OF = np.zeros(16, np.int64)
for _number, _kind in FEATURE_KINDS.items():
    _KIND_OF[_number] = _kind
_POINTS = {
    KIND_LANE: LANE_POLYLINE,
    KIND_ROAD_LINE: LINE_POLYLINE,
    KIND_ROAD_EDGE: LINE_POLYLINE,
    KIND_STOP_SIGN: STOP_POSITION,
    KIND_CROSSWALK: POLYGON,
    KIND_SPEED_BUMP: POLYGON,
    KIND_DRIVEWAY: POLYGON,
}
POINTS_OF = np.array([_POINTS.get(kind, -1) for kind in range(len(MapKind))])
"""Each kind's field of MapPoints (its polyline, polygon or position), by kind code."""


@njit(cache=True, inline="always")
def _integer(value, spec):
    """``(value, ok)``: a varint read as an integer field of ``spec`` (I64, I32 or an enum's largest code)."""
    if spec == I64:
        return value, True
    low = np.int64(np.int32(value))
    return low, spec == I32 or 0 <= low <= spec


@njit(cache=True, inline="always")
def _fail(sc, code, pos):
    """Record why and where a walk stopped (the first reason wins); returns False."""
    if sc[S_ERROR] == E_NONE:
        sc[S_ERROR] = code
        sc[S_ERROR_AT] = pos
    return False


@njit(cache=True, inline="always")
def _f64(data, a):
    """The little-endian IEEE 754 double at ``a``: its bytes, read as one 64-bit word, then bitcast.

    The bytes are indexed by an unsigned position, which numba does not check for a negative index (``a`` is
    never one): without those checks the eight loads become one, and the walk fills its arrays a third faster.
    """
    u = np.uint64(a)
    bits = np.uint64(data[u])
    for i in range(1, 8):
        bits |= np.uint64(data[u + np.uint64(i)]) << np.uint64(8 * i)
    return np.uint64(bits).view(np.float64)


@njit(cache=True, inline="always")
def _f32(data, a):
    """The little-endian IEEE 754 float at ``a``: its bytes, read as one 32-bit word, then bitcast (indexed
    unsigned, as :func:`_f64` is)."""
    u = np.uint64(a)
    bits = np.uint32(data[u])
    for i in range(1, 4):
        bits |= np.uint32(data[u + np.uint64(i)]) << np.uint32(8 * i)
    return np.uint32(bits).view(np.float32)


@njit(cache=True, inline="always")
def _wrong(sc, wire, want, pos):
    """Record a wire-type error at ``pos`` when ``wire`` is not ``want``; True if it was wrong."""
    if wire != want:
        _fail(sc, E_WIRE_TYPE, pos)
        return True
    return False


_STATE_KEYS = np.array(
    [(STATE_CENTER_X + i) << 3 | FIXED64 for i in range(3)]
    + [(STATE_LENGTH + i) << 3 | FIXED32 for i in range(6)]
    + [STATE_VALID << 3 | VARINT],
    np.uint8,
)
_STATE_AT = np.array([0, 9, 18, 27, 32, 37, 42, 47, 52, 57])
_STATE_BYTES = 59
"""An ObjectState with all ten fields in field order, as WOMD's writers put every valid state: one-byte keys
at ``_STATE_AT``, three doubles, six floats, and valid as a one-byte varint last."""
_STATE_ALL = (1 << (STATE_VALID - STATE_CENTER_X + 1)) - 1


@njit(cache=True, inline="always")
def _whole_state(data, c, d, at, xyz, f32, valid, state_set):
    """Fill state ``at`` from fixed places, if the ObjectState at ``data[c:d]`` is laid out as ``_STATE_KEYS``
    says; whether it was (else the caller reads it field by field)."""
    if d - c != _STATE_BYTES or data[c + _STATE_BYTES - 1] >= 0x80:
        return False
    for i in range(len(_STATE_AT)):
        if data[c + _STATE_AT[i]] != _STATE_KEYS[i]:
            return False
    for i in range(3):
        xyz[at, i] = _f64(data, c + _STATE_AT[i] + 1)
    for i in range(6):
        f32[at, i] = _f32(data, c + _STATE_AT[3 + i] + 1)
    valid[at] = 1 if data[c + _STATE_BYTES - 1] != 0 else 0
    state_set[at] = _STATE_ALL
    return True


@njit(cache=True, inline="always")
def _clear_state(at, xyz, f32, valid):
    """Zero state ``at``, as protobuf's defaults are, before its fields are read one by one."""
    for i in range(3):
        xyz[at, i] = 0.0
    for i in range(6):
        f32[at, i] = 0.0
    valid[at] = 0


_X_KEY, _Y_KEY, _Z_KEY = ((POINT_X + i) << 3 | FIXED64 for i in range(3))
_POINT_BYTES = 27
"""A MapPoint with all three coordinates in field order, as WOMD's writers put them: three one-byte keys,
each with its double."""


class TrackArrays(NamedTuple):
    """What a walk fills of the tracks (see :class:`Arrays`)."""

    tracks: np.ndarray
    """(N_TRACK, 3) int64: id, object type, set (bit 0 id, bit 1 object_type)."""
    xyz: np.ndarray
    """(N_STATE, 3) float64: an ObjectState's center x, y, z."""
    f32: np.ndarray
    """(N_STATE, 6) float32: length, width, height, heading, velocity x, velocity y."""
    valid: np.ndarray
    """(N_STATE,) uint8."""
    state_set: np.ndarray
    """(N_STATE,) uint16: bit i for ObjectState field STATE_CENTER_X + i (center_x .. valid)."""
    state_owner: np.ndarray


class MapArrays(NamedTuple):
    """What a walk fills of the map (see :class:`Arrays`)."""

    feat_i: np.ndarray
    """(N_FEATURE, 5) int64: id, kind (MapKind), subtype, interpolating, set: bit 0 the id, bit n (1-3) the
    member's field n (a lane's speed limit, type, interpolating; a road line's or edge's type)."""
    feat_f: np.ndarray
    """(N_FEATURE,) float64: a lane's speed limit."""
    points: np.ndarray
    """(N_POINT, 3) float64: x, y, z."""
    point_set: np.ndarray
    """(N_POINT,) uint8: bits 0-2 for x, y, z."""
    point_owner: np.ndarray
    lists: tuple
    """int64 entry lanes, exit lanes and stop sign lanes."""
    list_owner: tuple
    bounds: np.ndarray
    """(N_BOUNDARY, 5) int64: BoundarySegment fields 1-4, set (bits 0-3)."""
    bound_owner: np.ndarray
    """(N_BOUNDARY,) int64: the lane's feature row * 2 + side (0 left, 1 right)."""
    neighbors: np.ndarray
    """(N_NEIGHBOR, 6) int64: LaneNeighbor fields 1-5, set (bits 0-4)."""
    neighbor_owner: np.ndarray
    """(N_NEIGHBOR,) int64: the lane's feature row * 2 + side."""
    nb_bounds: np.ndarray
    """(N_NEIGHBOR_BOUNDARY, 5) int64: as ``bounds``."""
    nb_owner: np.ndarray


class SignalArrays(NamedTuple):
    """What a walk fills of the signals (see :class:`Arrays`)."""

    lane_states: np.ndarray
    """(N_LANE_STATE, 3) int64: lane, state, set: bits 0-2 for fields 1-3, bits LANE_STATE_POINT_SET + 0-2 for
    the stop point's x, y, z."""
    lane_xyz: np.ndarray
    lane_owner: np.ndarray


class Arrays(NamedTuple):
    """What a walk fills: one row per record of each kind, N_* of them.

    An ``*_owner`` array gives each row its parent's row (a state's track, a point's feature). A ``set``
    column or array says which of the message's optional fields the record set: bit i for the message's
    field numbered ``first + i``, as each field's note says. The tracks', the map's and the signals' arrays
    are structures of their own, each taken by the walk of its messages.
    """

    timestamps: np.ndarray
    """(N_TIMESTAMP,) float64 seconds."""
    predict: np.ndarray
    """(N_PREDICT, 3) int64: track index, difficulty, set (bits 0-1 for fields 1-2)."""
    interest: np.ndarray
    interest_owner: np.ndarray
    kept: np.ndarray
    """(N_KEPT, 3) int64: each Scenario field kept undecoded, in record order: its number, and where its bytes
    lie, [start, end): for 12 and 13 the message, for a field scenario.proto does not define the whole field,
    key included."""
    track: TrackArrays
    map: MapArrays
    signal: SignalArrays


LANE_STATE_POINT_SET = 3
"""Where a signal lane state's stop point's x, y, z bits start in its set column."""


@njit(cache=True, inline="always")
def _new_row(table, owners, row, owner):
    """Start ``table``'s row ``row`` for a record of the parent ``owner``: zeroed, as protobuf's defaults are."""
    table[row, :] = 0
    owners[row] = owner


@njit(cache=True, inline="always")
def _unknown(sc, message, number, pos):
    """Record a field number that ``message`` (M_*) does not define, at ``pos``; returns False."""
    if sc[S_ERROR] == E_NONE:
        sc[S_ERROR_MESSAGE] = message
        sc[S_ERROR_FIELD] = number
    return _fail(sc, E_UNKNOWN_FIELD, pos)


@njit(cache=True)
def _point(data, a, b, sc, out, row):
    """A MapPoint merged into ``out[row]`` (x, y, z), however its fields are laid out: ``(ok, set)``.

    The fields it holds overwrite, the others keep their value: protobuf merges a
    singular message that comes twice (a stop sign's position, a signal's stop
    point), so the caller zeroes the row once, and ORs the ``set`` bits (x, y, z) of each.
    """
    ok = True  # a wrong wire type is recorded and the walk goes on: the hot loop stays free of exits
    held = 0
    pos = a
    while pos < b:
        start = pos
        number, wire, c, d, pos = read_field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos), held
        if POINT_X <= number < POINT_X + 3:
            if wire == FIXED64:
                out[row, number - POINT_X] = _f64(data, c)
                held |= 1 << (number - POINT_X)
            else:
                ok = _fail(sc, E_WIRE_TYPE, start)
        else:
            ok = _unknown(sc, M_POINT, number, start)
    return ok, held


@njit(cache=True, inline="always")
def _ints(data, a, b, sc, out, row, specs, unknown, message):
    """Varint fields 1..n = len(specs) of a small message into ``out[row, :n]``, each read as its spec says,
    and which of them it set into ``out[row, n]`` (bits 0 .. n - 1).

    ``unknown`` is the error for a code its enum field (these messages have one at most) does not define;
    ``message`` (M_*) names the message when a field number is not one of its.
    """
    n = len(specs)
    for i in range(n + 1):
        out[row, i] = 0
    ok = True
    pos = a
    while pos < b:
        start = pos
        number, wire, c, d, pos = read_field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if 1 <= number <= n:
            value, known = _integer(c, specs[number - 1])
            if wire != VARINT:
                ok = _fail(sc, E_WIRE_TYPE, start)
            elif not known:
                ok = _fail(sc, unknown, start)
            else:
                out[row, number - 1] = value
                out[row, n] |= 1 << (number - 1)
        else:
            ok = _unknown(sc, message, number, start)
    return ok


@njit(cache=True, inline="always")
def _repeated_ints(data, wire, c, d, start, sc, fill, cnt, slot, values, owners, owner, spec):
    """One occurrence (at ``start``) of a repeated int field, packed or not, appended to ``values``."""
    if wire == VARINT:
        if fill and cnt[slot] < len(values):
            values[cnt[slot]] = _integer(c, spec)[0]
            owners[cnt[slot]] = owner
        cnt[slot] += 1
        return True
    if wire != LEN:
        return _fail(sc, E_WIRE_TYPE, start)
    p = c
    while p < d:
        value, p, error = read_varint(data, p, d)
        if error != E_NONE:
            return _fail(sc, E_PACKED if error == E_TRUNCATED else error, start)
        if fill and cnt[slot] < len(values):
            values[cnt[slot]] = _integer(value, spec)[0]
            owners[cnt[slot]] = owner
        cnt[slot] += 1
    return True


@njit(cache=True)
def _unread(data, a, b, sc, row):
    """Check a message occsim does not read (``UNREAD``'s ``row``) as protobuf parses it, to the bottom."""
    rows = np.empty(len(_UNREAD), np.int64)  # the messages being walked, outermost first: the schema has no cycle
    ends = np.empty(len(_UNREAD), np.int64)
    depth = 0
    rows[0] = row
    ends[0] = b
    pos = a
    while depth >= 0:
        if pos >= ends[depth]:
            depth -= 1  # the message ends; its parent goes on after it
            continue
        start = pos
        number, wire, c, d, pos = read_field(data, pos, ends[depth])
        if number < 0:
            return _fail(sc, wire, pos)
        check = _UNREAD[rows[depth], number] if wire == LEN and number < _UNREAD.shape[1] else 0
        if check > 0:
            depth += 1
            rows[depth] = check
            ends[depth] = d
            pos = c
        elif check == PACKED_FIXED64 and (d - c) % 8 != 0:
            return _fail(sc, E_PACKED, start)
        elif check == PACKED_VARINTS:
            p = c
            while p < d:
                _, p, error = read_varint(data, p, d)
                if error != E_NONE:
                    return _fail(sc, E_PACKED if error == E_TRUNCATED else error, start)
    return True


@njit(cache=True)
def _track(data, a, b, sc, fill, cnt, out):
    """A Track: id (1), object type (2), and its states (3), into ``out`` (:class:`TrackArrays`).

    An ObjectState holds center x, y, z (2-4), sizes, heading and velocity (5-10)
    and valid (11). One laid out as WOMD writes a valid state is read from fixed
    places (:func:`_whole_state`), any other field by field. Both are inlined here,
    not called: a call that takes arrays costs more than the state's ten fields.
    """
    tracks, xyz, f32, valid, state_set, owner = out.tracks, out.xyz, out.f32, out.valid, out.state_set, out.state_owner
    row = cnt[N_TRACK]
    here = fill and row < len(tracks)
    if here:
        tracks[row, 0] = 0
        tracks[row, 1] = 0
        tracks[row, 2] = 0
    ok = True
    pos = a
    while pos < b:
        start = pos
        number, wire, c, d, pos = read_field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if number != TRACK_STATES:
            ok &= _track_scalar(number, wire, c, start, sc, tracks, row, here)
            continue
        at = cnt[N_STATE]
        cnt[N_STATE] = at + 1
        if wire != LEN:
            ok = _fail(sc, E_WIRE_TYPE, start)
            continue
        if not fill or at >= len(valid):
            continue
        owner[at] = row
        if _whole_state(data, c, d, at, xyz, f32, valid, state_set):
            continue
        _clear_state(at, xyz, f32, valid)
        held = 0
        p = c
        while p < d:
            q = p
            k, w, e, f, p = read_field(data, p, d)
            if k < 0:
                return _fail(sc, w, p)
            if STATE_CENTER_X <= k < STATE_CENTER_X + 3 and w == FIXED64:
                xyz[at, k - STATE_CENTER_X] = _f64(data, e)
            elif STATE_LENGTH <= k <= STATE_HEADING_LAST and w == FIXED32:
                f32[at, k - STATE_LENGTH] = _f32(data, e)
            elif k == STATE_VALID and w == VARINT:
                valid[at] = 1 if e != 0 else 0
            elif STATE_CENTER_X <= k <= STATE_VALID:
                ok = _fail(sc, E_WIRE_TYPE, q)
                continue
            else:
                ok = _unknown(sc, M_STATE, k, q)
                continue
            held |= 1 << (k - STATE_CENTER_X)
        state_set[at] = held
    cnt[N_TRACK] += 1
    return ok


@njit(cache=True, inline="always")
def _track_scalar(number, wire, c, start, sc, tracks, row, here):
    """The Track's field ``number`` (at ``start``) other than its states: its id or object type, into ``tracks``
    where ``here``; False where it is wrong or unknown."""
    if number != TRACK_ID and number != TRACK_TYPE:
        return _unknown(sc, M_TRACK, number, start)
    value, known = _integer(c, I32 if number == TRACK_ID else MAX_OBJECT_TYPE)
    if wire != VARINT:
        return _fail(sc, E_WIRE_TYPE, start)
    if not known:
        return _fail(sc, E_OBJECT_TYPE, start)
    if here:
        tracks[row, number - TRACK_ID] = value
        tracks[row, 2] |= 1 << (number - TRACK_ID)
    return True


@njit(cache=True)
def _neighbor(data, a, b, sc, fill, cnt, out, owner):
    """A LaneNeighbor of the lane ``owner`` (its feature row * 2 + side): feature id and point ranges (1-5), and
    its boundary segments (6), into ``out`` (:class:`MapArrays`)."""
    neighbors, neighbor_owner, nb_bounds, nb_owner = out.neighbors, out.neighbor_owner, out.nb_bounds, out.nb_owner
    row = cnt[N_NEIGHBOR]
    here = fill and row < len(neighbor_owner)
    if here:
        _new_row(neighbors, neighbor_owner, row, owner)
    pos = a
    while pos < b:
        start = pos
        number, wire, c, d, pos = read_field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if 1 <= number <= 5:
            if _wrong(sc, wire, VARINT, start):
                return False
            if here:
                neighbors[row, number - 1] = _integer(c, _NEIGHBOR_INTS[number - 1])[0]
                neighbors[row, 5] |= 1 << (number - 1)
        elif number == NEIGHBOR_BOUNDARIES:
            if _wrong(sc, wire, LEN, start):
                return False
            at = cnt[N_NEIGHBOR_BOUNDARY]
            if fill and at < len(nb_owner):
                if not _ints(data, c, d, sc, nb_bounds, at, _BOUNDARY_INTS, E_ROAD_LINE_TYPE, M_BOUNDARY):
                    return False
                nb_owner[at] = row
            cnt[N_NEIGHBOR_BOUNDARY] += 1
        else:
            return _unknown(sc, M_NEIGHBOR, number, start)
    cnt[N_NEIGHBOR] += 1
    return True


@njit(cache=True)
def _feature(data, a, b, sc, fill, cnt, out):  # noqa: C901 (one loop per kind, kept whole: see below)
    """A MapFeature: its id, which kind it is, and everything the kind holds.

    It stays one function: every split into helpers measured slowed the whole walk 1.6 to 1.9
    times on the real scene, since each call passes the map's tuple of arrays again.

    A field of the wrong wire type is recorded (``_fail``), clears ``ok`` and is
    skipped rather than read; the walk goes on (its framing is sound), which
    keeps the loops free of early exits, and fast.
    """
    feat_i, feat_f, points, point_set, point_owner = out.feat_i, out.feat_f, out.points, out.point_set, out.point_owner
    row = cnt[N_FEATURE]
    here = fill and row < len(feat_f)
    if here:
        for i in range(5):
            feat_i[row, i] = 0  # id, kind, subtype, interpolating, set
        feat_f[row] = 0.0  # speed limit
    # the feature's own records so far, to take back when a later oneof member replaces the one they came from
    marks = (
        cnt[N_POINT],
        cnt[N_BOUNDARY],
        cnt[N_NEIGHBOR],
        cnt[N_NEIGHBOR_BOUNDARY],
        cnt[N_ENTRY],
        cnt[N_EXIT],
        cnt[N_STOP_LANE],
    )
    current = KIND_NONE  # the kind the feature holds so far
    position_at = -1  # a stop sign's position, once it has one
    ok = True
    pos = a
    while pos < b:
        start = pos
        number, wire, c, d, pos = read_field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if number == FEATURE_ID:
            if wire != VARINT:
                ok = _fail(sc, E_WIRE_TYPE, start)
            elif here:
                feat_i[row, 0] = c
                feat_i[row, 4] |= 1
            continue
        kind = _KIND_OF[number] if number < len(_KIND_OF) else KIND_NONE
        if kind == KIND_NONE:
            ok = _unknown(sc, M_FEATURE, number, start)
            continue
        if wire != LEN:
            ok = _fail(sc, E_WIRE_TYPE, start)
            continue
        if kind != current:
            if current != KIND_NONE:  # protobuf keeps only the last member of a oneof, and nothing of the others
                for i in range(FEATURE_RECORDS):
                    sc[S_PEAK + i] = max(sc[S_PEAK + i], cnt[N_POINT + i])
                    cnt[N_POINT + i] = marks[i]
                position_at = -1
                if here:
                    feat_i[row, 2] = 0
                    feat_i[row, 3] = 0
                    feat_i[row, 4] &= 1  # the id's bit stays: it is no member's
                    feat_f[row] = 0.0
            current = kind
            if here:
                feat_i[row, 1] = kind
        member = M_LANE + kind - KIND_LANE
        points_field = POINTS_OF[kind]
        inner = c
        while inner < d:
            q = inner
            k, w, e, f, inner = read_field(data, inner, d)
            if k < 0:
                return _fail(sc, w, inner)
            if k == points_field:
                if w != LEN:
                    ok = _fail(sc, E_WIRE_TYPE, q)
                    continue
                if kind == KIND_STOP_SIGN:  # a stop sign's one position: a second occurrence merges into the first
                    if position_at < 0:
                        position_at = cnt[N_POINT]
                        cnt[N_POINT] += 1
                        if fill and position_at < len(point_owner):
                            _new_row(points, point_owner, position_at, row)
                            point_set[position_at] = 0
                    if fill and position_at < len(point_owner):
                        sound, held = _point(data, e, f, sc, points, position_at)
                        ok &= sound
                        point_set[position_at] |= held
                    continue
                # The hot loop: tens of thousands of points. It is written out here, not called,
                # because each call that takes arrays costs more than reading the point.
                at = cnt[N_POINT]
                if fill and at < len(point_owner):
                    if f - e == _POINT_BYTES and data[e] == _X_KEY and data[e + 9] == _Y_KEY and data[e + 18] == _Z_KEY:
                        points[at, 0] = _f64(data, e + 1)
                        points[at, 1] = _f64(data, e + 10)
                        points[at, 2] = _f64(data, e + 19)
                        point_set[at] = 7
                    else:
                        points[at, :] = 0.0
                        sound, held = _point(data, e, f, sc, points, at)
                        ok &= sound
                        point_set[at] = held
                    point_owner[at] = row
                cnt[N_POINT] = at + 1
                continue
            if kind == KIND_LANE:
                if k == LANE_SPEED:
                    if w != FIXED64:
                        ok = _fail(sc, E_WIRE_TYPE, q)
                    elif here:
                        feat_f[row] = _f64(data, e)
                        feat_i[row, 4] |= 1 << LANE_SPEED
                elif k == LANE_TYPE or k == LANE_INTERPOLATING:
                    code, known = _integer(e, MAX_LANE_TYPE)
                    if w != VARINT:
                        ok = _fail(sc, E_WIRE_TYPE, q)
                    elif k == LANE_INTERPOLATING:
                        if here:
                            feat_i[row, 3] = 1 if e != 0 else 0
                            feat_i[row, 4] |= 1 << LANE_INTERPOLATING
                    elif not known:
                        ok = _fail(sc, E_LANE_TYPE, q)
                    elif here:
                        feat_i[row, 2] = code
                        feat_i[row, 4] |= 1 << LANE_TYPE
                elif k == LANE_ENTRY or k == LANE_EXIT:
                    slot = N_ENTRY if k == LANE_ENTRY else N_EXIT
                    ok &= _repeated_ints(
                        data,
                        w,
                        e,
                        f,
                        q,
                        sc,
                        fill,
                        cnt,
                        slot,
                        out.lists[slot - N_ENTRY],
                        out.list_owner[slot - N_ENTRY],
                        row,
                        I64,
                    )
                elif k == LANE_LEFT_NEIGHBORS or k == LANE_RIGHT_NEIGHBORS:
                    if w == LEN:
                        side = 0 if k == LANE_LEFT_NEIGHBORS else 1
                        ok &= _neighbor(data, e, f, sc, fill, cnt, out, row * 2 + side)
                    else:
                        ok = _fail(sc, E_WIRE_TYPE, q)
                elif k == LANE_LEFT_BOUNDARIES or k == LANE_RIGHT_BOUNDARIES:
                    if w == LEN:
                        at = cnt[N_BOUNDARY]
                        if fill and at < len(out.bound_owner):
                            ok &= _ints(data, e, f, sc, out.bounds, at, _BOUNDARY_INTS, E_ROAD_LINE_TYPE, M_BOUNDARY)
                            out.bound_owner[at] = row * 2 + (0 if k == LANE_LEFT_BOUNDARIES else 1)
                        cnt[N_BOUNDARY] += 1
                    else:
                        ok = _fail(sc, E_WIRE_TYPE, q)
                else:
                    ok = _unknown(sc, member, k, q)
            elif kind == KIND_ROAD_LINE or kind == KIND_ROAD_EDGE:
                if k == LINE_TYPE:
                    code, known = _integer(e, MAX_ROAD_LINE_TYPE if kind == KIND_ROAD_LINE else MAX_ROAD_EDGE_TYPE)
                    if w != VARINT:
                        ok = _fail(sc, E_WIRE_TYPE, q)
                    elif not known:
                        ok = _fail(sc, E_ROAD_LINE_TYPE if kind == KIND_ROAD_LINE else E_ROAD_EDGE_TYPE, q)
                    elif here:
                        feat_i[row, 2] = code
                        feat_i[row, 4] |= 1 << LINE_TYPE
                else:
                    ok = _unknown(sc, member, k, q)
            elif kind == KIND_STOP_SIGN and k == STOP_LANE:
                lanes = N_STOP_LANE - N_ENTRY
                ok &= _repeated_ints(
                    data, w, e, f, q, sc, fill, cnt, N_STOP_LANE, out.lists[lanes], out.list_owner[lanes], row, I64
                )
            else:  # a field no member of this kind defines: crosswalks, speed bumps and driveways hold only a polygon
                ok = _unknown(sc, member, k, q)
    cnt[N_FEATURE] += 1
    return ok


@njit(cache=True)
def _dynamic(data, a, b, sc, fill, cnt, out):
    """A DynamicMapState (one step's signals): its TrafficSignalLaneStates, each a lane (1), a state (2) and a
    stop point (3)."""
    lane_states, lane_xyz, lane_owner = out.lane_states, out.lane_xyz, out.lane_owner
    step = cnt[N_DYNAMIC]
    inner = a
    while inner < b:
        q = inner
        k, w, e, f, inner = read_field(data, inner, b)
        if k < 0:
            return _fail(sc, w, inner)
        if k != DYNAMIC_LANE_STATES:
            return _unknown(sc, M_DYNAMIC, k, q)
        if _wrong(sc, w, LEN, q):
            return False
        if fill and cnt[N_LANE_STATE] < len(lane_owner):
            row = cnt[N_LANE_STATE]
            _new_row(lane_states, lane_owner, row, step)
            lane_xyz[row, :] = 0.0
            p = e
            while p < f:
                r = p
                kk, ww, g, h, p = read_field(data, p, f)
                if kk < 0:
                    return _fail(sc, ww, p)
                if kk == LANE_STATE_LANE or kk == LANE_STATE_STATE:
                    if _wrong(sc, ww, VARINT, r):
                        return False
                    value, known = _integer(g, I64 if kk == LANE_STATE_LANE else MAX_SIGNAL_STATE)
                    if not known:
                        return _fail(sc, E_SIGNAL_STATE, r)
                    lane_states[row, kk - LANE_STATE_LANE] = value
                elif kk == LANE_STATE_STOP_POINT:
                    if _wrong(sc, ww, LEN, r):
                        return False
                    sound, held = _point(data, g, h, sc, lane_xyz, row)
                    if not sound:
                        return False
                    lane_states[row, 2] |= held << LANE_STATE_POINT_SET
                else:
                    return _unknown(sc, M_LANE_STATE, kk, r)
                lane_states[row, 2] |= 1 << (kk - LANE_STATE_LANE)
        cnt[N_LANE_STATE] += 1
    cnt[N_DYNAMIC] += 1
    return True


@njit(cache=True)
def walk(data, fill, cnt, sc, out):
    """Walk one serialized Scenario: count what it holds, and fill ``out`` (:class:`Arrays`) where it has room.

    With ``fill`` false nothing is written: a pure count.

    Returns False on malformed bytes, with the reason and position in ``sc``.
    """
    end = len(data)
    pos = 0
    while pos < end:
        start = pos
        number, wire, a, b, pos = read_field(data, pos, end)
        if number < 0:
            return _fail(sc, wire, pos)
        if number == SCENARIO_TRACKS:
            ok = not _wrong(sc, wire, LEN, start) and _track(data, a, b, sc, fill, cnt, out.track)
        elif number == SCENARIO_MAP:
            ok = not _wrong(sc, wire, LEN, start) and _feature(data, a, b, sc, fill, cnt, out.map)
        elif number == SCENARIO_DYNAMIC:
            ok = not _wrong(sc, wire, LEN, start) and _dynamic(data, a, b, sc, fill, cnt, out.signal)
        elif number == SCENARIO_TIMESTAMPS:
            ok = _timestamps(data, wire, a, b, start, sc, fill, cnt, out.timestamps)
        elif number == SCENARIO_ID or number == SCENARIO_CURRENT or number == SCENARIO_SDC:
            ok = _scenario_scalar(number, wire, a, b, start, sc)
        elif number == SCENARIO_PREDICT:
            ok = _prediction(data, wire, a, b, start, sc, fill, cnt, out.predict)
        elif number == SCENARIO_INTEREST:
            ok = _repeated_ints(
                data, wire, a, b, start, sc, fill, cnt, N_INTEREST, out.interest, out.interest_owner, 0, I32
            )
        else:
            ok = _kept(data, number, wire, a, b, start, pos, sc, fill, cnt, out.kept)
        if not ok:
            return False
    return True


@njit(cache=True, inline="always")
def _timestamps(data, wire, a, b, start, sc, fill, cnt, timestamps):
    """The Scenario's timestamps_seconds (the field at ``start``), unpacked or packed doubles; False if wrong."""
    if wire == FIXED64:
        if fill and cnt[N_TIMESTAMP] < len(timestamps):
            timestamps[cnt[N_TIMESTAMP]] = _f64(data, a)
        cnt[N_TIMESTAMP] += 1
        return True
    if wire != LEN:
        return _fail(sc, E_WIRE_TYPE, start)
    if (b - a) % 8 != 0:
        return _fail(sc, E_PACKED, start)
    for q in range(a, b, 8):
        if fill and cnt[N_TIMESTAMP] < len(timestamps):
            timestamps[cnt[N_TIMESTAMP]] = _f64(data, q)
        cnt[N_TIMESTAMP] += 1
    return True


@njit(cache=True, inline="always")
def _scenario_scalar(number, wire, a, b, start, sc):
    """The Scenario's scenario_id (where its bytes lie), current_time_index or sdc_track_index, into ``sc``;
    False if wrong."""
    if number == SCENARIO_ID:
        if _wrong(sc, wire, LEN, start):
            return False
        sc[S_ID_START] = a
        sc[S_ID_END] = b
        return True
    if _wrong(sc, wire, VARINT, start):
        return False
    current = number == SCENARIO_CURRENT
    sc[S_CURRENT if current else S_SDC] = _integer(a, I32)[0]
    sc[S_SET] |= SET_CURRENT if current else SET_SDC
    return True


@njit(cache=True, inline="always")
def _prediction(data, wire, a, b, start, sc, fill, cnt, predict):
    """A RequiredPrediction (the field at ``start``), into ``predict``; False if wrong."""
    if _wrong(sc, wire, LEN, start):
        return False
    at = cnt[N_PREDICT]
    if fill and at < len(predict) and not _ints(data, a, b, sc, predict, at, _PREDICT_INTS, E_DIFFICULTY, M_PREDICT):
        return False
    cnt[N_PREDICT] += 1
    return True


@njit(cache=True, inline="always")
def _kept(data, number, wire, a, b, start, end, sc, fill, cnt, kept):
    """A Scenario field kept as it is, ``data[start:end]``, into ``kept``: fields 12 and 13 once checked as
    protobuf parses them, and any other whole; False if wrong."""
    if number == SCENARIO_LIDAR or number == SCENARIO_CAMERA_TOKENS:
        row = _LIDAR_ROW if number == SCENARIO_LIDAR else _CAMERA_TOKENS_ROW
        if _wrong(sc, wire, LEN, start) or not _unread(data, a, b, sc, row):
            return False
        first = a
    else:
        first = start
    at = cnt[N_KEPT]
    if fill and at < len(kept):
        kept[at, 0] = number
        kept[at, 1] = first
        kept[at, 2] = end
    cnt[N_KEPT] += 1
    return True
