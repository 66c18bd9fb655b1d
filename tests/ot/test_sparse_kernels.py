"""The sparse backend's compiled loops against numpy and scipy evaluations of the same formulas."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
from scipy.special import logsumexp

from RobotSlicer.Logic.ot import sparse, sparse_kernels


@pytest.mark.parametrize("dim", [3, 7])
def test_candidate_pairs_are_exactly_the_candidates_below_the_bound(dim):
    # every (row, column) of the given sets with |p - q|^2 / 2 - fp - gq <= bound, once each, in row order, with its
    # gap; dim 7: positions and feature coordinates (the cost sums over all of them)
    rng = np.random.default_rng(1)
    p, q = rng.normal(size=(400, dim)) * 10, rng.normal(size=(500, dim)) * 10
    fp, gq = rng.normal(size=400) * 30, rng.normal(size=500) * 30
    rows, cols = rng.choice(400, 150, replace=False), rng.choice(500, 300, replace=False)
    bound = 20.0 * dim  # about the same share of pairs below it in any dimension
    i, j, gap = sparse_kernels.candidate_pairs(p, q, fp, gq, rows, cols, bound)
    cost = ((p[rows][:, None] - q[cols][None]) ** 2).sum(-1) / 2
    want = cost - fp[rows][:, None] - gq[cols][None]
    a, b = np.nonzero(want <= bound)  # row-major: the order of rows, then of cols
    assert a.size > 4 * 64  # more pairs than the first buffer holds: it grows
    np.testing.assert_array_equal(i, rows[a])
    np.testing.assert_array_equal(j, cols[b])
    np.testing.assert_allclose(gap, want[a, b], rtol=0, atol=1e-9)


def test_candidate_pairs_of_empty_sets_and_all_pairs():
    rng = np.random.default_rng(2)
    p, q, fp, gq = rng.normal(size=(20, 3)), rng.normal(size=(30, 3)), np.zeros(20), np.zeros(30)
    none = np.zeros(0, np.int64)
    for rows, cols in ((none, np.arange(30)), (np.arange(20), none)):
        i, j, gap = sparse_kernels.candidate_pairs(p, q, fp, gq, rows, cols, 1e9)
        assert i.size == j.size == gap.size == 0
    i, j, _ = sparse_kernels.candidate_pairs(p, q, fp, gq, np.arange(20), np.arange(30), 1e9)  # a bound above all
    every = {(a, b) for a in range(20) for b in range(30)}
    assert i.size == 600 and set(zip(i.tolist(), j.tolist(), strict=True)) == every


def test_box_bound_is_the_distance_to_the_box_less_the_potential():
    rng = np.random.default_rng(3)
    q, g = rng.normal(size=(1000, 3)) * 5, rng.normal(size=1000)
    lo, hi = np.array([-1.0, -2.0, 0.0]), np.array([1.0, 0.5, 3.0])
    closest = np.clip(q, lo, hi)
    np.testing.assert_allclose(sparse_kernels.box_bound(q, g, lo, hi), ((q - closest) ** 2).sum(1) / 2 - g,
                               rtol=0, atol=1e-12)
    inside = np.all((q >= lo) & (q <= hi), axis=1)
    assert inside.any() and np.allclose(sparse_kernels.box_bound(q, g, lo, hi)[inside], -g[inside])


def test_softmin_is_the_log_sum_exp_over_each_row():
    # -lam eps LSE_J [log m_J + (h_J - |x_k - y_J|^2 / 2) / eps] over the J of row parent[k], against scipy's
    # logsumexp, with logits in the hundreds (the largest is taken out of the sum)
    rng = np.random.default_rng(4)
    fine, eps, lam = rng.normal(size=(300, 3)) * 20, 0.7, 0.9
    mass, pot = rng.uniform(0.1, 2.0, 60), rng.normal(size=60) * 50
    other = rng.normal(size=(60, 3)) * 20
    pairs = scipy.sparse.random(40, 60, density=0.2, random_state=5, format="csr")
    pairs = (pairs + scipy.sparse.eye(40, 60, format="csr")).tocsr()  # every row holds a pair
    parent = rng.integers(0, 40, 300)
    got = sparse._softmin(fine, parent, pairs, other, mass, pot, eps, lam)
    want = np.empty(300)
    for k in range(300):
        js = pairs.indices[pairs.indptr[parent[k]]:pairs.indptr[parent[k] + 1]]
        logit = np.log(mass[js]) + (pot[js] - ((fine[k] - other[js]) ** 2).sum(1) / 2) / eps
        want[k] = -lam * eps * logsumexp(logit)
    assert np.abs(want).max() > 100
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_sparse_backend_without_numba_is_unavailable(monkeypatch):
    # the matching layer catches this and runs an exact backend
    monkeypatch.setattr(sparse_kernels, "numba", None)
    p = np.random.default_rng(6).normal(size=(50, 3))
    with pytest.raises(sparse.SparseUnavailableError, match="numba"):
        sparse.sparse_potentials(p, p + 0.1, np.ones(50), np.ones(50), blur=0.5, reach=None, tol=1e-3, max_iter=10)
