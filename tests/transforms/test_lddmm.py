"""LDDMM shooting, inverses of transform chains, transfer to fields / volumes, vessel-preserving smoothing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
import torch
from scipy.spatial import cKDTree

from RobotSlicer.Logic import io
from RobotSlicer.Logic.app.cli import main
from RobotSlicer.Logic.kernels import LUNG_KERNEL, MultiGaussianKernel
from RobotSlicer.Logic.ot.matching import RobotMatching
from RobotSlicer.Logic.outputs.transfer import (
    bounding_geometry,
    displacement_field,
    folded_fraction,
    jacobian_determinant,
    jacobian_volume,
    quality,
    quality_and_jacobian,
    warp_volume,
)
from RobotSlicer.Logic.registration import LddmmOptions, RegistrationOptions, register
from RobotSlicer.Logic.synthetic.breathing import BreathingMotion, BreathingTransform
from RobotSlicer.Logic.synthetic.toy import cube_points, sphere_points
from RobotSlicer.Logic.transforms import AffineTransform, Transform, fit_spline
from RobotSlicer.Logic.transforms.lddmm import (
    Integrator,
    LddmmFitOptions,
    LddmmTransform,
    fit_lddmm,
    hamiltonian,
    initial_momentum,
    shoot,
)
from RobotSlicer.Logic.transforms.lddmm import _momentum_force as momentum_force
from RobotSlicer.Logic.transforms.lddmm import _split_on_controls as split_on_controls

#: A lung-scale breathing motion (mm, LPS): 20 mm diaphragm descent, 6 mm anterior and 4 mm lateral expansion.
MOTION = BreathingMotion(diaphragm_mm=20.0, anterior_mm=6.0, lateral_mm=4.0, z_base=-60.0, z_apex=60.0,
                         y_center=0.0, y_post=60.0, ap_depth=120.0, x_medial=20.0, x_lateral=70.0)


def lung_points(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform([-60, -50, -60], [60, 50, 60], size=(n, 3))


@pytest.fixture(scope="module")
def lung_lddmm() -> LddmmTransform:
    """An LDDMM whose control-point velocities follow the breathing displacement (about 10-20 mm)."""
    q = torch.as_tensor(lung_points(250, 0), dtype=torch.float32)
    v = torch.as_tensor(MOTION.apply(q.double().numpy()) - q.double().numpy(), dtype=torch.float32)
    return LddmmTransform(q, initial_momentum(q, v, LUNG_KERNEL, "torch"), integrator=Integrator("rk4", 10),
                          backend="torch")


# ------------------------------------------------------------------------------------------ shooting
def test_momentum_force_is_minus_the_hamiltonian_gradient():
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(80, 3, generator=g, dtype=torch.float64) * 30).requires_grad_(True)
    p = torch.randn(80, 3, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad(hamiltonian(q, p, LUNG_KERNEL, "torch"), q)
    torch.testing.assert_close(momentum_force(q.detach(), p, LUNG_KERNEL, "torch"), -grad, rtol=1e-10, atol=1e-12)


def test_integrators_agree_and_conserve_the_hamiltonian(lung_lddmm):
    q, p = lung_lddmm.control_points.double()[:80], lung_lddmm.momentum.double()[:80]
    x = torch.as_tensor(lung_points(200, 1))
    results = {m: shoot(q, p, x, integrator=Integrator(m, s), backend="torch")
               for m, s in (("euler", 400), ("rk4", 10), ("dopri5", 10))}
    moved = float((results["rk4"][2] - x).norm(dim=1).max())
    assert moved > 5.0  # a real deformation
    assert float((results["dopri5"][2] - results["rk4"][2]).norm(dim=1).max()) < 1e-3
    assert float((results["euler"][2] - results["rk4"][2]).norm(dim=1).max()) < 0.02 * moved
    h0 = float(hamiltonian(q, p, LUNG_KERNEL, "torch"))
    assert float(hamiltonian(*results["rk4"][:2], LUNG_KERNEL, "torch")) == pytest.approx(h0, rel=1e-6)


def test_default_fit_integrator_is_fourth_order_and_close_to_a_fine_reference(lung_lddmm):
    """RK4's end-point error falls as steps^-4 (halving the step: about 16x smaller), and the fit's default
    integrator (LddmmFitOptions) carries points within 0.1 mm of 40 RK4 steps on a lung-scale geodesic, doubled
    in strength (displacements up to about 30 mm): far below the 1 mm blur of the matchings it is fitted to."""
    q, p = lung_lddmm.control_points.double(), lung_lddmm.momentum.double() * 2.0
    x = torch.as_tensor(lung_points(500, 2))
    reference = shoot(q, p, x, integrator=Integrator("rk4", 40), backend="torch")[2]
    assert float((reference - x).norm(dim=1).max()) > 25.0

    def error(steps: int) -> float:
        return float((shoot(q, p, x, integrator=Integrator("rk4", steps), backend="torch")[2] - reference)
                     .norm(dim=1).max())

    default = LddmmFitOptions().integrator
    assert default.method == "rk4"
    assert error(default.steps) < 0.1
    assert error(4) / error(8) > 10.0


def test_gradients_flow_through_shooting():
    g = torch.Generator().manual_seed(2)
    q = torch.rand(20, 3, generator=g, dtype=torch.float64) * 20
    p = (torch.randn(20, 3, generator=g, dtype=torch.float64) * 2).requires_grad_(True)
    x = torch.rand(30, 3, generator=g, dtype=torch.float64) * 20

    def loss(mom: torch.Tensor, method: str = "rk4") -> torch.Tensor:
        return (shoot(q, mom, x, integrator=Integrator(method, 5), backend="torch")[2] ** 2).sum()

    assert torch.autograd.gradcheck(loss, (p,), eps=1e-6, atol=1e-5)
    (grad,) = torch.autograd.grad(loss(p, "dopri5"), p)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().max()) > 0


# ------------------------------------------------------------------------------------- inverses and Jacobians
def test_lddmm_inverse_consistency_and_positive_jacobian_at_lung_scale(lung_lddmm):
    x = lung_points(1500, 3).astype(np.float32)
    y = lung_lddmm.transform_points(x)
    assert np.percentile(np.linalg.norm(y - x, axis=1), 50) > 3.0
    back = lung_lddmm.inverse_points(y)
    assert np.percentile(np.linalg.norm(back - x, axis=1), 95) <= 0.1
    grid = bounding_geometry(x, spacing=12.0)
    det = jacobian_determinant(lung_lddmm, grid, slab=3)
    assert det.shape == tuple(reversed(grid.size)) and det.min() > 0


def test_jacobian_matches_the_analytic_breathing_jacobian():
    grid = bounding_geometry(lung_points(10, 4), spacing=3.0, margin=30.0)
    det = jacobian_determinant(BreathingTransform(MOTION), grid, slab=5)
    nx, ny, nz = grid.size
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    centres = grid.index_to_world(np.stack([i, j, k], -1).reshape(-1, 3))
    truth = MOTION.jacobian_determinant(centres).reshape(det.shape)
    assert truth.max() > 1.1  # the motion does change volumes
    assert np.abs(det - truth)[1:-1, 1:-1, 1:-1].max() < 0.02


def test_fixed_point_inverse_of_spline_and_chains(lung_lddmm):
    x = lung_points(1500, 5)
    spline = fit_spline(x, MOTION.apply(x) - x)
    affine = AffineTransform(np.diag([1.05, 0.97, 1.02]) + 0.02, [3.0, -2.0, 5.0])
    chain = affine.then(spline).then(lung_lddmm)
    for transform in (spline, chain, affine.then(BreathingTransform(MOTION))):
        y = transform.transform_points(x[:500])
        back, residual = transform.inverse_with_residual(y)
        assert np.percentile(residual, 95) < 1e-3
        assert np.percentile(np.linalg.norm(back - x[:500], axis=1), 95) <= 0.1
    q = quality(chain, x, spacing=15.0)
    assert q["folded_fraction"] == 0.0 and q["jacobian_min"] > 0 and q["inverse_consistency_p95_mm"] <= 0.1


class _Folding(Transform):
    """``phi(x) = x + (a sin(b x_0), 0, 0)``: ``det D phi = 1 + ab cos(b x_0)``, folded where ``cos <= -1/(ab)``."""

    def __init__(self, a: float, b: float) -> None:
        self.a, self.b = a, b

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        out = points.clone()
        out[:, 0] += self.a * torch.sin(self.b * points[:, 0])
        return out


def test_jacobian_volume_file_matches_simpleitk_and_counts_folds(tmp_path):
    grid = io.ImageGeometry((22, 20, 19), (3.0, 3.5, 4.0), (-33.0, -35.0, -38.0))  # 19 slices: two slabs of 16
    phi = AffineTransform(np.diag([1.05, 0.97, 1.1]) + 0.02, [3.0, -2.0, 5.0]).then(BreathingTransform(MOTION))
    path = io.write_volume(tmp_path / "jacobian.nrrd", jacobian_volume(phi, grid))
    image = sitk.ReadImage(str(path))
    assert image.GetPixelID() == sitk.sitkFloat32 and image.GetSize() == grid.size
    np.testing.assert_allclose(image.GetSpacing(), grid.spacing)
    np.testing.assert_allclose(image.GetOrigin(), grid.origin)
    det = sitk.GetArrayFromImage(image)
    # independent reference: SimpleITK's Jacobian determinant of the forward displacement phi(x) - x on the grid
    nx, ny, nz = grid.size
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    centres = grid.index_to_world(np.stack([i, j, k], -1).reshape(-1, 3))
    field = sitk.GetImageFromArray((phi.transform_points(centres) - centres).reshape(nz, ny, nx, 3), isVector=True)
    grid.apply_to(field)
    reference = sitk.GetArrayFromImage(sitk.DisplacementFieldJacobianDeterminant(field))
    assert det.min() > 1.0 and det.max() > 1.3  # the motion expands the lung
    np.testing.assert_allclose(det[1:-1, 1:-1, 1:-1], reference[1:-1, 1:-1, 1:-1], rtol=1e-4)
    assert folded_fraction(io.read_volume(path)) == 0.0
    # a map folded on a third of every period (ab = 2: cos(b x) <= -1/2), sampled over whole periods
    grid = io.ImageGeometry((120, 3, 3), (0.5, 1.0, 1.0), (0.25, 0.0, 0.0))
    b = 2 * np.pi / 20.0  # a 20 mm period, 6 periods on the grid
    folds = jacobian_volume(_Folding(a=2.0 / b, b=b), grid)
    assert folds.array.dtype == np.float32 and folded_fraction(folds) == pytest.approx(1 / 3, abs=0.02)
    with pytest.raises(ValueError, match="mask"):
        folded_fraction(folds, mask=np.ones((2, 2, 2), bool))


def test_quality_and_jacobian_share_one_map_of_the_quality_grid():
    """quality_and_jacobian: the summary of quality and the volume jacobian_volume writes on the same grid."""
    region = lung_points(300, 7)
    phi = AffineTransform(np.diag([1.05, 0.97, 1.1]), [3.0, -2.0, 5.0]).then(BreathingTransform(MOTION))
    summary, volume = quality_and_jacobian(phi, region, 6.0)
    assert summary == quality(phi, region, 6.0)
    expected = jacobian_volume(phi, bounding_geometry(region, 6.0, margin=0.0))
    assert volume.geometry.size == expected.geometry.size and volume.array.dtype == np.float32
    np.testing.assert_array_equal(volume.array, expected.array)


# -------------------------------------------------------------------------------- field and warped volume
def test_warped_blob_lands_on_the_mapped_landmark(tmp_path):
    moving_grid = io.ImageGeometry((48, 40, 44), (2.5, 2.5, 3.0), (-60.0, -50.0, -66.0))
    landmark = np.array([[12.0, -8.0, -30.0]])
    nx, ny, nz = moving_grid.size
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    centres = moving_grid.index_to_world(np.stack([i, j, k], -1).reshape(-1, 3))
    blob = 1000.0 * np.exp(-((centres - landmark) ** 2).sum(1) / (2 * 3.0**2)) - 1000.0
    moving = io.Volume(blob.reshape(nz, ny, nx).astype(np.float32), moving_grid)
    q = torch.as_tensor(lung_points(100, 6), dtype=torch.float32)
    v = torch.as_tensor(MOTION.apply(q.double().numpy()) - q.double().numpy(), dtype=torch.float32)
    lddmm = LddmmTransform(q, initial_momentum(q, v, LUNG_KERNEL, "torch"), integrator=Integrator("rk4", 4),
                           backend="torch")
    phi = AffineTransform(np.eye(3), [4.0, 0.0, -2.0]).then(lddmm)
    target = phi.transform_points(landmark)[0]

    fixed_grid = io.ImageGeometry((20, 18, 18), (2.0, 2.0, 2.5), (target[0] - 19, target[1] - 17, target[2] - 21))
    field = displacement_field(phi, fixed_grid)
    io.write_transform(tmp_path / "transform.h5", field)
    itk = sitk.ReadTransform(str(tmp_path / "transform.h5"))  # what 3D Slicer and ITK read
    warped = warp_volume(moving, io.read_transform(tmp_path / "transform.h5"), fixed_grid)
    arr = warped.array.astype(np.float64) + 1000.0
    peak = np.array(np.unravel_index(np.argmax(arr), arr.shape))[::-1]
    near = arr * (arr > 0.5 * arr.max())
    kk, jj, ii = np.nonzero(near)
    centroid = fixed_grid.index_to_world((np.stack([ii, jj, kk], 1) * near[kk, jj, ii, None]).sum(0)[None]
                                         / near.sum())[0]
    assert np.linalg.norm(target - landmark[0]) > 8.0
    assert np.linalg.norm(centroid - target) < 2.0  # within a voxel (2 x 2 x 2.5 mm)
    assert np.linalg.norm(fixed_grid.index_to_world(peak[None])[0] - target) < 2.5
    np.testing.assert_allclose(itk.TransformPoint(tuple(target)), landmark[0], atol=0.3)


# -------------------------------------------------------------------------------- paper Fig. fig:reg_regress
def test_toy_sphere_to_cube_lddmm_spline_raw():
    """Reduced sizes for speed (paper: N = 1,922, M = 1,538): 300 sphere points, 296 cube points, 150 controls."""
    x = torch.as_tensor(sphere_points(300) * 0.7)
    y = torch.as_tensor(cube_points(8) * 0.8)
    kernel = MultiGaussianKernel((0.05, 0.2, 0.3), (0.2, 0.3, 0.5))
    match = RobotMatching(blur=0.005, max_iter=300, tol=1e-3).match(x, y)
    spline = fit_spline(x, match.v, match.w, kernel=kernel).transform_points(x).numpy()
    lddmm = fit_lddmm(x.float(), match.v.float(), match.w.float(), n_control=150, kernel=kernel, backend="torch",
                      options=LddmmFitOptions(regularization=0.1, iterations=8)).transform_points(x.float())
    raw = (x + match.v).numpy()
    corners = y.numpy()[np.argsort(-np.abs(y.numpy()).sum(1))[:8]]

    def corner_gap(z: np.ndarray) -> float:
        return float(cKDTree(z).query(corners)[0].mean())

    def tearing(z: np.ndarray) -> float:
        d0, nb = cKDTree(x.numpy()).query(x.numpy(), k=7)
        d1 = np.linalg.norm(z[nb[:, 1:]] - z[:, None], axis=2)
        ratio = d1 / d0[:, 1:]  # neighbour distances after / before: 1 everywhere for a rigid motion
        return float(ratio.std() / ratio.mean())

    gaps = {name: corner_gap(z) for name, z in (("spline", spline), ("lddmm", lddmm.double().numpy()),
                                                   ("raw", raw))}
    assert gaps["raw"] < gaps["lddmm"] < 0.6 * gaps["spline"]
    assert tearing(raw) > tearing(lddmm.double().numpy()) and tearing(raw) > 2 * tearing(spline)


# ------------------------------------------------------------------------------------ pipeline and CLI
def test_points_on_control_points_are_read_off_the_control_trajectory():
    """fit_lddmm shoots only the data points that are no control point: the split puts the points back in order,
    and a point that starts on a control point ends where that control point ends."""
    x = torch.as_tensor(lung_points(60, 3))
    q = x[[5, 17, 40]].clone()
    free, same, back = split_on_controls(x, q)
    assert free.numel() == 57 and same.tolist() == [0, 1, 2]
    torch.testing.assert_close(torch.cat([x[free], q[same]])[back], x, rtol=0, atol=0)
    p = torch.as_tensor(np.random.default_rng(4).normal(size=(3, 3))) * 5.0
    q1, _, x1 = shoot(q, p, x, backend="torch")
    torch.testing.assert_close(x1[[5, 17, 40]], q1, rtol=1e-12, atol=1e-12)


def test_lddmm_fit_with_the_truncated_backend_matches_the_dense_one(vessel_subset):
    """fit_lddmm through the truncated kernel sums (gradients included) lands on the dense fit: same momentum,
    same map at the points (float64, vessel points in mm, breathing-like displacements)."""
    x = torch.as_tensor(vessel_subset[0].points[:800], dtype=torch.float64)
    v = torch.as_tensor(vessel_subset[1].points[:800], dtype=torch.float64) - x
    fits = {b: fit_lddmm(x, v, n_control=120, options=LddmmFitOptions(iterations=4, integrator=Integrator("rk4", 3)),
                         backend=b) for b in ("torch", "truncated")}
    scale = float(fits["torch"].momentum.abs().max())
    np.testing.assert_allclose(fits["truncated"].momentum.numpy(), fits["torch"].momentum.numpy(), rtol=0,
                               atol=1e-6 * scale)
    np.testing.assert_allclose(fits["truncated"].transform_points(x).numpy(),
                               fits["torch"].transform_points(x).numpy(), rtol=0, atol=1e-6)


def test_srobot_lddmm_and_anisotropic_smoothing_on_vessels(vessel_subset):
    """Small sizes for speed (600 matched points, 150 control points); the paper-size comparison is bench/lddmm.py."""
    source, target = vessel_subset
    initial = np.linalg.norm(source.points - target.points, axis=1).mean()
    errors, results = {}, {}
    for name, method, passes in (("lddmm", "srobot-lddmm", 0), ("spline+smoothing", "srobot-spline", 2)):
        options = RegistrationOptions(max_points=600, iterations=2, max_iter=60, smoothing_passes=passes,
                                      lddmm=LddmmOptions(iterations=4, control=150, fit_points=400,
                                                         blur_schedule=(2.0, 1.0)))
        results[name] = register(source, target, method, options)
        warped = results[name].transform.transform_points(source.points)
        errors[name] = float(np.linalg.norm(warped - target.points, axis=1).mean())
    assert errors["lddmm"] < 0.5 * initial and errors["spline+smoothing"] < 0.6 * initial
    kinds = [t["type"] for t in results["spline+smoothing"].transform.parameters()["transforms"]]
    passes = len(results["spline+smoothing"].options.spline_reaches)
    assert kinds == ["affine", *["spline"] * passes, "anisotropic spline", "anisotropic spline"]
    assert [t["type"] for t in results["lddmm"].transform.parameters()["transforms"]] == ["affine", "lddmm"]
    blur = results["lddmm"].options.blur  # coarse to fine: 2 x blur, then blur, then one refit per lddmm.reaches
    reaches = results["lddmm"].options.lddmm.reaches
    assert [m["stage"] for m in results["lddmm"].matchings if m["stage"].startswith("lddmm")] == [
        f"lddmm blur {2 * blur:.3g}", f"lddmm blur {blur:.3g}",
        *[f"lddmm blur {blur:.3g} reach {r:g}" for r in reaches]]


def test_register_cli_writes_field_warped_ct_and_quality(tmp_path, vessel_subset):
    source, target = (cloud.subset(np.arange(600)) for cloud in vessel_subset)
    io.write_cloud(tmp_path / "moving.vtk", source)
    io.write_cloud(tmp_path / "fixed.vtk", target)
    lo, hi = source.points.min(0) - 5, source.points.max(0) + 5
    grid = io.ImageGeometry(tuple(int(n) for n in np.ceil((hi - lo) / 6.0)), (6.0, 6.0, 6.0), tuple(lo))
    ct = io.Volume(np.random.default_rng(0).normal(-800, 50, tuple(reversed(grid.size))).astype(np.int16), grid)
    io.write_volume(tmp_path / "moving_ct.nrrd", ct)
    out = tmp_path / "out"
    rc = main(["register", "--moving", str(tmp_path / "moving.vtk"), "--fixed", str(tmp_path / "fixed.vtk"),
               "--method", "srobot-spline", "--out", str(out), "--field-spacing", "15", "--quality-spacing", "20",
               "--blur", "20",  # about 2x the sampling of 600 points: the matchings converge in a few iterations
               "--warp-image", str(tmp_path / "moving_ct.nrrd")])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    q = report["quality"]
    assert set(q) >= {"jacobian_min", "folded_fraction", "inverse_consistency_p95_mm"}
    # a 3 mm spline on 600 sparse matched points (about 15 mm apart) folds between them: the report must say so,
    # consistently (the fold-free case is test_fixed_point_inverse_of_spline_and_chains)
    assert 0.0 <= q["folded_fraction"] < 1.0 and (q["jacobian_min"] <= 0) == (q["folded_fraction"] > 0)
    assert np.isfinite(q["inverse_consistency_p95_mm"]) and q["inverse_consistency_max_mm"] >= \
        q["inverse_consistency_p95_mm"] >= 0.0
    assert report["displacement_field"]["spacing"] == [15.0, 15.0, 15.0]
    assert q["grid"]["spacing_mm"] == [20.0, 20.0, 20.0]
    field = io.read_transform(out / "transform.h5")
    assert isinstance(field, io.DisplacementField)
    warped = io.read_volume(out / "moving_warped.nrrd")
    assert warped.geometry.size == field.geometry.size and warped.array.dtype == np.int16
    assert main(["register", "--moving", str(tmp_path / "moving.vtk"), "--fixed", str(tmp_path / "fixed.vtk"),
                 "--out", str(tmp_path / "bad"), "--field-spacing", "0"]) == 2
    assert not (tmp_path / "bad").exists()


# ------------------------------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="matrix.*singular"):
        AffineTransform([[1, 0, 0], [0, 1, 0], [1, 1, 0]], [0, 0, 0])
    with pytest.raises(ValueError, match="steps"):
        Integrator("rk4", 0)
    with pytest.raises(ValueError, match="method"):
        Integrator("leapfrog", 10)
    with pytest.raises(ValueError, match="spacing"):
        bounding_geometry(np.zeros((4, 3)), spacing=0.0)
    with pytest.raises(ValueError, match="spacing"):
        io.ImageGeometry((4, 4, 4), (1.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="momentum"):
        LddmmTransform(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="optimizer"):
        LddmmFitOptions(optimizer="sgd")
    with pytest.raises(ValueError, match="reaches"):
        LddmmOptions(reaches=(10.0, -5.0))
    with pytest.raises(ValueError, match="lddmm: expected LddmmOptions"):
        RegistrationOptions(lddmm=Integrator())
    upgraded = RegistrationOptions(lddmm=LddmmFitOptions(iterations=3)).lddmm  # the method's defaults for the rest
    assert isinstance(upgraded, LddmmOptions) and upgraded.iterations == 3 and upgraded.control == 1000
    with pytest.raises(ValueError, match="spline_reaches: expected a non-empty"):
        RegistrationOptions(spline_reaches=())
