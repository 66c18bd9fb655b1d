"""Job configuration: presets (the paper's lung hyperparameters in mm), config files, overrides, the saved record.

A :class:`JobConfig` holds every parameter of a ``robotslicer register`` job: the method, the registration
(:class:`~RobotSlicer.Logic.registration.pipeline.RegistrationOptions`), the particle extraction
(:class:`~RobotSlicer.Logic.particles.ParticleParameters`) and the outputs (:class:`OutputOptions`). It is built in
layers, each overriding the previous one:

1. a preset (:data:`PRESETS`; ``lung`` by default);
2. a JSON or YAML config file (``--config``), with the nested layout of ``config.json``;
3. command-line flags (``--blur``, ``--param registration.lddmm.iterations=50``, ...).

The effective configuration is saved beside the results as ``config.json``; giving that file back with ``--config``
reproduces the job.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..particles import ParticleParameters
from ..registration.options import CORRECTIONS, DensityMethodOptions, RegistrationOptions, to_plain
from ..registration.pipeline import METHODS

#: The method ``auto`` resolves to: the most accurate method available (see the README's accuracy table).
AUTO_METHOD = "density"
JOB_METHODS = ("auto", *METHODS)


@dataclass(frozen=True)
class OutputOptions:
    """What the job writes besides the registration itself (lengths in mm).

    ``field_spacing``: spacing of the displacement field ``transform.h5`` (over the fixed CT's extent, or the clouds'
    bounding box). ``quality_spacing``: spacing of the moving-space grid of the ``quality`` report and of
    ``jacobian.nrrd``. ``snap_to_voxel``: also report the TRE with the warped landmarks rounded to the fixed grid's
    voxel centres (DIR-Lab). ``figure``: write ``report.png``.
    """

    field_spacing: float = 4.0
    quality_spacing: float = 8.0
    snap_to_voxel: bool = False
    figure: bool = True

    def __post_init__(self) -> None:
        for name in ("field_spacing", "quality_spacing"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < value < float("inf"):
                raise InputError(f"{name}: must be a positive number of mm, got {value!r}")


@dataclass(frozen=True)
class JobConfig:
    """Every parameter of a registration job; ``preset`` records the preset it started from."""

    preset: str = "lung"
    method: str = "auto"
    registration: RegistrationOptions = field(default_factory=RegistrationOptions)
    particles: ParticleParameters = field(default_factory=ParticleParameters)
    outputs: OutputOptions = field(default_factory=OutputOptions)

    def __post_init__(self) -> None:
        if self.method not in JOB_METHODS:
            raise InputError(f"method: expected one of {JOB_METHODS}, got {self.method!r}")

    @property
    def resolved_method(self) -> str:
        """The method that runs (``auto`` resolved)."""
        return AUTO_METHOD if self.method == "auto" else self.method


#: Presets as job configurations. ``lung`` (the defaults): the paper's lung experiments in mm (Suppl. "Experiments
#: on lung vascular trees" and the D-RobOT hyperparameters): affine pre-alignment with blur = the sampling distance
#: (about the particle spacing) and balanced OT, vessel radii as point masses; spline and LDDMM with the
#: multi-Gaussian lung kernel (3, 6, 9 mm; weights 0.2, 0.3, 0.5); particles every 1 mm along the centerlines. The
#: paper's post-processing of the S-RobOT methods (reach 10 mm, vessel-preserving kernel of scale
#: s_local = 8 mm, applied twice) is ``smoothing_passes = 2``, off in the presets for time (its effect and cost:
#: bench/lddmm.py); ``density`` and ``drobot-*`` end with the density fit (``density.smoothing_passes`` and
#: ``density.spline_reaches`` add RobOT corrections after it; ``drobot.smoothing_passes`` is the post-processing of
#: ``drobot.refine = null``). ``lung-fast``: the same on at most 20k points per cloud and coarser particles (1.5 mm),
#: and a density fit of only the three coarsest levels of ``lung``'s (blur 8, 5, 3 mm) on a density voxel of at least
#: 2.5 mm, followed by the corrections of :data:`~RobotSlicer.Logic.registration.options.CORRECTIONS`, for a CPU in
#: a hurry. :func:`build_config` starts from a copy.
PRESETS: dict[str, JobConfig] = {
    "lung": JobConfig(preset="lung"),
    "lung-fast": JobConfig(
        preset="lung-fast",
        registration=RegistrationOptions(max_points=20000, density=DensityMethodOptions(
            levels=DensityMethodOptions().levels[:3], min_voxel=2.5, **CORRECTIONS)),
        particles=ParticleParameters(spacing_mm=1.5)),
}


to_dict = to_plain


def _coerce(current: Any, value: Any, where: str) -> Any:
    """``value`` in the type of the default ``current`` (a field that defaults to None takes any value; the
    dataclass checks it)."""
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        ok = isinstance(value, bool)
    elif isinstance(current, numbers.Integral):
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif isinstance(current, numbers.Real):
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(current, tuple):
        ok = isinstance(value, list | tuple)
        value = tuple(value) if ok else value
    else:
        ok = isinstance(value, type(current))
    if not ok:
        raise InputError(f"{where}: expected a value like {to_dict(current)!r}, got {value!r}")
    return value


def merged(obj: Any, changes: dict[str, Any], where: str = "config") -> Any:
    """``obj`` (a dataclass) with the nested ``changes`` applied; unknown names are refused, naming them (a former
    name, in the dataclass's ``RENAMED`` table, with its new one)."""
    if not isinstance(changes, dict):
        raise InputError(f"{where}: expected a mapping of parameters, got {changes!r}")
    names = {f.name for f in dataclasses.fields(obj)}
    renamed = getattr(type(obj), "RENAMED", {})
    updates = {}
    for key, value in changes.items():
        path = f"{where}.{key}"
        if key in renamed and key not in names:
            new = f"{where}.{renamed[key]}".removeprefix("config.")
            raise InputError(f"{path}: renamed; use {new}")
        if key not in names:
            raise InputError(f"{path}: unknown parameter; known: {', '.join(sorted(names))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            updates[key] = merged(current, value, path)
        else:
            updates[key] = _coerce(current, value, path)
    try:
        return dataclasses.replace(obj, **updates)
    except (TypeError, ValueError) as exc:  # a check of the options' own (their parameter, under ``where``)
        inner = exc.parameter if isinstance(exc, InputError) else None
        raise InputError(f"{where}: {exc}", f"{where}.{inner}" if inner else where) from None


def read_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """The nested parameters of a ``.json``, ``.yaml`` or ``.yml`` config file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--config: no such file: {p}")
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        elif p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise InputError(f"--config: expected a .json, .yaml or .yml file, got {p.name}")
    except (json.JSONDecodeError, ImportError) as exc:
        raise InputError(f"--config: cannot read {p}: {exc}") from None
    except Exception as exc:  # yaml.YAMLError and its subclasses
        if type(exc).__module__.startswith("yaml"):
            raise InputError(f"--config: cannot read {p}: {str(exc).splitlines()[0]}") from None
        raise
    if not isinstance(data, dict):
        raise InputError(f"--config: {p} must hold a mapping of parameters, got {type(data).__name__}")
    return data


def parse_assignment(text: str) -> dict[str, Any]:
    """``"registration.lddmm.iterations=50"`` -> ``{"registration": {"lddmm": {"iterations": 50}}}`` (the value
    read as JSON, else kept as a string)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise InputError(f"--param: expected NAME=VALUE (e.g. registration.blur=1.5), got {text!r}")
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    nested: dict[str, Any] = {}
    node = nested
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return nested


def build_config(preset: str = "lung", layers: list[dict[str, Any]] | tuple = ()) -> JobConfig:
    """The configuration of ``preset`` with each layer of nested overrides applied in turn."""
    if preset not in PRESETS:
        raise InputError(f"--preset: expected one of {tuple(PRESETS)}, got {preset!r}")
    config = copy.deepcopy(PRESETS[preset])
    for layer in layers:
        layer = dict(layer)
        layer.pop("resolved_method", None)  # a record of what ``auto`` ran, in saved config.json files
        if layer.pop("preset", preset) != preset:
            raise InputError("--config: its preset differs from --preset; give one of them")
        config = merged(config, layer)
    return config
