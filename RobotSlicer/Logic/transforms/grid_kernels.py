r"""Compiled CPU kernels of the grid operations of :mod:`.grids`: trilinear sampling, splatting and the separable
Gaussian filter, each with its adjoint, as loops over points or grid lines compiled by numba.

The definitions are those of :mod:`.grids` (torch's ``grid_sample`` conventions for sampling), written as one pass
over the points or the grid instead of the dozens of whole-array tensor operations that torch needs for them; only
the order of floating-point sums differs. Points ``x`` (N, 3) are world mm; each kernel takes the grid's node counts
``shape``, ``origin`` (mm) and ``inverse = 1 / spacing`` and works in grid units ``t = (x - origin) / spacing``
(float64); fields are flat ``(C, nodes)`` arrays in the grid's C order (``[i, j, k]`` along L, P, S). Every axis
of a grid has at least two nodes here (:func:`usable` says when a call may come here).

- **Sampling** (border values outside): per axis ``a = clamp(t, 0, n - 1)``, the cell ``l = min(floor(a), n - 2)``
  and ``f = a - l``; the value is ``sum_c w_c F[c]`` over the cell's 8 corners, ``w_c`` the products of ``1 - f``
  or ``f``. Its gradient in ``t`` is that of the trilinear interpolant inside the cell, and zero along an axis
  whose coordinate was clamped (``t <= 0`` or ``t >= n - 1``, as ``grid_sample``); in the field it is the splat of
  the incoming gradient with the same weights.
- **Splatting** (mass outside the grid lost): per axis the cell ``l = clamp(floor(t), 0, n - 2)``, ``r = t - l``
  and the hats ``h_0 = max(0, 1 - |r|)``, ``h_1 = max(0, 1 - |r - 1|)`` (the trilinear weights inside the grid, zero
  beyond one cell outside), with their right derivatives as slopes: the adjoint is the hat-weighted gather of the
  incoming gradient, and its gradient in ``t`` uses the slopes.
- **Filtering**: ``out[i] = sum_o taps[r + o] in[i + o]`` along each axis in turn, zero outside (a symmetric filter:
  self-adjoint).
- **Squaring** (one step of the exponential's scaling and squaring): ``u + u o (id + u)`` at every node, sampled as
  above at the node displaced by ``u``, and its adjoint in one pass per node (the direct term, the splat of the
  incoming gradient at the displaced node, the transposed derivative of the sampled ``u``).
- **Mismatch**: the density fit's L1 or squared L2 sum of ``s (D - T)`` with its gradient in ``D``, in one pass.

Points and slices are processed in parallel on as many threads as torch uses (:func:`kernels`); the scatters (splat,
the field gradient of sampling) run serially, as their targets collide.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import torch

try:  # numba is a dependency; without it (or with ROBOTSLICER_NUMBA=0) the torch implementations of .grids run
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None


_FLOATS = (torch.float32, torch.float64)


def enabled() -> bool:
    """Whether the compiled kernels may be used: numba imports and ``ROBOTSLICER_NUMBA`` is not ``0``."""
    return numba is not None and os.environ.get("ROBOTSLICER_NUMBA", "1") != "0"


def usable(shape: tuple[int, ...], *tensors) -> bool:  # noqa: ANN002 (torch tensors)
    """Whether a grid operation on ``tensors`` over a grid of ``shape`` runs here: :func:`enabled`, every tensor on
    the CPU in float32 or float64, and at least two nodes along each axis."""
    if not enabled() or len(shape) != 3 or min(shape) < 2:
        return False
    return all(t.device.type == "cpu" and t.dtype in _FLOATS for t in tensors)


_BUILT: dict[bool, SimpleNamespace] = {}


def kernels() -> SimpleNamespace:
    """The kernels for torch's thread count (``torch.get_num_threads()``): with one thread, loops compiled without
    parallelism, so that no thread pool is started (an idle pool's threads spin for a while after every parallel
    loop: on a machine shared by single-threaded workers they would take the other workers' cores); with more, the
    parallel loops on that many threads of numba's pool (at most its size). The scatters are serial in both."""
    threads = torch.get_num_threads()
    parallel = threads > 1
    if parallel:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    if parallel not in _BUILT:
        _BUILT[parallel] = _build(parallel)
    return _BUILT[parallel]


if numba is not None:
    _jit = njit(cache=True, nogil=True)

    @_jit
    def _cell(t: float, n: int) -> tuple[int, float, float]:
        """Sampling along one axis: the cell's lower node, the offset in it and the clamp derivative (0 or 1)."""
        if t <= 0.0:
            return 0, 0.0, 0.0
        if t >= n - 1.0:
            return n - 2, 1.0, 0.0
        low = min(int(math.floor(t)), n - 2)
        return low, t - low, 1.0

    @_jit
    def _sampling_cell(points: np.ndarray, i: int, shape: np.ndarray, origin: np.ndarray, inverse: float
                       ) -> tuple[int, float, float, float, float, float, float]:
        """Sampling at ``points[i]``: the flat index of its cell's lower corner, the offsets ``f`` in the cell
        and the clamp derivatives ``d`` (0 or 1) along L, P, S (:func:`_cell`)."""
        l0, f0, d0 = _cell((points[i, 0] - origin[0]) * inverse, shape[0])
        l1, f1, d1 = _cell((points[i, 1] - origin[1]) * inverse, shape[1])
        l2, f2, d2 = _cell((points[i, 2] - origin[2]) * inverse, shape[2])
        return (l0 * shape[1] + l1) * shape[2] + l2, f0, f1, f2, d0, d1, d2

    @_jit
    def _corners(f: np.ndarray, b: int, s0: int, s1: int) -> tuple[float, float, float, float, float, float,
                                                                      float, float]:
        """The values of the flat array ``f`` at the 8 corners of the cell of lower corner ``b`` (strides ``s0``,
        ``s1`` along L, P), corner ``(a, b, c)`` the ``4 a + 2 b + c``-th."""
        return (f[b], f[b + 1], f[b + s1], f[b + s1 + 1], f[b + s0], f[b + s0 + 1], f[b + s0 + s1],
                f[b + s0 + s1 + 1])

    @_jit
    def _add_corners(o: np.ndarray, b: int, s0: int, s1: int, u0: float, u1: float, v0: float, v1: float,
                     w0: float, w1: float, value: float) -> None:
        """``o`` += ``value`` times the separable weights ``u_a v_b w_c`` at the 8 corners of the cell of lower
        corner ``b`` (as :func:`_corners`)."""
        o[b] += u0 * v0 * w0 * value
        o[b + 1] += u0 * v0 * w1 * value
        o[b + s1] += u0 * v1 * w0 * value
        o[b + s1 + 1] += u0 * v1 * w1 * value
        o[b + s0] += u1 * v0 * w0 * value
        o[b + s0 + 1] += u1 * v0 * w1 * value
        o[b + s0 + s1] += u1 * v1 * w0 * value
        o[b + s0 + s1 + 1] += u1 * v1 * w1 * value

    @_jit
    def _interpolated(f: np.ndarray, b: int, s0: int, s1: int, f0: float, f1: float, f2: float) -> float:
        """The trilinear value in the cell of lower corner ``b`` of the flat array ``f`` at offsets ``f0, f1, f2``."""
        c000, c001, c010, c011, c100, c101, c110, c111 = _corners(f, b, s0, s1)
        g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
        low = g1 * (g2 * c000 + f2 * c001) + f1 * (g2 * c010 + f2 * c011)
        high = g1 * (g2 * c100 + f2 * c101) + f1 * (g2 * c110 + f2 * c111)
        return g0 * low + f0 * high

    @_jit
    def _slopes(f: np.ndarray, b: int, s0: int, s1: int, f0: float, f1: float, f2: float
                ) -> tuple[float, float, float]:
        """The derivatives of :func:`_interpolated` in the three offsets (per grid unit, inside the cell)."""
        c000, c001, c010, c011, c100, c101, c110, c111 = _corners(f, b, s0, s1)
        g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
        low = g1 * (g2 * c000 + f2 * c001) + f1 * (g2 * c010 + f2 * c011)
        high = g1 * (g2 * c100 + f2 * c101) + f1 * (g2 * c110 + f2 * c111)
        along1 = g0 * ((g2 * c010 + f2 * c011) - (g2 * c000 + f2 * c001)) + f0 * (
            (g2 * c110 + f2 * c111) - (g2 * c100 + f2 * c101))
        along2 = g0 * (g1 * (c001 - c000) + f1 * (c011 - c010)) + f0 * (g1 * (c101 - c100) + f1 * (c111 - c110))
        return high - low, along1, along2

    @_jit
    def _node_cell(u: np.ndarray, i: int, j: int, k: int, n: int, shape: np.ndarray, inverse: float
                   ) -> tuple[int, float, float, float, float, float, float]:
        """:func:`_sampling_cell` at node ``(i, j, k)`` (flat index ``n``) displaced by ``u[:, n]`` (mm): grid units
        ``index + u * inverse``."""
        l0, f0, d0 = _cell(i + u[0, n] * inverse, shape[0])
        l1, f1, d1 = _cell(j + u[1, n] * inverse, shape[1])
        l2, f2, d2 = _cell(k + u[2, n] * inverse, shape[2])
        return (l0 * shape[1] + l1) * shape[2] + l2, f0, f1, f2, d0, d1, d2

    @_jit
    def square_backward(u: np.ndarray, shape: np.ndarray, inverse: float, grad: np.ndarray, out: np.ndarray
                        ) -> None:
        """``out`` (3, nodes) = the gradient in ``u`` of ``sum grad * (u + u o (id + u))`` (:func:`square_forward`):
        ``grad`` itself, its splat at the displaced nodes with the sampling weights, and at each node the
        transposed derivative of the sampled ``u`` times ``grad`` (per mm; zero along a clamped coordinate). One
        pass computes each node's cell once for both; serial, as the splat's corners collide."""
        s1, s0 = shape[2], shape[1] * shape[2]
        out[:] = grad
        for i in range(shape[0]):
            for j in range(shape[1]):
                for k in range(shape[2]):
                    n = i * s0 + j * s1 + k
                    b, f0, f1, f2, d0, d1, d2 = _node_cell(u, i, j, k, n, shape, inverse)
                    a0 = a1 = a2 = 0.0
                    for c in range(3):
                        w = grad[c, n]
                        e0, e1, e2 = _slopes(u[c], b, s0, s1, f0, f1, f2)
                        a0 += w * e0
                        a1 += w * e1
                        a2 += w * e2
                        _add_corners(out[c], b, s0, s1, 1.0 - f0, f0, 1.0 - f1, f1, 1.0 - f2, f2, w)
                    out[0, n] += a0 * d0 * inverse
                    out[1, n] += a1 * d1 * inverse
                    out[2, n] += a2 * d2 * inverse

    @_jit
    def sample_field_gradient(shape: np.ndarray, origin: np.ndarray, inverse: float, points: np.ndarray,
                              grad: np.ndarray, out: np.ndarray) -> None:
        """``out`` (C, nodes) += the adjoint of sampling at ``t`` applied to ``grad`` (N, C): each ``grad[i]``
        spread on the 8 corners of its cell with the sampling weights (serial: the corners of points collide)."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in range(points.shape[0]):
            b, f0, f1, f2, _, _, _ = _sampling_cell(points, i, shape, origin, inverse)
            for k in range(grad.shape[1]):
                _add_corners(out[k], b, s0, s1, 1.0 - f0, f0, 1.0 - f1, f1, 1.0 - f2, f2, grad[i, k])

    @_jit
    def _hats(t: float, n: int) -> tuple[int, float, float, float, float]:
        """Splatting along one axis: the cell's lower node, the hats of its two nodes and their right slopes."""
        low = min(max(int(math.floor(t)), 0), n - 2)
        r = t - low
        h0 = max(0.0, 1.0 - abs(r))
        h1 = max(0.0, 1.0 - abs(r - 1.0))
        d0 = (1.0 if -1.0 <= r < 0.0 else 0.0) - (1.0 if 0.0 <= r < 1.0 else 0.0)
        d1 = (1.0 if -1.0 <= r - 1.0 < 0.0 else 0.0) - (1.0 if 0.0 <= r - 1.0 < 1.0 else 0.0)
        return low, h0, h1, d0, d1

    @_jit
    def _splatting_cell(points: np.ndarray, i: int, shape: np.ndarray, origin: np.ndarray, inverse: float
                        ) -> tuple[int, float, float, float, float, float, float, float, float, float, float,
                                   float, float]:
        """Splatting at ``points[i]``: the flat index of its cell's lower corner, then the two hats along L, P, S
        (``a``, ``b``, ``c``) and their slopes (:func:`_hats`)."""
        l0, a0, a1, da0, da1 = _hats((points[i, 0] - origin[0]) * inverse, shape[0])
        l1, b0, b1, db0, db1 = _hats((points[i, 1] - origin[1]) * inverse, shape[1])
        l2, c0, c1, dc0, dc1 = _hats((points[i, 2] - origin[2]) * inverse, shape[2])
        return ((l0 * shape[1] + l1) * shape[2] + l2, a0, a1, b0, b1, c0, c1, da0, da1, db0, db1, dc0, dc1)

    @_jit
    def splat_forward(shape: np.ndarray, origin: np.ndarray, inverse: float, points: np.ndarray, values: np.ndarray,
                      out: np.ndarray) -> None:
        """``out`` (K, nodes) += ``values[i]`` (N, K) spread on the 8 nodes around ``t[i]`` with the hats."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in range(points.shape[0]):
            b, a0, a1, b0, b1, c0, c1, _, _, _, _, _, _ = _splatting_cell(points, i, shape, origin, inverse)
            if a0 + a1 == 0.0 or b0 + b1 == 0.0 or c0 + c1 == 0.0:
                continue
            for k in range(values.shape[1]):
                _add_corners(out[k], b, s0, s1, a0, a1, b0, b1, c0, c1, values[i, k])

    @njit(cache=True, nogil=True, fastmath={"reassoc"})  # the sums may be reassociated: vectorised
    def mismatch(density: np.ndarray, target: np.ndarray, scale: float, squared: bool, grad: np.ndarray) -> float:
        """``sum |s (D - T)|`` (``squared`` False) or ``sum (s (D - T))^2`` of flat arrays ``D``, ``T``, summed in
        float64, with its gradient in ``D`` written to ``grad``: ``s sign(D - T)`` or ``2 s^2 (D - T)``."""
        total = 0.0
        if squared:
            factor = 2.0 * scale * scale
            for i in range(density.shape[0]):
                d = density[i] - target[i]
                total += d * d
                grad[i] = factor * d
            return scale * scale * total
        for i in range(density.shape[0]):
            d = density[i] - target[i]
            total += abs(d)
            grad[i] = scale * ((d > 0) - (d < 0))
        return scale * total


def _build(parallel: bool) -> SimpleNamespace:
    """The kernels, their point and slice loops compiled with (``numba.prange``) or without parallelism (the
    variants are cached apart: ``loop`` is part of each function's closure, which numba's cache key includes)."""
    loop = prange if parallel else range
    jit = njit(cache=True, nogil=True, parallel=parallel)

    @jit
    def sample_forward(field: np.ndarray, shape: np.ndarray, origin: np.ndarray, inverse: float, points: np.ndarray,
                       out: np.ndarray) -> None:
        """``out[i, k]``: the trilinear value of channel ``k`` of ``field`` (C, nodes) at ``points[i]`` (border)."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in loop(points.shape[0]):
            b, f0, f1, f2, _, _, _ = _sampling_cell(points, i, shape, origin, inverse)
            for k in range(field.shape[0]):
                out[i, k] = _interpolated(field[k], b, s0, s1, f0, f1, f2)

    @jit
    def sample_points_gradient(field: np.ndarray, shape: np.ndarray, origin: np.ndarray, inverse: float,
                               points: np.ndarray, grad: np.ndarray, out: np.ndarray) -> None:
        """``out[i]``: the gradient in ``t[i]`` (per grid unit) of ``sum_k grad[i, k] value_k(t[i])``, ``t[i]``
        the grid units of ``points[i]``."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in loop(points.shape[0]):
            b, f0, f1, f2, d0, d1, d2 = _sampling_cell(points, i, shape, origin, inverse)
            a0 = a1 = a2 = 0.0
            for k in range(field.shape[0]):
                e0, e1, e2 = _slopes(field[k], b, s0, s1, f0, f1, f2)
                w = grad[i, k]
                a0 += w * e0
                a1 += w * e1
                a2 += w * e2
            out[i, 0] = a0 * d0
            out[i, 1] = a1 * d1
            out[i, 2] = a2 * d2

    @jit
    def square_forward(u: np.ndarray, shape: np.ndarray, inverse: float, out: np.ndarray) -> None:
        """``out`` (3, nodes) = ``u + u o (id + u)``: each node's ``u`` plus the trilinear value of ``u`` at the
        node displaced by it (border values; ``u`` in mm, ``inverse = 1 / spacing``), one squaring of the
        exponential."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in loop(shape[0]):
            for j in range(shape[1]):
                for k in range(shape[2]):
                    n = i * s0 + j * s1 + k
                    b, f0, f1, f2, _, _, _ = _node_cell(u, i, j, k, n, shape, inverse)
                    for c in range(3):
                        out[c, n] = u[c, n] + _interpolated(u[c], b, s0, s1, f0, f1, f2)

    @jit
    def splat_backward(shape: np.ndarray, origin: np.ndarray, inverse: float, points: np.ndarray,
                       values: np.ndarray, grad: np.ndarray, grad_points: np.ndarray, grad_values: np.ndarray,
                       want_points: bool, want_values: bool) -> None:
        """The adjoint of :func:`splat_forward` applied to ``grad`` (K, nodes): ``grad_values[i, k]`` the
        hat-weighted gather of ``grad[k]`` at ``t[i]``; ``grad_points[i]`` (per grid unit) the gradient in ``t[i]``
        of ``sum_k values[i, k]`` times that gather (slopes instead of hats along each axis)."""
        s1, s0 = shape[2], shape[1] * shape[2]
        for i in loop(points.shape[0]):
            b, a0, a1, b0, b1, c0, c1, da0, da1, db0, db1, dc0, dc1 = _splatting_cell(points, i, shape, origin,
                                                                                     inverse)
            p0 = p1 = p2 = 0.0
            for k in range(grad.shape[0]):
                e000, e001, e010, e011, e100, e101, e110, e111 = _corners(grad[k], b, s0, s1)
                low = b0 * (c0 * e000 + c1 * e001) + b1 * (c0 * e010 + c1 * e011)
                high = b0 * (c0 * e100 + c1 * e101) + b1 * (c0 * e110 + c1 * e111)
                if want_values:
                    grad_values[i, k] = a0 * low + a1 * high
                if want_points:
                    v = values[i, k]
                    p0 += v * (da0 * low + da1 * high)
                    p1 += v * (a0 * (db0 * (c0 * e000 + c1 * e001) + db1 * (c0 * e010 + c1 * e011))
                               + a1 * (db0 * (c0 * e100 + c1 * e101) + db1 * (c0 * e110 + c1 * e111)))
                    p2 += v * (a0 * (b0 * (dc0 * e000 + dc1 * e001) + b1 * (dc0 * e010 + dc1 * e011))
                               + a1 * (b0 * (dc0 * e100 + dc1 * e101) + b1 * (dc0 * e110 + dc1 * e111)))
            if want_points:
                grad_points[i, 0] = p0
                grad_points[i, 1] = p1
                grad_points[i, 2] = p2

    @jit
    def filter_volume(volume: np.ndarray, taps: np.ndarray, work: np.ndarray, out: np.ndarray) -> None:
        """``taps`` (symmetric, ``2 r + 1``) along each axis of (C, D, H, W) ``volume``, zero outside, into
        ``out``; ``work`` is scratch of the same shape. Along D into ``work``, one output slice per task, then
        along H (into ``out``) and W (back into ``work``, copied to ``out``) within each slice while it is in
        cache. Lines (along W) that are all zero are skipped in every pass: a splat of vessel points leaves about
        half of them empty, and their filtered lines stay zero until a pass reaches them (the sums that are
        computed are the same). Indices are unsigned, so that no negative-index wraparound test keeps the inner
        loops from being vectorised."""
        nc, nd, nh, nw = volume.shape
        r = numba.uint64((taps.shape[0] - 1) // 2)
        one = numba.uint64(1)
        nd_, nh_, nw_ = numba.uint64(nd), numba.uint64(nh), numba.uint64(nw)
        centre = taps[r]
        filled = np.zeros((nc, nd, nh), np.bool_)  # lines of the volume holding a non-zero value
        across = np.zeros((nc, nd, nh), np.bool_)  # ... of the pass along D
        for task in loop(nc * nd):
            c, d = numba.uint64(task // nd), numba.uint64(task % nd)
            for h in range(nh_):
                line = volume[c, d, h]
                for w in range(nw_):
                    if line[w] != 0.0:
                        filled[c, d, h] = True
                        break
        for task in loop(nc * nd):
            c, d = numba.uint64(task // nd), numba.uint64(task % nd)
            dst = work[c, d]
            src = volume[c, d]
            for h in range(nh_):
                across[c, d, h] = filled[c, d, h]
                for w in range(nw_):
                    dst[h, w] = centre * src[h, w]
            for o in range(one, r + one):
                tap = taps[r + o]
                if d + o < nd_:
                    up = volume[c, d + o]
                    for h in range(nh_):
                        if filled[c, d + o, h]:
                            across[c, d, h] = True
                            for w in range(nw_):
                                dst[h, w] += tap * up[h, w]
                if d >= o:
                    down = volume[c, d - o]
                    for h in range(nh_):
                        if filled[c, d - o, h]:
                            across[c, d, h] = True
                            for w in range(nw_):
                                dst[h, w] += tap * down[h, w]
        for task in loop(nc * nd):
            c, d = numba.uint64(task // nd), numba.uint64(task % nd)
            src = work[c, d]
            mid = out[c, d]
            reached = across[c, d]
            for h in range(nh_):
                for w in range(nw_):
                    mid[h, w] = centre * src[h, w]
                for o in range(one, r + one):
                    tap = taps[r + o]
                    if h + o < nh_ and reached[h + o]:
                        for w in range(nw_):
                            mid[h, w] += tap * src[h + o, w]
                    if h >= o and reached[h - o]:
                        for w in range(nw_):
                            mid[h, w] += tap * src[h - o, w]
            for h in range(nh_):
                row, res = mid[h], src[h]
                # whether the pass along H reached this line, from the D pass's lines again: a flag stored inside
                # the H pass's loop slows that loop down more than this test costs
                empty = not reached[h]
                for o in range(one, r + one):
                    if (h + o < nh_ and reached[h + o]) or (h >= o and reached[h - o]):
                        empty = False
                        break
                if empty:  # the pass along H left this line zero, and so does the pass along W
                    continue
                for w in range(nw_):
                    res[w] = centre * row[w]
                for o in range(one, r + one):
                    if o >= nw_:
                        break
                    tap = taps[r + o]
                    for w in range(nw_ - o):
                        res[w] += tap * row[w + o]
                    for w in range(o, nw_):
                        res[w] += tap * row[w - o]
                for w in range(nw_):
                    row[w] = res[w]

    return SimpleNamespace(sample_forward=sample_forward, sample_points_gradient=sample_points_gradient,
                           splat_backward=splat_backward, filter_volume=filter_volume,
                           sample_field_gradient=sample_field_gradient, splat_forward=splat_forward,
                           square_forward=square_forward, square_backward=square_backward)
