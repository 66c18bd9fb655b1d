r"""Vessel clouds: legacy VTK / VTP polydata, ``.csv`` and ``.npz``; every file states its coordinate system.

- legacy ``.vtk``: ``SPACE=LPS`` / ``SPACE=RAS`` in the header line (as 3D Slicer writes models);
- ``.vtp``: a field-data string array ``SPACE`` (as 3D Slicer writes XML models);
- ``.csv``: the coordinate column names, ``l,p,s`` or ``r,a,s``; a k-component array ``a`` is written as columns
  ``a[0] ... a[k-1]``;
- ``.npz``: a ``coordinate_system`` entry.

A VTK / VTP / NPZ file that does not state it is read as LPS with a warning (3D Slicer's default for models since
4.11). Point arrays ``radius`` (mm) and ``weights`` become :class:`VesselCloud` fields; every other point array is kept
in ``arrays`` with its name, components and dtype, and written back.

**Chest Imaging Platform particles** (``scale``, ``hevec0..2``, ``h0..2``, ``val``, ``ChestRegionChestType``) carry
no radius; it follows from the particle scale :math:`\sigma` (voxels) as in CIP's vasculature phenotypes
(``cip_python/phenotypes/vasculature_phenotypes.py``, ``vessel_radius_from_sigma``):

.. math::  r = \sqrt{2}\,\Big(\sqrt{(\sigma h)^2 + (\sigma_0 h)^2} - \tfrac12 \sigma_0 h\Big),
           \qquad \sigma_0 = \tfrac{1}{2\sqrt 2}\ \text{voxel},

with :math:`h` the geometric mean of the CT spacing (field-data array ``spacing``; CIP's default 0.625 mm when the
file has none). For :math:`\sigma \gg \sigma_0` this is the scale-space rule :math:`r \approx \sqrt 2\, \sigma h`.
PVT1010-style files carry a ``radius`` array (mm) and use it directly.
"""

from __future__ import annotations

import contextlib
import csv
import os
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..cloud import VesselCloud
from ..errors import InputError
from .files import (
    atomic_output,
    check_system,
    default_system,
    existing_file,
    from_system,
    full_suffix,
    log,
    to_system,
)

CLOUD_SUFFIXES = (".vtk", ".vtp", ".csv", ".npz")
CIP_SIGMA0 = 1.0 / (2.0 * np.sqrt(2.0))
CIP_DEFAULT_SPACING_MM = 0.625
_COMPONENT = re.compile(r"^(.*)\[(\d+)\]$")


def cip_vessel_radius(scale: np.ndarray, spacing_mm: np.ndarray | float) -> np.ndarray:
    """Vessel radius (mm) of CIP particles from their ``scale`` (voxels) and the CT spacing (mm); see module doc."""
    h = float(np.prod(np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (3,))) ** (1.0 / 3.0))
    s = np.asarray(scale, dtype=np.float64)
    return np.sqrt(2.0) * (np.sqrt((s * h) ** 2 + (CIP_SIGMA0 * h) ** 2) - 0.5 * CIP_SIGMA0 * h)


def read_cloud(path: str | os.PathLike, name: str = "path") -> VesselCloud:
    """Read a vessel cloud (mm) from ``.vtk`` / ``.vtp`` polydata, ``.csv`` or ``.npz``; points returned in LPS.

    Parameters
    ----------
    path : path-like
        The file. Its coordinate system is the one it states (a field, header or column names, as
        :func:`write_cloud` writes them); a file that states none is read as LPS, with a warning.
    name : str
        The argument name used in error messages (e.g. ``--moving``).

    Returns
    -------
    VesselCloud
        Points (N, 3) in mm, LPS; radius and weights when the file has them; every other per-point array.

    Raises
    ------
    InputError
        A missing file, an unsupported format or unreadable content (the message names ``name``).

    Examples
    --------
    >>> import tempfile, pathlib, numpy as np
    >>> from RobotSlicer.Logic import VesselCloud
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "tree.vtk"
    >>> _ = write_cloud(path, VesselCloud(np.array([[1.0, 2.0, 3.0]]), radius=np.array([0.8])), "RAS")
    >>> cloud = read_cloud(path)
    >>> cloud.points.tolist(), cloud.radius.tolist()
    ([[1.0, 2.0, 3.0]], [0.8])
    """
    p = existing_file(path, name)
    suffix = full_suffix(p)
    readers = {".vtk": _read_vtk, ".vtp": _read_vtp, ".csv": _read_csv, ".npz": _read_npz}
    if suffix not in readers:
        raise InputError(f"{name}: unsupported cloud format {suffix!r} (expected one of {CLOUD_SUFFIXES})")
    try:
        return readers[suffix](p)
    except ValueError as exc:
        raise InputError(f"{name}: cannot read {p}: {exc}") from None


#: The RobOT authors' demo clouds (``shared/data/synthetic_vessel_pair``): 1 normalised unit is 100 mm, and the vessel
#: radius is about ``weights * 30000`` mm.
MM_PER_UNIT = 100.0
RADIUS_PER_WEIGHT = 30000.0


def read_synthetic_vessel_pair(folder: str | os.PathLike) -> tuple[VesselCloud, VesselCloud]:
    """The source and target clouds of the RobOT authors' synthetic vessel pair (``synth_source.vtk``,
    ``synth_target.vtk`` in ``folder``, the tests' and benchmarks' ``synthetic_vessel_pair``) in mm (LPS, as
    :func:`read_cloud` reads files that state no system), with ``radius`` in mm from the authors' ``weights``:
    their files are in normalised units (:data:`MM_PER_UNIT`, :data:`RADIUS_PER_WEIGHT`). Point i of the target
    corresponds to point i of the source."""
    clouds = []
    for name in ("synth_source.vtk", "synth_target.vtk"):
        raw = read_cloud(Path(folder) / name, name)
        radius = None if raw.weights is None else raw.weights * RADIUS_PER_WEIGHT
        clouds.append(VesselCloud(raw.points * MM_PER_UNIT, radius=radius))
    return clouds[0], clouds[1]


def write_cloud(path: str | os.PathLike, cloud: VesselCloud, coordinate_system: str = "LPS") -> Path:
    """Write ``cloud`` (LPS inside) as ``.vtk`` (binary), ``.vtp``, ``.csv`` or ``.npz`` in ``coordinate_system``.

    Parameters
    ----------
    path : path-like
        The file; its suffix picks the format. Written atomically: no partial file is left on failure.
    cloud : VesselCloud
        Points in mm, LPS, with their per-point arrays (all are written).
    coordinate_system : str
        ``"LPS"`` or ``"RAS"`` (the first two axes negated); the file states which.

    Returns
    -------
    Path
        The written file (see :func:`read_cloud` for an example).
    """
    target = Path(path)
    suffix = full_suffix(target)
    writers = {".vtk": _write_vtk, ".vtp": _write_vtp, ".csv": _write_csv, ".npz": _write_npz}
    if suffix not in writers:
        raise InputError(f"path: cannot write a cloud as {suffix!r} (expected one of {CLOUD_SUFFIXES})")
    system = check_system(coordinate_system, "coordinate_system")
    points = to_system(cloud.points, system)
    with atomic_output(target) as tmp:
        writers[suffix](tmp, points, _per_point(cloud), system)
    return target


def _per_point(cloud: VesselCloud) -> dict[str, np.ndarray]:
    arrays = dict(cloud.arrays)
    if cloud.radius is not None:
        arrays["radius"] = cloud.radius
    if cloud.weights is not None:
        arrays["weights"] = cloud.weights
    return arrays


def _cloud(points: np.ndarray, arrays: dict[str, np.ndarray], spacing: np.ndarray | None = None) -> VesselCloud:
    radius = arrays.pop("radius", None)
    weights = arrays.pop("weights", None)
    if radius is None and "scale" in arrays:
        if spacing is None:
            log.warning("CIP particles without a 'spacing' field: radius from scale assumes %.3f mm voxels",
                        CIP_DEFAULT_SPACING_MM)
            spacing = np.full(3, CIP_DEFAULT_SPACING_MM)
        radius = cip_vessel_radius(arrays["scale"], spacing)
    return VesselCloud(points, radius=radius, weights=weights, arrays=arrays)


# --------------------------------------------------------------------------------------------------- VTK
def _from_polydata(polydata, system: str) -> VesselCloud:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    if polydata is None or polydata.GetNumberOfPoints() == 0:
        raise InputError("the polydata holds no points")
    points = from_system(vtk_to_numpy(polydata.GetPoints().GetData()).astype(np.float64), system)
    pd = polydata.GetPointData()
    arrays = {}
    for k in range(pd.GetNumberOfArrays()):
        arr = pd.GetArray(k)
        if arr is not None and arr.GetName():
            arrays[arr.GetName()] = np.array(vtk_to_numpy(arr))
    spacing_array = polydata.GetFieldData().GetArray("spacing")
    spacing = None if spacing_array is None else vtk_to_numpy(spacing_array).astype(np.float64).reshape(-1)[:3]
    return _cloud(points, arrays, spacing)


def _space_in_header(header: str) -> str | None:
    match = re.search(r"SPACE\s*=\s*(LPS|RAS)", header or "", flags=re.IGNORECASE)
    return match.group(1).upper() if match else None


@contextlib.contextmanager
def _vtk_messages_as_errors() -> Iterator[None]:
    """Collect what VTK prints while reading; any error or warning (truncated, corrupt data) is a ValueError."""
    from vtkmodules.vtkCommonCore import vtkOutputWindow, vtkStringOutputWindow

    window = vtkStringOutputWindow()
    previous = vtkOutputWindow.GetInstance()
    vtkOutputWindow.SetInstance(window)
    try:
        yield
    finally:
        vtkOutputWindow.SetInstance(previous)
    messages = [line.strip() for line in window.GetOutput().splitlines() if line.strip()]
    if messages:
        raise InputError(f"VTK could not parse the file (truncated or corrupt?): {messages[-1]}")


def _read_vtk(p: Path) -> VesselCloud:
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader

    reader = vtkPolyDataReader()
    reader.SetFileName(str(p))
    reader.ReadAllScalarsOn()
    reader.ReadAllVectorsOn()
    reader.ReadAllNormalsOn()
    reader.ReadAllFieldsOn()
    with _vtk_messages_as_errors():
        if not reader.IsFilePolyData():
            raise InputError("not a legacy VTK polydata file")
        reader.Update()
    return _from_polydata(reader.GetOutput(), _space_in_header(reader.GetHeader()) or default_system(p, "LPS"))


def _read_vtp(p: Path) -> VesselCloud:
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    reader = vtkXMLPolyDataReader()
    if not reader.CanReadFile(str(p)):
        raise InputError("not a VTK XML polydata file")
    reader.SetFileName(str(p))
    with _vtk_messages_as_errors():
        reader.Update()
    output = reader.GetOutput()
    space = output.GetFieldData().GetAbstractArray("SPACE")
    system = check_system(space.GetValue(0), "SPACE field") if space is not None else default_system(p, "LPS")
    return _from_polydata(output, system)


def _polydata(points: np.ndarray, per_point: dict[str, np.ndarray]):
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    n = points.shape[0]
    vpoints = vtkPoints()
    vpoints.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    cells = vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(n + 1, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.arange(n, dtype=np.int64), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(vpoints)
    poly.SetVerts(cells)
    for key, values in per_point.items():
        arr = numpy_to_vtk(np.ascontiguousarray(values), deep=True)
        arr.SetName(key)
        poly.GetPointData().AddArray(arr)
    return poly


def _write_vtk(path: Path, points: np.ndarray, per_point: dict[str, np.ndarray], system: str) -> None:
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter

    writer = vtkPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(_polydata(points, per_point))
    writer.SetHeader(f"RobotSlicer vessel cloud, units mm, SPACE={system}")
    writer.SetFileTypeToBinary()
    if writer.Write() != 1:
        raise OSError(f"VTK could not write {path}")


def _write_vtp(path: Path, points: np.ndarray, per_point: dict[str, np.ndarray], system: str) -> None:
    from vtkmodules.vtkCommonCore import vtkStringArray
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = _polydata(points, per_point)
    space = vtkStringArray()
    space.SetName("SPACE")
    space.InsertNextValue(system)
    poly.GetFieldData().AddArray(space)
    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.SetDataModeToBinary()
    if writer.Write() != 1:
        raise OSError(f"VTK could not write {path}")


# ------------------------------------------------------------------------------------------- csv and npz
def read_table(p: Path) -> tuple[list[str], list[list[str]]]:
    """Header (stripped) and rows of a comma-separated file; ``#`` lines are comments."""
    with open(p, newline="") as fh:
        rows = [r for r in csv.reader(line for line in fh if not line.lstrip().startswith("#")) if r]
    if not rows:
        raise InputError("the file is empty")
    return [h.strip() for h in rows[0]], rows[1:]


def coordinate_columns(header: list[str]) -> tuple[list[int], str]:
    """Column indices of the coordinates and their system: ``l,p,s`` (LPS) or ``r,a,s`` (RAS), any case."""
    lower = [h.lower() for h in header]
    for axes, system in ((("l", "p", "s"), "LPS"), (("r", "a", "s"), "RAS")):
        if all(a in lower for a in axes):
            return [lower.index(a) for a in axes], system
    raise InputError(f"expected coordinate columns l,p,s (LPS) or r,a,s (RAS) in the header, got {header}")


def float_column(rows: list[list[str]], col: int, what: str) -> np.ndarray:
    """Column ``col`` as float64; ValueError naming the column for text or missing values."""
    try:
        return np.array([float(r[col]) for r in rows], dtype=np.float64)
    except (ValueError, IndexError):
        raise InputError(f"non-numeric or missing value in column {what!r}") from None


def read_points_table(p: Path) -> tuple[list[str], np.ndarray, list[list[str]]]:
    """Header, LPS points (N, 3) and raw rows of a ``.csv`` with ``l,p,s`` or ``r,a,s`` columns."""
    header, rows = read_table(p)
    cols, system = coordinate_columns(header)
    points = np.stack([float_column(rows, c, header[c]) for c in cols], axis=1) if rows else np.zeros((0, 3))
    return header, from_system(points, system), rows


def _read_csv(p: Path) -> VesselCloud:
    header, points, rows = read_points_table(p)
    coords = set(coordinate_columns(header)[0])
    columns: dict[str, dict[int, np.ndarray]] = {}
    for c, h in enumerate(header):
        if c in coords or not h:
            continue
        match = _COMPONENT.match(h)
        key, comp = (match.group(1), int(match.group(2))) if match else (h, -1)
        columns.setdefault(key, {})[comp] = float_column(rows, c, h)
    arrays = {}
    for key, comps in columns.items():
        if -1 in comps:
            arrays[key] = comps[-1]
        elif sorted(comps) == list(range(len(comps))):
            arrays[key] = np.stack([comps[i] for i in range(len(comps))], axis=1)
        else:
            raise InputError(f"columns {key}[...] must be numbered 0..k-1, got {sorted(comps)}")
    return _cloud(points, arrays)


def _write_csv(path: Path, points: np.ndarray, per_point: dict[str, np.ndarray], system: str) -> None:
    header = list("lps" if system == "LPS" else "ras")
    blocks = [points]
    for key, values in per_point.items():
        v = np.asarray(values, dtype=np.float64).reshape(len(points), -1)
        header += [key] if np.asarray(values).ndim == 1 else [f"{key}[{c}]" for c in range(v.shape[1])]
        blocks.append(v)
    table = np.concatenate(blocks, axis=1)
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(header)
        out.writerows([repr(float(x)) for x in row] for row in table)


def _read_npz(p: Path) -> VesselCloud:
    try:
        return _cloud_from_npz(p)
    except (EOFError, OSError, zipfile.BadZipFile) as exc:
        raise InputError(f"not a readable .npz archive ({exc})") from None


def _cloud_from_npz(p: Path) -> VesselCloud:
    with np.load(p, allow_pickle=False) as data:
        if "points" not in data:
            raise InputError("an .npz cloud needs a 'points' array of shape (N, 3)")
        if "coordinate_system" in data:
            system = check_system(str(data["coordinate_system"]), "coordinate_system")
        else:
            system = default_system(p, "LPS")
        points = from_system(np.asarray(data["points"], dtype=np.float64), system)
        arrays = {k: np.asarray(data[k]) for k in data.files if k not in ("points", "coordinate_system")}
    return _cloud(points, arrays)


def _write_npz(path: Path, points: np.ndarray, per_point: dict[str, np.ndarray], system: str) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, points=points, coordinate_system=system, **per_point)
