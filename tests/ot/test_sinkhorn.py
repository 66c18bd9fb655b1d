"""The one Sinkhorn loop (ot/sinkhorn.py) against POT, with every operator: the exact reductions, a sparse support
and a sparse solver level.

POT's problem is ours with ``M = ot.dist(x, y) / 2`` (squared distances / 2), ``reg = eps`` and ``reg_m = rho``
(see tests/ot/test_ot.py); the plan is ``pi_ij = alpha_i beta_j exp((f_i + g_j - C_ij) / eps)``.
"""

from __future__ import annotations

import math

import numpy as np
import ot
import pytest
import torch

from RobotSlicer.Logic import backends
from RobotSlicer.Logic.ot import sparse
from RobotSlicer.Logic.ot.reductions import DenseReductions, KeOpsReductions, SupportReductions
from RobotSlicer.Logic.ot.sinkhorn import (
    ReductionsOperator,
    Restart,
    damping,
    epsilon_schedule,
    marginal_residual,
    sinkhorn_loop,
)


def _clouds(n=60, m=45, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3)) * 5.0
    y = rng.normal(size=(m, 3)) * 5.0 + np.array([1.0, 0.0, -0.5])
    a, b = rng.uniform(0.5, 1.5, n), rng.uniform(0.5, 1.5, m)
    return x, y, a / a.sum(), b / b.sum()


def _plan(x, y, a, b, f, g, eps):
    cost = ot.dist(x, y) / 2
    return a[:, None] * b[None, :] * np.exp((f[:, None] + g[None, :] - cost) / eps)


def _pot_plan(x, y, a, b, eps, rho):
    cost = ot.dist(x, y) / 2
    if rho is None:
        return ot.sinkhorn(a, b, cost, reg=eps, numItermax=100_000, stopThr=1e-14)
    return ot.unbalanced.sinkhorn_unbalanced(a, b, cost, reg=eps, reg_m=rho, numItermax=100_000, stopThr=1e-14)


def _operators(p, q):
    support = sparse.Support(*(t.reshape(-1) for t in torch.meshgrid(torch.arange(len(p)), torch.arange(len(q)),
                                                                     indexing="ij")), n=len(p), m=len(q))
    ops = [DenseReductions(p, q), SupportReductions(support, p, q)]
    if backends.keops_available():
        ops.append(KeOpsReductions(p, q))
    return ops


def test_damping_and_schedule():
    assert damping(4.0, None) == 1.0 and damping(4.0, 12.0) == 0.75
    eps = epsilon_schedule(37.0, 0.5, 0.5)
    sigmas = [math.sqrt(e) for e in eps]
    assert sigmas == [0.5 * 2.0**k for k in range(7, -1, -1)]  # blur 2^l exactly, the first >= the diameter
    assert sigmas[0] >= 37.0 > sigmas[1]
    assert epsilon_schedule(0.3, 0.5, 0.5) == [0.25]  # a diameter below the blur: the target alone
    assert epsilon_schedule(10.0, 1.0, 0.3)[-2:] == [(1.0 / 0.3) ** 2, 1.0]


def test_marginal_residual_is_the_same_on_numpy_and_torch():
    rng = np.random.default_rng(0)
    a, f, lse = rng.uniform(0.1, 1, 20), rng.normal(size=20), rng.normal(size=20)
    for rho in (None, 3.0):
        ref = marginal_residual(a, f, lse, 2.0, rho)
        got = marginal_residual(*(torch.tensor(v, dtype=torch.float32) for v in (a, f, lse)), 2.0, rho)
        assert math.isclose(ref, got, rel_tol=1e-6)
        row, target = a * np.exp(f / 2.0 + lse), a if rho is None else a * np.exp(-f / rho)
        assert math.isclose(ref, np.abs(row - target).sum() / a.sum(), rel_tol=1e-12)


@pytest.mark.parametrize("rho", [None, 20.0])
def test_loop_converges_to_pot_with_every_reduction(rho):
    x, y, a, b = _clouds()
    eps = 4.0  # mm^2, blur 2 mm
    ref = _pot_plan(x, y, a, b, eps, rho)
    p, q, at, bt = (torch.tensor(v) for v in (x, y, a, b))
    for red in _operators(p, q):
        op = ReductionsOperator(red, at.log(), bt.log())
        run = sinkhorn_loop(op, at, torch.zeros_like(at), torch.zeros_like(bt), [eps], rho, tol=1e-12,
                            max_iter=20_000)
        assert run.residual <= 1e-12 and 0 < run.iterations < 20_000
        plan = _plan(x, y, a, b, run.f.numpy(), run.g.numpy(), eps)
        assert np.abs(plan - ref).max() <= 1e-8 * ref.max(), type(red).__name__
        # the last g-update makes the columns exact: the fixed point of both updates
        lam = damping(eps, rho)
        f_next = -lam * eps * op.row_lse(run.f, run.g, eps)
        assert float((f_next - run.f).abs().max()) <= 1e-9 * eps


def test_annealing_reaches_the_same_fixed_point():
    # epsilon-scaling from 0 (the "annealing" warm start): one update per coarser eps, then the same stopping test
    x, y, a, b = _clouds(seed=1)
    p, q, at, bt = (torch.tensor(v) for v in (x, y, a, b))
    op = ReductionsOperator(DenseReductions(p, q), at.log(), bt.log())
    zeros = (torch.zeros_like(at), torch.zeros_like(bt))
    eps, rho = 1.0, 30.0
    cold = sinkhorn_loop(op, at, *zeros, [eps], rho, tol=1e-10, max_iter=50_000)
    warm = sinkhorn_loop(op, at, *zeros, epsilon_schedule(30.0, 1.0, 0.5), rho, tol=1e-10, max_iter=50_000)
    torch.testing.assert_close(warm.f, cold.f, rtol=0, atol=1e-6)
    ref = _pot_plan(x, y, a, b, eps, rho)
    assert np.abs(_plan(x, y, a, b, warm.f.numpy(), warm.g.numpy(), eps) - ref).max() <= 1e-6 * ref.max()


class _Counting:
    """Hooks that restart once (with a g-update) from shifted potentials and count the accelerated steps."""

    def __init__(self):
        self.checks = self.steps = 0
        self.restarted = False

    def check(self, f, g, residual, done):
        self.checks += 1
        if not self.restarted and self.checks == 3:
            self.restarted = True
            return Restart(f + 1.0, g - 1.0, update_g=True)
        return None

    def accelerate(self, f, f_next, residual):
        self.steps += 1
        return f_next


def test_hooks_restart_without_counting_and_see_every_step():
    x, y, a, b = _clouds(seed=2)
    p, q, at, bt = (torch.tensor(v) for v in (x, y, a, b))
    op = ReductionsOperator(DenseReductions(p, q), at.log(), bt.log())
    zeros = (torch.zeros_like(at), torch.zeros_like(bt))
    plain = sinkhorn_loop(op, at, *zeros, [4.0], None, tol=1e-10, max_iter=10_000)
    hooks = _Counting()
    hooked = sinkhorn_loop(op, at, *zeros, [4.0], None, tol=1e-10, max_iter=10_000, hooks=hooks)
    assert hooks.restarted and hooks.steps == hooked.iterations and hooks.checks == hooked.iterations + 2
    ref = _plan(x, y, a, b, plain.f.numpy(), plain.g.numpy(), 4.0)
    assert np.abs(_plan(x, y, a, b, hooked.f.numpy(), hooked.g.numpy(), 4.0) - ref).max() <= 1e-7 * ref.max()


def test_a_sparse_level_is_the_same_operator_as_the_exact_reductions():
    # a level whose support holds every pair (huge truncation): its stabilised log-sum-exps equal the dense ones,
    # and the sparse solver's hooked loop reaches POT's plan
    x, y, a, b = _clouds(40, 30, seed=3)
    eps, rho = 4.0, 25.0
    level = sparse._Level(x, y, a, b, 1e6, 40 * 30, 1e6)
    rng = np.random.default_rng(4)
    f, g = level.build(rng.normal(size=40), rng.normal(size=30), eps)
    assert level.rows.size == 40 * 30
    p, q, at, bt = (torch.tensor(v) for v in (x, y, a, b))
    dense = ReductionsOperator(DenseReductions(p, q), at.log(), bt.log())
    f2, g2 = f + 3.0, g - 2.0  # away from the absorbed potentials: the scalings are not 1
    np.testing.assert_allclose(level.row_lse(f2, g2, eps), dense.row_lse(torch.tensor(f2), torch.tensor(g2), eps),
                               rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(level.col_lse(f2, g2, eps), dense.col_lse(torch.tensor(f2), torch.tensor(g2), eps),
                               rtol=1e-12, atol=1e-10)
    f3, g3, residual, _ = sparse._Sinkhorn(level, rho).solve(f, g, eps, 1e-12, 5000, sparse.MEMORY)
    assert residual <= 1e-12
    ref = _pot_plan(x, y, a, b, eps, rho)
    assert np.abs(_plan(x, y, a, b, f3, g3, eps) - ref).max() <= 1e-8 * ref.max()
