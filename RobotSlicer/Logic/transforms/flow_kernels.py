r"""Compiled CPU kernels of the truncated multi-Gaussian sums of :mod:`.flow`: the velocity of passive points, and
the velocity and momentum force of the geodesic shooting with their first-order adjoint, as loops over (point,
centre) pairs compiled by numba.

The sums are those of :mod:`.flow` (kernel ``k(x, q) = sum_s a_s exp(-|x - q|^2 / (2 sigma_s^2))``, mm): for
points ``x_i`` and centres ``q_j`` with values ``p_j``::

    v_i = sum_j sum_s a_s E_s(i, j) p_j,                                  E_s = exp(-|x_i - q_j|^2 / (2 sigma_s^2))
    f_i = sum_j sum_s (a_s / sigma_s^2) E_s(i, j) <p_i, p_j> (x_i - q_j)   (control rows: x_i = q_i, LDDMM's -dH/dq)

and the adjoint of both (``G = dL/dv``, ``H = dL/df``, ``r = x_i - q_j``, ``c = <p_i, p_j>``, ``h = <H_i, r>``,
``b_s = a_s / sigma_s^2``, ``g_s = a_s / sigma_s^4``), summed over ``j`` and ``s``::

    dL/dp_j += a_s E G_i + b_s E h p_i          dL/dp_i += b_s E h p_j
    dL/dx_i += -b_s E <G_i, p_j> r + b_s E c H_i - g_s E c h r,    dL/dq_j = minus the same

**Truncation.** The points are cut into blocks (:class:`~.flow.PointBlocks`); scale ``s`` of a block sums the
centres within ``TRUNCATION_SIGMAS sigma_s`` of its bounding box (:func:`neighbour_lists`, grouped by the
narrowest scale that reaches them): every dropped term weighs at most ``exp(-TRUNCATION_SIGMAS^2 / 2)`` (1.5e-8) of
its value at distance 0, as in :mod:`.flow`'s torch sums.

**Arithmetic.** Coordinates are taken relative to the centre of the block's box (float64), then in the inputs'
float type: ``|x_i - q_j|^2`` from the differences, each ``E_s`` by one exponential of its own exponent
(:func:`_exp`: ``2^k exp(r)`` with ``|r| <= ln 2 / 2``, a Taylor polynomial of degree 7 in float32, 13 in float64,
and ``2^k`` from its exponent bits: a relative rounding below 4 (float32) and 16 (float64) units in the last
place, no power amplified; 0 below ``exp(-80)``, so that points beyond every centre's reach move by exactly 0). The
pair loops run in the inputs' type with reassociated sums (``fastmath``) so that they vectorise.

Block chunks run side by side on torch's threads (:func:`~RobotSlicer.Logic.arrays.parallel_map`; the loops release
the GIL), each adjoint chunk into its own centre gradients, summed after.
"""

from __future__ import annotations

import math

import numpy as np

from ..arrays import parallel_map
from .grid_kernels import enabled

try:  # numba is a dependency; without it (or with ROBOTSLICER_NUMBA=0) .flow keeps its torch sums
    import numba
    from llvmlite import ir
    from numba import njit, types
    from numba.extending import intrinsic, overload
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None

__all__ = ["enabled", "exponential", "neighbour_lists", "velocity", "geodesic_forward", "geodesic_backward"]


def _constants(dtype: np.dtype) -> np.ndarray:
    """``(1 / ln 2, ln 2 high part, ln 2 low part, lowest exponent, 1/2)`` of :func:`_exp` in ``dtype``: the high
    part of ln 2 has 8 significant bits fewer than float32's, so ``k ln2_hi`` is exact for ``|k| <= 256``."""
    high = 0.693145751953125
    return np.array([1.0 / math.log(2.0), high, math.log(2.0) - high, -80.0, 0.5], dtype=dtype)


if numba is not None:
    @intrinsic
    def _truncated(typingctx, y):  # noqa: ANN001, ANN202 (numba intrinsic)
        """``y`` rounded toward zero, through a 32-bit integer (vectorises on AVX2, unlike 64-bit conversions)."""
        if y not in (types.float32, types.float64):
            return None

        def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
            return builder.sitofp(builder.fptosi(args[0], ir.IntType(32)), args[0].type)

        return y(y), codegen

    @intrinsic
    def _power_of_two(typingctx, k):  # noqa: ANN001, ANN202 (numba intrinsic)
        """``2^k`` for an integral float ``k`` in the normal range, from its biased exponent bits."""
        if k == types.float32:
            width, bias, shift, out = 32, 127, 23, ir.FloatType()
        elif k == types.float64:
            width, bias, shift, out = 64, 1023, 52, ir.DoubleType()
        else:
            return None

        def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
            n = builder.fptosi(args[0], ir.IntType(32))
            if width == 64:
                n = builder.sext(n, ir.IntType(64))
            n = builder.add(n, ir.Constant(ir.IntType(width), bias))
            return builder.bitcast(builder.shl(n, ir.Constant(ir.IntType(width), shift)), out)

        return k(k), codegen

    def _exp_reduced(r):  # noqa: ANN001, ANN202 (typed by its overloads)
        """``exp(r)`` for ``|r| <= ln 2 / 2``: Taylor polynomial of degree 7 (float32) or 13 (float64)."""
        raise NotImplementedError

    @overload(_exp_reduced, inline="always")
    def _exp_reduced_typed(r):  # noqa: ANN001, ANN202
        if r == types.float32:
            c = tuple(np.float32(1.0 / math.factorial(n)) for n in range(8))

            def single(r):  # noqa: ANN001, ANN202
                return c[0] + r * (c[1] + r * (c[2] + r * (c[3] + r * (c[4] + r * (c[5] + r * (c[6] + r * c[7]))))))

            return single
        if r == types.float64:
            d = tuple(1.0 / math.factorial(n) for n in range(14))

            def double(r):  # noqa: ANN001, ANN202
                return d[0] + r * (d[1] + r * (d[2] + r * (d[3] + r * (d[4] + r * (d[5] + r * (d[6] + r * (
                    d[7] + r * (d[8] + r * (d[9] + r * (d[10] + r * (d[11] + r * (d[12] + r * d[13]))))))))))))

            return double
        return None

    _jit = njit(cache=True, nogil=True)
    _fast = njit(cache=True, nogil=True, fastmath=True)

    @njit(inline="always", fastmath=True)
    def _exp(e, k):  # noqa: ANN001, ANN202
        """``exp(e)`` for ``e <= 0`` (0 below ``k[3]``), with the constants ``k`` of :func:`_constants`:
        ``e = n ln 2 + r``, ``n`` the integer nearest ``e / ln 2``."""
        c = e if e > k[3] else k[3]
        n = _truncated(c * k[0] - k[4])
        value = _exp_reduced(c - n * k[1] - n * k[2]) * _power_of_two(n)
        return value if e > k[3] else k[3] - k[3]

    @_fast
    def _exponentials(e, constants):  # noqa: ANN001, ANN202
        """Body of :func:`exponential`."""
        out = np.empty_like(e)
        for i in range(e.shape[0]):
            out[i] = _exp(e[i], constants)
        return out

    @_jit
    def _neighbour_lists(x, order, starts, centres, reaches):  # noqa: ANN001, ANN202
        """Body of :func:`neighbour_lists`."""
        blocks, c, scales = starts.shape[0], centres.shape[0], reaches.shape[0]
        n = order.shape[0]
        origins = np.empty((blocks, 3))
        counts = np.zeros((blocks, scales), np.int64)
        band = np.empty(c, np.int64)
        near = np.empty(0, np.int64)
        offsets = np.zeros(blocks + 1, np.int64)
        used = 0
        for b in range(blocks):
            stop = starts[b + 1] if b + 1 < blocks else n
            lo = np.full(3, np.inf)
            hi = np.full(3, -np.inf)
            for i in range(starts[b], stop):
                for a in range(3):
                    v = x[order[i], a]
                    lo[a] = min(lo[a], v)
                    hi[a] = max(hi[a], v)
            for a in range(3):
                origins[b, a] = 0.5 * (lo[a] + hi[a])
            for j in range(c):  # the narrowest scale whose reach meets the box (scales >= it reach it too)
                d2 = 0.0
                for a in range(3):
                    g = max(lo[a] - centres[j, a], 0.0) + max(centres[j, a] - hi[a], 0.0)
                    d2 += g * g
                band[j] = scales
                for s in range(scales):
                    if d2 <= reaches[s] * reaches[s]:
                        band[j] = s
                        break
            total = 0
            for j in range(c):
                if band[j] < scales:
                    total += 1
            if used + total > near.shape[0]:
                grown = np.empty(max(2 * near.shape[0], used + total), np.int64)
                grown[:used] = near[:used]
                near = grown
            for s in range(scales):  # centres grouped by band, narrowest first: scale s sums a prefix
                for j in range(c):
                    if band[j] == s:
                        near[used] = j
                        used += 1
                counts[b, s] = used - offsets[b]
            offsets[b + 1] = used
        return origins, near[:used], offsets, counts

    @_fast
    def _gather(b, x, centres, values, near, offsets, origins):  # noqa: ANN001, ANN202
        """The centres of block ``b`` relative to its box centre and their values, as contiguous columns."""
        n0, m = offsets[b], offsets[b + 1] - offsets[b]
        local = np.empty((3, m), x.dtype)
        vals = np.empty((3, m), x.dtype)
        for t in range(m):
            j = near[n0 + t]
            for a in range(3):
                local[a, t] = centres[j, a] - origins[b, a]
                vals[a, t] = values[j, a]
        return local, vals

    @_fast
    def _squared_distances(x, i, origin, local, m, point, out):  # noqa: ANN001, ANN202
        """``out[t] = |x_i - q_t|^2`` for the first ``m`` local centres; returns ``x_i`` relative to ``origin``
        (float64 differences rounded to the type of ``point``, a scratch array of 3)."""
        for a in range(3):
            point[a] = x[i, a] - origin[a]
        a0, a1, a2 = point[0], point[1], point[2]
        for t in range(m):
            d0, d1, d2 = a0 - local[0, t], a1 - local[1, t], a2 - local[2, t]
            out[t] = d0 * d0 + d1 * d1 + d2 * d2
        return a0, a1, a2

    @_fast
    def _geodesic_forward(first, last, control_blocks, x, order, starts, centres, values, origins, near, offsets,
                          counts, weights, slopes, exponents, constants, v, f):  # noqa: ANN001, ANN202
        """Body of :func:`geodesic_forward` for blocks ``first`` to ``last - 1``."""
        n, zero = order.shape[0], constants[0] - constants[0]
        for b in range(first, last):
            m = offsets[b + 1] - offsets[b]
            stop = starts[b + 1] if b + 1 < starts.shape[0] else n
            local, vals = _gather(b, x, centres, values, near, offsets, origins)
            d2 = np.empty(m, x.dtype)
            point = np.empty(3, x.dtype)
            control = b < control_blocks
            for i in range(starts[b], stop):
                row = order[i]
                a0, a1, a2 = _squared_distances(x, row, origins[b], local, m, point, d2)
                s0 = s1 = s2 = zero
                f0 = f1 = f2 = zero
                p0, p1, p2 = (values[row, 0], values[row, 1], values[row, 2]) if control else (zero, zero, zero)
                for s in range(weights.shape[0]):
                    w, ws, g = weights[s], slopes[s], exponents[s]
                    if not control:
                        for t in range(counts[b, s]):
                            e = w * _exp(d2[t] * g, constants)
                            s0 += e * vals[0, t]
                            s1 += e * vals[1, t]
                            s2 += e * vals[2, t]
                        continue
                    for t in range(counts[b, s]):
                        e = _exp(d2[t] * g, constants)
                        s0 += w * e * vals[0, t]
                        s1 += w * e * vals[1, t]
                        s2 += w * e * vals[2, t]
                        c = ws * e * (p0 * vals[0, t] + p1 * vals[1, t] + p2 * vals[2, t])
                        f0 += c * (a0 - local[0, t])
                        f1 += c * (a1 - local[1, t])
                        f2 += c * (a2 - local[2, t])
                v[row, 0], v[row, 1], v[row, 2] = s0, s1, s2
                if control:
                    f[row, 0], f[row, 1], f[row, 2] = f0, f1, f2

    @_fast
    def _geodesic_backward(first, last, control_blocks, x, order, starts, centres, values, origins, near, offsets,
                           counts, weights, slopes, curvatures, exponents, constants, grad_v, grad_f,
                           grad_x, grad_q, grad_p):  # noqa: ANN001, ANN202
        """Body of :func:`geodesic_backward` for blocks ``first`` to ``last - 1``."""
        n, zero = order.shape[0], constants[0] - constants[0]
        for b in range(first, last):
            n0, m = offsets[b], offsets[b + 1] - offsets[b]
            stop = starts[b + 1] if b + 1 < starts.shape[0] else n
            local, vals = _gather(b, x, centres, values, near, offsets, origins)
            d2 = np.empty(m, x.dtype)
            point = np.empty(3, x.dtype)
            kk = np.empty((3, m), x.dtype)  # per centre: sum_s of a_s E_s, b_s E_s, g_s E_s for the row
            gq = np.zeros((3, m), x.dtype)
            gp = np.zeros((3, m), x.dtype)
            control = b < control_blocks
            for i in range(starts[b], stop):
                row = order[i]
                a0, a1, a2 = _squared_distances(x, row, origins[b], local, m, point, d2)
                kk[:] = zero
                for s in range(weights.shape[0]):
                    w, ws, wc, g = weights[s], slopes[s], curvatures[s], exponents[s]
                    if not control:  # the curvature kernel only serves the force
                        for t in range(counts[b, s]):
                            e = _exp(d2[t] * g, constants)
                            kk[0, t] += w * e
                            kk[1, t] += ws * e
                        continue
                    for t in range(counts[b, s]):
                        e = _exp(d2[t] * g, constants)
                        kk[0, t] += w * e
                        kk[1, t] += ws * e
                        kk[2, t] += wc * e
                g0, g1, g2 = grad_v[row, 0], grad_v[row, 1], grad_v[row, 2]
                x0 = x1 = x2 = zero
                if not control:
                    for t in range(m):
                        gp[0, t] += kk[0, t] * g0
                        gp[1, t] += kk[0, t] * g1
                        gp[2, t] += kk[0, t] * g2
                        a = kk[1, t] * (g0 * vals[0, t] + g1 * vals[1, t] + g2 * vals[2, t])
                        y0, y1, y2 = a * (a0 - local[0, t]), a * (a1 - local[1, t]), a * (a2 - local[2, t])
                        x0 -= y0
                        x1 -= y1
                        x2 -= y2
                        gq[0, t] += y0
                        gq[1, t] += y1
                        gq[2, t] += y2
                    grad_x[row, 0], grad_x[row, 1], grad_x[row, 2] = x0, x1, x2
                    continue
                h0, h1, h2 = grad_f[row, 0], grad_f[row, 1], grad_f[row, 2]
                p0, p1, p2 = values[row, 0], values[row, 1], values[row, 2]
                o0 = o1 = o2 = zero
                for t in range(m):
                    r0, r1, r2 = a0 - local[0, t], a1 - local[1, t], a2 - local[2, t]
                    c = p0 * vals[0, t] + p1 * vals[1, t] + p2 * vals[2, t]
                    h = h0 * r0 + h1 * r1 + h2 * r2
                    a = kk[1, t] * (g0 * vals[0, t] + g1 * vals[1, t] + g2 * vals[2, t]) + kk[2, t] * c * h
                    u, k = kk[1, t] * c, kk[1, t] * h
                    y0, y1, y2 = u * h0 - a * r0, u * h1 - a * r1, u * h2 - a * r2
                    x0 += y0
                    x1 += y1
                    x2 += y2
                    gq[0, t] -= y0
                    gq[1, t] -= y1
                    gq[2, t] -= y2
                    o0 += k * vals[0, t]
                    o1 += k * vals[1, t]
                    o2 += k * vals[2, t]
                    gp[0, t] += kk[0, t] * g0 + k * p0
                    gp[1, t] += kk[0, t] * g1 + k * p1
                    gp[2, t] += kk[0, t] * g2 + k * p2
                grad_x[row, 0], grad_x[row, 1], grad_x[row, 2] = x0, x1, x2
                grad_p[row, 0] += o0
                grad_p[row, 1] += o1
                grad_p[row, 2] += o2
            for t in range(m):
                j = near[n0 + t]
                for a in range(3):
                    grad_q[j, a] += gq[a, t]
                    grad_p[j, a] += gp[a, t]


def exponential(e: np.ndarray) -> np.ndarray:
    """``exp(e)`` elementwise for a 1-D float32 or float64 array of ``e <= 0`` by the kernels' :func:`_exp` (0 below
    -80): what every pair term of the sums takes."""
    return _exponentials(e, _constants(e.dtype))


def neighbour_lists(x: np.ndarray, order: np.ndarray, starts: np.ndarray, centres: np.ndarray, reaches: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For the blocks ``order[starts[b]:starts[b + 1]]`` of the (N, 3) points ``x`` and the (C, 3) ``centres``
    (float64, mm): ``(origins, near, offsets, counts)``, ``origins[b]`` the centre of the block's bounding box,
    ``near[offsets[b]:offsets[b + 1]]`` the centres within ``max(reaches)`` of the box, grouped by the narrowest
    scale whose reach meets it (in index order within a group), and ``counts[b, s]`` how many of them lie within
    ``reaches[s]`` of it (the scales sorted by increasing reach)."""
    return _neighbour_lists(np.ascontiguousarray(x, np.float64), order, starts,
                            np.ascontiguousarray(centres, np.float64), np.asarray(reaches, np.float64))


def _chunks(blocks: int) -> list[tuple[int, int]]:
    """Block ranges, one per thread of :func:`~RobotSlicer.Logic.arrays.parallel_map` (two per thread to balance)."""
    import torch

    parts = 1 if torch.get_num_threads() <= 1 else 2 * torch.get_num_threads()
    edges = np.linspace(0, blocks, min(parts, max(blocks, 1)) + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def _scale_arrays(sigmas: np.ndarray, weights: np.ndarray, dtype: np.dtype
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(a_s, a_s / sigma_s^2, a_s / sigma_s^4, -1 / (2 sigma_s^2))`` in ``dtype``."""
    s2 = np.asarray(sigmas, np.float64) ** 2
    a = np.asarray(weights, np.float64)
    return tuple(np.ascontiguousarray(v, dtype) for v in (a, a / s2, a / (s2 * s2), -0.5 / s2))


def velocity(x: np.ndarray, order: np.ndarray, starts: np.ndarray, lists: tuple, centres: np.ndarray,
             values: np.ndarray, sigmas: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``v_i = sum_j sum_s a_s E_s(i, j) values_j`` (module docstring) at the (N, 3) points ``x`` for the (C, 3)
    ``centres`` and (C, 3) ``values`` (scales ``sigmas`` by increasing width, ``weights`` ``a_s``), for the blocks
    ``order[starts[b]:...]`` and their ``lists`` of :func:`neighbour_lists` (the truncation); (N, 3) in the type
    of ``x`` (float32 or float64), rows as ``x``."""
    return geodesic_forward(x, order, starts, 0, lists, centres, values, sigmas, weights)[0]


def geodesic_forward(x: np.ndarray, order: np.ndarray, starts: np.ndarray, control_blocks: int, lists: tuple,
                     centres: np.ndarray, values: np.ndarray, sigmas: np.ndarray, weights: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(v, f)`` of the module docstring: ``v`` (N, 3) at every point, ``f`` (N, 3) at the rows of the first
    ``control_blocks`` blocks (rows ``i < C`` of ``x``: ``x_i = centres_i``, ``values_i`` its momentum; zero
    elsewhere; (0, 3) without control blocks); arguments as :func:`velocity` (which is ``v`` with no control
    block)."""
    dtype = x.dtype
    origins, near, offsets, counts = lists
    a, b, _, exponents = _scale_arrays(sigmas, weights, dtype)
    v = np.zeros((x.shape[0], 3), dtype)
    f = np.zeros((x.shape[0] if control_blocks else 0, 3), dtype)  # only control rows are written
    args = (int(control_blocks), x, order, starts, centres.astype(dtype, copy=False),
            values.astype(dtype, copy=False), origins, near, offsets, counts, a, b, exponents,
            _constants(dtype), v, f)
    parallel_map(lambda r: _geodesic_forward(r[0], r[1], *args), _chunks(len(starts)))
    return v, f


def geodesic_backward(x: np.ndarray, order: np.ndarray, starts: np.ndarray, control_blocks: int, lists: tuple,
                      centres: np.ndarray, values: np.ndarray, sigmas: np.ndarray, weights: np.ndarray,
                      grad_v: np.ndarray, grad_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(dL/dx, dL/dcentres, dL/dvalues)`` of :func:`geodesic_forward` for ``grad_v = dL/dv`` and ``grad_f =
    dL/df`` (module docstring), same arguments; float64 centre and value gradients summed over the chunks."""
    dtype = x.dtype
    origins, near, offsets, counts = lists
    a, b, c, exponents = _scale_arrays(sigmas, weights, dtype)
    grad_x = np.zeros((x.shape[0], 3), dtype)
    common = (int(control_blocks), x, order, starts, centres.astype(dtype, copy=False),
              values.astype(dtype, copy=False), origins, near, offsets, counts, a, b, c, exponents,
              _constants(dtype), np.ascontiguousarray(grad_v, dtype), np.ascontiguousarray(grad_f, dtype), grad_x)

    def chunk(r: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        grad_q = np.zeros((centres.shape[0], 3), dtype)
        grad_p = np.zeros((centres.shape[0], 3), dtype)
        _geodesic_backward(r[0], r[1], *common, grad_q, grad_p)
        return grad_q, grad_p

    parts = parallel_map(chunk, _chunks(len(starts)))
    grad_q = np.sum([q for q, _ in parts], axis=0, dtype=np.float64)
    grad_p = np.sum([p for _, p in parts], axis=0, dtype=np.float64)
    return grad_x, grad_q, grad_p
