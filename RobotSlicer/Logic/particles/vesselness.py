r"""Multiscale Hessian vesselness for bright tubes (Frangi et al., MICCAI 1998) on anisotropic voxel grids.

At scale :math:`\sigma` (mm) the image is filtered with Gaussian derivatives of standard deviation
:math:`\sigma_a = \max(\sigma, \rho\, h_a)` along each array axis ``a`` of spacing :math:`h_a` (mm); the floor
:math:`\rho h_a` (``min_voxels``) keeps the sampled derivative kernels meaningful on 2.5 mm slices. Derivatives are
scale-normalised per axis (Lindeberg's :math:`\gamma = 1`, i.e. :math:`\sigma^2` for second derivatives):

.. math::  \hat H_{ab} = \sigma_a \sigma_b\, \partial_a \partial_b (G_\sigma * I), \qquad
           \hat g_a = \sigma_a\, \partial_a (G_\sigma * I)

(HU). With the eigenvalues ordered :math:`|\lambda_1| \le |\lambda_2| \le |\lambda_3|`, a bright tube has
:math:`\lambda_1 \approx 0`, :math:`\lambda_2, \lambda_3 \ll 0`, and Frangi's vesselness is

.. math::  V = \big(1 - e^{-R_A^2 / 2\alpha^2}\big)\, e^{-R_B^2 / 2\beta^2}\, \big(1 - e^{-S^2 / 2c^2}\big),
           \quad R_A = \frac{|\lambda_2|}{|\lambda_3|},\ R_B = \frac{|\lambda_1|}{\sqrt{|\lambda_2 \lambda_3|}},\
           S = \|\hat H\|_F

(0 unless :math:`\lambda_2, \lambda_3 < 0`). The scale of a voxel is chosen by the maximum of the normalised
cross-section strength :math:`-(\lambda_2 + \lambda_3) / 2` over the scales where the voxel is tubular (``V >
min_vesselness``): unlike ``V``, whose structure term saturates, it has a sharp maximum, whose position
:mod:`.centerlines` turns into a radius. All filtering uses :func:`scipy.ndimage.gaussian_filter1d`; the volume is
float32, and only the voxels of a candidate mask are decomposed. The large scales are filtered on the image
pooled over 2 x 2 voxels along the axes where their deviation spans at least :data:`POOL_SIGMA_VOXELS` pooled voxels
(the pooling is a blur of variance :math:`h_a^2 / 4` that the filter completes to :math:`\sigma_a^2`), and their
derivatives are interpolated (trilinear) back at the fine voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, map_coordinates

#: A scale is computed on the image pooled 2 x 2 along the axes where its filter deviation is at least this many
#: coarse voxels (at 0.625 mm in-plane: the scales from 1.9 mm on), which cuts their cost by about 8.
POOL_SIGMA_VOXELS = 1.5
#: (a, b) array-axis pairs of the six Hessian components, in the order stored.
HESSIAN_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def filter_sigmas(sigma: float | np.ndarray, spacing: np.ndarray, min_voxels: float) -> np.ndarray:
    """Per-array-axis filter deviations (mm) :math:`\\max(\\sigma, \\rho h_a)`, shape ``(..., 3)`` for scales of
    shape ``(...)``; ``spacing`` in array-axis order."""
    floor = float(min_voxels) * np.asarray(spacing, dtype=np.float64)
    return np.maximum(np.asarray(sigma, dtype=np.float64)[..., None], floor)


def gaussian_derivatives(image: np.ndarray, sigmas_mm: np.ndarray, spacing: np.ndarray, truncate: float = 4.0,
                         normalise_mm: np.ndarray | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Scale-normalised gradient (3 arrays) and Hessian (6 arrays, :data:`HESSIAN_PAIRS` order) of ``image``
    (module equation), float32.

    The separable filters share their passes: three along axis 0, six along axis 1, nine along axis 2.
    ``sigmas_mm`` and ``spacing`` are in array-axis order (k, j, i); ``normalise_mm`` (default ``sigmas_mm``) are
    the :math:`\\sigma_a` of the normalisation, the total scale when the image was blurred before.
    """
    sv = np.asarray(sigmas_mm, dtype=np.float64) / np.asarray(spacing, dtype=np.float64)  # voxels
    norm = sv if normalise_mm is None else np.asarray(normalise_mm, dtype=np.float64) / np.asarray(spacing)

    def d(a: np.ndarray, axis: int, order: int) -> np.ndarray:
        out = gaussian_filter1d(a, sv[axis], axis=axis, order=order, truncate=truncate, mode="nearest")
        if order:
            out *= np.float32(norm[axis] ** order)  # sigma_a^n d^n/dx_a^n, in voxel units = mm units
        return out

    first = {o: d(image, 0, o) for o in (0, 1, 2)}
    second = {(o0, o1): d(first[o0], 1, o1) for o0 in (0, 1, 2) for o1 in (0, 1, 2) if o0 + o1 <= 2}
    del first
    # (output, axis-0 order, axis-1 order, axis-2 order); each intermediate is freed after its last use
    plan = [(("g", 0), 1, 0, 0), (("h", 2), 1, 0, 1), (("g", 1), 0, 1, 0), (("h", 4), 0, 1, 1), (("g", 2), 0, 0, 1),
            (("h", 5), 0, 0, 2), (("h", 0), 2, 0, 0), (("h", 1), 1, 1, 0), (("h", 3), 0, 2, 0)]
    last = {(o0, o1): step for step, (_, o0, o1, _) in enumerate(plan)}
    out: dict[tuple[str, int], np.ndarray] = {}
    for step, (key, o0, o1, o2) in enumerate(plan):
        out[key] = d(second[o0, o1], 2, o2)
        if last[o0, o1] == step:
            del second[o0, o1]
    return [out["g", a] for a in range(3)], [out["h", c] for c in range(6)]


def gather(components: list[np.ndarray], flat: np.ndarray) -> np.ndarray:
    """The values (N, C) of C component volumes at the flat voxel indices ``flat`` (N,)."""
    out = np.empty((flat.size, len(components)), dtype=components[0].dtype)
    for c, volume in enumerate(components):
        out[:, c] = volume.ravel()[flat]
    return out


def pooled(image: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """Means of blocks of ``factors`` (1 or 2 per axis) voxels, float32; the image is padded with its edge values to
    a multiple of the block. Block ``m`` is centred on fine index ``f m + (f - 1) / 2``."""
    padded = np.pad(image, [(0, (-n) % int(f)) for n, f in zip(image.shape, factors, strict=True)], mode="edge")
    shape = [d for n, f in zip(padded.shape, factors, strict=True) for d in (n // int(f), int(f))]
    return padded.reshape(shape).mean(axis=(1, 3, 5), dtype=np.float32)


def interpolate(components: list[np.ndarray], where: np.ndarray) -> np.ndarray:
    """Trilinear values (N, C) of C component volumes at the continuous array indices ``where`` (3, N)."""
    out = np.empty((where.shape[1], len(components)), dtype=np.float32)
    for c, volume in enumerate(components):
        out[:, c] = map_coordinates(volume, where, order=1, mode="nearest")
    return out


def symmetric_matrices(components: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric matrices from their six components (N, 6) in :data:`HESSIAN_PAIRS` order."""
    m = np.empty((components.shape[0], 3, 3), dtype=components.dtype)
    for c, (a, b) in enumerate(HESSIAN_PAIRS):
        m[:, a, b] = m[:, b, a] = components[:, c]
    return m


def sorted_eigen(components: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (N, 3) ordered by increasing magnitude and their unit eigenvectors (N, 3, 3), column k for
    eigenvalue k (array-axis order)."""
    values, vectors = np.linalg.eigh(symmetric_matrices(components))
    order = np.argsort(np.abs(values), axis=1)
    values = np.take_along_axis(values, order, axis=1)
    vectors = np.take_along_axis(vectors, order[:, None, :], axis=2)
    return values, vectors


def frangi(values: np.ndarray, alpha: float, beta: float, c: float) -> np.ndarray:
    """Frangi's bright-tube vesselness (module equation) of eigenvalues (N, 3) sorted by magnitude."""
    l1, l2, l3 = np.abs(values[:, 0]), np.abs(values[:, 1]), np.abs(values[:, 2])
    tiny = np.float32(1e-12)
    ra = l2 / np.maximum(l3, tiny)
    rb = l1 / np.sqrt(np.maximum(l2 * l3, tiny))
    s2 = (values**2).sum(axis=1)
    v = (1.0 - np.exp(-ra**2 / (2 * alpha**2))) * np.exp(-rb**2 / (2 * beta**2)) * (1.0 - np.exp(-s2 / (2 * c**2)))
    return np.where((values[:, 1] < 0) & (values[:, 2] < 0), v, 0.0).astype(np.float32)


@dataclass
class ScaleResponses:
    """Per-voxel responses at the selected scale, for the voxels that were tubular at some scale.

    Attributes
    ----------
    index : (N,) int64
        Flat index into the volume.
    scale : (N,) int64
        Index of the selected scale in ``sigmas``.
    strength : (N, S) float32
        Normalised cross-section strength :math:`-(\\lambda_2 + \\lambda_3)/2` (HU) at every scale (0 where not
        tubular), for the interpolation of the maximum.
    vesselness : (N,) float32
        ``V`` at the selected scale.
    gradient, hessian : (N, 3), (N, 6) float32
        Normalised derivatives at the selected scale (array-axis order).
    sigmas : (S,) float64
        The scales (mm).
    """

    index: np.ndarray
    scale: np.ndarray
    strength: np.ndarray
    vesselness: np.ndarray
    gradient: np.ndarray
    hessian: np.ndarray
    sigmas: np.ndarray


def multiscale_vesselness(image: np.ndarray, candidates: np.ndarray, spacing: np.ndarray, sigmas: np.ndarray, *,
                          alpha: float = 0.5, beta: float = 0.5, c: float = 40.0, min_vesselness: float = 0.05,
                          min_voxels: float = 0.8, progress=None) -> ScaleResponses:
    """Frangi vesselness at ``sigmas`` (mm) on the ``candidates`` voxels of ``image`` (float32, background ~ 0).

    ``spacing`` is in array-axis order. A voxel enters the result when ``V >= min_vesselness`` at some scale; its
    scale is the maximum of the cross-section strength over those scales (module docstring).
    """
    flat = np.flatnonzero(candidates.ravel())
    fine_index = np.stack(np.unravel_index(flat, image.shape))  # (3, N)
    n_scales = len(sigmas)
    strength = np.zeros((flat.size, n_scales), dtype=np.float32)
    best = np.full(flat.size, -np.inf, dtype=np.float32)
    scale = np.full(flat.size, -1, dtype=np.int64)
    vessel = np.zeros(flat.size, dtype=np.float32)
    grad = np.zeros((flat.size, 3), dtype=np.float32)
    hess = np.zeros((flat.size, 6), dtype=np.float32)
    spacing = np.asarray(spacing, dtype=np.float64)
    for s, sigma in enumerate(sigmas):
        total = filter_sigmas(sigma, spacing, min_voxels)
        factors = np.where(total >= POOL_SIGMA_VOXELS * 2.0 * spacing, 2, 1)
        if factors.max() > 1:  # a coarse scale: filter the 2 x 2 pooled image (module docstring)
            # pooling two samples is a [1/2, 1/2] blur of variance h^2 / 4: the filter adds the rest
            g, h = gaussian_derivatives(pooled(image, factors), np.sqrt(total**2 - (factors > 1) * spacing**2 / 4),
                                        spacing * factors, normalise_mm=total)
            near = np.ravel_multi_index(tuple(fine_index // factors[:, None]), h[0].shape)
            where = (fine_index - (factors[:, None] - 1) / 2.0) / factors[:, None]
        else:
            g, h = gaussian_derivatives(image, total, spacing)
            near, where = flat, None
        h_c = gather(h, near)  # nearest coarse voxel for the pre-selection; exact on the fine grid
        # cheap pre-selection: a bright tube has a clearly negative normalised trace
        trace = h_c[:, 0] + h_c[:, 3] + h_c[:, 5]
        sel = np.flatnonzero(trace < -0.5 * c)
        if sel.size:
            h_sel = h_c[sel] if where is None else interpolate(h, where[:, sel])
            values = np.linalg.eigvalsh(symmetric_matrices(h_sel))
            values = np.take_along_axis(values, np.argsort(np.abs(values), axis=1), axis=1)
            v = frangi(values, alpha, beta, c)
            tube = v >= min_vesselness
            sel, v, values, h_sel = sel[tube], v[tube], values[tube], h_sel[tube]
            r = -0.5 * (values[:, 1] + values[:, 2])
            strength[sel, s] = r
            better = r > best[sel]
            up = sel[better]
            best[up], scale[up], vessel[up] = r[better], s, v[better]
            hess[up] = h_sel[better]
            grad[up] = gather(g, flat[up]) if where is None else interpolate(g, where[:, up])
        del g, h, h_c
        if progress is not None:
            progress(f"vesselness scale {sigma:.2f} mm")
    keep = scale >= 0
    return ScaleResponses(flat[keep], scale[keep], strength[keep], vessel[keep], grad[keep], hess[keep],
                          np.asarray(sigmas, dtype=np.float64))
