r"""The truncated support of the sparse Sinkhorn backend (:mod:`RobotSlicer.Logic.ot.sparse`): all the pairs with

    gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound                                   (support)

for potentials ``fp``, ``gq`` (mm^2, the log-masses folded in), found exactly -- no pair below the bound is missed.

**Cubes of candidates.** The moving points are split into cubes; each keeps the fixed points that can reach it,
by a lower bound of their gaps with any point of the cube's box, and its pairs are found by testing every moving
point of the cube against those candidates (a compiled loop of :mod:`.sparse_kernels`). The bound is tight once the
quadratic trend of the potentials is moved into the positions by an exact affine change of variables
(:func:`_affine_change_of_variables`), global for choosing the candidates of a cube, then the cube's own; cubes with
too many candidate pairs are halved (:class:`BlockIndex`).

**Later potentials.** The index keeps the fixed points that can reach each cube within a slack, so that the support
updates of the iterations test the moved rows and columns at new potentials against those candidates
(:meth:`BlockIndex.query_rows`, :meth:`BlockIndex.query_cols`, every candidate pair tested by a compiled loop of
:mod:`.sparse_kernels`) until the potentials moved by more than that slack.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..arrays import parallel_map
from . import sparse_kernels

#: Edge (feature units, mm) of the cubes of moving points queried separately for the support, and the fewest points
#: for which the moving cloud is split at all (see :func:`truncated_pairs`).
BLOCK = 40.0
BLOCK_MIN_POINTS = 5000
#: A cube of the support query whose moving points times its fixed points within the bound exceed SPLIT_TESTS (the
#: candidate pairs that :meth:`BlockIndex.pairs` tests) is halved along every axis, when it holds at least
#: SPLIT_MIN_POINTS moving points: the parts' candidates are fewer (a smaller box is reached by fewer points), so
#: the tests drop by more than the parts' own fits cost. Both only trade time: the pairs found are exactly the same
#: for any values.
SPLIT_TESTS = 4_000_000
SPLIT_MIN_POINTS = 1024
def _affine_change_of_variables(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""Move the quadratic trend of ``fp`` into the positions, exactly: returns ``(p^, q^, f~, g~)`` with
    ``|p_i - q_j|^2 / 2 - fp_i - gq_j = |p^_i - q^_j|^2 / 2 - f~_i - g~_j`` for all pairs.

    With the least-squares fit ``fp ~ c + <w, p> + p^T S p / 2`` (:func:`_quadratic_fit`) and ``A = I - S``
    (symmetric, eigenvalues floored at 0.05; ``x -> A x - w`` is the affine part of the barycentric map),
    ``L = A^{1/2}``:
    ``p^ = L p``, ``q^ = L^{-1} (q + w)``, ``f~ = fp - <w, p> - p^T S p / 2`` and
    ``g~ = gq + (q + w)^T A^{-1} (q + w) / 2 - |q|^2 / 2``. The potentials then only carry their non-affine
    part, which keeps the box bounds of the candidates (:class:`BlockIndex`) tight.

    With features (D > 3: positions first, then feature coordinates) the fit and the change of variables act on the
    positions only, the feature coordinates pass through unchanged -- still exact, since the cost is the sum of the
    two parts. A fit in all D coordinates is degenerate there (the squares of the direction embedding of
    :mod:`~RobotSlicer.Logic.ot.features` sum to a constant, like the fit's constant term), which can make affine
    re-matchings with features diverge; the features span a few mm, so their trend in the potentials is small.
    """
    if p.shape[1] > 3:
        ph, qh, f_t, g_t = _affine_change_of_variables(p[:, :3], q[:, :3], fp, gq)
        return np.hstack([ph, p[:, 3:]]), np.hstack([qh, q[:, 3:]]), f_t, g_t
    d = p.shape[1]
    w, s_mat = _quadratic_fit(p, fp)
    ev, vec = np.linalg.eigh(np.eye(d) - s_mat)
    ev = np.maximum(ev, 0.05)
    s_mat = np.eye(d) - (vec * ev) @ vec.T
    root, root_inv = (vec * np.sqrt(ev)) @ vec.T, (vec / np.sqrt(ev)) @ vec.T
    qh = _times(q + w, root_inv)  # |q^|^2 = (q + w)^T A^{-1} (q + w)
    f_t = fp - _times(p, w) - 0.5 * _rowdot(_times(p, s_mat), p)
    g_t = gq + 0.5 * (_rowdot(qh, qh) - _rowdot(q, q))
    return _times(p, root), qh, f_t, g_t


def _quadratic_fit(p: np.ndarray, fp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""``(w, S)`` of the least-squares fit ``fp ~ c + <w, p> + p^T S p / 2`` (S symmetric), from its normal
    equations in the standardised coordinates ``u = (p - m) / s`` (m the mean, s the largest extent), where they are
    well conditioned, with a ridge of 1e-10 of their trace (a cube of few or coplanar points has no unique fit):
    ``S = S_u / s^2`` and ``w = w_u / s - S m``. The products run in numpy's own loops: a multithreaded BLAS call
    on a few hundred rows, as the cubes have, costs more in thread hand-offs than the fit itself."""
    d = p.shape[1]
    iu = np.triu_indices(d, 1)
    mean = p.mean(0)
    scale = max(float(np.ptp(p, axis=0).max()), 1e-12)
    u = (p - mean) / scale
    design = np.hstack([np.ones((len(u), 1)), u, 0.5 * u**2, u[:, iu[0]] * u[:, iu[1]]])
    gram = np.einsum("ni,nj->ij", design, design)
    gram[np.diag_indices_from(gram)] += 1e-10 * max(float(np.trace(gram)), 1e-300)
    coef = np.linalg.solve(gram, np.einsum("ni,n->i", design, fp))
    s_mat = np.diag(coef[d + 1 : 2 * d + 1])
    s_mat[iu] = s_mat[iu[::-1]] = coef[2 * d + 1 :]
    s_mat /= scale**2
    return coef[1 : d + 1] / scale - s_mat @ mean, s_mat


def _times(u: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``u @ m`` for (N, D) points and a (D, D) matrix or (D,) vector, in numpy's own loop (see
    :func:`_quadratic_fit`)."""
    return np.einsum("nd,d...->n...", u, m)


def _rowdot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``sum_d u_nd v_nd`` for each row n."""
    return np.einsum("nd,nd->n", u, v)


def _lift(p: np.ndarray, pot: np.ndarray, side: int) -> tuple[np.ndarray, float]:
    """Points ``(p, sqrt(2 (max pot - pot)))``, the lifted coordinate in column ``D + side`` of ``D + 2``: with
    ``a_i = sqrt(2 (F - fp_i))`` and ``b_j = sqrt(2 (G - gq_j))`` (``F``, ``G`` the maxima),
    ``|(p_i, a_i, 0) - (q_j, 0, b_j)|^2 / 2 = gap_ij + F + G``, so the pair of smallest gap of a point is its
    nearest neighbour among the lifted points of the other side (:func:`_raise_lone`)."""
    top = float(pot.max()) if pot.size else 0.0
    lifted = np.zeros((len(p), p.shape[1] + 2))
    lifted[:, : p.shape[1]] = p
    lifted[:, p.shape[1] + side] = np.sqrt(2.0 * (top - pot))
    return lifted, top


def _raise_lone(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, lone_rows: np.ndarray,
                lone_cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hard c-transform on the rows ``lone_rows``, then on the columns ``lone_cols``: raise their potentials so that
    their smallest gap ``min_j |p_i - q_j|^2 / 2 - fp_i - gq_j`` becomes 0 (a lifted nearest-neighbour query)."""
    ph, qh, f_t, g_t = _affine_change_of_variables(p, q, fp, gq)
    offset_f, offset_g = fp - f_t, gq - g_t
    lifted_p, top_f = _lift(ph, f_t, 0)
    lifted_q, top_g = _lift(qh, g_t, 1)
    if lone_rows.size:
        dist = cKDTree(lifted_q).query(lifted_p[lone_rows], k=1)[0]
        f_t = f_t.copy()
        f_t[lone_rows] += np.maximum(dist**2 / 2 - top_f - top_g, 0.0)
        lifted_p, top_f = _lift(ph, f_t, 0)
    if lone_cols.size:
        dist = cKDTree(lifted_p).query(lifted_q[lone_cols], k=1)[0]
        g_t = g_t.copy()
        g_t[lone_cols] += np.maximum(dist**2 / 2 - top_f - top_g, 0.0)
    return f_t + offset_f, g_t + offset_g


@dataclass
class Cube:
    """The moving points ``rows`` of one cube of a :class:`BlockIndex`, the fixed points ``cand`` that can reach them
    within the index's slack, and the positions ``tight`` in ``cand`` of those that reach them within the bound
    itself (the candidates of :meth:`BlockIndex.pairs`)."""

    rows: np.ndarray
    cand: np.ndarray
    tight: np.ndarray


class BlockIndex:
    r"""The candidates of the support query (support), chosen once for reference potentials ``(fp0, gq0)``: they
    give all its pairs (:meth:`pairs`), then those of any moving or fixed points at later potentials
    (:meth:`query_rows`, :meth:`query_cols`: the support updates of :meth:`_Level.update`, which query a few hundred
    scattered points).

    The moving points are split into cubes of edge ``block`` (feature units; one cube when there are fewer than
    ``BLOCK_MIN_POINTS``). A cube (:class:`Cube`) keeps the fixed points with
    ``|q^_j - box|^2 / 2 - g~0_j <= bound + max f~0 + slack`` in the global change of variables
    (:func:`_affine_change_of_variables`), then in its own fit (exact in any variables, since
    ``gap_ij >= |q^_j - box|^2 / 2 - f~_i - g~_j``): a global quadratic fit leaves the potentials of a whole lung far
    from flat, which loosens the bound; a local one keeps it tight. Those within ``bound`` itself (``tight``) are the
    candidates of :meth:`pairs`; a cube whose moving points times tight candidates exceed ``SPLIT_TESTS`` is halved
    along every axis, each part with its own fit.
    At potentials ``(fp, gq)`` the gaps change by ``-(dfp_i + dgq_j)``, so the points not kept stay above ``bound``
    while ``dfp_i + dgq_j <= slack`` (else the queries return None): a later query tests the points asked for
    against every candidate of their cubes, in the original variables.
    """

    def __init__(self, p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float,
                 slack: float = 0.0, block: float = BLOCK) -> None:
        self.p, self.q, self.fp0, self.gq0, self.bound, self.slack = p, q, fp.copy(), gq.copy(), bound, slack
        self.label = np.zeros(len(p), np.int64) if len(p) < BLOCK_MIN_POINTS else cell_index(p, p.min(0), block)
        order = np.argsort(self.label, kind="stable")
        starts = np.searchsorted(self.label[order], np.arange(int(self.label.max()) + 2))
        ph, qh, f_t, g_t = _affine_change_of_variables(p, q, fp, gq)

        def cube(rows: np.ndarray) -> list[Cube]:
            lo, hi = ph[rows].min(0), ph[rows].max(0)
            near = _box_bound(qh, g_t, lo, hi) <= bound + float(f_t[rows].max()) + slack
            return local(rows, np.flatnonzero(near))

        def local(rows: np.ndarray, cand: np.ndarray) -> list[Cube]:
            bp, bq, bf, bg = _affine_change_of_variables(p[rows], q[cand], fp[rows], gq[cand])
            reach = _box_bound(bq, bg, bp.min(0), bp.max(0)) - float(bf.max())  # a lower bound of the gaps
            kept = reach <= bound + slack
            cand, bq, bg, tight = cand[kept], bq[kept], bg[kept], np.flatnonzero(reach[kept] <= bound)
            upper = p[rows, :3] > (p[rows, :3].min(0) + p[rows, :3].max(0)) / 2  # positions only (features: D > 3)
            octant = upper @ (1 << np.arange(upper.shape[1]))
            if len(rows) * tight.size > SPLIT_TESTS and len(rows) >= SPLIT_MIN_POINTS and np.ptp(octant) > 0:
                # too many candidate pairs to test: halve the cube along every spatial axis, each part with its own
                # fit, on the candidates of the whole that can reach the part (tested in these variables)
                parts = []
                for k in np.unique(octant):
                    sub = octant == k
                    reach = _box_bound(bq, bg, bp[sub].min(0), bp[sub].max(0)) - float(bf[sub].max())
                    parts += local(rows[sub], cand[reach <= bound + slack])
                return parts
            return [Cube(rows=rows, cand=cand, tight=tight)]

        top = [order[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
        self.cubes = [c for part in parallel_map(cube, top) for c in part]
        for k, c in enumerate(self.cubes):
            self.label[c.rows] = k

    def pairs(self, limit: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(i, j, gap)`` of all pairs with ``gap_ij <= bound`` at the reference potentials (unsorted, no
        duplicates): the moving points of each cube tested against its fixed points within the bound
        (:func:`.sparse_kernels.candidate_pairs`). None when there are more than ``limit`` pairs: the cubes are
        no longer tested once more than ``limit`` pairs are found (memory stays near ``limit`` pairs however dense
        the support would be), and the refusal itself is decided on the exact count of the pairs found."""
        found = [0]
        lock = threading.Lock()

        def pairs_of(c: Cube) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
            if limit is not None and found[0] > limit:
                return None
            part = sparse_kernels.candidate_pairs(self.p, self.q, self.fp0, self.gq0, c.rows, c.cand[c.tight],
                                                  self.bound)
            with lock:
                found[0] += part[0].size
            return part

        parts = parallel_map(pairs_of, self.cubes)
        if any(part is None for part in parts):
            return None
        if limit is not None and sum(part[0].size for part in parts) > limit:
            return None
        return joined(parts)

    def query_rows(self, rows: np.ndarray, fp: np.ndarray, gq: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(i, j, gap)`` of the pairs of the moving points ``rows`` with ``gap <= bound`` at ``(fp, gq)``, or
        None when the potentials moved by more than ``slack`` since the index was built: each row tested against
        every fixed point its cube keeps (:func:`.sparse_kernels.candidate_pairs`)."""
        if not rows.size:
            return joined([])
        if float((fp - self.fp0)[rows].max()) + float((gq - self.gq0).max()) > self.slack:
            return None
        label = self.label[rows]
        order = np.argsort(label, kind="stable")

        def rows_of(sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            cube = self.cubes[int(self.label[sel[0]])]
            return sparse_kernels.candidate_pairs(self.p, self.q, fp, gq, sel, cube.cand, self.bound)

        return joined(parallel_map(rows_of, np.split(rows[order], np.flatnonzero(np.diff(label[order])) + 1)))

    def query_cols(self, cols: np.ndarray, fp: np.ndarray, gq: np.ndarray, allowed: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(i, j, gap)`` of the pairs of the fixed points ``cols`` and the moving points where ``allowed`` with
        ``gap <= bound`` at ``(fp, gq)``, or None as :meth:`query_rows`: each column tested against the allowed
        moving points of every cube that keeps it."""
        if not (cols.size and allowed.any()):
            return joined([])
        if float((gq - self.gq0)[cols].max()) + float((fp - self.fp0)[allowed].max()) > self.slack:
            return None
        wanted = np.zeros(len(self.q), bool)
        wanted[cols] = True

        def cols_of(cube: Cube) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return sparse_kernels.candidate_pairs(self.p, self.q, fp, gq, cube.rows[allowed[cube.rows]],
                                                  cube.cand[wanted[cube.cand]], self.bound)

        return joined(parallel_map(cols_of, [c for c in self.cubes if wanted[c.cand].any()]))


def _box_bound(q: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``|q_j - box|^2 / 2 - g_j`` for the box ``[lo, hi]``: minus the largest potential of the moving points in the
    box, a lower bound of the gaps ``|p_i - q_j|^2 / 2 - f_i - g_j`` of every pair with ``p_i`` in it
    (:func:`.sparse_kernels.box_bound`)."""
    return sparse_kernels.box_bound(np.ascontiguousarray(q), g, np.asarray(lo, np.float64), np.asarray(hi, np.float64))


def joined(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``(i, j, gap)`` triples of ``parts`` concatenated (empty int64, int64, float arrays for none)."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    return tuple(np.concatenate(part) for part in zip(empty, *parts, strict=True))


def indexed_pairs(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float, slack: float = 0.0,
                  block: float = BLOCK, limit: int | None = None
                  ) -> tuple[BlockIndex, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`truncated_pairs`, returning the :class:`BlockIndex` it was found with (at the potentials returned:
    ``index.fp0``, ``index.gq0``) and ``(i, j, gap)``; None when there are more than ``limit`` pairs."""
    for _ in range(3):
        index = BlockIndex(p, q, fp, gq, bound, slack, block)
        found = index.pairs(limit)
        if found is None:
            return None
        i, j, gap = found
        lone_rows = np.flatnonzero(np.bincount(i, minlength=len(p)) == 0)
        lone_cols = np.flatnonzero(np.bincount(j, minlength=len(q)) == 0)
        if not (lone_rows.size or lone_cols.size):
            return index, i, j, gap
        fp, gq = _raise_lone(p, q, fp, gq, lone_rows, lone_cols)
    raise RuntimeError("sparse support: rows or columns without pairs after raising their potentials")


def truncated_pairs(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float,
                    block: float = BLOCK) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""The pairs with ``gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound``, found exactly by the candidate tests of
    :class:`BlockIndex` (cubes of edge ``block``).

    Rows (then columns) left without any pair have their potential raised first -- the hard c-transform
    ``fp_i = min_j (C_ij - gq_j)`` -- so that no row or column is ever empty. Returns ``(i, j, gap, fp, gq)``: int64
    pair indices (unsorted, no duplicates), their gaps and the potentials the support was built for.
    """
    index, i, j, gap = indexed_pairs(p, q, fp, gq, bound, block=block)
    return i, j, gap, index.fp0, index.gq0


def cell_index(points: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    """Index (0, 1, ... in lexicographic order of the cells) of the grid cell of spacing ``cell`` anchored at
    ``origin`` that holds each point."""
    keys = np.floor((points - origin) / cell).astype(np.int64)
    keys -= keys.min(0)
    flat = np.ravel_multi_index(tuple(keys.T), tuple(keys.max(0) + 1))  # one integer per cell: a 1-D unique
    return np.unique(flat, return_inverse=True)[1].reshape(-1)
