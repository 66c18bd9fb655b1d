"""The parameter node's scalar fields and the ``robotslicer`` options they become.

The module keeps its settings in a parameter node (``parameterNodeWrapper``) so that a saved scene remembers them;
the ``.ui`` file binds each widget to a field through its ``SlicerParameterName`` property. Every scalar field that
reaches the registration is one :class:`Parameter` here, with the ``robotslicer register`` / ``extract`` option it
is passed as, so the GUI, the headless script and the command line share one set of arguments
(:func:`RobotSlicer.Logic.app.cli.build_parser`). Units are those of the command line: mm for ``blur``, ``reach`` and
spacings.

This module needs only the standard library: the Slicer module declares its parameter node from these tables before
the library's dependencies are installed.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Parameter:
    """One parameter-node field and its command-line option.

    ``unset``: the field value meaning "leave the option out" (the command's own default or the preset's:
    automatic blur, balanced OT, all points), because a parameter node stores plain values and has no "None".
    ``choices`` (a combo box) or ``minimum`` / ``maximum`` (a spin box) are the values the GUI offers; the parameter
    node wrapper sets them on the bound widget. ``key``: for ``--param``, the configuration name it sets
    (``--param key=JSON value``); a ``str`` field then holds comma-separated numbers, passed as a JSON list, or,
    with ``choices``, one of them, passed as a JSON string (``"null"`` as JSON null).
    """

    name: str
    type: type
    default: int | float | str
    option: str
    unset: int | float | str | None = None
    choices: tuple[str, ...] = ()
    minimum: int | float | None = None
    maximum: int | float | None = None
    key: str = ""
    help: str = ""


#: ``robotslicer register --method`` / ``--preset`` / ``--backend`` choices (the library's tables need torch to
#: import; a test checks that these agree with the command's).
METHOD_CHOICES = ("auto", "nn", "robot-raw", "robot-rigid", "robot-affine", "srobot-spline", "srobot-lddmm",
                  "density", "drobot-raw", "drobot-spline", "drobot-lddmm")
PRESET_CHOICES = ("lung", "lung-fast")
BACKEND_CHOICES = ("auto", "tensorized", "online", "multiscale", "sparse")
DEVICE_CHOICES = ("auto", "cpu", "cuda")
#: ``registration.drobot.refine``: step 3 of the drobot-* methods (the density refinement, or ``null``: the paper's
#: RobOT + anisotropic spline post-processing; a test checks these against the library's).
REFINE_CHOICES = ("density", "null")


#: Settings of ``robotslicer register`` (``--method``, RobOT scales in mm, backend, subsampling, field spacing ...).
REGISTER_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("method", str, "auto", "--method", choices=METHOD_CHOICES,
              help="registration method; auto: the most accurate available (density)"),
    Parameter("preset", str, "lung", "--preset", choices=PRESET_CHOICES,
              help="parameter preset: the paper's lung settings, or the same on fewer points"),
    Parameter("blur", float, 0.0, "--blur", unset=0.0, minimum=0.0, maximum=50.0,
              help="RobOT blur sigma, mm; 0: the mean sampling distance of the moving points"),
    Parameter("reach", float, 0.0, "--reach", unset=0.0, minimum=0.0, maximum=1000.0,
              help="RobOT reach tau of the pre-alignment, mm; 0: balanced (infinite reach); the refinements "
                   "follow their own schedule (registration.refine_reach, registration.spline_reaches)"),
    Parameter("backend", str, "auto", "--backend", choices=BACKEND_CHOICES, help="OT backend"),
    Parameter("maxPoints", int, 0, "--max-points", unset=0, minimum=0, maximum=10_000_000,
              help="match on at most this many points per cloud; 0: the preset's"),
    Parameter("seed", int, 0, "--seed", minimum=0, maximum=2**31 - 1, help="seed of the point subsampling"),
    Parameter("fieldSpacing", float, 4.0, "--field-spacing", minimum=0.5, maximum=50.0,
              help="spacing of the written displacement field, mm"),
    Parameter("smoothingPasses", int, 0, "--smoothing-passes", minimum=0, maximum=5,
              help="vessel-preserving post-processing passes (paper: 2)"),
    Parameter("kernelScales", str, "", "--param", unset="", key="registration.kernel.sigmas",
              help="scales of the multi-Gaussian spline / LDDMM kernel, mm, comma-separated; empty: the preset's"),
    Parameter("controlPoints", int, 0, "--param", unset=0, minimum=0, maximum=100_000,
              key="registration.lddmm.control", help="LDDMM control points; 0: the preset's"),
    Parameter("drobotRefine", str, "density", "--param", unset="density", choices=REFINE_CHOICES,
              key="registration.drobot.refine",
              help="step 3 of drobot-raw / -spline / -lddmm: the density refinement of the network's map, or null: "
                   "the paper's RobOT + anisotropic spline post-processing, twice "
                   "(registration.drobot.smoothing_passes)"),
    Parameter("device", str, "auto", "--device", unset="auto", choices=DEVICE_CHOICES,
              help="where to compute: auto (CUDA when present), cpu or cuda"),
)

#: Settings of ``robotslicer extract`` (vessel particles of a CT).
EXTRACT_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("particleSpacing", float, 1.0, "--spacing", minimum=0.25, maximum=10.0, help="particle spacing, mm"),
)


def _option_values(parameters: Sequence[Parameter], values: Mapping[str, object]) -> list[str]:
    """``[option, value, ...]`` for every parameter whose value (from ``values``, else its default) is not unset."""
    out: list[str] = []
    for p in parameters:
        value = p.type(values.get(p.name, p.default))
        if p.unset is not None and value == p.unset:
            continue
        text = repr(value) if p.type is float else str(value)
        if p.key:
            if p.type is str and p.choices:
                text = "null" if value == "null" else json.dumps(value)
            elif p.type is str:
                text = _number_list(p.name, value)
            text = f"{p.key}={text}"
        out += [p.option, text]
    return out


def _number_list(name: str, text: str) -> str:
    """``"3, 6, 9"`` as the JSON list ``[3.0, 6.0, 9.0]`` (ValueError naming the field when it is not numbers)."""
    try:
        numbers = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    return "[" + ", ".join(map(repr, numbers)) + "]"


def register_arguments(values: Mapping[str, object], *, moving: str, fixed: str, out: str,
                       moving_landmarks: str | None = None, fixed_landmarks: str | None = None,
                       fixed_image: str | None = None) -> list[str]:
    """The ``robotslicer register`` argument list for the parameter-node ``values`` and the input files.

    ``moving`` / ``fixed``: vessel clouds (mm, LPS files); ``fixed_image``: the inhale CT, so the displacement field
    covers its extent; ``out``: the output folder.
    """
    args = ["register", "--moving", moving, "--fixed", fixed, "--out", out]
    for option, path in (("--moving-landmarks", moving_landmarks), ("--fixed-landmarks", fixed_landmarks),
                         ("--fixed-image", fixed_image)):
        if path:
            args += [option, path]
    return args + _option_values(REGISTER_PARAMETERS, values)


def extract_arguments(values: Mapping[str, object], *, ct: str, out: str, mask: str | None = None) -> list[str]:
    """The ``robotslicer extract`` argument list: particles of the CT file ``ct`` (HU) written to ``out``."""
    args = ["extract", ct, "--out", out]
    if mask:
        args += ["--mask", mask]
    return args + _option_values(EXTRACT_PARAMETERS, values)


def headless_arguments(argv: Sequence[str]) -> tuple[str | None, list[str]]:
    """Split the headless script's arguments into ``--mrb SCENE.mrb`` and the ``robotslicer register`` options.

    Slicer passes what follows ``--python-script register.py``, with or without a ``--`` separator. The rest is
    left to :func:`RobotSlicer.Logic.app.cli.build_parser`, so the script takes exactly the command's options.
    """
    argv = list(argv)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--mrb", default=None)
    known, rest = parser.parse_known_args(argv)
    if known.mrb is not None and not known.mrb.lower().endswith(".mrb"):
        raise ValueError(f"--mrb: expected a scene file name ending in .mrb, got {known.mrb!r}")
    return known.mrb, rest
