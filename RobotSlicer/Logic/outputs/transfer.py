r"""From a fitted transform chain to what users take away: fields, warped volumes, Jacobians, quality (mm, LPS).

Any :class:`~RobotSlicer.Logic.transforms.Transform` ``phi`` (moving/exhale -> fixed/inhale: rigid, affine, spline,
LDDMM, compositions) maps landmarks with ``phi`` and images with ``phi^{-1}``:

- :func:`displacement_field` samples ``u(y) = phi^{-1}(y) - y`` on a fixed-space grid (ITK resampling convention,
  what :func:`~RobotSlicer.Logic.io.write_transform` stores and 3D Slicer loads);
- :func:`warp_volume` resamples the moving CT onto the fixed grid with SimpleITK through that field;
- :func:`jacobian_determinant` is ``det D phi`` on a moving-space grid (central differences of ``phi``); a voxel
  with ``det <= 0`` is folded; :func:`jacobian_volume` is the same map as a float32 volume to write and display,
  :func:`folded_fraction` its share of folded voxels;
- :func:`quality` summarises a transform over a moving region: the smallest Jacobian determinant, the folded
  fraction and the 95th percentile of the inverse-consistency error ``|phi^{-1}(phi(x)) - x|``.

Dense grids are processed by slabs of slices, so a 512 x 512 x 121 grid needs memory for a few slices of points.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk  # noqa: N813 (the library's own spelling)
import torch

from ..arrays import check_non_negative, check_positive
from ..errors import InputError
from ..io import DisplacementField, ImageGeometry, Volume
from ..transforms import AffineTransform, AnisotropicSplineTransform, ComposedTransform, SplineTransform, Transform


def bounding_geometry(points: np.ndarray, spacing: float, margin: float = 10.0) -> ImageGeometry:
    """An axis-aligned LPS grid of isotropic ``spacing`` mm covering ``points`` (N, 3) plus ``margin`` mm."""
    s = check_positive(spacing, "spacing")
    pad = check_non_negative(margin, "margin")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise InputError("points: need at least one finite point to bound")
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    size = tuple(int(n) for n in np.floor((hi - lo) / s).astype(int) + 1)
    return ImageGeometry(size, (s, s, s), tuple(lo))


def resampled_geometry(geometry: ImageGeometry, spacing: float) -> ImageGeometry:
    """The same origin, direction and physical extent as ``geometry`` with isotropic ``spacing`` mm."""
    s = check_positive(spacing, "spacing")
    extent = (np.asarray(geometry.size) - 1) * np.asarray(geometry.spacing)
    size = tuple(int(n) for n in np.ceil(extent / s - 1e-9).astype(int) + 1)
    return ImageGeometry(size, (s, s, s), geometry.origin, geometry.direction)


def _slab_points(geometry: ImageGeometry, k0: int, k1: int) -> np.ndarray:
    """World points (k1 - k0, ny, nx, 3) of the voxel centres of slices ``k0 <= k < k1``."""
    nx, ny, _ = geometry.size
    k, j, i = np.meshgrid(np.arange(k0, k1), np.arange(ny), np.arange(nx), indexing="ij")
    return geometry.index_to_world(np.stack([i, j, k], axis=-1).reshape(-1, 3)).reshape(k1 - k0, ny, nx, 3)


def _map(transform: Transform, points: np.ndarray, inverse: bool = False) -> np.ndarray:
    flat = torch.as_tensor(points.reshape(-1, 3), dtype=torch.float64)
    with torch.no_grad():
        out = transform.inverse_points(flat) if inverse else transform.transform_points(flat)
    return np.asarray(out.detach().cpu(), dtype=np.float64).reshape(points.shape)


def dense_view(transform: Transform) -> Transform:
    """``transform`` with each spline factor replaced by its sampled version (:meth:`SplineTransform.sampled`,
    :meth:`AnisotropicSplineTransform.sampled`):
    what dense grids (fields, Jacobian maps) evaluate, at the cost of a grid convolution instead of a kernel sum
    over every control point for every voxel."""
    parts = transform.transforms if isinstance(transform, ComposedTransform) else [transform]
    dense = [t.sampled() if isinstance(t, SplineTransform | AnisotropicSplineTransform) else t for t in parts]
    return dense[0] if len(dense) == 1 else ComposedTransform(dense)


def _is_linear(transform: Transform) -> bool:
    parts = transform.transforms if isinstance(transform, ComposedTransform) else [transform]
    return all(isinstance(t, AffineTransform | DisplacementField) for t in parts)


def displacement_field(transform: Transform, geometry: ImageGeometry, *, exact: bool | None = None,
                       iterations: int = 50, tolerance: float = 0.01, slab: int = 16) -> DisplacementField:
    r"""Sample ``phi`` as the ITK displacement field ``u(y) = phi^{-1}(y) - y`` on a fixed-space grid.

    ``phi`` maps moving (exhale) points to fixed (inhale) points; the field stores, at every voxel centre ``y`` of
    the fixed ``geometry``, the vector (LPS, mm) to the moving point that lands there: the ITK resampling
    convention, what :func:`~RobotSlicer.Logic.io.write_transform` stores, :func:`warp_volume` resamples with and
    3D Slicer loads as a "from parent" transform. Between voxel centres the field is trilinear; beyond the grid it
    is zero (:class:`~RobotSlicer.Logic.io.DisplacementField`).

    Two ways to get ``phi^{-1}``:

    - ``exact=True``: the transform's own inverse at every voxel centre (closed form for rigid and affine chains;
      otherwise the fixed-point iteration of :meth:`Transform._invert`, which evaluates ``phi`` a few to a hundred
      times per voxel).
    - ``exact=False``: ``phi`` is evaluated once per voxel, as the forward field ``f(x) = phi(x) - x`` on the same
      grid with the splines of the chain sampled (:func:`dense_view`), and ITK's ``InvertDisplacementField``
      inverts it on the grid: the fixed point ``u(y) = -f(y + u(y))`` with trilinear ``f``, until the largest
      residual is below ``tolerance`` mm or after ``iterations`` rounds. The field then carries the trilinear
      interpolation error of ``f`` at the grid spacing, and is unreliable at voxels whose ``phi^{-1}(y)`` falls
      outside the grid (where ``f`` is unknown): the grid should cover the region of interest plus the largest
      displacement.

    Parameters
    ----------
    transform : Transform
        ``phi``, moving -> fixed (mm, LPS): any model or composition.
    geometry : ImageGeometry
        The fixed-space grid (the fixed CT's, or :func:`bounding_geometry` / :func:`resampled_geometry`).
    exact : bool, optional
        As above; None (default): exact for rigid / affine chains, on the grid otherwise.
    iterations : int
        Most rounds of the grid inversion (``exact=False``).
    tolerance : float
        Largest residual (mm) at which the grid inversion stops; its mean tolerance is a tenth of it.
    slab : int
        Slices of the grid evaluated at once (memory for ``slab`` slices of points).

    Returns
    -------
    DisplacementField
        ``geometry`` and the vectors ``u`` (k, j, i, 3), float64, LPS mm.

    Raises
    ------
    InputError
        (a ``ValueError``) if ``tolerance`` is not positive (``exact=False``) or ``u`` is not finite.

    Examples
    --------
    A translation by +4 mm along L is stored as -4 mm at every voxel:

    >>> import numpy as np
    >>> from RobotSlicer.Logic.io import ImageGeometry
    >>> from RobotSlicer.Logic.transforms import AffineTransform
    >>> grid = ImageGeometry((20, 20, 20), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0))
    >>> phi = AffineTransform(np.eye(3), [4.0, 0.0, 0.0])
    >>> displacement_field(phi, grid).vectors[10, 10, 10].tolist()
    [-4.0, 0.0, 0.0]

    On the grid, the inversion is exact except where ``phi^{-1}(y)`` leaves the grid (the first 4 mm along L):

    >>> u = displacement_field(phi, grid, exact=False).vectors
    >>> bool(np.allclose(u[:, :, 2:], [-4.0, 0.0, 0.0], atol=0.01)), bool(np.allclose(u[:, :, 0], [-4.0, 0.0, 0.0]))
    (True, False)
    """
    if exact if exact is not None else _is_linear(transform):
        return DisplacementField.from_inverse(lambda y: _map(transform, y, inverse=True), geometry)
    check_positive(tolerance, "tolerance")
    transform = dense_view(transform)
    nz = geometry.size[2]
    forward = np.empty((*reversed(geometry.size), 3))
    for k0 in range(0, nz, slab):
        x = _slab_points(geometry, k0, min(k0 + slab, nz))
        forward[k0:k0 + slab] = _map(transform, x) - x
    image = sitk.GetImageFromArray(forward, isVector=True)  # the forward field f, not an ITK transform
    geometry.apply_to(image)
    inverse = sitk.InvertDisplacementField(image, maximumNumberOfIterations=int(iterations),
                                           maxErrorToleranceThreshold=float(tolerance),
                                           meanErrorToleranceThreshold=float(tolerance) / 10.0,
                                           enforceBoundaryCondition=False)
    vectors = sitk.GetArrayFromImage(inverse).astype(np.float64)
    return DisplacementField(geometry, vectors)


def warp_volume(moving: Volume, field: DisplacementField, geometry: ImageGeometry | None = None,
                default_value: float = -1024.0, interpolator: int = sitk.sitkLinear) -> Volume:
    """Resample the moving (exhale) volume into fixed space through a displacement field (ITK convention).

    The output voxel at fixed-space point ``y`` (its centre, mm LPS) takes the moving volume at the point
    ``y + u(y)``, which is ``phi^{-1}(y)`` for the field of :func:`displacement_field`::

        warped(y) = moving(y + u(y)) = moving(phi^{-1}(y))

    so the moving content lands where ``phi`` sends it: a translation ``phi(x) = x + t`` moves the image content
    by ``+t``. This is ``sitk.Resample`` with a ``DisplacementFieldTransform`` of the field: ``u`` is interpolated
    linearly between the field's voxel centres and is zero beyond the field's grid; the moving volume is read
    with ``interpolator`` in its own geometry (origin, spacing, direction), and points that fall outside it take
    ``default_value``. The output keeps the moving volume's pixel type.

    Parameters
    ----------
    moving : Volume
        The moving volume (e.g. the exhale CT, HU) with its geometry.
    field : DisplacementField
        ``u(y) = phi^{-1}(y) - y`` on a fixed-space grid (:func:`displacement_field`, or
        :func:`~RobotSlicer.Logic.io.read_transform`).
    geometry : ImageGeometry, optional
        The output grid (e.g. the fixed CT's); None: the field's grid.
    default_value : float
        The value of output voxels whose ``y + u(y)`` lies outside the moving volume (default -1024, air in HU).
    interpolator : int
        A SimpleITK interpolator (default ``sitk.sitkLinear``; ``sitk.sitkNearestNeighbor`` for label maps).

    Returns
    -------
    Volume
        The warped volume on ``geometry`` (array ``[k, j, i]``, the moving volume's dtype).

    Examples
    --------
    A block at L = 10-14 mm, moved by +4 mm along L (2 mm voxels: two voxels to the right):

    >>> import numpy as np
    >>> from RobotSlicer.Logic.io import ImageGeometry, Volume
    >>> from RobotSlicer.Logic.transforms import AffineTransform
    >>> grid = ImageGeometry((20, 20, 20), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0))
    >>> array = np.zeros((20, 20, 20), np.int16)
    >>> array[8:12, 8:12, 5:8] = 100
    >>> field = displacement_field(AffineTransform(np.eye(3), [4.0, 0.0, 0.0]), grid)
    >>> warped = warp_volume(Volume(array, grid), field, default_value=0.0)
    >>> np.flatnonzero(array[10, 10]).tolist(), np.flatnonzero(warped.array[10, 10]).tolist()
    ([5, 6, 7], [7, 8, 9])
    """
    target = geometry or field.geometry
    reference = sitk.Image([int(n) for n in target.size], sitk.sitkUInt8)
    target.apply_to(reference)
    itk = sitk.DisplacementFieldTransform(field.to_sitk_image())
    image = moving.to_sitk()
    warped = sitk.Resample(image, reference, itk, interpolator, float(default_value), image.GetPixelID())
    return Volume(sitk.GetArrayFromImage(warped), target)


def _jacobian_of_map(phi: np.ndarray, geometry: ImageGeometry) -> np.ndarray:
    """``det D phi`` from ``phi`` sampled at voxel centres, ``(nz', ny, nx, 3)``: central differences in index
    space (``numpy.gradient``, one-sided on the faces) divided by ``det(D diag(s))``."""
    d_k, d_j, d_i = np.gradient(phi, axis=(0, 1, 2))
    return np.linalg.det(np.stack([d_i, d_j, d_k], axis=-1)) / float(np.linalg.det(geometry.matrix))


def _check_jacobian_grid(geometry: ImageGeometry) -> None:
    if min(geometry.size) < 2:
        raise InputError(f"geometry: a Jacobian needs at least 2 voxels along each axis, got size {geometry.size}")


def jacobian_determinant(transform: Transform, geometry: ImageGeometry, slab: int = 16) -> np.ndarray:
    r"""``det D phi`` at the voxel centres of a moving-space ``geometry``, array ``[k, j, i]``.

    ``D phi = [d phi / d i, d phi / d j, d phi / d k] (D diag(s))^{-1}``, the index derivatives by second-order
    central differences (one-sided on the grid's faces, ``numpy.gradient``). Computed by slabs of ``slab`` slices
    with one slice of overlap on each side.
    """
    _check_jacobian_grid(geometry)
    if int(slab) < 1:
        raise InputError(f"slab: must be >= 1 slice, got {slab}")
    nz = geometry.size[2]
    out = np.empty(tuple(reversed(geometry.size)))
    for k0 in range(0, nz, slab):
        k1 = min(k0 + slab, nz)
        lo, hi = max(k0 - 1, 0), min(k1 + 1, nz)
        det = _jacobian_of_map(_map(transform, _slab_points(geometry, lo, hi)), geometry)
        out[k0:k1] = det[k0 - lo:k1 - lo]
    return out


def jacobian_volume(transform: Transform, geometry: ImageGeometry, slab: int = 16) -> Volume:
    r"""The Jacobian-determinant map ``det D phi`` as a float32 :class:`~RobotSlicer.Logic.io.Volume` on ``geometry``.

    ``geometry`` is a moving-space (exhale) grid -- the moving CT's, or a coarser :func:`resampled_geometry` of it:
    voxel ``x`` holds the local volume change of the moving tissue under ``phi`` (> 1: it expands from exhale to
    inhale; ``<= 0``: folded, see :func:`folded_fraction`). Values as :func:`jacobian_determinant` (central
    differences of ``phi`` by slabs of ``slab`` slices); write it with :func:`~RobotSlicer.Logic.io.write_volume`
    (NRRD, ``space: left-posterior-superior``) to overlay it on the moving image.
    """
    return Volume(jacobian_determinant(transform, geometry, slab).astype(np.float32), geometry)


def folded_fraction(jacobian: Volume | np.ndarray, mask: np.ndarray | None = None) -> float:
    """Share of the voxels of a Jacobian-determinant map (``[k, j, i]``) with ``det D phi <= 0``: folded voxels.

    ``mask``: an optional boolean array of the same shape (a lung mask) restricting the count.
    """
    det = np.asarray(jacobian.array if isinstance(jacobian, Volume) else jacobian)
    keep = np.ones(det.shape, bool) if mask is None else np.asarray(mask, bool)
    if keep.shape != det.shape:
        raise InputError(f"mask: expected shape {det.shape} (the Jacobian grid, [k, j, i]), got {keep.shape}")
    if not keep.any():
        raise InputError("mask: selects no voxel")
    return float((det[keep] <= 0).mean())


def quality(transform: Transform, region: np.ndarray, spacing: float = 8.0, margin: float = 0.0,
            mask: np.ndarray | None = None) -> dict:
    """Jacobian and inverse-consistency summary of ``transform`` over the moving ``region`` (mm).

    ``region``: (N, 3) moving points whose bounding box (plus ``margin``) is sampled at ``spacing`` mm; ``mask``,
    an optional boolean ``[k, j, i]`` array on that grid, restricts the statistics (a lung mask). Returns
    ``jacobian_min``, ``jacobian_max``, ``folded_fraction`` (voxels with ``det D phi <= 0``),
    ``inverse_consistency_p95_mm`` and ``..._max_mm`` (``|phi^{-1}(phi(x)) - x|`` at the voxel centres), with the
    grid used.
    """
    return quality_and_jacobian(transform, region, spacing, margin, mask)[0]


def quality_and_jacobian(transform: Transform, region: np.ndarray, spacing: float = 8.0, margin: float = 0.0,
                         mask: np.ndarray | None = None) -> tuple[dict, Volume]:
    """:func:`quality` and the Jacobian-determinant map of its grid (``bounding_geometry(region, spacing,
    margin)``) as :func:`jacobian_volume` writes it: the same values, from one evaluation of ``phi`` for both."""
    grid = bounding_geometry(region, spacing, margin)
    _check_jacobian_grid(grid)
    x = _slab_points(grid, 0, grid.size[2])
    phi = _map(transform, x)
    det = _jacobian_of_map(phi, grid)
    keep = np.ones(det.shape, bool) if mask is None else np.asarray(mask, bool)
    if keep.shape != det.shape:
        raise InputError(f"mask: expected shape {det.shape} (the quality grid, [k, j, i]), got {keep.shape}")
    error = np.linalg.norm(_map(transform, phi[keep], inverse=True) - x[keep], axis=1)
    values = det[keep]
    summary = {"jacobian_min": float(values.min()), "jacobian_max": float(values.max()),
               "folded_fraction": folded_fraction(values),
               "inverse_consistency_p95_mm": float(np.percentile(error, 95)),
               "inverse_consistency_max_mm": float(error.max()),
               "grid": {"size": list(grid.size), "spacing_mm": list(grid.spacing), "origin_mm": list(grid.origin),
                        "n_voxels": int(keep.sum()), "coordinate_system": "LPS"}}
    return summary, Volume(det.astype(np.float32), grid)
