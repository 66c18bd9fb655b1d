"""The compiled LDDMM sums (transforms.flow_kernels) against numpy, scipy-free dense sums and the torch path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from RobotSlicer.Logic import backends
from RobotSlicer.Logic.kernels import LUNG_KERNEL, MultiGaussianKernel
from RobotSlicer.Logic.transforms import flow, flow_kernels
from RobotSlicer.Logic.transforms.lddmm import Integrator, shoot

pytestmark = pytest.mark.skipif(not flow_kernels.enabled(), reason="numba is not installed")


def _cloud(n: int, seed: int, spread: float = 60.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-spread, spread, (n, 3))


@pytest.mark.parametrize("dtype, ulps", [(np.float32, 4), (np.float64, 16)])
def test_the_exponential_matches_numpy_to_a_few_units_in_the_last_place(dtype, ulps):
    e = -np.concatenate([np.linspace(0.0, 79.99, 200_001), np.random.default_rng(0).uniform(0, 79.99, 100_000)])
    e = e.astype(dtype)
    got = flow_kernels.exponential(e)
    exact = np.exp(e.astype(np.float64))
    assert got.dtype == dtype
    assert np.all(np.abs(got - exact) <= ulps * np.finfo(dtype).eps * exact)
    assert np.all(flow_kernels.exponential(np.array([-80.5, -1e4, -np.inf], dtype)) == 0.0)


def test_neighbour_lists_hold_the_centres_of_the_torch_truncation_per_scale():
    """Same centres within each scale's reach of each block as backends.block_neighbours (which sorts them by
    distance; the lists group them by the narrowest scale that reaches them)."""
    x, q = _cloud(3000, 0), _cloud(300, 1)
    blocks = flow.PointBlocks(torch.as_tensor(x))
    reaches = backends.TRUNCATION_SIGMAS * np.asarray(LUNG_KERNEL.sigmas)
    order = blocks.order.numpy()
    origins, near, offsets, counts = flow_kernels.neighbour_lists(x, order, blocks.starts, q, reaches)
    expected = list(backends.block_neighbours(x[order], q, blocks.starts, reaches))
    assert len(expected) == len(blocks.starts) == len(origins)
    for b, (_, _, o, ref_near, ref_counts) in enumerate(expected):
        np.testing.assert_allclose(origins[b], o)
        mine = near[offsets[b]:offsets[b + 1]]
        assert counts[b].tolist() == ref_counts.tolist()
        for s in range(len(reaches)):
            assert set(mine[:counts[b, s]].tolist()) == set(ref_near[:ref_counts[s]].tolist())


@pytest.mark.parametrize("kernel", [LUNG_KERNEL, MultiGaussianKernel((7.0, 3.3), (0.6, 0.4))])
def test_compiled_velocity_equals_the_torch_path(kernel, monkeypatch):
    """float64: both within the truncation of the dense sum, so within 1e-12 of each other; float32: within its
    rounding. Scales given in any order (the lists need them by width)."""
    x = torch.as_tensor(_cloud(5000, 2))
    q = torch.as_tensor(_cloud(400, 3))
    p = torch.as_tensor(np.random.default_rng(4).normal(size=(400, 3)))
    blocks = flow.PointBlocks(x)
    fast = {dt: flow.velocity(x.to(dt), q.to(dt), p.to(dt), kernel, blocks) for dt in (torch.float32, torch.float64)}
    monkeypatch.setenv("ROBOTSLICER_NUMBA", "0")
    assert not flow.compiled(x, q, p)
    slow = flow.velocity(x, q, p, kernel, blocks)
    scale = float(slow.abs().max())
    torch.testing.assert_close(fast[torch.float64], slow, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(fast[torch.float32].double(), slow, rtol=0, atol=2e-6 * scale)


def test_two_threads_give_the_one_thread_sums():
    x, q = torch.as_tensor(_cloud(8000, 5)).float(), torch.as_tensor(_cloud(500, 6)).float()
    p = torch.as_tensor(np.random.default_rng(7).normal(size=(500, 3))).float()
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            leaves = [t.clone().requires_grad_(True) for t in (q, p)]
            v, f = flow.geodesic_sums(torch.cat([leaves[0], x]), leaves[0], leaves[1], LUNG_KERNEL, 500)
            ((v ** 2).sum() + (f ** 2).sum()).backward()
            results.append([v.detach(), f.detach(), *(t.grad for t in leaves)])
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*results, strict=True):
        torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-5 * float(one.abs().max()))


@pytest.mark.parametrize("dtype, tolerance", [(torch.float64, 1e-8), (torch.float32, 2e-4)])
def test_shooting_through_the_compiled_sums_matches_the_torch_path(dtype, tolerance, monkeypatch):
    """End state and gradients in q, p and the passive points against the torch blocks of .flow (ROBOTSLICER_NUMBA=0),
    float64 to the truncation, float32 to its rounding (a loss of a few hundred sums of squares)."""
    rng = np.random.default_rng(8)
    q, x = (torch.as_tensor(rng.uniform(-60, 60, (n, 3)), dtype=dtype) for n in (200, 900))
    p = torch.as_tensor(rng.normal(size=(200, 3)), dtype=dtype) * 4.0
    results = {}
    for numba in ("1", "0"):
        monkeypatch.setenv("ROBOTSLICER_NUMBA", numba)
        leaves = [t.clone().requires_grad_(True) for t in (q, p, x)]
        q1, p1, x1 = shoot(*leaves, integrator=Integrator("rk4", 3))
        ((x1 ** 2).sum() + (q1 * p1).sum() + (p1 ** 2).sum()).backward()
        results[numba] = [q1.detach(), p1.detach(), x1.detach(), *(t.grad for t in leaves)]
    for fast, slow in zip(results["1"], results["0"], strict=True):
        torch.testing.assert_close(fast, slow, rtol=0, atol=tolerance * float(slow.abs().max()))
