"""The RobOT matching layer (paper Sec. 2) against POT, analytic answers and its own contract.

Parameter mapping to POT (written down as the issue asks): the paper's problem uses the cost ``|x - y|^2 / 2``,
entropic blur ``eps = sigma^2`` relative to ``alpha x beta`` and marginal penalties ``rho = tau^2``; POT's
``ot.unbalanced.sinkhorn_unbalanced(a, b, M, reg, reg_m)`` with ``M = ot.dist(x, y) / 2`` (``ot.dist`` is the
squared Euclidean distance), ``reg = eps``, ``reg_m = rho`` and its default ``reg_type="kl"`` (KL to ``a x b``)
solves the same problem. For balanced OT, ``ot.sinkhorn(a, b, M, reg=eps)`` (same optimum: with fixed marginals the
entropy and KL(pi || a x b) differ by a constant). The matching is then ``v = P y / P 1 - x``, ``w = P 1``.
"""

from __future__ import annotations

import functools

import numpy as np
import ot
import pytest
import torch

from RobotSlicer.Logic import RobotMatching, robot_matching
from RobotSlicer.Logic import backends as backends_module
from RobotSlicer.Logic.ot.matching import marginal_residual


def _clouds(n=1000, m=1200, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3)) * np.array([20.0, 15.0, 25.0]) + np.array([100.0, -150.0, 250.0])
    y = rng.normal(size=(m, 3)) * np.array([22.0, 14.0, 24.0]) + np.array([104.0, -148.0, 255.0])
    a = rng.uniform(0.5, 1.5, n)
    b = rng.uniform(0.5, 1.5, m)
    return x, y, a / a.sum(), b / b.sum()


def _matching_from_plan(plan, x, y):
    w = plan.sum(1)
    return plan @ y / w[:, None] - x, w


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@functools.lru_cache(maxsize=2)
def _pot_matching(blur, reach):
    """POT's matching of :func:`_clouds` at ``blur`` and ``reach`` (None: balanced), solved once for both backends."""
    x, y, a, b = _clouds()
    cost = ot.dist(x, y) / 2
    if reach is None:
        plan = ot.sinkhorn(a, b, cost, reg=blur**2, numItermax=100_000, stopThr=1e-13)
    else:
        plan = ot.unbalanced.sinkhorn_unbalanced(a, b, cost, reg=blur**2, reg_m=reach**2, numItermax=100_000,
                                                 stopThr=1e-13)
    return _matching_from_plan(plan, x, y)


@pytest.mark.parametrize("reach", [None, 15.0])
@pytest.mark.parametrize("backend", ["tensorized", "online"])
def test_matching_equals_pot(reach, backend):
    x, y, a, b = _clouds()
    blur = 4.0
    v_ref, w_ref = _pot_matching(blur, reach)
    v, w = robot_matching(x, y, alpha=a, beta=b, blur=blur, reach=reach, backend=backend, tol=1e-9, max_iter=20_000)
    assert isinstance(v, np.ndarray) and v.shape == (1000, 3) and w.shape == (1000,)
    assert _rel(v, v_ref) <= 1e-3
    assert _rel(w, w_ref) <= 1e-3


def test_explicit_plan_and_hard_matching_equal_pot():
    x, y, a, b = _clouds(300, 400, seed=1)
    blur, reach = 5.0, 20.0
    ref = ot.unbalanced.sinkhorn_unbalanced(a, b, ot.dist(x, y) / 2, reg=blur**2, reg_m=reach**2,
                                            numItermax=100_000, stopThr=1e-13)
    layer = RobotMatching(blur=blur, reach=reach, backend="tensorized", tol=1e-10, max_iter=20_000)
    plan = layer.plan(x, y, alpha=a, beta=b).numpy()
    assert _rel(plan, ref) <= 1e-4
    for backend in ("tensorized", "online"):
        layer = RobotMatching(blur=blur, reach=reach, backend=backend, tol=1e-10, max_iter=20_000)
        v_hard, idx = layer.hard_match(x, y, alpha=a, beta=b)
        np.testing.assert_array_equal(idx.numpy(), ref.argmax(1))
        np.testing.assert_allclose(v_hard.numpy(), y[ref.argmax(1)] - x)


def test_features_drive_the_cost_and_positions_the_displacement():
    """With features p, q the plan comes from |p - q|^2 / 2 but v is measured between positions."""
    x, y, a, b = _clouds(200, 200, seed=2)
    rng = np.random.default_rng(3)
    p, q = rng.normal(size=(200, 5)), rng.normal(size=(200, 5))
    blur = 0.7
    plan = ot.sinkhorn(a, b, ot.dist(p, q) / 2, reg=blur**2, numItermax=100_000, stopThr=1e-13)
    v_ref, w_ref = _matching_from_plan(plan, x, y)
    v, w = robot_matching(x, y, alpha=a, beta=b, p=p, q=q, blur=blur, tol=1e-9, max_iter=20_000)
    assert _rel(v, v_ref) <= 1e-3 and _rel(w, w_ref) <= 1e-3


def test_residual_is_reported_and_meets_tolerance():
    x, y, a, b = _clouds(400, 500, seed=4)
    result = RobotMatching(blur=3.0, tol=1e-6, max_iter=10_000).match(x, y, alpha=a, beta=b)
    pot = result.potentials
    assert pot.converged and pot.residual <= 1e-6 and pot.iterations > 0
    # balanced: the plan's row sums are the source masses to the stated tolerance
    assert np.abs(result.w.numpy() - a).sum() <= 2e-6


def test_geomloss_alone_violates_marginals_and_the_refinement_fixes_it():
    """What the final Sinkhorn iterations are for: GeomLoss's fixed schedule stops far from the marginals."""
    x, y, a, b = _clouds(800, 1000, seed=5)
    layer = RobotMatching(blur=5.0, backend="tensorized", max_iter=0, tol=1e-9)
    raw = layer.match(x, y, alpha=a, beta=b).potentials
    assert raw.residual > 1e-2 and not raw.converged
    refined = RobotMatching(blur=5.0, backend="tensorized", tol=1e-6, max_iter=20_000).match(x, y, alpha=a, beta=b)
    assert refined.potentials.residual <= 1e-6


def test_marginal_residual_definition():
    alpha = torch.tensor([0.25, 0.75], dtype=torch.float64)
    f = torch.zeros(2, dtype=torch.float64)
    lse = torch.log(torch.tensor([2.0, 1.0], dtype=torch.float64))  # row sums 0.5 and 0.75
    assert marginal_residual(alpha, f, lse, eps=1.0, rho=None) == pytest.approx(0.25)


def test_brenier_translation_and_dilation_of_a_vessel_cloud(vessel_subset):
    source, _ = vessel_subset
    x = source.points
    t = np.array([12.0, -8.0, 15.0])
    v, _ = robot_matching(x, x + t, blur=0.25, tol=1e-6, max_iter=20_000)
    err = np.linalg.norm(v - t, axis=1) / np.linalg.norm(t)
    assert err.max() <= 0.01 and err.mean() <= 0.001
    c = x.mean(0)
    y = c + 1.15 * (x - c)
    v, _ = robot_matching(x, y, blur=0.25, tol=1e-6, max_iter=20_000)
    true = y - x
    err = np.linalg.norm(v - true, axis=1) / np.linalg.norm(true, axis=1).mean()
    assert err.max() <= 0.01 and err.mean() <= 0.001


def test_partial_overlap_gives_vanishing_confidence(vessel_subset):
    source, _ = vessel_subset
    x = source.points
    cut = np.percentile(x[:, 2], 70)
    y = x[x[:, 2] < cut]
    reach = 5.0
    v, w = robot_matching(x, y, blur=1.0, reach=reach, tol=1e-6, max_iter=20_000)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(y).query(x)
    far = dist > 4 * reach
    assert far.sum() > 50
    assert w[far].max() < 1e-3 * w.max()
    assert np.median(w[dist < 1e-9]) > 0.3 * w.max()


def test_backends_agree_and_output_follows_input_type():
    x, y, a, b = _clouds(500, 600, seed=6)
    xt, yt = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    out = {}
    for backend in ("tensorized", "online"):
        v, w = robot_matching(xt, yt, alpha=torch.tensor(a), beta=torch.tensor(b), blur=3.0, backend=backend,
                              tol=1e-5)
        assert isinstance(v, torch.Tensor) and v.dtype == torch.float32
        out[backend] = v.numpy()
    np.testing.assert_allclose(out["tensorized"], out["online"], atol=2e-3)


def test_matching_is_differentiable_in_positions_and_features():
    x, y, a, b = _clouds(150, 160, seed=7)
    for backend in ("tensorized", "online"):
        xt = torch.tensor(x, requires_grad=True)
        pt = torch.tensor(x / 10, requires_grad=True)
        v, w = robot_matching(xt, torch.tensor(y), alpha=a, beta=b, p=pt, q=torch.tensor(y / 10), blur=0.5,
                              backend=backend, tol=1e-8, max_iter=5000)
        loss = (w[:, None] * v**2).sum()
        gx, gp = torch.autograd.grad(loss, [xt, pt])
        assert torch.isfinite(gx).all() and torch.isfinite(gp).all()
        assert gx.abs().sum() > 0 and gp.abs().sum() > 0


def test_balanced_with_unequal_masses_raises_or_normalizes():
    x, y, a, b = _clouds(100, 120, seed=8)
    with pytest.raises(ValueError, match="alpha, beta: balanced OT"):
        robot_matching(x, y, alpha=a, beta=2 * b, blur=5.0)
    v1, _ = robot_matching(x, y, alpha=a, beta=b, blur=5.0, tol=1e-8)
    v2, _ = robot_matching(x, y, alpha=a, beta=2 * b, blur=5.0, normalize=True, tol=1e-8)
    np.testing.assert_allclose(v1, v2, atol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"x": np.array([[0.0, np.nan, 0.0]])}, "x"),
        ({"y": np.array([[np.inf, 0.0, 0.0]])}, "y"),
        ({"x": np.zeros((0, 3))}, "x"),
        ({"alpha": -np.ones(4)}, "alpha"),
        ({"p": np.zeros((4, 2)), "q": np.zeros((5, 3))}, "p, q"),
        ({"blur": 0.0}, "blur"),
        ({"blur": -1.0}, "blur"),
        ({"reach": 0.0}, "reach"),
        ({"backend": "gpu"}, "backend"),
    ],
)
def test_bad_input_names_the_argument(kwargs, argument):
    base = {"x": np.zeros((4, 3)), "y": np.ones((5, 3)), "blur": 1.0}
    base.update(kwargs)
    x, y = base.pop("x"), base.pop("y")
    with pytest.raises(ValueError, match=f"^{argument}"):
        robot_matching(x, y, **base)


def test_keops_availability_is_checked_once_and_auto_falls_back(monkeypatch):
    assert backends_module.keops_available() is backends_module.keops_available()
    assert backends_module.keops_available.cache_info().currsize == 1
    monkeypatch.setattr(backends_module, "keops_available", lambda: False)
    assert backends_module.resolve("auto") == "torch"
    with pytest.raises(ValueError, match="backend: 'keops'"):
        backends_module.resolve("keops")
    x, y, a, b = _clouds(100, 100, seed=9)
    v, _ = robot_matching(x, y, alpha=a, beta=b, blur=5.0)  # small problem: tensorized, no KeOps needed
    assert np.isfinite(v).all()
    layer = RobotMatching(blur=5.0)
    s = layer.shapes(np.zeros((4000, 3)) + np.arange(4000)[:, None], np.zeros((4000, 3)))
    assert layer._backend_for(s)[0] == "sparse"  # large CPU problems need no KeOps
    assert layer._exact_backend(s) == ("torch", "annealing")  # ... nor does their dense fallback
