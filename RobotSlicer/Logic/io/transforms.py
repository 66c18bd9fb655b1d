r"""Transform files in ITK's resampling convention, as 3D Slicer loads them ("from parent").

A registration gives :math:`\varphi`, moving (exhale) -> fixed (inhale). ITK and Slicer store the *resampling*
transform, fixed -> moving, because that is what resampling the moving image onto the fixed grid evaluates:

- **displacement field**: :math:`u(y) = \varphi^{-1}(y) - y` sampled on the fixed grid, vectors in LPS mm, written as
  ``.h5`` (an ITK ``DisplacementFieldTransform`` through SimpleITK) or as a NRRD vector image (``.nrrd``, ``space:
  left-posterior-superior``, ``kinds: vector domain domain domain``, plus the keys 3D Slicer writes and reads:
  ``intent_code:=1006`` (NIFTI_INTENT_DISPVECT) and ``displacement field type:=resampling``). A NRRD whose
  ``measurement frame`` is not the identity, or whose field type is ``modeling``, is refused with an error.
- **affine**: :math:`\varphi(x) = A x + b` is stored as :math:`T(y) = A^{-1}(y - b)` in an ITK ``AffineTransform``
  (``.tfm``, ``.txt``, ``.h5``, ``.mat``); any linear ITK transform is read back.

So a translation by :math:`+t` is written as :math:`-t`, resampling the moving image with the file moves its content
by :math:`+t`, and :meth:`DisplacementField.transform_points` moves landmarks by :math:`+t`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk  # noqa: N813 (the library's own spelling)
import torch

from ..errors import InputError
from ..transforms import AffineTransform, Transform
from .files import atomic_output, error_message, existing_file, full_suffix, log
from .volumes import ImageGeometry, read_image

FIELD_SUFFIXES = (".h5", ".nrrd")
AFFINE_SUFFIXES = (".tfm", ".txt", ".h5", ".mat")
DISPVECT_INTENT = "1006"


class DisplacementField(Transform):
    r"""A dense transform stored as ITK stores it: :math:`u(y) = \varphi^{-1}(y) - y` on the fixed ``geometry``.

    ``vectors`` is ``(k, j, i, 3)`` float64, LPS mm. Between grid points :math:`u` is trilinear; beyond the grid (more
    than half a voxel outside) it is zero, as ITK's ``DisplacementFieldTransform`` does.
    """

    def __init__(self, geometry: ImageGeometry, vectors: np.ndarray) -> None:
        self.geometry = geometry
        self.vectors = np.asarray(vectors, dtype=np.float64)
        if self.vectors.shape != (*reversed(geometry.size), 3):
            raise InputError(f"vectors: expected shape {(*reversed(geometry.size), 3)} for the grid, "
                             f"got {self.vectors.shape}")
        if not np.isfinite(self.vectors).all():
            raise InputError("vectors: NaN or infinite displacements")

    @classmethod
    def from_inverse(cls, inverse: Callable[[np.ndarray], np.ndarray], geometry: ImageGeometry) -> DisplacementField:
        r"""Sample :math:`u(y) = \varphi^{-1}(y) - y` at every voxel of ``geometry`` from a function ``inverse``
        mapping (N, 3) fixed points to moving points (mm, LPS). It is called once per slice, so a 512 x 512 x 121
        CT grid needs memory for the field and one slice of points only."""
        nx, ny, nz = geometry.size
        j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        vectors = np.empty((nz, ny, nx, 3))
        for k in range(nz):
            y = geometry.index_to_world(np.stack([i, j, np.full_like(i, k)], axis=-1).reshape(-1, 3))
            vectors[k] = (np.asarray(inverse(y), dtype=np.float64) - y).reshape(ny, nx, 3)
        return cls(geometry, vectors)

    def displacement(self, points: np.ndarray) -> np.ndarray:
        """:math:`u` at (N, 3) fixed-space points (mm, LPS), trilinear inside the grid, zero outside."""
        from scipy.ndimage import map_coordinates

        idx = self.geometry.world_to_index(points)
        size = np.asarray(self.geometry.size)
        inside = np.all((idx >= -0.5) & (idx < size - 0.5), axis=1)
        out = np.zeros((len(idx), 3))
        coords = idx[inside][:, ::-1].T  # (k, j, i) order of the array
        for c in range(3):
            out[inside, c] = map_coordinates(self.vectors[..., c], coords, order=1, mode="nearest")
        return out

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        r""":math:`\varphi^{-1}(y) = y + u(y)`: fixed -> moving, what ITK's ``TransformPoint`` computes (exact)."""
        y = points.detach().cpu().double().numpy()
        return torch.as_tensor(y + self.displacement(y), dtype=points.dtype, device=points.device)

    def forward_points(self, points: np.ndarray, iterations: int = 100, tol: float = 1e-6) -> np.ndarray:
        r""":math:`\varphi(x)`: the fixed point :math:`y = x - u(y)` of the stored field (moving -> fixed, mm).

        Converges when :math:`u` is a contraction (:math:`\|\nabla u\| < 1`, a fold-free field). A point with no
        fixed point (its image leaves the grid, where :math:`u` drops to zero) keeps the iterate of smallest residual
        :math:`|y + u(y) - x|`, and a warning counts such points.
        """
        x = np.asarray(points, dtype=np.float64)
        y = x - self.displacement(x)  # the current iterate of every point
        best = y.copy()
        residual = np.linalg.norm(best + self.displacement(best) - x, axis=1)
        todo = np.flatnonzero(residual > tol)
        for _ in range(iterations):
            if todo.size == 0:
                break
            y[todo] = x[todo] - self.displacement(y[todo])
            r = np.linalg.norm(y[todo] + self.displacement(y[todo]) - x[todo], axis=1)
            better = r < residual[todo]
            best[todo[better]], residual[todo[better]] = y[todo[better]], r[better]
            todo = todo[residual[todo] > tol]
        if todo.size:
            log.warning("%d of %d points have no exact preimage in the displacement field (largest residual "
                        "%.3g mm); kept the closest iterate", todo.size, len(x), residual[todo].max())
        return best

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        mapped = self.forward_points(points.detach().cpu().double().numpy())
        return torch.as_tensor(mapped, dtype=points.dtype, device=points.device)

    def parameters(self) -> dict:
        g = self.geometry
        return {"type": "displacement_field", "convention": "ITK resampling u(y) = phi^-1(y) - y, LPS mm",
                "size": list(g.size), "spacing": list(g.spacing), "origin": list(g.origin),
                "direction": list(g.direction)}

    def to_sitk_image(self):
        """The field as a SimpleITK vector image (float64, 3 components) with its geometry."""
        image = sitk.GetImageFromArray(self.vectors, isVector=True)
        self.geometry.apply_to(image)
        return image

    @classmethod
    def from_sitk_image(cls, image, where: str) -> DisplacementField:
        """A field from a 3D SimpleITK image with 3 components per voxel (LPS vectors)."""
        if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 3:
            raise InputError(f"{where} is not a 3D displacement field (dimension {image.GetDimension()}, "
                             f"{image.GetNumberOfComponentsPerPixel()} components per voxel)")
        vectors = sitk.GetArrayFromImage(sitk.Cast(image, sitk.sitkVectorFloat64))
        return cls(ImageGeometry.of(image), vectors)


# -------------------------------------------------------------------------------------------- writing
def write_transform(path: str | os.PathLike, transform: DisplacementField | AffineTransform) -> Path:
    r"""Write a displacement field (``.h5`` / ``.nrrd``) or an affine transform (``.tfm``/``.txt``/``.h5``/``.mat``)
    in ITK's resampling convention (module docstring: the file holds the fixed -> moving map), atomically: a
    failed write leaves no file.

    Parameters
    ----------
    path : str or PathLike
        The target; its extension chooses the format.
    transform : DisplacementField or AffineTransform
        :math:`\varphi`, moving -> fixed, LPS mm.

    Returns
    -------
    Path
        The file written (see :func:`read_transform` for an example).

    Raises
    ------
    InputError
        An extension that cannot hold this kind of transform (a field as ``.tfm``, an affine as ``.nrrd``).
    """
    target = Path(path)
    suffix = full_suffix(target)
    if isinstance(transform, DisplacementField):
        if suffix not in FIELD_SUFFIXES:
            raise InputError(f"path: cannot write a displacement field as {suffix!r} (expected {FIELD_SUFFIXES})")
        with atomic_output(target) as tmp:
            if suffix == ".nrrd":
                image = transform.to_sitk_image()
                image.SetMetaData("intent_code", DISPVECT_INTENT)
                image.SetMetaData("displacement field type", "resampling")
                sitk.WriteImage(image, str(tmp), True)
            else:
                sitk.WriteTransform(sitk.DisplacementFieldTransform(transform.to_sitk_image()), str(tmp))
        return target
    if isinstance(transform, AffineTransform):
        if suffix not in AFFINE_SUFFIXES:
            raise InputError(f"path: cannot write an affine transform as {suffix!r} (expected {AFFINE_SUFFIXES})")
        a = transform.matrix.double().numpy()
        b = transform.translation.double().numpy()
        a_inv = np.linalg.inv(a)
        itk = sitk.AffineTransform(a_inv.ravel().tolist(), (-a_inv @ b).tolist(), (0.0, 0.0, 0.0))
        with atomic_output(target) as tmp:
            sitk.WriteTransform(itk, str(tmp))
        return target
    raise InputError(f"transform: cannot write a {type(transform).__name__} (a DisplacementField or AffineTransform "
                     "is needed; sample other transforms with DisplacementField.from_inverse)")


# -------------------------------------------------------------------------------------------- reading
def read_transform(path: str | os.PathLike, name: str = "transform") -> DisplacementField | AffineTransform:
    r"""Read an ITK transform file or a NRRD displacement field; returns :math:`\varphi` (moving -> fixed).

    ``.nrrd``: a displacement-field vector image. ``.h5``/``.tfm``/``.txt``/``.mat``: a ``DisplacementFieldTransform``
    or any linear ITK transform (read as an :class:`AffineTransform`, inverted from ITK's fixed -> moving sense).

    Parameters
    ----------
    path : str or PathLike
        The transform file.
    name : str
        The argument name that errors about this file give.

    Returns
    -------
    DisplacementField or AffineTransform
        :math:`\varphi`, moving -> fixed, LPS mm: ``transform_points`` maps exhale points to inhale.

    Examples
    --------
    An affine :math:`\varphi` (10 mm to patient left) written as ITK stores it and read back: the file holds the
    inverse (ITK resamples the moving image at :math:`\varphi^{-1}(y)`), the reader returns :math:`\varphi` again:

    >>> import tempfile, pathlib
    >>> phi = AffineTransform(np.eye(3), [10.0, 0.0, 0.0])
    >>> path = write_transform(pathlib.Path(tempfile.mkdtemp()) / "phi.tfm", phi)
    >>> "Parameters: 1 0 0 0 1 0 0 0 1 -10 0 0" in path.read_text()
    True
    >>> read_transform(path).transform_points(np.zeros((1, 3))).tolist()
    [[10.0, 0.0, 0.0]]
    """
    p = existing_file(path, name)
    suffix = full_suffix(p)
    if suffix == ".nrrd":
        return _read_nrrd_field(p, name)
    if suffix not in AFFINE_SUFFIXES:
        raise InputError(f"{name}: unsupported transform format {suffix!r} (expected .nrrd or one of "
                         f"{AFFINE_SUFFIXES})")
    try:
        itk = sitk.ReadTransform(str(p))
    except RuntimeError as exc:
        raise InputError(f"{name}: cannot read {p}: {error_message(exc)}") from None
    itk = _single(itk, p, name)
    if itk.GetName() == "DisplacementFieldTransform":
        field = sitk.DisplacementFieldTransform(itk).GetDisplacementField()
        return DisplacementField.from_sitk_image(field, f"{name}: {p}")
    if itk.GetDimension() != 3 or not itk.IsLinear():
        raise InputError(f"{name}: {p} holds a {itk.GetName()}, expected a displacement field or a linear transform")
    return _affine_from_itk(itk)


def _single(itk: Any, p: Path, name: str) -> Any:
    if itk.GetName() == "CompositeTransform":
        composite = sitk.CompositeTransform(itk)
        if composite.GetNumberOfTransforms() != 1:
            raise InputError(f"{name}: {p} holds {composite.GetNumberOfTransforms()} composed transforms, expected 1")
        return composite.GetNthTransform(0)
    return itk


def _affine_from_itk(itk: Any) -> AffineTransform:
    """phi = T^-1 for a linear ITK (resampling) transform T(y) = M y + c, found from the images of 0 and e_i."""
    c = np.asarray(itk.TransformPoint((0.0, 0.0, 0.0)))
    m = np.stack([np.asarray(itk.TransformPoint(tuple(e))) - c for e in np.eye(3)], axis=1)
    m_inv = np.linalg.inv(m)
    return AffineTransform(m_inv, -m_inv @ c)


def nrrd_header(p: Path) -> dict[str, str]:
    """The fields and ``key:=value`` pairs of a NRRD header (lower-case field names)."""
    with open(p, "rb") as fh:
        raw = fh.read(65536)
    if not raw.startswith(b"NRRD"):
        raise InputError("not a NRRD file (no NRRD magic)")
    fields: dict[str, str] = {}
    for line in raw.split(b"\n\n", 1)[0].decode("latin-1").splitlines()[1:]:
        if line.startswith("#"):
            continue
        if ":=" in line:
            key, value = line.split(":=", 1)
        elif ":" in line:
            key, value = line.split(":", 1)
        else:
            continue
        fields[key.strip().lower()] = value.strip()
    return fields


def _read_nrrd_field(p: Path, name: str) -> DisplacementField:
    try:
        header = nrrd_header(p)
    except ValueError as exc:
        raise InputError(f"{name}: cannot read {p}: {exc}") from None
    frame = header.get("measurement frame")
    if frame is not None:
        rows = [[float(v) for v in vec.split(",")] for vec in re.findall(r"\(([^)]*)\)", frame)]
        if np.asarray(rows).shape != (3, 3) or not np.allclose(rows, np.eye(3)):
            raise InputError(f"{name}: {p} has a measurement frame {frame!r} that is not the identity; "
                             "displacement vectors must be given in the LPS world frame")
    if header.get("displacement field type", "resampling").lower() != "resampling":
        raise InputError(f"{name}: {p} is a {header['displacement field type']!r} displacement field; only "
                         "'resampling' (ITK convention, fixed -> moving) fields are supported")
    field = DisplacementField.from_sitk_image(read_image(p, name), f"{name}: {p}")
    space = header.get("space", "left-posterior-superior").lower()
    if space in ("right-anterior-superior", "ras"):
        field.vectors[..., :2] *= -1.0  # the vectors are expressed in the header's space (measurement frame = I)
    elif space not in ("left-posterior-superior", "lps"):
        raise InputError(f"{name}: {p} has space {header.get('space')!r}; expected left-posterior-superior or "
                         "right-anterior-superior")
    return field
