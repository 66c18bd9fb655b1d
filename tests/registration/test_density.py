"""Density alignment (``RobotSlicer.Logic.registration.density``): its grid operations (``transforms.grids``,
``transforms.velocity``) against independent answers, the fit on a known smooth deformation of a vessel tree, the
transform through fields that SimpleITK reads, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
import torch
from scipy.linalg import expm
from scipy.ndimage import gaussian_filter

from RobotSlicer.Logic import RegistrationOptions, VesselCloud, io, register
from RobotSlicer.Logic.outputs.transfer import bounding_geometry, displacement_field, quality
from RobotSlicer.Logic.registration import DensityMethodOptions
from RobotSlicer.Logic.registration.density import DensityFit, DensityLevel, DensityOptions, fit_density
from RobotSlicer.Logic.registration.options import CORRECTIONS
from RobotSlicer.Logic.synthetic import LungPair, grow_tree
from RobotSlicer.Logic.transforms import grid_kernels
from RobotSlicer.Logic.transforms.grids import Grid, GridTransform, TrilinearSampler, blur, sample, splat
from RobotSlicer.Logic.transforms.velocity import as_velocity, exponential

LUNGS = LungPair.default(0.6)
TREE = grow_tree(LUNGS, hilum_radius=4.2, terminal_radius=0.5, seed=3).centerline(1.5)

#: A small, fast schedule for tests (the defaults are for 60k-point lungs).
FAST = DensityOptions(levels=(DensityLevel(8.0, 8.0, 24.0, 40), DensityLevel(4.0, 6.0, 12.0, 40)), min_voxel=2.0)


def bump(points: np.ndarray, centre: np.ndarray, amplitude: np.ndarray, width: float = 40.0) -> np.ndarray:
    """A smooth, invertible test motion: a Gaussian bump translation ``x + a exp(-|x - c|^2 / 2 w^2)``."""
    d2 = ((points - centre) ** 2).sum(1, keepdims=True)
    return points + amplitude * np.exp(-0.5 * d2 / width**2)


def test_splat_keeps_mass_and_first_moment():
    """Trilinear splatting conserves each point's mass and its position (the barycentre of its 8 weights)."""
    grid = Grid(np.zeros(3), np.array([20.0, 30.0, 40.0]), 2.5)
    pts = torch.tensor([[3.3, 7.1, 12.9], [10.0, 10.0, 10.0]], dtype=torch.float64)
    mass = torch.tensor([0.25, 0.75], dtype=torch.float64)
    for p, m in zip(pts, mass, strict=True):
        d = splat(p[None], m[None], grid)
        nodes = grid.nodes(torch.float64, torch.device("cpu"))
        assert float(d.sum()) == pytest.approx(float(m))
        assert torch.allclose((d[..., None] * nodes).sum((0, 1, 2)) / d.sum(), p, atol=1e-12)
    # differentiable in the positions: moving a point along +L shifts mass to higher i
    x = pts.clone().requires_grad_(True)
    first_moment = (splat(x, mass, grid) * grid.nodes(torch.float64, torch.device("cpu"))[..., 0]).sum()
    first_moment.backward()
    assert torch.allclose(x.grad[:, 0], mass)


def test_blur_equals_scipy_gaussian_filter():
    rng = np.random.default_rng(0)
    vol = rng.random((17, 23, 19))
    ours = blur(torch.as_tensor(vol)[None], 1.7)[0].numpy()
    ref = gaussian_filter(vol, 1.7, mode="constant", truncate=3.0)
    assert np.abs(ours - ref).max() < 1e-3 * vol.max()


def test_blocked_blur_equals_whole_volume_passes_and_scipy(monkeypatch):
    """The in-plane passes of a large volume run one block of slices at a time: the same values as the passes over
    the whole volume, bit for bit (the same sums in the same order), for several channels, a last block shorter
    than the others and a filter wider than a block; scipy's gaussian_filter as the independent reference."""
    from RobotSlicer.Logic.transforms import grids

    rng = np.random.default_rng(3)
    vol = torch.as_tensor(rng.random((2, 23, 17, 19)))
    whole = blur(vol, 1.7)
    monkeypatch.setattr(grids, "FILTER_BLOCK_MIN_VALUES", 0)
    monkeypatch.setattr(grids, "FILTER_BLOCK_SLICES", 5)  # 23 slices: blocks of 5, 5, 5, 5, 3
    blocked = blur(vol, 1.7)
    assert torch.equal(blocked, whole)
    for c in range(2):
        ref = gaussian_filter(vol[c].numpy(), 1.7, mode="constant", truncate=3.0)
        assert np.abs(blocked[c].numpy() - ref).max() < 1e-3
    assert torch.autograd.gradcheck(lambda v: blur(v, 1.3), (vol[:, :9, :6, :7].clone().requires_grad_(True),))


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_mismatch_and_its_gradient_equal_the_autograd_formula(loss):
    """The fused loss of the fit: the L1 / squared L2 sum of the scaled difference and its gradient in the moving
    density, as autograd differentiates the plain formula."""
    from RobotSlicer.Logic.registration.density import _mismatch

    rng = np.random.default_rng(4)
    target = torch.as_tensor(rng.random((6, 5, 7)))
    density = torch.as_tensor(rng.random((6, 5, 7)), dtype=torch.float64).requires_grad_(True)
    fused = _mismatch(density, target, 0.7, loss)
    (fused * 1.3).backward()
    ours = density.grad.clone()
    density.grad = None
    difference = (density - target) * 0.7
    plain = difference.abs().sum() if loss == "l1" else (difference * difference).sum()
    (plain * 1.3).backward()
    assert float(fused.detach()) == pytest.approx(float(plain.detach()), rel=1e-12)
    assert torch.allclose(ours, density.grad, atol=1e-12)
    assert torch.autograd.gradcheck(lambda d: _mismatch(d, target, 0.7, loss), (density.detach().clone()
                                                                              .requires_grad_(True),))


def test_splat_and_blur_gradients_equal_finite_differences():
    """The hand-written adjoints of splat (points and masses) and blur agree with torch.autograd.gradcheck,
    corners outside the grid included."""
    rng = np.random.default_rng(1)
    grid = Grid(np.zeros(3), np.array([6.0, 5.0, 7.0]), 1.0)
    # inside, and within one cell of the low and high faces (some corners fall outside)
    pts = np.concatenate([rng.uniform(0.2, 5.8, (12, 3)), [[-0.5, 2.3, 3.1], [2.2, 5.4, 7.6]]])
    x = torch.tensor(pts, requires_grad=True)
    m = torch.tensor(rng.uniform(0.5, 2.0, (len(pts), 2)), requires_grad=True)
    weights = torch.as_tensor(rng.standard_normal((2, *grid.shape)))
    assert torch.autograd.gradcheck(lambda a, b: (splat(a, b, grid) * weights).sum(), (x, m))
    vol = torch.tensor(rng.random((2, 7, 6, 8)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: blur(v, 1.3), (vol,))


def test_sample_is_trilinear_in_lps_axes():
    """A field linear in (L, P, S) is reproduced exactly: the axes of grid_sample are not swapped."""
    grid = Grid(np.array([-10.0, 5.0, 20.0]), np.array([30.0, 45.0, 70.0]), 4.0)
    nodes = grid.nodes(torch.float64, torch.device("cpu"))
    field = torch.stack([nodes[..., 0], 2 * nodes[..., 1], -3 * nodes[..., 2]])
    pts = torch.tensor([[1.3, 17.9, 33.3], [25.0, 40.1, 61.7]], dtype=torch.float64)
    expected = torch.stack([pts[:, 0], 2 * pts[:, 1], -3 * pts[:, 2]], dim=1)
    assert torch.allclose(sample(field, grid, pts), expected, atol=1e-9)


def test_written_out_adam_equals_torch_adam_bit_for_bit():
    """density.Adam takes the same steps as torch.optim.Adam (defaults) on an L1 problem."""
    from RobotSlicer.Logic.registration.density import Adam

    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(40, 30, generator=gen), torch.randn(40, generator=gen)
    ours, theirs = torch.zeros(30, requires_grad=True), torch.zeros(30, requires_grad=True)
    mine, reference = Adam(ours, lr=0.05), torch.optim.Adam([theirs], lr=0.05)
    for _ in range(100):
        for param, opt in ((ours, mine), (theirs, reference)):
            param.grad = None
            (a @ param - b).abs().sum().backward()
            opt.step()
    assert torch.equal(ours, theirs) and float(ours.detach().abs().max()) > 0.5


@pytest.mark.parametrize("compiled", ["1", "0"])
def test_fixed_point_sampler_equals_sample_in_values_and_gradient(compiled, monkeypatch):
    """TrilinearSampler (the compiled kernels at precomputed grid coordinates, or the sparse matrix of the corner
    weights) gives sample()'s values and field gradient, points outside the grid (border values) and on its faces
    included; gradcheck of its adjoint. The reference is sample() by grid_sample."""
    rng = np.random.default_rng(2)
    monkeypatch.setenv("ROBOTSLICER_NUMBA", compiled)
    grid = Grid(np.array([-4.0, 1.0, 2.0]), np.array([20.0, 17.0, 30.0]), 3.0)
    pts = np.concatenate([rng.uniform([-4.0, 1.0, 2.0], [20.0, 17.0, 30.0], (40, 3)),
                          [[-9.0, 5.0, 6.0], [25.0, 30.0, -3.0], [-4.0, 1.0, 2.0], [20.0, 19.0, 32.0]]])
    points = torch.as_tensor(pts)
    sampler = TrilinearSampler(grid, points)
    field = torch.tensor(rng.standard_normal((3, *grid.shape)), requires_grad=True)
    probe = torch.as_tensor(rng.standard_normal((len(pts), 3)))
    ours = sampler(field)
    assert sampler.compiled(field) == (compiled == "1" and grid_kernels.enabled())
    monkeypatch.setenv("ROBOTSLICER_NUMBA", "0")
    reference = sample(field, grid, points)
    monkeypatch.setenv("ROBOTSLICER_NUMBA", compiled)
    assert torch.allclose(ours, reference, atol=1e-12)
    (g_ours,) = torch.autograd.grad((ours * probe).sum(), field)
    (g_ref,) = torch.autograd.grad((reference * probe).sum(), field)
    assert torch.allclose(g_ours, g_ref, atol=1e-12)
    assert torch.autograd.gradcheck(sampler, (field,))


def test_exponential_of_a_linear_velocity_is_the_matrix_exponential():
    """exp(v) for v(x) = B (x - c) is the flow x -> c + expm(B) (x - c) (scaling and squaring, interior nodes)."""
    grid = Grid(np.zeros(3), np.full(3, 100.0), 2.0)
    nodes = grid.nodes(torch.float64, torch.device("cpu"))
    b = np.array([[0.05, 0.02, 0.0], [-0.02, 0.03, 0.01], [0.0, 0.01, -0.04]])
    c = np.full(3, 50.0)
    v = torch.einsum("ij,...j->i...", torch.as_tensor(b), nodes - torch.as_tensor(c))
    u = exponential(v, grid, squarings=8)
    inner = ((nodes - 50.0).abs() < 15.0).all(-1)
    pts = nodes[inner].numpy()
    expected = c + (pts - c) @ expm(b).T - pts
    assert np.abs(u.permute(1, 2, 3, 0)[inner].numpy() - expected).max() < 0.02


def test_fit_density_recovers_a_smooth_deformation_of_a_vessel_tree():
    """A bump motion of up to 14 mm of a synthetic tree, both trees independently resampled: the mean error falls
    from over 5 mm to below 1.5 mm, without folds."""
    rng = np.random.default_rng(0)
    pts = TREE.points
    centre = pts.mean(0) + np.array([20.0, 0.0, -10.0])
    amplitude = np.array([6.0, -8.0, 10.0])
    moving = pts[rng.choice(len(pts), len(pts) * 3 // 4, replace=False)]
    fixed = bump(pts, centre, amplitude)[rng.choice(len(pts), len(pts) * 3 // 4, replace=False)]
    check = pts[rng.choice(len(pts), 300, replace=False)]
    truth = bump(check, centre, amplitude)
    before = np.linalg.norm(check - truth, axis=1).mean()
    log: list[dict] = []
    phi = fit_density(torch.as_tensor(moving), torch.as_tensor(fixed), options=FAST, log=log)
    after = np.linalg.norm(phi.transform_points(check) - truth, axis=1)
    assert before > 5.0
    assert after.mean() < 1.5 and np.median(after) < 1.2
    assert [entry["sigma_mm"] for entry in log] == [8.0, 4.0]
    assert all(entry["loss_last"] < entry["loss_first"] for entry in log)
    q = quality(phi, moving, spacing=6.0)
    assert q["jacobian_min"] > 0 and q["folded_fraction"] == 0.0
    assert q["inverse_consistency_p95_mm"] < 0.2  # phi^-1 = A^-1 o exp(-v)


def test_fit_density_from_a_non_affine_start_and_its_inverse():
    """``start`` a deformation (an affine, then the exponential of a bump velocity: what D-RobOT's network map is
    to ``drobot.refine = "density"``): the fit goes on from it (``phi = exp(v) o start``), lowers the error left by
    the start, and ``phi^{-1} = start^{-1} o exp(-v)`` undoes it -- through the start's own inverse, the stored one
    without iteration and the iterated one."""
    from RobotSlicer.Logic.transforms import AffineTransform
    from RobotSlicer.Logic.transforms.velocity import velocity_transform

    rng = np.random.default_rng(4)
    pts = TREE.points
    centre = pts.mean(0)
    motion = lambda p: bump(p, centre + np.array([-15.0, 5.0, 10.0]), np.array([4.0, 7.0, -9.0]))  # noqa: E731
    moving = pts[rng.choice(len(pts), len(pts) * 3 // 4, replace=False)]
    fixed = motion(pts[rng.choice(len(pts), len(pts) * 3 // 4, replace=False)])
    check = pts[rng.choice(len(pts), 300, replace=False)]
    # the start: a small affine, then half of a different bump as a velocity on a 6 mm grid (non-affine)
    affine = AffineTransform(np.eye(3) * 1.01, [0.5, -0.5, 0.3])
    grid = Grid(moving.min(0) - 20.0, moving.max(0) + 20.0, 6.0)
    nodes = grid.nodes(torch.float64, torch.device("cpu")).reshape(-1, 3).numpy()
    field = bump(nodes, centre + np.array([10.0, -5.0, 0.0]), np.array([0.0, 3.0, -4.0]), 35.0) - nodes
    start = affine.then(velocity_transform(torch.as_tensor(field.T.reshape(3, *grid.shape)).float(), grid))
    assert np.abs(start.transform_points(check) - affine.transform_points(check)).max() > 2.0  # not affine
    phi = fit_density(torch.as_tensor(moving), torch.as_tensor(fixed), start=start, options=FAST)
    assert phi.start is start
    before = np.linalg.norm(start.transform_points(check) - motion(check), axis=1).mean()
    after = np.linalg.norm(phi.transform_points(check) - motion(check), axis=1).mean()
    assert before > 3.0 and after < 0.4 * before, (before, after)
    image = torch.as_tensor(phi.transform_points(check))
    with torch.no_grad():
        stored = phi._approximate_inverse(image).numpy()  # start^{-1}(z + u'(z)): no fixed-point iteration
    assert np.abs(stored - check).max() < 0.3
    back, residual = phi.inverse_with_residual(phi.transform_points(check))
    np.testing.assert_allclose(back, check, atol=0.02)
    assert residual.max() < 0.01
    forward = phi.transform_points(phi.inverse_points(motion(check)))  # phi o phi^{-1} = id on fixed points
    np.testing.assert_allclose(forward, motion(check), atol=0.02)


def test_density_mismatch_scores_maps_on_one_grid_over_the_fixed_cloud():
    """``density_mismatch``: 0 for the fixed cloud itself, growing with a shift of it, and for a cloud moved off the
    grid the L1 of the fixed density alone, ``sum D_f / max D_f`` (the grid is the fixed cloud's, margin 10 mm, so
    mass moved away counts in full): compared with scipy's Gaussian filter of the same trilinear splat; the ranking
    of two fits agrees with their error to the ground truth; a bad sigma is refused naming it."""
    from RobotSlicer.Logic.errors import InputError
    from RobotSlicer.Logic.registration.density import density_mismatch

    y = torch.as_tensor(TREE.points, dtype=torch.float32)
    score = lambda moved: density_mismatch(torch.as_tensor(moved), y, sigma=3.0, options=FAST)  # noqa: E731
    shift = torch.tensor([0.0, 0.0, 1.0])
    values = [score(y + d * shift) for d in (0.0, 1.0, 3.0, 1000.0)]
    assert values[0] == 0.0 and values[0] < values[1] < values[2] < values[3], values
    grid = Grid(TREE.points.min(0) - FAST.margin, TREE.points.max(0) + FAST.margin, max(FAST.voxel * 3.0, 2.0))
    with torch.no_grad():
        histogram = splat(y, torch.full((len(y),), 1.0 / len(y)), grid).double().numpy()
    density = gaussian_filter(histogram, 3.0 / grid.spacing, mode="constant", truncate=3.0)
    assert values[3] == pytest.approx(density.sum() / density.max(), rel=1e-3)
    rng = np.random.default_rng(5)
    motion = lambda p: bump(p, TREE.points.mean(0), np.array([0.0, 6.0, -8.0]))  # noqa: E731
    moving = TREE.points[rng.choice(len(TREE.points), len(TREE.points) * 3 // 4, replace=False)]
    fixed = torch.as_tensor(motion(TREE.points), dtype=torch.float32)
    short = DensityOptions(levels=(DensityLevel(8.0, 8.0, 24.0, 5),), min_voxel=2.0)
    fits = [fit_density(torch.as_tensor(moving), fixed, options=o) for o in (short, FAST)]
    errors = [np.linalg.norm(f.transform_points(moving) - motion(moving), axis=1).mean() for f in fits]
    scores = [density_mismatch(torch.as_tensor(f.transform_points(moving)), fixed, options=FAST) for f in fits]
    assert errors[1] < errors[0] and scores[1] < scores[0], (errors, scores)
    with pytest.raises(InputError, match="sigma"):
        density_mismatch(y, y, sigma=0.0)


def test_density_fit_stopped_between_levels_goes_on_to_the_same_map():
    """``DensityFit``: one level, then the rest, gives ``fit_density``'s map (same levels, same start); ``moved``
    is the map so far on the moving points (the start before any level); ``run`` past the last level does nothing;
    ``transform`` before any level is refused."""
    from RobotSlicer.Logic.errors import InputError
    from RobotSlicer.Logic.transforms import AffineTransform

    rng = np.random.default_rng(4)
    motion = lambda p: bump(p, TREE.points.mean(0), np.array([0.0, 5.0, -6.0]))  # noqa: E731
    moving = torch.as_tensor(TREE.points[rng.choice(len(TREE.points), 3000, replace=False)], dtype=torch.float32)
    fixed = torch.as_tensor(motion(TREE.points), dtype=torch.float32)
    start = AffineTransform(np.eye(3), [0.0, 1.0, 0.0])
    whole = fit_density(moving, fixed, start=start, options=FAST)
    fit = DensityFit(moving, fixed, start=start, options=FAST)
    with pytest.raises(InputError, match="no level"):
        fit.transform()
    np.testing.assert_allclose(fit.moved().numpy(), moving.numpy() + [0.0, 1.0, 0.0], atol=1e-5)
    log: list[dict] = []
    fit.run(1, log=log)
    assert fit.levels_done == 1 and [lvl["sigma_mm"] for lvl in log] == [8.0]
    after_one = fit.moved().numpy()
    np.testing.assert_allclose(after_one, fit.transform().transform_points(moving.numpy().astype(np.float64)),
                               atol=1e-3)
    fit.run(log=log).run(5, log=log)
    assert fit.levels_done == 2 and [lvl["sigma_mm"] for lvl in log] == [8.0, 4.0]
    check = moving.numpy()[::7].astype(np.float64)
    np.testing.assert_allclose(fit.transform().transform_points(check), whole.transform_points(check), atol=1e-4)
    assert np.abs(fit.moved().numpy() - after_one).max() > 0.1  # the second level moved points


def test_density_transform_through_an_itk_field_read_by_simpleitk(tmp_path):
    """The written field maps phi(x) back to x in SimpleITK (resampling convention): sign and axes are right."""
    grid = Grid(np.array([-50.0, -50.0, -50.0]), np.array([50.0, 50.0, 50.0]), 5.0)
    nodes = grid.nodes(torch.float64, torch.device("cpu"))
    shift = torch.tensor([3.0, -2.0, 5.0], dtype=torch.float64)
    u = (shift[:, None, None, None] * torch.exp(-(nodes**2).sum(-1) / (2 * 30.0**2))).float()
    phi = GridTransform(None, u, grid)
    x = np.array([[0.0, 0.0, 0.0], [10.0, -5.0, 8.0], [-20.0, 15.0, -3.0]])
    y = phi.transform_points(x)
    assert np.allclose(y[0], x[0] + shift.numpy(), atol=1e-4)  # the bump's centre moves by +shift
    geometry = bounding_geometry(np.concatenate([x, y]), 2.0, margin=20.0)
    io.write_transform(tmp_path / "t.h5", displacement_field(phi, geometry))
    itk = sitk.ReadTransform(str(tmp_path / "t.h5"))
    back = np.array([itk.TransformPoint(tuple(float(c) for c in p)) for p in y])
    assert np.abs(back - x).max() < 0.1


def test_density_method_registers_and_reports():
    """``register(..., "density")`` on a small breathing-like pair: error falls, stages timed, transform composed
    (affine pre-alignment, density field, then the corrections when asked for; none by default)."""
    rng = np.random.default_rng(1)
    pts = TREE.points
    centre = pts.mean(0)
    motion = lambda p: bump(1.03 * (p - centre) + centre + np.array([2.0, -3.0, 4.0]), centre,  # noqa: E731
                            np.array([0.0, -5.0, -8.0]), 50.0)
    moving = VesselCloud(pts[rng.choice(len(pts), 4000, replace=False)], radius=None)
    fixed = VesselCloud(motion(pts[rng.choice(len(pts), 4000, replace=False)]))
    density = DensityMethodOptions(**dataclasses.asdict(FAST) | {"levels": FAST.levels}, **CORRECTIONS)
    options = RegistrationOptions(density=density, prealign_points=2000)
    result = register(moving, fixed, "density", options)
    check = pts[rng.choice(len(pts), 200, replace=False)]
    before = np.linalg.norm(check - motion(check), axis=1).mean()
    after = np.linalg.norm(result.transform.transform_points(check) - motion(check), axis=1).mean()
    assert before > 5.0 and after < 1.5
    assert {"prealign matching", "density", "matching", "fit"} <= set(result.timings_s)
    assert any(m["stage"].startswith("density sigma") for m in result.matchings)
    assert result.options.describe()["density"]["levels"][0]["sigma"] == 8.0
    # after the density field: the post-processing pass, then one spline pass per density.spline_reaches entry,
    # every correction an exponential of a sampled field (a GridTransform with its own inverse)
    stages = [m["stage"] for m in result.matchings]
    assert stages[-3:] == ["smoothing 1", "spline 1", "spline 2"]
    factors = result.transform.transforms
    assert [type(f).__name__ for f in factors[-3:]] == ["GridTransform"] * 3
    back = result.transform.inverse_points(result.transform.transform_points(check))
    assert np.abs(back - check).max() < 0.05
    fewer = register(moving, fixed, "density",
                     dataclasses.replace(options, density=dataclasses.replace(density, spline_reaches=())))
    assert [m["stage"] for m in fewer.matchings][-1] == "smoothing 1"
    assert len(fewer.transform.transforms) == len(factors) - 2
    # the default (DensityMethodOptions' smoothing_passes = 0, spline_reaches = ()): the density fit ends phi
    alone = register(moving, fixed, "density", dataclasses.replace(options, density=dataclasses.replace(
        density, smoothing_passes=DensityMethodOptions().smoothing_passes,
        spline_reaches=DensityMethodOptions().spline_reaches)))
    assert (DensityMethodOptions().smoothing_passes, DensityMethodOptions().spline_reaches) == (0, ())
    assert [m["stage"] for m in alone.matchings][-1].startswith("density sigma")
    assert isinstance(alone.transform, GridTransform)  # exp(v) o A, the fit's own map
    assert np.linalg.norm(alone.transform.transform_points(check) - motion(check), axis=1).mean() < 1.5


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"alpha": torch.ones(5)}, "alpha: expected 10 weights"),
    ({"beta": torch.tensor([1.0] * 11 + [float("nan")])}, "beta: weights must be finite"),
])
def test_fit_density_refuses_bad_masses(kwargs, message):
    x, y = torch.rand(10, 3) * 50, torch.rand(12, 3) * 50
    with pytest.raises(ValueError, match=message):
        fit_density(x, y, options=FAST, **kwargs)


@pytest.mark.parametrize(("make", "message"), [
    (lambda: DensityOptions(levels=()), "at least one level"),
    (lambda: DensityOptions(loss="l3"), "density loss"),
    (lambda: DensityLevel(0.0, 4.0, 8.0, 10), "density level sigma"),
    (lambda: DensityLevel(4.0, 4.0, 8.0, 0), "density level steps"),
    (lambda: RegistrationOptions(density=DensityMethodOptions(smoothing_passes=-1)), "smoothing_passes"),
])
def test_density_options_refuse_bad_values(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_anisotropic_spline_on_a_subset_of_centres_and_its_sampled_stand_in():
    """The post-processing spline on 1/4 of the matched points, and its sampled stand-in (what the density method
    stores): both reproduce a smooth matching on the tree within a fraction of a mm."""
    from RobotSlicer.Logic.transforms import SampledTransform, fit_anisotropic_spline

    x = TREE.points
    c = x.mean(0)
    v = 3.0 * np.stack([np.sin((x[:, 0] - c[0]) / 30), np.cos((x[:, 1] - c[1]) / 40),
                        np.sin((x[:, 2] - c[2]) / 25)], axis=1)
    full = fit_anisotropic_spline(x, v)
    sub = fit_anisotropic_spline(x, v, n_centres=len(x) // 4)
    assert sub.centers.shape[0] == len(x) // 4
    stand_in = sub.sampled()
    assert isinstance(stand_in, SampledTransform)
    q = x[np.random.default_rng(0).choice(len(x), 500, replace=False)]
    exact = full.transform_points(q)
    for approx in (sub.transform_points(q), stand_in.transform_points(q)):
        err = np.linalg.norm(approx - exact, axis=1)
        assert np.median(err) < 0.15 and np.percentile(err, 95) < 0.4
    with pytest.raises(ValueError, match="n_centres"):
        fit_anisotropic_spline(x, v, n_centres=0)


def test_as_velocity_is_a_diffeomorphic_stand_in_for_a_small_correction():
    """exp(u) of a small smooth correction equals id + u to first order, and its stored inverse undoes it."""
    grid = Grid(np.zeros(3), np.full(3, 60.0), 3.0)
    truth = GridTransform(None, torch.zeros(3, *grid.shape), grid)
    nodes = grid.nodes(torch.float64, torch.device("cpu"))
    truth.displacement = (0.5 * torch.sin(nodes / 15.0)).permute(3, 0, 1, 2).float()
    stand_in = as_velocity(truth, np.zeros(3), np.full(3, 60.0), spacing=3.0)
    x = torch.rand(200, 3, dtype=torch.float64) * 40 + 10
    assert (stand_in.transform_points(x) - truth.transform_points(x)).norm(dim=1).max() < 0.05
    assert (stand_in.inverse_points(stand_in.transform_points(x)) - x).norm(dim=1).max() < 0.05


def test_zero_displacement_prior_fades_the_correction_between_distant_vessels():
    """Two vessels 30 mm apart matched 5 mm towards each other, a third still one 40 mm away: the plain
    Nadaraya--Watson stand-in keeps +5 mm 12 mm from the first vessel and drops from +5 to -5 mm within a few mm
    halfway between the two (the exponential of the post-processing barely stays unfolded); with the prior the
    correction fades to zero away from the vessels, compresses far less, and keeps the displacement on them."""
    from RobotSlicer.Logic.transforms import fit_anisotropic_spline

    t = np.linspace(-40.0, 40.0, 161)
    a = np.stack([np.zeros_like(t), np.zeros_like(t), t], axis=1)
    x = np.concatenate([a, a + [30.0, 0.0, 0.0], a - [40.0, 0.0, 0.0]])
    v = np.select([x[:, :1] < -20.0, x[:, :1] < 15.0], [0.0, 1.0], -1.0) * np.array([5.0, 0.0, 0.0])
    spline = fit_anisotropic_spline(x, v, n_windows=100)
    line = torch.as_tensor(np.stack([np.linspace(-20, 50, 701), np.zeros(701), np.zeros(701)], axis=1))
    region = np.concatenate([x, x + [0, 10, 0], x - [0, 10, 0]])
    result = {}
    for prior in (0.0, 0.03):
        stand_in = spline.sampled(prior=prior)
        u = (stand_in.transform_points(line) - line)[:, 0].numpy()
        moving = v[:, 0] != 0
        on_vessels = (stand_in.transform_points(x[moving]) - x[moving])[:, 0] * np.sign(v[moving, 0])
        q = quality(as_velocity(stand_in, x.min(0) - 10, x.max(0) + 10), region, spacing=2.0, margin=10)
        result[prior] = (np.gradient(u[200:], 0.1).min(), u[80], on_vessels.min(), q["jacobian_min"])
    (slope0, far0, on0, jac0), (slope, far, on, jac) = result[0.0], result[0.03]
    assert far0 > 4.9 and abs(far) < 0.25  # 12 mm from the first vessel, 28 mm from the still one
    assert slope0 < -5.0 and slope > -2.0
    assert on0 > 4.99 and on > 4.5
    assert jac0 < 0.15 and jac > 0.35
    with pytest.raises(ValueError, match="prior"):
        spline.sampled(prior=-1.0)


def test_sample_in_thread_batches_equals_one_batch(monkeypatch):
    """The points split into one batch per thread give the values and gradients of a single batch."""
    from RobotSlicer.Logic.transforms import grids

    grid = Grid(np.zeros(3), np.array([60.0, 50.0, 70.0]), 5.0)
    gen = torch.Generator().manual_seed(0)
    field = torch.randn(3, *grid.shape, generator=gen, requires_grad=True)
    points = (torch.rand(1001, 3, generator=gen) * torch.tensor([70.0, 60.0, 80.0]) - 5.0).requires_grad_()
    results = []
    for batch_points, threads in ((10**9, 1), (300, 3)):
        monkeypatch.setattr(grids, "SAMPLE_BATCH_POINTS", batch_points)
        monkeypatch.setattr(torch, "get_num_threads", lambda threads=threads: threads)
        field.grad = points.grad = None
        values = sample(field, grid, points)
        (values * torch.tensor([1.0, -2.0, 3.0])).sum().backward()
        results.append((values.detach(), field.grad.clone(), points.grad.clone()))
    for one, split in zip(*results, strict=True):
        assert torch.allclose(one, split, atol=1e-5)
