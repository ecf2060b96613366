"""The compiled walk over a serialized WOMD ``Scenario``: every field, at machine speed.

A scenario holds thousands of small messages (object states, map points, lane
signal states, lane links). Walking them in Python costs several times what the
C protobuf parser spends on the whole record, so this walk is compiled with
numba. It fills arrays the caller allocates, and counts everything it finds:
a record that does not fit is counted but not written, and the caller runs the
walk again with room for it (``occsim.womd.scenario`` sizes the arrays by the
largest scenario seen so far, so that is rare). ``occsim.womd.scenario`` turns
the arrays into a :class:`~occsim.scene.Scene`.

Field numbers are those of ``scenario.proto`` and ``map.proto``;
``tests/test_womd_decode.py`` checks them against the official descriptors and
every decoded value against the official protos.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from occsim.womd.wire import FIXED32, FIXED64, LEN, VARINT

# what the counts array holds
N_TRACK, N_STATE, N_FEATURE, N_POINT, N_DYNAMIC, N_LANE_STATE = 0, 1, 2, 3, 4, 5
N_BOUNDARY, N_NEIGHBOR, N_NEIGHBOR_BOUNDARY, N_ENTRY, N_EXIT, N_STOP_LANE = 6, 7, 8, 9, 10, 11
N_PREDICT, N_INTEREST, N_TIMESTAMP = 12, 13, 14
COUNTS = 15

# what the scalars array holds
S_ID_START, S_ID_END, S_CURRENT, S_SDC, S_ERROR, S_ERROR_AT = 0, 1, 2, 3, 4, 5
SCALARS = 6

# why a walk stopped
E_NONE, E_TRUNCATED, E_WIRE_TYPE, E_VARINT, E_GROUP = 0, 1, 2, 3, 4
ERRORS = {
    E_TRUNCATED: "a field runs past the end of its message",
    E_WIRE_TYPE: "a field has a wire type its proto does not allow",
    E_VARINT: "a varint is longer than 10 bytes",
    E_GROUP: "the record uses protobuf groups, which WOMD's protos do not",
}

# Field numbers, named once; tests/test_womd_decode.py checks each against the official descriptors.
SCENARIO_TIMESTAMPS, SCENARIO_TRACKS, SCENARIO_INTEREST, SCENARIO_ID, SCENARIO_SDC = 1, 2, 4, 5, 6
SCENARIO_DYNAMIC, SCENARIO_MAP, SCENARIO_CURRENT, SCENARIO_PREDICT = 7, 8, 10, 11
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

FEATURE_KINDS = {
    FEATURE_LANE: 1,
    FEATURE_ROAD_LINE: 2,
    FEATURE_ROAD_EDGE: 3,
    FEATURE_STOP_SIGN: 4,
    FEATURE_CROSSWALK: 5,
    FEATURE_SPEED_BUMP: 6,
    FEATURE_DRIVEWAY: 7,
}
"""MapFeature's oneof: field number -> ``occsim.types.MapKind`` code."""
_KIND_OF = np.zeros(16, np.int64)
for _number, _kind in FEATURE_KINDS.items():
    _KIND_OF[_number] = _kind
_POINTS_OF = np.array([-1, LANE_POLYLINE, LINE_POLYLINE, LINE_POLYLINE, STOP_POSITION, POLYGON, POLYGON, POLYGON])
"""Each kind's field of MapPoints (its polyline, polygon or position), by kind code."""


@njit(cache=True, inline="always")
def _varint(data, pos, end):
    """``(value, next position, ok)`` of the varint at ``pos`` (int64, two's complement).

    A varint of more than 10 bytes is not ok; it is checked on the way out, so
    that the loop itself stays as simple as the common one-byte case wants.
    """
    if pos < end and data[pos] < 0x80:  # the common case: keys, small lengths and values
        return np.int64(data[pos]), pos + 1, True
    result = 0
    shift = 0
    while pos < end:
        b = np.int64(data[pos])
        pos += 1
        result |= (b & 0x7F) << (shift & 63)
        if b < 0x80:
            return result, pos, shift < 64
        shift += 7
    return 0, pos, False


@njit(cache=True, inline="always")
def _field(data, pos, end):
    """The field at ``pos``: ``(number, wire type, a, b, next position)``.

    For a varint ``a`` is its value; otherwise ``data[a:b]`` holds the value.
    On malformed bytes the number is -1 and the wire type slot holds the reason.
    """
    key, pos, ok = _varint(data, pos, end)
    if not ok:
        return -1, E_TRUNCATED, 0, 0, pos
    number, wire = key >> 3, key & 7
    if wire == VARINT:
        value, after, ok = _varint(data, pos, end)
        if not ok:
            return -1, E_VARINT, 0, 0, pos
        return number, wire, value, after, after
    if wire == LEN:
        n, pos, ok = _varint(data, pos, end)
        if not ok or n < 0 or pos + n > end:
            return -1, E_TRUNCATED, 0, 0, pos
        return number, wire, pos, pos + n, pos + n
    if wire == FIXED64:
        if pos + 8 > end:
            return -1, E_TRUNCATED, 0, 0, pos
        return number, wire, pos, pos + 8, pos + 8
    if wire == FIXED32:
        if pos + 4 > end:
            return -1, E_TRUNCATED, 0, 0, pos
        return number, wire, pos, pos + 4, pos + 4
    return -1, E_GROUP if wire == 3 or wire == 4 else E_WIRE_TYPE, 0, 0, pos


@njit(cache=True, inline="always")
def _fail(sc, code, pos):
    """Record why and where a walk stopped (the first reason wins); returns False."""
    if sc[S_ERROR] == E_NONE:
        sc[S_ERROR] = code
        sc[S_ERROR_AT] = pos
    return False


@njit(cache=True, inline="always")
def _f64(data, a):
    """The little-endian IEEE 754 double at ``a``: its bytes, read as one 64-bit word, then bitcast."""
    bits = np.uint64(data[a])
    for i in range(1, 8):
        bits |= np.uint64(data[a + i]) << np.uint64(8 * i)
    return np.uint64(bits).view(np.float64)


@njit(cache=True, inline="always")
def _f32(data, a):
    """The little-endian IEEE 754 float at ``a``: its bytes, read as one 32-bit word, then bitcast."""
    bits = np.uint32(data[a])
    for i in range(1, 4):
        bits |= np.uint32(data[a + i]) << np.uint32(8 * i)
    return np.uint32(bits).view(np.float32)


@njit(cache=True, inline="always")
def _wrong(sc, wire, want, pos):
    """Record a wire-type error when ``wire`` is not ``want``; True if it was wrong."""
    if wire != want:
        _fail(sc, E_WIRE_TYPE, pos)
        return True
    return False


_X_KEY, _Y_KEY, _Z_KEY = ((POINT_X + i) << 3 | FIXED64 for i in range(3))
_POINT_BYTES = 27
"""A MapPoint with all three coordinates in field order, as WOMD's writers put them: three one-byte keys,
each with its double."""


@njit(cache=True)
def _point(data, a, b, sc, out, row):
    """A MapPoint into ``out[row]`` (x, y, z), however its fields are laid out."""
    out[row, 0] = 0.0
    out[row, 1] = 0.0
    out[row, 2] = 0.0
    bad = False  # a wrong wire type, reported after the loop: the hot loop stays simple
    pos = a
    while pos < b:
        number, wire, c, d, pos = _field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if POINT_X <= number < POINT_X + 3:
            if wire == FIXED64:
                out[row, number - POINT_X] = _f64(data, c)
            else:
                bad = True
    return not bad or _fail(sc, E_WIRE_TYPE, a)


@njit(cache=True, inline="always")
def _ints(data, a, b, sc, out, row, count):
    """Varint fields 1..count of a small message into ``out[row]`` (BoundarySegment, LaneNeighbor)."""
    for i in range(count):
        out[row, i] = 0
    bad = False
    pos = a
    while pos < b:
        number, wire, c, d, pos = _field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if 1 <= number <= count:
            if wire == VARINT:
                out[row, number - 1] = c
            else:
                bad = True
    return not bad or _fail(sc, E_WIRE_TYPE, a)


@njit(cache=True, inline="always")
def _repeated_ints(data, wire, c, d, pos, sc, fill, cnt, slot, values, owners, owner):
    """One occurrence of a repeated int field, packed or not, appended to ``values``."""
    if wire == VARINT:
        if fill and cnt[slot] < len(values):
            values[cnt[slot]] = c
            owners[cnt[slot]] = owner
        cnt[slot] += 1
        return True
    if wire != LEN:
        _fail(sc, E_WIRE_TYPE, pos)
        return False
    p = c
    while p < d:
        value, p, ok = _varint(data, p, d)
        if not ok:
            _fail(sc, E_TRUNCATED, p)
            return False
        if fill and cnt[slot] < len(values):
            values[cnt[slot]] = value
            owners[cnt[slot]] = owner
        cnt[slot] += 1
    return True


@njit(cache=True)
def _track(data, a, b, sc, fill, cnt, tracks, xyz, f32, valid, owner):
    """A Track: id (1), object type (2), and its states (3).

    An ObjectState holds center x, y, z (2-4), sizes, heading and velocity (5-10)
    and valid (11). Its fields are read here, not in a call: a call that takes
    arrays costs more than the state's ten fields.
    """
    row = cnt[N_TRACK]
    if fill and row < len(tracks):
        tracks[row, 0] = 0
        tracks[row, 1] = 0
    ok = True
    pos = a
    while pos < b:
        number, wire, c, d, pos = _field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if number == TRACK_STATES:
            at = cnt[N_STATE]
            cnt[N_STATE] = at + 1
            if wire != LEN:
                ok = False
                continue
            if not fill or at >= len(valid):
                continue
            for i in range(3):
                xyz[at, i] = 0.0
            for i in range(6):
                f32[at, i] = 0.0
            valid[at] = 0
            owner[at] = row
            p = c
            while p < d:
                k, w, e, f, p = _field(data, p, d)
                if k < 0:
                    return _fail(sc, w, p)
                if STATE_CENTER_X <= k < STATE_CENTER_X + 3 and w == FIXED64:
                    xyz[at, k - STATE_CENTER_X] = _f64(data, e)
                elif STATE_LENGTH <= k <= STATE_HEADING_LAST and w == FIXED32:
                    f32[at, k - STATE_LENGTH] = _f32(data, e)
                elif k == STATE_VALID and w == VARINT:
                    valid[at] = 1 if e != 0 else 0
                elif STATE_CENTER_X <= k <= STATE_VALID:
                    ok = False
        elif number == TRACK_ID or number == TRACK_TYPE:
            if wire == VARINT:
                if fill and row < len(tracks):
                    tracks[row, 0 if number == TRACK_ID else 1] = c
            else:
                ok = False
    cnt[N_TRACK] += 1
    return ok or _fail(sc, E_WIRE_TYPE, a)


@njit(cache=True)
def _neighbor(data, a, b, sc, fill, cnt, neighbors, neighbor_owner, owner, nb_bounds, nb_owner):
    """A LaneNeighbor: feature id and point ranges (1-5), and its boundary segments (6)."""
    row = cnt[N_NEIGHBOR]
    if fill and row < len(neighbor_owner):
        for k in range(5):
            neighbors[row, k] = 0
        neighbor_owner[row] = owner
    pos = a
    while pos < b:
        number, wire, c, d, pos = _field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if 1 <= number <= 5:
            if _wrong(sc, wire, VARINT, pos):
                return False
            if fill and row < len(neighbor_owner):
                neighbors[row, number - 1] = c
        elif number == NEIGHBOR_BOUNDARIES:
            if _wrong(sc, wire, LEN, pos):
                return False
            if fill and cnt[N_NEIGHBOR_BOUNDARY] < len(nb_owner):
                if not _ints(data, c, d, sc, nb_bounds, cnt[N_NEIGHBOR_BOUNDARY], 4):
                    return False
                nb_owner[cnt[N_NEIGHBOR_BOUNDARY]] = row
            cnt[N_NEIGHBOR_BOUNDARY] += 1
    cnt[N_NEIGHBOR] += 1
    return True


@njit(cache=True)
def _feature(
    data,
    a,
    b,
    sc,
    fill,
    cnt,
    feat_i,
    feat_f,
    points,
    point_owner,
    lists,
    list_owner,
    bounds,
    bound_owner,
    neighbors,
    neighbor_owner,
    nb_bounds,
    nb_owner,
):
    """A MapFeature: its id, which kind it is, and everything the kind holds.

    A field of the wrong wire type clears ``ok`` and is skipped rather than
    read; the walk goes on (its framing is sound) and reports it at the end,
    which keeps the loops free of early exits, and fast.
    """
    row = cnt[N_FEATURE]
    if fill and row < len(feat_f):
        feat_i[row, 0] = 0  # id
        feat_i[row, 1] = 0  # kind
        feat_i[row, 2] = 0  # subtype
        feat_i[row, 3] = 0  # interpolating
        feat_f[row] = 0.0  # speed limit
    ok = True
    pos = a
    while pos < b:
        number, wire, c, d, pos = _field(data, pos, b)
        if number < 0:
            return _fail(sc, wire, pos)
        if number == FEATURE_ID:
            if wire == VARINT:
                if fill and row < len(feat_f):
                    feat_i[row, 0] = c
            else:
                ok = False
            continue
        kind = _KIND_OF[number] if 0 <= number < len(_KIND_OF) else 0
        if kind == 0:
            continue
        if wire != LEN:
            ok = False
            continue
        if fill and row < len(feat_f):
            feat_i[row, 1] = kind
        points_field = _POINTS_OF[kind]
        inner = c
        while inner < d:
            k, w, e, f, inner = _field(data, inner, d)
            if k < 0:
                return _fail(sc, w, inner)
            if k == points_field:
                # The hot loop: tens of thousands of points. It is written out here, not called,
                # because each call that takes arrays costs more than reading the point.
                at = cnt[N_POINT]
                if w != LEN:
                    ok = False
                elif fill and at < len(point_owner):
                    if f - e == _POINT_BYTES and data[e] == _X_KEY and data[e + 9] == _Y_KEY and data[e + 18] == _Z_KEY:
                        points[at, 0] = _f64(data, e + 1)
                        points[at, 1] = _f64(data, e + 10)
                        points[at, 2] = _f64(data, e + 19)
                    else:
                        ok &= _point(data, e, f, sc, points, at)
                    point_owner[at] = row
                cnt[N_POINT] = at + 1
                continue
            if kind == 1:  # LaneCenter
                if k == LANE_SPEED:
                    if w == FIXED64:
                        if fill and row < len(feat_f):
                            feat_f[row] = _f64(data, e)
                    else:
                        ok = False
                elif k == LANE_TYPE or k == LANE_INTERPOLATING:
                    if w == VARINT:
                        if fill and row < len(feat_f):
                            feat_i[row, 2 if k == LANE_TYPE else 3] = e if k == LANE_TYPE else (1 if e != 0 else 0)
                    else:
                        ok = False
                elif k == LANE_ENTRY or k == LANE_EXIT:
                    slot = N_ENTRY if k == LANE_ENTRY else N_EXIT
                    ok &= _repeated_ints(
                        data,
                        w,
                        e,
                        f,
                        inner,
                        sc,
                        fill,
                        cnt,
                        slot,
                        lists[slot - N_ENTRY],
                        list_owner[slot - N_ENTRY],
                        row,
                    )
                elif k == LANE_LEFT_NEIGHBORS or k == LANE_RIGHT_NEIGHBORS:
                    if w == LEN:
                        side = 0 if k == LANE_LEFT_NEIGHBORS else 1
                        ok &= _neighbor(
                            data, e, f, sc, fill, cnt, neighbors, neighbor_owner, row * 2 + side, nb_bounds, nb_owner
                        )
                    else:
                        ok = False
                elif k == LANE_LEFT_BOUNDARIES or k == LANE_RIGHT_BOUNDARIES:
                    if w == LEN:
                        if fill and cnt[N_BOUNDARY] < len(bound_owner):
                            ok &= _ints(data, e, f, sc, bounds, cnt[N_BOUNDARY], 4)
                            bound_owner[cnt[N_BOUNDARY]] = row * 2 + (0 if k == LANE_LEFT_BOUNDARIES else 1)
                        cnt[N_BOUNDARY] += 1
                    else:
                        ok = False
            elif kind == 2 or kind == 3:  # RoadLine, RoadEdge
                if k == LINE_TYPE:
                    if w == VARINT:
                        if fill and row < len(feat_f):
                            feat_i[row, 2] = e
                    else:
                        ok = False
            elif kind == 4:  # StopSign
                if k == STOP_LANE:
                    ok &= _repeated_ints(data, w, e, f, inner, sc, fill, cnt, N_STOP_LANE, lists[2], list_owner[2], row)
    cnt[N_FEATURE] += 1
    return ok or _fail(sc, E_WIRE_TYPE, a)


@njit(cache=True)
def walk(
    data,
    fill,
    cnt,
    sc,
    timestamps,
    tracks,
    xyz,
    f32,
    valid,
    state_owner,
    predict,
    interest,
    interest_owner,
    feat_i,
    feat_f,
    points,
    point_owner,
    lists,
    list_owner,
    bounds,
    bound_owner,
    neighbors,
    neighbor_owner,
    nb_bounds,
    nb_owner,
    lane_states,
    lane_xyz,
    lane_owner,
):
    """Walk one serialized Scenario: count what it holds, and fill the arrays where they have room.

    With ``fill`` false nothing is written: a pure count.

    Returns False on malformed bytes, with the reason and position in ``sc``.
    """
    end = len(data)
    pos = 0
    while pos < end:
        number, wire, a, b, pos = _field(data, pos, end)
        if number < 0:
            return _fail(sc, wire, pos)
        if number == SCENARIO_TRACKS:
            if _wrong(sc, wire, LEN, pos) or not _track(
                data, a, b, sc, fill, cnt, tracks, xyz, f32, valid, state_owner
            ):
                return False
        elif number == SCENARIO_MAP:
            if _wrong(sc, wire, LEN, pos) or not _feature(
                data,
                a,
                b,
                sc,
                fill,
                cnt,
                feat_i,
                feat_f,
                points,
                point_owner,
                lists,
                list_owner,
                bounds,
                bound_owner,
                neighbors,
                neighbor_owner,
                nb_bounds,
                nb_owner,
            ):
                return False
        elif number == SCENARIO_DYNAMIC:
            if _wrong(sc, wire, LEN, pos):
                return False
            step = cnt[N_DYNAMIC]
            inner = a
            while inner < b:
                k, w, e, f, inner = _field(data, inner, b)
                if k < 0:
                    return _fail(sc, w, inner)
                if k != DYNAMIC_LANE_STATES:
                    continue
                if _wrong(sc, w, LEN, inner):
                    return False
                if fill and cnt[N_LANE_STATE] < len(lane_owner):
                    row = cnt[N_LANE_STATE]
                    lane_states[row, 0] = 0
                    lane_states[row, 1] = 0
                    lane_xyz[row, 0] = 0.0
                    lane_xyz[row, 1] = 0.0
                    lane_xyz[row, 2] = 0.0
                    lane_owner[row] = step
                    p = e
                    while p < f:
                        kk, ww, g, h, p = _field(data, p, f)
                        if kk < 0:
                            return _fail(sc, ww, p)
                        if kk == LANE_STATE_LANE or kk == LANE_STATE_STATE:
                            if _wrong(sc, ww, VARINT, p):
                                return False
                            lane_states[row, 0 if kk == LANE_STATE_LANE else 1] = g
                        elif kk == LANE_STATE_STOP_POINT:
                            if _wrong(sc, ww, LEN, p) or not _point(data, g, h, sc, lane_xyz, row):
                                return False
                cnt[N_LANE_STATE] += 1
            cnt[N_DYNAMIC] += 1
        elif number == SCENARIO_TIMESTAMPS:  # unpacked or packed doubles
            if wire == FIXED64:
                if fill and cnt[N_TIMESTAMP] < len(timestamps):
                    timestamps[cnt[N_TIMESTAMP]] = _f64(data, a)
                cnt[N_TIMESTAMP] += 1
            elif wire == LEN and (b - a) % 8 == 0:
                for q in range(a, b, 8):
                    if fill and cnt[N_TIMESTAMP] < len(timestamps):
                        timestamps[cnt[N_TIMESTAMP]] = _f64(data, q)
                    cnt[N_TIMESTAMP] += 1
            else:
                _fail(sc, E_WIRE_TYPE, pos)
                return False
        elif number == SCENARIO_ID:
            if _wrong(sc, wire, LEN, pos):
                return False
            sc[S_ID_START] = a
            sc[S_ID_END] = b
        elif number == SCENARIO_CURRENT or number == SCENARIO_SDC:
            if _wrong(sc, wire, VARINT, pos):
                return False
            sc[S_CURRENT if number == SCENARIO_CURRENT else S_SDC] = a
        elif number == SCENARIO_PREDICT:
            if _wrong(sc, wire, LEN, pos):
                return False
            if fill and cnt[N_PREDICT] < len(predict) and not _ints(data, a, b, sc, predict, cnt[N_PREDICT], 2):
                return False
            cnt[N_PREDICT] += 1
        elif number == SCENARIO_INTEREST:
            if not _repeated_ints(data, wire, a, b, pos, sc, fill, cnt, N_INTEREST, interest, interest_owner, 0):
                return False
    return True
