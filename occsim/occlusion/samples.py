"""Observability settings, and the making of one sample from a scene.

DESIGN.md ("Definitions") gives the rules: each occluder's shadow is active for
the whole sample with probability p; the occlusion of interest is one occluder
near the ego whose shadow is active whatever p says (``single``, the paper's
protocol and the default), the union of the active shadows (``union``), or
nothing (``none``). Anchors fill it without knowing where the hidden agents
are; only the labels use the truth: each hidden agent inside it owns one
anchor of its own, by an optimal matching. Every draw comes from a generator
seeded by (seed, scenario_id, ego, t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from occsim.config import GEOMETRY, TIMING
from occsim.geometry import hidden_masks, in_shadow, shadow_polygons, shadow_union
from occsim.geometry.frames import rotate, to_ego
from occsim.geometry.polylines import polylines_in_range
from occsim.occlusion.anchors import (
    corridor,
    grid_anchors,
    label_footprint,
    label_matched,
    poisson_anchors,
    uniform_anchors,
)
from occsim.occlusion.config import (
    LABEL_REACH,
    TIME_DRAW,
    Ego,
    Interest,
    Label,
    Observed,
    OccludeConfig,
    Query,
    Sampler,
    scenario_key,
)
from occsim.sample import Sample
from occsim.scene import Ragged, Scene

_NOTHING = shapely.Polygon()
"""The empty region: no shadow, no occlusion."""

def sample_rng(seed: int, scenario_id: str, ego_id: int, t: int) -> np.random.Generator:
    """The generator of every draw of one sample: independent of workers, shards and order."""
    return np.random.default_rng([seed, scenario_key(scenario_id), ego_id & 0xFFFFFFFFFFFF, t])


def egos_of(scene: Scene, config: OccludeConfig) -> list[int]:
    """Track indices of the sample egos of a scene, the SDC first, each once."""
    egos = []
    if config.ego in (Ego.sdc, Ego.all) and 0 <= scene.sdc_index < len(scene.tracks):
        egos.append(int(scene.sdc_index))
    if config.ego in (Ego.predict, Ego.all):
        egos += [int(i) for i in scene.predict_index if 0 <= i < len(scene.tracks) and int(i) not in egos]
    return egos


def times_of(scene: Scene, ego: int, config: OccludeConfig) -> list[int]:
    """The sample times of one ego: ``config.times``, or K of those where the ego is valid, drawn at random.

    The draw is seeded by (seed, scenario, ego), so it does not depend on workers or shards.
    """
    if not config.random_times:
        return list(config.times)
    pool = [t for t in config.times if scene.tracks.valid[ego, t]]
    if len(pool) <= config.random_times:
        return pool
    rng = sample_rng(config.seed, scene.scenario_id, int(scene.tracks.id[ego]), TIME_DRAW)
    return sorted(int(t) for t in rng.choice(pool, size=config.random_times, replace=False))


def map_in_range(scene: Scene, pose: np.ndarray, range_m: float, spacing: float):
    """The map polylines within range, in the ego frame, thinned.

    Each run of consecutive points of a feature within ``range_m`` of the ego is
    one polyline; thinning then keeps its first and last points and every point
    at least ``spacing`` from the last one kept.

    Returns:
        ``(points, kind, subtype, feature_id)``: points ragged by polyline, (P, 2)
        float32 in the ego frame; and (M,) codes and WOMD ids of the features.
    """
    m = scene.map
    points, starts, feature = polylines_in_range(m.points.values, m.points.offsets, pose, range_m, spacing)
    return Ragged(points, starts), m.kind[feature], m.subtype[feature], m.id[feature]


_AT_T = TIMING.history_steps - 1
"""The history step of t."""


@dataclass
class _Draft:
    """A sample set up to its occluders, in the ego frame at t; the ego is agent 0."""

    scene: Scene
    ego: int
    t: int
    pose: np.ndarray
    agents: np.ndarray
    boxes: np.ndarray
    valid: np.ndarray
    active: np.ndarray
    interest_occluder: int
    rng: np.random.Generator

    @cached_property
    def casters(self) -> np.ndarray:
        """``(C, 5)`` the boxes at t of the active occluders valid then, in agent order."""
        return self.boxes[self.active & self.valid[:, _AT_T], _AT_T]


def make_sample(scene: Scene, ego: int, t: int, config: OccludeConfig) -> Sample | str:
    """One sample, or the reason there is none (the ego is not valid at t)."""
    return make_samples([(scene, ego, t)], config)[0]


def make_samples(requests: list[tuple[Scene, int, int]], config: OccludeConfig) -> list[Sample | str]:
    """The sample of each ``(scene, ego, t)``, or the reason there is none, as :func:`make_sample`.

    The hidden masks and the shadow polygons of the whole batch are computed
    together, which is faster than sample by sample; the rows are the same.
    """
    drafts = [_draft(scene, ego, t, config) for scene, ego, t in requests]
    ready = [d for d in drafts if not isinstance(d, str)]
    if config.interest == Interest.single:
        _pick_single(ready)
    scenes = [(d.boxes[0, :, :2], d.boxes, d.valid, d.active) for d in ready]
    hidden = hidden_masks(scenes, config.visibility, config.range_m)
    casters = [d.casters for d in ready]
    egos = [np.broadcast_to(d.boxes[0, _AT_T, :2], (len(c), 2)) for d, c in zip(ready, casters)]
    polygons = shadow_polygons(
        np.concatenate([np.zeros((0, 2)), *egos]), np.concatenate([np.zeros((0, 5)), *casters]), config.range_m
    )
    ends = np.cumsum([len(c) for c in casters], dtype=int)
    shadows = [polygons[end - len(c) : end] for c, end in zip(casters, ends)]
    made = iter([_finish(d, mask, own, config) for d, mask, own in zip(ready, hidden, shadows)])
    return [d if isinstance(d, str) else next(made) for d in drafts]


def _draft(scene: Scene, ego: int, t: int, config: OccludeConfig) -> _Draft | str:
    tr = scene.tracks
    if not tr.valid[ego, t]:
        return "ego not valid at t"
    steps = slice(t - TIMING.history_steps + 1, t + 1)
    pose = np.array([tr.x[ego, t], tr.y[ego, t], tr.heading[ego, t]], np.float64)
    world = np.stack([tr.x[:, steps], tr.y[:, steps]], axis=-1)  # (all, H, 2)
    xy = to_ego(world, pose)
    valid_all = tr.valid[:, steps]
    ego_xy = xy[ego]
    ego_seen = valid_all[ego]
    near = valid_all & (((xy - ego_xy[None]) ** 2).sum(-1) <= config.range_m**2)
    near &= ego_seen[None]
    agents = np.flatnonzero(near.any(axis=1))
    agents = np.concatenate([[ego], agents[agents != ego]])
    n = len(agents)

    rng = sample_rng(config.seed, scene.scenario_id, int(tr.id[ego]), t)
    active = rng.random(n) < config.prob
    active[0] = False
    heading = tr.heading[agents, steps].astype(np.float64) - pose[2]
    boxes = np.concatenate(
        [xy[agents], heading[..., None], tr.length[agents, steps][..., None], tr.width[agents, steps][..., None]],
        axis=-1,
    )
    valid = valid_all[agents] & ego_seen[None]  # without a viewpoint nothing is seen, nor hidden
    return _Draft(scene, ego, t, pose, agents, boxes, valid, active, -1, rng)


def _finish(d: _Draft, hidden: np.ndarray, polygons: np.ndarray, config: OccludeConfig) -> Sample:
    """The sample of a draft, given its hidden mask and the shadow polygons of :attr:`_Draft.casters`."""
    hidden[0] = False
    observed = d.valid & ~hidden
    occluders = np.flatnonzero(d.active).astype(np.int32)
    shadows = np.full(len(occluders), _NOTHING, dtype=object)
    shadows[d.valid[occluders, _AT_T]] = polygons
    occlusion = shadow_union(d.boxes[0, _AT_T, :2], d.casters, config.range_m)
    interest = _interest(d, occluders, shadows, occlusion, config)

    seen, seen_xy = _observed_anchors(d.boxes, observed, config.observed)
    occ_anchors, spacing = _anchors(interest, config, d.rng)
    targets = _occluded_targets(d.boxes[:, _AT_T], hidden[:, _AT_T], seen, interest, config)
    owner, unmatched, far, reach = _labels(occ_anchors, spacing, d.boxes[targets, _AT_T], config.label)
    occ_agent = np.full(len(owner), -1, np.int64)
    occ_agent[owner >= 0] = targets[owner[owner >= 0]]
    return _assemble(
        d,
        hidden,
        observed,
        occluders,
        shadows,
        occlusion,
        interest,
        anchors=np.concatenate([seen_xy, occ_anchors]).astype(np.float32),
        anchor_is_occlusion=np.concatenate([np.zeros(len(seen), bool), np.ones(len(occ_anchors), bool)]),
        anchor_agent=np.concatenate([seen, occ_agent]).astype(np.int32),
        anchor_spacing=spacing,
        interest_hidden=len(targets),
        labels_unmatched=unmatched,
        labels_far=far,
        label_reach=reach,
        config=config,
    )


def _interest(
    d: _Draft, occluders: np.ndarray, shadows: np.ndarray, occlusion: shapely.Geometry, config: OccludeConfig
) -> shapely.Geometry:
    """The occlusion of interest at t, cut by the query region."""
    if config.interest == Interest.union:
        interest = occlusion
    elif config.interest == Interest.single and d.interest_occluder >= 0:
        interest = shadows[np.flatnonzero(occluders == d.interest_occluder)[0]]
    else:
        return _NOTHING
    if config.query == Query.corridor and not interest.is_empty:
        tr = d.scene.tracks
        future = slice(d.t + 1, d.t + 1 + TIMING.future_steps)
        path = to_ego(np.stack([tr.x[d.ego, future], tr.y[d.ego, future]], axis=-1), d.pose)
        path = path[tr.valid[d.ego, future]]
        interest = shapely.intersection(interest, corridor(np.vstack([[0.0, 0.0], path]), config.corridor_width_m))
    return interest


def _observed_anchors(boxes: np.ndarray, observed: np.ndarray, rule: Observed) -> tuple[np.ndarray, np.ndarray]:
    """The agents that get an observed-agent anchor, and its position: ``(K,)`` indices, ``(K, 2)`` m.

    The ego's own plan is known: it is not asked about.
    """
    if rule == Observed.at_t:
        seen = np.flatnonzero(observed[:, _AT_T])
        seen = seen[seen != 0]
        return seen, boxes[seen, _AT_T, :2]
    seen = np.flatnonzero(observed.any(axis=1))
    seen = seen[seen != 0]
    last_seen = TIMING.history_steps - 1 - np.argmax(observed[seen, ::-1], axis=1)
    return seen, boxes[seen, last_seen, :2]


def _occluded_targets(
    boxes_t: np.ndarray, hidden_t: np.ndarray, seen: np.ndarray, interest: shapely.Geometry, config: OccludeConfig
) -> np.ndarray:
    """The agents hidden at t inside the occlusion of interest, that occlusion anchors are labelled for.

    An agent with an observed-agent anchor (a coasting track under ``--observed last-seen``) is
    not one: no agent stands for two targets. Agents hidden elsewhere are simply missing.
    """
    inside = hidden_t.copy()
    inside[seen] = False
    if interest.is_empty:
        return np.zeros(0, np.int64)
    if not (config.interest == Interest.union and config.query == Query.all and config.visibility == "center"):
        # an agent hidden by the centre rule has its centre in the union by definition; otherwise test it
        inside &= shapely.intersects_xy(interest, boxes_t[:, 0], boxes_t[:, 1])
    return np.flatnonzero(inside)


def _labels(
    anchors: np.ndarray, spacing: float, boxes: np.ndarray, rule: Label
) -> tuple[np.ndarray, int, int, float]:
    """Each occlusion anchor's agent (a row of ``boxes``, -1 when free), and the agents the labels miss.

    Returns:
        ``(owner (N,), unmatched, far, reach)``: ``unmatched`` agents own no anchor (there were
        fewer anchors than agents, or none in an agent's box); ``far`` agents' nearest own anchor
        lies beyond ``LABEL_REACH`` spacings of their centre; ``reach`` is the farthest any agent
        lies from its nearest own anchor (m, 0 without agents).
    """
    if rule == Label.matched:
        _, owner = label_matched(anchors, boxes[:, :2])
    else:
        _, owner = label_footprint(anchors, boxes)
    owned = owner >= 0
    reach = np.full(len(boxes), np.inf)
    np.minimum.at(reach, owner[owned], np.linalg.norm(anchors[owned] - boxes[owner[owned], :2], axis=1))
    found = np.isfinite(reach)
    far = int((reach[found] > LABEL_REACH * spacing).sum())
    return owner, int((~found).sum()), far, float(reach[found].max(initial=0.0))


def _assemble(
    d: _Draft,
    hidden: np.ndarray,
    observed: np.ndarray,
    occluders: np.ndarray,
    shadows: np.ndarray,
    occlusion: shapely.Geometry,
    interest: shapely.Geometry,
    config: OccludeConfig,
    **labels,
) -> Sample:
    """The sample's arrays in the ego frame: the agents' history and future, the map, and the given labels."""
    scene, tr, t, pose = d.scene, d.scene.tracks, d.t, d.pose
    agents, boxes, valid = d.agents, d.boxes, d.valid
    steps = slice(t - TIMING.history_steps + 1, t + 1)
    future = slice(t + 1, t + 1 + TIMING.future_steps)
    velocity = rotate(np.stack([tr.velocity_x[agents, steps], tr.velocity_y[agents, steps]], -1), pose[2])
    history = np.concatenate([boxes[..., :3], velocity], axis=-1)
    history = np.where(valid[..., None], history, 0.0).astype(np.float32)
    last_valid = TIMING.history_steps - 1 - np.argmax(valid[:, ::-1], axis=1)
    size = np.stack([tr.length[agents, steps], tr.width[agents, steps]], -1)[np.arange(len(agents)), last_valid]
    fut = to_ego(np.stack([tr.x[agents, future], tr.y[agents, future]], axis=-1), pose)
    future_valid = tr.valid[agents, future]
    map_points, map_kind, map_subtype, map_id = map_in_range(scene, pose, config.range_m, config.map_spacing_m)
    return Sample(
        scenario_id=scene.scenario_id,
        ego_id=int(tr.id[d.ego]),
        t=t,
        prob=config.prob,
        ego_pose=pose,
        agent_ids=tr.id[agents].astype(np.int64),
        agent_type=tr.type[agents].astype(np.int8),
        size=size.astype(np.float32),
        history=history,
        valid=valid,
        hidden=hidden,
        observed=observed,
        future=np.where(future_valid[..., None], fut, 0.0).astype(np.float32),
        future_valid=future_valid,
        map_points=map_points,
        map_kind=map_kind.astype(np.int8),
        map_subtype=map_subtype.astype(np.int8),
        map_feature_id=map_id.astype(np.int64),
        occluders=occluders,
        shadows=shadows,
        occlusion=occlusion,
        interest=interest,
        interest_occluder=int(d.interest_occluder),
        **labels,
    )


def _pick_single(drafts: list[_Draft]) -> None:
    """The paper's one occluder of each draft, made active: within 30 m of the ego, half the time one
    that hides someone; ``interest_occluder`` stays -1 where no agent is near enough.

    Whether each candidate's shadow holds another agent's centre at t is tested for every
    draft at once; then each draft draws from its own generator, in its order.
    """
    radius = GEOMETRY.single_occluder_radius_m
    candidates, others = [], []
    for d in drafts:
        boxes_t, valid_t = d.boxes[:, _AT_T], d.valid[:, _AT_T]
        near = valid_t & ((boxes_t[:, :2] ** 2).sum(-1) <= radius**2)
        near[0] = False
        candidates.append(np.flatnonzero(near))
        others.append(np.flatnonzero(valid_t)[1:])
    # (draft, candidate, other), padded to the most of each: does the candidate's shadow hold the other's centre?
    most = max((len(c) for c in candidates), default=0), max((len(o) for o in others), default=0)
    casters, points = np.zeros((len(drafts), most[0], 1, 5)), np.zeros((len(drafts), 1, most[1], 2))
    tested = np.zeros((len(drafts), *most), bool)
    for i, (d, candidate, other) in enumerate(zip(drafts, candidates, others)):
        casters[i, : len(candidate), 0] = d.boxes[candidate, _AT_T]
        points[i, 0, : len(other)] = d.boxes[other, _AT_T, :2]
        tested[i, : len(candidate), : len(other)] = candidate[:, None] != other[None, :]
    hides = (in_shadow(np.zeros(2), points, casters) & tested).any(axis=2)
    for d, candidate, hide in zip(drafts, candidates, hides):
        want_hidden = d.rng.random() < 0.5
        if not len(candidate):
            continue
        pool = candidate[hide[: len(candidate)] == want_hidden]
        if not len(pool):
            pool = candidate
        d.interest_occluder = int(pool[d.rng.integers(len(pool))])
        d.active[d.interest_occluder] = True


def _anchors(region: shapely.Geometry, config: OccludeConfig, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The occlusion anchors of a region, and their spacing (m): the grid's step, the poisson
    sample's minimum distance, or for uniform draws the side of the area each anchor has."""
    if region.is_empty or config.interest == Interest.none:
        return np.zeros((0, 2)), config.spacing_m
    if config.anchors == Sampler.grid:
        return grid_anchors(region, config.spacing_m, config.cap)
    if config.anchors == Sampler.uniform:
        points = uniform_anchors(region, min(config.count, config.cap), rng)
        return points, math.sqrt(region.area / len(points)) if len(points) else config.spacing_m
    return poisson_anchors(region, config.spacing_m, config.cap, rng=rng)
