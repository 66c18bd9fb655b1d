r"""The reductions of one matching problem, one interface for the dense torch, KeOps and sparse-support backends.

Every N x M quantity of the RobOT matching layer -- the Sinkhorn updates, the matching of Eq. ``robot_matching``,
the hard matching -- is a reduction over the rows of the logits::

    t_ij = h_j - |p_i - q_j|^2 / (2 eps)            (p_i, q_j features in mm, eps = sigma^2 in mm^2)

with ``h_j = log beta_j + g_j / eps`` for the plan of Eq. ``trans_plan`` (up to the row factor
``alpha_i exp(f_i / eps)``). :class:`Reductions` states the three of them -- :meth:`~Reductions.lse`,
:meth:`~Reductions.softmax_average` and :meth:`~Reductions.argmax` -- and :attr:`~Reductions.T` gives the same
problem seen from the columns (``p`` and ``q`` swapped), which the g-update reduces over. An object is built once
per problem (:func:`reductions_for` for the exact ones; :class:`SupportReductions` by the sparse solver, on the
pairs its plan is kept on) and serves every reduction of that problem, with or without autograd:

- :class:`DenseReductions` (``"torch"``): exact, row blocks of at most ``backends.BLOCK_ELEMENTS`` pairs; autograd
  keeps every block for the backward (O(N x M) memory with gradients: small problems only);
- :class:`KeOpsReductions` (``"keops"``): exact, KeOps ``LazyTensor`` reductions, O(N + M) memory, CPU and CUDA;
- :class:`SupportReductions` (``"sparse"``): the kept pairs of a sparse solution only (rows without pairs give
  ``-inf`` log-sum-exps and zero averages), which may also carry the plan solved on them
  (:meth:`~Reductions.stored_average`).

Invariant: on the same ``(h, eps)`` the exact implementations agree to rounding, and the support one agrees with
them on the rows whose dropped pairs weigh nothing (what the sparse solver's truncation guarantees at its own
potentials).
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, ClassVar

import torch

from .. import backends

if TYPE_CHECKING:
    from .sparse import Support


class Reductions(ABC):
    """The row reductions of the logits ``t_ij = h_j - |p_i - q_j|^2 / (2 eps)`` of one problem.

    ``h`` is (M,) (a value per column), ``eps`` a float in the squared units of the features (mm^2). The results
    are in the dtype and on the device of the features; :meth:`lse` and :meth:`softmax_average` are
    differentiable in ``p``, ``q``, ``h``, ``lse`` and ``values``.
    """

    #: Name in the backend labels of :class:`~RobotSlicer.Logic.ot.matching.Potentials` (``"torch"``, ...).
    label: ClassVar[str]
    #: Whether every pair is reduced over (False: the kept pairs of a sparse support).
    exact: ClassVar[bool] = True

    @abstractmethod
    def lse(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        """``LSE_j t_ij`` for every row i, shape (N,)."""

    @abstractmethod
    def softmax_average(self, h: torch.Tensor, eps: float, lse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``sum_j exp(t_ij - lse_i) values_j``, shape (N, K), for ``values`` (M, K).

        With ``lse`` from :meth:`lse` this is the average of ``values_j`` under row i of the plan, normalised:
        every exponent is <= 0, so the sum is stable in float32.
        """

    @abstractmethod
    def argmax(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        """``argmax_j t_ij`` for every row i, shape (N,), int64 (no gradients)."""

    @property
    @abstractmethod
    def T(self) -> Reductions:  # noqa: N802 - the transpose, as in torch
        """The reductions of the transposed problem (rows and columns swapped: ``h`` is (N,), results (M,))."""

    def row_average(self, h: torch.Tensor, eps: float, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(lse, softmax_average(h, eps, lse, values))``: the two reductions of the matching, which an
        implementation may compute from one evaluation of the logits."""
        lse = self.lse(h, eps)
        return lse, self.softmax_average(h, eps, lse, values)

    def stored_average(self, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(w, average)`` from a plan stored with the reductions, without gradients: the row masses
        ``w_i = sum_j pi_ij`` and the averages ``sum_j pi_ij values_j / w_i``; None when no plan is stored (the
        exact backends)."""
        return None


class _PairReductions(Reductions):
    """Reductions over all pairs of ``p`` (N, D) and ``q`` (M, D); the transpose swaps them."""

    def __init__(self, p: torch.Tensor, q: torch.Tensor) -> None:
        self.p, self.q = p, q

    @functools.cached_property
    def T(self) -> Reductions:  # noqa: N802
        return type(self)(self.q, self.p)


class DenseReductions(_PairReductions):
    """Dense torch, by blocks of rows (``backends.row_blocks``) so that at most ``BLOCK_ELEMENTS`` pairs are held
    at once; exact squared distances (:func:`backends.sqdist_block`). A problem of one block whose features need no
    gradient keeps its (N, M) squared distances between reductions (the Sinkhorn loop reduces the same pairs at
    every iteration); otherwise each reduction recomputes them, block by block."""

    label = "torch"

    def __init__(self, p: torch.Tensor, q: torch.Tensor) -> None:
        super().__init__(p, q)
        self._distances: torch.Tensor | None = None

    def _squared_distances(self, rows: slice) -> torch.Tensor:
        if self.p.requires_grad or self.q.requires_grad or len(self._blocks()) > 1:
            return backends.sqdist_block(self.p[rows], self.q)
        if self._distances is None:
            self._distances = backends.sqdist_block(self.p, self.q)
        return self._distances[rows]

    def _logits(self, rows: slice, h: torch.Tensor, eps: float) -> torch.Tensor:
        return h[None, :] - self._squared_distances(rows) / (2 * eps)

    def _blocks(self) -> list[slice]:
        return backends.row_blocks(self.p.shape[0], self.q.shape[0], self.p.shape[1])

    def lse(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        return torch.cat([torch.logsumexp(self._logits(rows, h, eps), dim=1) for rows in self._blocks()])

    def softmax_average(self, h: torch.Tensor, eps: float, lse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        return torch.cat([(self._logits(rows, h, eps) - lse[rows, None]).exp() @ values for rows in self._blocks()])

    def argmax(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([torch.argmax(self._logits(rows, h, eps), dim=1) for rows in self._blocks()])


class KeOpsReductions(_PairReductions):
    """KeOps ``LazyTensor`` reductions: the N x M logits are never stored (O(N + M) memory)."""

    label = "keops"

    def _logits(self, h: torch.Tensor, eps: float):
        from pykeops.torch import LazyTensor

        p_i = LazyTensor(self.p[:, None, :].contiguous())
        q_j = LazyTensor(self.q[None, :, :].contiguous())
        return LazyTensor(h[None, :, None].contiguous()) - (p_i - q_j).sqnorm2() / (2 * eps)

    def lse(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        return self._logits(h, eps).logsumexp(dim=1).view(-1)

    def softmax_average(self, h: torch.Tensor, eps: float, lse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        from pykeops.torch import LazyTensor

        logits = self._logits(h, eps) - LazyTensor(lse[:, None, None].contiguous())
        return (logits.exp() * LazyTensor(values[None, :, :].contiguous())).sum(dim=1)

    def argmax(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        with torch.no_grad():
            return self._logits(h, eps).argmax(dim=1).view(-1).long()


#: The exact implementations by backend name (:data:`backends.REDUCTION_BACKENDS`).
EXACT_REDUCTIONS: dict[str, type[_PairReductions]] = {"torch": DenseReductions, "keops": KeOpsReductions}


def reductions_for(p: torch.Tensor, q: torch.Tensor, backend: str) -> Reductions:
    """The exact reductions of the problem of features ``p`` (N, D) and ``q`` (M, D) (mm) on ``backend``
    (``"torch"`` or ``"keops"``; ``"auto"`` as :func:`backends.resolve`)."""
    return EXACT_REDUCTIONS[backends.resolve(backend)](p, q)


class SupportReductions(Reductions):
    """The reductions restricted to the kept pairs ``(support.rows[k], support.cols[k])`` of a sparse solution
    (:class:`~RobotSlicer.Logic.ot.sparse.Support`, CSR order), on the features ``p`` (N, D), ``q`` (M, D) (torch,
    any device). Rows without pairs give ``lse = -inf``, averages 0 and argmax 0. When the support carries the plan
    solved on it (``mass``, ``weights``), :meth:`stored_average` returns the matching from it in one sparse
    product."""

    label = "sparse"
    exact = False

    def __init__(self, support: Support, p: torch.Tensor, q: torch.Tensor) -> None:
        self.support, self.p, self.q = support, p, q

    @functools.cached_property
    def T(self) -> Reductions:  # noqa: N802
        return SupportReductions(self.support.transpose(), self.q, self.p)

    def _logits(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        diff = self.p[self.support.rows] - self.q[self.support.cols]
        return h[self.support.cols] - (diff * diff).sum(-1) / (2 * eps)

    def _row_lse(self, t: torch.Tensor) -> torch.Tensor:
        """``LSE_{j in support(i)} t_ij`` for the logits ``t`` of the kept pairs, shape (N,)."""
        rows, n = self.support.rows, self.support.n
        shift = torch.full((n,), -math.inf, dtype=t.dtype, device=t.device)
        shift = shift.scatter_reduce(0, rows, t.detach(), reduce="amax", include_self=True)
        safe = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
        sums = torch.zeros(n, dtype=t.dtype, device=t.device).index_add(0, rows, torch.exp(t - safe[rows]))
        return safe + torch.log(sums)

    def _average(self, t: torch.Tensor, lse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        weight = torch.exp(t - lse[self.support.rows])
        out = torch.zeros(self.support.n, values.shape[1], dtype=values.dtype, device=values.device)
        return out.index_add(0, self.support.rows, weight[:, None] * values[self.support.cols])

    def lse(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        return self._row_lse(self._logits(h, eps))

    def softmax_average(self, h: torch.Tensor, eps: float, lse: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        return self._average(self._logits(h, eps), lse, values)

    def row_average(self, h: torch.Tensor, eps: float, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = self._logits(h, eps)  # one evaluation: its cost dominates on large supports
        lse = self._row_lse(t)
        return lse, self._average(t, lse, values)

    def argmax(self, h: torch.Tensor, eps: float) -> torch.Tensor:
        with torch.no_grad():
            t = self._logits(h, eps)
            rows, cols, n = self.support.rows, self.support.cols, self.support.n
            best = torch.full((n,), -math.inf, dtype=t.dtype, device=t.device)
            best = best.scatter_reduce(0, rows, t, reduce="amax", include_self=True)
            hit = t >= best[rows]
            idx = torch.zeros(n, dtype=torch.int64, device=t.device)
            idx[rows[hit]] = cols[hit]
            return idx

    def stored_average(self, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """From the plan stored on the support (rows of 0 where no pair is kept, as :meth:`softmax_average`), in
        the dtype and on the device of ``values``; None when the support carries no plan."""
        support = self.support
        if support.weights is None:
            return None
        average = support.weights @ values.detach().double().cpu().numpy()
        return (torch.as_tensor(support.mass, dtype=values.dtype, device=values.device),
                torch.as_tensor(average, dtype=values.dtype, device=values.device))
