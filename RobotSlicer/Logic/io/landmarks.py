r"""Landmark files: one :func:`read_landmarks` / :func:`write_landmarks` pair, the format chosen by the extension.

Landmarks are returned as ``(labels, points)``: N labels and an (N, 3) float64 array in mm, LPS. Row i of a moving
file corresponds to row i of the fixed file.

========== ===================================================================================================
``.csv``   header ``[label,]l,p,s`` (LPS) or ``[label,]r,a,s`` (RAS); the column names are the coordinate system.
``.fcsv``  3D Slicer markups fiducials. ``# CoordinateSystem = LPS|RAS`` (older Slicer wrote numeric codes,
           0 = RAS, 1 = LPS); ``# columns = id,x,y,z,...,label,...``. Without the line: RAS (Slicer's legacy
           convention for fiducial files), with a warning. Written as Slicer 4.11+ writes it, in LPS by default.
``.mrk.json`` 3D Slicer markups JSON (schema v1.0.3): ``markups[*].controlPoints[*].position`` with each markup's
           ``coordinateSystem`` (``LPS`` or ``RAS``; the schema default LPS, with a warning, when absent). All
           markups' control points are read in order; a point without a defined position is an error.
``.txt``   DIR-Lab: one landmark per line, ``x y z`` 1-based voxel indices (integers or ``" %f\t"`` columns) of the
           DIR-Lab volume; they need its :class:`~RobotSlicer.Logic.io.volumes.ImageGeometry` (for example
           ``dirlab_geometry("copd1")``): :math:`x_{mm} = o + D\,\mathrm{diag}(s)\,(ijk - 1)`. Written back as
           integers when every index is integral, else as DIR-Lab's ``" %f\t"`` form.
========== ===================================================================================================

Coordinates are written with ``repr`` precision, so LPS <-> RAS round trips are exact.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .clouds import read_points_table
from .files import (
    atomic_output,
    check_finite,
    check_system,
    default_system,
    existing_file,
    from_system,
    full_suffix,
    to_system,
)
from .volumes import ImageGeometry

LANDMARK_SUFFIXES = (".csv", ".fcsv", ".mrk.json", ".txt")
MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
                  "markups-schema-v1.0.3.json#")
FCSV_COLUMNS = ("id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label", "desc", "associatedNodeID")
FCSV_CODES = {"0": "RAS", "1": "LPS", "RAS": "RAS", "LPS": "LPS"}

Landmarks = tuple[list[str], np.ndarray]


def read_landmarks(path: str | os.PathLike, name: str = "landmarks", *, geometry: ImageGeometry | None = None,
                   geometry_hint: str = "dirlab_geometry('copdN') for a DIR-Lab case, else the image's header"
                   ) -> Landmarks:
    """Read landmarks from ``.csv``, ``.fcsv``, ``.mrk.json`` or DIR-Lab ``.txt`` (module docstring: the formats
    and how each states its coordinate system).

    Parameters
    ----------
    path : str or PathLike
        The file; its extension chooses the format.
    name : str
        The argument name that errors about this file give (a CLI flag, a GUI field).
    geometry : ImageGeometry, optional
        The image grid DIR-Lab voxel indices refer to: required for ``.txt``, unused otherwise.
    geometry_hint : str
        How the caller gives that grid, quoted by the error for a ``.txt`` file without it (a CLI names its flags).

    Returns
    -------
    labels : list of str
        One label a landmark (generated ``"1"``, ``"2"``, ... where the file has none).
    points : (N, 3) float64 ndarray
        Positions in mm, LPS, whatever the file's own system.

    Raises
    ------
    InputError
        A missing or unreadable file, an unknown extension, a malformed row, a non-finite coordinate; the message
        names ``name`` and the file.

    Examples
    --------
    A landmark written in RAS comes back in LPS (the first two axes negated):

    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "points.fcsv"
    >>> _ = write_landmarks(path, ["carina"], np.array([[10.0, -20.0, 30.0]]), coordinate_system="RAS")
    >>> labels, points = read_landmarks(path)
    >>> labels, points.tolist()
    (['carina'], [[10.0, -20.0, 30.0]])
    >>> "CoordinateSystem = RAS" in path.read_text()
    True
    """
    p = existing_file(path, name)
    suffix = full_suffix(p)
    readers = {".csv": _read_csv, ".fcsv": _read_fcsv, ".mrk.json": _read_markups_json}
    if suffix == ".txt":
        if geometry is None:
            raise InputError(f"{name}: {p} holds DIR-Lab voxel indices; give the geometry of the image they index "
                             f"({geometry_hint})")
        reader = functools.partial(_read_dirlab, geometry=geometry)
    elif suffix in readers:
        reader = readers[suffix]
    else:
        raise InputError(f"{name}: unsupported landmark format {suffix!r} (expected one of {LANDMARK_SUFFIXES})")
    try:
        labels, points = reader(p)
    except (ValueError, KeyError, TypeError, IndexError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{name}: cannot read {p}: {exc}") from None
    if points.shape[0] == 0:
        raise InputError(f"{name}: {p} holds no landmarks")
    return labels, check_finite(points, p, name)


def write_landmarks(path: str | os.PathLike, labels: list[str], points: np.ndarray, *,
                    coordinate_system: str = "LPS", geometry: ImageGeometry | None = None) -> Path:
    """Write landmarks (LPS, mm) as ``.csv``, ``.fcsv``, ``.mrk.json`` (stating ``coordinate_system``) or DIR-Lab
    ``.txt`` (1-based voxel indices of ``geometry``), atomically: a failed write leaves no file.

    Parameters
    ----------
    path : str or PathLike
        The target; its extension chooses the format.
    labels : list of str
        One label a landmark.
    points : (N, 3) array
        Positions in mm, LPS.
    coordinate_system : {"LPS", "RAS"}
        The system the file is written in and states (``.csv`` column names, ``.fcsv`` header line, ``.mrk.json``
        ``coordinateSystem``); ignored for ``.txt``.
    geometry : ImageGeometry, optional
        The image grid of the voxel indices of a ``.txt`` file (required there).

    Returns
    -------
    Path
        The file written. See :func:`read_landmarks` for an example.
    """
    target = Path(path)
    suffix = full_suffix(target)
    writers = {".csv": _write_csv, ".fcsv": _write_fcsv, ".mrk.json": _write_markups_json}
    if suffix not in LANDMARK_SUFFIXES:
        raise InputError(f"path: unsupported landmark format {suffix!r} (expected one of {LANDMARK_SUFFIXES})")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points: expected an (N, 3) array, got shape {points.shape}")
    if len(labels) != points.shape[0]:
        raise InputError(f"labels: expected {points.shape[0]} labels, got {len(labels)}")
    if not np.isfinite(points).all():
        raise InputError("points: NaN or infinite coordinates")
    system = check_system(coordinate_system, "coordinate_system")
    if suffix == ".txt":
        if geometry is None:
            raise InputError("geometry: DIR-Lab .txt landmarks are voxel indices; give the image geometry")
        text = _dirlab_text(geometry.world_to_index(points) + 1.0)
    else:
        text = writers[suffix]([str(lab) for lab in labels], to_system(points, system), system)
    with atomic_output(target) as tmp:
        tmp.write_text(text)
    return target


def _num(x: float) -> str:
    return repr(float(x))


# -------------------------------------------------------------------------------------------------- csv
def _read_csv(p: Path) -> Landmarks:
    header, points, rows = read_points_table(p)
    lower = [h.lower() for h in header]
    if "label" in lower:
        labels = [r[lower.index("label")] if len(r) > lower.index("label") else "" for r in rows]
    else:
        labels = [str(i + 1) for i in range(len(rows))]
    return labels, points


def _write_csv(labels: list[str], points: np.ndarray, system: str) -> str:
    buffer = io.StringIO()
    out = csv.writer(buffer, lineterminator="\n")
    out.writerow(["label", *("lps" if system == "LPS" else "ras")])
    out.writerows([lab, *map(_num, row)] for lab, row in zip(labels, points, strict=True))
    return buffer.getvalue()


# ------------------------------------------------------------------------------------------------- fcsv
def _read_fcsv(p: Path) -> Landmarks:
    system, columns, rows = None, list(FCSV_COLUMNS), []
    for line in p.read_text().splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            key, _, value = stripped.lstrip("#").partition("=")
            if key.strip().lower() == "coordinatesystem":
                code = value.strip().upper()
                if code not in FCSV_CODES:
                    raise InputError(f"unknown CoordinateSystem {value.strip()!r} (expected LPS, RAS, 0 or 1)")
                system = FCSV_CODES[code]
            elif key.strip().lower() == "columns":
                columns = [c.strip() for c in value.split(",")]
        elif stripped:
            rows.append(line)
    if system is None:
        system = default_system(p, "RAS")
    index = {c.lower(): k for k, c in enumerate(columns)}
    if not {"x", "y", "z"} <= set(index):
        raise InputError(f"the columns line must name x, y, z, got {columns}")
    table = list(csv.reader(rows))
    coords = np.stack([_column(table, index[a], a) for a in "xyz"], axis=1) if table else np.zeros((0, 3))
    if "label" in index:
        labels = [r[index["label"]] if len(r) > index["label"] else "" for r in table]
    else:
        labels = [str(i + 1) for i in range(len(table))]
    return labels, from_system(coords, system)


def _column(table: list[list[str]], col: int, what: str) -> np.ndarray:
    try:
        return np.array([float(r[col]) for r in table], dtype=np.float64)
    except (ValueError, IndexError):
        raise InputError(f"non-numeric or missing value in column {what!r}") from None


def _write_fcsv(labels: list[str], points: np.ndarray, system: str) -> str:
    buffer = io.StringIO()
    buffer.write("# Markups fiducial file version = 4.11\n")
    buffer.write(f"# CoordinateSystem = {system}\n")
    buffer.write(f"# columns = {','.join(FCSV_COLUMNS)}\n")
    out = csv.writer(buffer, lineterminator="\n")
    for i, (lab, (x, y, z)) in enumerate(zip(labels, points, strict=True)):
        out.writerow([str(i + 1), _num(x), _num(y), _num(z), 0, 0, 0, 1, 1, 1, 0, lab, "", ""])
    return buffer.getvalue()


# --------------------------------------------------------------------------------------------- mrk.json
def _read_markups_json(p: Path) -> Landmarks:
    data = json.loads(p.read_text())
    markups = data.get("markups") if isinstance(data, dict) else None
    if not isinstance(markups, list):
        raise InputError("not a Slicer markups file (no 'markups' list)")
    labels, points = [], []
    for m, markup in enumerate(markups):
        if "coordinateSystem" in markup:
            system = check_system(markup["coordinateSystem"], f"markups[{m}].coordinateSystem")
        else:
            system = default_system(p, "LPS")
        for c, point in enumerate(markup.get("controlPoints", [])):
            if point.get("positionStatus", "defined") != "defined" or "position" not in point:
                raise InputError(f"markups[{m}].controlPoints[{c}] has no defined position")
            position = np.asarray(point["position"], dtype=np.float64)
            if position.shape != (3,):
                raise InputError(f"markups[{m}].controlPoints[{c}].position must have 3 numbers")
            points.append(from_system(position[None], system)[0])
            labels.append(str(point.get("label", point.get("id", len(labels) + 1))))
    return labels, np.array(points, dtype=np.float64).reshape(-1, 3)


def _write_markups_json(labels: list[str], points: np.ndarray, system: str) -> str:
    control_points = [{"id": str(i + 1), "label": lab, "position": [float(v) for v in row],
                       "positionStatus": "defined"} for i, (lab, row) in enumerate(zip(labels, points, strict=True))]
    document = {"@schema": MARKUPS_SCHEMA,
                "markups": [{"type": "Fiducial", "coordinateSystem": system, "coordinateUnits": "mm",
                             "controlPoints": control_points}]}
    return json.dumps(document, indent=2) + "\n"


# ---------------------------------------------------------------------------------------------- DIR-Lab
def _read_dirlab(p: Path, geometry: ImageGeometry) -> Landmarks:
    rows = []
    for k, line in enumerate(p.read_text().splitlines()):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3:
            raise InputError(f"line {k + 1}: expected 3 voxel indices, got {len(fields)} values")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise InputError(f"line {k + 1}: non-numeric voxel index in {line.strip()!r}") from None
    index = np.array(rows, dtype=np.float64).reshape(-1, 3)
    check_finite(index, p, "indices")
    return [str(i + 1) for i in range(len(index))], geometry.index_to_world(index - 1.0)


def _dirlab_text(index_1based: np.ndarray) -> str:
    rounded = np.round(index_1based)
    if np.allclose(index_1based, rounded, atol=1e-6):
        return "".join("\t".join(str(int(v)) for v in row) + "\n" for row in rounded)
    return "".join("".join(f" {v:f}\t" for v in row) + "\n" for row in index_1based)
