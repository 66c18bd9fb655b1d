"""The computational backends of the library: KeOps symbolic reductions, dense (row-chunked) torch and, for
Gaussian sums on CPU, truncated torch.

The N x M interactions of RobotSlicer have two exact implementations, named by :data:`REDUCTION_BACKENDS`:

- ``"keops"``: KeOps ``LazyTensor`` reductions. The N x M matrix is never stored: O(N + M) memory, on CPU and CUDA.
- ``"torch"``: dense torch, processed by blocks of rows (:func:`row_blocks`) so that at most ``BLOCK_ELEMENTS``
  pairs are held at once, on exact squared distances (:func:`sqdist_block`).

The matching layer's reductions (log-sum-exp, soft-max average, argmax of the Sinkhorn logits) are the classes of
:mod:`RobotSlicer.Logic.ot.reductions`, built on these names and helpers. This module holds the Gaussian sums of the
spline and LDDMM models (:func:`gaussian_sum`): with gradients on CPU, :class:`_BlockGaussianSum` recomputes its
blocks in a hand-written backward (O(block) memory; on CPU faster than KeOps's generic backward for an LDDMM
shooting).

Gaussian sums have a third implementation, ``"truncated"`` (:func:`truncated_gaussian_sum`): only the pairs closer
than ``TRUNCATION_SIGMAS`` kernel deviations, found by spatial blocks (each dropped term weighs at most
``exp(-TRUNCATION_SIGMAS^2 / 2)`` of the kernel peak): its cost grows with the pairs within that radius, not with
N x M. With gradients its blocks are :class:`_BlockGaussianSum` sub-blocks (same formulas, same recomputing
backward). ``"auto"`` uses it on CPU for large sums, with or without gradients (LDDMM shooting and fitting, spline
and LDDMM evaluation at points); ``"torch"`` stays the exact dense path.

:func:`keops_available` compiles one tiny kernel the first time it is called, logs the outcome, and remembers it.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from .errors import InputError

log = logging.getLogger(__name__)

#: Number of (i, j) pairs a torch block holds at once (times the feature dimension for squared distances).
BLOCK_ELEMENTS = 1 << 24

REDUCTION_BACKENDS = ("keops", "torch")


@functools.lru_cache(maxsize=1)
def keops_available() -> bool:
    """Whether KeOps imports and compiles a log-sum-exp reduction here; checked once per process, logged."""
    try:
        from pykeops.torch import LazyTensor

        x = torch.zeros(2, 3)
        lse = (-(LazyTensor(x[:, None, :]) - LazyTensor(x[None, :, :])).sqnorm2()).logsumexp(dim=1)
        ok = bool(torch.allclose(lse.view(-1), torch.full((2,), float(torch.log(torch.tensor(2.0))))))
    except Exception as exc:  # noqa: BLE001 - any failure to build KeOps means "use torch"
        log.warning("KeOps is unavailable (%s: %s); using the dense torch backend", type(exc).__name__, exc)
        return False
    if not ok:
        log.warning("KeOps compiled but returned a wrong value; using the dense torch backend")
        return False
    log.info("KeOps backend available")
    return True


def resolve(backend: str) -> str:
    """Map ``"auto"`` to ``"keops"`` when it works here, else ``"torch"``; validate explicit names."""
    if backend == "auto":
        return "keops" if keops_available() else "torch"
    if backend not in REDUCTION_BACKENDS:
        raise InputError(f"backend: expected one of {('auto',) + REDUCTION_BACKENDS}, got {backend!r}")
    if backend == "keops" and not keops_available():
        raise InputError("backend: 'keops' was requested but KeOps cannot compile on this machine")
    return backend


def row_blocks(n: int, m: int, d: int) -> list[slice]:
    """Slices of the ``n`` rows such that a block of the (N, M, D) difference tensor holds <= ``BLOCK_ELEMENTS``
    numbers (``m`` columns, ``d`` features)."""
    step = max(1, BLOCK_ELEMENTS // max(1, m * d))
    return [slice(s, min(s + step, n)) for s in range(0, n, step)]


def sqdist_block(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Exact squared distances ``|p_i - q_j|^2`` of a block, (N, D), (M, D) -> (N, M) in the squared units of the
    inputs (differences first: no cancellation at mm scale), one coordinate at a time (no (N, M, D) temporary)."""
    return sum((p[:, None, k] - q[None, :, k]) ** 2 for k in range(p.shape[1]))


def gaussian_sum(
    x: torch.Tensor,
    c: torch.Tensor,
    values: torch.Tensor,
    sigmas: Sequence[float],
    coefficients: Sequence[float],
    backend: str,
) -> torch.Tensor:
    """``sum_j k(x_i, c_j) values_j`` with the multi-Gaussian kernel ``k = sum_s a_s exp(-|x - c|^2 / (2 s^2))``.

    Shapes: ``x`` (N, 3), ``c`` (M, 3), ``values`` (M, K); returns (N, K). ``sigmas`` in the units of ``x``.
    """
    if backend == "truncated":
        return truncated_gaussian_sum(x, c, values, sigmas, coefficients)
    if backend == "keops":
        from pykeops.torch import LazyTensor

        d2 = (LazyTensor(x[:, None, :].contiguous()) - LazyTensor(c[None, :, :].contiguous())).sqnorm2()
        k = sum(a * (-d2 / (2.0 * s * s)).exp() for s, a in zip(sigmas, coefficients, strict=True))
        return (k * LazyTensor(values[None, :, :].contiguous())).sum(dim=1)
    return _BlockGaussianSum.apply(x, c, values, tuple(sigmas), tuple(coefficients))


def _gaussian_blocks(x: torch.Tensor, c: torch.Tensor, sigmas: tuple[float, ...], coefficients: tuple[float, ...],
                     slope: bool) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor | None]]:
    """Row blocks of the kernel matrix ``K_ij = sum_s a_s exp(-|x_i - c_j|^2 / (2 s^2))`` and, with ``slope``, of
    ``K'_ij = sum_s a_s / s^2 exp(...)`` (so that ``grad_x K_ij = -K'_ij (x_i - c_j)``); one exp per scale."""
    for rows in row_blocks(x.shape[0], c.shape[0], x.shape[1]):
        d2 = sqdist_block(x[rows], c)
        k = torch.zeros_like(d2)
        k_slope = torch.zeros_like(d2) if slope else None
        for s, a in zip(sigmas, coefficients, strict=True):
            e = torch.exp((d2 * (-0.5 / (s * s))).clamp_(min=EXPONENT_FLOOR))
            torch.nn.functional.threshold(e, _FLOOR_TERM, 0.0, inplace=True)
            k.add_(e, alpha=a)
            if k_slope is not None:
                k_slope.add_(e, alpha=a / (s * s))
        yield rows, k, k_slope


class _BlockGaussianSum(torch.autograd.Function):
    r"""Dense torch multi-Gaussian sum ``S = K(x, c) V`` in row blocks, with a hand-written backward that recomputes
    the blocks instead of storing them (autograd through the blocks would hold every (N, M) intermediate: GBs for
    an LDDMM shooting); with ``keep`` (small sub-blocks of the truncated sum) the forward keeps ``K`` and ``K'``
    for the backward instead. With ``G = dL/dS`` and ``A_ij = K'_ij <G_i, V_j>``::

        dL/dV = K^T G,   dL/dx_i = sum_j A_ij c_j - x_i sum_j A_ij,   dL/dc_j = sum_i A_ij x_i - c_j sum_i A_ij.

    First-order only (the LDDMM objective needs no second derivatives: its force is explicit).
    """

    @staticmethod
    def forward(ctx, x, c, values, sigmas, coefficients, keep=False):  # type: ignore[override]
        ctx.save_for_backward(x, c, values)
        ctx.scales = (sigmas, coefficients)
        slope = keep and (ctx.needs_input_grad[0] or ctx.needs_input_grad[1])
        kept = []
        out = values.new_empty((x.shape[0], values.shape[1]))
        for rows, k, k_slope in _gaussian_blocks(x, c, sigmas, coefficients, slope=slope):
            out[rows] = k @ values
            if keep:
                kept.append((rows, k, k_slope))
        ctx.kept = kept if keep else None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # type: ignore[override]
        x, c, values = ctx.saved_tensors
        need_x, need_c, need_v = ctx.needs_input_grad[:3]
        gx = torch.zeros_like(x) if need_x else None
        gc = torch.zeros_like(c) if need_c else None
        gv = torch.zeros_like(values) if need_v else None
        kept = ctx.kept
        for rows, k, k_slope in kept or _gaussian_blocks(x, c, *ctx.scales, slope=need_x or need_c):
            g = grad[rows]
            if gv is not None:
                gv += k.T @ g
            if k_slope is not None:
                a = k_slope * (g @ values.T) if kept else k_slope.mul_(g @ values.T)
                if gx is not None:
                    gx[rows] = a @ c - x[rows] * a.sum(1, keepdim=True)
                if gc is not None:
                    gc += a.T @ x[rows] - c * a.sum(0)[:, None]
        return gx, gc, gv, None, None, None


#: Kernel terms with an exponent below this are set to 0 without calling exp on it (exp(-80) = 1.8e-35: nothing
#: beside a term near 1; float32 exp of underflowing exponents is slow on CPU, subnormal arithmetic).
EXPONENT_FLOOR = -80.0
_FLOOR_TERM = 1.001 * math.exp(EXPONENT_FLOOR)

#: Up to this many (i, j) pairs, "auto" kernel sums use dense torch blocks (no KeOps compile needed).
TORCH_MAX_PAIRS = 1_000_000

#: Above this many (i, j) pairs, "auto" kernel sums on CPU use the truncated sum (with or without gradients).
CPU_TRUNCATED_MIN_PAIRS = 250_000

#: Truncation radius of :func:`truncated_gaussian_sum`, in kernel deviations: a dropped term weighs at most
#: ``exp(-TRUNCATION_SIGMAS^2 / 2) = 1.5e-8`` of a term at distance 0.
TRUNCATION_SIGMAS = 6.0

#: Points per spatial block of :func:`truncated_gaussian_sum`.
TRUNCATED_BLOCK = 128


def kd_order(points: np.ndarray) -> np.ndarray:
    """The rows of the (N, D) numpy ``points`` in the leaf order of scipy's ``cKDTree`` (leaves of at most 64
    points), int64: consecutive rows of the order are neighbours in space, so that cutting it every ``size`` rows
    gives spatially compact blocks (:func:`spatial_blocks`, the truncated sums, ``transforms.flow``)."""
    from scipy.spatial import cKDTree

    return np.asarray(cKDTree(points, leafsize=64).indices, dtype=np.int64)


def spatial_blocks(points: np.ndarray, size: int) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """Spatially coherent blocks of at most ``size`` of the (N, 3) numpy ``points`` (:func:`kd_order` cut every
    ``size`` rows): yields ``(rows, centre, radius)`` with ``rows`` the indices of a block, ``centre`` their mean and
    ``radius`` their largest distance to it (units of ``points``)."""
    order = kd_order(points)
    for start in range(0, len(order), size):
        rows = order[start:start + size]
        centre = points[rows].mean(axis=0)
        yield rows, centre, float(np.sqrt(((points[rows] - centre) ** 2).sum(1).max()))


#: Blocks whose box-to-centre distances :func:`block_neighbours` computes at once (bounds a (chunk, C, 3) array).
_DISTANCE_PAIRS = 1 << 22


def block_neighbours(xs: np.ndarray, cs: np.ndarray, starts: np.ndarray, reaches: np.ndarray
                     ) -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
    """For each block ``xs[start:stop]`` of the (N, 3) float64 points (``starts``: the first row of each block;
    ``stop``: the next start, or N): ``(start, stop, o, near, counts)`` with ``o`` the centre of its bounding box,
    ``near`` the centres ``cs`` within ``max(reaches)`` of that box sorted by that distance (stable), and
    ``counts[s]`` how many of them lie within ``reaches[s]`` of it (every other centre is farther than
    ``reaches[s]`` from every point of the block). A centre's distance to a box is the norm of its per-axis gaps
    ``max(lo - c, 0) + max(c - hi, 0)``; the distances are computed for chunks of blocks at once."""
    lo = torch.as_tensor(np.minimum.reduceat(xs, starts, axis=0))
    hi = torch.as_tensor(np.maximum.reduceat(xs, starts, axis=0))
    centres = torch.as_tensor(cs)[None]
    radius = torch.as_tensor(np.asarray(reaches, dtype=np.float64))
    stops = np.append(starts[1:], len(xs))
    step = max(1, _DISTANCE_PAIRS // max(1, 3 * len(cs)))
    for first in range(0, len(starts), step):
        low, high = lo[first:first + step, None], hi[first:first + step, None]
        gap = (low - centres).clamp_(min=0.0) + (centres - high).clamp_(min=0.0)
        distance, by_distance = gap.square_().sum(-1).sqrt_().sort(dim=1, stable=True)
        within = torch.searchsorted(distance, radius.expand(len(distance), -1).contiguous(), right=True).numpy()
        order = by_distance.numpy()
        for row in range(len(distance)):
            yield (int(starts[first + row]), int(stops[first + row]), ((low[row, 0] + high[row, 0]) / 2).numpy(),
                   order[row, :within[row].max(initial=0)], within[row])


def _truncated_neighbours(x: torch.Tensor, c: torch.Tensor, reaches: np.ndarray
                          ) -> tuple[np.ndarray, list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]]:
    """Blocks of ``TRUNCATED_BLOCK`` consecutive points of ``x`` in k-d tree leaf order (the order of
    :func:`spatial_blocks`) and their neighbouring centres ``c``: ``(order, blocks)``, each block
    ``order[start:stop]`` with the ``(start, stop, o, near, counts)`` of :func:`block_neighbours`. Recomputed at
    each call: the centres move during a shooting."""
    xs = x.detach().cpu().double().numpy()
    order = kd_order(xs)
    starts = np.arange(0, len(order), TRUNCATED_BLOCK)
    return order, list(block_neighbours(xs[order], c.detach().cpu().double().numpy(), starts, reaches))


#: With gradients, :func:`truncated_gaussian_sum` keeps its kernel blocks for the backward pass (instead of
#: recomputing them) when they hold at most this many (i, j) pairs in all.
TRUNCATED_KEPT_PAIRS = 1 << 23


def truncated_gaussian_sum(x: torch.Tensor, c: torch.Tensor, values: torch.Tensor, sigmas: Sequence[float],
                           coefficients: Sequence[float]) -> torch.Tensor:
    r""":func:`gaussian_sum` without the pairs farther than ``TRUNCATION_SIGMAS`` deviations, shape (N, K);
    differentiable in ``x``, ``c`` and ``values``.

    The points ``x`` are cut into spatially coherent blocks of ``TRUNCATED_BLOCK`` (k-d tree leaf order, as
    :func:`spatial_blocks`); a block meets the centres within ``TRUNCATION_SIGMAS max(sigma)`` of its bounding box
    (redone at each call), sorted by that distance: every other centre lies farther than
    ``TRUNCATION_SIGMAS max(sigma)`` from every point of the block. Each block is dense torch on coordinates
    relative to its box centre.

    Without gradients, scale ``sigma_s`` only sums the prefix of the centres within ``TRUNCATION_SIGMAS sigma_s``
    of the box; with them, each block is one :class:`_BlockGaussianSum` over its centres (all scales: the same
    formulas as the dense path, blocks kept for the backward up to ``TRUNCATED_KEPT_PAIRS`` pairs in all, else
    recomputed) and autograd gathers the blocks.

    Bound: a dropped term ``a_s exp(-d^2 / (2 sigma_s^2)) v_j`` (or its derivative in ``x``, ``c``) has
    ``d >= TRUNCATION_SIGMAS sigma_s``, so it weighs at most ``exp(-TRUNCATION_SIGMAS^2 / 2)`` of the same term
    at ``d = 0``. Otherwise the terms are those of the dense path (exponents floored at ``EXPONENT_FLOOR``);
    points farther than the radius from every centre get 0 (KeOps would return the float32 underflow of their
    terms).
    """
    if x.shape[0] == 0 or c.shape[0] == 0:
        return _BlockGaussianSum.apply(x, c, values, tuple(sigmas), tuple(coefficients))
    reaches = TRUNCATION_SIGMAS * np.asarray(sigmas, dtype=np.float64)
    order, blocks = _truncated_neighbours(x, c, reaches)
    order_t = torch.as_tensor(order, device=x.device)
    xp = x[order_t]
    parts = []
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x, c, values)):
        keep = sum((stop - start) * len(near) for start, stop, _, near, _ in blocks) <= TRUNCATED_KEPT_PAIRS
        for start, stop, o, near, _ in blocks:
            origin = torch.as_tensor(o, dtype=x.dtype, device=x.device)
            near_t = torch.as_tensor(near, device=c.device)
            parts.append(_BlockGaussianSum.apply(xp[start:stop] - origin, c[near_t] - origin.to(c.device),
                                                 values[near_t], tuple(sigmas), tuple(coefficients), keep))
        out = torch.cat(parts)
        return out.new_zeros(out.shape).index_copy(0, order_t, out)
    for start, stop, o, near, counts in blocks:
        part = values.new_zeros((stop - start, values.shape[1]))
        parts.append(part)
        if near.size == 0:
            continue
        origin = torch.as_tensor(o, dtype=x.dtype, device=x.device)
        near_t = torch.as_tensor(near, device=c.device)
        d2 = sqdist_block(xp[start:stop] - origin, c[near_t] - origin.to(c.device)).to(values.dtype)
        block = values[near_t]
        for s, a, n in zip(sigmas, coefficients, counts, strict=True):
            e = torch.exp((d2[:, :n] * (-0.5 / (s * s))).clamp_(min=EXPONENT_FLOOR))
            torch.nn.functional.threshold(e, _FLOOR_TERM, 0.0, inplace=True)
            part.addmm_(e, block[:n], alpha=a)
    out = torch.cat(parts)
    return out.new_empty(out.shape).index_copy_(0, order_t, out)


def choose(pairs: int, backend: str = "auto", *, device: torch.device | None = None) -> str:
    """Reduction backend for a kernel sum over ``pairs`` (i, j) pairs: on CPU ``"truncated"`` above
    ``CPU_TRUNCATED_MIN_PAIRS`` (with or without gradients: its blocks are :class:`_BlockGaussianSum` sub-blocks,
    whose hand-written backward beats KeOps's on CPU); otherwise small or KeOps-less problems use torch, large
    ones KeOps. ``"torch"`` stays the exact dense path."""
    if backend == "auto":
        if device is not None and device.type == "cpu" and pairs > CPU_TRUNCATED_MIN_PAIRS:
            return "truncated"
        if pairs <= TORCH_MAX_PAIRS:
            return "torch"
        return "keops" if keops_available() else "torch"
    return backend if backend == "truncated" else resolve(backend)
