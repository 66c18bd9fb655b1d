r"""The truncated support of the sparse Sinkhorn backend (:mod:`RobotSlicer.Logic.ot.sparse`): all the pairs with

    gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound                                   (support)

for potentials ``fp``, ``gq`` (mm^2, the log-masses folded in), found exactly -- no pair below the bound is missed.

**Lifted query.** With ``a_i = sqrt(2 (F - fp_i))``, ``b_j = sqrt(2 (G - gq_j))`` (``F``, ``G`` the maxima),
``|(p_i, a_i, 0) - (q_j, 0, b_j)|^2 / 2 = gap_ij + F + G``: (support) is a fixed-radius query between two point
sets, answered by scipy's ``cKDTree`` (a dual-tree search). The quadratic trend of the potentials is first moved into
the positions by an exact affine change of variables (:func:`_affine_change_of_variables`), which keeps the lifted
coordinates small, and the moving points are split into cubes, each with its own change of variables, halved where
the potential is still far from quadratic (:class:`BlockIndex`).

**Later potentials.** The index keeps the fixed points that can reach each cube within a slack, so that the support
updates of the iterations query the moved rows and columns at new potentials against the stored trees
(:meth:`BlockIndex.query_rows`, :meth:`BlockIndex.query_cols`) until the potentials moved by more than that slack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..arrays import parallel_map

#: Edge (feature units, mm) of the cubes of moving points queried separately for the support, and the fewest points
#: for which the moving cloud is split at all (see :func:`truncated_pairs`).
BLOCK = 40.0
BLOCK_MIN_POINTS = 5000
#: A cube of the support query whose potential, after its own quadratic fit, still spreads over more than
#: SPLIT_SPREAD times the bound is halved along every axis (when it holds at least SPLIT_MIN_POINTS moving points):
#: lifted coordinates spread that widely make the KD-trees visit many more pairs than they return. Each part costs
#: its own fit and trees, so small cubes are left whole. Both only trade time: the pairs found are exactly the same
#: for any values (SPLIT_SPREAD > 1; SPLIT_MIN_POINTS from a few hundred to a few thousand).
SPLIT_SPREAD = 2.0
SPLIT_MIN_POINTS = 1024
#: Points per leaf of the KD-trees of the support queries: the dual-tree search of a fixed radius that holds tens of
#: pairs per point is cheaper with leaves larger than scipy's default of 16 (fewer nodes visited per pair found);
#: the pairs are the same for any leaf size.
LEAFSIZE = 64


def _tree(points: np.ndarray) -> cKDTree:
    """A KD-tree of the support queries: leaves of ``LEAFSIZE`` points, sliding-midpoint splits
    (``balanced_tree=False``) and node boxes left at the split bounds (``compact_nodes=False``), both cheaper to
    build than scipy's default median splits and shrunk boxes. Each of these trees serves one query or a few, so
    its build is a good part of the cost; the pairs a query returns do not depend on the tree's shape."""
    return cKDTree(points, leafsize=LEAFSIZE, balanced_tree=False, compact_nodes=False)


def _affine_change_of_variables(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""Move the quadratic trend of ``fp`` into the positions, exactly: returns ``(p^, q^, f~, g~)`` with
    ``|p_i - q_j|^2 / 2 - fp_i - gq_j = |p^_i - q^_j|^2 / 2 - f~_i - g~_j`` for all pairs.

    With the least-squares fit ``fp ~ c + <w, p> + p^T S p / 2`` (:func:`_quadratic_fit`) and ``A = I - S``
    (symmetric, eigenvalues floored at 0.05; ``x -> A x - w`` is the affine part of the barycentric map),
    ``L = A^{1/2}``:
    ``p^ = L p``, ``q^ = L^{-1} (q + w)``, ``f~ = fp - <w, p> - p^T S p / 2`` and
    ``g~ = gq + (q + w)^T A^{-1} (q + w) / 2 - |q|^2 / 2``. The lifted coordinates then only carry the non-affine
    part of the potentials, which keeps the KD-tree query tight.

    With features (D > 3: positions first, then feature coordinates) the fit and the change of variables act on the
    positions only, the feature coordinates pass through unchanged -- still exact, since the cost is the sum of the
    two parts. A fit in all D coordinates is degenerate there (the squares of the direction embedding of
    :mod:`~RobotSlicer.Logic.ot.features` sum to a constant, like the fit's constant term), which can make affine
    re-matchings with features diverge; the features span a few mm, so their trend in the lifted coordinates is small.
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
    """Points ``(p, sqrt(2 (max pot - pot)))``, the lifted coordinate in column ``D + side`` of ``D + 2``."""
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
    """The moving points ``rows`` of one cube of a :class:`BlockIndex` and the fixed points ``cand`` that can reach
    them, in the cube's own affine change of variables: positions ``p``, ``q`` (p^, q^), ``offset_p = fp - f~``,
    ``offset_q = gq - g~``, the reference ``g~0`` of ``cand`` (``g0``), and lifted trees: ``tree_p`` (the moving points
    at ``f~0``, top ``top_p``), ``tree_tight`` (the fixed points ``cand[tight]`` that reach the cube within the bound
    itself, at ``g~0``, top ``top_tight``) and, built on first use, ``tree_q`` (all of ``cand``, top ``top_q``)."""

    rows: np.ndarray
    p: np.ndarray
    offset_p: np.ndarray
    top_p: float
    tree_p: cKDTree
    cand: np.ndarray
    q: np.ndarray
    offset_q: np.ndarray
    g0: np.ndarray
    tight: np.ndarray
    top_tight: float
    tree_tight: cKDTree
    top_q: float = 0.0
    tree_q: cKDTree | None = None

    def fixed_tree(self) -> tuple[cKDTree, float]:
        """The tree of all of ``cand`` lifted at ``g~0`` and its top (built the first time a row query needs it:
        the updates re-query a few hundred rows, in a few cubes)."""
        if self.tree_q is None:
            lifted, self.top_q = _lift(self.q, self.g0, 1)
            self.tree_q = _tree(lifted)
        return self.tree_q, self.top_q


class BlockIndex:
    r"""Lifted KD-trees of the support query (support), built once for reference potentials ``(fp0, gq0)``: they
    give all its pairs (:meth:`pairs`), then those of any moving or fixed points at later potentials
    (:meth:`query_rows`, :meth:`query_cols`: the support updates of :meth:`_Level.update`, which query a few hundred
    scattered points; a single query of such scattered points would have large lifted radii and would need a tree
    of every point of the other cloud each time).

    The moving points are split into cubes of edge ``block`` (feature units; one cube when there are fewer than
    ``BLOCK_MIN_POINTS``), each with its own affine change of variables (:func:`_affine_change_of_variables`): a
    global quadratic fit leaves the lifted coordinates of a whole lung spread over tens of mm, which makes the
    KD-tree visit far too many nodes; a local one keeps them tight. A cube (:class:`Cube`) keeps the fixed points
    with ``|q^_j - box|^2 / 2 - g~0_j <= bound + max f~0 + slack`` in the global variables, then in its own (exact in
    any variables, since ``gap_ij >= |q^_j - box|^2 / 2 - f~_i - g~_j``); it holds a tree of its moving points
    lifted at ``f~0`` and trees of its fixed points lifted at ``g~0``: of those within ``bound`` for :meth:`pairs`
    (the slack's extra points would only slow the full query down), of all for the row queries.
    At potentials ``(fp, gq)`` the gaps change by ``-(dfp_i + dgq_j)``, so the points not kept stay above ``bound``
    while ``dfp_i + dgq_j <= slack`` (else the queries return None), and a point lifted at the new potentials is
    queried against the stored tree of the other side with the radius widened by the largest change on that side:
    ``|l_i - l0_j|^2 / 2 = gap_ij + F + G0 + dgq_j`` (``F``: the largest new ``f~`` of the points queried, ``G0``
    that of the tree).
    """

    def __init__(self, p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float,
                 slack: float = 0.0, block: float = BLOCK) -> None:
        self.p, self.q, self.fp0, self.gq0, self.bound, self.slack = p, q, fp.copy(), gq.copy(), bound, slack
        self.label = np.zeros(len(p), np.int64) if len(p) < BLOCK_MIN_POINTS else cell_index(p, p.min(0), block)
        order = np.argsort(self.label, kind="stable")
        starts = np.searchsorted(self.label[order], np.arange(int(self.label.max()) + 2))
        self.local = np.zeros(len(p), np.int64)  # position of each moving point in its cube
        ph, qh, f_t, g_t = _affine_change_of_variables(p, q, fp, gq)
        lifted, top_g = _lift(qh, g_t, 0)  # |q^_j - x|^2 / 2 - g~_j + G: a lifted distance to (x, 0)
        near_tree = _tree(lifted)

        def cube(rows: np.ndarray) -> list[Cube]:
            lo, hi = ph[rows].min(0), ph[rows].max(0)
            limit = bound + float(f_t[rows].max()) + slack
            ball = np.asarray(near_tree.query_ball_point(
                np.concatenate([(lo + hi) / 2, np.zeros(lifted.shape[1] - len(lo))]),
                math.sqrt(2.0 * max(limit + top_g, 0.0)) + float(np.linalg.norm(hi - lo)) / 2), np.int64)
            return local(rows, ball[_box_bound(qh[ball], g_t[ball], lo, hi) <= limit])

        def local(rows: np.ndarray, cand: np.ndarray) -> list[Cube]:
            bp, bq, bf, bg = _affine_change_of_variables(p[rows], q[cand], fp[rows], gq[cand])
            reach = _box_bound(bq, bg, bp.min(0), bp.max(0)) - float(bf.max())  # a lower bound of the gaps
            kept = reach <= bound + slack
            cand, bq, bg, tight = cand[kept], bq[kept], bg[kept], np.flatnonzero(reach[kept] <= bound)
            upper = p[rows, :3] > (p[rows, :3].min(0) + p[rows, :3].max(0)) / 2  # positions only (features: D > 3)
            octant = upper @ (1 << np.arange(upper.shape[1]))
            if np.ptp(bf) > SPLIT_SPREAD * bound and len(rows) >= SPLIT_MIN_POINTS and np.ptp(octant) > 0:
                # the potential is far from quadratic here: halve the cube along every spatial axis, each part with its
                # own fit, on the candidates of the whole that can reach the part (tested in these variables)
                parts = []
                for k in np.unique(octant):
                    sub = octant == k
                    reach = _box_bound(bq, bg, bp[sub].min(0), bp[sub].max(0)) - float(bf[sub].max())
                    parts += local(rows[sub], cand[reach <= bound + slack])
                return parts
            lifted_p, top_p = _lift(bp, bf, 0)
            lifted_q, top_tight = _lift(bq[tight], bg[tight], 1)
            return [Cube(rows=rows, p=bp, offset_p=fp[rows] - bf, top_p=top_p,
                          tree_p=_tree(lifted_p), cand=cand, q=bq, offset_q=gq[cand] - bg,
                          g0=bg, tight=tight, top_tight=top_tight, tree_tight=_tree(lifted_q))]

        top = [order[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
        self.cubes = [c for part in parallel_map(cube, top) for c in part]
        for k, c in enumerate(self.cubes):
            self.label[c.rows] = k
            self.local[c.rows] = np.arange(len(c.rows))

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, gap)`` of all pairs with ``gap_ij <= bound`` at the reference potentials (unsorted, no
        duplicates); the lifted distance ``v_ij`` gives the gap exactly, ``gap_ij = v_ij^2 / 2 - F - G``."""

        def pairs_of(c: Cube) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            radius = math.sqrt(2.0 * max(self.bound + c.top_p + c.top_tight, 0.0))
            found = c.tree_p.sparse_distance_matrix(c.tree_tight, radius, output_type="ndarray")
            return c.rows[found["i"]], c.cand[c.tight[found["j"]]], 0.5 * found["v"] ** 2 - c.top_p - c.top_tight

        return joined(parallel_map(pairs_of, self.cubes))

    def query_rows(self, rows: np.ndarray, fp: np.ndarray, gq: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(i, j, gap)`` of the pairs of the moving points ``rows`` with ``gap <= bound`` at ``(fp, gq)``, or
        None when the potentials moved by more than ``slack`` since the index was built."""
        if not rows.size:
            return joined([])
        drift = float((gq - self.gq0).max())
        if float((fp - self.fp0)[rows].max()) + drift > self.slack:
            return None
        label = self.label[rows]
        order = np.argsort(label, kind="stable")

        def rows_of(sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            c = self.cubes[int(self.label[sel[0]])]
            tree_q, top_q = c.fixed_tree()
            loc = self.local[sel]
            lifted, top = _lift(c.p[loc], fp[sel] - c.offset_p[loc], 0)
            radius = math.sqrt(2.0 * max(self.bound + top + top_q + drift, 0.0))
            found = _tree(lifted).sparse_distance_matrix(tree_q, radius, output_type="ndarray")
            return self._exact(sel[found["i"]], c.cand[found["j"]], fp, gq)

        return joined(parallel_map(rows_of, np.split(rows[order], np.flatnonzero(np.diff(label[order])) + 1)))

    def query_cols(self, cols: np.ndarray, fp: np.ndarray, gq: np.ndarray, allowed: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(i, j, gap)`` of the pairs of the fixed points ``cols`` and the moving points where ``allowed`` with
        ``gap <= bound`` at ``(fp, gq)``, or None as :meth:`query_rows`."""
        if not (cols.size and allowed.any()):
            return joined([])
        drift = float((fp - self.fp0)[allowed].max())
        if float((gq - self.gq0)[cols].max()) + drift > self.slack:
            return None
        wanted = np.zeros(len(self.q), bool)
        wanted[cols] = True

        def cols_of(c: Cube) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            loc = np.flatnonzero(wanted[c.cand])
            lifted, top = _lift(c.q[loc], gq[c.cand[loc]] - c.offset_q[loc], 1)
            radius = math.sqrt(2.0 * max(self.bound + c.top_p + top + drift, 0.0))
            found = c.tree_p.sparse_distance_matrix(_tree(lifted), radius, output_type="ndarray")
            i, j, gap = self._exact(c.rows[found["i"]], c.cand[loc[found["j"]]], fp, gq)
            keep = allowed[i]
            return i[keep], j[keep], gap[keep]

        return joined(parallel_map(cols_of, [c for c in self.cubes if wanted[c.cand].any()]))

    def _exact(self, i: np.ndarray, j: np.ndarray, fp: np.ndarray, gq: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The candidate pairs ``(i, j)`` with ``gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound``, and their gaps."""
        diff = self.p[i] - self.q[j]
        gap = 0.5 * np.einsum("kd,kd->k", diff, diff) - fp[i] - gq[j]
        keep = gap <= self.bound
        return i[keep], j[keep], gap[keep]


def _box_bound(q: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``|q_j - box|^2 / 2 - g_j`` for the box ``[lo, hi]``: minus the largest potential of the moving points in the
    box, a lower bound of the gaps ``|p_i - q_j|^2 / 2 - f_i - g_j`` of every pair with ``p_i`` in it."""
    near = np.maximum(q - hi, 0.0) + np.minimum(q - lo, 0.0)  # q minus its closest point of the box
    return 0.5 * _rowdot(near, near) - g


def joined(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``(i, j, gap)`` triples of ``parts`` concatenated (empty int64, int64, float arrays for none)."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    return tuple(np.concatenate(part) for part in zip(empty, *parts, strict=True))


def indexed_pairs(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float, slack: float = 0.0,
                  block: float = BLOCK) -> tuple[BlockIndex, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`truncated_pairs`, returning the :class:`BlockIndex` it was found with (at the potentials returned:
    ``index.fp0``, ``index.gq0``) and ``(i, j, gap)``."""
    for _ in range(3):
        index = BlockIndex(p, q, fp, gq, bound, slack, block)
        i, j, gap = index.pairs()
        lone_rows = np.flatnonzero(np.bincount(i, minlength=len(p)) == 0)
        lone_cols = np.flatnonzero(np.bincount(j, minlength=len(q)) == 0)
        if not (lone_rows.size or lone_cols.size):
            return index, i, j, gap
        fp, gq = _raise_lone(p, q, fp, gq, lone_rows, lone_cols)
    raise RuntimeError("sparse support: rows or columns without pairs after raising their potentials")


def truncated_pairs(p: np.ndarray, q: np.ndarray, fp: np.ndarray, gq: np.ndarray, bound: float,
                    block: float = BLOCK) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""The pairs with ``gap_ij = |p_i - q_j|^2 / 2 - fp_i - gq_j <= bound``, found exactly by lifted KD-tree queries
    (:class:`BlockIndex`, cubes of edge ``block``).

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
