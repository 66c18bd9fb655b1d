"""Readers and writers for vessel clouds and landmarks; every coordinate-system conversion lives here.

Inside the library, coordinates are world mm in **LPS**. Files state their system:

- legacy VTK polydata: ``SPACE=LPS`` / ``SPACE=RAS`` in the header line (as 3D Slicer writes models);
- ``.csv``: the column names, ``l,p,s`` or ``r,a,s``;
- ``.npz``: a ``coordinate_system`` entry (``"LPS"`` or ``"RAS"``).

A file that does not state it is read as LPS with a warning. RAS -> LPS negates the first two axes.
Every writer writes to a temporary name in the target folder and renames, so a failure leaves no partial file.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .cloud import VesselCloud

log = logging.getLogger(__name__)

RAS_TO_LPS = np.array([-1.0, -1.0, 1.0])
CLOUD_SUFFIXES = (".vtk", ".vtp", ".csv", ".npz")


def ras_to_lps(points: np.ndarray) -> np.ndarray:
    """Convert (N, 3) RAS coordinates to LPS (and back: the map is its own inverse)."""
    return np.asarray(points, dtype=np.float64) * RAS_TO_LPS


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` on success, delete it on failure."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix + ".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _existing(path: str | os.PathLike, name: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name}: no such file: {p}")
    return p


def _space_from_header(header: str, path: Path) -> str:
    match = re.search(r"SPACE\s*=\s*(LPS|RAS)", header or "", flags=re.IGNORECASE)
    if match:
        return match.group(1).upper()
    log.warning("%s does not state its coordinate system; reading it as LPS", path)
    return "LPS"


# ------------------------------------------------------------------------------------------------ clouds
def _cloud_from_polydata(polydata, space: str) -> VesselCloud:
    from vtk.util.numpy_support import vtk_to_numpy

    if polydata is None or polydata.GetNumberOfPoints() == 0:
        raise ValueError("the polydata holds no points")
    points = vtk_to_numpy(polydata.GetPoints().GetData()).astype(np.float64)
    if space == "RAS":
        points = ras_to_lps(points)
    pd = polydata.GetPointData()
    arrays = {}
    for k in range(pd.GetNumberOfArrays()):
        arr = pd.GetArray(k)
        if arr is not None and arr.GetName():
            arrays[arr.GetName()] = vtk_to_numpy(arr).astype(np.float64)
    radius = arrays.pop("radius", None)
    weights = arrays.pop("weights", None)
    return VesselCloud(points, radius=radius, weights=weights, arrays=arrays)


def read_cloud(path: str | os.PathLike, name: str = "path") -> VesselCloud:
    """Read a vessel cloud (mm) from legacy ``.vtk`` / ``.vtp`` polydata, ``.csv`` or ``.npz``; returns LPS.

    Point arrays ``radius`` (mm) and ``weights`` (masses) are recognised; other arrays are kept in ``arrays``.
    """
    p = _existing(path, name)
    suffix = p.suffix.lower()
    try:
        if suffix == ".vtk":
            import vtk

            reader = vtk.vtkPolyDataReader()
            reader.SetFileName(str(p))
            reader.ReadAllScalarsOn()
            reader.ReadAllVectorsOn()
            reader.ReadAllFieldsOn()
            reader.Update()
            if not reader.IsFilePolyData():
                raise ValueError("not a legacy VTK polydata file")
            return _cloud_from_polydata(reader.GetOutput(), _space_from_header(reader.GetHeader(), p))
        if suffix == ".vtp":
            import vtk

            reader = vtk.vtkXMLPolyDataReader()
            reader.SetFileName(str(p))
            reader.Update()
            return _cloud_from_polydata(reader.GetOutput(), _space_from_header("", p))
        if suffix == ".csv":
            return _read_cloud_csv(p)
        if suffix == ".npz":
            return _read_cloud_npz(p)
    except ValueError as exc:
        raise ValueError(f"{name}: cannot read {p}: {exc}") from None
    raise ValueError(f"{name}: unsupported cloud format {suffix!r} (expected one of {CLOUD_SUFFIXES})")


def _read_table(p: Path) -> tuple[list[str], list[list[str]]]:
    with open(p, newline="") as fh:
        rows = [r for r in csv.reader(line for line in fh if not line.lstrip().startswith("#")) if r]
    if not rows:
        raise ValueError("the file is empty")
    return [h.strip().lower() for h in rows[0]], rows[1:]


def _coordinate_columns(header: list[str]) -> tuple[list[int], str]:
    for axes, space in ((("l", "p", "s"), "LPS"), (("r", "a", "s"), "RAS")):
        if all(a in header for a in axes):
            return [header.index(a) for a in axes], space
    raise ValueError(f"expected coordinate columns l,p,s (LPS) or r,a,s (RAS) in the header, got {header}")


def _float_column(rows: list[list[str]], col: int, what: str) -> np.ndarray:
    try:
        return np.array([float(r[col]) for r in rows], dtype=np.float64)
    except (ValueError, IndexError):
        raise ValueError(f"non-numeric or missing value in column {what!r}") from None


def _read_points_table(p: Path) -> tuple[list[str], np.ndarray, list[list[str]]]:
    header, rows = _read_table(p)
    cols, space = _coordinate_columns(header)
    points = np.stack([_float_column(rows, c, header[c]) for c in cols], axis=1) if rows else np.zeros((0, 3))
    if space == "RAS":
        points = ras_to_lps(points)
    return header, points, rows


def _read_cloud_csv(p: Path) -> VesselCloud:
    header, points, rows = _read_points_table(p)
    extra = {h: _float_column(rows, header.index(h), h) for h in ("radius", "weights") if h in header}
    return VesselCloud(points, radius=extra.get("radius"), weights=extra.get("weights"))


def _read_cloud_npz(p: Path) -> VesselCloud:
    with np.load(p, allow_pickle=False) as data:
        if "points" not in data:
            raise ValueError("an .npz cloud needs a 'points' array of shape (N, 3)")
        points = np.asarray(data["points"], dtype=np.float64)
        space = str(data["coordinate_system"]) if "coordinate_system" in data else _space_from_header("", p)
        if space.upper() not in ("LPS", "RAS"):
            raise ValueError(f"coordinate_system must be 'LPS' or 'RAS', got {space!r}")
        if space.upper() == "RAS":
            points = ras_to_lps(points)
        radius = data["radius"] if "radius" in data else None
        weights = data["weights"] if "weights" in data else None
        arrays = {k: np.asarray(data[k]) for k in data.files if k not in ("points", "radius", "weights",
                                                                            "coordinate_system")}
    return VesselCloud(points, radius=radius, weights=weights, arrays=arrays)


def write_cloud(path: str | os.PathLike, cloud: VesselCloud) -> Path:
    """Write ``cloud`` (LPS) as legacy ``.vtk`` (binary, ``SPACE=LPS`` header, one vertex per point) or ``.npz``."""
    target = Path(path)
    suffix = target.suffix.lower()
    if suffix not in (".vtk", ".npz"):
        raise ValueError(f"path: cannot write a cloud as {suffix!r} (expected .vtk or .npz)")
    per_point = dict(cloud.arrays)
    if cloud.radius is not None:
        per_point["radius"] = cloud.radius
    if cloud.weights is not None:
        per_point["weights"] = cloud.weights
    with atomic_output(target) as tmp:
        if suffix == ".npz":
            with open(tmp, "wb") as fh:
                np.savez(fh, points=cloud.points, coordinate_system="LPS", **per_point)
        else:
            _write_vtk_polydata(tmp, cloud.points, per_point)
    return target


def _write_vtk_polydata(path: Path, points: np.ndarray, per_point: dict[str, np.ndarray]) -> None:
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    n = points.shape[0]
    vpoints = vtk.vtkPoints()
    vpoints.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    cells = vtk.vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(n + 1, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.arange(n, dtype=np.int64), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(vpoints)
    poly.SetVerts(cells)
    for key, values in per_point.items():
        arr = numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float64), deep=True)
        arr.SetName(key)
        poly.GetPointData().AddArray(arr)
    writer = vtk.vtkPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.SetHeader("RobotSlicer vessel cloud, units mm, SPACE=LPS")
    writer.SetFileTypeToBinary()
    if writer.Write() != 1:
        raise OSError(f"VTK could not write {path}")


# --------------------------------------------------------------------------------------------- landmarks
def read_landmarks(path: str | os.PathLike, name: str = "landmarks") -> tuple[list[str], np.ndarray]:
    """Read landmarks from ``.csv`` with columns ``[label,]l,p,s`` (LPS) or ``[label,]r,a,s`` (RAS), mm.

    Returns ``(labels, points)`` with ``points`` (N, 3) in LPS; missing labels become ``"1", "2", ...``.
    """
    p = _existing(path, name)
    if p.suffix.lower() != ".csv":
        raise ValueError(f"{name}: unsupported landmark format {p.suffix!r} (expected .csv)")
    try:
        header, points, rows = _read_points_table(p)
    except ValueError as exc:
        raise ValueError(f"{name}: cannot read {p}: {exc}") from None
    if points.shape[0] == 0:
        raise ValueError(f"{name}: {p} holds no landmarks")
    if not np.isfinite(points).all():
        raise ValueError(f"{name}: {p} has NaN or infinite coordinates")
    if "label" in header:
        labels = [r[header.index("label")] for r in rows]
    else:
        labels = [str(i + 1) for i in range(len(rows))]
    return labels, points


def write_landmarks(path: str | os.PathLike, labels: list[str], points: np.ndarray) -> Path:
    """Write landmarks (LPS, mm) as ``.csv`` with the header ``label,l,p,s``."""
    target = Path(path)
    if target.suffix.lower() != ".csv":
        raise ValueError(f"path: unsupported landmark format {target.suffix!r} (expected .csv)")
    points = np.asarray(points, dtype=np.float64)
    if len(labels) != points.shape[0]:
        raise ValueError(f"labels: expected {points.shape[0]} labels, got {len(labels)}")
    with atomic_output(target) as tmp, open(tmp, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["label", "l", "p", "s"])
        for lab, (l_, p_, s_) in zip(labels, points, strict=True):
            out.writerow([lab, f"{l_:.6f}", f"{p_:.6f}", f"{s_:.6f}"])
    return target
