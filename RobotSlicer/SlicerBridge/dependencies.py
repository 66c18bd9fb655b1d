"""The library's Python requirements inside 3D Slicer, checked without importing them.

``Resources/requirements.txt`` lists the runtime dependencies of ``pyproject.toml`` except torch, which the module
installs through the SlicerPyTorch extension (it picks the CUDA or CPU build for the computer) when that extension is
present, and vtk and SimpleITK, which Slicer ships built into itself. They are installed on first use, never when
Slicer imports the module.
"""

from __future__ import annotations

import importlib.metadata
import re

_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


def requirement_names(text: str) -> list[str]:
    """The distribution names of a requirements file's text (one requirement a line; ``#`` comments)."""
    names = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            match = _NAME.match(line)
            if match is None:
                raise ValueError(f"requirements: cannot read the requirement {line!r}")
            names.append(match.group(1))
    return names


def missing_distributions(names: list[str]) -> list[str]:
    """The names among ``names`` that are not installed distributions of this Python."""
    missing = []
    for name in names:
        try:
            importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            missing.append(name)
    return missing
