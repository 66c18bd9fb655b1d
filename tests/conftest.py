"""Shared fixtures and the reference data of the tests.

A data folder ``<name>`` is read from ``$ROBOTSLICER_SHARED/data/<name>`` (default ``../shared`` beside the
checkout: CI and the development machines have it), else from ``tests/data/<name>`` (the copies the licences allow,
see ``tests/data/README.md``). A test whose folder exists in neither place is skipped with a message naming it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"


def shared_root() -> Path:
    """The shared folder: ``$ROBOTSLICER_SHARED``, else ``../shared`` beside the checkout (it may not exist)."""
    return Path(os.environ.get("ROBOTSLICER_SHARED") or REPO.parent / "shared")


def find_data(name: str) -> Path | None:
    """The folder of reference data ``name`` (module docstring), or None where it is nowhere."""
    for path in (shared_root() / "data" / name, TEST_DATA / name):
        if path.is_dir():
            return path
    return None


def data_folder(name: str) -> Path:
    """:func:`find_data`, skipping the calling test where the folder is missing."""
    path = find_data(name)
    if path is None:
        pytest.skip(f"test data {name}/ not found (looked in {shared_root() / 'data'} and {TEST_DATA}; "
                    "set ROBOTSLICER_SHARED to the folder that holds data/)")
    return path


@pytest.fixture(scope="session")
def data() -> Callable[[str], Path]:
    """``data("dirlab_copd")``: the folder of that reference data (skips the test where it is missing)."""
    return data_folder


@pytest.fixture(scope="session")
def dirlab_folder() -> Path:
    """The DIR-Lab COPDGene landmark files (``copdN_300_{eBH,iBH}_xyz_r1.txt``, ``original_format/``)."""
    return data_folder("dirlab_copd")


@pytest.fixture(scope="session")
def vessel_pair():
    """The shared synthetic lung vessel pair in mm (source, target), point i corresponding to point i."""
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair

    return read_synthetic_vessel_pair(data_folder("synthetic_vessel_pair"))


@pytest.fixture(scope="session")
def vessel_subset(vessel_pair):
    """A seeded 1,500-point subset of the shared pair (same indices in both clouds)."""
    source, target = vessel_pair
    idx = np.sort(np.random.default_rng(1).choice(len(source), size=1500, replace=False))
    return source.subset(idx), target.subset(idx)
