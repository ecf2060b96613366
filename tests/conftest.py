"""Shared fixtures: the real WOMD scene in ../shared/womd/, when it is there."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

REAL_SCENE = Path(__file__).resolve().parents[2] / "shared" / "womd" / "motion_data_one_scenario.tfrecord"


@pytest.fixture(scope="session")
def real_tfrecord() -> Path:
    """The one real WOMD scenario; tests that need it skip, saying why, when it is absent."""
    if not REAL_SCENE.exists():
        pytest.skip(f"the real WOMD scene is not at {REAL_SCENE} (it lives in ../shared/womd/ beside the checkout)")
    return REAL_SCENE


@pytest.fixture(scope="session")
def real_record(real_tfrecord) -> bytes:
    from occsim.womd.tfrecord import read_records

    return next(read_records(real_tfrecord))[1]
