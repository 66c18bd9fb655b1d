r"""Compiled CPU loops of the sparse Sinkhorn backend (:mod:`.sparse`, :mod:`.support_index`), compiled by numba.

- :func:`candidate_pairs`: the pairs of a set of moving points and a set of candidate fixed points with
  ``gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound`` (mm^2), every candidate pair tested: the support updates
  query a few hundred rows or columns against the few thousand candidates that a cube of the support's index keeps
  for them, where building a KD-tree per query costs more than testing every candidate.
- :func:`box_bound`: ``|q_j - box|^2 / 2 - g_j``, the lower bound of the gaps of a fixed point with every moving
  point in a box that selects the candidates of the cubes of the support's index.
- :func:`softmin`: ``-lam eps LSE_J [(offset_J - |x_k - y_J|^2 / 2) / eps]`` for each point ``x_k`` over the ``J``
  of one CSR row per point: the extrapolation of potentials to a finer level (:func:`.sparse._refine`).

Each is one pass over its pairs, where numpy needs several whole-array temporaries of the pairs' size; the values
are the same up to the order of floating-point sums. The loops are serial and release the GIL, so that
:func:`~RobotSlicer.Logic.arrays.parallel_map` runs independent calls (cubes, the two clouds) on several threads.
The sparse backend needs them: without numba it reports itself unavailable (:func:`available`) and the matching
layer runs an exact backend.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency of the package
    import numba
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None


def available() -> bool:
    """Whether the compiled loops can run (numba imports)."""
    return numba is not None


if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)

    @_jit
    def _row_gaps(p: np.ndarray, i: int, fp_i: float, q_cols: np.ndarray, g_cols: np.ndarray, line: np.ndarray
                  ) -> None:
        """``line[b] = |p_i - q_b|^2 / 2 - fp_i - g_b`` for the gathered columns ``q_cols`` (D, width), ``g_cols``."""
        line[:] = 0.0
        for d in range(q_cols.shape[0]):
            x = p[i, d]
            for b in range(line.shape[0]):
                z = x - q_cols[d, b]
                line[b] += z * z
        for b in range(line.shape[0]):
            line[b] = 0.5 * line[b] - fp_i - g_cols[b]

    @_jit
    def _kept(i: int, line: np.ndarray, cols: np.ndarray, bound: float, out_i: np.ndarray, out_j: np.ndarray,
              out_gap: np.ndarray, size: int) -> int:
        """Append the pairs ``(i, cols[b])`` with ``line[b] <= bound`` at ``size`` (room for all of them is there);
        returns the new size. A loop of its own: the output arrays are not reassigned in it, which spares numba
        reference counting in the loop."""
        for b in range(line.shape[0]):
            if line[b] <= bound:
                out_i[size], out_j[size], out_gap[size] = i, cols[b], line[b]
                size += 1
        return size

    @_jit
    def candidate_pairs(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, rows: np.ndarray,
                        cols: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, gap)``: the pairs ``i in rows``, ``j in cols`` with
        ``gap = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound`` (``p`` (N, D), ``q`` (M, D) features, ``fp`` (N,),
        ``gq`` (M,) potentials with the log-masses in), in the order of ``rows``, then of ``cols``. The columns are
        gathered once into contiguous arrays and each row's gaps computed into a line before they are tested, so
        that the inner loops stream through memory."""
        dim, width = p.shape[1], cols.shape[0]
        q_cols = np.empty((dim, width))
        g_cols = np.empty(width)
        for b in range(width):
            g_cols[b] = gq[cols[b]]
            for d in range(dim):
                q_cols[d, b] = q[cols[b], d]
        line = np.empty(width)
        size = 0
        out_i = np.empty(max(64, 4 * rows.shape[0]), np.int64)
        out_j = np.empty(out_i.shape[0], np.int64)
        out_gap = np.empty(out_i.shape[0])
        for a in range(rows.shape[0]):
            if size + width > out_i.shape[0]:  # room for a whole row
                room = max(2 * out_i.shape[0], size + width)
                grown_i, grown_j, grown_gap = np.empty(room, np.int64), np.empty(room, np.int64), np.empty(room)
                grown_i[:size], grown_j[:size], grown_gap[:size] = out_i[:size], out_j[:size], out_gap[:size]
                out_i, out_j, out_gap = grown_i, grown_j, grown_gap
            _row_gaps(p, rows[a], fp[rows[a]], q_cols, g_cols, line)
            size = _kept(rows[a], line, cols, bound, out_i, out_j, out_gap, size)
        return out_i[:size], out_j[:size], out_gap[:size]

    @_jit
    def box_bound(q: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """``|q_j - box|^2 / 2 - g_j`` for each point ``q_j`` (M, D) and the box ``[lo, hi]`` (D,): the squared
        distance to the box's closest point (0 inside), halved, minus ``g``."""
        out = np.empty(q.shape[0])
        for j in range(q.shape[0]):
            total = 0.0
            for d in range(q.shape[1]):
                z = max(q[j, d] - hi[d], 0.0) + min(q[j, d] - lo[d], 0.0)
                total += z * z
            out[j] = 0.5 * total - g[j]
        return out

    @_jit
    def softmin(points: np.ndarray, parent: np.ndarray, indptr: np.ndarray, indices: np.ndarray,
                other: np.ndarray, offset: np.ndarray, eps: float, lam: float) -> np.ndarray:
        """``-lam eps LSE_J [(offset_J - |x_k - y_J|^2 / 2) / eps]`` for each point ``x_k = points[k]`` over the
        ``J = indices[indptr[r]:indptr[r + 1]]`` of its row ``r = parent[k]`` (``y = other``); the largest logit
        is taken out of the sum so that it cannot overflow. Every row holds at least one ``J``."""
        dim = points.shape[1]
        out = np.empty(points.shape[0])
        longest = 0
        for r in range(indptr.shape[0] - 1):
            longest = max(longest, indptr[r + 1] - indptr[r])
        logit = np.empty(longest)
        for k in range(points.shape[0]):
            start, stop = indptr[parent[k]], indptr[parent[k] + 1]
            top = -np.inf
            for s in range(start, stop):
                cost = 0.0
                for d in range(dim):
                    z = points[k, d] - other[indices[s], d]
                    cost += z * z
                logit[s - start] = (offset[indices[s]] - 0.5 * cost) / eps
                top = max(top, logit[s - start])
            total = 0.0
            for s in range(stop - start):
                total += math.exp(logit[s] - top)
            out[k] = -lam * eps * (top + math.log(total))
        return out
