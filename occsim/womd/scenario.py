"""Decode WOMD ``Scenario`` protos, straight from their bytes, into :class:`~occsim.scene.Scene`.

The walk over the record's fields is compiled (``occsim.womd.kernel``); this
module gives it arrays to fill, runs it, and assembles the scene from them.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from occsim.scene import (
    STATE_FLOATS,
    LaneLinks,
    LaneNeighbors,
    MapFeatures,
    Presence,
    Ragged,
    Scene,
    Signals,
    Tracks,
    Undecoded,
)
from occsim.womd import kernel as k
from occsim.womd.wire import LEN, WireError, next_field


def _arrays(n: np.ndarray) -> k.Arrays:
    """The kernel's output arrays, with room for ``n`` records of each kind."""
    lists = (k.N_ENTRY, k.N_EXIT, k.N_STOP_LANE)
    return k.Arrays(
        timestamps=np.empty(n[k.N_TIMESTAMP], np.float64),
        predict=np.empty((n[k.N_PREDICT], 3), np.int64),
        interest=np.empty(n[k.N_INTEREST], np.int64),
        interest_owner=np.empty(n[k.N_INTEREST], np.int64),
        kept=np.empty((n[k.N_KEPT], 3), np.int64),
        track=k.TrackArrays(
            tracks=np.empty((n[k.N_TRACK], 3), np.int64),
            xyz=np.empty((n[k.N_STATE], 3), np.float64),
            f32=np.empty((n[k.N_STATE], 6), np.float32),
            valid=np.empty(n[k.N_STATE], np.uint8),
            state_set=np.empty(n[k.N_STATE], np.uint16),
            state_owner=np.empty(n[k.N_STATE], np.int64),
        ),
        map=k.MapArrays(
            feat_i=np.empty((n[k.N_FEATURE], 5), np.int64),
            feat_f=np.empty(n[k.N_FEATURE], np.float64),
            points=np.empty((n[k.N_POINT], 3), np.float64),
            point_set=np.empty(n[k.N_POINT], np.uint8),
            point_owner=np.empty(n[k.N_POINT], np.int64),
            lists=tuple(np.empty(n[s], np.int64) for s in lists),
            list_owner=tuple(np.empty(n[s], np.int64) for s in lists),
            bounds=np.empty((n[k.N_BOUNDARY], 5), np.int64),
            bound_owner=np.empty(n[k.N_BOUNDARY], np.int64),
            neighbors=np.empty((n[k.N_NEIGHBOR], 6), np.int64),
            neighbor_owner=np.empty(n[k.N_NEIGHBOR], np.int64),
            nb_bounds=np.empty((n[k.N_NEIGHBOR_BOUNDARY], 5), np.int64),
            nb_owner=np.empty(n[k.N_NEIGHBOR_BOUNDARY], np.int64),
        ),
        signal=k.SignalArrays(
            lane_states=np.empty((n[k.N_LANE_STATE], 3), np.int64),
            lane_xyz=np.empty((n[k.N_LANE_STATE], 3), np.float64),
            lane_owner=np.empty(n[k.N_LANE_STATE], np.int64),
        ),
    )


_capacity = np.zeros(k.COUNTS, np.int64)
"""Room for each kind of record: the most any scenario decoded in this process has held."""


class UnknownFieldError(WireError):
    """A field number that a message below the Scenario does not define: occsim could not put it back."""


def _refusal(sc: np.ndarray) -> WireError:
    """Why a walk stopped, as the error to raise."""
    code, at = int(sc[k.S_ERROR]), int(sc[k.S_ERROR_AT])
    if code == k.E_UNKNOWN_FIELD:
        return UnknownFieldError(
            f"{k.ERRORS[code]}: field {int(sc[k.S_ERROR_FIELD])} of a {k.MESSAGES[int(sc[k.S_ERROR_MESSAGE])]} "
            "(from a newer WOMD release?); occsim keeps the unknown fields of the Scenario itself, but not those "
            f"inside its messages, which it could not put back where they were (at byte {at})"
        )
    return WireError(f"{k.ERRORS[code]} (at byte {at})")


def _walk(data: np.ndarray) -> tuple[np.ndarray, np.ndarray, k.Arrays]:
    """Run the kernel: ``(counts, scalars, arrays)``, each array cut to its count."""
    global _capacity
    while True:
        cnt = np.zeros(k.COUNTS, np.int64)
        sc = np.zeros(k.SCALARS, np.int64)
        out = _arrays(_capacity)
        if not k.walk(data, True, cnt, sc, out):
            raise _refusal(sc)
        need = cnt.copy()
        features = slice(k.N_POINT, k.N_POINT + k.FEATURE_RECORDS)
        need[features] = np.maximum(cnt[features], sc[k.S_PEAK : k.S_PEAK + k.FEATURE_RECORDS])
        if (need <= _capacity).all():
            break
        # a larger scenario than any before: make room (with some to spare) and walk again
        _capacity = np.maximum(_capacity, need + need // 4)
    sizes = _arrays(cnt)

    def cut(array, small):
        if not isinstance(array, tuple):
            return array[: len(small)]
        parts = map(cut, array, small)
        return type(array)(*parts) if hasattr(array, "_fields") else tuple(parts)

    return cnt, sc, k.Arrays(*map(cut, out, sizes))


def _undecoded(buf: bytes, kept: np.ndarray) -> Undecoded:
    """The bytes of the fields the walk kept (its ``kept`` rows), as the record held them."""
    lidar, camera, unknown = [], [], []
    for number, start, end in kept.tolist():
        {k.SCENARIO_LIDAR: lidar, k.SCENARIO_CAMERA_TOKENS: camera}.get(number, unknown).append(buf[start:end])
    return Undecoded(lidar=lidar, camera_tokens=camera, unknown_fields=b"".join(unknown))


COMPILE_NOTICE = "compiling the WOMD decoder, once per environment, about a minute"


def decoder_is_compiled() -> bool:
    """Whether the decoder's machine code is at hand: compiled in this process, or in numba's cache."""
    if k.walk.signatures:
        return True
    try:
        cache = k.walk._cache
        return os.path.exists(os.path.join(cache._cache_path, cache._cache_file._index_name))
    except AttributeError:  # another layout of numba's cache: say nothing rather than something wrong
        return True


def compile_decoder(announce: bool = True) -> None:
    """Compile the decoder in this process (and into numba's cache), first saying so on stderr if it must.

    ``make setup`` runs this once, so that no run waits a silent minute; a process that forks
    workers runs it before, so that they share the code instead of each compiling it.
    """
    if announce and not decoder_is_compiled():
        print(COMPILE_NOTICE, file=sys.stderr, flush=True)
    try:
        _walk(np.frombuffer(b"\x2a\x01a", np.uint8))  # scenario_id "a": the walk's types, not a scene
    except WireError:
        pass
    looks_like_tf_example(b"")  # the wire reader called from Python, which describes a record that is not a scene


def _starts(owners: np.ndarray, rows: int) -> np.ndarray:
    """(rows + 1,) where each row's items begin, item i being row ``owners[i]``'s, and where the last row ends.

    The walk appends each record's items in turn, so the owners never decrease, and a row begins where its
    number would be inserted among them.
    """
    return np.searchsorted(owners, np.arange(rows + 1))


def _ragged(values: np.ndarray, owners: np.ndarray, rows: int) -> Ragged:
    return Ragged(values, _starts(owners, rows))


def decode_scenario(buf: bytes) -> Scene:
    """Decode one serialized WOMD ``Scenario``.

    Raises:
        WireError: the bytes are not a Scenario (or are damaged), with a reason; an
            :class:`UnknownFieldError` for a field number a message below the Scenario does not define.
    """
    counts, sc, a = _walk(np.frombuffer(buf, np.uint8))
    if sc[k.S_ID_END] <= sc[k.S_ID_START]:
        raise WireError("the record has no scenario_id, so it is not a WOMD Scenario")
    try:
        scenario_id = buf[sc[k.S_ID_START] : sc[k.S_ID_END]].decode("utf-8")
    except UnicodeDecodeError:
        raise WireError(f"scenario_id is not UTF-8 text (at byte {int(sc[k.S_ID_START])})") from None
    t, m, g = a.track, a.map, a.signal
    num_tracks, num_steps = len(t.tracks), len(a.timestamps)
    per_track = np.diff(_starts(t.state_owner, num_tracks))
    if num_tracks and not (per_track == num_steps).all():
        bad = int(np.argmax(per_track != num_steps))
        raise WireError(
            f"track {bad} (id {t.tracks[bad, 0]}) has {per_track[bad]} states but the scenario has {num_steps} steps"
        )
    shape = (num_tracks, num_steps)
    tracks = Tracks(
        id=t.tracks[:, 0].copy(),
        type=t.tracks[:, 1].astype(np.int8),
        x=t.xyz[:, 0].reshape(shape),
        y=t.xyz[:, 1].reshape(shape),
        z=t.xyz[:, 2].reshape(shape),
        **{name: t.f32[:, i].reshape(shape) for i, name in enumerate(STATE_FLOATS)},
        valid=t.valid.astype(bool).reshape(shape),
    )
    num_features = len(m.feat_i)
    entry, exit_, stop = (_ragged(v, o, num_features) for v, o in zip(m.lists, m.list_owner))
    bounds, owner = m.bounds, m.bound_owner
    nbr, nbr_owner = m.neighbors, m.neighbor_owner
    map_features = MapFeatures(
        id=m.feat_i[:, 0].copy(),
        kind=m.feat_i[:, 1].astype(np.int8),
        subtype=m.feat_i[:, 2].astype(np.int8),
        points=_ragged(m.points, m.point_owner, num_features),
        speed_limit_mph=m.feat_f,
        interpolating=m.feat_i[:, 3].astype(bool),
        entry_lanes=entry,
        exit_lanes=exit_,
        stop_sign_lanes=stop,
        boundaries=LaneLinks(
            feature=(owner // 2).astype(np.int32),
            side=(owner % 2).astype(np.int8),
            lane_start_index=bounds[:, 0].astype(np.int32),
            lane_end_index=bounds[:, 1].astype(np.int32),
            boundary_feature_id=bounds[:, 2].copy(),
            boundary_type=bounds[:, 3].astype(np.int8),
        ),
        neighbors=LaneNeighbors(
            feature=(nbr_owner // 2).astype(np.int32),
            side=(nbr_owner % 2).astype(np.int8),
            feature_id=nbr[:, 0].copy(),
            self_start_index=nbr[:, 1].astype(np.int32),
            self_end_index=nbr[:, 2].astype(np.int32),
            neighbor_start_index=nbr[:, 3].astype(np.int32),
            neighbor_end_index=nbr[:, 4].astype(np.int32),
            boundaries=_ragged(m.nb_bounds[:, :4], m.nb_owner, len(nbr)),
        ),
    )
    states = g.lane_states
    signals = Signals(
        lane=_ragged(states[:, 0].copy(), g.lane_owner, int(counts[k.N_DYNAMIC])),
        state=states[:, 1].astype(np.int8),
        stop_point=g.lane_xyz,
    )
    presence = Presence(
        scenario=int(sc[k.S_SET]),
        tracks=t.tracks[:, 2].astype(np.uint8),
        states=t.state_set.reshape(shape),
        predict=a.predict[:, 2].astype(np.uint8),
        map=m.feat_i[:, 4].astype(np.uint8),
        points=m.point_set,
        boundaries=bounds[:, 4].astype(np.uint8),
        neighbors=nbr[:, 5].astype(np.uint8),
        neighbor_boundaries=m.nb_bounds[:, 4].astype(np.uint8),
        signals=states[:, 2].astype(np.uint8),
    )
    return Scene(
        scenario_id=scenario_id,
        timestamps=a.timestamps,
        current_time_index=int(sc[k.S_CURRENT]),
        sdc_index=int(sc[k.S_SDC]),
        predict_index=a.predict[:, 0].astype(np.int32),
        predict_difficulty=a.predict[:, 1].astype(np.int8),
        objects_of_interest=a.interest,
        tracks=tracks,
        map=map_features,
        signals=signals,
        undecoded=_undecoded(buf, a.kept),
        presence=presence,
    )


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
    except (WireError, UnicodeDecodeError):
        return False


def describe_bad_record(buf: bytes, error: WireError) -> str:
    """What to tell the user about a record that is not a Scenario."""
    if looks_like_tf_example(buf):
        return (
            "this record is a tf.Example, not a Scenario proto: occsim reads WOMD's Scenario-format files "
            "(the 'scenario' folders of the motion dataset), not its 'tf_example' ones"
        )
    return f"not a WOMD Scenario proto ({error})"
