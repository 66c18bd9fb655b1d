"""What every reader and writer shares: coordinate systems, safe writes, checks that name the file.

Inside the library, world coordinates are millimetres in **LPS** (as ITK, DICOM and NRRD). RAS appears only in files
that declare it; the two differ by the sign of the first two axes, ``(r, a, s) = (-l, -p, s)``, a map that is its
own inverse and exact in floating point.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger("RobotSlicer.Logic.io")

COORDINATE_SYSTEMS = ("LPS", "RAS")
RAS_TO_LPS = np.array([-1.0, -1.0, 1.0])


def ras_to_lps(points: np.ndarray) -> np.ndarray:
    """Convert (N, 3) RAS coordinates to LPS (and back: the map is its own inverse)."""
    return np.asarray(points, dtype=np.float64) * RAS_TO_LPS


def to_system(points_lps: np.ndarray, system: str) -> np.ndarray:
    """Library (LPS) points expressed in ``system`` (``"LPS"`` or ``"RAS"``)."""
    system = check_system(system, "coordinate_system")
    return ras_to_lps(points_lps) if system == "RAS" else np.asarray(points_lps, dtype=np.float64)


def from_system(points: np.ndarray, system: str) -> np.ndarray:
    """Points read in ``system`` expressed in LPS."""
    return to_system(points, system)


def check_system(system: str, name: str) -> str:
    """``system`` upper-cased, or a ValueError naming ``name`` when it is neither LPS nor RAS."""
    value = str(system).strip().upper()
    if value not in COORDINATE_SYSTEMS:
        raise InputError(f"{name}: coordinate system must be 'LPS' or 'RAS', got {system!r}")
    return value


def default_system(path: Path, default: str) -> str:
    """The documented ``default`` for a file that does not state its coordinate system, with a warning."""
    log.warning("%s does not state its coordinate system; reading it as %s", path, default)
    return default


def existing_file(path: str | os.PathLike, name: str) -> Path:
    """``path`` as a Path, or FileNotFoundError naming the argument ``name``."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name}: no such file: {p}")
    return p


def full_suffix(path: str | os.PathLike) -> str:
    """Lower-case compound suffix that picks a format: ``.mrk.json``, ``.nii.gz`` or the last suffix."""
    name = Path(path).name.lower()
    for compound in (".mrk.json", ".nii.gz"):
        if name.endswith(compound):
            return compound
    return Path(name).suffix


def check_finite(points: np.ndarray, path: Path, name: str) -> np.ndarray:
    """``points`` unchanged, or a ValueError naming the file when any coordinate is NaN or infinite."""
    if not np.isfinite(points).all():
        raise InputError(f"{name}: {path} has NaN or infinite coordinates")
    return points


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` on success, delete it on failure.

    The temporary name keeps the target's format suffix (``.nrrd``, ``.mrk.json`` ...) because SimpleITK and VTK
    pick the file format from it.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + full_suffix(target), dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes the file private; outputs get the usual permissions
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    """The process's file-creation mask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def error_message(exc: BaseException) -> str:
    """The informative last line of a (multi-line) SimpleITK / VTK error message."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__
