"""The constants every stage shares: time windows, ranges, spacings and limits.

They live here once. The CLI reads its defaults from here, the manifest records
them, and the docs quote them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Timing:
    """WOMD's clock and the windows a sample is cut from."""

    num_steps: int = 91
    """Steps in a WOMD scenario (9.1 s at 10 Hz)."""
    step_seconds: float = 0.1
    current_index: int = 10
    """WOMD's ``current_time_index``: the default sample time t."""
    history_steps: int = 11
    """Steps of observed history, t-10..t inclusive (1 s)."""
    future_steps: int = 40
    """Steps of future, t+1..t+40 (4 s)."""

    @property
    def first_t(self) -> int:
        """Earliest t with a full history window."""
        return self.history_steps - 1

    @property
    def last_t(self) -> int:
        """Latest t with a full future window."""
        return self.num_steps - 1 - self.future_steps


@dataclass(frozen=True)
class Geometry:
    """Ranges and spacings of the line-of-sight engine and the map thinning."""

    range_m: float = 60.0
    """Radius around the ego of what a sample keeps, and how far shadows reach."""
    map_spacing_m: float = 1.5
    """Polyline points kept at least this far from the last kept point."""
    arc_step_rad: float = 0.0174533
    """Angular step (1 degree) of the range arc that closes each shadow polygon."""
    single_occluder_radius_m: float = 30.0
    """``--interest single`` picks its occluder within this distance of the ego."""


@dataclass(frozen=True)
class Anchors:
    """Defaults of the anchor samplers."""

    grid_spacing_m: float = 1.5
    max_anchors: int = 500
    corridor_width_m: float = 4.0


@dataclass(frozen=True)
class Storage:
    """How datasets are laid out on disk."""

    scenes_per_shard: int = 500
    """WOMD's own shards hold about 500 scenarios."""
    rows_per_group: int = 16
    """Rows per Parquet row group: small enough that readers stream a shard."""
    compression: str = "zstd"
    compression_level: int = 1
    """zstd level 1: a few percent larger than 3, and a quarter less time writing."""
    position_scale: float = 1000.0
    """World positions are stored as integer millimetres (kept to within 0.5 mm; exactly with their residuals)."""


@dataclass(frozen=True)
class Runs:
    """What the commands make and use when not told otherwise."""

    predict_batch_size: int = 16
    """Samples per forward pass of ``eval`` and of prediction."""
    val_share: float = 0.2
    """The share of scenarios ``table`` holds out to score on."""
    dpi: int = 150
    """Resolution of a PNG preview."""
    ablated_per_sample: int = 4
    """Observed agents per sample that eval's history ablation asks about again without their history."""
    stop_every: int = 250
    """Steps between a table row's validations on its early-stopping set, unless told otherwise."""


TIMING = Timing()
GEOMETRY = Geometry()
ANCHORS = Anchors()
STORAGE = Storage()
RUNS = Runs()
