r"""LDDMM: diffeomorphisms by geodesic shooting of a momentum on control points (paper Suppl. ``sec:suppl_lddmm``).

A deformation is encoded by ``C`` control points ``q`` (mm, LPS) and their momentum ``p`` (mm) at time 0. With the
(multi-)Gaussian kernel ``k`` of the spline model, the Hamiltonian of Eq. ``lddmm_hamiltonian`` is::

    H(q, p) = 1/2 <p, K_q p> = 1/2 sum_ij k(q_i, q_j) <p_i, p_j>

and the geodesic (Eq. ``lddmm_hamiltonian``) is integrated from t = 0 to t = 1::

    dq_i/dt = +dH/dp_i = sum_j k(q_i, q_j) p_j
    dp_i/dt = -dH/dq_i = sum_j sum_s (a_s / sigma_s^2) exp(-|q_i - q_j|^2 / (2 sigma_s^2)) <p_i, p_j> (q_i - q_j)

Any other point ``x`` (a moving point, a landmark, a voxel centre) is carried by the velocity field of the geodesic,
``dx/dt = v_t(x) = sum_j k(x, q_j(t)) p_j(t)``, and ``Morph(p_0, x) = x(1)``: a smooth, invertible map. The inverse
integrates the same system backwards in time, from ``(q(1), p(1), y)`` at t = 1 to t = 0 (Hamiltonian flows are
reversible), up to the error of the integrator.

Every kernel product is a :meth:`~RobotSlicer.Logic.kernels.MultiGaussianKernel.weighted_sum` (KeOps on GPU; on
CPU the truncated sum over spatial blocks for large sums, torch row blocks with a recomputing backward for small
ones: ``backends.choose``); the integrators (Euler, RK4, torchdiffeq's Dormand--Prince ``dopri5``) are plain
torch, so gradients flow from the shot points back to the momentum and the control points (D-RobOT trains through
:func:`shoot`).

:func:`fit_lddmm` solves Eq. ``shooting`` (Eq. ``morph_optimization`` with ``Reg = <p, K p>``) for a RobOT
matching with L-BFGS or Adam (:mod:`~RobotSlicer.Logic.optim`: ``torch.optim``'s algorithms without its import cost).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..arrays import as_tensor, check_points, check_positive, check_weights, reference_tensor
from ..errors import InputError
from ..kernels import LUNG_KERNEL, MultiGaussianKernel
from ..optim import Adam, lbfgs
from . import flow
from .base import Transform

log = logging.getLogger(__name__)

INTEGRATORS = ("euler", "rk4", "dopri5")
OPTIMIZERS = ("lbfgs", "adam")

State = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class Integrator:
    """Time integration of the geodesic over t in [0, 1].

    ``method``: ``"euler"`` (explicit, ``steps`` steps), ``"rk4"`` (classic Runge--Kutta, ``steps`` steps) or
    ``"dopri5"`` (torchdiffeq's adaptive Dormand--Prince 4(5), first step ``1 / steps``, tolerances ``rtol`` and
    ``atol`` in mm).
    """

    method: str = "rk4"
    steps: int = 10
    rtol: float = 1e-6
    atol: float = 1e-4

    def __post_init__(self) -> None:
        if self.method not in INTEGRATORS:
            raise InputError(f"method: expected one of {INTEGRATORS}, got {self.method!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int | np.integer) or self.steps < 1:
            raise InputError(f"steps: the integrator needs an integer number of time steps >= 1, got {self.steps!r}")
        check_positive(self.rtol, "rtol")
        check_positive(self.atol, "atol")

    def describe(self) -> dict:
        return {"method": self.method, "steps": int(self.steps), "rtol": self.rtol, "atol_mm": self.atol}


def hamiltonian(q: torch.Tensor, p: torch.Tensor, kernel: MultiGaussianKernel, backend: str = "auto") -> torch.Tensor:
    """``H(q, p) = 1/2 <p, K_q p>`` (Eq. ``lddmm_hamiltonian``), mm^2; also the kernel norm of ``Reg``."""
    return 0.5 * (p * _kernel_sum(kernel, q, q, p, backend)).sum()


def _kernel_sum(kernel: MultiGaussianKernel, x: torch.Tensor, c: torch.Tensor, values: torch.Tensor,
                backend: str) -> torch.Tensor:
    """``sum_j k(x_i, c_j) values_j``: :func:`~.flow.kernel_sum` where it serves ``backend`` (``"auto"`` on CPU),
    else :meth:`~RobotSlicer.Logic.kernels.MultiGaussianKernel.weighted_sum`; both differentiable."""
    if flow.serves(backend, x.device):
        return flow.kernel_sum(x, c, values, kernel)
    return kernel.weighted_sum(x, c, values, backend)


def _momentum_force(q: torch.Tensor, p: torch.Tensor, kernel: MultiGaussianKernel, backend: str) -> torch.Tensor:
    r"""``-dH/dq``: ``sum_j k'(q_i, q_j) <p_i, p_j> (q_i - q_j)`` with ``k' = sum_s a_s / sigma_s^2 exp(...)``.

    One Gaussian sum of the 12 channels ``(p_j, p_j q_j^T)`` gives ``A_i = sum_j k' p_j`` and
    ``B_i = sum_j k' p_j q_j^T``; then ``-dH/dq_i = q_i <p_i, A_i> - B_i^T p_i``.
    """
    slope = MultiGaussianKernel(kernel.sigmas,
                                [a / (s * s) for s, a in zip(kernel.sigmas, kernel.weights, strict=True)])
    return _force(q, p, _kernel_sum(slope, q, q, _force_values(q, p), backend))


def _force_values(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The 12 channels ``(p_j, p_j q_j^T)`` of :func:`_momentum_force`'s Gaussian sum."""
    return torch.cat([p, (p[:, :, None] * q[:, None, :]).reshape(q.shape[0], 9)], dim=1)


def _force(q: torch.Tensor, p: torch.Tensor, sums: torch.Tensor) -> torch.Tensor:
    """``-dH/dq_i = q_i <p_i, A_i> - B_i^T p_i`` from the sums ``(A_i, B_i)`` of :func:`_momentum_force`."""
    a, b = sums[:, :3], sums[:, 3:].reshape(q.shape[0], 3, 3)
    return q * (p * a).sum(1, keepdim=True) - torch.einsum("ic,icd->id", p, b)


def geodesic_velocity(q: torch.Tensor, p: torch.Tensor, x: torch.Tensor, kernel: MultiGaussianKernel,
                      backend: str = "auto") -> State:
    """Time derivative ``(dq/dt, dp/dt, dx/dt)`` of the shooting system for control points ``q``, momentum ``p``
    and passive points ``x`` (module docstring)."""
    qx = torch.cat([q, x], dim=0)
    c = q.shape[0]
    if flow.serves(backend, q.device) and flow.compiled(qx, q, p):  # velocity and force in one compiled pass
        v, force = flow.geodesic_sums(qx, q, p, kernel, c)
        return v[:c], force, v[c:]
    if flow.serves(backend, q.device):  # the force's sums from the kernel blocks of the control rows
        v, sums = flow.kernel_sums(qx, q, p, kernel, _force_values(q, p), c)
        return v[:c], _force(q, p, sums), v[c:]
    v = kernel.weighted_sum(qx, q, p, backend)
    return v[:c], _momentum_force(q, p, kernel, backend), v[c:]


def _integrate(rhs: Callable[[State], State], state: State, integrator: Integrator, reverse: bool) -> State:
    """Integrate ``d state / dt = rhs(state)`` from t = 0 to 1 (``reverse``: from t = 1 back to 0)."""
    sign = -1.0 if reverse else 1.0
    if integrator.method == "dopri5":
        from torchdiffeq import odeint

        t = torch.tensor([0.0, 1.0], dtype=state[0].dtype, device=state[0].device)
        solution = odeint(lambda _t, s: tuple(sign * d for d in rhs(s)), state, t, method="dopri5",
                          rtol=integrator.rtol, atol=integrator.atol,
                          options={"first_step": 1.0 / integrator.steps})
        return tuple(s[-1] for s in solution)  # type: ignore[return-value]
    dt = sign / integrator.steps

    def step(s: State, k: State, h: float) -> State:
        return tuple(a + h * b for a, b in zip(s, k, strict=True))  # type: ignore[return-value]

    for _ in range(integrator.steps):
        k1 = rhs(state)
        if integrator.method == "euler":
            state = step(state, k1, dt)
            continue
        k2 = rhs(step(state, k1, dt / 2))
        k3 = rhs(step(state, k2, dt / 2))
        k4 = rhs(step(state, k3, dt))
        state = tuple(s + dt / 6 * (a + 2 * b + 2 * c + d)  # type: ignore[assignment]
                      for s, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True))
    return state


def shoot(q: torch.Tensor, p: torch.Tensor, points: torch.Tensor | None = None, *,
          kernel: MultiGaussianKernel = LUNG_KERNEL, integrator: Integrator | None = None, backend: str = "auto",
          reverse: bool = False) -> State:
    """Geodesic shooting (Eq. ``lddmm_hamiltonian``): ``(q(1), p(1), x(1))`` from ``(q(0), p(0), x(0))``.

    ``q``, ``p``: (C, 3) control points and momentum (mm); ``points``: (N, 3) points carried by the flow (None:
    none). With ``reverse=True`` the inputs are the state at t = 1 and the output the state at t = 0: the inverse
    map. Differentiable in ``q``, ``p`` and ``points``. Coordinates are centred on the control points' mean
    during the integration (the system is translation invariant), which keeps float32 kernel sums accurate.
    """
    integrator = integrator or Integrator()
    x = q.new_zeros((0, 3)) if points is None else points
    origin = q.detach().mean(0)
    q1, p1, x1 = _integrate(lambda s: geodesic_velocity(*s, kernel, backend), (q - origin, p, x - origin),
                            integrator, reverse)
    return q1 + origin, p1, x1 + origin


def control_stages(q: torch.Tensor, p: torch.Tensor, *, kernel: MultiGaussianKernel = LUNG_KERNEL,
                   integrator: Integrator | None = None, backend: str = "auto", reverse: bool = False
                   ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The ``(q, p)`` states at which the fixed-step ``integrator`` (Euler or RK4) of :func:`shoot` evaluates the
    velocity field, in order: the control points do not depend on the passive points, so one integration of the
    controls serves any number of points (:func:`flow_points`). No gradients."""
    integrator = integrator or Integrator()
    if integrator.method == "dopri5":
        raise InputError("integrator: the stages of an adaptive integrator depend on the points; use shoot")
    stages: list[tuple[torch.Tensor, torch.Tensor]] = []

    def rhs(state: State) -> State:
        stages.append((state[0], state[1]))
        return geodesic_velocity(*state, kernel, backend)

    with torch.no_grad():
        _integrate(rhs, (q, p, q.new_zeros((0, 3))), integrator, reverse)
    return stages


def flow_points(stages: list[tuple[torch.Tensor, torch.Tensor]], points: torch.Tensor, *,
                kernel: MultiGaussianKernel = LUNG_KERNEL, integrator: Integrator | None = None,
                reverse: bool = False) -> torch.Tensor:
    """``x(1)`` (``reverse``: ``x(0)``) of the (N, 3) ``points`` carried by the geodesic whose velocity evaluations
    happen at ``stages`` (:func:`control_stages` with the same ``integrator`` and direction): the same scheme as
    :func:`shoot`, with the velocity sums of :func:`~.flow.velocity` (truncated at 6 deviations, one exponential per
    pair for the lung kernel). No gradients."""
    integrator = integrator or Integrator()
    blocks = flow.PointBlocks(points)
    remaining = iter(stages)

    def rhs(state: tuple[torch.Tensor]) -> tuple[torch.Tensor]:
        q, p = next(remaining)
        return (flow.velocity(state[0], q, p, kernel, blocks),)

    with torch.no_grad():
        return _integrate(rhs, (points,), integrator, reverse)[0]  # type: ignore[arg-type, return-value]


class LddmmTransform(Transform):
    r"""The LDDMM diffeomorphism ``phi = Morph(p_0, .)`` of control points ``q_0`` and momentum ``p_0`` (mm).

    On CPU with ``backend="auto"`` and a fixed-step integrator, the controls are integrated once per direction
    (:func:`control_stages`, kept) and points flown by :func:`flow_points`; otherwise points are flown along the
    geodesic in chunks of ``chunk`` points (every chunk re-integrates the ``C`` control points with it: memory
    O(chunk + C) with KeOps). :meth:`inverse_points` flows backwards from ``(q_1, p_1)``.
    """

    def __init__(self, control_points: Any, momentum: Any, *, kernel: MultiGaussianKernel = LUNG_KERNEL,
                 integrator: Integrator | None = None, backend: str = "auto", chunk: int = 200_000) -> None:
        device, dtype = reference_tensor(control_points)
        self.control_points = check_points(as_tensor(control_points, "control_points", device, dtype),
                                           "control_points", dim=3).detach()
        self.momentum = check_points(as_tensor(momentum, "momentum", device, dtype), "momentum", dim=3).detach()
        if self.momentum.shape != self.control_points.shape:
            raise InputError(f"momentum: expected shape {tuple(self.control_points.shape)} (one vector per control "
                             f"point), got {tuple(self.momentum.shape)}")
        if int(chunk) < 1:
            raise InputError(f"chunk: must be >= 1, got {chunk}")
        self.kernel = kernel
        self.integrator = integrator or Integrator()
        self.backend = backend
        self.chunk = int(chunk)
        self._final: tuple[torch.Tensor, torch.Tensor] | None = None
        self._stages: dict[bool, list[tuple[torch.Tensor, torch.Tensor]]] = {}

    def _device_dtype(self, points: Any) -> tuple[torch.device, torch.dtype]:
        return self.control_points.device, self.control_points.dtype

    def final_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q(1), p(1))``, shot once and kept: the starting point of the backward flow."""
        if self._final is None:
            with torch.no_grad():
                q1, p1, _ = shoot(self.control_points, self.momentum, kernel=self.kernel,
                                  integrator=self.integrator, backend=self.backend)
            self._final = (q1, p1)
        return self._final

    def _flow(self, points: torch.Tensor, reverse: bool) -> torch.Tensor:
        q, p = self.final_state() if reverse else (self.control_points, self.momentum)
        x = points.to(q.device, q.dtype)
        if flow.serves(self.backend, q.device) and self.integrator.method != "dopri5":
            origin = self.control_points.mean(0)
            if reverse not in self._stages:
                self._stages[reverse] = control_stages(q - origin, p, kernel=self.kernel, integrator=self.integrator,
                                                       backend=self.backend, reverse=reverse)
            moved = flow_points(self._stages[reverse], x - origin, kernel=self.kernel, integrator=self.integrator,
                                reverse=reverse)
            return (moved + origin).to(points.dtype)
        out = [shoot(q, p, x[s:s + self.chunk], kernel=self.kernel, integrator=self.integrator,
                     backend=self.backend, reverse=reverse)[2] for s in range(0, x.shape[0], self.chunk)]
        return torch.cat(out).to(points.dtype)

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        return self._flow(points, reverse=False)

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        return self._flow(points, reverse=True)

    def parameters(self) -> dict:
        energy = float(hamiltonian(self.control_points, self.momentum, self.kernel, self.backend))
        return {"type": "lddmm", "kernel": self.kernel.describe(), "integrator": self.integrator.describe(),
                "n_control_points": int(self.control_points.shape[0]), "kinetic_energy_mm2": energy}


# --------------------------------------------------------------------------------------------------- fitting
@dataclass(frozen=True)
class LddmmFitOptions:
    r"""Solver settings of :func:`fit_lddmm`.

    ``regularization`` is ``lambda_reg`` of Eq. ``shooting``, applied to ``<p, K p> / C`` (the paper's D-RobOT
    normalisation) against the data term ``sum_i w_i |x_i + v_i - Morph(p, x_i)|^2`` with ``sum_i w_i = 1`` (mm^2).
    ``optimizer``: ``"lbfgs"`` (:func:`~RobotSlicer.Logic.optim.lbfgs`: at most ``iterations`` iterations, each
    with a strong-Wolfe line search, and ``iterations * 5 // 4`` evaluations of the objective and its gradient) or
    ``"adam"`` (``iterations`` steps of learning rate ``lr``, mm per step). ``integrator``: the time integration of
    the shooting, in the fit and in the fitted transform; fixed-step RK4's error falls as ``steps^-4``, and
    ``bench/integrator.py`` measures it against 20 steps on a lung registration.
    """

    regularization: float = 0.1
    optimizer: str = "lbfgs"
    iterations: int = 10
    lr: float = 0.5
    integrator: Integrator = Integrator("rk4", 4)

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer: expected one of {OPTIMIZERS}, got {self.optimizer!r}")
        if not (math.isfinite(self.regularization) and self.regularization >= 0):
            raise InputError(f"regularization: must be a finite number >= 0, got {self.regularization}")
        if int(self.iterations) < 1:
            raise InputError(f"iterations: must be >= 1, got {self.iterations}")
        check_positive(self.lr, "lr")


def initial_momentum(q: torch.Tensor, v: torch.Tensor, kernel: MultiGaussianKernel, backend: str = "auto"
                     ) -> torch.Tensor:
    """A starting momentum whose velocity at the control points is about ``v``: ``p_c = v_c / sum_j k(q_c, q_j)``."""
    density = kernel.weighted_sum(q, q, torch.ones_like(q[:, :1]), backend)
    return v / density


def farthest_point_sampling(points: torch.Tensor, k: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of ``k`` of the (N, 3) ``points`` by farthest point sampling: a seeded first point, then each
    next one the farthest from those already picked (the paper's control points of the spline and LDDMM models).
    O(N k) time, O(N) memory."""
    pts = points.detach().cpu().double().numpy()
    k = min(int(k), len(pts))
    picked = np.empty(k, dtype=np.int64)
    picked[0] = np.random.default_rng(seed).integers(len(pts))
    d2 = ((pts - pts[picked[0]]) ** 2).sum(1)
    for n in range(1, k):
        picked[n] = int(d2.argmax())
        np.minimum(d2, ((pts - pts[picked[n]]) ** 2).sum(1), out=d2)
    return np.sort(picked)


def linearized_momentum(x: torch.Tensor, v: torch.Tensor, w: torch.Tensor, q: torch.Tensor,
                        kernel: MultiGaussianKernel, regularization: float, block: int = 4096) -> torch.Tensor:
    r"""The momentum that solves Eq. ``shooting`` to first order in time: the starting point of :func:`fit_lddmm`.

    For a short geodesic ``Morph(p, x) ~ x + sum_j k(x, q_j) p_j`` (one Euler step), the objective of
    :func:`fit_lddmm` becomes the kernel ridge regression::

        p = argmin_p  sum_i w_i |v_i - (K_xq p)_i|^2 + (lambda / C) p^T K_qq p
          = (K_xq^T W K_xq + (lambda / C) K_qq)^{-1} K_xq^T W v

    with ``W = diag(w)`` (``sum_i w_i = 1``), solved in float64 (normal equations accumulated over blocks of
    ``block`` points; a 1e-9 relative jitter on the diagonal). ``x``, ``v`` (N, 3) mm, ``q`` (C, 3) mm.
    """
    c = q.shape[0]
    qd = q.double()
    normal = qd.new_zeros((c, c))
    rhs = qd.new_zeros((c, 3))
    for s in range(0, x.shape[0], block):
        k = kernel(x[s:s + block].double(), qd)
        kw = k * w[s:s + block].double()[:, None]
        normal += kw.T @ k
        rhs += kw.T @ v[s:s + block].double()
    normal += regularization / c * kernel(qd, qd)
    normal += 1e-9 * float(normal.diagonal().mean()) * torch.eye(c, dtype=normal.dtype, device=normal.device)
    return torch.linalg.solve(normal, rhs).to(q.dtype).contiguous()


def _split_on_controls(x: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(free, same_control, back)``: the rows of ``x`` that are no control point, the control point equal to each
    other row, and the permutation such that ``cat([x[free], q[same_control]])[back] == x``. A point that starts
    on a control point stays on it along the geodesic (same velocity field), so :func:`fit_lddmm` shoots only
    ``x[free]`` and reads the others off ``q(1)``."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(q.detach().cpu().double().numpy()).query(x.detach().cpu().double().numpy())
    nearest = torch.as_tensor(nearest, device=x.device)
    same = (x == q[nearest]).all(dim=1)
    rows = torch.cat([torch.nonzero(~same).view(-1), torch.nonzero(same).view(-1)])
    return rows[: int((~same).sum())], nearest[same], torch.argsort(rows)


def fit_lddmm(x: Any, v: Any, w: Any = None, *, control: Any = None, n_control: int = 1000, seed: int = 0,
              kernel: MultiGaussianKernel = LUNG_KERNEL, options: LddmmFitOptions | None = None,
              backend: str = "auto", init: LddmmTransform | None = None) -> LddmmTransform:
    r"""Fit an LDDMM diffeomorphism to a matching: the momentum of Eq. ``shooting`` for ``(x_i, v_i, w_i)``.

    The matching asks that each moving point ``x_i`` land on ``x_i + v_i`` (mm, LPS; for S-RobOT the RobOT
    matching of the moving cloud). The fit is the geodesic of the module docstring whose endpoint map best meets
    it, at a kinetic-energy cost::

        p* = argmin_p  lambda_reg <p, K_q p> / C + sum_i w_i |x_i + v_i - Morph(p, x_i)|^2   (sum_i w_i = 1)

    with ``q`` the ``C`` control points, ``K_q`` the kernel matrix of ``kernel`` on them and ``lambda_reg`` =
    ``options.regularization`` (both terms in mm^2). ``Morph(p, .)`` is the time-1 flow of a smooth velocity
    field, so the result is a diffeomorphism whatever the data; its inverse integrates the same geodesic
    backwards (:meth:`LddmmTransform.inverse_points`).

    Control points: ``control`` if given, else ``n_control`` of the moving points by :func:`farthest_point_sampling`
    (seeded): an even cover of the cloud. Starting momentum: the first-order solution :func:`linearized_momentum`
    (a kernel ridge regression); with ``init`` (a previous fit, whose control points are kept: coarse-to-fine
    annealing), its momentum plus the first-order correction of its residual ``x_i + v_i - init(x_i)`` when that
    lowers the objective. Then ``options.iterations`` L-BFGS iterations (strong-Wolfe line search) or Adam steps,
    with gradients through the integrator. Computed in the dtype and on the device of ``x``.

    Parameters
    ----------
    x, v : (N, 3) array-like
        Moving points and their matched displacements (mm, LPS).
    w : (N,) array-like, optional
        Non-negative weights of the points (normalised to sum 1; None: uniform), e.g. RobOT's confidence.
    control : (C, 3) array-like, optional
        The control points ``q`` (mm); None: farthest-point samples of ``x``. Ignored with ``init``.
    n_control : int
        ``C`` when ``control`` is None (at most N).
    seed : int
        The first farthest-point sample.
    kernel : MultiGaussianKernel
        The kernel ``k`` of the geodesic (default the lung multi-Gaussian kernel, sigma 3, 6, 9 mm).
    options : LddmmFitOptions, optional
        ``lambda_reg``, the optimiser, its iterations and the time integrator of the shooting.
    backend : str
        Backend of every kernel sum (``"auto"``: the choice of :func:`~RobotSlicer.Logic.backends.choose`).
    init : LddmmTransform, optional
        A previous fit to start from (its control points and momentum).

    Returns
    -------
    LddmmTransform
        ``phi = Morph(p*, .)`` with the control points ``q``, the momentum ``p*``, ``kernel``, ``backend`` and the
        integrator of ``options``.

    Raises
    ------
    InputError
        (a ``ValueError``) naming the argument: ``x``, ``v`` or ``control`` not (., 3) finite points, ``v`` not one
        displacement per point, ``w`` negative, of the wrong length or summing to zero, ``n_control`` < 1.

    Examples
    --------
    A 2 mm translation along L of 200 points in a 30 mm cube, fitted on 40 control points:

    >>> import torch
    >>> _ = torch.manual_seed(0)
    >>> x = torch.rand(200, 3) * 30.0
    >>> v = torch.tensor([2.0, 0.0, 0.0]).expand(200, 3)
    >>> phi = fit_lddmm(x, v, n_control=40, options=LddmmFitOptions(iterations=5))
    >>> bool((phi.transform_points(x) - (x + v)).norm(dim=1).mean() < 0.3)
    True
    >>> bool((phi.inverse_points(phi.transform_points(x)) - x).norm(dim=1).max() < 1e-3)
    True
    """
    opts = options or LddmmFitOptions()
    device, dtype = reference_tensor(x)
    xt = check_points(as_tensor(x, "x", device, dtype), "x", dim=3).detach()
    vt = check_points(as_tensor(v, "v", device, dtype), "v", dim=3).detach()
    if vt.shape != xt.shape:
        raise InputError(f"v: expected {xt.shape[0]} displacements (one per point), got {vt.shape[0]}")
    wt = torch.ones(xt.shape[0], dtype=dtype, device=device) if w is None else check_weights(
        as_tensor(w, "w", device, dtype).detach(), "w", xt.shape[0])
    wt = wt / wt.sum()
    target = xt + vt

    def energy(mom: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        fidelity = (wt * ((target - x1) ** 2).sum(1)).sum()
        return opts.regularization * 2.0 * hamiltonian(q, mom, kernel, backend) / n_c + fidelity

    def objective(mom: torch.Tensor) -> torch.Tensor:
        # the points that are control points follow the control points' trajectory: shoot only the others
        q1, _, x1 = shoot(q, mom, xt[free], kernel=kernel, integrator=opts.integrator, backend=backend)
        return energy(mom, torch.cat([x1, q1[same_control]])[back])

    if init is not None:
        q = init.control_points.to(device, dtype)
    elif control is not None:
        q = check_points(as_tensor(control, "control", device, dtype), "control", dim=3).detach()
    else:
        if int(n_control) < 1:
            raise InputError(f"n_control: must be >= 1, got {n_control}")
        q = xt[torch.as_tensor(farthest_point_sampling(xt, n_control, seed), device=device)]
    n_c = q.shape[0]
    free, same_control, back = _split_on_controls(xt, q)
    if init is not None:
        p0 = init.momentum.to(device, dtype)
        with torch.no_grad():  # add the first-order correction of the residual, if it lowers the objective
            moved = init._apply(xt)
            same_model = init.kernel == kernel and init.integrator == opts.integrator
            start = energy(p0, moved) if same_model else objective(p0)  # init(x) is the shooting of p0
            corrected = p0 + linearized_momentum(xt, target - moved, wt, q, kernel, opts.regularization)
            if float(objective(corrected)) < float(start):
                p0 = corrected
    else:
        p0 = linearized_momentum(xt, vt, wt, q, kernel, opts.regularization)
    momentum = p0.clone().requires_grad_(True)

    if opts.optimizer == "lbfgs":
        lbfgs(objective, momentum, iterations=int(opts.iterations), tolerance_grad=1e-9, tolerance_change=1e-12)
    else:
        solver = Adam(momentum, lr=opts.lr)
        for _ in range(int(opts.iterations)):
            momentum.grad = None
            objective(momentum).backward()
            solver.step()
    return LddmmTransform(q, momentum.detach(), kernel=kernel, integrator=opts.integrator, backend=backend)

