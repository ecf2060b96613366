"""Observability settings, and the making of one sample from a scene.

DESIGN.md ("Definitions") gives the rules: each occluder's shadow is active for
the whole sample with probability p; the occlusion of interest is the union of
the active shadows (``union``), or one occluder near the ego whose shadow is
active whatever p says (``single``, the paper's protocol), or nothing
(``none``); anchors fill it, and hidden agents inside it label them. Every draw
comes from a generator seeded by (seed, scenario_id, ego, t).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np
import shapely

from occsim.anchors import corridor, grid_anchors, label_footprint, label_nearest, poisson_anchors, uniform_anchors
from occsim.config import ANCHORS, GEOMETRY, TIMING
from occsim.errors import OccsimError
from occsim.geometry import hidden_masks, in_shadow, parse_visibility, shadow_polygons, shadow_union
from occsim.geometry.frames import rotate, to_ego
from occsim.geometry.polylines import polylines_in_range
from occsim.sample import Sample
from occsim.scene import Ragged, Scene

_NOTHING = shapely.Polygon()
"""The empty region: no shadow, no occlusion."""

INTERESTS = ("union", "single", "none")
EGOS = ("sdc", "predict")
SAMPLERS = ("grid", "uniform", "poisson")
LABELS = ("nearest", "footprint")
QUERIES = ("all", "corridor")


@dataclass(frozen=True)
class OccludeConfig:
    """Everything that decides a samples dataset's rows; the manifest records it whole.

    Attributes:
        prob: probability that each occluder's shadow is active (0 full, 1 limited observability).
        interest: the occlusion of interest: ``union``, ``single`` or ``none``.
        visibility: the rule that decides when an agent is hidden (see :func:`occsim.geometry.parse_visibility`).
        ego: ``sdc`` (the self-driving car) or ``predict`` (every track in tracks_to_predict).
        times: the sample times t, each in 10..50.
        range_m: radius of what a sample keeps and of the shadows (m).
        seed: the seed of every draw.
        anchors: ``grid``, ``uniform`` or ``poisson``.
        spacing_m: grid step, or minimum distance between poisson anchors (m).
        count: how many uniform anchors.
        cap: at most this many occlusion anchors.
        query: ``all`` or ``corridor``: only the occlusion within a corridor along the ego's future path.
        corridor_width_m: that corridor's width (m).
        label: ``nearest`` (the hidden agent's nearest anchor) or ``footprint`` (every anchor in its box).
    """

    prob: float = 0.0
    interest: str = "union"
    visibility: str = "center"
    ego: str = "sdc"
    times: tuple[int, ...] = (TIMING.current_index,)
    range_m: float = GEOMETRY.range_m
    seed: int = 0
    anchors: str = "grid"
    spacing_m: float = ANCHORS.grid_spacing_m
    count: int = ANCHORS.max_anchors
    cap: int = ANCHORS.max_anchors
    query: str = "all"
    corridor_width_m: float = ANCHORS.corridor_width_m
    label: str = "nearest"
    map_spacing_m: float = field(default=GEOMETRY.map_spacing_m)

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise OccsimError(f"--prob must lie in 0..1 (got {self.prob})")
        for name, allowed in (
            ("interest", INTERESTS),
            ("ego", EGOS),
            ("anchors", SAMPLERS),
            ("label", LABELS),
            ("query", QUERIES),
        ):
            if getattr(self, name) not in allowed:
                raise OccsimError(f"--{name} must be one of {', '.join(allowed)} (got {getattr(self, name)!r})")
        try:
            parse_visibility(self.visibility)
        except ValueError as exc:
            raise OccsimError(f"--visibility: {exc}") from None
        if not self.times:
            raise OccsimError("--times needs at least one time step")
        for t in self.times:
            if not TIMING.first_t <= t <= TIMING.last_t:
                raise OccsimError(
                    f"--times {t} is outside {TIMING.first_t}..{TIMING.last_t}, the steps with a full "
                    f"{TIMING.history_steps}-step history and {TIMING.future_steps}-step future"
                )
        if not self.range_m > 0:
            raise OccsimError(f"--range must be positive (got {self.range_m})")
        if not self.spacing_m > 0 or not self.corridor_width_m > 0:
            raise OccsimError("--spacing and --corridor-width must be positive")
        if self.cap < 0 or self.count < 0:
            raise OccsimError("--cap and --count must be zero or more")

    def as_dict(self) -> dict:
        out = asdict(self)
        out["times"] = list(self.times)
        return out


def sample_rng(seed: int, scenario_id: str, ego_id: int, t: int) -> np.random.Generator:
    """The generator of every draw of one sample: independent of workers, shards and order."""
    key = int.from_bytes(hashlib.blake2b(scenario_id.encode(), digest_size=8).digest(), "little")
    return np.random.default_rng([seed, key, ego_id & 0xFFFFFFFFFFFF, t])


def egos_of(scene: Scene, config: OccludeConfig) -> list[int]:
    """Track indices of the sample egos of a scene."""
    if config.ego == "sdc":
        return [scene.sdc_index] if 0 <= scene.sdc_index < len(scene.tracks) else []
    return [int(i) for i in scene.predict_index if 0 <= i < len(scene.tracks)]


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

    interest_occluder = -1
    if config.interest == "single":
        interest_occluder = _pick_single(boxes[:, _AT_T], valid[:, _AT_T], rng)
        if interest_occluder >= 0:
            active[interest_occluder] = True
    return _Draft(scene, ego, t, pose, agents, boxes, valid, active, interest_occluder, rng)


def _finish(d: _Draft, hidden: np.ndarray, polygons: np.ndarray, config: OccludeConfig) -> Sample:
    """The sample of a draft, given its hidden mask and the shadow polygons of :attr:`_Draft.casters`."""
    scene, tr, t, pose, rng = d.scene, d.scene.tracks, d.t, d.pose, d.rng
    agents, boxes, valid = d.agents, d.boxes, d.valid
    n, at_t = len(agents), _AT_T
    steps = slice(t - TIMING.history_steps + 1, t + 1)
    future = slice(t + 1, t + 1 + TIMING.future_steps)
    ego_xy = boxes[0, :, :2]
    hidden[0] = False
    observed = valid & ~hidden

    occluders = np.flatnonzero(d.active).astype(np.int32)
    casts = valid[occluders, at_t]
    shadows = np.full(len(occluders), _NOTHING, dtype=object)
    shadows[casts] = polygons
    occlusion = shadow_union(ego_xy[at_t], d.casters, config.range_m)
    if config.interest == "union":
        interest = occlusion
    elif config.interest == "single" and d.interest_occluder >= 0:
        interest = shadows[np.flatnonzero(occluders == d.interest_occluder)[0]]
    else:
        interest = _NOTHING
    if config.query == "corridor" and not interest.is_empty:
        path = to_ego(np.stack([tr.x[d.ego, future], tr.y[d.ego, future]], axis=-1), pose)
        path = path[tr.valid[d.ego, future]]
        interest = shapely.intersection(interest, corridor(np.vstack([[0.0, 0.0], path]), config.corridor_width_m))

    occ_anchors = _anchors(interest, config, rng)
    # hidden agents inside the occlusion of interest label the anchors; others are simply missing
    centre_t = boxes[:, at_t, :2]
    inside = hidden[:, at_t].copy()
    if interest.is_empty:
        inside[:] = False
    elif not (config.interest == "union" and config.query == "all" and config.visibility == "center"):
        # an agent hidden by the centre rule has its centre in the union by definition; otherwise test it
        inside &= shapely.intersects_xy(interest, centre_t[:, 0], centre_t[:, 1])
    candidates = np.flatnonzero(inside)
    if config.label == "nearest":
        _, owner = label_nearest(occ_anchors, centre_t[candidates])
    else:
        _, owner = label_footprint(occ_anchors, boxes[candidates, at_t])
    occ_agent = np.full(len(owner), -1, np.int64)
    occ_agent[owner >= 0] = candidates[owner[owner >= 0]]

    seen = observed.any(axis=1)
    seen[0] = False  # the ego's own plan is known: it is not asked about
    seen_idx = np.flatnonzero(seen)
    last_seen = TIMING.history_steps - 1 - np.argmax(observed[seen_idx, ::-1], axis=1)
    obs_anchors = boxes[seen_idx, last_seen, :2]

    velocity = rotate(np.stack([tr.velocity_x[agents, steps], tr.velocity_y[agents, steps]], -1), pose[2])
    history = np.concatenate([boxes[..., :3], velocity], axis=-1)
    history = np.where(valid[..., None], history, 0.0).astype(np.float32)
    last_valid = TIMING.history_steps - 1 - np.argmax(valid[:, ::-1], axis=1)
    size = np.stack([tr.length[agents, steps], tr.width[agents, steps]], -1)[np.arange(n), last_valid]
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
        anchors=np.concatenate([obs_anchors, occ_anchors]).astype(np.float32),
        anchor_is_occlusion=np.concatenate([np.zeros(len(seen_idx), bool), np.ones(len(occ_anchors), bool)]),
        anchor_agent=np.concatenate([seen_idx, occ_agent]).astype(np.int32),
    )


def _pick_single(boxes_t: np.ndarray, valid_t: np.ndarray, rng: np.random.Generator) -> int:
    """The paper's one occluder: within 30 m of the ego, half the time one that hides someone.

    Returns its agent index, or -1 when no agent is near enough.
    """
    radius = GEOMETRY.single_occluder_radius_m
    near = valid_t & ((boxes_t[:, :2] ** 2).sum(-1) <= radius**2)
    near[0] = False
    candidates = np.flatnonzero(near)
    want_hidden = rng.random() < 0.5
    if not len(candidates):
        return -1
    others = np.flatnonzero(valid_t)[1:]
    # (candidates, others): does the candidate's shadow hold the other agent's centre?
    covers = in_shadow(np.zeros(2), boxes_t[others][None, :, :2], boxes_t[candidates][:, None, :])
    covers &= others[None, :] != candidates[:, None]
    hides = covers.any(axis=1)
    pool = candidates[hides == want_hidden]
    if not len(pool):
        pool = candidates
    return int(pool[rng.integers(len(pool))])


def _anchors(region: shapely.Geometry, config: OccludeConfig, rng: np.random.Generator) -> np.ndarray:
    if region.is_empty or config.interest == "none":
        return np.zeros((0, 2))
    if config.anchors == "grid":
        return grid_anchors(region, config.spacing_m, config.cap, rng=rng)
    if config.anchors == "uniform":
        return uniform_anchors(region, min(config.count, config.cap), rng)
    return poisson_anchors(region, config.spacing_m, config.cap, rng=rng)
