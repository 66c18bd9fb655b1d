"""Shared fixtures: the reference data beside the checkout (``../shared``, or ``$ROBOTSLICER_SHARED``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    path = Path(os.environ.get("ROBOTSLICER_SHARED", REPO.parent / "shared"))
    if not (path / "data").is_dir():
        raise RuntimeError(f"shared reference data not found at {path} (set ROBOTSLICER_SHARED)")
    return path


@pytest.fixture(scope="session")
def shared() -> Path:
    return shared_dir()


@pytest.fixture(scope="session")
def vessel_pair(shared):
    """The shared synthetic lung vessel pair in mm (source, target), point i corresponding to point i."""
    from RobotSlicer.Logic.demo import load_synthetic_pair

    return load_synthetic_pair(shared / "data" / "synthetic_vessel_pair")


@pytest.fixture(scope="session")
def vessel_subset(vessel_pair):
    """A seeded 1,500-point subset of the shared pair (same indices in both clouds)."""
    source, target = vessel_pair
    idx = np.sort(np.random.default_rng(1).choice(len(source), size=1500, replace=False))
    return source.subset(idx), target.subset(idx)
