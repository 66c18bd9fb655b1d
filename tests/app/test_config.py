"""The job presets: what ``lung-fast`` changes from ``lung``, and that a saved configuration gives it back."""

from __future__ import annotations

import json

import pytest

from RobotSlicer.Logic.app.config import build_config, to_dict
from RobotSlicer.Logic.errors import InputError
from RobotSlicer.Logic.registration.density import DensityLevel


def test_lung_fast_fits_the_density_on_the_coarse_levels_of_lung_then_corrects_it():
    lung, fast = build_config("lung").registration, build_config("lung-fast").registration
    assert len(lung.density.levels) == 5 and lung.density.min_voxel == 2.0
    assert fast.density.levels == lung.density.levels[:3]
    assert [lvl.sigma for lvl in fast.density.levels] == [8.0, 5.0, 3.0]
    assert fast.density.min_voxel == 2.5 and fast.max_points == 20000
    # after its coarse fit lung-fast keeps the RobOT corrections, which lung leaves off; the rest is lung's
    assert (fast.density.smoothing_passes, fast.density.spline_reaches) == (1, (10.0, 5.0))
    assert (lung.density.smoothing_passes, lung.density.spline_reaches) == (0, ())
    assert fast.density.lr == lung.density.lr and fast.density.squarings == lung.density.squarings


def test_a_saved_lung_fast_configuration_gives_the_preset_back():
    saved = json.loads(json.dumps(to_dict(build_config("lung-fast"))))
    assert saved["registration"]["density"]["min_voxel"] == 2.5
    assert [lvl["sigma"] for lvl in saved["registration"]["density"]["levels"]] == [8.0, 5.0, 3.0]
    again = build_config("lung-fast", [saved])
    assert again.registration.density == build_config("lung-fast").registration.density
    assert all(isinstance(lvl, DensityLevel) for lvl in again.registration.density.levels)
    # a lung configuration given over lung-fast is refused rather than mixed
    lung = to_dict(build_config("lung"))
    with pytest.raises(InputError, match="preset"):
        build_config("lung-fast", [lung])
