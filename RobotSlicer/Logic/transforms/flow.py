r"""The multi-Gaussian kernel sums of LDDMM on CPU: flows of many passive points, and the shooting with gradients.

A point ``x`` carried by the geodesic of :mod:`.lddmm` moves with ``dx/dt = v_t(x) = sum_j k(x, q_j(t)) p_j(t)``,
``k(x, q) = sum_s a_s exp(-|x - q|^2 / (2 sigma_s^2))`` (mm). :func:`velocity` evaluates that sum at (N, 3) points
for given control points ``q`` and momenta ``p`` (no gradients) on a :class:`PointBlocks` partition of the points,
computed once per flow; :func:`kernel_sum` is the same sum with first-order gradients (the shooting of
:func:`~.lddmm.fit_lddmm`), ``lddmm`` uses both where ``backend="auto"`` runs on CPU.

**Truncation.** As :func:`~RobotSlicer.Logic.backends.truncated_gaussian_sum`: scale ``s`` sums only the centres
within ``TRUNCATION_SIGMAS sigma_s`` of the bounding box of a block of points, so a dropped term weighs at most
``exp(-TRUNCATION_SIGMAS^2 / 2)`` (1.5e-8) of the same term at distance 0. Blocks are ``BLOCK`` consecutive points
(``COMPILED_BLOCK`` for the compiled sums below) in the k-d tree order of the points at the start of the flow (a
smooth flow keeps them compact); their boxes and neighbours are recomputed at every evaluation.

**Arithmetic.** In each block, coordinates are taken relative to the centre ``o`` of its box and the squared
distances come from one matrix product, ``d^2 = |x - o|^2 + |q - o|^2 - 2 (x - o) . (q - o)``: a rounding of about
``eps (|x - o|^2 + |q - o|^2)``, the order of the rounding of ``d^2`` itself for the centres that count. When every
``m_s = (sigma_0 / sigma_s)^2`` is an integer of at most :data:`MAX_POWER` for ``sigma_0`` one of the first four
multiples of the largest ``sigma_s`` (the lung kernel 3, 6, 9 mm: ``sigma_0`` = 18 mm, ``m`` = 36, 9, 4), each
pair takes one exponential ``u = exp(-d^2 / (2 sigma_0^2))`` and ``exp(-d^2 / (2 sigma_s^2)) = u^{m_s}`` by repeated
squaring (a relative rounding about ``m_s`` times that of ``u``: the order of the float32 exponential of the
scale's own exponent); otherwise one exponential per scale. Subnormal numbers are flushed to zero during the sums
(``torch.set_flush_denormal``; they are slow on CPU): a term below 1.2e-38 reads as 0.

**Gradients.** :func:`kernel_sum` is differentiable (first order) in the points, the centres and the values: the
forward pass keeps its kernel blocks ``K`` and ``K'`` (and ``K''`` on the control rows of :func:`kernel_sums`) for
the backward one (memory: two or three floats per kept pair).

**Compiled sums.** Where numba runs (:func:`compiled`: CPU tensors of one float type, three channels), the same
truncated sums are loops over the block's pairs (:mod:`.flow_kernels`: one exponential per pair and scale, no kernel
block in memory): :func:`velocity`, :func:`kernel_sum` and :func:`geodesic_sums` (LDDMM's velocity and momentum
force ``f_i = sum_j k'(q_i, q_j) <p_i, p_j> (q_i - q_j)`` at once, the backward recomputing the pairs). The torch
blocks above serve other devices, other channel counts and ``ROBOTSLICER_NUMBA=0``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from ..backends import TRUNCATION_SIGMAS, block_neighbours, kd_order
from ..kernels import MultiGaussianKernel
from . import flow_kernels

#: Points per block of the torch sums (their kernel blocks are matrix products: large blocks amortise the calls).
BLOCK = 512
#: Points per block of the compiled sums (a loop per pair: small blocks have small boxes, so fewer centres each).
COMPILED_BLOCK = 64
#: Largest exponent ``m_s`` computed by repeated squaring (else one exponential per scale).
MAX_POWER = 64


def power_plan(kernel: MultiGaussianKernel) -> tuple[float, tuple[int, ...]] | None:
    """``(sigma_0, (m_s, ...))`` with ``sigma_s = sigma_0 / sqrt(m_s)`` and integer ``m_s <= MAX_POWER``, for
    ``sigma_0`` = r max(sigma), r = 1..4; None when the kernel's scales have no such common base."""
    top = max(kernel.sigmas)
    for r in range(1, 5):
        ratios = [(r * top / s) ** 2 for s in kernel.sigmas]
        powers = [round(v) for v in ratios]
        if all(abs(v - m) < 1e-9 * v and 1 <= m <= MAX_POWER for v, m in zip(ratios, powers, strict=True)):
            return r * top, tuple(powers)
    return None


class PointBlocks:
    """The partition of (N, 3) points into blocks of at most ``size`` consecutive points in k-d tree order
    (:func:`~RobotSlicer.Logic.backends.kd_order`): ``order`` (N,) a permutation of the rows, ``starts`` the first
    position of each block in it. With ``split``, the rows before it and the others are ordered and blocked apart
    (a block holds rows of one side only; the first side comes first)."""

    def __init__(self, points: torch.Tensor, size: int | None = None, split: int = 0) -> None:
        if size is None:  # the block of the sums that will run: compiled ones on the CPU where numba runs
            size = COMPILED_BLOCK if flow_kernels.enabled() and points.device.type == "cpu" else BLOCK
        xs = points.detach().cpu().double().numpy()
        orders, starts = [], []
        for lo, hi in ((0, split), (split, len(xs))):
            if hi > lo:
                orders.append(lo + kd_order(xs[lo:hi]))
                starts.append(np.arange(lo, hi, int(size)))
        order = np.concatenate(orders) if orders else np.zeros(0, np.int64)
        self.order = torch.as_tensor(order, device=points.device)
        self.starts = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self.split = int(split)


def _block_kernel(d2: torch.Tensor, counts: np.ndarray, weights: list[tuple[float, ...]],
                  kernel: MultiGaussianKernel, plan: tuple[float, tuple[int, ...]] | None) -> list[torch.Tensor]:
    """For each coefficient set ``b`` of ``weights``: ``sum_s b_s exp(-d^2 / (2 sigma_s^2))`` restricted to the
    first ``counts[s]`` rows for scale ``s``, from the (n, B) ``d2`` of :func:`_exponents` (rows: centres by
    distance; overwritten); the module docstring's arithmetic."""
    if plan is None:
        terms = [torch.exp(d2[:n] * (-0.5 / (s * s))) for s, n in zip(kernel.sigmas, counts, strict=True)]
    else:
        powers = plan[1]
        squares = [torch.exp(d2)]  # squares[j] = u^(2^j), on the rows that need it
        for level in range(1, max(powers).bit_length()):
            rows = max((int(n) for m, n in zip(powers, counts, strict=True) if m >> level), default=0)
            squares.append(squares[-1][:rows].square())
        terms = []
        for m, n in zip(powers, counts, strict=True):
            bits = [j for j in range(m.bit_length()) if m >> j & 1]
            term = squares[bits[0]][:n]
            for j in bits[1:]:
                term = term * squares[j][:n]
            terms.append(term)
    widest = int(np.argmax(counts))  # its rows are all rows of d2: the sum starts from its term, scaled
    out = []
    for coefficients in weights:
        k = terms[widest] * coefficients[widest]
        for s, (term, b, n) in enumerate(zip(terms, coefficients, counts, strict=True)):
            if s != widest:
                k[:n].add_(term, alpha=b)
        out.append(k)
    return out


def _kernel_blocks(x: torch.Tensor, q: torch.Tensor, kernel: MultiGaussianKernel, blocks: PointBlocks,
                   weights: list[tuple[float, ...]], dtype: torch.dtype, extra: int | None = None
                   ) -> Iterator[tuple[int, int, torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]]:
    """``(start, stop, near, xl, cl, kernels)`` for each block of ``x`` (sorted by ``blocks.order``) that meets a
    centre: ``near`` the indices of its centres, ``xl``, ``cl`` the block's points and those centres relative to
    its box centre (float64), and the (len(near), stop - start) kernel blocks of :func:`_block_kernel` (rows:
    centres) in ``dtype``, one per coefficient set of ``weights`` (only the first ``extra`` of them for the blocks
    after ``blocks.split``). Call with denormals flushed and no gradients."""
    reaches = TRUNCATION_SIGMAS * np.asarray(kernel.sigmas, dtype=np.float64)
    plan = power_plan(kernel)
    xs = x.detach()[blocks.order].double()
    qd = q.detach().double()
    for start, stop, o, near, counts in block_neighbours(xs.cpu().numpy(), qd.cpu().numpy(), blocks.starts, reaches):
        if near.size == 0:
            continue
        origin = torch.as_tensor(o, dtype=torch.float64, device=x.device)
        near_t = torch.as_tensor(near, device=q.device)
        xl = xs[start:stop] - origin
        cl = qd[near_t] - origin
        sets = weights if start < blocks.split else weights[:extra]
        yield start, stop, near_t, xl, cl, _block_kernel(_exponents(xl, cl, plan, dtype), counts, sets, kernel, plan)


def _exponents(xl: torch.Tensor, cl: torch.Tensor, plan: tuple[float, tuple[int, ...]] | None,
               dtype: torch.dtype) -> torch.Tensor:
    """The (centres, points) squared distances ``|c - x|^2`` of a block from one float64 product of the rows
    ``(c, |c|^2, 1)`` and the columns ``(-2 x, 1, |x|^2)`` (local coordinates), in ``dtype``; with a power
    ``plan``, already times ``-1 / (2 sigma_0^2)`` (the exponent of ``u``)."""
    scale = 1.0 if plan is None else -0.5 / (plan[0] * plan[0])
    rows = torch.cat([cl, (cl * cl).sum(1, keepdim=True), torch.ones_like(cl[:, :1])], dim=1)
    columns = torch.cat([xl.T * (-2.0 * scale), torch.full_like(xl[:, :1].T, scale), (xl * xl).sum(1)[None] * scale])
    out = (rows @ columns).to(dtype)
    return out.clamp_(min=0.0) if plan is None else out.clamp_(max=0.0)


class _FlushDenormals:
    """Flush subnormal floats to zero inside the block (slow on CPU; every such term is below 1.2e-38)."""

    def __enter__(self) -> None:
        self.set = torch.set_flush_denormal(True)

    def __exit__(self, *exc: object) -> None:
        if self.set:
            torch.set_flush_denormal(False)


def velocity(x: torch.Tensor, q: torch.Tensor, p: torch.Tensor, kernel: MultiGaussianKernel,
             blocks: PointBlocks) -> torch.Tensor:
    """``v(x_i) = sum_j k(x_i, q_j) p_j`` at the (N, 3) points ``x`` (rows as when ``blocks`` was built) for
    centres ``q`` (C, 3) and values ``p`` (C, K) (the momenta: mm per unit time), shape (N, K); truncated and
    computed as the module docstring states. No gradients (:func:`kernel_sum` has them)."""
    if x.shape[0] == 0 or q.shape[0] == 0:
        return p.new_zeros((x.shape[0], p.shape[1]))
    if compiled(x, q, p):
        lists, scales = _neighbours(x, q, kernel, blocks)
        return torch.from_numpy(flow_kernels.velocity(x.detach().numpy(), blocks.order.numpy(), blocks.starts, lists,
                                                      q.detach().numpy(), p.detach().numpy(), *scales))
    out = p.new_zeros((x.shape[0], p.shape[1]))
    with torch.no_grad(), _FlushDenormals():
        sorted_out = torch.zeros_like(out)
        for start, stop, near, _, _, (k,) in _kernel_blocks(x, q, kernel, blocks, [kernel.weights], p.dtype, 1):
            sorted_out[start:stop] = (p[near].T @ k).T
        out[blocks.order] = sorted_out
    return out


class _KernelSum(torch.autograd.Function):
    r"""``S = K(x, q) V`` and, on the first ``rows`` rows of ``x``, ``T = K'(x, q) W`` with the slope kernel
    ``K' = sum_s a_s / sigma_s^2 exp(...)`` (LDDMM's force, when ``x`` starts with ``q``), by the blocks of
    :func:`_kernel_blocks`, keeping ``K``, ``K'`` and (first rows) ``K'' = sum_s a_s / sigma_s^4 exp(...)`` for
    the backward (the formulas of :class:`~RobotSlicer.Logic.backends._BlockGaussianSum`): with ``G = dL/dS``,
    ``H = dL/dT`` and ``A_ij = K'_ij <G_i, V_j> + K''_ij <H_i, W_j>``: ``dL/dV = K^T G``, ``dL/dW = K'^T H``,
    ``dL/dx_i = sum_j A_ij (q_j - x_i)``, ``dL/dq_j = sum_i A_ij (x_i - q_j)``. First-order only."""

    @staticmethod
    def forward(ctx, x, q, values, kernel, slope_values, rows):  # type: ignore[override]
        blocks = PointBlocks(x, split=rows)
        sets = [tuple(a / s ** (2 * n) for s, a in zip(kernel.sigmas, kernel.weights, strict=True)) for n in range(3)]
        kept = []
        with _FlushDenormals():
            sorted_out = values.new_zeros((x.shape[0], values.shape[1]))
            sorted_slope = slope_values.new_zeros((rows, slope_values.shape[1]))
            for start, stop, near, xl, cl, ks in _kernel_blocks(x, q, kernel, blocks, sets, values.dtype, 2):
                sorted_out[start:stop] = (values[near].T @ ks[0]).T
                if len(ks) == 3:
                    sorted_slope[start:stop] = (slope_values[near].T @ ks[1]).T
                kept.append((start, stop, near, xl.to(values.dtype), cl.to(values.dtype), ks))
        out = torch.empty_like(sorted_out)
        out[blocks.order] = sorted_out
        slope = torch.empty_like(sorted_slope)
        slope[blocks.order[:rows]] = sorted_slope
        ctx.save_for_backward(values, slope_values)
        ctx.kept, ctx.order, ctx.shapes, ctx.rows = kept, blocks.order, (x.shape, q.shape), rows
        return out, slope

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad, grad_slope):  # type: ignore[override]
        values, slope_values = ctx.saved_tensors
        need_x, need_q, need_v, _, need_w = ctx.needs_input_grad[:5]
        g_sorted = grad[ctx.order]
        h_sorted = grad_slope[ctx.order[:ctx.rows]]
        gx = grad.new_zeros(ctx.shapes[0]) if need_x else None
        gq = grad.new_zeros(ctx.shapes[1]) if need_q else None
        gv = torch.zeros_like(values) if need_v else None
        gw = torch.zeros_like(slope_values) if need_w else None
        with _FlushDenormals():
            for start, stop, near, xl, cl, ks in ctx.kept:
                g = g_sorted[start:stop]  # products as (small, .) @ (., .) on contiguous rows: the fast layout
                h = h_sorted[start:stop] if len(ks) == 3 else None
                if gv is not None:
                    gv.index_add_(0, near, (g.T.contiguous() @ ks[0].T).T)
                if gw is not None and h is not None:
                    gw.index_add_(0, near, (h.T.contiguous() @ ks[1].T).T)
                if gx is None and gq is None:
                    continue
                a = ks[1].mul_(values[near] @ g.T)  # (centres, points)
                if h is not None:
                    a.add_(ks[2].mul_(slope_values[near] @ h.T))
                if gx is not None:
                    gx[start:stop] = (cl.T.contiguous() @ a).T - xl * a.sum(0)[:, None]
                if gq is not None:
                    gq.index_add_(0, near, (xl.T.contiguous() @ a.T).T - cl * a.sum(1)[:, None])
        if gx is not None:
            gx_out = torch.empty_like(gx)
            gx_out[ctx.order] = gx
            gx = gx_out
        ctx.kept = None
        return gx, gq, gv, None, gw, None


def compiled(x: torch.Tensor, q: torch.Tensor, values: torch.Tensor) -> bool:
    """Whether the sums of ``x``, ``q`` and 3-channel ``values`` run in :mod:`.flow_kernels`: numba enabled
    (:func:`~.grid_kernels.enabled`), the three on the CPU in one float type (float32 or float64)."""
    return (flow_kernels.enabled() and values.ndim == 2 and values.shape[1] == 3
            and all(t.device.type == "cpu" and t.dtype == x.dtype for t in (q, values))
            and x.dtype in (torch.float32, torch.float64))


def _neighbours(x: torch.Tensor, q: torch.Tensor, kernel: MultiGaussianKernel, blocks: PointBlocks
                ) -> tuple[tuple, tuple[np.ndarray, np.ndarray]]:
    """The :func:`~.flow_kernels.neighbour_lists` of the blocks of ``x`` for the centres ``q`` and the kernel's
    ``(sigmas, weights)`` by increasing sigma (the order those lists need)."""
    by_width = np.argsort(np.asarray(kernel.sigmas, dtype=np.float64), kind="stable")
    sigmas = np.asarray(kernel.sigmas, dtype=np.float64)[by_width]
    weights = np.asarray(kernel.weights, dtype=np.float64)[by_width]
    lists = flow_kernels.neighbour_lists(x.detach().numpy(), blocks.order.numpy(), blocks.starts,
                                         q.detach().numpy(), TRUNCATION_SIGMAS * sigmas)
    return lists, (sigmas, weights)


class _GeodesicSums(torch.autograd.Function):
    r"""``(v, f)`` of :mod:`.flow_kernels` (compiled): ``v = K(x, q) p`` at every row of ``x`` and, on its first
    ``rows`` rows (the control points ``q`` themselves, momenta ``p``), the force
    ``f_i = sum_j k'(x_i, q_j) <p_i, p_j> (x_i - q_j)``; first-order backward by the adjoint kernel (the pairs
    recomputed, nothing kept but the neighbour lists)."""

    @staticmethod
    def forward(ctx, x, q, p, kernel, rows):  # type: ignore[override]
        blocks = PointBlocks(x, split=rows)
        lists, scales = _neighbours(x, q, kernel, blocks)
        control_blocks = int(np.searchsorted(blocks.starts, rows))
        args = (x.detach().numpy(), blocks.order.numpy(), blocks.starts, control_blocks, lists, q.detach().numpy(),
                p.detach().numpy(), *scales)
        v, f = flow_kernels.geodesic_forward(*args)
        ctx.args, ctx.rows = args, rows
        return torch.from_numpy(v), torch.from_numpy(f[:rows])

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_v, grad_f):  # type: ignore[override]
        full = grad_v.new_zeros(grad_v.shape)
        full[:ctx.rows] = grad_f
        gx, gq, gp = flow_kernels.geodesic_backward(*ctx.args, grad_v.contiguous().numpy(), full.numpy())
        ctx.args = None
        dtype = grad_v.dtype
        return (torch.from_numpy(gx), torch.from_numpy(gq).to(dtype), torch.from_numpy(gp).to(dtype), None, None)


def geodesic_sums(x: torch.Tensor, q: torch.Tensor, p: torch.Tensor, kernel: MultiGaussianKernel, rows: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum_j k(x_i, q_j) p_j, sum_j k'(x_i, q_j) <p_i, p_j> (x_i - q_j))``, the second on the first ``rows``
    rows of ``x``, which must be ``q`` (LDDMM's velocity and momentum force, ``k' = sum_s a_s / sigma_s^2
    exp(...)``): (N, 3) and (rows, 3), compiled (:func:`compiled` must hold), truncated as the module docstring
    states, differentiable (first order) in ``x``, ``q`` and ``p``."""
    if x.shape[0] == 0 or q.shape[0] == 0:
        return p.new_zeros((x.shape[0], 3)), p.new_zeros((rows, 3))
    return _GeodesicSums.apply(x, q, p, kernel, int(rows))


def kernel_sum(x: torch.Tensor, q: torch.Tensor, values: torch.Tensor, kernel: MultiGaussianKernel
               ) -> torch.Tensor:
    """``sum_j k(x_i, q_j) values_j``, (N, 3), (C, 3), (C, K) -> (N, K), truncated and computed as the module
    docstring states, differentiable (first order) in ``x``, ``q`` and ``values``."""
    if compiled(x, q, values):
        return geodesic_sums(x, q, values, kernel, 0)[0]
    return kernel_sums(x, q, values, kernel, values.new_zeros((q.shape[0], 0)), 0)[0]


def kernel_sums(x: torch.Tensor, q: torch.Tensor, values: torch.Tensor, kernel: MultiGaussianKernel,
                slope_values: torch.Tensor, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum_j k(x_i, q_j) values_j, sum_j k'(x_i, q_j) slope_values_j)``, the second on the first ``rows``
    points only (``k' = sum_s a_s / sigma_s^2 exp(...)``): (N, K) and (rows, K'), from the same kernel blocks;
    truncated and computed as the module docstring states, differentiable (first order) in every tensor."""
    if x.shape[0] == 0 or q.shape[0] == 0:
        return values.new_zeros((x.shape[0], values.shape[1])), values.new_zeros((rows, slope_values.shape[1]))
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in (x, q, values, slope_values))):
        if rows == 0:
            return velocity(x, q, values, kernel, PointBlocks(x)), values.new_zeros((0, slope_values.shape[1]))
        with torch.no_grad():
            return _KernelSum.apply(x, q, values, kernel, slope_values, rows)
    return _KernelSum.apply(x, q, values, kernel, slope_values, rows)


def serves(backend: str, device: torch.device) -> bool:
    """Whether the sums of this module stand for the kernel sums of ``backend`` (``"auto"`` on CPU)."""
    return backend == "auto" and device.type == "cpu"
