r"""The spline S-RobOT models of paper Sec. 3.1: kernel interpolation of a weighted matching.

- :func:`fit_spline` -- Eq. ``spline``, Nadaraya--Watson interpolation with a (multi-)Gaussian kernel.
- :func:`fit_anisotropic_spline` -- the paper's vessel-preserving post-processing spline (Suppl.: anisotropic
  kernels elongated along the local vessel direction).
- :class:`SampledTransform` -- a spline evaluated on a regular grid and interpolated trilinearly, for dense fields.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ..arrays import (
    as_tensor,
    check_non_negative,
    check_points,
    check_positive,
    check_weights,
    parallel_map,
    reference_tensor,
)
from ..errors import InputError
from ..kernels import LUNG_KERNEL, MultiGaussianKernel, nadaraya_watson, vessel_covariances
from .base import Transform
from .grids import Grid, sample, splat

#: Truncation (kernel widths) of the Gaussian filters of :meth:`SplineTransform.sampled`, without and with a prior.
SAMPLED_TRUNCATION = 10.0
SAMPLED_TRUNCATION_PRIOR = 5.0


class SplineTransform(Transform):
    r"""Nadaraya--Watson spline of Eq. ``spline``::

        phi(x) = x + sum_i w_i k(x_i, x) v_i / sum_i w_i k(x_i, x)

    ``control_points`` x_i (mm), ``displacements`` v_i (mm), ``weights`` w_i, ``kernel`` k. Where the kernel mass
    ``sum_i w_i k(x_i, x)`` underflows (points farther than about 10 kernel widths from every weighted control
    point), the displacement is zero: such points are left in place.
    """

    def __init__(self, control_points: torch.Tensor, displacements: torch.Tensor, weights: torch.Tensor,
                 kernel: MultiGaussianKernel, backend: str = "auto") -> None:
        self.control_points = control_points.detach()
        self.displacements = displacements.detach()
        self.weights = weights.detach()
        self.kernel = kernel
        self.backend = backend

    def _device_dtype(self, points: Any) -> tuple[torch.device, torch.dtype]:
        return self.control_points.device, self.control_points.dtype

    def displacement(self, points: torch.Tensor) -> torch.Tensor:
        """``phi(x) - x`` at (N, 3) points (mm)."""
        c = self.control_points
        values = torch.cat([self.weights[:, None] * self.displacements, self.weights[:, None]], dim=1)
        sums = self.kernel.weighted_sum(points.to(c.device, c.dtype), c, values, self.backend)
        mass = sums[:, 3:]
        tiny = torch.finfo(c.dtype).tiny * 1e3
        return torch.where(mass > tiny, sums[:, :3] / mass.clamp_min(tiny), torch.zeros_like(sums[:, :3]))

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        return points + self.displacement(points).to(points.dtype)

    def parameters(self) -> dict:
        return {"type": "spline", "kernel": self.kernel.describe(), "n_control_points": int(self.weights.shape[0])}

    def _masses(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The control points (float64, CPU) and their masses ``(w_i v_i, w_i)``, (M, 4)."""
        c = self.control_points.detach().cpu().double()
        values = torch.cat([self.weights[:, None] * self.displacements, self.weights[:, None]], dim=1)
        return c, values.detach().cpu().double()

    def sampled(self, resolution: float = 0.5, margin: float = 2.0, prior: float = 0.0) -> SampledTransform:
        r"""This spline as a :class:`SampledTransform`, for dense grids (fields, Jacobians); ``prior``: the mass of its
        zero-displacement prior as a fraction of the median kernel mass ``den`` at the control points (0: none), so
        that the displacement fades to zero where the kernel mass falls well below its typical value on the tree.

        The numerator and denominator of Eq. ``spline`` are Gaussian convolutions of the control points' masses
        ``(w_i v_i, w_i)``: for each kernel scale ``sigma_s`` they are splatted (trilinear) on a grid of spacing
        ``resolution * sigma_s`` over the control points' box plus ``margin * max(sigma)`` mm, filtered by scipy's
        separable Gaussian filter (zero beyond the box, which holds every control point: the sums are complete),
        and interpolated (trilinear) back; points outside the box take the value at the nearest box point. The
        filters are truncated at :data:`SAMPLED_TRUNCATION` kernel widths, so that far from every control point the
        ratio still takes the nearest ones' displacement; with a ``prior`` at :data:`SAMPLED_TRUNCATION_PRIOR`: the
        terms beyond weigh below ``exp(-12.5) = 4e-6`` of a control point's peak, negligible against the prior,
        and the displacement there fades to zero anyway. Splat and
        interpolation blur each scale by about ``resolution^2 / 3`` of its variance (a relative error of that
        order where the displacement varies on the kernel's scale; ``bench/corrections.py`` measures it against
        the exact sums). Cost O(box volume / sigma^3) instead of
        O(N_points x N_controls). :meth:`displacement_on` evaluates the same ratio on the nodes of a given grid
        without the interpolation and with the splat's blur compensated.
        """
        fraction = check_non_negative(prior, "prior")
        truncate = SAMPLED_TRUNCATION_PRIOR if fraction > 0 else SAMPLED_TRUNCATION
        c, values = self._masses()
        pad = margin * max(self.kernel.sigmas)
        low, high = c.min(0).values.numpy() - pad, c.max(0).values.numpy() + pad
        grids = []
        for sigma, a in zip(self.kernel.sigmas, self.kernel.weights, strict=True):
            h = resolution * sigma
            size = np.ceil((high - low) / h).astype(int) + 2
            sums = splat(c, values, Grid.from_shape(low, h, size)).numpy()  # (4, *size)
            scale = a * (2.0 * math.pi * sigma * sigma) ** 1.5 / h**3  # the filters' taps sum to 1
            grids.append((low, h, scale * _smoothed(sums, [sigma / h] * 4, int(truncate * sigma / h + 0.5), 1)))
        out = SampledTransform(grids, low, high)
        if fraction > 0:
            out.prior = fraction * float(np.median(out.sums(c.numpy())[:, 3]))
        return out

    def displacement_on(self, grid: Grid, prior: float = 0.0, resolution: float = 0.5, minor: float = 0.05
                        ) -> torch.Tensor:
        r"""The displacement ``num / (den + prior mass)`` of the sampled spline at the nodes of ``grid``,
        (3, *grid.shape) float32 mm: :meth:`sampled`'s ratio (``prior`` a fraction of the median ``den`` at the
        control points, the same truncations) evaluated on the grid's own nodes instead of interpolated there.

        For each kernel scale ``sigma_s`` the masses ``(w_i v_i, w_i)`` are splatted (trilinear, float32) on the grid
        refined ``m_s = ceil(spacing / (resolution * sigma_s))`` times (spacing ``h_s = spacing / m_s``; the lattice
        is extended by whole cells to hold every control point, so the sums are complete on any grid), or
        ``ceil(spacing / sigma_s)`` times for a minor scale, one whose share ``a_s sigma_s^3 / sum_t a_t sigma_t^3``
        of the kernel's integral is below ``minor`` (its sampling error weighs that share of the sums), filtered
        along each axis by a normalised sampled Gaussian (zero beyond the lattice, truncated at
        :data:`SAMPLED_TRUNCATION_PRIOR` or :data:`SAMPLED_TRUNCATION` ``sigma_s``) and read every ``m_s``-th
        node. A trilinear splat spreads a point's mass over a variance ``h_s^2 f (1 - f)`` per axis (``f`` its
        offset in the cell), ``h_s^2 / 6`` on average, so the filter's variance is ``sigma_s^2 - h_s^2 / 6``
        (floored at ``h_s^2 / 4``): the sums carry the kernel's variance on average, and the nodes carry no
        interpolation error. The prior's ``den`` at the control points is the trilinear interpolation of ``den``
        splatted on the unrefined lattice and filtered at variance ``sigma_s^2 - spacing^2 / 3`` (splat and
        interpolation add ``spacing^2 / 6`` each; floored at ``spacing^2 / 4``).

        ``bench/corrections.py`` measures the error against the exact kernel sums (with the exact ``den`` for the
        prior) on real corrections, beside :meth:`sampled` interpolated at the same nodes.
        """
        fraction = check_non_negative(prior, "prior")
        resolution = check_positive(resolution, "resolution")
        truncate = SAMPLED_TRUNCATION_PRIOR if fraction > 0 else SAMPLED_TRUNCATION
        c, values = self._masses()
        spacing = grid.spacing
        integral = sum(a * sigma**3 for sigma, a in zip(self.kernel.sigmas, self.kernel.weights, strict=True))
        # the lattice extended by whole grid cells to hold every control point with a cell to spare
        cp = c.numpy()
        below = np.maximum(np.ceil((grid.origin - cp.min(0)) / spacing).astype(int) + 1, 0)
        top = grid.origin + spacing * (np.asarray(grid.shape) - 1)
        above = np.maximum(np.ceil((cp.max(0) - top) / spacing).astype(int) + 1, 0)
        shape = np.asarray(grid.shape) + below + above
        origin = grid.origin - spacing * below
        crop = tuple(slice(int(b), int(b) + n) for b, n in zip(below, grid.shape, strict=True))
        splats: dict[int, np.ndarray] = {}  # the masses splatted on the lattice refined m times, by m

        def splatted(m: int) -> np.ndarray:
            if m not in splats:
                fine = Grid.from_shape(origin, spacing / m, (shape - 1) * m + 1)
                splats[m] = splat(c.float(), values.float(), fine).numpy()
            return splats[m]

        total = np.zeros((4, *grid.shape), dtype=np.float32)
        coarse = Grid.from_shape(origin, spacing, shape)
        den_c = np.zeros(len(cp))
        for sigma, a in zip(self.kernel.sigmas, self.kernel.weights, strict=True):
            step = 1.0 if a * sigma**3 < minor * integral else resolution  # the scale's largest h / sigma
            m = max(1, math.ceil(spacing / (step * sigma) - 1e-9))
            h = spacing / m
            sums = splatted(m)
            scale = a * (2.0 * math.pi * sigma * sigma) ** 1.5
            width = math.sqrt(max(sigma * sigma - h * h / 6.0, h * h / 4.0)) / h
            smoothed = _smoothed(sums, [width] * 4, int(truncate * sigma / h + 0.5), m)
            total += scale / h**3 * smoothed[(slice(None), *crop)]
            if fraction > 0:  # den at the control points for the prior, from the unrefined lattice
                width = math.sqrt(max(sigma * sigma - spacing * spacing / 3.0, spacing * spacing / 4.0)) / spacing
                den = _smoothed(splatted(1)[3:], [width], int(truncate * sigma / spacing + 0.5), 1)
                den_c += scale / spacing**3 * sample(torch.from_numpy(den), coarse, c.float()).numpy()[:, 0]
        den = total[3] + fraction * float(np.median(den_c))
        tiny = np.finfo(np.float32).tiny
        disp = np.where(den > tiny, total[:3] / np.maximum(den, tiny), 0.0).astype(np.float32)
        return torch.from_numpy(disp)


def _smoothed(sums: np.ndarray, widths: list[float], radius: int, stride: int) -> np.ndarray:
    """Channel ``k`` of ``sums`` (K, *shape) convolved along each axis with the normalised sampled Gaussian of
    ``widths[k]`` nodes, ``2 radius + 1`` taps, zero beyond the array, keeping every ``stride``-th node along each
    axis (from the first: decimated after each axis, so the later axes filter the reduced array). scipy's filters
    release the GIL: the channels run on the torch threads."""
    from scipy.ndimage import gaussian_filter1d

    keep = slice(None, None, stride)

    def channel(k: int) -> np.ndarray:
        out = sums[k]
        for axis in range(3):
            out = gaussian_filter1d(out, widths[k], axis=axis, mode="constant", radius=max(radius, 1))
            if stride > 1:
                out = np.ascontiguousarray(out[(slice(None),) * axis + (keep,)])
        return out

    return np.stack(parallel_map(channel, range(sums.shape[0])))


class SampledTransform(Transform):
    """``phi(x) = x + num(x) / (den(x) + prior)`` from the sampled kernel sums of :meth:`SplineTransform.sampled`
    (trilinear between grid nodes; zero displacement where the kernel mass is zero). Defined on the box it was
    sampled for; points outside it take the value at the nearest box point.

    ``prior`` >= 0 is the mass of a zero-displacement observation present everywhere (0: the plain
    Nadaraya--Watson ratio): where the control points' kernel mass ``den`` is large against it the displacement is
    unchanged, where it is small (far from every control point) the displacement fades smoothly to zero instead of
    taking the value of the closest control point, whose jumps between distant control points can fold the map.
    """

    def __init__(self, grids: list[tuple[np.ndarray, float, np.ndarray]], low: np.ndarray, high: np.ndarray,
                 prior: float = 0.0) -> None:
        self.grids, self.low, self.high = grids, low, high
        self.prior = check_non_negative(prior, "prior")

    def sums(self, points: np.ndarray) -> np.ndarray:
        """The interpolated kernel sums ``(num, den)``, (N, 4), at (N, 3) points (mm)."""
        from scipy.ndimage import map_coordinates

        x = np.clip(points, self.low, self.high)
        coords = [((x - origin) / h).T for origin, h, _ in self.grids]

        def channel(k: int) -> np.ndarray:
            return sum(map_coordinates(grid[k], c, order=1, mode="nearest")
                       for c, (_, _, grid) in zip(coords, self.grids, strict=True))

        return np.stack(parallel_map(channel, range(self.grids[0][2].shape[0])), axis=1)  # scipy releases the GIL

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        sums = self.sums(points.detach().cpu().double().numpy())
        mass = sums[:, 3:] + self.prior
        disp = np.where(mass > 1e-300, sums[:, :3] / np.maximum(mass, 1e-300), 0.0)
        return points + torch.as_tensor(disp, dtype=points.dtype, device=points.device)

    def parameters(self) -> dict:
        return {"type": "sampled spline", "prior_mass": self.prior,
                "grids": [{"spacing_mm": h, "size": list(g.shape[1:])} for _, h, g in self.grids]}


def fit_spline(x: Any, v: Any, w: Any = None, *, kernel: MultiGaussianKernel = LUNG_KERNEL,
               backend: str = "auto") -> SplineTransform:
    r"""Spline S-RobOT (Eq. ``spline``) on the matching ``(x_i, v_i, w_i)``::

        phi(x) = x + sum_i w_i k(x_i, x) v_i / sum_i w_i k(x_i, x)

    Parameters
    ----------
    x : (N, 3) array or tensor
        Moving points (mm), the spline's control points.
    v : (N, 3) array or tensor
        Their displacements (mm).
    w : (N,) optional
        Non-negative weights (default 1), normalised to a maximum of 1.
    kernel : MultiGaussianKernel
        ``k``; default the paper's lung kernel (sigmas 3, 6, 9 mm; weights 0.2, 0.3, 0.5).
    backend : str
        Kernel-sum backend (``auto``, ``keops``, ``torch``, ``truncated``).

    Returns
    -------
    SplineTransform
        phi, exact at every point; ``.sampled()`` gives its grid stand-in for dense fields.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(0.0, 60.0, (400, 3))
    >>> phi = fit_spline(x, np.tile([0.0, 0.0, 2.0], (400, 1)))  # every point 2 mm superior
    >>> np.round(phi.transform_points(np.array([[30.0, 30.0, 30.0]])), 6).tolist()
    [[30.0, 30.0, 32.0]]
    """
    device, dtype = reference_tensor(x)
    xt = check_points(as_tensor(x, "x", device, dtype), "x", dim=3)
    vt = check_points(as_tensor(v, "v", device, dtype), "v", dim=3)
    if vt.shape[0] != xt.shape[0]:
        raise InputError(f"v: expected {xt.shape[0]} displacements (one per point), got {vt.shape[0]}")
    wt = torch.ones(xt.shape[0], dtype=dtype, device=device) if w is None else check_weights(
        as_tensor(w, "w", device, dtype), "w", xt.shape[0]
    )
    return SplineTransform(xt, vt, wt / wt.max(), kernel, backend)


class AnisotropicSplineTransform(Transform):
    r"""Nadaraya--Watson spline with the vessel-preserving anisotropic kernel (Suppl. A.2 step 2.7)::

        phi(x) = x + sum_i w_i k_{Sigma_i}(x_i, x) v_i / sum_i w_i k_{Sigma_i}(x_i, x),
        k_{Sigma}(x_i, x) = exp(-(x - x_i)^T Sigma^{-1} (x - x_i) / 2)

    ``covariances`` Sigma_i (N, 3, 3) mm^2: elongated along the vessel through x_i, so that points of one vessel
    move together. Sums are pruned and normalised as in :func:`~RobotSlicer.Logic.kernels.nadaraya_watson` (far
    from every centre, a point takes the displacement of its closest centre in the Mahalanobis sense).
    """

    def __init__(self, centers: np.ndarray, displacements: np.ndarray, weights: np.ndarray,
                 covariances: np.ndarray, s_local: float) -> None:
        self.centers = np.asarray(centers, dtype=np.float64)
        self.values = np.concatenate([weights[:, None] * displacements, weights[:, None]], axis=1)
        self.covariances = np.asarray(covariances, dtype=np.float64)
        self.s_local = float(s_local)

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        sums = nadaraya_watson(points.detach().cpu().double().numpy(), self.centers, self.values, self.covariances)
        disp = sums[:, :3] / np.maximum(sums[:, 3:], np.finfo(np.float64).tiny)
        return points + torch.as_tensor(disp, dtype=points.dtype, device=points.device)

    def stand_in(self, sigma: float = 3.0) -> SplineTransform:
        r"""The isotropic Nadaraya--Watson spline of width ``sigma`` mm through this spline's exact displacements at
        its own centres (weights ``w_i``), what dense grids sample instead of this spline.

        The exact sum costs every centre for every voxel far from the tree (where the normalised kernels are all
        small), minutes for a 60k-centre lung on a 4 mm field grid. At the centres the stand-in is the exact
        displacement smoothed over ``sigma``; between vessels it interpolates isotropically instead of along the
        vessels.
        """
        sums = nadaraya_watson(self.centers, self.centers, self.values, self.covariances)
        disp = sums[:, :3] / np.maximum(sums[:, 3:], np.finfo(np.float64).tiny)
        return SplineTransform(torch.as_tensor(self.centers), torch.as_tensor(disp),
                               torch.as_tensor(self.values[:, 3]), MultiGaussianKernel([sigma]))

    def sampled(self, sigma: float = 3.0, prior: float = 0.0) -> SampledTransform:
        """A sampled stand-in for dense grids (fields, Jacobians): :meth:`stand_in` sampled as
        :meth:`SplineTransform.sampled` (with its zero-displacement ``prior``)."""
        return self.stand_in(sigma).sampled(prior=prior)

    def displacement_on(self, grid: Grid, prior: float = 0.0, sigma: float = 3.0) -> torch.Tensor:
        """:meth:`stand_in`'s sampled displacement at the nodes of ``grid`` (:meth:`SplineTransform.displacement_on`,
        with its zero-displacement ``prior``), (3, *grid.shape) float32 mm."""
        return self.stand_in(sigma).displacement_on(grid, prior=prior)

    def parameters(self) -> dict:
        return {"type": "anisotropic spline", "kernel": "vessel-preserving (Suppl. A.2 step 2)",
                "s_local_mm": self.s_local, "n_control_points": int(self.centers.shape[0])}


def fit_anisotropic_spline(x: Any, v: Any, w: Any = None, *, s_local: float = 8.0, n_windows: int = 2000,
                           window_sigma: float = 2.0, eigenvalue_min: float = 0.2,
                           seed: int = 0, n_centres: int | None = None) -> AnisotropicSplineTransform:
    """Vessel-preserving smoothing of a matching ``(x_i, v_i, w_i)`` (D-RobOT post-processing, ``s_local = 8`` mm).

    The kernel covariances (two passes of local covariance windows, eigenvalue floor, scale ``s_local``; see
    :func:`~RobotSlicer.Logic.kernels.vessel_covariances`) are estimated at ``n_windows`` seeded moving points;
    every matched point takes the covariance of its nearest window centre (cKDTree). ``n_centres``: the spline's
    centres are a seeded subset of that many matched points (None: all); its cost per evaluated point grows with
    the number of centres within a few kernel widths.
    """
    from scipy.spatial import cKDTree

    xt = check_points(as_tensor(x, "x", torch.device("cpu"), torch.float64), "x", dim=3).numpy()
    vt = check_points(as_tensor(v, "v", torch.device("cpu"), torch.float64), "v", dim=3).numpy()
    if vt.shape != xt.shape:
        raise InputError(f"v: expected {xt.shape[0]} displacements (one per point), got {vt.shape[0]}")
    wt = np.ones(len(xt)) if w is None else check_weights(
        as_tensor(w, "w", torch.device("cpu"), torch.float64), "w", len(xt)).numpy()
    if int(n_windows) < 1:
        raise InputError(f"n_windows: must be >= 1, got {n_windows}")
    pick = np.random.default_rng(seed).choice(len(xt), size=min(int(n_windows), len(xt)), replace=False)
    sigma = vessel_covariances(xt, xt[pick], wt, s_local=s_local, eigenvalue_min=eigenvalue_min,
                               window_sigma=window_sigma)
    keep = np.arange(len(xt))
    if n_centres is not None:
        if isinstance(n_centres, bool) or int(n_centres) < 1:
            raise InputError(f"n_centres: must be an integer >= 1 or None, got {n_centres!r}")
        if int(n_centres) < len(xt):
            keep = np.sort(np.random.default_rng(seed + 1).choice(len(xt), size=int(n_centres), replace=False))
    nearest = cKDTree(xt[pick]).query(xt[keep])[1]
    return AnisotropicSplineTransform(xt[keep], vt[keep], wt[keep] / wt.max(), sigma[nearest], s_local)

