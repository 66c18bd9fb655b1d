r"""MRML conventions to the library's: RAS world, ``IJKToRAS`` matrices and ``[k, j, i]`` voxel arrays.

3D Slicer's scene (MRML) is in **RAS** millimetres; the library is in **LPS**; the two differ by the sign of the
first two axes (:func:`RobotSlicer.Logic.io.ras_to_lps`, its own inverse). A volume node's geometry is one 4 x 4
matrix, ``IJKToRAS``:

.. math::  \begin{pmatrix} x_{RAS} \\ 1 \end{pmatrix} = M_{IJKToRAS} \begin{pmatrix} i \\ j \\ k \\ 1\end{pmatrix},
           \qquad M_{IJKToRAS} = \begin{pmatrix} F\,D\,\mathrm{diag}(s) & F o \\ 0 & 1 \end{pmatrix},
           \quad F = \mathrm{diag}(-1, -1, 1)

with the LPS direction :math:`D`, spacing :math:`s` and origin :math:`o` of
:class:`~RobotSlicer.Logic.io.ImageGeometry`. ``slicer.util.arrayFromVolume`` returns the voxels as ``array[k, j, i]``
(k slowest), the order of :class:`~RobotSlicer.Logic.io.Volume`, so arrays pass unchanged and only the geometry is
converted. Markups control points and model points are RAS rows, converted point by point.
"""

from __future__ import annotations

import numpy as np

from ..Logic.cloud import VesselCloud
from ..Logic.io import ImageGeometry, Volume, ras_to_lps


def geometry_from_ijk_to_ras(ijk_to_ras: np.ndarray, size: tuple[int, int, int]) -> ImageGeometry:
    """The LPS :class:`ImageGeometry` of a volume node from its 4 x 4 ``IJKToRAS`` matrix and ``size`` (i, j, k)."""
    m = np.asarray(ijk_to_ras, dtype=np.float64)
    if m.shape != (4, 4) or not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"ijk_to_ras: expected a 4 x 4 affine matrix with last row (0, 0, 0, 1), got {m.tolist()}")
    lps = ras_to_lps(m[:3].T).T  # every column (the i, j, k steps and the origin) is a RAS vector
    spacing = np.linalg.norm(lps[:, :3], axis=0)
    if not (spacing > 0).all():
        raise ValueError(f"ijk_to_ras: a voxel axis has zero length: {m.tolist()}")
    return ImageGeometry(tuple(size), tuple(spacing), tuple(lps[:, 3]), tuple((lps[:, :3] / spacing).ravel()))


def ijk_to_ras_matrix(geometry: ImageGeometry) -> np.ndarray:
    """The 4 x 4 ``IJKToRAS`` matrix of an LPS :class:`ImageGeometry` (the inverse of
    :func:`geometry_from_ijk_to_ras`)."""
    m = np.eye(4)
    m[:3] = ras_to_lps(np.column_stack([geometry.matrix, geometry.origin]).T).T
    return m


def volume_from_mrml(array: np.ndarray, ijk_to_ras: np.ndarray) -> Volume:
    """A library :class:`Volume` (LPS) from a volume node's ``array[k, j, i]`` and ``IJKToRAS`` matrix.

    The array is copied: the MRML array is a view of the node's image data."""
    array = np.array(array)
    if array.ndim != 3:
        raise ValueError(f"array: expected a 3D scalar volume array [k, j, i], got shape {array.shape}")
    return Volume(array, geometry_from_ijk_to_ras(ijk_to_ras, array.shape[::-1]))


def mrml_from_volume(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """``(array[k, j, i], IJKToRAS)`` of a library volume, as ``slicer.util.addVolumeFromArray`` takes them."""
    return volume.array, ijk_to_ras_matrix(volume.geometry)


def cloud_from_model(points_ras: np.ndarray, point_arrays: dict[str, np.ndarray]) -> VesselCloud:
    """A :class:`VesselCloud` (LPS) from a model node's points (RAS, ``slicer.util.arrayFromModelPoints``) and its
    point-data arrays by name; ``radius`` (mm) and ``weights`` become the cloud's fields, the rest is kept."""
    arrays = {name: np.asarray(values) for name, values in point_arrays.items()}
    return VesselCloud(ras_to_lps(points_ras), radius=arrays.pop("radius", None), weights=arrays.pop("weights", None),
                       arrays=arrays)
