r"""Density alignment of two vessel clouds: a diffeomorphic grid velocity fitted on splatted densities.

Both clouds become densities on a common fixed-space grid: each point's mass (radius-proportional, normalised to
sum 1 per cloud) is splatted trilinearly (differentiable in the point positions) and the grid is smoothed by a
Gaussian of width ``sigma`` mm::

    D_f = G_sigma * sum_j beta_j delta_{y_j},        D_m(phi) = G_sigma * sum_i alpha_i delta_{phi(x_i)}

``D_m`` is the push-forward of the moving measure, so mass is conserved however the lung expands (no Jacobian
factor is needed). The map is ``phi = exp(v) o A``: a start ``A`` (the RobOT affine pre-alignment for the
``density`` method; any invertible transform, e.g. D-RobOT's network map after it), then
the exponential of a stationary velocity field ``v`` on a control grid of spacing ``h`` mm, integrated by scaling
and squaring (:func:`~RobotSlicer.Logic.transforms.velocity.exponential`: ``u_0 = v / 2^K``,
``u_{k+1} = u_k + u_k o (id + u_k)``, trilinear interpolation), so ``exp(v)`` is a diffeomorphism whenever
``v / 2^K`` is small against ``h``. The loss is the L1 (or squared L2) difference of the two densities, summed over
the grid and scaled by ``1 / max(D_f)``.

Coarse to fine: each level ``(sigma, h, s, steps)`` adds its own velocity ``v_l = G_s * theta_l`` (``theta_l`` on
the control grid, smoothed by a Gaussian of width ``s`` mm: the regularisation) to the frozen sum of the previous
levels, and runs ``steps`` Adam steps (:class:`~RobotSlicer.Logic.optim.Adam`) of ``lr * h`` mm on ``theta_l``.
Large density blurs and stiff fields first carry the gross motion; fine ones then align individual vessels.

The result is a :class:`~RobotSlicer.Logic.transforms.grids.GridTransform`: ``phi(x) = A x + u(A x)`` with
``u = exp(v) - id`` sampled on the control grid (trilinear inside, border values outside), and its inverse
``phi^{-1} = A^{-1} o exp(-v)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from ..arrays import check_positive, check_weights
from ..errors import InputError
from ..optim import Adam
from ..transforms import Transform, grid_kernels
from ..transforms.grids import Grid, GridTransform, TrilinearSampler, blur, sample, splat
from ..transforms.velocity import exponential


@dataclass(frozen=True)
class DensityLevel:
    """One coarse-to-fine level (mm): density blur ``sigma``, control spacing ``spacing``, velocity smoothing
    ``smoothing`` and the number of Adam ``steps``."""

    sigma: float
    spacing: float
    smoothing: float
    steps: int

    def __post_init__(self) -> None:
        for name in ("sigma", "spacing", "smoothing"):
            check_positive(getattr(self, name), f"density level {name}")
        if isinstance(self.steps, bool) or int(self.steps) < 1:
            raise InputError(f"density level steps: must be an integer >= 1, got {self.steps!r}")


@dataclass(frozen=True)
class DensityOptions:
    """Options of :func:`fit_density` (lengths in mm).

    ``levels``: the coarse-to-fine schedule; ``lr``: Adam's step in units of each level's control spacing;
    ``loss``: ``"l1"`` or ``"l2"``; ``margin``: the grid extends this far beyond both clouds; ``squarings``: K of
    the scaling and squaring; ``voxel``: the density grid's voxel, as a fraction of each level's ``sigma``, and at
    least ``min_voxel`` mm.
    """

    levels: tuple[DensityLevel, ...] = (
        DensityLevel(sigma=8.0, spacing=8.0, smoothing=24.0, steps=60),
        DensityLevel(sigma=5.0, spacing=8.0, smoothing=16.0, steps=60),
        DensityLevel(sigma=3.0, spacing=8.0, smoothing=10.0, steps=60),
        DensityLevel(sigma=2.0, spacing=8.0, smoothing=12.0, steps=60),
        DensityLevel(sigma=1.5, spacing=8.0, smoothing=12.0, steps=60),
    )
    lr: float = 0.05
    loss: str = "l1"
    margin: float = 10.0
    squarings: int = 3
    voxel: float = 0.6
    min_voxel: float = 2.0

    def __post_init__(self) -> None:
        if not self.levels:
            raise InputError("density levels: at least one level is needed")
        levels = tuple(lvl if isinstance(lvl, DensityLevel) else DensityLevel(**lvl) if isinstance(lvl, dict)
                       else DensityLevel(*lvl) for lvl in self.levels)
        object.__setattr__(self, "levels", levels)
        check_positive(self.lr, "density lr")
        check_positive(self.margin, "density margin")
        check_positive(self.voxel, "density voxel")
        check_positive(self.min_voxel, "density min_voxel")
        if self.loss not in ("l1", "l2"):
            raise InputError(f"density loss: expected 'l1' or 'l2', got {self.loss!r}")
        if isinstance(self.squarings, bool) or int(self.squarings) < 0:
            raise InputError(f"density squarings: must be an integer >= 0, got {self.squarings!r}")


# ----------------------------------------------------------------------------------------------- the fit


def _masses(masses: torch.Tensor | None, n: int, name: str, ref: torch.Tensor) -> torch.Tensor:
    """The masses of ``n`` points normalised to sum 1 (None: uniform), checked by
    :func:`~RobotSlicer.Logic.arrays.check_weights`."""
    if masses is None:
        return torch.full((n,), 1.0 / n, dtype=ref.dtype, device=ref.device)
    m = check_weights(torch.as_tensor(masses, dtype=ref.dtype, device=ref.device), name, n)
    return m / m.sum()


def _smoothed(points: torch.Tensor, masses: torch.Tensor, grid: Grid, sigma_voxels: float) -> torch.Tensor:
    """``G_sigma * sum_i m_i delta_{x_i}`` on ``grid`` (``sigma`` in voxels): a density of the module docstring."""
    return blur(splat(points, masses, grid).unsqueeze(0), sigma_voxels).squeeze(0)  # views, in both passes


class _Mismatch(torch.autograd.Function):
    """``sum |s (D - T)|`` (L1) or ``sum (s (D - T))^2`` (L2) of a density ``D`` against a fixed ``T`` at scale
    ``s > 0``, with its gradient in ``D``, ``s sign(D - T)`` or ``2 s^2 (D - T)``, formed with the loss: on CPU in
    one compiled pass (:func:`~RobotSlicer.Logic.transforms.grid_kernels.mismatch`), else from one difference array
    reduced by a norm and turned in place into the gradient, instead of autograd's chain of whole-grid
    temporaries."""

    @staticmethod
    def forward(ctx, density: torch.Tensor, target: torch.Tensor, scale: float, loss: str) -> torch.Tensor:  # noqa: ANN001
        if grid_kernels.usable(tuple(density.shape), density, target) and density.dtype == target.dtype:
            d = density.detach().contiguous()
            gradient = torch.empty_like(d)
            value = grid_kernels.mismatch(d.reshape(-1).numpy(), target.contiguous().reshape(-1).numpy(),
                                          float(scale), loss == "l2", gradient.reshape(-1).numpy())
            ctx.save_for_backward(gradient)
            return torch.tensor(value, dtype=density.dtype)
        difference = torch.sub(density.detach(), target)
        if loss == "l1":
            value = torch.linalg.vector_norm(difference, 1) * scale
            gradient = difference.sign_().mul_(scale)
        else:
            value = torch.linalg.vector_norm(difference, 2).square() * (scale * scale)
            gradient = difference.mul_(2.0 * scale * scale)
        ctx.save_for_backward(gradient)
        return value

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:  # noqa: ANN001
        (gradient,) = ctx.saved_tensors
        return (gradient if float(grad) == 1.0 else gradient * grad), None, None, None


def _mismatch(density: torch.Tensor, target: torch.Tensor, scale: float, loss: str) -> torch.Tensor:
    """The fit's loss, the L1 or squared L2 sum of ``scale (density - target)`` (:class:`_Mismatch`)."""
    return _Mismatch.apply(density, target, float(scale), loss)


def density_mismatch(moved: torch.Tensor, y: torch.Tensor, alpha: torch.Tensor | None = None,
                     beta: torch.Tensor | None = None, *, sigma: float | None = None,
                     options: DensityOptions | None = None) -> float:
    """The fit's loss between the moved points ``phi(x)`` and ``y`` (mm) at blur ``sigma`` (None: the last
    level's), ``sum |D_m(phi) - D_f| / max(D_f)`` (``options.loss``), on a grid over the fixed cloud alone
    (``options.margin`` beyond it, voxel as in the fit): every map of one pair is scored on the same grid, so two
    fits from different starts compare; mass moved off that grid counts as mismatch."""
    opts = options or DensityOptions()
    sigma = opts.levels[-1].sigma if sigma is None else check_positive(sigma, "sigma")
    moved = torch.as_tensor(moved, dtype=torch.float32)
    y = torch.as_tensor(y, dtype=torch.float32)
    a = _masses(alpha, moved.shape[0], "alpha", moved)
    b = _masses(beta, y.shape[0], "beta", y)
    bounds = y.detach().cpu().numpy()
    grid = Grid(bounds.min(0) - opts.margin, bounds.max(0) + opts.margin, max(opts.voxel * sigma, opts.min_voxel))
    with torch.no_grad():
        target = _smoothed(y, b, grid, sigma / grid.spacing)
        return float(_mismatch(_smoothed(moved, a, grid, sigma / grid.spacing), target, 1.0 / float(target.max()),
                               opts.loss))


def fit_density(x: torch.Tensor, y: torch.Tensor, alpha: torch.Tensor | None = None,
                beta: torch.Tensor | None = None, *, start: Transform | None = None,
                options: DensityOptions | None = None, log: list | None = None) -> GridTransform:
    """Fit ``phi = exp(v) o start`` so that the splatted density of ``phi(x)`` matches that of ``y`` (module
    docstring).

    Parameters
    ----------
    x, y : (N, 3), (M, 3) tensors
        Moving and fixed points (mm, LPS).
    alpha, beta : (N,), (M,) tensors, optional
        Non-negative point masses, normalised to sum 1 (None: uniform).
    start : Transform, optional
        The start ``A`` (None: identity): affine or not; ``phi^{-1}`` uses its inverse ``A^{-1}``.
    options : DensityOptions, optional
        The coarse-to-fine levels and the optimiser.
    log : list, optional
        If given, one dict per level is appended (loss at start and end, steps, grid shapes, seconds).

    Returns
    -------
    GridTransform
        ``phi(x) = A x + u(A x)`` with ``u = exp(v) - id`` on the last level's control grid, and its inverse.

    References
    ----------
    Heinrich, "Fast Forward" (MIDL 2025): density alignment of vessel clouds by splatting and smoothing.

    Examples
    --------
    >>> import torch
    >>> _ = torch.manual_seed(0)
    >>> x = torch.rand(2000, 3) * 40.0
    >>> options = DensityOptions(levels=(DensityLevel(sigma=4.0, spacing=8.0, smoothing=12.0, steps=40),))
    >>> phi = fit_density(x, x + torch.tensor([0.0, 0.0, 3.0]), options=options)
    >>> shift = phi.transform_points(x) - x
    >>> bool((shift[:, 2].mean() - 3.0).abs() < 1.0 and shift[:, :2].abs().mean() < 0.5)
    True
    """
    return DensityFit(x, y, alpha, beta, start=start, options=options).run(log=log).transform()


class DensityFit:
    """A coarse-to-fine fit of :func:`fit_density` that can stop between levels and go on: :meth:`run` fits the
    next levels of ``options.levels``, :meth:`moved` is the moving cloud under the map so far and :meth:`transform`
    that map. ``DensityFit(...).run(log=log).transform()`` is :func:`fit_density`; stopping after ``k`` levels and
    going on gives the same map as one run of all levels (each level only reads the velocity summed so far).

    The grids span the box of the started moving cloud ``A(x)`` and ``y``, ``options.margin`` beyond it."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor, alpha: torch.Tensor | None = None,
                 beta: torch.Tensor | None = None, *, start: Transform | None = None,
                 options: DensityOptions | None = None) -> None:
        self.options = opts = options or DensityOptions()
        x = torch.as_tensor(x, dtype=torch.float32)
        y = torch.as_tensor(y, dtype=torch.float32)
        if x.ndim != 2 or x.shape[1] != 3 or y.ndim != 2 or y.shape[1] != 3:
            raise InputError("x, y: expected (N, 3) point arrays")
        self.y, self.start = y, start
        self.alpha = _masses(alpha, x.shape[0], "alpha", x)
        self.beta = _masses(beta, y.shape[0], "beta", y)
        with torch.no_grad():
            self.x0 = x if start is None else start._apply(x.double()).float()
        both = torch.cat([self.x0, y]).detach().cpu().numpy()
        self.low, self.high = both.min(0) - opts.margin, both.max(0) + opts.margin
        self.control: Grid | None = None
        self.velocity: torch.Tensor | None = None
        self.levels_done = 0

    def run(self, levels: int | None = None, log: list | None = None) -> DensityFit:
        """Fits the next ``levels`` levels (None: all that are left; fewer if fewer are left); ``log`` as in
        :func:`fit_density`. Returns ``self``."""
        opts, x0, y, a, b = self.options, self.x0, self.y, self.alpha, self.beta
        end = len(opts.levels) if levels is None else min(len(opts.levels), self.levels_done + int(levels))
        for lvl in opts.levels[self.levels_done:end]:
            t0 = time.perf_counter()
            grid = Grid(self.low, self.high, lvl.spacing)
            frozen = torch.zeros((3, *grid.shape), dtype=torch.float32)
            if self.velocity is not None and self.control is not None:
                with torch.no_grad():  # the previous levels' velocity, resampled on this level's control grid
                    frozen = sample(self.velocity, self.control, grid.nodes(torch.float32, x0.device).reshape(-1, 3)).T
                    frozen = frozen.reshape(3, *grid.shape)
            control = self.control = grid
            dgrid = Grid(self.low, self.high, max(opts.voxel * lvl.sigma, opts.min_voxel))
            sig = lvl.sigma / dgrid.spacing
            with torch.no_grad():
                target = _smoothed(y, b, dgrid, sig)
                scale = 1.0 / float(target.max())
            at_points = TrilinearSampler(control, x0)  # x0 -> u(x0) on this level's control grid
            theta = torch.zeros((3, *control.shape), dtype=torch.float32, requires_grad=True)
            optimizer = Adam(theta, lr=opts.lr * lvl.spacing)
            first = last = math.nan
            for step in range(int(lvl.steps)):
                theta.grad = None
                v = frozen + blur(theta, lvl.smoothing / control.spacing)
                u = exponential(v, control, opts.squarings)
                moved = x0 + at_points(u)
                loss = _mismatch(_smoothed(moved, a, dgrid, sig), target, scale, opts.loss)
                loss.backward()
                optimizer.step()
                last = float(loss.detach())
                if step == 0:
                    first = last
            with torch.no_grad():
                self.velocity = frozen + blur(theta.detach(), lvl.smoothing / control.spacing)
            self.levels_done += 1
            if log is not None:
                log.append({"sigma_mm": lvl.sigma, "spacing_mm": lvl.spacing, "smoothing_mm": lvl.smoothing,
                            "steps": int(lvl.steps), "loss_first": first, "loss_last": last,
                            "density_grid": list(dgrid.shape), "control_grid": list(control.shape),
                            "seconds": time.perf_counter() - t0})
        return self

    def moved(self) -> torch.Tensor:
        """``phi(x)`` (N, 3) float32 mm under the levels fitted so far (``A(x)`` before any)."""
        if self.velocity is None or self.control is None:
            return self.x0.detach()
        with torch.no_grad():
            u = exponential(self.velocity, self.control, self.options.squarings)
            return self.x0 + sample(u, self.control, self.x0)

    def transform(self) -> GridTransform:
        """The map so far: ``phi(x) = A x + u(A x)``, ``u = exp(v) - id`` on the last fitted level's control grid,
        with its inverse ``A^{-1} o exp(-v)``; refused before any level is fitted."""
        if self.velocity is None or self.control is None:
            raise InputError("density fit: no level has been fitted yet")
        with torch.no_grad():
            u = exponential(self.velocity, self.control, self.options.squarings)
            u_inverse = exponential(-self.velocity, self.control, self.options.squarings)
        return GridTransform(self.start, u, self.control, u_inverse)
