"""The Examples sections of the public API's docstrings run and give what they show (``doctest``)."""

from __future__ import annotations

import doctest
import importlib

import pytest

from RobotSlicer.Logic import backends

#: Modules whose public functions carry numpydoc Examples.
MODULES = ("registration.pipeline", "registration.density", "transforms.linear", "transforms.spline",
           "transforms.lddmm", "io.clouds", "io.landmarks",
           "io.volumes", "io.transforms", "ot.matching", "particles.extract", "outputs.transfer")


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    backends.keops_available()  # KeOps prints its start-up warnings once, before any example's output
    module = importlib.import_module(f"RobotSlicer.Logic.{name}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.attempted > 0, f"{name}: no examples"
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (see the output)"
