"""Vessel particles from CT, checked against synthetic phantoms whose centerlines and radii are known."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy import ndimage as ndi
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from RobotSlicer.Logic import io
from RobotSlicer.Logic.app.cli import main as cli_main
from RobotSlicer.Logic.particles import (
    LEFT_LUNG,
    RIGHT_LUNG,
    ParticleParameters,
    extract_particles,
    radius_from_scale,
    segment_lungs,
)
from RobotSlicer.Logic.particles import extract as extract_module
from RobotSlicer.Logic.particles.scores import centerline_scores
from RobotSlicer.Logic.synthetic import LungPair, VolumeGrid, grow_tree, render_ct
from RobotSlicer.Logic.synthetic.phantom import add_noise

LUNGS = LungPair.default(0.6)
TREE = grow_tree(LUNGS, hilum_radius=4.2, terminal_radius=0.5, seed=3)
SPACINGS = {"isotropic": (0.8, 0.8, 0.8), "dirlab": (0.625, 0.625, 2.5)}


def right_lung_phantom(spacing: tuple[float, float, float]) -> tuple[io.Volume, np.ndarray]:
    """CT (int16 HU, noise 20 HU) and lung mask of the right lung of :data:`TREE`, on a grid around it."""
    low, high = LUNGS.right.bounds()
    low, high = low - 15.0, high + 15.0
    size = tuple(int(np.ceil((b - a) / s)) + 1 for a, b, s in zip(low, high, spacing, strict=True))
    grid = VolumeGrid(size, spacing, tuple(low))
    phantom = render_ct(TREE, LUNGS, grid, seed=1)
    ct = add_noise(phantom.hu, 20.0, np.random.default_rng(2))
    return io.Volume(ct, io.ImageGeometry(grid.size, grid.spacing, grid.origin)), phantom.mask


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("particle-cache")


@pytest.fixture(scope="module", params=list(SPACINGS))
def extracted(request, cache):
    ct, mask = right_lung_phantom(SPACINGS[request.param])
    return request.param, ct, mask, extract_particles(ct, mask, cache_dir=cache)


def test_centerlines_and_radii_match_the_phantom(extracted):
    """Precision / recall within 1 mm and radius error for vessels of radius >= 1 mm, both spacings."""
    name, ct, mask, cloud = extracted
    truth, branch = TREE.sample(0.2)
    scores = centerline_scores(cloud, truth, TREE.radius[branch], mask, ct.geometry)
    print(f"{name}: {scores}")
    assert scores.particles > 300 and scores.centerline_points > 1000
    assert scores.precision >= 0.9
    assert scores.recall >= 0.8
    assert scores.radius_error <= 0.3


def test_particles_lie_inside_the_lung_mask_with_cip_arrays(extracted):
    _, ct, mask, cloud = extracted
    index = np.rint(ct.geometry.world_to_index(cloud.points)).astype(np.int64)[:, ::-1]
    assert np.all(mask[tuple(index.T)] > 0)
    direction = cloud.arrays["hevec0"]
    assert direction.shape == (len(cloud), 3)
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 1.0, atol=1e-4)
    assert np.all((cloud.arrays["val"] > 0) & (cloud.arrays["val"] <= 1))
    assert np.all(cloud.arrays["h0"] >= cloud.arrays["h1"]) and np.all(cloud.arrays["h1"] >= cloud.arrays["h2"])
    assert set(np.unique(cloud.arrays["lung"])) == {0.0}  # the right lung
    # hevec0 runs along the vessel: compare with the direction of the nearest true branch
    truth, branch = TREE.sample(0.2)
    dist, nearest = cKDTree(truth).query(cloud.points)
    axis = (TREE.end - TREE.start)[branch[nearest]]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    close = (dist < 0.5) & (cloud.radius >= 1.0)
    assert np.median(np.abs((axis[close] * direction[close]).sum(1))) > 0.95


def test_flipped_slice_order_gives_the_same_world_particles(extracted, tmp_path):
    """The same anatomy stored head-to-feet (direction diag(1, 1, -1)) gives the same LPS points and directions."""
    name, ct, mask, cloud = extracted
    if name != "dirlab":
        pytest.skip("one spacing is enough")
    g = ct.geometry
    top = g.index_to_world(np.array([[0.0, 0.0, g.size[2] - 1.0]]))[0]
    flipped = io.ImageGeometry(g.size, g.spacing, tuple(top), (1, 0, 0, 0, 1, 0, 0, 0, -1))
    other = extract_particles(io.Volume(ct.array[::-1].copy(), flipped), mask[::-1].copy(), cache_dir=None)
    dist, nearest = cKDTree(other.points).query(cloud.points)
    assert abs(len(other) - len(cloud)) <= 0.02 * len(cloud)
    assert np.median(dist) < 0.05
    dot = np.abs((other.arrays["hevec0"][nearest] * cloud.arrays["hevec0"]).sum(1))
    assert np.median(dot) > 0.999


def test_cache_hit_does_not_recompute(extracted, cache, monkeypatch):
    _, ct, mask, cloud = extracted
    assert len(list(cache.glob("*.npz"))) >= 1

    def fail(*args, **kwargs):
        raise AssertionError("recomputed despite the cache")

    monkeypatch.setattr(extract_module, "_extract", fail)
    again = extract_particles(ct, mask, cache_dir=cache)
    np.testing.assert_allclose(again.points, cloud.points)
    np.testing.assert_allclose(again.radius, cloud.radius)
    np.testing.assert_allclose(again.arrays["hevec0"], cloud.arrays["hevec0"])
    with pytest.raises(AssertionError, match="recomputed"):  # other parameters, other key
        extract_particles(ct, mask, ParticleParameters(spacing_mm=2.0), cache_dir=cache)
    changed = io.Volume(ct.array.copy(), ct.geometry)
    changed.array[0, 0, 0] += 1
    with pytest.raises(AssertionError, match="recomputed"):  # other content, other key
        extract_particles(changed, mask, cache_dir=cache)


def test_resampling_to_a_count_and_cli(extracted, cache, tmp_path):
    name, ct, mask, cloud = extracted
    if name != "dirlab":
        pytest.skip("one spacing is enough")
    target = len(cloud) // 3
    fewer = extract_particles(ct, mask, ParticleParameters(spacing_mm=None, count=target), cache_dir=None)
    assert abs(len(fewer) - target) <= 0.05 * target
    assert fewer.weights.sum() == pytest.approx(cloud.weights.sum(), rel=1e-6)  # mass = radius x length, kept
    io.write_volume(tmp_path / "ct.nrrd", ct)
    io.write_volume(tmp_path / "mask.nrrd", io.Volume(mask, ct.geometry))
    out = tmp_path / "particles.vtk"
    code = cli_main(["extract", str(tmp_path / "ct.nrrd"), "--mask", str(tmp_path / "mask.nrrd"), "--out", str(out),
                     "--cache-dir", str(cache)])
    assert code == 0
    assert "SPACE=LPS" in out.read_bytes()[:300].decode(errors="replace")
    read = io.read_cloud(out)
    np.testing.assert_allclose(read.points, cloud.points, atol=1e-4)
    np.testing.assert_allclose(read.radius, cloud.radius, atol=1e-6)
    assert read.arrays["hevec0"].shape == (len(cloud), 3)


def test_cli_bad_input_exits_2_without_output(tmp_path, capsys):
    flat = io.Volume(np.random.default_rng(0).uniform(0, 1, (8, 8, 8)).astype(np.float32),
                     io.ImageGeometry((8, 8, 8), (1, 1, 1), (0, 0, 0)))
    io.write_volume(tmp_path / "flat.nrrd", flat)
    out = tmp_path / "p.vtk"
    assert cli_main(["extract", str(tmp_path / "flat.nrrd"), "--out", str(out), "--no-cache"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ct:" in err[0] and "Hounsfield" in err[0]
    assert cli_main(["extract", str(tmp_path / "missing.nrrd"), "--out", str(out)]) == 2
    assert cli_main(["extract", str(tmp_path / "flat.nrrd"), "--out", str(out), "--count", "0"]) == 2
    assert not out.exists()


def block_ct(shape=(40, 40, 40), spacing=2.0) -> io.Volume:
    """Air around a soft-tissue box around a parenchyma box (HU, noise 20 HU): a lung without vessels."""
    rng = np.random.default_rng(0)
    hu = np.full(shape, -1000.0, dtype=np.float32)
    hu[3:-3, 3:-3, 3:-3] = 40.0
    hu[8:-8, 8:-8, 8:-8] = -850.0
    hu += 20.0 * rng.standard_normal(shape).astype(np.float32)
    return io.Volume(hu.astype(np.int16), io.ImageGeometry(shape[::-1], (spacing,) * 3, (0.0, 0.0, 0.0)))


def test_bad_input_names_the_argument(caplog):
    ct = block_ct()
    with pytest.raises(ValueError, match=r"^ct: expected a Volume"):
        extract_particles(ct.array, cache_dir=None)
    slice_2d = io.Volume(ct.array[:1], io.ImageGeometry((40, 40, 1), (2.0, 2.0, 2.0), (0, 0, 0)))
    with pytest.raises(ValueError, match=r"^ct: expected a 3D volume"):
        extract_particles(slice_2d, cache_dir=None)
    unit = io.Volume((ct.array.astype(np.float32) + 1000) / 1100, ct.geometry)  # intensities in [0, 1]
    with pytest.raises(ValueError, match=r"^ct: intensities span .* not a CT in Hounsfield units"):
        extract_particles(unit, cache_dir=None)
    with pytest.raises(ValueError, match=r"^mask: the lung mask is empty"):
        extract_particles(ct, np.zeros(ct.array.shape, np.uint8), cache_dir=None)
    with pytest.raises(ValueError, match=r"^mask: shape"):
        extract_particles(ct, np.ones((40, 40, 39), np.uint8), cache_dir=None)
    shifted = io.ImageGeometry(ct.geometry.size, ct.geometry.spacing, (5.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"^mask: its geometry .* does not match"):
        extract_particles(ct, io.Volume(np.ones(ct.array.shape, np.uint8), shifted), cache_dir=None)
    with pytest.raises(ValueError, match=r"^spacing_mm, count"):
        ParticleParameters(spacing_mm=1.0, count=10)
    with pytest.raises(ValueError, match=r"^ct: no lung found"):
        extract_particles(io.Volume(np.full((20, 20, 20), 40, np.int16) - (np.arange(20) == 0) * 1040,
                                    io.ImageGeometry((20, 20, 20), (1.0,) * 3, (0, 0, 0))), cache_dir=None)
    with caplog.at_level(logging.WARNING, logger="RobotSlicer.Logic.particles"):
        empty = extract_particles(ct, cache_dir=None)
    assert len(empty) == 0 and empty.points.shape == (0, 3)
    assert "no vessel found" in caplog.text


def test_lung_segmentation_left_right_exterior_and_trachea():
    """Two-lung phantom with a trachea and main bronchi joining both lungs: labels by side (LPS +x is the patient's
    left), airways and body exterior out."""
    grid = VolumeGrid.centered((110, 80, 70), (1.6, 1.6, 2.5))
    phantom = render_ct(TREE, LUNGS, grid, seed=1)
    hu = phantom.hu.copy()
    x, y, z = grid.axis(0)[None, None, :], grid.axis(1)[None, :, None], grid.axis(2)[:, None, None]
    carina = np.array([0.0, 10.0, LUNGS.right.hilum[2] + 12.0])
    airway = (np.hypot(x, y - carina[1]) <= 7.0) & (z >= carina[2])  # a 14 mm trachea down the mediastinum
    for lung in LUNGS.lungs:  # main bronchi (4 mm radius) from the carina to 5 mm past the hilum
        end = np.asarray(lung.hilum) + 5.0 * np.sign(lung.hilum[0]) * np.array([1.0, 0.0, 0.0])
        axis = (end - carina) / np.linalg.norm(end - carina)
        rel = np.stack(np.broadcast_arrays(x - carina[0], y - carina[1], z - carina[2]), axis=-1)
        t = np.clip(rel @ axis, 0.0, np.linalg.norm(end - carina))
        airway |= np.linalg.norm(rel - t[..., None] * axis, axis=-1) <= 4.0
    airway = np.broadcast_to(airway, hu.shape)
    hu[airway] = -1000.0
    air = ndi.label(add_noise(hu, 0.0, np.random.default_rng(0)) < -400)[0]
    assert np.unique(air[(phantom.mask > 0) & (air > 0)]).size == 1  # the airways join the two lungs
    ct = add_noise(hu, 20.0, np.random.default_rng(0))
    labels = segment_lungs(ct, io.ImageGeometry(grid.size, grid.spacing, grid.origin))
    assert np.mean(labels[airway & (phantom.mask == 0)] > 0) < 0.01
    for lung, value in ((LUNGS.right, RIGHT_LUNG), (LUNGS.left, LEFT_LUNG)):
        truth = phantom.mask.astype(bool) & np.broadcast_to((x < 0) if value == RIGHT_LUNG else (x > 0), hu.shape)
        found = labels == value
        dice = 2 * (truth & found).sum() / (truth.sum() + found.sum())
        assert dice > 0.95, (lung, dice)
    assert not labels[:, :, 0].any() and not labels[:, 0, :].any()  # the body exterior


def test_radius_from_scale_inverts_the_disk_response():
    """Numerical maximum of the normalised disk response s |d_xx (G_{s+p} * D_r)(0)| over s gives back r."""
    def negative_response(log_s, r, p):
        s = np.exp(log_s)
        e = s + p
        return -s * r**2 / (2 * e**2) * np.exp(-(r**2) / (2 * e))

    for r, p in ((0.8, 0.28), (1.0, 0.77), (2.5, 0.28), (6.0, 0.5)):
        best = minimize_scalar(negative_response, bounds=(np.log(1e-3), np.log(100.0)), args=(r, p), method="bounded",
                               options={"xatol": 1e-10})
        assert radius_from_scale(np.exp(best.x), p) == pytest.approx(r, rel=1e-4)
    # without blur the classical r = sqrt(2) sigma
    assert radius_from_scale(2.0**2, 0.0) == pytest.approx(2.0 * np.sqrt(2.0))


def test_shared_pass_derivatives_equal_scipy_gaussian_derivatives():
    """The shared separable passes give scipy's n-D Gaussian derivatives, scale-normalised per axis (sigma_a^n)."""
    from RobotSlicer.Logic.particles.vesselness import HESSIAN_PAIRS, gaussian_derivatives

    image = ndi.gaussian_filter(np.random.default_rng(0).standard_normal((20, 30, 40)).astype(np.float32), 2.0)
    spacing, sigma = np.array([2.5, 0.625, 0.625]), np.array([2.0, 1.0, 1.0])
    voxels = sigma / spacing
    gradient, hessian = gaussian_derivatives(image, sigma, spacing)
    orders = [np.bincount([a], minlength=3) for a in range(3)] + [np.bincount(pair, minlength=3)
                                                                  for pair in HESSIAN_PAIRS]
    for mine, order in zip(gradient + hessian, orders, strict=True):
        reference = ndi.gaussian_filter(image, voxels, order=list(order), truncate=4.0, mode="nearest")
        np.testing.assert_allclose(mine, reference * np.prod(voxels**order), atol=1e-5 * np.abs(reference).max())


def test_a_given_mask_keeps_its_small_pieces():
    """Every voxel of a given mask keeps a lung label (the nearest lung's); segmentation drops small pockets."""
    from RobotSlicer.Logic.particles.lungmask import left_right_labels

    mask = np.zeros((20, 30, 40), dtype=bool)
    mask[5:15, 5:25, 3:15] = True  # right lung (low x)
    mask[5:15, 5:25, 25:37] = True  # left lung
    mask[1:3, 1:3, 35:38] = True  # a small separate piece next to the left lung
    geometry = io.ImageGeometry((40, 30, 20), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    labels = left_right_labels(mask, geometry, keep_all=True)
    assert np.all(labels[mask] > 0) and np.all(labels[1:3, 1:3, 35:38] == LEFT_LUNG)
    assert np.all(labels[5:15, 5:25, 3:15] == RIGHT_LUNG)
    assert not left_right_labels(mask, geometry)[1:3, 1:3, 35:38].any()


def test_airway_walls_give_no_particles_vessels_do():
    """A lung block with a vessel (r 1.5 mm) and an airway (lumen 2.5 mm, wall 1 mm), both along x."""
    spacing = 0.6
    n = 64
    axis = (np.arange(n) - (n - 1) / 2) * spacing
    z, y = axis[:, None, None], axis[None, :, None]
    hu = np.full((n, n, n), -850.0, dtype=np.float32)
    hu[np.broadcast_to(np.hypot(y + 7.0, z) <= 1.5, hu.shape)] = 40.0  # vessel at y = -7 mm
    ring = np.hypot(y - 7.0, z)
    hu[np.broadcast_to(ring <= 3.5, hu.shape)] = 40.0  # airway at y = +7 mm: wall
    hu[np.broadcast_to(ring <= 2.5, hu.shape)] = -1000.0  # lumen
    hu = ndi.gaussian_filter(hu, 0.5 / spacing) + 20.0 * np.random.default_rng(0).standard_normal(hu.shape)
    geometry = io.ImageGeometry((n, n, n), (spacing,) * 3, (0.0, 0.0, 0.0))
    mask = np.zeros(hu.shape, dtype=np.uint8)
    mask[:, 3:-3, 3:-3] = 1  # the block's lung: vessel and airway run through it along x
    cloud = extract_particles(io.Volume(hu.astype(np.int16), geometry), mask, cache_dir=None)
    centre = (n - 1) / 2 * spacing
    off_vessel = np.hypot(cloud.points[:, 1] - (centre - 7.0), cloud.points[:, 2] - centre)
    off_airway = np.hypot(cloud.points[:, 1] - (centre + 7.0), cloud.points[:, 2] - centre)
    on_vessel = off_vessel <= 1.0
    assert on_vessel.sum() >= 0.8 * (n * spacing - 10.0)  # about one particle per mm along the vessel
    assert np.median(np.abs(cloud.radius[on_vessel] - 1.5)) <= 0.3
    assert not np.any(off_airway <= 5.0)
