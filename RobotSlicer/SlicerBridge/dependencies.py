"""The library's Python requirements inside 3D Slicer, checked without importing them, and the Slicer it needs.

``Resources/requirements.txt`` lists the runtime dependencies of ``pyproject.toml`` except torch, which the module
installs through the SlicerPyTorch extension (it picks the CUDA or CPU build for the computer) when that extension is
present, and vtk and SimpleITK, which Slicer ships built into itself. They are installed on first use, never when
Slicer imports the module.

The library needs Python 3.11 or newer (``requires-python`` of ``pyproject.toml``): 3D Slicer 5.10 or later, which
ships Python 3.12; Slicer 5.6 and 5.8 ship Python 3.9. This module, :mod:`.parameters`, :mod:`.process`, the module
file and the worker script run on 3.9 too, so that an older Slicer loads the module and shows
:func:`version_problem` instead of failing on the first click.
"""

from __future__ import annotations

import importlib.metadata
import re
import sys

_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?")

#: The oldest Python the library runs on, and the first 3D Slicer release shipping one (Python 3.12).
MINIMUM_PYTHON = (3, 11)
MINIMUM_SLICER = "5.10"


def version_problem(version_info: tuple = tuple(sys.version_info)) -> str | None:
    """None when this Python runs the library, else the message the module shows (which Slicer is needed)."""
    if tuple(version_info[:2]) >= MINIMUM_PYTHON:
        return None
    have = ".".join(str(v) for v in version_info[:3])
    need = ".".join(str(v) for v in MINIMUM_PYTHON)
    return (f"RobotSlicer needs 3D Slicer {MINIMUM_SLICER} or later (Python {need} or newer); this Slicer runs "
            f"Python {have} (Slicer 5.6 and 5.8 ship Python 3.9). Install Slicer {MINIMUM_SLICER} or later.")


def _requirements(text: str) -> list[tuple[str, tuple[str, ...]]]:
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            match = _NAME.match(line)
            if match is None:
                raise ValueError(f"requirements: cannot read the requirement {line!r}")
            extras = tuple(e.strip() for e in (match.group(2) or "").split(",") if e.strip())
            out.append((match.group(1), extras))
    return out


def requirement_names(text: str) -> list[str]:
    """The distribution names of a requirements file's text (one requirement a line; ``#`` comments)."""
    return [name for name, _ in _requirements(text)]


def requirement_specs(text: str) -> list[str]:
    """The requirements as ``name`` or ``name[extra,...]`` (``dask[distributed]`` needs ``distributed`` too)."""
    return [f"{name}[{','.join(extras)}]" if extras else name for name, extras in _requirements(text)]


def _extra_requirements(name: str, extra: str) -> list[str]:
    """What distribution ``name`` requires for ``extra`` (its ``Requires-Dist: ...; extra == "extra"`` lines)."""
    marker = re.compile(r"""^extra\s*==\s*["']""" + re.escape(extra) + r"""["']$""")
    out = []
    for requirement in importlib.metadata.requires(name) or []:
        spec, _, condition = requirement.partition(";")
        if marker.match(condition.strip()):
            found = _NAME.match(spec)
            if found:
                out.append(f"{found.group(1)}[{found.group(2)}]" if found.group(2) else found.group(1))
    return out


def missing_distributions(specs: list[str], _seen: set[str] | None = None) -> list[str]:
    """The requirements among ``specs`` (``name`` or ``name[extra,...]``) not installed in this Python: a missing
    distribution by name, or ``name[extra]`` when a distribution that extra needs is missing."""
    seen = set() if _seen is None else _seen
    missing = []
    for spec in specs:
        match = _NAME.match(spec)
        name = match.group(1)
        extras = [e.strip() for e in (match.group(2) or "").split(",") if e.strip()]
        try:
            importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            missing.append(spec if extras else name)
            continue
        for extra in extras:
            key = f"{name.lower()}[{extra}]"
            if key in seen:
                continue
            seen.add(key)
            if missing_distributions(_extra_requirements(name, extra), seen):
                missing.append(f"{name}[{extra}]")
    return missing
