"""Closed-form S-RobOT models (paper Eqs. rigid, affine, spline) and the nearest-neighbour transform."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from RobotSlicer.Logic import (
    AffineTransform,
    GaussianKernel,
    MultiGaussianKernel,
    NearestNeighbourTransform,
    backends,
    fit_affine,
    fit_rigid,
    fit_spline,
)
from RobotSlicer.Logic.kernels import LUNG_KERNEL


@pytest.fixture
def cloud():
    return np.random.default_rng(0).normal(size=(500, 3)) * np.array([60.0, 40.0, 80.0]) + np.array([10, -200, 300])


def test_rigid_recovers_rotation_translation_with_weights(cloud):
    rot = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    t = np.array([12.0, -7.0, 30.0])
    target = cloud @ rot.T + t
    w = np.random.default_rng(1).uniform(0.1, 1.0, len(cloud))
    phi = fit_rigid(cloud, target - cloud, w)
    np.testing.assert_allclose(phi.rotation.numpy(), rot, atol=1e-10)
    np.testing.assert_allclose(phi(cloud), target, atol=1e-8)
    assert phi.scale == 1.0
    assert abs(phi.angle_deg - np.degrees(Rotation.from_matrix(rot).magnitude())) < 1e-8


def test_rigid_weights_ignore_zero_weight_outliers(cloud):
    rot = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    target = cloud @ rot.T
    target[:100] += 500.0  # corrupt 100 points, give them zero weight
    w = np.ones(len(cloud))
    w[:100] = 0
    np.testing.assert_allclose(fit_rigid(cloud, target - cloud, w).rotation.numpy(), rot, atol=1e-10)


def test_rigid_never_returns_a_reflection(cloud):
    mirrored = cloud * np.array([-1.0, 1.0, 1.0])
    phi = fit_rigid(cloud, mirrored - cloud)
    assert np.linalg.det(phi.rotation.numpy()) == pytest.approx(1.0)


def test_rigid_with_scale_recovers_isotropic_scale(cloud):
    rot = Rotation.from_euler("y", 15, degrees=True).as_matrix()
    target = 0.85 * cloud @ rot.T + 3.0
    phi = fit_rigid(cloud, target - cloud, scale=True)
    assert phi.scale == pytest.approx(0.85, rel=1e-10)
    np.testing.assert_allclose(phi(cloud), target, atol=1e-8)


def test_affine_recovers_general_affine_and_rejects_planar_points(cloud):
    a = np.array([[1.1, 0.2, -0.1], [0.05, 0.9, 0.3], [-0.2, 0.1, 1.2]])
    t = np.array([-4.0, 5.0, 6.0])
    target = cloud @ a.T + t
    phi = fit_affine(cloud, target - cloud, np.random.default_rng(2).uniform(0.5, 1, len(cloud)))
    np.testing.assert_allclose(phi.matrix.numpy(), a, atol=1e-10)
    np.testing.assert_allclose(phi.translation.numpy(), t, atol=1e-8)
    flat = cloud.copy()
    flat[:, 2] = 1.0
    with pytest.raises(ValueError, match="coplanar"):
        fit_affine(flat, np.zeros_like(flat))


def test_spline_equals_nadaraya_watson_formula_on_new_points(cloud):
    rng = np.random.default_rng(3)
    v = rng.normal(size=cloud.shape) * 5
    w = rng.uniform(0.1, 1.0, len(cloud))
    query = cloud[:50] + rng.normal(size=(50, 3)) * 10
    kernel = MultiGaussianKernel((3.0, 6.0, 9.0), (0.2, 0.3, 0.5))
    d2 = ((query[:, None, :] - cloud[None, :, :]) ** 2).sum(-1)
    k = sum(a * np.exp(-d2 / (2 * s**2)) for s, a in [(3, 0.2), (6, 0.3), (9, 0.5)])
    expected = query + (k * w) @ v / (k * w).sum(1, keepdims=True)
    for backend in ("torch", "keops"):
        phi = fit_spline(cloud, v, w, kernel=kernel, backend=backend)
        np.testing.assert_allclose(phi(query), expected, rtol=1e-9, atol=1e-9)


def test_truncated_gaussian_sum_equals_the_dense_one_and_auto_uses_it_on_cpu(vessel_subset):
    """The CPU truncated kernel sum (pairs within 6 deviations, by spatial blocks) against dense torch on vessel
    points in mm; "auto" picks it on CPU for large sums, with or without gradients."""
    x = torch.as_tensor(vessel_subset[0].points, dtype=torch.float64)
    c = torch.as_tensor(vessel_subset[1].points, dtype=torch.float64)
    values = torch.cat([torch.sin(c / 17.0) * 10.0, torch.rand(len(c), 1, dtype=torch.float64)], dim=1)
    args = (LUNG_KERNEL.sigmas, LUNG_KERNEL.weights)
    dense = backends.gaussian_sum(x, c, values, *args, "torch")
    truncated = backends.gaussian_sum(x, c, values, *args, "truncated")
    np.testing.assert_allclose(truncated.numpy(), dense.numpy(), rtol=1e-6, atol=1e-8 * float(dense.abs().max()))
    cpu = torch.device("cpu")
    assert backends.choose(10**8, device=cpu) == "truncated"
    assert backends.choose(10**8, device=cpu, grad=True) == "truncated"
    assert backends.choose(10**8, "torch", device=cpu, grad=True) == "torch"  # the exact dense path, on request
    assert backends.choose(10**4, device=cpu) == "torch"
    phi = fit_spline(x, values[:, :3], values[:, 3], kernel=LUNG_KERNEL, backend="truncated")
    np.testing.assert_allclose(phi(x[:200]), fit_spline(x, values[:, :3], values[:, 3], kernel=LUNG_KERNEL,
                                                        backend="torch")(x[:200]), atol=1e-6)


def clusters(rng: np.random.Generator, n: int, centres: list[list[float]]) -> torch.Tensor:
    """``n`` float64 points around each of ``centres`` (mm), 4 mm deviation."""
    return torch.as_tensor(np.concatenate([rng.normal(size=(n, 3)) * 4.0 + np.asarray(o) for o in centres]))


def test_truncated_gaussian_sum_gradients_equal_the_dense_ones_on_far_apart_clusters():
    """With gradients, the truncated sum (a dense :class:`_BlockGaussianSum` per spatial block over the centres
    within 6 max(sigma) of it) gives the dense sum and its gradients in the points, the centres and the values:
    clusters 30, 60, 90 and 200 mm apart, so that whole cluster pairs are dropped (beyond 54 mm), kept (30 mm)
    or straddle the cutoff; a dropped term weighs at most exp(-18) = 1.5e-8 of the kernel peak."""
    rng = np.random.default_rng(3)
    centres = [[0, 0, 0], [30, 0, 0], [0, 60, 0], [0, 0, 90], [200, 0, 0]]
    x, c = clusters(rng, 300, centres), clusters(rng, 120, centres)
    values = torch.as_tensor(rng.normal(size=(len(c), 4)))
    weights = torch.as_tensor(rng.normal(size=(len(x), 4)))
    results = []
    for backend in ("torch", "truncated"):
        inputs = [t.clone().requires_grad_(True) for t in (x, c, values)]
        out = backends.gaussian_sum(*inputs, LUNG_KERNEL.sigmas, LUNG_KERNEL.weights, backend)
        (out * weights).sum().backward()
        results.append([out.detach(), *(t.grad for t in inputs)])
    for dense, truncated in zip(*results, strict=True):
        np.testing.assert_allclose(truncated.numpy(), dense.numpy(), rtol=0,
                                   atol=2e-8 * float(dense.abs().max()))
    small = [t.clone().requires_grad_(True) for t in (clusters(rng, 6, [[0, 0, 0], [25, 0, 0], [80, 0, 0]]),
                                                      clusters(rng, 4, [[0, 0, 0], [25, 0, 0], [80, 0, 0]]),
                                                      torch.as_tensor(rng.normal(size=(12, 2))))]
    assert torch.autograd.gradcheck(
        lambda a, b, v: backends.gaussian_sum(a, b, v, (3.0, 6.0), (0.4, 0.6), "truncated"), small)


def test_block_gaussian_sum_gradients_match_autograd_and_finite_differences(vessel_subset):
    """The torch-block kernel sum recomputes its blocks in a hand-written backward: its gradients in the points, the
    centres and the values equal autograd through the dense kernel matrix (vessel points in mm, far pairs included),
    and torch's finite-difference gradcheck on a small problem."""
    rng = np.random.default_rng(5)
    x = torch.as_tensor(vessel_subset[0].points[:300], dtype=torch.float64)
    c = torch.as_tensor(vessel_subset[1].points[:200], dtype=torch.float64)
    values = torch.as_tensor(rng.normal(size=(200, 4)))
    weights = torch.as_tensor(rng.normal(size=(300, 4)))
    grads = []
    for reduce in (lambda a, b, v: backends.gaussian_sum(a, b, v, LUNG_KERNEL.sigmas, LUNG_KERNEL.weights, "torch"),
                   lambda a, b, v: LUNG_KERNEL(a, b) @ v):
        inputs = [t.clone().requires_grad_(True) for t in (x, c, values)]
        (reduce(*inputs) * weights).sum().backward()
        grads.append([t.grad for t in inputs])
    for block, dense in zip(*grads, strict=True):
        np.testing.assert_allclose(block.numpy(), dense.numpy(), rtol=1e-9, atol=1e-12)
    small = [t.clone().requires_grad_(True) for t in (x[:12] / 3.0, c[:9] / 3.0, values[:9])]
    assert torch.autograd.gradcheck(lambda a, b, v: backends.gaussian_sum(a, b, v, (3.0, 6.0), (0.4, 0.6), "torch"),
                                    small)


def test_sampled_spline_is_close_to_the_exact_one_near_the_controls(cloud):
    """The grid-convolution version of Eq. spline used for dense fields: within 2 % of the displacement's spread at
    points near the control points, and a constant field is reproduced."""
    rng = np.random.default_rng(4)
    v = 8.0 * np.sin(cloud / 20.0)
    w = rng.uniform(0.2, 1.0, len(cloud))
    phi = fit_spline(cloud, v, w, kernel=LUNG_KERNEL)
    query = cloud[::7] + rng.normal(size=(len(cloud[::7]), 3))
    exact, sampled = phi(query), phi.sampled()(query)
    error = np.linalg.norm(sampled - exact, axis=1)
    spread = np.linalg.norm(exact - query - (exact - query).mean(0), axis=1).mean()
    assert np.median(error) < 0.02 * spread and np.percentile(error, 95) < 0.05 * spread, (error, spread)
    constant = fit_spline(cloud, np.tile([[2.0, -1.0, 0.5]], (len(cloud), 1)), w, kernel=LUNG_KERNEL).sampled()
    np.testing.assert_allclose(constant(query) - query, np.tile([[2.0, -1.0, 0.5]], (len(query), 1)), atol=1e-6)


def test_spline_reproduces_constant_field_and_leaves_far_points_in_place(cloud):
    v = np.tile([[2.0, -1.0, 0.5]], (len(cloud), 1))
    phi = fit_spline(torch.tensor(cloud, dtype=torch.float32), torch.tensor(v, dtype=torch.float32),
                     kernel=LUNG_KERNEL)
    out = phi(torch.tensor(cloud[:10], dtype=torch.float32))
    np.testing.assert_allclose(out.numpy(), cloud[:10] + v[:10], atol=1e-3)
    far = np.array([[1e5, 1e5, 1e5]])
    np.testing.assert_allclose(phi(far), far)


def test_composition_applies_in_order(cloud):
    a = AffineTransform(np.diag([2.0, 1.0, 1.0]), np.zeros(3))
    b = AffineTransform(np.eye(3), np.array([1.0, 0.0, 0.0]))
    p = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(a.then(b)(p), [[3.0, 0.0, 0.0]])  # b(a(p))
    np.testing.assert_allclose(b.then(a)(p), [[4.0, 0.0, 0.0]])  # a(b(p))
    params = a.then(b).then(fit_spline(cloud, np.zeros_like(cloud), kernel=GaussianKernel(5.0))).parameters()
    assert [t["type"] for t in params["transforms"]] == ["affine", "affine", "spline"]


def test_nearest_neighbour_transform_is_exact_at_points_and_nearest_elsewhere(cloud):
    v = np.random.default_rng(4).normal(size=cloud.shape)
    phi = NearestNeighbourTransform(cloud, v)
    np.testing.assert_allclose(phi(cloud), cloud + v)
    q = cloud[7:8] + 1e-3
    np.testing.assert_allclose(phi(q), q + v[7:8])


def test_bad_model_input_names_the_argument(cloud):
    with pytest.raises(ValueError, match="^v:"):
        fit_rigid(cloud, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="^w:"):
        fit_affine(cloud, np.zeros_like(cloud), -np.ones(len(cloud)))
    with pytest.raises(ValueError, match="^sigmas:"):
        MultiGaussianKernel((0.0,))
    with pytest.raises(ValueError, match="^points:"):
        fit_spline(cloud, np.zeros_like(cloud))(np.full((2, 3), np.nan))
