"""The compiled CPU kernels of the grid operations (transforms/grid_kernels.py) against the torch implementations
they replace (grid_sample for sampling and the exponential's squarings, the corner arrays of _Splat, the shifted
passes of _filter, the density fit's mismatch) and against finite differences; the switch that turns them off."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from RobotSlicer.Logic.transforms import grid_kernels
from RobotSlicer.Logic.transforms.grids import Grid, blur, sample, splat, squaring

pytestmark = pytest.mark.skipif(not grid_kernels.enabled(), reason="numba is not installed")

GRID = Grid(np.array([-4.0, 1.0, 2.0]), np.array([20.0, 17.0, 30.0]), 3.0)  # 9 x 7 x 11 nodes


def _points(rng: np.random.Generator, n: int = 60) -> np.ndarray:
    """Points inside the grid, within a cell outside each face, far outside, and on its faces (not on nodes
    inside, where the trilinear interpolant has kinks and the two implementations may take either side)."""
    inside = rng.uniform([-4.0, 1.0, 2.0], [20.0, 17.0, 30.0], (n, 3))
    near = rng.uniform([-6.5, -1.5, -0.5], [22.5, 19.5, 32.5], (n, 3))
    far = np.array([[-9.0, 5.2, 6.1], [25.0, 30.0, -3.0], [7.3, -20.0, 40.0]])
    faces = np.array([[-4.0, 5.2, 6.1], [20.0, 8.3, 13.1], [3.3, 19.0, 7.7]])
    return np.concatenate([inside, near, far, faces])


@pytest.fixture(params=[1, 2], ids=["serial", "parallel"])
def threads(request: pytest.FixtureRequest):  # noqa: ANN201
    """torch's thread count, which picks the kernels' serial (1) or parallel (2) variants."""
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def _with_and_without(monkeypatch: pytest.MonkeyPatch, compute):  # noqa: ANN001, ANN202
    """``compute()`` with the compiled kernels, then with the torch implementations."""
    monkeypatch.setenv("ROBOTSLICER_NUMBA", "1")
    compiled = compute()
    monkeypatch.setenv("ROBOTSLICER_NUMBA", "0")
    reference = compute()
    return compiled, reference


def test_the_switch_turns_the_kernels_off(monkeypatch: pytest.MonkeyPatch):
    field = torch.zeros(3, *GRID.shape)
    assert grid_kernels.usable(GRID.shape, field)
    monkeypatch.setenv("ROBOTSLICER_NUMBA", "0")
    assert not grid_kernels.usable(GRID.shape, field)
    monkeypatch.delenv("ROBOTSLICER_NUMBA")
    assert not grid_kernels.usable((5, 1, 4), field)  # an axis of one node: torch's implementation
    assert not grid_kernels.usable(GRID.shape, field.to(torch.float16))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_sampling_equals_grid_sample_in_values_and_gradients(monkeypatch, dtype, threads):
    """Trilinear values with border padding, and the gradients in the field and in the points (zero along a
    clamped coordinate), as torch's grid_sample gives them."""
    rng = np.random.default_rng(0)
    field = torch.tensor(rng.standard_normal((3, *GRID.shape)), dtype=dtype, requires_grad=True)
    points = torch.tensor(_points(rng), dtype=dtype, requires_grad=True)
    weights = torch.tensor(rng.standard_normal((len(points), 3)), dtype=dtype)

    def compute():
        field.grad = points.grad = None
        values = sample(field, GRID, points)
        (values * weights).sum().backward()
        return values.detach(), field.grad.clone(), points.grad.clone()

    compiled, reference = _with_and_without(monkeypatch, compute)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for ours, theirs in zip(compiled, reference, strict=True):
        assert ours.dtype == dtype
        assert torch.allclose(ours, theirs, atol=tol, rtol=0), float((ours - theirs).abs().max())
    low = torch.tensor(GRID.origin, dtype=dtype)
    high = low + GRID.spacing * (torch.tensor(GRID.shape, dtype=dtype) - 1)
    clamped = (points.detach() <= low) | (points.detach() >= high)
    assert clamped.sum() > 10 and float(compiled[2][clamped].abs().max()) == 0.0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_splat_equals_the_corner_implementation(monkeypatch, dtype, threads):
    """The splat (mass of corners outside the grid lost) and its gradients in the points and the masses."""
    rng = np.random.default_rng(1)
    points = torch.tensor(_points(rng), dtype=dtype, requires_grad=True)
    masses = torch.tensor(rng.uniform(0.5, 2.0, (len(points), 2)), dtype=dtype, requires_grad=True)
    weights = torch.tensor(rng.standard_normal((2, *GRID.shape)), dtype=dtype)

    def compute():
        points.grad = masses.grad = None
        density = splat(points, masses, GRID)
        (density * weights).sum().backward()
        return density.detach(), points.grad.clone(), masses.grad.clone()

    compiled, reference = _with_and_without(monkeypatch, compute)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for ours, theirs in zip(compiled, reference, strict=True):
        assert ours.dtype == dtype
        assert torch.allclose(ours, theirs, atol=tol, rtol=0), float((ours - theirs).abs().max())
    # mass kept: all of it inside; beyond a face by d grid units along an axis, the share 1 - d (0 beyond a cell)
    t = (points.detach() - torch.tensor(GRID.origin, dtype=dtype)) / GRID.spacing
    beyond = torch.maximum(-t, t - (torch.tensor(GRID.shape, dtype=dtype) - 1)).clamp_min(0.0)
    kept = (1.0 - beyond).clamp_min(0.0).prod(dim=1)
    assert int(((kept > 0.0) & (kept < 1.0)).sum()) > 5  # points within a cell outside keep a share
    for k in range(2):
        assert float(compiled[0][k].sum()) == pytest.approx(float((masses.detach()[:, k] * kept).sum()), rel=1e-5)


def test_compiled_kernels_pass_gradcheck(threads):
    rng = np.random.default_rng(2)
    pts = _points(rng, 12)[:-3]  # not on the faces (kinks of the clamp)
    field = torch.tensor(rng.standard_normal((2, *GRID.shape)), requires_grad=True)
    points = torch.tensor(pts, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, p: sample(f, GRID, p), (field, points))
    masses = torch.tensor(rng.uniform(0.5, 2.0, (len(pts), 2)), requires_grad=True)
    weights = torch.tensor(rng.standard_normal((2, *GRID.shape)))
    assert torch.autograd.gradcheck(lambda p, m: (splat(p, m, GRID) * weights).sum(), (points, masses))
    volume = torch.tensor(rng.random((2, 7, 6, 8)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: blur(v, 1.3), (volume,))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_squaring_equals_sampling_at_the_displaced_nodes(monkeypatch, dtype, threads):
    """``u + u o (id + u)`` and its gradient in ``u``, the compiled pass against the torch path (grid_sample at the
    nodes displaced by u), with displacements that carry nodes beyond the grid's faces (border values there)."""
    rng = np.random.default_rng(4)
    u = torch.tensor(rng.standard_normal((3, *GRID.shape)) * 2.5, dtype=dtype, requires_grad=True)
    weights = torch.tensor(rng.standard_normal((3, *GRID.shape)), dtype=dtype)

    def compute():
        u.grad = None
        out = squaring(squaring(u, GRID), GRID)  # two squarings: the gradient through both
        (out * weights).sum().backward()
        return out.detach(), u.grad.clone()

    compiled, reference = _with_and_without(monkeypatch, compute)
    tol = 1e-11 if dtype == torch.float64 else 2e-4
    for ours, theirs in zip(compiled, reference, strict=True):
        assert ours.dtype == dtype and ours.shape == (3, *GRID.shape)
        assert torch.allclose(ours, theirs, atol=tol, rtol=0), float((ours - theirs).abs().max())
    nodes = GRID.nodes(dtype, torch.device("cpu")).reshape(-1, 3) + u.detach().reshape(3, -1).T
    low = torch.tensor(GRID.origin, dtype=dtype)
    high = low + GRID.spacing * (torch.tensor(GRID.shape, dtype=dtype) - 1)
    assert int(((nodes < low) | (nodes > high)).any(dim=1).sum()) > 20  # displaced beyond a face: clamped
    field = torch.tensor(rng.standard_normal((3, *GRID.shape)) * 0.5, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: squaring(f, GRID), (field,))


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_compiled_mismatch_equals_its_formula(monkeypatch, loss):
    """The density fit's L1 / squared L2 sum of s (D - T) and its gradient s sign(D - T) / 2 s^2 (D - T)."""
    from RobotSlicer.Logic.registration.density import _mismatch

    rng = np.random.default_rng(5)
    target = torch.tensor(rng.random((9, 7, 11)), dtype=torch.float32)
    density = torch.tensor(rng.random((9, 7, 11)), dtype=torch.float32, requires_grad=True)
    with torch.no_grad():
        density[0, 0, :3] = target[0, 0, :3]  # D == T: a zero L1 gradient there

    def compute():
        density.grad = None
        value = _mismatch(density, target, 0.7, loss)
        (3.0 * value).backward()
        return value.detach(), density.grad.clone()

    compiled, reference = _with_and_without(monkeypatch, compute)
    d = (density.detach() - target).double()
    want = 0.7 * d.abs().sum() if loss == "l1" else (0.7 * d).square().sum()
    grad = 3.0 * (0.7 * d.sign() if loss == "l1" else 2 * 0.49 * d)
    for value, gradient in (compiled, reference):
        assert float(value) == pytest.approx(float(want), rel=1e-5)
        assert torch.allclose(gradient.double(), grad, atol=1e-5, rtol=0)
    assert float(compiled[1][0, 0, :3].abs().max()) == (0.0 if loss == "l1" else pytest.approx(0.0, abs=1e-6))


@pytest.mark.parametrize("sigma", [0.75, 1.7, 4.0])
def test_compiled_blur_equals_shifted_passes_and_scipy(monkeypatch, sigma, threads):
    """The separable filter, zero outside, with a filter wider than an axis (sigma 4: 25 taps on 9 slices), on a
    dense volume and on one whose lines are mostly zero."""
    rng = np.random.default_rng(3)
    dense = rng.random((2, 9, 23, 17))
    sparse = dense * (rng.random((2, 9, 23, 1)) < 0.3)  # most lines all zero, as in a splat (skipped by the kernel)
    sparse[1, :, 5:] = 0.0  # and whole slabs of them
    for values in (dense, sparse):
        volume = torch.tensor(values)
        compiled, reference = _with_and_without(monkeypatch, lambda volume=volume: blur(volume, sigma))
        assert torch.allclose(compiled, reference, atol=1e-13, rtol=0)
        for c in range(2):
            ref = gaussian_filter(volume[c].numpy(), sigma, mode="constant", truncate=3.0)  # radius round(3 sigma)
            assert np.abs(compiled[c].numpy() - ref).max() < 2e-3


def test_density_fit_is_the_same_with_and_without_the_kernels(monkeypatch):
    """A whole (small) density fit: the compiled kernels change only the order of floating-point sums."""
    from RobotSlicer.Logic.registration.density import DensityLevel, DensityOptions, fit_density

    gen = torch.Generator().manual_seed(0)
    x = torch.rand(3000, 3, generator=gen) * 60.0
    y = x + torch.tensor([2.0, -1.0, 3.0]) + 0.02 * (x - 30.0)
    options = DensityOptions(levels=(DensityLevel(sigma=6.0, spacing=8.0, smoothing=12.0, steps=15),
                                     DensityLevel(sigma=3.0, spacing=8.0, smoothing=12.0, steps=15)))
    probe = torch.rand(200, 3, generator=gen) * 60.0

    def fitted():
        return fit_density(x, y, options=options).transform_points(probe.double())

    compiled, reference = _with_and_without(monkeypatch, fitted)
    assert float((compiled - reference).abs().max()) < 1e-3
    assert float((compiled - probe.double()).norm(dim=1).mean()) > 1.0  # it did move the points
