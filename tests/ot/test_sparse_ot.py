"""The sparse (truncated multiscale) CPU backend against the exact dense backend, and its support structure."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from RobotSlicer.Logic.ot import matching as ot
from RobotSlicer.Logic.ot import sparse as sparse_ot
from RobotSlicer.Logic.ot import support_index
from RobotSlicer.Logic.ot.matching import RobotMatching
from RobotSlicer.Logic.ot.reductions import DenseReductions


@pytest.fixture(scope="module")
def vessel_patch(vessel_pair):
    """1,000 moving points of one lung region (about 1 mm apart along the vessels) and the 1,000 fixed points
    that correspond to them: a realistic deformation with blur-scale sampling."""
    source, target = vessel_pair
    centre = source.points.mean(0)
    idx = np.sort(np.argsort(np.linalg.norm(source.points - centre, axis=1))[:1000])
    src, tgt = source.subset(idx), target.subset(idx)
    return src.points, tgt.points, src.masses(), tgt.masses()


def test_csr_order_sorts_pairs_by_row_then_column_like_numpy():
    # the radix sort through scipy's CSR -> CSC conversion against numpy's lexsort, with empty rows and columns
    rng = np.random.default_rng(0)
    keys = rng.choice(40 * 50, 700, replace=False)
    i, j = keys // 50, keys % 50
    order, indptr = sparse_ot._csr_order(i, j, 40, 50)
    assert np.array_equal(order, np.lexsort((j, i)))
    assert np.array_equal(indptr, np.concatenate([[0], np.cumsum(np.bincount(i, minlength=40))]))
    stable, starts = sparse_ot._counting_sort(i, 40)
    assert np.array_equal(stable, np.argsort(i, kind="stable")) and np.array_equal(starts, indptr)


@pytest.mark.parametrize(("blur", "reach"), [(2.0, None), (2.0, 10.0), (1.0, 5.0)])
def test_sparse_matching_equals_exact_backend(vessel_patch, blur, reach):
    x, y, a, b = vessel_patch
    a, b = a / a.sum(), b / b.sum()
    exact = RobotMatching(blur=blur, reach=reach, backend="tensorized", tol=1e-5, max_iter=5000)
    sparse = RobotMatching(blur=blur, reach=reach, backend="sparse", tol=1e-5, max_iter=5000)
    ref = exact.match(torch.tensor(x), torch.tensor(y), alpha=torch.tensor(a), beta=torch.tensor(b))
    got = sparse.match(torch.tensor(x), torch.tensor(y), alpha=torch.tensor(a), beta=torch.tensor(b))
    assert ref.potentials.converged and got.potentials.converged
    assert got.potentials.backend == "sparse+sparse"
    dv = (got.v - ref.v).norm(dim=1).numpy()
    assert np.quantile(dv, 0.99) <= 0.05, np.quantile(dv, 0.99)
    assert float((got.w - ref.w).abs().max() / ref.w.abs().max()) <= 1e-3
    # potentials: equal up to the constant shift of balanced OT, relative to their spread
    f_ref, f = ref.potentials.f.numpy(), got.potentials.f.numpy()
    shift = 0.0 if reach is not None else float(np.median(f - f_ref))
    assert np.abs(f - shift - f_ref).max() <= 1e-3 * np.ptp(f_ref) + 1e-2 * blur**2
    # at blur about the sampling distance the plan is sparse: tens of pairs per point, not N
    if blur <= 2.0:
        assert got.potentials.support.rows.numel() < 0.1 * len(x) * len(y)


def test_sparse_matching_equals_exact_backend_at_5_mm_blur(vessel_pair):
    # 2,000 points drawn over both lungs (~5 mm apart along the vessels), blur 5 mm, reach 20 mm: the plan is still
    # sparse there (~55 pairs per point), and the matching equals the dense one (balanced, same points: p99 of |dv|
    # 8.5e-3 mm, measured once -- its dense reference needs ~4 minutes here)
    source, target = vessel_pair
    idx = np.sort(np.random.default_rng(0).choice(len(source), 2000, replace=False))
    x, y = torch.tensor(source.points[idx]), torch.tensor(target.points[idx])
    a, b = source.masses()[idx], target.masses()[idx]
    a, b = torch.tensor(a / a.sum()), torch.tensor(b / b.sum())
    kw = dict(blur=5.0, reach=20.0, tol=1e-5, max_iter=5000)
    ref = RobotMatching(backend="tensorized", **kw).match(x, y, alpha=a, beta=b)
    got = RobotMatching(backend="sparse", **kw).match(x, y, alpha=a, beta=b)
    assert ref.potentials.converged and got.potentials.converged and got.potentials.backend == "sparse+sparse"
    assert got.potentials.support.rows.numel() < 100 * len(x)
    assert np.quantile((got.v - ref.v).norm(dim=1).numpy(), 0.99) <= 0.05
    assert float((got.w - ref.w).abs().max() / ref.w.max()) <= 1e-3
    f_ref, f = ref.potentials.f.numpy(), got.potentials.f.numpy()
    assert np.abs(f - f_ref).max() <= 1e-3 * np.ptp(f_ref) + 1e-2 * 25.0


def test_sparse_matching_of_outliers_equals_exact_backend(vessel_pair, caplog):
    # unbalanced OT at blur 0.5 mm, reach 5 mm on 2,000 vessel points: the rows that carry almost none of their mass
    # (outliers) rest on their few heaviest kept pairs; their barycentres were off by up to 55 mm (25 rows, p99 of
    # |dv| 0.10 mm over all rows) until recomputed over all fixed points
    source, target = vessel_pair
    idx = np.sort(np.argsort(np.linalg.norm(source.points - source.points.mean(0), axis=1))[:2000])
    x, y = torch.tensor(source.points[idx]), torch.tensor(target.points[idx])
    a, b = source.masses()[idx], target.masses()[idx]
    a, b = torch.tensor(a / a.sum()), torch.tensor(b / b.sum())
    ref = RobotMatching(blur=0.5, reach=5.0, backend="online", tol=1e-5, max_iter=5000).match(x, y, alpha=a, beta=b)
    with caplog.at_level(logging.DEBUG, logger="RobotSlicer.Logic.ot.matching"):
        got = RobotMatching(blur=0.5, reach=5.0, backend="sparse", tol=1e-5, max_iter=5000).match(x, y, alpha=a,
                                                                                                   beta=b)
    assert ref.potentials.converged and got.potentials.converged and got.potentials.backend == "sparse+sparse"
    assert "reduced over all 2000 fixed points" in caplog.text
    light = ref.w < 1e-4 * a
    assert light.sum() >= 20  # outliers
    dv = (got.v - ref.v).norm(dim=1).numpy()
    assert np.quantile(dv, 0.99) <= 0.05 and dv[light.numpy()].max() <= 0.05, dv.max()
    assert float((got.w - ref.w).abs().max() / ref.w.max()) <= 1e-3


def test_plan_matching_equals_the_softmax_matching_of_the_kept_pairs(vessel_patch):
    # without gradients the matching comes from the plan stored on the support (two sparse products); it must
    # equal the torch reductions over the same pairs (which autograd needs), and match() must take it -- except on
    # the rows that carry almost none of their mass, which match() reduces over all fixed points
    x, y, a, b = (torch.tensor(v) for v in vessel_patch)
    layer = RobotMatching(blur=1.0, reach=5.0, backend="sparse", tol=1e-4)
    s = layer.shapes(x, y, a, b, None, None)
    pot = layer.potentials(s)
    h = s.beta.log() + pot.g / pot.eps
    lse, y_bar = pot.reductions.row_average(h, pot.eps, s.y)
    w, y_plan = pot.reductions.stored_average(s.y)
    torch.testing.assert_close(w, s.alpha * torch.exp(pot.f / pot.eps + lse), rtol=1e-8, atol=0)
    torch.testing.assert_close(y_plan, y_bar, rtol=0, atol=1e-8)  # mm
    assert 0.2 < float(w.sum() / a.sum()) < 0.8  # unbalanced at reach 5 mm: part of the mass is not matched
    result = layer.match(x, y, alpha=a, beta=b)
    light = w < ot.LIGHT_ROW * s.alpha
    assert 0 < int(light.sum()) < 0.2 * len(x)
    torch.testing.assert_close(result.v[~light], (y_plan - x)[~light], rtol=0, atol=1e-8)
    lse_all, exact = DenseReductions(s.p[light], s.q).row_average(h, pot.eps, s.y)  # over all fixed points
    torch.testing.assert_close(result.v[light], exact - x[light], rtol=0, atol=1e-6)
    torch.testing.assert_close(result.w[light], s.alpha[light] * torch.exp(pot.f[light] / pot.eps + lse_all))


def test_sparse_backend_is_differentiable(vessel_patch):
    x, y, a, b = (torch.tensor(t) for t in vessel_patch)
    xt = x[:300].clone().requires_grad_(True)
    layer = RobotMatching(blur=2.0, reach=None, backend="sparse", normalize=True, tol=1e-5, max_iter=5000)
    result = layer.match(xt, y[:300], alpha=a[:300], beta=b[:300])
    (result.v ** 2).sum().backward()
    assert xt.grad is not None and bool(torch.isfinite(xt.grad).all()) and float(xt.grad.abs().max()) > 0


def test_dense_plan_falls_back_to_exact_backend(vessel_patch, caplog):
    x, y, a, b = vessel_patch
    # blur comparable to the whole patch: every pair carries mass, the sparse backend must not be used
    layer = RobotMatching(blur=200.0, reach=None, backend="sparse", normalize=True, tol=1e-6, max_iter=5000)
    with caplog.at_level("INFO", logger="RobotSlicer.Logic.ot.matching"):
        result = layer.match(x[:200], y[:200], alpha=a[:200], beta=b[:200])
    assert result.potentials.backend != "sparse+sparse"
    assert "sparse backend unavailable" in caplog.text
    ref = RobotMatching(blur=200.0, backend="tensorized", normalize=True, tol=1e-6, max_iter=5000).match(
        x[:200], y[:200], alpha=a[:200], beta=b[:200])
    assert np.abs(result.v.numpy() - ref.v.numpy()).max() < 1e-3


def test_auto_uses_the_sparse_backend_for_large_cpu_problems():
    rng = np.random.default_rng(0)
    layer = RobotMatching(blur=1.0)
    big = layer.shapes(rng.normal(size=(4000, 3)), rng.normal(size=(3000, 3)))
    small = layer.shapes(rng.normal(size=(400, 3)), rng.normal(size=(300, 3)))
    assert layer._backend_for(big) == ("sparse", "sparse")
    assert layer._backend_for(small) == ("torch", "tensorized")


def test_anderson_solves_a_slow_linear_fixed_point():
    # T(x) = A x + b with spectral radius 0.999: plain iteration needs thousands of steps, Anderson with a memory
    # larger than the dimension is GMRES on (I - A) x = b and reaches the solution of np.linalg.solve in ~dim steps
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    a_mat = (basis * np.array([0.999, 0.99, 0.9, 0.5, -0.3, 0.0])) @ basis.T
    b = rng.normal(size=6)
    exact = np.linalg.solve(np.eye(6) - a_mat, b)
    accel = sparse_ot.Anderson(np.ones(6), memory=8)
    x = np.zeros(6)
    for _ in range(12):
        t = a_mat @ x + b
        x = accel.step(x, t, float(np.abs(t - x).sum()))
    assert np.abs(x - exact).max() <= 1e-6 * np.abs(exact).max()


def _centred_subset(vessel_pair, idx):
    """Points ``idx`` of both clouds, centred on the fixed one's mean, and their masses normalised to 1."""
    source, target = vessel_pair
    x, y = source.points[idx], target.points[idx]
    a, b = source.masses()[idx], target.masses()[idx]
    return x - y.mean(0), y - y.mean(0), a / a.sum(), b / b.sum()


def _marginal_errors(sol, x, y, a, b):
    """L1 errors of the row and column marginals of the plan of ``sol`` on its support, by direct sums (eps 1)."""
    rows, cols = sol.support.rows.numpy(), sol.support.cols.numpy()
    plan = a[rows] * b[cols] * np.exp(sol.f[rows] + sol.g[cols] - ((x[rows] - y[cols]) ** 2).sum(1) / 2)
    return np.abs(np.bincount(rows, plan, len(a)) - a).sum(), np.abs(np.bincount(cols, plan, len(b)) - b).sum()


def test_accelerated_balanced_sinkhorn_converges_where_plain_stalls(vessel_pair):
    # balanced OT at blur 1 mm on 1,000 vessel points: plain Sinkhorn stalls near 3e-3 (the exact backends too),
    # the Anderson-accelerated iterations reach tol; the result is a fixed point checked by direct sums on the plan
    idx = np.sort(np.random.default_rng(1).choice(len(vessel_pair[0]), 1000, replace=False))
    x, y, a, b = _centred_subset(vessel_pair, idx)
    kw = dict(blur=1.0, reach=None, tol=1e-4, max_iter=1000)
    plain = sparse_ot.sparse_potentials(x, y, a, b, memory=0, **kw)
    fast = sparse_ot.sparse_potentials(x, y, a, b, **kw)
    assert plain.residual > 1e-3 and fast.residual <= 1e-4 and fast.iterations < 500
    row_error, col_error = _marginal_errors(fast, x, y, a, b)
    assert row_error <= 1e-4 and col_error <= 1e-4


def test_cell_correction_moves_the_mass_between_weakly_coupled_lungs(vessel_pair):
    # balanced OT at blur 1 mm on the first 5,000 points of the shared pair: the moving cloud's left lung holds 9.9e-4
    # more of the mass than the fixed cloud's, and that mass must cross to the other lung over pairs of 74 mm and
    # more (C >= 2,700 eps). The Anderson iterations stalled on that mode at a residual of 1.35e-3 (792 fine
    # iterations to 1e-3, 687 through the float32 matching layer); the cell corrections of the stalled iterations
    # reach tol in ~45, and the plan's net flow between the lungs is then the imbalance (direct sums on the plan)
    x, y, a, b = _centred_subset(vessel_pair, np.arange(5000))
    left_x, left_y = x[:, 0] < 0, y[:, 0] < 0
    imbalance = a[left_x].sum() - b[left_y].sum()
    assert 5e-4 < imbalance < 2e-3
    assert cKDTree(y[~left_y]).query(x[left_x])[0].min() > 70.0  # mm
    sol = sparse_ot.sparse_potentials(x, y, a, b, blur=1.0, reach=None, tol=1e-3, max_iter=1000)
    assert sol.residual <= 1e-3 and sol.iterations < 150 and sol.corrections >= 1
    row_error, col_error = _marginal_errors(sol, x, y, a, b)
    assert row_error <= 1e-3 and col_error <= 1e-5
    rows, cols = sol.support.rows.numpy(), sol.support.cols.numpy()
    plan = a[rows] * b[cols] * np.exp(sol.f[rows] + sol.g[cols] - ((x[rows] - y[cols]) ** 2).sum(1) / 2)  # eps 1
    net = plan[left_x[rows] & ~left_y[cols]].sum() - plan[~left_x[rows] & left_y[cols]].sum()
    assert abs(net - imbalance) <= 5e-4


def test_iterations_stopped_after_a_cell_correction_have_exact_columns(vessel_pair, monkeypatch):
    # the stopping test measures the row marginal only (the g-update of every iteration makes the columns exact): a
    # cell correction shifts both potentials, so it must end with that g-update too. With corrections forced every
    # few iterations (STALL 2) the columns of 2,000 vessel points were off by up to 1.3e-3 (> tol) on return.
    monkeypatch.setattr(sparse_ot, "STALL", 2)
    idx = np.sort(np.random.default_rng(2).choice(len(vessel_pair[0]), 2000, replace=False))
    x, y, a, b = _centred_subset(vessel_pair, idx)
    sol = sparse_ot.sparse_potentials(x, y, a, b, blur=1.0, reach=None, tol=1e-3, max_iter=300)
    assert sol.residual <= 1e-3 and sol.corrections >= 5
    row_error, col_error = _marginal_errors(sol, x, y, a, b)
    assert row_error <= 1e-3 and col_error <= 1e-5


@pytest.mark.parametrize(("index_slack", "scale", "gauge"), [(sparse_ot.INDEX_SLACK, 1.0, -1.0), (8.0, 1.0, -1.0),
                                                          (8.0, 5.0, -1.0), (sparse_ot.INDEX_SLACK, 5.0, 1.0)])
def test_support_update_keeps_every_pair_above_the_truncation(monkeypatch, index_slack, scale, gauge):
    # the support must hold every pair with C - f' - g' <= (truncation + log N) eps whenever valid_for says so:
    # checked by brute force over a sequence of potential moves, each followed by an update when needed; the
    # updates query the stored KD-trees of the support's index at moved potentials (default slack: never rebuilt
    # here), or rebuild it once the potentials moved by more than its slack (8 eps: rebuilt several times); scale 5:
    # clouds over many cubes of the index (each keeps only the fixed points near it); gauge: g drifts down or up
    monkeypatch.setattr(support_index, "BLOCK_MIN_POINTS", 0)  # the re-queries also run per cube
    monkeypatch.setattr(sparse_ot, "INDEX_SLACK", index_slack)
    rng = np.random.default_rng(3)
    p, q = rng.normal(size=(300, 3)) * 10 * scale, rng.normal(size=(280, 3)) * 10 * scale + 2
    a, b = np.full(300, 1 / 300), np.full(280, 1 / 280)
    eps = 4.0 * scale
    level = sparse_ot._Level(p, q, a, b, sparse_ot.TRUNCATION, 10**9, support_index.BLOCK)
    f, g = level.build(np.zeros(300), np.zeros(280), eps)
    cost = ((p[:, None] - q[None]) ** 2).sum(-1) / 2
    updates = added = 0
    for step in range(6):
        f = f + rng.uniform(0, 6 * eps, 300) * (rng.random(300) < 0.2) - gauge * 5 * eps  # rows up, gauge shifted
        g = g + rng.uniform(0, 6 * eps, 280) * (rng.random(280) < 0.2) + gauge * (5 + step) * eps
        if not level.valid_for(f, g, eps):
            f, g = level.update(f, g, eps)
            updates += 1
            # the new pairs are pending: the kernel sums already include them, as direct sums over all pairs do
            stored = set(zip(level.rows.tolist(), level.cols.tolist(), strict=True))
            pending = list(zip(level.pending[1].tolist(), level.pending[2].tolist(), strict=True))
            assert stored.isdisjoint(pending)
            added += len(pending)
            pair_rows = np.concatenate([level.rows, level.pending[1]])
            pair_cols = np.concatenate([level.cols, level.pending[2]])
            kernel = np.exp((level.fb[pair_rows] + level.gb[pair_cols] - cost[pair_rows, pair_cols]) / eps)
            scaled = b * np.exp((g - level.gb) / eps)
            direct = np.bincount(pair_rows, kernel * scaled[pair_cols], minlength=300)
            assert np.allclose(level.row_sums(g), direct, rtol=1e-9, atol=0)
            level.merge()
        assert level.valid_for(f, g, eps)
        gap = cost - (f + eps * level.log_a)[:, None] - (g + eps * level.log_b)[None]
        needed = set(zip(*np.nonzero(gap <= (level.truncation + level.log_size) * eps), strict=True))
        have = set(zip(level.rows.tolist(), level.cols.tolist(), strict=True))
        assert needed <= have and len(have) == level.rows.size
        assert np.bincount(level.rows, minlength=300).min() > 0 and np.bincount(level.cols, minlength=280).min() > 0
        assert np.allclose(level.cost, cost[level.rows, level.cols])
        # the pairs inserted by the updates sit in canonical CSR order, with the kernel of the absorbed potentials
        assert np.array_equal(level.kernel.indices, level.cols) and np.array_equal(level.kernel.indptr, level.indptr)
        assert np.all(np.diff(level.rows.astype(np.int64) * 280 + level.cols) > 0)
        kernel = np.exp((level.fb[level.rows] + level.gb[level.cols] - cost[level.rows, level.cols]) / eps)
        assert np.allclose(level.kernel.data, kernel, rtol=1e-9, atol=0)
    assert updates >= 3 and added > 0
    assert (level.index_builds >= 2) if index_slack < 10 else (level.index_builds == 0)


def test_support_stays_valid_while_balanced_iterations_drift(vessel_pair):
    # the first 3,000 points of the shared pair (also the first points of the 60k bench clouds), balanced, blur
    # 1 mm: the potentials leave the first fine support's validity bound in the first iteration. Checked only when
    # the iterations ended, the truncated problem drifted (f up, g down by thousands of eps over 200 iterations on
    # the first 20,000 points, then a zero column sum and a non-finite residual; here: residual 1.4e-3 after 225
    # iterations on a support that misses pairs). Now: converged, and the final support holds every pair of the plan
    source, target = vessel_pair
    # as the matching layer passes them: float32 points centred on the mean of y (the old failure needs these roundings)
    x, y = (torch.tensor(c.points[:3000], dtype=torch.float32) for c in (source, target))
    x, y = ((t - y.mean(0)).double().numpy() for t in (x, y))
    a, b = source.masses()[:3000], target.masses()[:3000]
    a, b = a / a.sum(), b / b.sum()
    sol = sparse_ot.sparse_potentials(x, y, a, b, blur=1.0, reach=None, tol=1e-3, max_iter=200)
    assert sol.residual <= 1e-3 and np.isfinite(sol.f).all() and np.isfinite(sol.g).all()
    # brute force over all 9M pairs (eps = 1): the kept pairs are exactly those of C - f' - g' <= truncation + log N
    cost = ((x[:, None] - y[None]) ** 2).sum(-1) / 2
    gap = cost - (sol.f + np.log(a))[:, None] - (sol.g + np.log(b))[None]
    needed = gap <= sparse_ot.TRUNCATION + np.log(3000)
    rows, cols = sol.support.rows.numpy(), sol.support.cols.numpy()
    assert needed.sum() == rows.size and needed[rows, cols].all()
    # and the plan on all pairs has the marginals (what is dropped weighs nothing)
    plan = a[:, None] * b[None] * np.exp(sol.f[:, None] + sol.g[None] - cost)
    assert np.abs(plan.sum(1) - a).sum() <= 1e-3 and np.abs(plan.sum(0) - b).sum() <= 2e-3


def test_matching_sequence_of_moving_points_converges_on_the_sparse_backend(vessel_pair):
    # the re-matching rounds of the affine model: the moving points move a little between matchings, each one
    # started from the previous potentials. On the first 3,000 points of the shared pair the old support check
    # (when the iterations end) left matchings 5 and 6 unconverged (residual 2.9e-3, 1.0e-2); on 5,000 points it
    # ended in a zero column sum (log 0) and a fall back to KeOps -- the failure of the reverted CSR splice of the
    # support updates on the demo CT particles, whose inputs make the COO version fail the same way
    source, target = vessel_pair
    x0, y = (torch.tensor(c.points[:3000], dtype=torch.float32) for c in (source, target))
    a, b = (torch.tensor(c.masses()[:3000], dtype=torch.float32) for c in (source, target))
    layer = RobotMatching(blur=1.0, reach=None, backend="sparse", normalize=True, tol=1e-3, max_iter=200)
    centre, previous = x0.mean(0), None
    for k in range(6):  # up to 0.6 degrees of rotation, 1 % of scaling and 0.6 mm of translation
        t = k / 5
        c, s = math.cos(0.01 * t), math.sin(0.01 * t)
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        x = (x0 - centre) @ rot.T * (1 + 0.01 * t) + centre + torch.tensor([0.5, -0.3, 0.2]) * t
        result = layer.match(x, y, alpha=a, beta=b, init=previous)
        previous = result.potentials
        assert previous.backend == "sparse+sparse" and previous.converged, (k, previous.residual)
        assert bool(torch.isfinite(previous.f).all() and torch.isfinite(previous.g).all())
    # the warm starts (moved_start) change the answer only as much as tol allows: the chain's last matching is as
    # close to a tightly converged one as a fresh matching of the same points (both stop at residual 1e-3, where a
    # few light rows of this subset still differ by many mm from the converged plan; on average 0.1-0.2 mm)
    fresh = layer.match(x, y, alpha=a, beta=b)
    tight = RobotMatching(blur=1.0, reach=None, backend="sparse", normalize=True, tol=1e-6, max_iter=5000).match(
        x, y, alpha=a, beta=b)
    off_chain, off_fresh = (float((r.v - tight.v).norm(dim=1).mean()) for r in (result, fresh))
    assert off_chain <= 1.5 * off_fresh, (off_chain, off_fresh)



@pytest.fixture(scope="module")
def real_head(data):
    """The first 3,000 points of the real pair copd1 (PVT1010: exhale = moving, inhale = fixed, mm) and their radius
    masses normalised to 1: real trees, which do not hold the same vessels (the folder stays in the shared data)."""
    from RobotSlicer.Logic import io

    folder = data("copd1_vessels")
    clouds = [io.read_cloud(folder / f"copd1_{phase}_vessels.vtk") for phase in ("exhale", "inhale")]
    (x, a), (y, b) = ((c.points[:3000], c.masses()[:3000]) for c in clouds)
    return x, y, a / a.sum(), b / b.sum()


@pytest.mark.parametrize("reach", [None, 5.0, 10.0])
def test_sparse_potentials_are_a_fixed_point_of_the_exact_sinkhorn_map_on_the_real_pair(real_head, reach):
    # blur 1 mm, tol 1e-3 (the bench's and the registrations' setting), balanced and at the reaches of the unbalanced
    # refinements. A dense solve is no reference here: balanced, plain Sinkhorn stalls above tol; unbalanced, it
    # takes 3-10 minutes on this CPU. So the sparse answer is checked against the exact reductions over all 9M pairs
    # at its own potentials: the exact Sinkhorn updates of its potentials move them by a small fraction of eps, the
    # plan of all pairs meets the optimality conditions to tol, and the matching over all pairs is the sparse one
    # (what the truncation drops weighs nothing)
    x, y, a, b = (torch.tensor(v) for v in real_head)
    layer = RobotMatching(blur=1.0, reach=reach, backend="sparse", tol=1e-3, max_iter=1000)
    got = layer.match(x, y, alpha=a, beta=b)
    pot = got.potentials
    assert pot.converged and pot.backend == "sparse+sparse"
    assert pot.support.rows.numel() < 0.02 * len(x) * len(y)
    s = layer.shapes(x, y, a, b)
    lam = 1.0 if reach is None else 1.0 / (1.0 + 1.0 / reach**2)  # eps = 1 mm^2
    h = s.beta.log() + pot.g
    dense = DenseReductions(s.p, s.q)  # over all pairs
    lse = dense.lse(h, 1.0)
    col_lse = dense.T.lse(s.alpha.log() + pot.f, 1.0)
    assert float((-lam * lse - pot.f).abs().max()) <= 0.05  # mm^2, i.e. 0.05 eps
    assert ot.marginal_residual(s.alpha, pot.f, lse, 1.0, layer.rho) <= 1.5e-3
    # columns: the g-update ends every iteration, so they hold to rounding -- except, unbalanced, on the fixed
    # points that carry almost none of their mass (nothing moving within reach), whose few kept pairs miss part of
    # a sum that weighs nothing in the plan
    assert ot.marginal_residual(s.beta, pot.g, col_lse, 1.0, layer.rho) <= 1e-5
    heavy = s.beta * torch.exp(pot.g + col_lse) >= ot.LIGHT_ROW * s.beta
    assert float((-lam * col_lse - pot.g)[heavy].abs().max()) <= 1e-3
    assert (reach is None) == bool(heavy.all())
    exact = dense.softmax_average(h, 1.0, lse, s.y)
    assert float((got.v - (exact - x)).norm(dim=1).max()) <= 1e-3  # mm
    assert bool(((got.w - s.alpha * torch.exp(pot.f + lse)).abs() <= 1e-5 * s.alpha).all())  # of each row's mass


def test_warm_started_matching_of_moved_points_is_the_cold_one_in_fewer_iterations(real_head):
    # Run.match's re-matchings: the moving points moved a little (here 0.3 mm and 0.2 % of scaling) since the
    # previous matching, whose potentials start the next one (sparse.moved_start: f carried along with the points,
    # no coarse levels). At reach 10 mm (the registrations' refinements) it converges in fewer iterations to
    # potentials that are a fixed point of the exact Sinkhorn map as the cold ones are, with the same matching to
    # within what tol allows
    x, y, a, b = (torch.tensor(v) for v in real_head)
    layer = RobotMatching(blur=1.0, reach=10.0, backend="sparse", tol=1e-3, max_iter=1000)
    first = layer.match(x, y, alpha=a, beta=b)
    centre = x.mean(0)
    moved = (x - centre) * 1.002 + centre + torch.tensor([0.3, -0.2, 0.1], dtype=x.dtype)
    warm = layer.match(moved, y, alpha=a, beta=b, init=first.potentials)
    cold = layer.match(moved, y, alpha=a, beta=b)
    assert warm.potentials.converged and warm.potentials.iterations < cold.potentials.iterations
    s = layer.shapes(moved, y, a, b)
    h = s.beta.log() + warm.potentials.g
    lse, exact = DenseReductions(s.p, s.q).row_average(h, 1.0, s.y)
    assert float((-lse / (1.0 + 1.0 / 100.0) - warm.potentials.f).abs().max()) <= 0.05  # mm^2, i.e. 0.05 eps
    assert float((warm.v - (exact - moved)).norm(dim=1).max()) <= 1e-3  # mm
    gap = (warm.v - cold.v).norm(dim=1)
    assert float(gap.mean()) <= 0.02 and float(gap.max()) <= 1.0  # mm


def test_moved_start_carries_the_potentials_along_with_the_points():
    # f'_i = f_i + <d_i, p0_i - p_bar_i> + |d_i|^2 / 2 is the f-update at the moved points to first order in d: for a
    # plan that sends each point to one fixed point (p_bar_i = q_j), exactly the change of its cost
    rng = np.random.default_rng(0)
    p0, q = rng.normal(size=(50, 3)) * 10, rng.normal(size=(40, 3)) * 10
    f, g = rng.normal(size=50), rng.normal(size=40)
    p_bar = q[rng.integers(0, 40, 50)]
    warm = sparse_ot.WarmStart(f=f, g=g, p=p0, q=q, p_bar=p_bar)
    d = rng.normal(size=(50, 3)) * 0.3
    f2, g2 = sparse_ot.moved_start(warm, p0 + d, q, blur=1.0, rho=None)
    cost_change = 0.5 * ((p0 + d - p_bar) ** 2).sum(1) - 0.5 * ((p0 - p_bar) ** 2).sum(1)
    assert np.allclose(f2 - f, cost_change) and g2 is g
    # no warm start when the fixed features differ or the points moved by more than WARM_MOVE blur
    assert sparse_ot.moved_start(warm, p0 + d, q + 1e-3, blur=1.0, rho=None) is None
    assert sparse_ot.moved_start(warm, p0 + 3 * sparse_ot.WARM_MOVE, q, blur=1.0, rho=None) is None
