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
    assert backends.choose(10**8, device=cpu) == "truncated"  # with or without gradients
    assert backends.choose(10**8, "torch", device=cpu) == "torch"  # the exact dense path, on request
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


def _vessel_cloud(n: int = 1200, seed: int = 0) -> np.ndarray:
    """``n`` points along 6 random straight vessels in a 60 mm cube (0.5 mm jitter), mm."""
    rng = np.random.default_rng(seed)
    ends = rng.uniform(0.0, 60.0, (6, 2, 3))
    t = rng.uniform(0.0, 1.0, (n, 1))
    k = rng.integers(0, 6, n)
    return ends[k, 0] + t * (ends[k, 1] - ends[k, 0]) + rng.normal(scale=0.5, size=(n, 3))


def test_spline_displacement_on_grid_nodes_is_the_kernel_ratio():
    """The sampled spline read off a grid's own nodes (what the density corrections exponentiate) against the exact
    kernel sums with the same prior definition (a fraction of the median exact ``den`` at the control points):
    near the vessels within 0.002 mm (median) and 0.01 mm (max) of a 3 mm smooth field, closer than
    :meth:`sampled` interpolated at those nodes; a constant field is reproduced without a prior."""
    from RobotSlicer.Logic.transforms.grids import Grid

    x = _vessel_cloud()
    v = 3.0 * np.sin(x[:, [1, 2, 0]] / 12.0)
    w = np.random.default_rng(1).uniform(0.2, 1.0, len(x))
    phi = fit_spline(x, v, w, kernel=LUNG_KERNEL)
    grid = Grid(x.min(0) - 10.0, x.max(0) + 10.0, 3.0)
    nodes = grid.nodes(torch.float64, torch.device("cpu")).reshape(-1, 3)
    c = phi.control_points
    values = torch.cat([phi.weights[:, None] * phi.displacements, phi.weights[:, None]], dim=1)
    near = np.flatnonzero(torch.cdist(nodes, c).min(dim=1).values.numpy() < 10.0)
    exact = backends.gaussian_sum(nodes[near], c, values, LUNG_KERNEL.sigmas, LUNG_KERNEL.weights, "torch").numpy()
    den_c = backends.gaussian_sum(c, c, values, LUNG_KERNEL.sigmas, LUNG_KERNEL.weights, "torch").numpy()[:, 3]
    for prior in (0.0, 0.03):
        truth = exact[:, :3] / (exact[:, 3:] + prior * np.median(den_c))
        on_nodes = phi.displacement_on(grid, prior=prior)
        assert on_nodes.shape == (3, *grid.shape) and on_nodes.dtype == torch.float32
        error = np.linalg.norm(on_nodes.reshape(3, -1).T.numpy()[near] - truth, axis=1)
        interpolated = (phi.sampled(prior=prior).transform_points(nodes[near]) - nodes[near]).numpy()
        before = np.linalg.norm(interpolated - truth, axis=1)
        assert np.median(error) < 0.002 and error.max() < 0.01, (prior, np.median(error), error.max())
        assert np.median(error) < np.median(before) and error.max() < before.max()
    refined = phi.displacement_on(grid, prior=0.03, minor=0.0)  # the 3 mm scale (1.3 % of the integral) refined too
    assert (refined - on_nodes).norm(dim=0).max() < 0.005
    constant = fit_spline(x, np.tile([[2.0, -1.0, 0.5]], (len(x), 1)), w, kernel=LUNG_KERNEL)
    u = constant.displacement_on(grid).reshape(3, -1).T.numpy()
    np.testing.assert_allclose(u[near], np.tile([[2.0, -1.0, 0.5]], (len(near), 1)), atol=1e-4)


def test_displacement_on_a_grid_that_misses_control_points_keeps_their_mass():
    """The sums are complete on any grid: on a grid covering only part of the control points the displacement is
    the one read off a larger grid on the same lattice (the lattice is extended to hold them)."""
    from RobotSlicer.Logic.transforms.grids import Grid

    x = _vessel_cloud(seed=2)
    phi = fit_spline(x, 2.0 * np.cos(x / 10.0), kernel=LUNG_KERNEL)
    big = Grid(x.min(0) - 10.0, x.max(0) + 10.0, 3.0)
    part = Grid.from_shape(big.origin + 3.0 * np.array([6, 4, 5]), 3.0, (10, 12, 8))
    for prior in (0.0, 0.03):
        whole = phi.displacement_on(big, prior=prior)[:, 6:16, 4:16, 5:13]
        np.testing.assert_allclose(phi.displacement_on(part, prior=prior).numpy(), whole.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="resolution"):
        phi.displacement_on(big, resolution=0.0)


def test_sampled_velocity_exponentiates_the_displacement_on_its_grid():
    """``sampled_velocity`` of an anisotropic correction: the exponentials of its stand-in's displacement on the
    3 mm grid over the points' box plus the margin; it agrees with the previous construction (``as_velocity`` of
    the interpolated :meth:`sampled`) within 0.02 mm (median) and 0.1 mm (max) at the points, and its stored
    inverse undoes it."""
    from RobotSlicer.Logic.transforms import (
        SAMPLED_MARGIN,
        as_velocity,
        exponential,
        fit_anisotropic_spline,
        sampled_velocity,
    )
    from RobotSlicer.Logic.transforms.grids import Grid
    from RobotSlicer.Logic.transforms.velocity import squarings_for

    x = _vessel_cloud(seed=3)
    v = 1.5 * np.sin(x[:, [2, 0, 1]] / 15.0)
    spline = fit_anisotropic_spline(x, v, n_windows=200, n_centres=600)
    phi = sampled_velocity(spline, torch.as_tensor(x), 0.03)
    grid = Grid(x.min(0) - SAMPLED_MARGIN, x.max(0) + SAMPLED_MARGIN, 3.0)
    assert phi.grid.shape == grid.shape and np.allclose(phi.grid.origin, grid.origin)
    u = spline.displacement_on(grid, prior=0.03)
    k = squarings_for(u, grid)
    np.testing.assert_allclose(phi.displacement.numpy(), exponential(u, grid, k).numpy(), atol=1e-6)
    np.testing.assert_allclose(phi.inverse.numpy(), exponential(-u, grid, k).numpy(), atol=1e-6)
    before = as_velocity(spline.sampled(prior=0.03), x.min(0) - SAMPLED_MARGIN, x.max(0) + SAMPLED_MARGIN)
    moved = phi.transform_points(x)
    difference = np.linalg.norm(moved - before.transform_points(x), axis=1)
    assert np.median(difference) < 0.02 and difference.max() < 0.1, difference
    assert np.abs(phi.inverse_points(moved) - x).max() < 0.01


def test_squarings_follow_the_largest_velocity_and_cost_little_accuracy():
    """``squarings_for``: the fewest squarings whose first step is at most an eighth of the spacing (1 to 6); on a
    smooth 2 mm velocity the exponential with them is within 0.01 mm of the one with 6."""
    from RobotSlicer.Logic.transforms.grids import Grid
    from RobotSlicer.Logic.transforms.velocity import SQUARINGS, exponential, squarings_for

    grid = Grid(np.zeros(3), np.full(3, 90.0), 3.0)
    nodes = grid.nodes(torch.float32, torch.device("cpu")).permute(3, 0, 1, 2)
    v = torch.sin(nodes / 20.0) * torch.tensor([2.0, -1.0, 1.0]).view(3, 1, 1, 1) / 3.0**0.5
    largest = float(v.norm(dim=0).max())
    k = squarings_for(v, grid)
    assert largest / 2**k <= 3.0 / 8 < largest / 2 ** (k - 1)
    assert (exponential(v, grid, k) - exponential(v, grid, SQUARINGS)).norm(dim=0).max() < 0.01
    assert squarings_for(torch.zeros(3, 4, 4, 4), grid) == 1
    assert squarings_for(100.0 * v, grid) == SQUARINGS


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
