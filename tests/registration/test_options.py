"""The registration options (``registration/options.py``): defaults, the nesting per method family, the checks
that name the bad parameter, and the plain form that ``config.json`` and ``report.json`` write."""

from __future__ import annotations

import dataclasses
import json

import pytest

from RobotSlicer.Logic.app.config import merged
from RobotSlicer.Logic.errors import InputError
from RobotSlicer.Logic.registration import DrobotOptions, RegistrationOptions
from RobotSlicer.Logic.registration.density import DensityOptions
from RobotSlicer.Logic.registration.options import BACKENDS, DensityMethodOptions, LddmmOptions, to_plain
from RobotSlicer.Logic.transforms.lddmm import LddmmFitOptions


def test_defaults_nest_one_options_object_per_method_family():
    opts = RegistrationOptions()
    assert isinstance(opts.lddmm, LddmmOptions) and isinstance(opts.lddmm, LddmmFitOptions)
    assert isinstance(opts.density, DensityMethodOptions) and isinstance(opts.density, DensityOptions)
    assert isinstance(opts.drobot, DrobotOptions)
    assert "auto" in BACKENDS and "sparse" in BACKENDS


def test_a_bare_fit_options_object_takes_the_methods_defaults_for_the_rest():
    fit = LddmmFitOptions(regularization=0.25)
    opts = RegistrationOptions(lddmm=fit)
    assert type(opts.lddmm) is LddmmOptions
    assert opts.lddmm.regularization == 0.25
    assert opts.lddmm.control == LddmmOptions().control and opts.lddmm.reaches == LddmmOptions().reaches
    density = RegistrationOptions(density=DensityOptions()).density
    assert type(density) is DensityMethodOptions
    assert density.spline_reaches == DensityMethodOptions().spline_reaches


@pytest.mark.parametrize("build, parameter", [
    (lambda: RegistrationOptions(blur=0.0), "blur"),
    (lambda: RegistrationOptions(reach=-1.0), "reach"),
    (lambda: RegistrationOptions(spline_reaches=()), "spline_reaches"),
    (lambda: RegistrationOptions(spline_reaches=(10.0, 0.0)), "spline_reaches"),
    (lambda: RegistrationOptions(max_points=0), "max_points"),
    (lambda: RegistrationOptions(iterations=True), "iterations"),
    (lambda: RegistrationOptions(post_prior=-0.1), "post_prior"),
    (lambda: RegistrationOptions(backend="gpu"), "backend"),
    (lambda: RegistrationOptions(lddmm="fast"), "lddmm"),
    (lambda: RegistrationOptions(drobot=LddmmOptions()), "drobot"),
    (lambda: LddmmOptions(control=0), "control"),
    (lambda: LddmmOptions(blur_schedule=()), "blur_schedule"),
    (lambda: LddmmOptions(fit_points=2.5), "fit_points"),
    (lambda: DensityMethodOptions(smoothing_passes=-1), "smoothing_passes"),
    (lambda: DensityMethodOptions(spline_reaches=[10.0]), "spline_reaches"),
    (lambda: DrobotOptions(smoothing_passes=False), "smoothing_passes"),
    (lambda: DrobotOptions(refine="spline"), "refine"),
    (lambda: DrobotOptions(refine="none"), "refine"),
    (lambda: DrobotOptions(refine=1), "refine"),
])
def test_bad_values_are_refused_naming_the_parameter(build, parameter):
    with pytest.raises(InputError) as info:
        build()
    assert str(info.value).startswith(f"{parameter}:")


def test_the_plain_form_is_json_and_rebuilds_the_same_options():
    opts = RegistrationOptions(blur=1.5, reach=None, spline_reaches=(20.0, None), max_points=30000,
                               lddmm=LddmmOptions(control=500, reaches=(10.0,)),
                               density=DensityMethodOptions(spline_reaches=(5.0,)),
                               drobot=DrobotOptions(smoothing_passes=1, refine=None))
    plain = json.loads(json.dumps(to_plain(opts)))
    assert plain["lddmm"]["control"] == 500 and plain["density"]["spline_reaches"] == [5.0]
    assert plain["spline_reaches"] == [20.0, None] and plain["drobot"]["refine"] is None
    assert {f.name for f in dataclasses.fields(RegistrationOptions)} == set(plain)
    rebuilt = merged(RegistrationOptions(), plain, "registration")
    assert rebuilt == opts
    described = opts.describe()
    assert described["device"] in ("cpu", "cuda", "cuda:0")
    assert {k: v for k, v in described.items() if k != "device"} == {k: v for k, v in plain.items()
                                                                       if k != "device"}


@pytest.mark.parametrize("old, new", sorted(RegistrationOptions.RENAMED.items()))
def test_former_flat_names_are_refused_with_their_new_name(old, new):
    with pytest.raises(InputError, match=f"registration.{old}: renamed; use registration.{new}"):
        merged(RegistrationOptions(), {old: 1}, "registration")


def test_drobot_refine_through_the_config_layers():
    """``registration.drobot.refine``: ``"density"`` by default, ``null`` in a config file turns it off, and a bad
    value is refused naming ``registration.drobot.refine``."""
    assert RegistrationOptions().drobot.refine == "density"
    off = merged(RegistrationOptions(), {"drobot": {"refine": None}}, "registration")
    assert off.drobot.refine is None and off.drobot.smoothing_passes == DrobotOptions().smoothing_passes
    back = merged(off, {"drobot": {"refine": "density"}}, "registration")
    assert back == RegistrationOptions()
    with pytest.raises(InputError) as info:
        merged(RegistrationOptions(), {"drobot": {"refine": "lddmm"}}, "registration")
    assert info.value.parameter == "registration.drobot.refine" and "'lddmm'" in str(info.value)
    assert RegistrationOptions().drobot.refine_start == "best"
    network = merged(RegistrationOptions(), {"drobot": {"refine_start": "network"}}, "registration")
    assert network.drobot.refine_start == "network" and network.drobot.refine == "density"
    with pytest.raises(InputError) as info:
        merged(RegistrationOptions(), {"drobot": {"refine_start": "affine"}}, "registration")
    assert info.value.parameter == "registration.drobot.refine_start" and "'affine'" in str(info.value)
    assert RegistrationOptions().drobot.refine_choose_after == 2
    whole = merged(RegistrationOptions(), {"drobot": {"refine_choose_after": None}}, "registration")
    assert whole.drobot.refine_choose_after is None
    assert merged(whole, {"drobot": {"refine_choose_after": 2}}, "registration") == RegistrationOptions()
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError) as info:
            merged(RegistrationOptions(), {"drobot": {"refine_choose_after": bad}}, "registration")
        assert info.value.parameter == "registration.drobot.refine_choose_after", bad
