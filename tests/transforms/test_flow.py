"""Velocity sums of passive LDDMM flows (transforms.flow) against the dense kernel sum, and the flows they drive."""

from __future__ import annotations

import numpy as np
import torch

from RobotSlicer.Logic import backends
from RobotSlicer.Logic.kernels import LUNG_KERNEL, MultiGaussianKernel
from RobotSlicer.Logic.transforms import flow
from RobotSlicer.Logic.transforms.lddmm import Integrator, LddmmTransform, shoot


def _vessel_like(n: int, seed: int) -> np.ndarray:
    """Points along a few random polylines in a 200 mm box (mm): dense along curves, sparse in between."""
    rng = np.random.default_rng(seed)
    starts = rng.uniform(-100, 100, size=(12, 3))
    steps = rng.normal(size=(12, n // 12, 3))
    return (starts[:, None, :] + np.cumsum(steps, axis=1) * 2.0).reshape(-1, 3)


def test_power_plan_of_the_lung_kernel_and_of_scales_without_a_common_base():
    assert flow.power_plan(LUNG_KERNEL) == (18.0, (36, 9, 4))
    assert flow.power_plan(MultiGaussianKernel((3.3, 7.0))) is None


def test_velocity_matches_the_dense_sum_within_the_truncation_and_float32_rounding():
    """float64: the only difference is the truncation at 6 deviations (each dropped term <= 1.5e-8 of its peak);
    float32: rounding of the order of the float32 dense sum's, with and without the power plan."""
    x = _vessel_like(6000, 0)
    q = x[np.random.default_rng(1).choice(len(x), 400, replace=False)] + 0.5
    p = np.random.default_rng(2).normal(size=(400, 3))
    for kernel in (LUNG_KERNEL, MultiGaussianKernel((3.3, 7.0), (0.4, 0.6))):
        exact = backends.gaussian_sum(torch.as_tensor(x), torch.as_tensor(q), torch.as_tensor(p), kernel.sigmas,
                                      kernel.weights, "torch").numpy()
        bound = 1.6e-8 * np.abs(p).sum() * sum(kernel.weights)
        x64 = torch.as_tensor(x)
        v64 = flow.velocity(x64, torch.as_tensor(q), torch.as_tensor(p), kernel, flow.PointBlocks(x64)).numpy()
        assert np.abs(v64 - exact).max() <= bound
        x32 = x64.float()
        v32 = flow.velocity(x32, torch.as_tensor(q).float(), torch.as_tensor(p).float(), kernel,
                            flow.PointBlocks(x32)).numpy()
        assert np.abs(v32 - exact).max() <= 2e-6 * np.abs(exact).max()


def test_points_beyond_the_truncation_radius_get_zero_velocity():
    q = torch.zeros((3, 3))
    x = torch.tensor([[0.0, 0.0, 40.0], [0.0, 0.0, 1000.0]])
    v = flow.velocity(x, q, torch.ones((3, 3)), LUNG_KERNEL, flow.PointBlocks(x))
    assert float(v[1].abs().max()) == 0.0 and float(v[0].abs().min()) > 0.0


def test_fast_flow_of_an_lddmm_matches_the_joint_shooting():
    """LddmmTransform on CPU ("auto") integrates the controls once and flows the points with flow.velocity: the
    same map as shooting points and controls together with dense sums (float64), forwards and backwards."""
    x = torch.as_tensor(_vessel_like(3000, 3))
    q = x[::25].clone()
    p = torch.as_tensor(np.random.default_rng(4).normal(size=q.shape)) * 3.0
    for integrator in (Integrator("rk4", 4), Integrator("euler", 6)):
        phi = LddmmTransform(q, p, integrator=integrator)
        moved = phi.transform_points(x)
        exact = shoot(q, p, x, integrator=integrator, backend="torch")[2]
        scale = float((exact - x).norm(dim=1).max())
        assert scale > 1.0
        torch.testing.assert_close(moved, exact, rtol=0, atol=1e-7 * scale)
        q1, p1, _ = shoot(q, p, integrator=integrator, backend="torch")
        back = shoot(q1, p1, moved, integrator=integrator, backend="torch", reverse=True)[2]
        torch.testing.assert_close(phi.inverse_points(moved), back, rtol=0, atol=1e-7 * scale)


def test_shooting_gradients_through_the_fused_sums_match_the_dense_ones():
    """shoot with backend "auto" on CPU (flow.kernel_sums: the velocity of the controls and points and the force's
    slope-kernel sums from one set of kernel blocks, a hand-written first-order backward) against the dense torch
    sums with autograd, float64: same end state and same gradients in q, p and x up to the 6-sigma truncation."""
    rng = np.random.default_rng(0)
    q, x = (torch.as_tensor(rng.uniform(-60, 60, (n, 3))) for n in (150, 700))
    p = torch.as_tensor(rng.normal(size=(150, 3))) * 4.0
    results = {}
    for backend in ("auto", "torch"):
        leaves = [t.clone().requires_grad_(True) for t in (q, p, x)]
        q1, p1, x1 = shoot(*leaves, integrator=Integrator("rk4", 3), backend=backend)
        ((x1 ** 2).sum() + (q1 * p1).sum() + (p1 ** 2).sum()).backward()
        results[backend] = [q1.detach(), p1.detach(), x1.detach(), *(t.grad for t in leaves)]
    for fast, dense in zip(results["auto"], results["torch"], strict=True):
        torch.testing.assert_close(fast, dense, rtol=0, atol=1e-8 * float(dense.abs().max()))
