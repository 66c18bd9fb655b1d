r"""Truncated multiscale Sinkhorn: the sparse CPU backend of the RobOT matching layer.

At the blur scales used for lung vessels (about the sampling distance) the entropic plan of Eq. ``trans_plan``,
``pi_ij = alpha_i beta_j exp[(f_i + g_j - C_ij) / eps]`` with ``C_ij = |p_i - q_j|^2 / 2``, is extremely sparse:
each point exchanges mass with the few points within a few ``sigma`` of it. This module solves the unbalanced
problem of Eq. ``unbalanced_Sinkhorn`` on the pairs that can carry mass only, in the spirit of Schmitzer's
stabilised sparse scaling (SIAM J. Sci. Comput. 2019). Everything below is float64 numpy without autograd; the
differentiable reductions on the final support are :class:`RobotSlicer.Logic.ot.reductions.SupportReductions`.

**Truncation (the support).** With the log-masses folded into the potentials, ``f'_i = f_i + eps log alpha_i`` and
``g'_j = g_j + eps log beta_j`` (masses normalised to 1), the *gap* of a pair is ``gap_ij = C_ij - f'_i - g'_j``
and the plan is ``pi_ij = |alpha| |beta| exp(-gap_ij / eps)``. A support built at ``(f, g)`` keeps every pair
with::

    C_ij - f'_i - g'_j <= (truncation + slack + log max(N, M)) * eps                    (support)

so that every dropped pair weighs less than ``exp(-(truncation + slack))`` times a uniform share
``|alpha| |beta| / max(N, M)`` of the plan. The support is found exactly (no pair within the bound is missed), by
testing each cube of moving points against its candidate fixed points (:mod:`RobotSlicer.Logic.ot.support_index`).
The iterations solve the problem restricted to the support; the final support handed to the matching keeps the pairs
within ``truncation`` (no slack) of the final potentials.

**Stabilised scaling.** The potentials ``(f^b, g^b)`` of the last absorption are folded into the kernel
``K_ij = exp[(f^b_i + g^b_j - C_ij) / eps]`` (a scipy CSR matrix and its transpose), and the Sinkhorn updates act
on scaling vectors, ``f = f^b + eps log u``, ``g = g^b + eps log v``, with ``lambda = 1 / (1 + eps / rho)`` (1 when
balanced)::

    f_i <- lambda f^b_i - lambda eps log sum_j K_ij beta_j v_j
    g_j <- lambda g^b_j - lambda eps log sum_i K_ij alpha_i u_i

which is the log-domain update of :mod:`RobotSlicer.Logic.ot.sinkhorn` restricted to the support: a level
(:class:`_Level`) gives :func:`~RobotSlicer.Logic.ot.sinkhorn.sinkhorn_loop` its row and column log-sum-exps,
``LSE_j [log beta_j + (g_j - C_ij) / eps] = log sum_j K_ij beta_j v_j - f^b_i / eps``, and the loop applies the
damped update and the stopping test, as it does for the exact backends. The potentials are re-absorbed whenever
they move by more than ``ABSORB * eps`` (checked before each reduction), so that the scalings stay far from
overflow.

**Validity of the support (invariant).** The support stays exact for the truncated problem while every pair
outside it still has a gap above ``truncation * eps``. Those pairs had a gap above ``(truncation + slack) eps^b``
when it was built, so it is enough that::

    max(f - f^b) + max(g - g^b) <= (truncation + slack) eps^b - truncation * eps       (validity)

checked after every iteration in O(N + M) (:meth:`_Level.valid_for`, with ``f^b, g^b`` the references of the
support, which :meth:`_Level.update` keeps sufficient). During the iterations the support is updated once the test
fails by more than ``LAG * eps``; when the iterations end it must hold exactly, so the potentials returned are those
of a support that misses no pair above the truncation. An update re-queries only the rows and columns that moved
and adds their new pairs; it never removes pairs, so no row or column becomes empty. Checking at every iteration
matters: a truncated problem left to iterate on a stale support can drift far from the full one (pieces of the
clouds cut off from the mass they must exchange), until kernel entries underflow.

**Multiscale epsilon-scaling.** Levels ``sigma_l = blur 2^l`` from about the diameter down (the schedule of
:func:`~RobotSlicer.Logic.ot.sinkhorn.epsilon_schedule`, from half the diameter): on each, both clouds are
replaced by the mass-weighted centroids of a regular grid of cell ``2 sigma_l`` (few points, few pairs) and solved
at ``eps = sigma_l^2`` with the looser ``COARSE_TRUNCATION`` (they only provide starting potentials); the potentials
move to the next finer level by one Sinkhorn update at the finer ``eps`` against the coarse measures, evaluated at
the finer points (:func:`_refine`). At ``eps = blur^2`` the full clouds iterate until the marginal residual of
:func:`RobotSlicer.Logic.ot.matching.marginal_residual` is below ``tol``.

**Warm starts.** A matching of moving points that moved little since a previous one (the re-matching rounds of a
registration) starts on the full clouds from that one's potentials, ``f`` carried along with the points to first
order (:func:`moved_start`), instead of from the coarse levels; it stops at the same test.

**Acceleration.** Balanced Sinkhorn at small ``eps`` converges slowly: weakly coupled pieces of the clouds exchange
mass through exponentially small kernel entries, and over-relaxation with a fixed omega in (1, 2) does not remove
that. The iterations are therefore Anderson-accelerated (:class:`Anderson`, with a restart safeguard).

**One loop, the solver's policy as hooks.** The iterations of a level are those of
:func:`~RobotSlicer.Logic.ot.sinkhorn.sinkhorn_loop`; :class:`_Sinkhorn` is its hooks: before each update it checks
the support's validity (and updates it) and detects stalled iterations (cell corrections, below), and it
accelerates each f-update. The reductions stay the level's own (scipy CSR products on absorbed scalings, not the
torch :class:`~RobotSlicer.Logic.ot.reductions.SupportReductions`): a log-sum-exp over the stored pairs in the log
domain would cost an exp per pair and iteration, where the scalings cost one per point.

**Cell corrections.** Anderson too stalls where mass must travel between weakly coupled pieces of the clouds (e.g.
a small mass imbalance between the two lungs, which can cross only on pairs far apart in units of ``eps``): that
mode moves by a fraction of about (flow between the pieces) / (mass of a piece) per iteration. When balanced
iterations do not halve their residual over ``STALL`` iterations, the potentials are corrected by the shifts,
constant on the cells of a grid of ``CELL`` sigma, that maximise the dual objective over that subspace
(:meth:`_Sinkhorn.cell_correction`): a small concave problem on the plan summed over the cells, solved by Newton
(:func:`cell_scaling`) -- a two-level (aggregation) correction of the modes that the local updates hardly move. The
correction does not change the fixed point, only how fast it is reached; shifts are bounded by ``CELL_SHIFT * eps``.

**Memory order.** Both clouds are solved sorted along a Z-order curve (:func:`spatial_order`) and the results
mapped back: the kernel's columns of a row, and the rows of a column, are then neighbours in memory, which keeps the
gathers of the sparse products and of the support builds in cache. The stored pairs are kept in canonical CSR order
(by row, then column) by a two-pass counting sort (:func:`_csr_order`), so the result does not depend on the order
in which pairs were found.

A problem whose support is not sparse (blur comparable to the clouds: more than ``max_pairs_per_point`` pairs per
point or ``DENSE_FRACTION`` of all pairs) raises :class:`SparseUnavailableError`; the matching layer then falls back
to an exact backend.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from ..arrays import parallel_map
from . import sparse_kernels
from .sinkhorn import Restart, damping, epsilon_schedule, sinkhorn_loop
from .support_index import BlockIndex, cell_index, indexed_pairs, joined

log = logging.getLogger(__name__)

#: Pairs with ``C - f' - g' > TRUNCATION * eps`` are dropped: each weighs less than exp(-14) = 8e-7 of a uniform
#: share of the plan, far below any useful ``tol``. Larger values keep more pairs (the support's radius grows as
#: ``sqrt(TRUNCATION + SLACK + log N)``, its number of pairs as the cube of that); below about 7 a dropped pair may
#: weigh 1e-3 of a uniform share, the order of a typical ``tol``.
TRUNCATION = 14.0
#: The same on the coarse levels (relative weight below exp(-5) = 7e-3), which only give the next level its
#: starting potentials: the full clouds at the target eps keep TRUNCATION, so the potentials returned are those of
#: the same truncated problem whatever this value; it trades the coarse levels' cost against the quality of the
#: start (between about 3 and TRUNCATION).
COARSE_TRUNCATION = 5.0
#: Extra margin, in units of eps, with which a support is built, so that it stays valid while the potentials move
#: by up to this much (the validity test of the module docstring). Any value >= 0 gives the same answer: larger
#: ones mean a larger support (more work per iteration), smaller ones more support updates.
SLACK = 8.0
#: Extra margin, in units of eps, of the fixed points kept near each cube of moving points by the support's query
#: index (:class:`BlockIndex`): the index serves the later support updates until the potentials move by more, then
#: it is rebuilt. Correctness does not depend on it; larger values mean more candidates to test and fewer rebuilds.
INDEX_SLACK = 100.0
#: A matching starts from the potentials of a previous one (:func:`moved_start`) only when its moving points moved
#: by at most WARM_MOVE blur (root mean square) since: further, the plan itself changes (the first round of an
#: affine re-matching moves the points by many mm), and the coarse levels find the new one at less cost than
#: iterations from the stale start.
WARM_MOVE = 2.0
#: Edge of the cubes of moving points of the support's query index (:class:`BlockIndex`), in units of the level's
#: sigma: the support's bound grows as sigma^2, so its neighbourhoods (and the scale on which the potentials are
#: close to quadratic) grow as sigma. The pairs found are the same for any edge; it only trades the cost of the
#: cubes (a fit and a selection of candidates each) against that of loose candidate bounds in large ones.
BLOCK_SIGMAS = 40.0
#: Above this many kept pairs per point the plan is "not sparse": use an exact backend (the support's memory and
#: the sparse products' cost then exceed those of a dense or KeOps reduction).
MAX_PAIRS_PER_POINT = 500
#: ... or more than this fraction of all N x M pairs.
DENSE_FRACTION = 0.25
#: During the iterations the support is updated once the potentials exceed its validity bound by LAG * eps: the
#: pairs it misses then still have ``C - f' - g' > (TRUNCATION - LAG) eps``, at most a uniform share of the plan,
#: as long as LAG <= TRUNCATION; when the iterations end the bound itself must hold. Between 0 (update at every
#: violation) and TRUNCATION: larger values mean fewer updates, on a support less exact in the meantime.
LAG = 14.0
#: Rows or columns whose smallest gap is below -OVERSHOOT eps have their potential lowered (stale restarts): their
#: kernel entries would exceed e^OVERSHOOT, which stays far from float64 overflow (e^709) together with the
#: scalings' e^ABSORB, and no converged plan has a gap that low.
OVERSHOOT = 100.0
#: Potentials are re-absorbed into the kernel when they moved by more than ABSORB * eps (checked before each
#: half-step: an extrapolated f can jump), so that the scalings ``exp((f - f^b) / eps)`` stay far from float64
#: overflow (e^709). Each absorption costs a pass over all pairs and merges the pending ones; smaller values
#: absorb more often, values near 700 risk overflow.
ABSORB = 100.0
#: The extrapolation to a finer level sums over the coarse pairs with gap below EXTEND * eps (the pairs left out
#: weigh less than exp(-20) = 2e-9 of a uniform share; each coarse cell also keeps its best pair).
EXTEND = 20.0
#: Iterates kept by the Anderson acceleration of the Sinkhorn iterations (0: plain Sinkhorn). A few to ten: each
#: one costs two (N,) columns of memory and dot products per iteration, and long histories make the least-squares
#: problem ill-conditioned.
MEMORY = 8
#: The acceleration restarts when the marginal residual exceeds this factor times the best one reached (> 1: a
#: bad extrapolation then costs one iteration).
RESTART = 2.0
#: Eigenvalues of the acceleration's Gram matrix below this fraction of the largest are dropped (its entries are
#: rounded to about 1e-16 of the largest; 1e-14 ~ singular values of the differences below 1e-7 of the largest).
GRAM_CUTOFF = 1e-14
#: Most Sinkhorn iterations per coarse level (each also stops at ``tol``; a coarse level only gives a start).
COARSE_ITER = 100
#: Balanced iterations whose residual did not halve over the last STALL iterations get a cell correction
#: (:meth:`_Sinkhorn.cell_correction`). A correction costs a few fine iterations; small values fire it on problems
#: that would converge anyway, large ones wait longer on a stalled one. The fixed point does not depend on it.
STALL = 40
#: Edge of the cells of that correction, in units of the level's sigma: the corrected potentials are piecewise
#: constant shifts, which must follow the potentials' ramps across a lung (cells of a few sigma); constant shifts
#: on larger cells misplace the mass at their borders, smaller cells make the Newton problem larger.
CELL = 4.0
#: Trust region of a cell correction: largest shift of a cell's potential, in units of eps, so that the kernel of
#: the pairs a support update then adds stays far from overflow (well below ABSORB).
CELL_SHIFT = 30.0
#: Newton iterations of a cell correction, and the relative tolerance and most iterations of the conjugate gradients
#: of each Newton step (inexact Newton: the correction is a better start for the Sinkhorn iterations that follow,
#: not an answer, so a loose solve is enough).
NEWTON_ITER = 5
CG_TOL = 1e-2
CG_ITER = 100


class SparseUnavailableError(RuntimeError):
    """No trustworthy sparse answer: the truncated plan would hold too many pairs, or the iterations broke down
    numerically. The matching layer then runs the problem on an exact (dense) backend."""


@dataclass
class Support:
    """The kept pairs ``(rows[k], cols[k])`` of an N x M plan, sorted by row (CSR order), as int64 torch tensors, and
    (from :func:`sparse_potentials`) the plan ``pi_ij`` of Eq. ``trans_plan`` on them at the potentials returned,
    which gives the matching without gradients in one sparse product
    (:meth:`~RobotSlicer.Logic.ot.reductions.SupportReductions.stored_average`): its row masses
    ``mass`` (float64, (N,)) and ``weights = pi_ij / mass_i`` (float64 scipy CSR; rows of 0 where no pair is kept),
    kept apart so that rows of vanishing mass still have their averages."""

    rows: torch.Tensor
    cols: torch.Tensor
    n: int
    m: int
    mass: np.ndarray | None = None
    weights: scipy.sparse.csr_matrix | None = None

    def transpose(self) -> Support:
        """The same pairs seen from the other cloud (sorted by column; without the plan's rows)."""
        order = torch.argsort(self.cols, stable=True)
        return Support(rows=self.cols[order], cols=self.rows[order], n=self.m, m=self.n)

    def to(self, device: torch.device) -> Support:
        return Support(rows=self.rows.to(device), cols=self.cols.to(device), n=self.n, m=self.m, mass=self.mass,
                       weights=self.weights)


# ----------------------------------------------------------------------------------------------------- helpers
def _indptr(rows: np.ndarray, n: int) -> np.ndarray:
    """CSR row pointers of pairs sorted by row."""
    return np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])


def _counting_sort(keys: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The stable permutation that sorts ``keys`` (integers in ``[0, size)``) and the start of each key's run
    (``size + 1`` offsets): one counting sort, scipy's CSR -> CSC conversion of the matrix with one entry per key
    (which lists the entries of each column by increasing row): O(n + size), where a comparison sort is
    O(n log n)."""
    count = len(keys)
    index = np.int32 if max(count, size) < 2**31 - 1 else np.int64
    one_per_row = scipy.sparse.csr_matrix((np.ones(count, bool), keys.astype(index, copy=False),
                                           np.arange(count + 1, dtype=index)), shape=(count, size))
    by_key = one_per_row.tocsc()
    return by_key.indices, by_key.indptr


def _csr_order(i: np.ndarray, j: np.ndarray, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The permutation that sorts the pairs ``(i, j)`` by row, then column (a two-pass radix sort of
    :func:`_counting_sort`), and the CSR row pointers of the sorted pairs."""
    by_col = _counting_sort(j, m)[0]
    by_row, indptr = _counting_sort(i[by_col], n)
    return by_col[by_row], indptr


def _segment_min(values: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """The smallest of ``values[indptr[k]:indptr[k + 1]]`` for each segment k (inf for an empty one): one
    ``minimum.reduceat`` over the segments' starts, where ``np.minimum.at`` would take an unbuffered pass per
    element."""
    out = np.full(len(indptr) - 1, np.inf)
    nonempty = np.flatnonzero(np.diff(indptr))
    if nonempty.size:
        out[nonempty] = np.minimum.reduceat(values, indptr[nonempty])
    return out


def _member(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Whether each of ``keys`` is in ``sorted_keys`` (increasing)."""
    if not sorted_keys.size:
        return np.zeros(keys.shape, bool)
    return sorted_keys[np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)] == keys


def spatial_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """The permutation that sorts ``points`` (N, D) along the Z-order (Morton) curve of the grid of ``2^bits`` cells
    per axis spanning their bounding box: points close in space end up close in memory, so that the gathers of the
    sparse mat-vecs (``K v`` reads ``v`` at the columns of each row) and of the support builds stay in cache."""
    bits = min(bits, 62 // max(points.shape[1], 1))  # the interleaved code fits an int64
    extent = float(np.ptp(points, axis=0).max()) if len(points) else 0.0
    scale = (2**bits - 1) / extent if extent > 0 else 0.0
    cell = ((points - points.min(0)) * scale).astype(np.int64)  # 0 .. 2^bits - 1 on each axis
    code = np.zeros(len(points), np.int64)
    for bit in range(bits):
        for axis in range(points.shape[1]):
            code |= ((cell[:, axis] >> bit) & 1) << (bit * points.shape[1] + axis)
    return np.argsort(code, kind="stable")


@dataclass
class Grid:
    """One level of the multiscale hierarchy: mass-weighted centroids of the points in each grid cell.

    ``points`` (L, D) centroids, ``mass`` (L,) summed masses, ``parent`` (N,) the cell of each finer point.
    """

    points: np.ndarray
    mass: np.ndarray
    parent: np.ndarray


def grid_clusters(points: np.ndarray, mass: np.ndarray, cell: float, origin: np.ndarray) -> Grid:
    """Cluster ``points`` (with masses) on the regular grid of spacing ``cell`` anchored at ``origin``.

    Cells are nested when ``cell`` halves, so that every cell of a finer level has one parent. Centroids are
    mass-weighted (plain means in cells of zero mass).
    """
    parent = cell_index(points, origin, cell)
    total = np.bincount(parent, weights=mass)
    w = np.where(total[parent] > 0, mass, 1.0)
    norm = np.bincount(parent, weights=w)
    centroids = np.stack([np.bincount(parent, weights=w * points[:, d]) for d in range(points.shape[1])], 1)
    return Grid(points=centroids / norm[:, None], mass=total, parent=parent)


# ------------------------------------------------------------------------------------------------------ solver
class _Level:
    """The truncated kernel of one (moving level, fixed level) pair (float64 numpy): the data the iterations of
    :class:`_Sinkhorn` run on.

    It holds the support (the stored pairs in canonical CSR order, their costs, the column-order permutation, and
    the pending pairs of the support updates), the kernel at the absorbed potentials ``(f^b, g^b)`` with its
    transpose, the references of the validity test (:meth:`valid_for`), and the query index that finds new pairs.
    Its operations keep the invariant of the module docstring: :meth:`build` and :meth:`update` make the support
    valid for given potentials, :meth:`absorb` / :meth:`rebase` fold potentials into the kernel, and
    :meth:`row_sums` / :meth:`col_sums` are the sparse products of the Sinkhorn updates, :meth:`row_lse` /
    :meth:`col_lse` the log-sum-exps :func:`~RobotSlicer.Logic.ot.sinkhorn.sinkhorn_loop` reads from them (a
    :class:`~RobotSlicer.Logic.ot.sinkhorn.SinkhornOperator`). No solver policy lives here. ``block``: the edge
    (feature units) of the cubes of the support's query index (:class:`BlockIndex`; ``BLOCK_SIGMAS`` sigma).
    """

    def __init__(self, p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray, truncation: float,
                 max_pairs: int, block: float) -> None:
        self.p, self.q, self.a, self.b = p, q, a, b
        self.truncation, self.max_pairs, self.block = truncation, max_pairs, block
        # log-masses of the truncation test: pi_ij / alpha_i = exp(-gap_ij / eps) / alpha_i with
        # gap = C - f - eps log alpha - g - eps log beta; log(max(N, M)) makes the test relative to a uniform share
        self.log_a = np.log(np.maximum(a / a.sum(), 1e-300))
        self.log_b = np.log(np.maximum(b / b.sum(), 1e-300))
        self.log_size = math.log(max(len(a), len(b)))
        self.rebuilds = self.updates = self.index_builds = 0

    # ------------------------------------------------------------------ kernel
    def build(self, f: np.ndarray, g: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """Build the support from ``(f, g)`` with margin ``(truncation + SLACK) eps`` and absorb the potentials.

        Returns the potentials the support was built for: ``(f, g)``, raised where a row or column was empty and
        lowered where they overshoot (:meth:`_lower_overshoot`).
        """
        t0 = time.perf_counter()
        n, m = len(self.p), len(self.q)
        margin = (self.truncation + SLACK) * eps
        found = indexed_pairs(self.p, self.q, f + eps * self.log_a, g + eps * self.log_b,
                              margin + eps * self.log_size, INDEX_SLACK * eps, self.block, self.max_pairs)
        if found is None:
            raise SparseUnavailableError(f"more than {self.max_pairs} pairs at blur {math.sqrt(eps):.3g}")
        self.index, i, j, gap = found
        fp, gq = self.index.fp0, self.index.gq0
        f, g = fp - eps * self.log_a, gq - eps * self.log_b
        f, g = self._set_pairs(i, j, gap, f, g, eps)
        self.built_margin = margin
        self.f_built, self.g_built = f.copy(), g.copy()
        self.absorb(f, g, eps)
        self.rebuilds += 1
        log.debug("sparse: support %d x %d -> %d pairs at sigma %.3g in %.3f s", n, m, i.size, math.sqrt(eps),
                  time.perf_counter() - t0)
        return f, g

    def _set_pairs(self, i: np.ndarray, j: np.ndarray, gap: np.ndarray, f: np.ndarray, g: np.ndarray, eps: float
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Store the pairs ``(i, j)`` (no duplicates; ``gap``: ``C - f' - g'`` at ``(f, g)``) and their costs in
        canonical CSR order (by row, then column: :func:`_csr_order`); returns
        ``(f, g)`` lowered where they overshoot (:meth:`_lower_overshoot`)."""
        order, self.indptr = _csr_order(i, j, len(self.p), len(self.q))
        self.cols, gap = j[order].astype(self.indptr.dtype), gap[order]
        self.rows = np.repeat(np.arange(len(self.p), dtype=self.cols.dtype), np.diff(self.indptr))
        self.keys = self.rows.astype(np.int64) * len(self.q) + self.cols  # increasing: the CSR order
        self._set_transpose()
        self.pending = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
        self.cost = gap + (f + eps * self.log_a)[self.rows] + (g + eps * self.log_b)[self.cols]
        return self._lower_overshoot(f, g, gap, eps)

    def update(self, f: np.ndarray, g: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Make the support valid for ``(f, g)`` again by re-querying only the rows and columns that moved.

        With ``df = f - f^b``, ``dg = g - g^b`` and the budget ``b = margin - truncation * eps`` of
        :meth:`valid_for`, a pair outside the support can only have fallen below the truncation if ``df_i > t_f``
        or ``dg_j > t_g``, for any split ``t_f + t_g = b`` (the one, among 65, with the fewest such rows and columns;
        it follows the gauge of balanced OT). Those rows (against all columns) and columns
        (against the other rows) are queried again with the full margin at ``(f, g)``, against the candidates of the
        support's :class:`BlockIndex` (:meth:`_query_moved`), and the pairs found that are
        not stored yet are inserted (the pairs already stored stay: a superset is harmless, and no row or column
        can become empty). Their references become ``f``, ``g``, the others ``min(f^b + s, f)``,
        ``min(g^b - s, g)`` with ``s = t_f - b / 2`` (only sums ``f^b_i + g^b_j`` matter), so that :meth:`valid_for`
        holds and stays a sufficient test for every pair. The kernel keeps its absorbed potentials: only the new
        pairs are evaluated, so that an update costs the queries plus one pass of copies over the stored pairs.
        Returns ``(f, g)``, lowered where they overshoot on the new pairs (:meth:`_lower_overshoot`, which keeps
        the test sufficient), or None (nothing changed) when the support would exceed its size limit: the caller
        then rebuilds it.
        """
        t0 = time.perf_counter()
        df, dg = f - self.f_built, g - self.g_built
        budget = self.built_margin - self.truncation * eps
        split = np.linspace(budget - dg.max(), df.max(), 65)
        moved = (len(df) - np.searchsorted(np.sort(df), split, side="right")
                 + len(dg) - np.searchsorted(np.sort(dg), budget - split, side="right"))
        t_f = split[int(np.argmin(moved))]
        moved_rows, moved_cols = df > t_f, dg > budget - t_f
        fp, gq = f + eps * self.log_a, g + eps * self.log_b
        bound = self.built_margin + eps * self.log_size
        rows_a, cols_b = np.flatnonzero(moved_rows), np.flatnonzero(moved_cols)
        i, j, gap = self._query_moved(rows_a, cols_b, moved_rows, fp, gq, bound, eps)
        key = i * len(self.q) + j
        order = np.argsort(key)
        key, i, j, gap = key[order], i[order], j[order], gap[order]
        new = ~(_member(self.keys, key) | _member(self.pending[0], key))
        if self.keys.size + self.pending[0].size + int(new.sum()) > self.max_pairs:
            return None
        f_low, g_low = self._insert(i[new], j[new], gap[new], f, g, eps)
        shift = t_f - 0.5 * budget
        self.f_built = np.where(moved_rows, f, np.minimum(self.f_built + shift, f))
        self.g_built = np.where(moved_cols, g, np.minimum(self.g_built - shift, g))
        self.updates += 1
        log.debug("sparse: support updated on %d rows and %d columns -> %d pairs (%d new) at sigma %.3g in %.3f s",
                  rows_a.size, cols_b.size, self.keys.size + self.pending[0].size, int(new.sum()), math.sqrt(eps),
                  time.perf_counter() - t0)
        return f_low, g_low

    def _query_moved(self, rows: np.ndarray, cols: np.ndarray, moved_rows: np.ndarray, fp: np.ndarray,
                     gq: np.ndarray, bound: float, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, gap)`` of the pairs with ``gap <= bound`` of the moved ``rows`` (with all columns) and of the
        moved ``cols`` with the rows that did not move, from the support's :class:`BlockIndex` (rebuilt at the
        current potentials once they moved by more than its slack)."""
        for fresh in (False, True):
            if fresh:
                self.index = BlockIndex(self.p, self.q, fp, gq, bound, INDEX_SLACK * eps, self.block)
                self.index_builds += 1
            by_rows = self.index.query_rows(rows, fp, gq)
            by_cols = self.index.query_cols(cols, fp, gq, ~moved_rows)
            if by_rows is not None and by_cols is not None:
                return joined([by_rows, by_cols])
        raise RuntimeError("sparse support: a fresh query index exceeded its slack")

    def _insert(self, i: np.ndarray, j: np.ndarray, gap: np.ndarray, f: np.ndarray, g: np.ndarray, eps: float
                ) -> tuple[np.ndarray, np.ndarray]:
        """Add the pairs ``(i, j)`` (not stored yet) with their gaps at ``(f, g)`` to the pending pairs, which the
        mat-vecs add to the stored ones until :meth:`merge` moves them into the CSR arrays (an insertion into the
        arrays of all stored pairs at every update would copy them all each time); returns ``(f, g)``
        lowered where they overshoot on the new pairs (:meth:`_lower_overshoot`). The kernel of the new pairs is
        taken at the absorbed potentials ``(f^b, g^b)`` like the stored ones, so that the scalings
        ``exp((f - f^b) / eps)`` stay valid for all of them."""
        fp, gq = f + eps * self.log_a, g + eps * self.log_b
        cost = gap + fp[i] + gq[j]
        key, rows, cols, costs = (np.concatenate(pair) for pair in zip(self.pending, (i * len(self.q) + j, i, j, cost),
                                                                          strict=True))
        order = np.argsort(key)
        self._set_pending(key[order], rows[order], cols[order], costs[order])
        return self._lower_overshoot(f, g, gap, eps, i, j)

    def _set_pending(self, key: np.ndarray, rows: np.ndarray, cols: np.ndarray, cost: np.ndarray) -> None:
        """Pending pairs (sorted by key ``i M + j``) and their kernel at the absorbed potentials, CSR."""
        self.pending = (key, rows, cols, cost)
        indptr = _indptr(rows, len(self.p))
        values = np.exp((self.fb[rows] + self.gb[cols] - cost) / self.eps) if key.size else np.zeros(0)
        self.pending_kernel = scipy.sparse.csr_matrix((values, cols, indptr), shape=(len(self.p), len(self.q)))

    def merge(self) -> None:
        """Insert the pending pairs into the stored CSR arrays (canonical order kept: by row, then column)."""
        key, i, j, cost = self.pending
        if not key.size:
            return
        at = np.searchsorted(self.keys, key)
        self.indptr = self.indptr + self.pending_kernel.indptr.astype(self.indptr.dtype)
        self.keys = np.insert(self.keys, at, key)
        self.rows = np.insert(self.rows, at, i.astype(self.rows.dtype))
        self.cols = np.insert(self.cols, at, j.astype(self.cols.dtype))
        self.cost = np.insert(self.cost, at, cost)
        self._set_transpose()
        self._set_kernel(np.insert(self.kernel.data, at, self.pending_kernel.data))
        self._set_pending(*(np.zeros(0, a.dtype) for a in self.pending))

    def all_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows, columns and costs of every pair of the support, the stored ones (CSR order) then the pending ones."""
        key, i, j, cost = self.pending
        if not key.size:
            return self.rows, self.cols, self.cost
        return (np.concatenate([self.rows, i.astype(self.rows.dtype)]),
                np.concatenate([self.cols, j.astype(self.cols.dtype)]), np.concatenate([self.cost, cost]))

    def _lower_overshoot(self, f: np.ndarray, g: np.ndarray, gap: np.ndarray, eps: float,
                         rows: np.ndarray | None = None, cols: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Lower the potential of rows (then columns) whose smallest gap is below ``-OVERSHOOT * eps`` to make it 0.

        Stale potentials (a restart after the points moved) can put ``f_i + g_j`` far above ``C_ij``, which would
        overflow the kernel. The pair of smallest gap is in the support, so the minimum is exact; lowering a potential
        only raises gaps, so the support stays a valid superset. ``gap``: ``C - f - eps log alpha - g - eps log beta``
        on the support (CSR order), or on the pairs ``(rows, cols)`` only (the new pairs of :meth:`update`; the
        stored ones had their gaps brought back above 0 by the Sinkhorn updates).
        """
        rows, cols = (self.rows, self.cols) if rows is None else (rows, cols)
        # only the pairs below the threshold can lower a potential (lowering a row only raises its gaps)
        low = np.flatnonzero(gap < -OVERSHOOT * eps)
        if not low.size:
            return f, g
        rows, cols, gap = rows[low], cols[low], gap[low]
        row_min = np.zeros(len(f))
        np.minimum.at(row_min, rows, gap)
        f = f + row_min
        gap = gap - row_min[rows]
        col_min = np.zeros(len(g))
        np.minimum.at(col_min, cols, np.where(gap < -OVERSHOOT * eps, gap, 0.0))
        return f, g + col_min

    def absorb(self, f: np.ndarray, g: np.ndarray, eps: float) -> None:
        """Set the kernel ``K_ij = exp[(f_i + g_j - C_ij) / eps]`` on the support (scalings back to 1)."""
        self.merge()
        self.fb, self.gb, self.eps = f.copy(), g.copy(), eps
        self._set_kernel(np.exp((f[self.rows] + g[self.cols] - self.cost) / eps))

    def _set_transpose(self) -> None:
        """The stored pairs in column order (by column, then row): the permutation ``by_col`` of the CSR order, the
        rows in that order and the column pointers, the structure of the transposed kernel."""
        self.by_col, self.indptr_t = _counting_sort(self.cols, len(self.q))
        self.rows_t = self.rows[self.by_col]

    def _set_kernel(self, values: np.ndarray) -> None:
        """The kernel: CSR with the stored pairs' structure, and its transpose as a CSR matrix of its own (the
        column sums of :meth:`col_sums` are then a gather per fixed point, as the row sums are: scipy's product with
        the transposed view scatters into the output, which is slower)."""
        self.kernel = scipy.sparse.csr_matrix((values, self.cols, self.indptr), shape=(len(self.p), len(self.q)))
        self.kernel_t = scipy.sparse.csr_matrix((values[self.by_col], self.rows_t, self.indptr_t),
                                                shape=(len(self.q), len(self.p)))

    def valid_for(self, f: np.ndarray, g: np.ndarray, eps: float, lag: float = 0.0) -> bool:
        """Whether every pair outside the support has ``C - f - g > truncation * eps - lag`` (see module
        docstring)."""
        drift = float((f - self.f_built).max() + (g - self.g_built).max())
        return drift <= self.built_margin - self.truncation * eps + lag

    # ---------------------------------------------------------------- products
    def row_scaling(self, f: np.ndarray) -> np.ndarray:
        """``alpha_i u_i = alpha_i exp((f_i - f^b_i) / eps)``."""
        return self.a * np.exp((f - self.fb) / self.eps)

    def col_scaling(self, g: np.ndarray) -> np.ndarray:
        """``beta_j v_j = beta_j exp((g_j - g^b_j) / eps)``."""
        return self.b * np.exp((g - self.gb) / self.eps)

    def row_sums(self, g: np.ndarray) -> np.ndarray:
        """``sum_j K_ij beta_j exp((g_j - g^b_j) / eps)``: the row marginal up to the factor ``alpha_i u_i``."""
        scaled = self.col_scaling(g)
        sums = self.kernel @ scaled
        return sums + self.pending_kernel @ scaled if self.pending[0].size else sums

    def col_sums(self, f: np.ndarray) -> np.ndarray:
        """``sum_i K_ij alpha_i exp((f_i - f^b_i) / eps)``: the column marginal up to the factor ``beta_j v_j``."""
        scaled = self.row_scaling(f)
        sums = self.kernel_t @ scaled
        return sums + self.pending_kernel.T @ scaled if self.pending[0].size else sums

    def row_lse(self, f: np.ndarray, g: np.ndarray, eps: float) -> np.ndarray:
        """``LSE_j [log beta_j + (g_j - C_ij) / eps]`` over the support, ``log(row_sums(g)) - f^b / eps``, after
        re-absorbing ``(f, g)`` when they moved too far (:meth:`rebase`); ``-inf`` on a row without pairs."""
        self.rebase(f, g, eps)
        return np.log(self.row_sums(g)) - self.fb / self.eps

    def col_lse(self, f: np.ndarray, g: np.ndarray, eps: float) -> np.ndarray:
        """``LSE_i [log alpha_i + (f_i - C_ij) / eps]`` over the support, ``log(col_sums(f)) - g^b / eps``, after
        :meth:`rebase` (an extrapolated or corrected ``f`` can jump by hundreds of eps, and the scalings
        ``exp((f - f^b) / eps)`` would overflow)."""
        self.rebase(f, g, eps)
        return np.log(self.col_sums(f)) - self.gb / self.eps

    def rebase(self, f: np.ndarray, g: np.ndarray, eps: float) -> None:
        """Absorb ``(f, g)`` into the kernel once either moved by more than ``ABSORB * eps`` from the absorbed
        potentials, so that the scalings ``exp((f - f^b) / eps)`` of the next sums stay far from overflow."""
        if max(np.abs(f - self.fb).max(), np.abs(g - self.gb).max()) > ABSORB * eps:
            self.absorb(f, g, eps)

    def cell_plan(self, f: np.ndarray, g: np.ndarray, rows: np.ndarray, cols: np.ndarray, n_rows: int,
                  n_cols: int) -> scipy.sparse.coo_matrix:
        """The plan ``pi_ij = alpha_i u_i K_ij beta_j v_j`` at ``(f, g)`` summed over cells of the points:
        ``P_kl = sum_{i: rows_i = k, j: cols_j = l} pi_ij`` (``n_rows`` x ``n_cols``, every pair of the support,
        the pending ones merged first)."""
        self.merge()  # the pending pairs of the support updates into the kernel read here
        # P = R diag(alpha u) K diag(beta v) C
        scaled_rows = scipy.sparse.csr_matrix((self.row_scaling(f), (rows, np.arange(len(f)))), shape=(n_rows, len(f)))
        scaled_cols = scipy.sparse.csr_matrix((self.col_scaling(g), (np.arange(len(g)), cols)), shape=(len(g), n_cols))
        return (scaled_rows @ self.kernel @ scaled_cols).tocoo()


class _Sinkhorn:
    """The hooks (:class:`~RobotSlicer.Logic.ot.sinkhorn.LoopHooks`) with which one level's truncated kernel
    (:class:`_Level`) runs :func:`~RobotSlicer.Logic.ot.sinkhorn.sinkhorn_loop`: when to update or rebuild the
    support (``LAG``), the :class:`Anderson` acceleration and its restarts, the detection of stalled balanced
    iterations (``STALL``) and their cell corrections (``CELL``, ``CELL_SHIFT``). ``rho``: ``tau^2`` (None:
    balanced)."""

    def __init__(self, level: _Level, rho: float | None) -> None:
        self.level, self.rho = level, rho
        self.cell_corrections = 0
        self._cells: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # cell of each point, by eps

    def solve(self, f: np.ndarray, g: np.ndarray, eps: float, tol: float, max_iter: int, memory: int
              ) -> tuple[np.ndarray, np.ndarray, float, int]:
        """Sinkhorn iterations at ``eps`` from ``(f, g)`` until the residual is <= ``tol`` or ``max_iter``.

        The support is built from the starting potentials and checked after every iteration; once the potentials
        exceed its validity bound by ``LAG * eps`` -- when the iterations end, as soon as they exceed it -- it is
        updated (:meth:`_Level.update`; rebuilt when that would exceed the size limit), at most once per
        iteration, so that the potentials returned are always those of a valid support.
        The iterations are accelerated by :class:`Anderson` with ``memory`` past iterates (0: plain Sinkhorn); an
        update only adds pairs below the margin, which leaves the fixed-point map of the iterations unchanged up to
        their tiny weights, so the history is kept (a rebuild resets it). Balanced iterations whose residual did not
        halve over the last ``STALL`` ones get a cell correction (:meth:`cell_correction`; not with ``memory`` 0,
        plain Sinkhorn), which restarts the acceleration. The pairs added by the updates may still be pending on
        return (:meth:`_Level.all_pairs` lists them all; :meth:`_Level.merge` moves them into the CSR arrays).
        """
        level = self.level
        f, g = level.build(f, g, eps)
        self.eps, self.memory, self.iterations = eps, memory, 0
        self.accel = Anderson(np.sqrt(level.a / level.a.sum()), memory)
        self.history: list[float] = []  # residuals since the start or the last cell correction
        run = sinkhorn_loop(level, level.a, f, g, [eps], self.rho, tol=tol, max_iter=max_iter, hooks=self)
        return run.f, run.g, run.residual, run.iterations

    def check(self, f: np.ndarray, g: np.ndarray, residual: float, done: bool) -> Restart | None:
        """The loop's check: a non-finite residual raises :class:`SparseUnavailableError`; potentials past the
        support's validity bound update (or rebuild) it and go on from the potentials it was built for; stalled
        balanced iterations get a cell correction and a g-update."""
        level, eps = self.level, self.eps
        if not math.isfinite(residual):
            raise SparseUnavailableError(f"non-finite marginal residual after {self.iterations} iterations at blur "
                                         f"{math.sqrt(eps):.3g}")
        if not level.valid_for(f, g, eps, 0.0 if done else LAG * eps):
            updated = level.update(f, g, eps)
            if updated is None:
                updated = level.build(f, g, eps)
                self.accel.reset()
            return Restart(*updated)
        if done:
            return None
        history = self.history
        history.append(residual)
        if self.memory and self.rho is None and len(history) > STALL and residual > 0.5 * history[-1 - STALL]:
            f, g = self.cell_correction(f, g, eps)
            self.history = []
            self.accel.reset()
            # the stopping test measures the rows only: the columns must be exact, hence the g-update
            return Restart(f, g, update_g=True)
        return None

    def accelerate(self, f: np.ndarray, f_next: np.ndarray, residual: float) -> np.ndarray:
        """The Anderson step from ``f``, its plain update ``f_next`` and the residual of ``f``."""
        self.iterations += 1
        return self.accel.step(f, f_next, residual)

    def cell_correction(self, f: np.ndarray, g: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
        r"""Balanced potentials corrected by the best shifts that are constant on the cells of a grid of edge
        ``CELL * sqrt(eps)``: ``f_i + eps x_{k(i)}``, ``g_j + eps y_{l(j)}`` with ``(x, y)`` from
        :func:`cell_scaling` on the plan summed over the cells, ``P_kl = sum_{i in k, j in l} pi_ij``.

        Along such shifts the (truncated) dual objective of the level is, up to a constant,
        ``eps [sum_k A_k x_k + sum_l B_l y_l - sum_kl P_kl exp(x_k + y_l)]`` (``A``, ``B``: the masses of the
        cells): the correction maximises the dual over this subspace exactly -- a two-level (aggregation)
        correction of the modes that Sinkhorn's local updates hardly move, the mass that must travel between
        weakly coupled pieces of the clouds (see the module docstring).
        """
        level = self.level
        cells = self._cells.get(eps)
        if cells is None:
            origin = np.minimum(level.p.min(0), level.q.min(0))
            cells = self._cells[eps] = (cell_index(level.p, origin, CELL * math.sqrt(eps)),
                                        cell_index(level.q, origin, CELL * math.sqrt(eps)))
        rows, cols = cells
        n_rows, n_cols = int(rows.max()) + 1, int(cols.max()) + 1
        plan = level.cell_plan(f, g, rows, cols, n_rows, n_cols)
        x, y = cell_scaling(plan.row, plan.col, plan.data, np.bincount(rows, level.a, n_rows),
                            np.bincount(cols, level.b, n_cols), CELL_SHIFT)
        self.cell_corrections += 1
        log.debug("sparse: cell correction on %d x %d cells at sigma %.3g, shifts up to %.3g eps", n_rows, n_cols,
                  math.sqrt(eps), max(np.abs(x).max(), np.abs(y).max()))
        return f + eps * x[rows], g + eps * y[cols]


def cell_scaling(i: np.ndarray, j: np.ndarray, plan: np.ndarray, a: np.ndarray, b: np.ndarray, bound: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    r"""Scalings ``(x, y)`` of a small sparse plan towards the marginals ``(a, b)``, by damped Newton ascent on::

        Phi(x, y) = sum_k a_k x_k + sum_l b_l y_l - sum_kl P_kl exp(x_k + y_l),        |x|, |y| <= bound

    (``P_kl = plan`` at the pairs ``(i, j)``; ``b`` is rescaled to the total of ``a``, so that the constant shift
    ``(x + c, y - c)`` of balanced OT leaves ``Phi`` unchanged). ``grad Phi = (a - r, b - c)`` with ``r``, ``c`` the
    marginals of ``P_kl exp(x_k + y_l)``, and the Newton system ``[[diag r, M], [M^T, diag c]] d = grad`` is solved
    on its Schur complement ``(diag r - M diag(1/c) M^T) d_x`` (a graph Laplacian, null vector 1) by Jacobi-
    preconditioned conjugate gradients. Newton -- unlike Sinkhorn's alternating updates, which move a mode of
    curvature ``mu`` by a fraction ``mu`` per iteration -- solves the weakly coupled modes of ``P`` in one step.
    Steps are backtracked (Armijo) so that ``Phi`` increases, and end at the box ``bound`` (a trust region: the
    plan is truncated, the pairs it misses must stay negligible). Stops early, with the shifts reached so far, when a
    row or column of ``P`` carries no mass or a step is not finite.
    """
    n_a, n_b = len(a), len(b)
    b = b * (a.sum() / b.sum())
    x, y = np.zeros(n_a), np.zeros(n_b)

    def objective(x: np.ndarray, y: np.ndarray) -> float:
        return float(a @ x + b @ y - (plan * np.exp(x[i] + y[j])).sum())

    value = objective(x, y)
    for _ in range(NEWTON_ITER):
        weight = plan * np.exp(x[i] + y[j])
        r, c = np.bincount(i, weight, n_a), np.bincount(j, weight, n_b)
        if not (r.min() > 0 and c.min() > 0):
            break
        grad = np.concatenate([a - r, b - c])
        m = scipy.sparse.csr_matrix((weight, (i, j)), shape=(n_a, n_b))
        schur = (scipy.sparse.diags(r) - m @ scipy.sparse.diags(1.0 / c) @ m.T).tocsr()
        diag = schur.diagonal()  # 0 (to rounding) on a row cell whose columns serve no other: any step fits it
        d_x = scipy.sparse.linalg.cg(schur, grad[:n_a] - m @ (grad[n_a:] / c), rtol=CG_TOL, maxiter=CG_ITER,
                                     M=scipy.sparse.diags(1.0 / np.where(diag > 1e-9 * r, diag, r)))[0]
        step = np.concatenate([d_x, (grad[n_a:] - m.T @ d_x) / c])
        if not np.isfinite(step).all():
            break
        now = np.concatenate([x, y])
        room = np.where(step > 0, bound - now, -bound - now)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_box = float(np.min(np.where(step != 0, room / step, np.inf)))
        t, slope = min(1.0, t_box), float(grad @ step)
        while t > 1e-6 and objective(x + t * step[:n_a], y + t * step[n_a:]) < value + 1e-4 * t * slope:
            t /= 2
        if t <= 1e-6 or slope <= 0:
            break
        x, y = x + t * step[:n_a], y + t * step[n_a:]
        value = objective(x, y)
        if t >= t_box:
            break
    return x, y


class Anderson:
    r"""Safeguarded Anderson acceleration (type II, Walker and Ni 2011) of the Sinkhorn fixed point ``f = T(f)``.

    ``T(f) = F(G(f))`` is one full Sinkhorn iteration (the g-update, then the f-update). With the last ``memory``
    differences of the iterates and of their residuals ``r_k = T(f_k) - f_k``, the next iterate is::

        f_{k+1} = T(f_k) - sum_l gamma_l (Delta T)_l,    gamma = argmin || r_k - Delta R gamma ||_w

    (``w = sqrt(alpha)``: the residual in mm^2 weighted by the mass of each point). The least-squares problem is
    solved on its normal equations, ``(Delta R^T Delta R) gamma = Delta R^T r_k``, with the Gram matrix kept up to
    date one column per iteration (``memory`` dot products instead of a factorisation of the N x memory matrix) and
    solved by its eigendecomposition, dropping the eigenvalues below ``GRAM_CUTOFF`` times the largest (directions
    that the rounding of the Gram matrix cannot resolve). Safeguard: when the marginal residual grows above
    ``RESTART`` times the best one reached since the last restart, the history is dropped and the plain Sinkhorn
    step ``T(f_k)`` is taken, so that a bad extrapolation costs one iteration.
    """

    def __init__(self, weight: np.ndarray, memory: int) -> None:
        self.weight, self.memory = weight, memory
        # ring buffers of the last ``memory`` differences, one column each (Fortran order: a column is contiguous);
        # the column order does not matter to the least-squares fit, so nothing is ever shifted or re-stacked
        self.d_res = np.zeros((len(weight), memory), order="F")
        self.d_t = np.zeros((len(weight), memory), order="F")
        self.gram = np.zeros((memory, memory))  # d_res^T d_res on the columns filled so far
        self.reset()

    def reset(self) -> None:
        self.f_prev = self.t_prev = None
        self.count = self.head = 0
        self.best = math.inf

    def step(self, f: np.ndarray, t: np.ndarray, residual: float) -> np.ndarray:
        """The next iterate from ``f_k``, ``T(f_k)`` and the marginal residual of ``f_k``."""
        if self.memory == 0:
            return t
        if residual > RESTART * self.best:
            self.reset()
        self.best = min(self.best, residual)
        res = (t - f) * self.weight
        if self.f_prev is not None:
            col = self.head
            np.subtract(res, self.res_prev, out=self.d_res[:, col])
            np.subtract(t, self.t_prev, out=self.d_t[:, col])
            self.count = min(self.count + 1, self.memory)  # the filled columns are 0 .. count - 1
            self.gram[col, : self.count] = self.gram[: self.count, col] = _columns_dot(self.d_res[:, : self.count],
                                                                                        self.d_res[:, col])
            self.head = (col + 1) % self.memory
        self.f_prev, self.t_prev, self.res_prev = f, t, res
        if not self.count:
            return t
        k = self.count
        values, vectors = np.linalg.eigh(self.gram[:k, :k])
        keep = values > GRAM_CUTOFF * max(float(values[-1]), 0.0)
        if not keep.any():
            return t
        vectors = vectors[:, keep]
        gamma = vectors @ ((vectors.T @ _columns_dot(self.d_res[:, :k], res)) / values[keep])
        return t - np.einsum("nk,k->n", self.d_t[:, :k], gamma)


def _columns_dot(columns: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``columns^T v`` for an (N, k) matrix of a few columns, in numpy's own loop: a multithreaded BLAS call of this
    size costs more in thread hand-offs than the products themselves when the cores are shared."""
    return np.einsum("nk,n->k", columns, v)


@dataclass
class SparseSolution:
    """Converged potentials (float64 numpy), the final support and diagnostics of :func:`sparse_potentials`:
    ``rebuilds`` full support builds, ``updates`` partial ones (:meth:`_Level.update`) and ``corrections`` cell
    corrections of stalled iterations (:meth:`_Sinkhorn.cell_correction`), all levels together."""

    f: np.ndarray
    g: np.ndarray
    support: Support
    residual: float
    iterations: int
    rebuilds: int
    updates: int
    levels: int
    corrections: int = 0


def sparse_potentials(
    p: np.ndarray,
    q: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray,
    *,
    blur: float,
    reach: float | None,
    tol: float,
    max_iter: int,
    truncation: float = TRUNCATION,
    max_pairs_per_point: int = MAX_PAIRS_PER_POINT,
    memory: int = MEMORY,
    coarse_iter: int = COARSE_ITER,
    init: tuple[np.ndarray, np.ndarray] | None = None,
) -> SparseSolution:
    r"""Potentials of Eq. ``unbalanced_Sinkhorn`` at ``eps = blur^2`` by truncated multiscale Sinkhorn.

    Parameters
    ----------
    p, q : (N, D), (M, D) float64
        Features (mm), centred. ``alpha``, ``beta``: (N,), (M,) masses.
    blur, reach : float, float or None
        sigma and tau (mm); eps = blur^2, rho = reach^2.
    tol, max_iter
        Stop the iterations at the target eps when the marginal residual is <= ``tol`` or after ``max_iter``.
    truncation : float
        Pairs with ``C - f' - g' > truncation * eps`` are dropped (on the coarse levels: above
        ``min(truncation, COARSE_TRUNCATION) * eps``).
    max_pairs_per_point : int
        Raise :class:`SparseUnavailableError` when a support exceeds this many pairs per point.
    memory : int
        Iterates kept by the Anderson acceleration of the Sinkhorn iterations (:class:`Anderson`); 0 for plain
        Sinkhorn (without the cell corrections of :meth:`_Sinkhorn.cell_correction` either).
    coarse_iter : int
        Most Sinkhorn iterations on each coarse level (each stops earlier at ``tol``).
    init : ((N,), (M,)) float64, optional
        Potentials ``(f, g)`` at ``eps = blur^2`` of a nearby problem (:func:`moved_start`) to start the iterations
        on the full clouds from, instead of the coarse levels.

    Levels: sigma_l = blur 2^l on grids of cell 2 sigma_l, coarsest first, each solved at eps_l = sigma_l^2 from
    the potentials of the level above; then the full clouds at eps = blur^2. The iterations stop at the same test
    from any start, so a warm start changes the potentials returned by no more than ``tol`` allows.
    """
    if not sparse_kernels.available():
        raise SparseUnavailableError("the sparse backend's compiled loops need numba, which is not installed")
    rho = None if reach is None else reach * reach
    n, m = len(p), len(q)
    # solved with both clouds in Z-order: neighbours in space are neighbours in memory (see spatial_order)
    order_p, order_q = spatial_order(p), spatial_order(q)
    p, q, alpha, beta = p[order_p], q[order_q], alpha[order_p], beta[order_q]
    # not sparse: more pairs per point than allowed, or a good part of all pairs (a dense backend is then better)
    fine = _Level(p, q, alpha, beta, truncation, int(min(max_pairs_per_point * (n + m), DENSE_FRACTION * n * m)),
                  BLOCK_SIGMAS * blur)
    levels, rebuilds, updates, corrections, it_coarse = 1, 0, 0, 0, 0
    both = np.vstack([p, q])
    lo = both.min(0)
    diameter = max(float(np.linalg.norm(both.max(0) - lo)), blur)
    level, grids = None, None
    f = g = np.zeros(0)
    # the coarse levels sigma_l = blur 2^l from the first at or above half the diameter (at least one) down to 2 blur
    coarse = [] if init is not None else epsilon_schedule(max(diameter / 2, 2 * blur), blur, 0.5)[:-1]
    for eps_level in coarse:
        sigma = math.sqrt(eps_level)
        gp, gq = grid_clusters(p, alpha, 2 * sigma, lo), grid_clusters(q, beta, 2 * sigma, lo)
        new = _Level(gp.points, gq.points, gp.mass, gq.mass, min(truncation, COARSE_TRUNCATION),
                     len(gp.points) * len(gq.points), BLOCK_SIGMAS * sigma)
        if level is None:
            f, g = np.zeros(len(gp.points)), np.zeros(len(gq.points))
        else:
            f, g = _refine(level, rho, f, g, grids, (gp, gq), p, q, eps_level)
        solver = _Sinkhorn(new, rho)
        f, g, res, its = solver.solve(f, g, eps_level, tol, coarse_iter, memory)
        log.debug("sparse: level sigma %.3g: %d x %d points, %d iterations, residual %.3g", sigma,
                  len(gp.points), len(gq.points), its, res)
        it_coarse += its
        rebuilds, updates, corrections = (rebuilds + new.rebuilds, updates + new.updates,
                                          corrections + solver.cell_corrections)
        levels += 1
        level, grids = new, (gp, gq)
        del solver  # it holds the previous level: freed as soon as the next one is built
    eps = blur * blur
    if init is None:
        f, g = _refine(level, rho, f, g, grids, (None, None), p, q, eps)
    else:
        f, g = init[0][order_p], init[1][order_q]
    del level, grids  # the coarse kernels go before the fine support is built (peak memory)
    solver = _Sinkhorn(fine, rho)
    f, g, residual, it = solver.solve(f, g, eps, tol, max_iter, memory)
    rebuilds, updates, corrections = (rebuilds + fine.rebuilds, updates + fine.updates,
                                      corrections + solver.cell_corrections)
    log.debug("sparse: %d levels, %d coarse + %d fine iterations, %d fine support updates, %d cell corrections, "
              "residual %.3g", levels, it_coarse, it, fine.updates, corrections, residual)
    # Final support: the pairs within ``truncation`` of the final potentials (what the matching sums over).
    pair_rows, pair_cols, cost = fine.all_pairs()
    gap = cost - (f + eps * fine.log_a)[pair_rows] - (g + eps * fine.log_b)[pair_cols]
    keep = gap <= (truncation + fine.log_size) * eps
    rows, cols, gap = order_p[pair_rows[keep]], order_q[pair_cols[keep]], gap[keep]
    del fine, solver, keep  # its pairs, kernel and query index (several arrays per stored pair) before the plan
    support = _support_with_plan(rows, cols, gap, n, m, eps, float(alpha.sum() * beta.sum()))
    f_out, g_out = np.empty(n), np.empty(m)
    f_out[order_p], g_out[order_q] = f, g
    return SparseSolution(f=f_out, g=g_out, support=support, residual=residual, iterations=it, rebuilds=rebuilds,
                          updates=updates, levels=levels, corrections=corrections)


@dataclass
class WarmStart:
    """What a later matching of moved points needs to start from a solution: its potentials ``f``, ``g``
    (float64, mm^2), the features ``p`` (N, D) and ``q`` (M, D) it was solved for, and the plan's barycentres
    ``p_bar_i = sum_j pi_ij q_j / sum_j pi_ij`` (``p_i`` on rows without pairs)."""

    f: np.ndarray
    g: np.ndarray
    p: np.ndarray
    q: np.ndarray
    p_bar: np.ndarray


def warm_record(sol: SparseSolution, p: np.ndarray, q: np.ndarray) -> WarmStart:
    """The :class:`WarmStart` of the solution ``sol`` of the problem with features ``p``, ``q`` (one sparse product
    with the plan stored on its support)."""
    p_bar = sol.support.weights @ q
    empty = sol.support.mass <= 0
    p_bar[empty] = p[empty]
    return WarmStart(f=sol.f, g=sol.g, p=p, q=q, p_bar=p_bar)


def moved_start(warm: WarmStart, p: np.ndarray, q: np.ndarray, blur: float, rho: float | None
                ) -> tuple[np.ndarray, np.ndarray] | None:
    r"""Starting potentials at ``eps = blur^2`` for the problem of ``warm`` with its moving features moved to ``p``
    (the fixed ones ``q`` unchanged), or None -- start from the coarse levels -- when ``q`` or the sizes differ, or
    when the points moved by more than ``WARM_MOVE * blur`` (root mean square).

    With ``d_i = p_i - p0_i``, the cost changes by ``C'_ij - C_ij = <d_i, p0_i - q_j> + |d_i|^2 / 2``, and the
    f-update ``f_i = -lambda eps LSE_j [log beta_j + (g_j - C_ij) / eps]`` at fixed ``g`` changes, to first order
    in ``d_i``, by ``lambda`` times the mean of that change under row ``i`` of the plan::

        f'_i = f_i + lambda (<d_i, p0_i - p_bar_i> + |d_i|^2 / 2),        g' = g

    (``lambda = 1 / (1 + eps / rho)``, 1 when balanced): the points carry their potentials along, so that the rows
    start near their converged marginals instead of at the stale costs.
    """
    if warm.p.shape != p.shape or warm.q.shape != q.shape or not np.array_equal(warm.q, q):
        return None
    d = p - warm.p
    moved = np.einsum("nd,nd->n", d, d)
    if float(moved.mean()) > (WARM_MOVE * blur) ** 2:
        return None
    lam = damping(blur * blur, rho)
    return warm.f + lam * (np.einsum("nd,nd->n", d, warm.p - warm.p_bar) + 0.5 * moved), warm.g


def _support_with_plan(rows: np.ndarray, cols: np.ndarray, gap: np.ndarray, n: int, m: int, eps: float,
                       total: float) -> Support:
    """The :class:`Support` of the pairs ``(rows, cols)`` (no duplicates, any order) with the plan on them:
    ``pi_ij = alpha_i beta_j exp((f_i + g_j - C_ij) / eps) = |alpha| |beta| exp(-gap_ij / eps)`` (``gap`` with the
    log-masses in, ``total = |alpha| |beta|``), each row summed from its smallest gap so that no row underflows."""
    order, indptr = _counting_sort(rows, n)  # grouped by row
    rows, cols, gap = rows[order], cols[order], gap[order]
    least = _segment_min(gap, indptr)
    scaled = np.exp(-(gap - least[rows]) / eps)
    sums = np.bincount(rows, scaled, minlength=n)
    mass = np.zeros(n)
    has = sums > 0
    mass[has] = total * np.exp(-least[has] / eps) * sums[has]
    weights = scipy.sparse.csr_matrix((scaled / sums[rows], cols, indptr), shape=(n, m))
    return Support(rows=torch.from_numpy(rows.astype(np.int64)), cols=torch.from_numpy(cols.astype(np.int64)), n=n,
                   m=m, mass=mass, weights=weights)


def _refine(level: _Level, rho: float | None, f: np.ndarray, g: np.ndarray, coarse: tuple[Grid, Grid],
            finer: tuple[Grid | None, Grid | None], p: np.ndarray, q: np.ndarray, eps: float
            ) -> tuple[np.ndarray, np.ndarray]:
    r"""Potentials on the next finer level (grid, or the points for ``None``) at its ``eps``: one Sinkhorn
    iteration at ``eps`` (reach ``rho = tau^2``; None: balanced) on the coarse measures of ``level``, evaluated at
    the finer points::

        f(x) = -lambda eps LSE_J [log beta_J + (g_J - |x - q_J|^2 / 2) / eps]
        g(y) = -lambda eps LSE_I [log alpha_I + (f^*_I - |p_I - y|^2 / 2) / eps],  f^*_I = f(p_I)

    over the coarse cells that carry mass for the coarse cell of ``x`` (or ``y``): gap below ``EXTEND`` times the
    coarse eps, and at least the pair of smallest gap. Taking the finer ``eps`` matters: the potentials carry terms
    of the order of ``eps log(mass)``, and extrapolating at the coarse one leaves ``f + g`` many finer eps too high
    (plan masses far above the marginals at the start, and a support larger than needed).
    """
    level.merge()  # the pairs added by its support updates join the CSR arrays read here
    lam = damping(eps, rho)
    gap = level.cost - (f + level.eps * level.log_a)[level.rows] - (g + level.eps * level.log_b)[level.cols]
    col_min = _segment_min(gap[level.by_col], level.indptr_t)  # the columns' pairs, in the transpose's order
    # every coarse cell keeps at least its best pair (unbalanced OT: a cell may carry hardly any mass)
    keep = ((gap <= EXTEND * level.eps) | (gap <= _segment_min(gap, level.indptr)[level.rows])
            | (gap <= col_min[level.cols]))
    shape = (len(level.p), len(level.q))
    kept_rows = level.rows[keep]  # CSR order
    rows_csr = scipy.sparse.csr_matrix((np.ones(kept_rows.size), level.cols[keep], _indptr(kept_rows, shape[0])),
                                       shape)
    cols_csr = rows_csr.T.tocsr()
    f_coarse = _softmin(level.p, np.arange(len(level.p)), rows_csr, level.q, level.b, g, eps, lam)

    def side(args: tuple) -> np.ndarray:
        grid, fine_grid, pts, pairs, other_pts, other_mass, other_pot = args
        parent = grid.parent
        if fine_grid is not None:  # the coarse cell of each finer centroid: that of any of its points
            first = np.zeros(len(fine_grid.points), np.int64)
            first[fine_grid.parent] = np.arange(len(fine_grid.parent))
            parent = grid.parent[first]
        return _softmin(pts if fine_grid is None else fine_grid.points, parent, pairs, other_pts, other_mass,
                        other_pot, eps, lam)

    f_fine, g_fine = parallel_map(side, [(coarse[0], finer[0], p, rows_csr, level.q, level.b, g),
                                         (coarse[1], finer[1], q, cols_csr, level.p, level.a, f_coarse)])
    return f_fine, g_fine


def _softmin(points: np.ndarray, parent: np.ndarray, pairs: scipy.sparse.csr_matrix, other_pts: np.ndarray,
             other_mass: np.ndarray, other_pot: np.ndarray, eps: float, lam: float) -> np.ndarray:
    """``-lam eps LSE_J [log m_J + (h_J - |x_k - y_J|^2 / 2) / eps]`` for each point ``x_k``, over the ``J`` of row
    ``parent[k]`` of ``pairs`` (``m``, ``h``, ``y``: ``other_mass``, ``other_pot``, ``other_pts``), by the compiled
    :func:`.sparse_kernels.softmin`."""
    offset = np.log(np.maximum(other_mass, 1e-300)) * eps + other_pot
    return sparse_kernels.softmin(np.ascontiguousarray(points, np.float64), parent.astype(np.int64, copy=False),
                                  pairs.indptr, pairs.indices, np.ascontiguousarray(other_pts, np.float64), offset,
                                  float(eps), float(lam))
