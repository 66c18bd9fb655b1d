r"""CT volumes with their geometry: SimpleITK formats, DICOM series and the DIR-Lab COPD raw ``.img``.

Index and world coordinates (ITK convention): a voxel with 0-based index :math:`(i, j, k)` lies at

.. math::  x = o + D \,\mathrm{diag}(s)\, (i, j, k)^T   \qquad (\text{mm, LPS})

with origin :math:`o`, spacing :math:`s` and direction matrix :math:`D` (its columns are the LPS directions of the
i, j, k axes). Arrays are indexed ``array[k, j, i]`` as SimpleITK returns them.

**DIR-Lab COPDGene** volumes are headerless int16 little-endian files of 512 x 512 x Z voxels, i fastest, then j,
then k (the VolView header DIR-Lab ships, ``copd1_eBHCT.img.vvi``, says ``WholeExtent="0 511 0 511 0 120"``,
``FileOrientation="4 2 0"``: the identity permutation, no flip, and unit spacing / zero origin: it carries no
geometry). The landmark files index the same axes, 1-based, as ``x y z`` = ``(i, j, k) + 1``. Orientation, from the
scanner frame of the COPDGene DICOM these volumes were cut from: i runs from patient right to left (+L), j from
anterior to posterior (+P), as in any axial DICOM; k runs from **head to feet** (-S): DIR-Lab slice 1 is the most
cranial (the RobOT authors' mapping from DIR-Lab to the original 0.625 mm scans is ``k_dicom = N - 4 k_dirlab + c``,
and others convert the landmarks with ``z -> Z - z``). Hence direction ``diag(1, 1, -1)``. DIR-Lab gives no origin; we
put the first voxel at ``(0, 0, (Z - 1) * 2.5)`` so the volume spans ``[0, 511 s] x [0, 511 s] x [0, (Z - 1) 2.5]``
mm. The index origin cancels in every landmark distance.

The in-plane spacing of the table is DIR-Lab's published voxel size (three decimals, e.g. 0.645 mm for copd2); the
published initial TREs were computed with it and are reproduced with it. The scanners' exact pixel spacing
(e.g. 0.644531 mm = 165/256) is kept as ``dicom_pixel_spacing`` and selectable; with it copd2, copd5 and copd6 miss
the published mean TRE by 0.01-0.02 mm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk  # noqa: N813 (the library's own spelling)

from ..errors import InputError
from .files import atomic_output, error_message, existing_file, full_suffix

VOLUME_SUFFIXES = (".nrrd", ".nhdr", ".nii", ".nii.gz", ".mha", ".mhd")
VOLUME_WRITE_SUFFIXES = (".nrrd", ".nii", ".nii.gz", ".mha")


@dataclass(frozen=True)
class ImageGeometry:
    """The voxel grid of a volume: ``size`` (i, j, k) voxels, ``spacing`` (mm), ``origin`` (mm, LPS), ``direction``.

    ``direction`` is the 3 x 3 matrix whose columns are the LPS unit vectors of the i, j, k axes (ITK convention);
    it may be any orthonormal matrix, including a rotation of the scanner axes or an axis flip.
    """

    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    direction: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        size = tuple(int(n) for n in self.size)
        spacing = tuple(float(s) for s in np.asarray(self.spacing, dtype=np.float64).reshape(-1))
        origin = tuple(float(o) for o in np.asarray(self.origin, dtype=np.float64).reshape(-1))
        direction = tuple(float(d) for d in np.asarray(self.direction, dtype=np.float64).reshape(-1))
        if len(size) != 3 or min(size) < 1:
            raise InputError(f"size: expected three positive voxel counts, got {self.size}")
        if len(spacing) != 3 or not all(np.isfinite(spacing)) or min(spacing) <= 0:
            raise InputError(f"spacing: expected three positive finite values (mm), got {self.spacing}")
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise InputError(f"origin: expected three finite values (mm), got {self.origin}")
        d = np.reshape(direction, (3, 3)) if len(direction) == 9 else None
        if d is None or not np.allclose(d.T @ d, np.eye(3), atol=1e-5):
            raise InputError(f"direction: expected an orthonormal 3 x 3 matrix, got {self.direction}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "direction", direction)

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 map from index to world offset, :math:`D\\,\\mathrm{diag}(s)`."""
        return np.reshape(self.direction, (3, 3)) * np.asarray(self.spacing)

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        """World points (N, 3) mm LPS of 0-based, possibly fractional, voxel indices (N, 3) ``(i, j, k)``."""
        return np.asarray(index, dtype=np.float64) @ self.matrix.T + np.asarray(self.origin)

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous 0-based voxel indices (N, 3) of world points (N, 3) mm LPS: the inverse of index_to_world."""
        return np.linalg.solve(self.matrix, (np.asarray(points, dtype=np.float64) - np.asarray(self.origin)).T).T

    def apply_to(self, image) -> None:
        """Set this geometry on a SimpleITK image (same size)."""
        image.SetSpacing(self.spacing)
        image.SetOrigin(self.origin)
        image.SetDirection(self.direction)

    @classmethod
    def axis_aligned(cls, grid) -> ImageGeometry:
        """The geometry of any grid with ``size`` (voxels), ``spacing`` (mm) and ``origin`` (mm, LPS) attributes
        and LPS-aligned axes, such as the synthetic engine's ``VolumeGrid`` (identity direction)."""
        return cls(tuple(grid.size), tuple(grid.spacing), tuple(grid.origin))

    @classmethod
    def of(cls, image) -> ImageGeometry:
        """The geometry of a SimpleITK image (or image file reader after ReadImageInformation)."""
        return cls(tuple(image.GetSize()), tuple(image.GetSpacing()), tuple(image.GetOrigin()),
                   tuple(image.GetDirection()))


@dataclass
class Volume:
    """A scalar volume: ``array[k, j, i]`` with its :class:`ImageGeometry` (mm, LPS)."""

    array: np.ndarray
    geometry: ImageGeometry

    def __post_init__(self) -> None:
        if self.array.shape != tuple(reversed(self.geometry.size)):
            raise InputError(f"array: shape {self.array.shape} does not match the geometry size "
                             f"{self.geometry.size} (array is indexed [k, j, i])")

    def to_sitk(self):
        """The volume as a SimpleITK image with its geometry."""
        image = sitk.GetImageFromArray(self.array)
        self.geometry.apply_to(image)
        return image

    @classmethod
    def from_sitk(cls, image, path: Path | None = None, name: str = "path") -> Volume:
        """A Volume from a scalar SimpleITK image (ValueError naming ``path`` for vector or non-3D images)."""
        where = f"{name}: {path}" if path is not None else name
        if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
            raise InputError(f"{where} is not a 3D scalar volume ({image.GetDimension()}D, "
                             f"{image.GetNumberOfComponentsPerPixel()} components per voxel)")
        return cls(sitk.GetArrayFromImage(image), ImageGeometry.of(image))


def read_volume(path: str | os.PathLike, name: str = "path") -> Volume:
    """Read a CT volume: NRRD, NIfTI, MetaImage (``.mha``/``.mhd``) through SimpleITK, or a DICOM series folder.

    Geometry (origin, spacing, direction) comes from the file, in LPS as SimpleITK reports it (NIfTI's RAS is
    converted by ITK). A DIR-Lab ``.img`` has no header: read it with :func:`read_dirlab_image`.

    Parameters
    ----------
    path : str or PathLike
        A volume file (``.nrrd``, ``.nhdr``, ``.nii``, ``.nii.gz``, ``.mha``, ``.mhd``) or a folder of one DICOM
        series.
    name : str
        The argument name that errors about this input give.

    Returns
    -------
    Volume
        ``array[k, j, i]`` (the file's voxel type) and its :class:`ImageGeometry` (mm, LPS).

    Examples
    --------
    A round trip through NRRD keeps voxels and geometry, the axis flip of the direction included:

    >>> import tempfile, pathlib
    >>> geometry = ImageGeometry(size=(4, 3, 2), spacing=(0.625, 0.625, 2.5), origin=(0.0, 0.0, 2.5),
    ...                          direction=(1, 0, 0, 0, 1, 0, 0, 0, -1))
    >>> volume = Volume(np.arange(24, dtype=np.int16).reshape(2, 3, 4), geometry)
    >>> path = write_volume(pathlib.Path(tempfile.mkdtemp()) / "ct.nrrd", volume)
    >>> back = read_volume(path)
    >>> bool((back.array == volume.array).all()), back.geometry.spacing, back.geometry.direction[8]
    (True, (0.625, 0.625, 2.5), -1.0)
    """
    p = Path(path)
    if p.is_dir():
        return _read_dicom_series(p, name)
    p = existing_file(p, name)
    suffix = full_suffix(p)
    if suffix == ".img":
        raise InputError(f"{name}: {p} is a headerless raw volume; read it with read_dirlab_image (DIR-Lab case)")
    if suffix not in VOLUME_SUFFIXES:
        raise InputError(f"{name}: unsupported volume format {suffix!r} (expected one of {VOLUME_SUFFIXES} or a "
                         "DICOM series folder)")
    return Volume.from_sitk(read_image(p, name), p, name)


def read_image(p: Path, name: str):
    """``sitk.ReadImage`` whose failures (empty, truncated, corrupt file) become a ValueError naming the file."""
    try:
        return sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise InputError(f"{name}: cannot read {p}: {error_message(exc)}") from None


def read_volume_geometry(path: str | os.PathLike, name: str = "path") -> ImageGeometry:
    """The geometry of a volume file (header only) or DICOM series folder, as :func:`read_volume` would give it."""
    p = Path(path)
    if p.is_dir():
        return _read_dicom_series(p, name).geometry
    p = existing_file(p, name)
    if full_suffix(p) not in VOLUME_SUFFIXES:
        raise InputError(f"{name}: unsupported volume format {full_suffix(p)!r} (expected one of {VOLUME_SUFFIXES})")
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(p))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise InputError(f"{name}: cannot read {p}: {error_message(exc)}") from None
    if reader.GetDimension() != 3:
        raise InputError(f"{name}: {p} is not a 3D volume ({reader.GetDimension()}D)")
    return ImageGeometry.of(reader)


def _read_dicom_series(folder: Path, name: str) -> Volume:
    series = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder))
    if not series:
        raise InputError(f"{name}: no DICOM series in folder {folder}")
    if len(series) > 1:
        raise InputError(f"{name}: folder {folder} holds {len(series)} DICOM series; give a folder with one")
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), series[0])
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files)
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        raise InputError(f"{name}: cannot read the DICOM series in {folder}: {error_message(exc)}") from None
    return Volume.from_sitk(image, folder, name)


def write_volume(path: str | os.PathLike, volume: Volume) -> Path:
    """Write ``volume`` with its geometry (NRRD: ``space: left-posterior-superior``), atomically: a failed write
    leaves no file. The extension chooses the format (:data:`VOLUME_WRITE_SUFFIXES`); returns the path written
    (see :func:`read_volume` for an example)."""
    target = Path(path)
    if full_suffix(target) not in VOLUME_WRITE_SUFFIXES:
        raise InputError(f"path: cannot write a volume as {full_suffix(target)!r} "
                         f"(expected one of {VOLUME_WRITE_SUFFIXES})")
    with atomic_output(target) as tmp:
        sitk.WriteImage(volume.to_sitk(), str(tmp), True)
    return target


# ------------------------------------------------------------------------------------------------ DIR-Lab
@dataclass(frozen=True)
class DirLabCase:
    """One DIR-Lab COPDGene case: slices Z, voxel size, published initial landmark error (Castillo et al. 2013)."""

    slices: int
    pixel_spacing: float
    dicom_pixel_spacing: float
    initial_tre_mean: float
    initial_tre_std: float
    slice_thickness: float = 2.5


#: DIR-Lab COPDGene case table: 512 x 512 x Z voxels; DIR-Lab's published in-plane voxel size (mm), the scanner's
#: exact pixel spacing (mm), and the published initial mean (sd) TRE of the 300 expert landmark pairs (mm).
DIRLAB_COPD: dict[str, DirLabCase] = {
    "copd1": DirLabCase(121, 0.625, 0.625, 26.33, 11.42),
    "copd2": DirLabCase(102, 0.645, 0.644531, 21.79, 6.46),
    "copd3": DirLabCase(126, 0.652, 0.652344, 12.64, 6.38),
    "copd4": DirLabCase(126, 0.590, 0.589844, 29.58, 12.92),
    "copd5": DirLabCase(131, 0.647, 0.646484, 30.08, 13.34),
    "copd6": DirLabCase(119, 0.633, 0.632812, 28.46, 9.15),
    "copd7": DirLabCase(112, 0.625, 0.625, 21.60, 7.73),
    "copd8": DirLabCase(115, 0.586, 0.585938, 26.46, 13.22),
    "copd9": DirLabCase(116, 0.664, 0.664062, 14.86, 9.80),
    "copd10": DirLabCase(135, 0.742, 0.742188, 21.81, 10.49),
}
DIRLAB_IN_PLANE = 512
DIRLAB_DIRECTION = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0)


def dirlab_geometry(case: str, *, dicom_spacing: bool = False) -> ImageGeometry:
    """The voxel grid of DIR-Lab COPD ``case`` (``"copd1"`` ... ``"copd10"``), oriented as the module explains.

    ``dicom_spacing=True`` uses the scanner's exact pixel spacing instead of DIR-Lab's published three-decimal one.
    """
    key = str(case).lower()
    if key not in DIRLAB_COPD:
        raise InputError(f"case: unknown DIR-Lab COPD case {case!r} (expected one of {', '.join(DIRLAB_COPD)})")
    c = DIRLAB_COPD[key]
    s = c.dicom_pixel_spacing if dicom_spacing else c.pixel_spacing
    return dirlab_like_geometry(c.slices, (s, s, c.slice_thickness))


def dirlab_like_geometry(slices: int, spacing: tuple[float, float, float],
                         in_plane: int = DIRLAB_IN_PLANE) -> ImageGeometry:
    """A DIR-Lab-oriented grid of ``in_plane`` x ``in_plane`` x ``slices`` voxels (slice 1 cranial), for explicit
    geometry of raw volumes outside the case table."""
    return ImageGeometry((in_plane, in_plane, slices), spacing, (0.0, 0.0, (slices - 1) * float(spacing[2])),
                         DIRLAB_DIRECTION)


def read_dirlab_image(path: str | os.PathLike, case: str | None = None, *, geometry: ImageGeometry | None = None,
                      name: str = "path") -> Volume:
    """Read a DIR-Lab COPD raw ``.img`` (int16 little-endian, i fastest) with the geometry of ``case`` or ``geometry``.

    A file whose size is not ``2 * 512 * 512 * Z`` bytes for the case raises a ValueError naming the file.
    """
    p = existing_file(path, name)
    if (case is None) == (geometry is None):
        raise InputError(f"{name}: give exactly one of case (a DIR-Lab case name) or geometry for {p}")
    grid = dirlab_geometry(case) if geometry is None else geometry
    nx, ny, nz = grid.size
    expected = 2 * nx * ny * nz
    actual = p.stat().st_size
    if actual != expected:
        raise InputError(f"{name}: {p} has {actual} bytes, but a {nx} x {ny} x {nz} int16 volume needs {expected}")
    array = np.fromfile(p, dtype="<i2").reshape(nz, ny, nx)
    return Volume(array.astype(np.int16, copy=False), grid)

