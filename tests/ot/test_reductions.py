"""The reductions interface (ot/reductions.py): each implementation against the dense reference of its formulas."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
import torch

from RobotSlicer.Logic import backends
from RobotSlicer.Logic.ot.reductions import (
    DenseReductions,
    KeOpsReductions,
    Reductions,
    SupportReductions,
    reductions_for,
)
from RobotSlicer.Logic.ot.sparse import Support

needs_keops = pytest.mark.skipif(not backends.keops_available(), reason="KeOps cannot compile here")


def _problem(dtype, n=70, m=50, seed=0):
    """Features in mm (centred), a column vector h (log-masses plus potentials / eps) and values (M, 3)."""
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 4.0
    q = torch.randn(m, 3, generator=gen, dtype=torch.float64) * 4.0 + 0.5
    h = torch.randn(m, generator=gen, dtype=torch.float64) - np.log(m)
    values = torch.randn(m, 3, generator=gen, dtype=torch.float64) * 10.0
    return (t.to(dtype) for t in (p, q, h, values))


def _logits(p, q, h, eps):
    return h[None, :] - ((p[:, None, :] - q[None, :, :]) ** 2).sum(-1) / (2 * eps)


def _full_support(n, m):
    rows, cols = torch.meshgrid(torch.arange(n), torch.arange(m), indexing="ij")
    return Support(rows=rows.reshape(-1), cols=cols.reshape(-1), n=n, m=m)


def _implementations(p, q):
    out = [DenseReductions(p, q), SupportReductions(_full_support(len(p), len(q)), p, q)]
    if backends.keops_available():
        out.append(KeOpsReductions(p, q))
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_implementation_equals_the_dense_formulas(dtype):
    p, q, h, values = _problem(dtype)
    eps = 3.0  # mm^2
    t = _logits(p.double(), q.double(), h.double(), eps)
    lse_ref = torch.logsumexp(t, 1)
    avg_ref = torch.softmax(t, 1) @ values.double()
    col_h = torch.randn(len(p), dtype=torch.float64).to(dtype)
    col_ref = torch.logsumexp(_logits(q.double(), p.double(), col_h.double(), eps), 1)
    tol = dict(rtol=1e-5, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-10)
    for red in _implementations(p, q):
        lse = red.lse(h, eps)
        assert lse.dtype == dtype and lse.shape == (len(p),)
        torch.testing.assert_close(lse.double(), lse_ref, **tol)
        torch.testing.assert_close(red.softmax_average(h, eps, lse, values).double(), avg_ref, **tol)
        lse2, avg2 = red.row_average(h, eps, values)
        torch.testing.assert_close(lse2, lse)
        torch.testing.assert_close(avg2.double(), avg_ref, **tol)
        torch.testing.assert_close(red.T.lse(col_h, eps).double(), col_ref, **tol)
        np.testing.assert_array_equal(red.argmax(h, eps).numpy(), t.argmax(1).numpy())
        assert red.stored_average(values) is None


def test_support_reductions_sum_over_the_kept_pairs_only():
    p, q, h, values = _problem(torch.float64)
    eps = 2.0
    t = _logits(p, q, h, eps)
    keep = t >= t.max(1, keepdim=True).values - 3.0  # the heaviest pairs of each row
    keep[5] = False  # a row without pairs
    rows, cols = torch.nonzero(keep, as_tuple=True)
    red = SupportReductions(Support(rows=rows, cols=cols, n=len(p), m=len(q)), p, q)
    masked = t.masked_fill(~keep, -torch.inf)
    lse = red.lse(h, eps)
    assert lse[5] == -torch.inf
    torch.testing.assert_close(lse[keep.any(1)], torch.logsumexp(masked, 1)[keep.any(1)])
    avg = red.softmax_average(h, eps, lse, values)
    torch.testing.assert_close(avg[keep.any(1)], (torch.softmax(masked, 1) @ values)[keep.any(1)])
    assert float(avg[5].abs().max()) == 0.0
    best = red.argmax(h, eps)
    np.testing.assert_array_equal(best[keep.any(1)].numpy(), t.argmax(1)[keep.any(1)].numpy())
    col = torch.randn(len(p), dtype=torch.float64)
    col_masked = _logits(q, p, col, eps).masked_fill(~keep.T, -torch.inf)
    heavy = keep.any(0)
    torch.testing.assert_close(red.T.lse(col, eps)[heavy], torch.logsumexp(col_masked, 1)[heavy])


def test_the_stored_plan_gives_the_row_masses_and_averages():
    p, q, h, values = _problem(torch.float64)
    plan = torch.softmax(_logits(p, q, h, 2.0), 1) * torch.linspace(0.5, 1.5, len(p))[:, None]
    mass = plan.sum(1).numpy()
    weights = scipy.sparse.csr_matrix((plan / plan.sum(1, keepdim=True)).numpy())
    support = _full_support(len(p), len(q))
    support.mass, support.weights = mass, weights
    w, avg = SupportReductions(support, p, q).stored_average(values.float())
    assert w.dtype == avg.dtype == torch.float32
    torch.testing.assert_close(w.double(), plan.sum(1), rtol=1e-6, atol=0)
    torch.testing.assert_close(avg.double(), plan @ values / plan.sum(1, keepdim=True), rtol=1e-5, atol=1e-5)


def test_gradients_of_the_support_and_keops_reductions_equal_the_dense_ones():
    # the last extrapolation of RobotMatching.potentials differentiates these reductions in p, q and h
    p0, q0, h0, values = _problem(torch.float64, 40, 30)
    eps = 2.5
    grads = []
    for make in (DenseReductions, lambda p, q: SupportReductions(_full_support(40, 30), p, q), KeOpsReductions):
        if make is KeOpsReductions and not backends.keops_available():
            continue
        p, q, h = (t.clone().requires_grad_(True) for t in (p0, q0, h0))
        red = make(p, q)
        lse, avg = red.row_average(h, eps, values)
        (lse.sum() + (avg**2).sum() + red.T.lse(lse.detach(), eps).sum()).backward()
        grads.append(torch.cat([p.grad.view(-1), q.grad.view(-1), h.grad]))
    for g in grads[1:]:
        torch.testing.assert_close(g, grads[0], rtol=1e-9, atol=1e-9)


def test_dense_reductions_keep_their_distances_only_without_gradients_and_in_one_block(monkeypatch):
    # the Sinkhorn loop reduces the same pairs at every iteration: a one-block problem keeps its squared distances;
    # blocked problems and differentiable features recompute them, with the same results
    p, q, h, values = _problem(torch.float64)
    eps = 3.0
    t = _logits(p, q, h, eps)
    kept = DenseReductions(p, q)
    for _ in range(2):  # the second reduction reads the kept distances
        torch.testing.assert_close(kept.lse(h, eps), torch.logsumexp(t, 1), rtol=1e-12, atol=1e-12)
    assert kept._distances is not None and kept._distances.shape == (len(p), len(q))
    col_h = torch.linspace(-1.0, 1.0, len(p), dtype=p.dtype)  # the transpose keeps its own, (M, N)
    torch.testing.assert_close(kept.T.lse(col_h, eps), torch.logsumexp(_logits(q, p, col_h, eps), 1), rtol=1e-12,
                               atol=1e-12)
    monkeypatch.setattr(backends, "BLOCK_ELEMENTS", 3 * len(q) * 8)  # blocks of 8 rows
    blocked = DenseReductions(p, q)
    assert len(blocked._blocks()) > 1
    torch.testing.assert_close(blocked.softmax_average(h, eps, blocked.lse(h, eps), values),
                               torch.softmax(t, 1) @ values, rtol=1e-12, atol=1e-12)
    assert blocked._distances is None
    monkeypatch.undo()
    pg = p.clone().requires_grad_(True)
    graded = DenseReductions(pg, q)
    graded.lse(h, eps).sum().backward()
    assert graded._distances is None and pg.grad is not None and bool(pg.grad.abs().sum() > 0)


def test_reductions_for_names_the_exact_backends(monkeypatch):
    p, q, _, _ = _problem(torch.float64)
    assert isinstance(reductions_for(p, q, "torch"), DenseReductions)
    assert isinstance(reductions_for(p, q, "auto"), Reductions)
    with pytest.raises(ValueError, match="backend"):
        reductions_for(p, q, "sparse")
    monkeypatch.setattr(backends, "keops_available", lambda: False)
    assert isinstance(reductions_for(p, q, "auto"), DenseReductions)
    with pytest.raises(ValueError, match="KeOps"):
        reductions_for(p, q, "keops")


@needs_keops
def test_keops_reductions_are_the_dense_ones():
    p, q, h, values = _problem(torch.float32, 300, 200, seed=3)
    dense, keops = DenseReductions(p, q), KeOpsReductions(p, q)
    torch.testing.assert_close(keops.lse(h, 1.5), dense.lse(h, 1.5), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(keops.argmax(h, 1.5).numpy(), dense.argmax(h, 1.5).numpy())
