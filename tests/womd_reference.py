"""A slow, obvious reading of Scenario protos through the official classes, for tests.

It walks every message with the official ``scenario_pb2`` API, one value at a
time, and is what occsim's batched wire decoder is checked against.
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass

import numpy as np

from occsim.types import MapKind

STATE_FIELDS = (
    "center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x", "velocity_y", "valid",
)
"""The fields of an ``ObjectState``, in proto order."""

KINDS = {
    "lane": MapKind.LANE,
    "road_line": MapKind.ROAD_LINE,
    "road_edge": MapKind.ROAD_EDGE,
    "stop_sign": MapKind.STOP_SIGN,
    "crosswalk": MapKind.CROSSWALK,
    "speed_bump": MapKind.SPEED_BUMP,
    "driveway": MapKind.DRIVEWAY,
}


def reference(proto) -> dict:
    """Everything occsim keeps of a Scenario, read value by value."""
    states = [[s for s in t.states] for t in proto.tracks]
    out = {
        "scenario_id": proto.scenario_id,
        "timestamps": list(proto.timestamps_seconds),
        "current_time_index": proto.current_time_index,
        "sdc_index": proto.sdc_track_index,
        "predict": [(p.track_index, p.difficulty) for p in proto.tracks_to_predict],
        "objects_of_interest": list(proto.objects_of_interest),
        "track_id": [t.id for t in proto.tracks],
        "track_type": [t.object_type for t in proto.tracks],
    }
    for name in STATE_FIELDS:
        out[name] = [[getattr(s, name) for s in row] for row in states]
    feats = []
    for f in proto.map_features:
        which = f.WhichOneof("feature_data")
        d = {
            "id": f.id,
            "kind": KINDS[which] if which else MapKind.NONE,
            "subtype": 0,
            "points": [],
            "speed": 0.0,
            "interp": False,
            "entry": [],
            "exit": [],
            "stop_lanes": [],
            "boundaries": [],
            "neighbors": [],
        }
        if which is None:
            feats.append(d)
            continue
        msg = getattr(f, which)
        if which == "lane":
            d.update(
                subtype=msg.type,
                speed=msg.speed_limit_mph,
                interp=msg.interpolating,
                entry=list(msg.entry_lanes),
                exit=list(msg.exit_lanes),
            )
            d["points"] = [(p.x, p.y, p.z) for p in msg.polyline]
            for side, bs in ((0, msg.left_boundaries), (1, msg.right_boundaries)):
                d["boundaries"] += [
                    (side, b.lane_start_index, b.lane_end_index, b.boundary_feature_id, b.boundary_type) for b in bs
                ]
            for side, ns in ((0, msg.left_neighbors), (1, msg.right_neighbors)):
                d["neighbors"] += [
                    (
                        side,
                        n.feature_id,
                        n.self_start_index,
                        n.self_end_index,
                        n.neighbor_start_index,
                        n.neighbor_end_index,
                        [
                            (b.lane_start_index, b.lane_end_index, b.boundary_feature_id, b.boundary_type)
                            for b in n.boundaries
                        ],
                    )
                    for n in ns
                ]
        elif which in ("road_line", "road_edge"):
            d["subtype"] = msg.type
            d["points"] = [(p.x, p.y, p.z) for p in msg.polyline]
        elif which == "stop_sign":
            d["stop_lanes"] = list(msg.lane)
            if msg.HasField("position"):
                d["points"] = [(msg.position.x, msg.position.y, msg.position.z)]
        else:
            d["points"] = [(p.x, p.y, p.z) for p in msg.polygon]
        feats.append(d)
    out["features"] = feats
    out["signals"] = [
        [(s.lane, s.state, s.stop_point.x, s.stop_point.y, s.stop_point.z) for s in d.lane_states]
        for d in proto.dynamic_map_states
    ]
    return out


def from_scene(scene) -> dict:
    """The same dictionary, read from an occsim Scene."""
    t, m, g = scene.tracks, scene.map, scene.signals
    out = {
        "scenario_id": scene.scenario_id,
        "timestamps": scene.timestamps.tolist(),
        "current_time_index": scene.current_time_index,
        "sdc_index": scene.sdc_index,
        "predict": list(zip(scene.predict_index.tolist(), scene.predict_difficulty.tolist())),
        "objects_of_interest": scene.objects_of_interest.tolist(),
        "track_id": t.id.tolist(),
        "track_type": t.type.tolist(),
    }
    names = {"center_x": "x", "center_y": "y", "center_z": "z"}
    for name in STATE_FIELDS:
        out[name] = getattr(t, names.get(name, name)).tolist()
    feats = []
    for i in range(len(m)):
        sel_b = m.boundaries.feature == i
        sel_n = np.flatnonzero(m.neighbors.feature == i)
        feats.append(
            {
                "id": int(m.id[i]),
                "kind": int(m.kind[i]),
                "subtype": int(m.subtype[i]),
                "points": [tuple(p) for p in m.points[i].tolist()],
                "speed": float(m.speed_limit_mph[i]),
                "interp": bool(m.interpolating[i]),
                "entry": m.entry_lanes[i].tolist(),
                "exit": m.exit_lanes[i].tolist(),
                "stop_lanes": m.stop_sign_lanes[i].tolist(),
                "boundaries": list(
                    zip(
                        m.boundaries.side[sel_b].tolist(),
                        m.boundaries.lane_start_index[sel_b].tolist(),
                        m.boundaries.lane_end_index[sel_b].tolist(),
                        m.boundaries.boundary_feature_id[sel_b].tolist(),
                        m.boundaries.boundary_type[sel_b].tolist(),
                    )
                ),
                "neighbors": [
                    (
                        int(m.neighbors.side[j]),
                        int(m.neighbors.feature_id[j]),
                        int(m.neighbors.self_start_index[j]),
                        int(m.neighbors.self_end_index[j]),
                        int(m.neighbors.neighbor_start_index[j]),
                        int(m.neighbors.neighbor_end_index[j]),
                        [tuple(r) for r in m.neighbors.boundaries[j].tolist()],
                    )
                    for j in sel_n
                ],
            }
        )
    out["features"] = feats
    out["signals"] = [
        [
            (int(lane), int(st), *map(float, p))
            for lane, st, p in zip(
                g.lane[s].tolist(),
                g.state[g.lane.offsets[s] : g.lane.offsets[s + 1]].tolist(),
                g.stop_point[g.lane.offsets[s] : g.lane.offsets[s + 1]],
            )
        ]
        for s in range(len(g.lane))
    ]
    return out


def scenes_equal(a, b) -> bool:
    """Field-by-field equality of two occsim dataclasses of arrays."""
    if is_dataclass(a):
        return type(a) is type(b) and all(scenes_equal(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    return a == b
