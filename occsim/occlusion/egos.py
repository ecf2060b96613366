"""Whose view a sample takes and when, and the generator of each sample's draws.

Every draw of a sample comes from a generator seeded by (seed, scenario_id, ego, t), so rows
do not depend on workers, shards or order.
"""

from __future__ import annotations

import numpy as np

from occsim.occlusion.config import TIME_DRAW, Ego, OccludeConfig, scenario_key
from occsim.scene import Scene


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
