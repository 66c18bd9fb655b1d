r"""The one Sinkhorn loop of the matching layer: damped log-domain updates of Eq. ``unbalanced_Sinkhorn``, the
epsilon schedule and the marginal-residual stopping test.

With the cost ``C_ij = |p_i - q_j|^2 / 2`` (mm^2), ``eps = sigma^2`` and ``rho = tau^2`` (mm^2; ``None``: balanced),
one iteration of unbalanced Sinkhorn is::

    f_i <- -lambda eps LSE_j [log beta_j + (g_j - C_ij) / eps]
    g_j <- -lambda eps LSE_i [log alpha_i + (f_i - C_ij) / eps],       lambda = 1 / (1 + eps / rho)

(``lambda = 1`` when balanced; :func:`damping`), the f-update first, the g-update at the new ``f``. The loop
(:func:`sinkhorn_loop`) takes the two log-sum-exps from an operator (:class:`SinkhornOperator`):

- the exact backends (dense torch, KeOps, and the support of a sparse solution for the last extrapolation) give it
  their :class:`~RobotSlicer.Logic.ot.reductions.Reductions` with the log-masses (:class:`ReductionsOperator`), on
  torch tensors;
- the sparse solver's levels (:class:`RobotSlicer.Logic.ot.sparse._Level`) compute the same log-sum-exps on their
  truncated kernel, in float64 numpy, as stabilised scalings (the absorbed potentials folded into the kernel), and
  drive the loop with hooks (:class:`LoopHooks`): the validity test and update of their support, the cell
  correction of stalled iterations, and the Anderson acceleration of the f-update. The hooks change how the fixed
  point is reached, not the update or the stopping test.

The loop runs on whatever array type the operator returns (torch tensors or numpy arrays): it only scales them and
hands them to :func:`marginal_residual`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np
import torch

if TYPE_CHECKING:
    from .reductions import Reductions

Array = TypeVar("Array", torch.Tensor, np.ndarray)


def damping(eps: float, rho: float | None) -> float:
    """``lambda = 1 / (1 + eps / rho)`` of the unbalanced Sinkhorn updates (1 when balanced, ``rho = None``).

    ``eps`` and ``rho`` in the same units (mm^2 for positions): ``eps = sigma^2``, ``rho = tau^2``.
    """
    return 1.0 if rho is None else 1.0 / (1.0 + eps / rho)


def epsilon_schedule(diameter: float, blur: float, scaling: float = 0.5) -> list[float]:
    """Epsilon-scaling schedule: ``sigma_l = blur / scaling^l`` from the first ``sigma_l >= diameter`` down to
    ``sigma_0 = blur``, returned as ``eps_l = sigma_l^2`` (coarsest first, the last one ``blur^2``).

    Parameters
    ----------
    diameter : float
        Scale of the problem (feature units, mm for positions): the schedule starts at or above it.
    blur : float
        Target blur ``sigma`` (same units), ``> 0``.
    scaling : float
        Ratio of consecutive ``sigma_l``, in (0, 1).

    Returns
    -------
    list of float
        At least one value, ``blur^2``. The ``sigma_l`` are anchored at ``blur``, so that with ``scaling = 0.5``
        they are ``blur 2^l`` exactly (the nested grids of the sparse solver's levels).
    """
    level = 0
    while blur / scaling**level < diameter:
        level += 1
    return [(blur / scaling**k) ** 2 for k in range(level, 0, -1)] + [blur * blur]


def marginal_residual(alpha: Array, f: Array, lse: Array, eps: float, rho: float | None) -> float:
    r"""Relative L1 violation of the source optimality condition of Eq. ``unbalanced_Sinkhorn``.

    At the optimum the row marginal satisfies ``sum_j pi_ij = alpha_i exp(-f_i / rho)`` (``= alpha_i`` when
    balanced); with ``lse_i = LSE_j[log beta_j + (g_j - C_ij) / eps]`` the row marginal is
    ``alpha_i exp(f_i / eps + lse_i)``::

        residual = sum_i | alpha_i exp(f_i/eps + lse_i) - alpha_i exp(-f_i/rho) | / sum_i alpha_i

    For balanced OT this is the relative marginal error of the plan (dimensionless). ``f`` in the units of ``eps``
    and ``rho`` (mm^2); torch tensors or numpy arrays, computed in float64.
    """
    if isinstance(f, torch.Tensor):
        alpha, f, lse, exp = alpha.double(), f.double(), lse.double(), torch.exp
    else:
        exp = np.exp
    row = alpha * exp(f / eps + lse)
    target = alpha if rho is None else alpha * exp(-f / rho)
    return float(abs(row - target).sum() / alpha.sum())


class SinkhornOperator(Protocol[Array]):
    """The two log-sum-exps of a Sinkhorn iteration at the potentials ``(f, g)`` (mm^2) and ``eps`` (mm^2).

    ``row_lse`` returns ``LSE_j [log beta_j + (g_j - C_ij) / eps]``, shape (N,); ``col_lse`` returns
    ``LSE_i [log alpha_i + (f_i - C_ij) / eps]``, shape (M,). Both potentials are passed so that a stabilised
    implementation can re-absorb them first; the exact ones read only the one they reduce over.
    """

    def row_lse(self, f: Array, g: Array, eps: float) -> Array: ...

    def col_lse(self, f: Array, g: Array, eps: float) -> Array: ...


@dataclass
class ReductionsOperator:
    """:class:`SinkhornOperator` of an exact problem: its :class:`Reductions` and the log-masses ``log alpha``
    (N,) and ``log beta`` (M,) (torch)."""

    reductions: Reductions
    log_alpha: torch.Tensor
    log_beta: torch.Tensor

    def row_lse(self, f: torch.Tensor, g: torch.Tensor, eps: float) -> torch.Tensor:
        return self.reductions.lse(self.log_beta + g / eps, eps)

    def col_lse(self, f: torch.Tensor, g: torch.Tensor, eps: float) -> torch.Tensor:
        return self.reductions.T.lse(self.log_alpha + f / eps, eps)


@dataclass
class Restart:
    """What :meth:`LoopHooks.check` returns to replace the potentials: the loop goes on from ``(f, g)`` without
    counting an iteration, after a g-update at ``f`` when ``update_g`` (so that the columns are exact again before
    the next stopping test, which measures the rows)."""

    f: np.ndarray | torch.Tensor
    g: np.ndarray | torch.Tensor
    update_g: bool = False


class LoopHooks(Protocol[Array]):
    """Policy of an accelerated loop (the sparse solver's): a check before each update and the f-update's
    acceleration."""

    def check(self, f: Array, g: Array, residual: float, done: bool) -> Restart | None:
        """Called after each stopping test (``done``: the loop would stop); a :class:`Restart` replaces ``(f, g)``
        and the test is taken again, None goes on (stops when ``done``)."""
        ...

    def accelerate(self, f: Array, f_next: Array, residual: float) -> Array:
        """The next ``f`` from the current one, its plain update ``f_next`` and the residual of the current one."""
        ...


@dataclass
class SinkhornResult:
    """Potentials ``f`` (N,), ``g`` (M,) (mm^2) at the last ``eps`` of the schedule, the
    :func:`marginal_residual` of the last stopping test and the iterations counted at that ``eps``."""

    f: np.ndarray | torch.Tensor
    g: np.ndarray | torch.Tensor
    residual: float
    iterations: int


def sinkhorn_loop(op: SinkhornOperator, alpha: Array, f: Array, g: Array, eps_list: list[float],
                  rho: float | None, *, tol: float, max_iter: int, hooks: LoopHooks | None = None) -> SinkhornResult:
    r"""Log-domain Sinkhorn iterations of Eq. ``unbalanced_Sinkhorn`` from ``(f, g)`` along ``eps_list``.

    One iteration at each ``eps`` of ``eps_list[:-1]`` (epsilon-scaling: :func:`epsilon_schedule`), then, at
    ``eps = eps_list[-1]``, iterations until ``marginal_residual(alpha, f, row_lse, eps, rho) <= tol`` or
    ``max_iter`` iterations. Each iteration is::

        f <- -lambda eps op.row_lse(f, g, eps)        (through ``hooks.accelerate`` when given)
        g <- -lambda eps op.col_lse(f, g, eps)

    with ``lambda = damping(eps, rho)``; the stopping test reuses the row log-sum-exp of the next f-update, so an
    iteration costs one reduction each way.

    Parameters
    ----------
    op : SinkhornOperator
        The log-sum-exps (exact reductions, or a sparse level's truncated kernel).
    alpha : (N,) array
        Source masses of the residual (the same array type as ``f``).
    f, g : (N,), (M,) arrays
        Starting potentials (mm^2); not modified.
    eps_list : list of float
        ``eps`` values (mm^2), coarsest first; at least one.
    rho : float or None
        ``tau^2`` (mm^2); None: balanced.
    tol, max_iter
        The stopping test at the last ``eps``.
    hooks : LoopHooks, optional
        Check and acceleration of an accelerated loop; None: plain Sinkhorn.

    Returns
    -------
    SinkhornResult
        The potentials of the last stopping test (the g-update ends every counted iteration, so their column
        marginals hold to the reductions' rounding), its residual and the iterations at the last ``eps``.
    """
    for eps in eps_list[:-1]:
        lam = damping(eps, rho)
        f = -lam * eps * op.row_lse(f, g, eps)
        g = -lam * eps * op.col_lse(f, g, eps)
    eps = eps_list[-1]
    lam = damping(eps, rho)
    it, residual = 0, math.inf
    while True:
        lse = op.row_lse(f, g, eps)
        residual = marginal_residual(alpha, f, lse, eps, rho)
        done = residual <= tol or it >= max_iter
        if hooks is not None:
            restart = hooks.check(f, g, residual, done)
            if restart is not None:
                f, g = restart.f, restart.g
                if restart.update_g:
                    g = -lam * eps * op.col_lse(f, g, eps)
                continue
        if done:
            return SinkhornResult(f=f, g=g, residual=residual, iterations=it)
        f_next = -lam * eps * lse
        f = f_next if hooks is None else hooks.accelerate(f, f_next, residual)
        g = -lam * eps * op.col_lse(f, g, eps)
        it += 1
