"""Synthetic lung data engine: trees, breathing motion, CT phantoms, pairs on disk and the paper's augmentation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813 - the usual name
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from RobotSlicer.Logic import io
from RobotSlicer.Logic.cloud import VesselCloud
from RobotSlicer.Logic.synthetic import augmentation as aug
from RobotSlicer.Logic.synthetic.__main__ import main as synthetic_main
from RobotSlicer.Logic.synthetic.breathing import BreathingMotion, BreathingTransform, warp_volumes
from RobotSlicer.Logic.synthetic.grid import VolumeGrid
from RobotSlicer.Logic.synthetic.pair import make_breathing_pair, write_breathing_pair
from RobotSlicer.Logic.synthetic.phantom import PhantomParameters, lung_mask, render_ct, vessel_fraction
from RobotSlicer.Logic.synthetic.trees import Lung, LungPair, VesselTree, grow_tree, sample_uniform
from RobotSlicer.Logic.transforms import AffineTransform

SMALL_LUNGS = LungPair.default(0.35)
SMALL_TREE = {"hilum_radius": 3.0, "terminal_radius": 0.6}
SMALL_GRID = VolumeGrid.centered((104, 80, 44), (1.0, 1.0, 2.0))


@pytest.fixture(scope="module")
def tree():
    return grow_tree(seed=0)


@pytest.fixture(scope="module")
def small_pair():
    return make_breathing_pair(3, lungs=SMALL_LUNGS, grid=SMALL_GRID, mean_displacement_mm=8.0, n_landmarks=30,
                               tree_options=SMALL_TREE)


def lung_samples(lungs: LungPair, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([sample_uniform(lung, n // 2, rng) for lung in lungs.lungs])


# ------------------------------------------------------------------------------------------------- trees
def test_tree_follows_murray_law_and_fills_the_lungs(tree):
    children = tree.parent >= 0
    cubes = np.zeros(len(tree))
    np.add.at(cubes, tree.parent[children], tree.radius[children] ** 3)
    inner = tree.children_count() > 0
    np.testing.assert_allclose(cubes[inner], tree.radius[inner] ** 3, rtol=1e-9)  # r_p^3 = sum r_c^3
    np.testing.assert_allclose(tree.start[children], tree.end[tree.parent[children]])  # children start at the parent
    np.testing.assert_allclose(tree.radius[~children], 7.0)
    assert 0.4 < np.median(tree.radius[~inner]) < 0.7
    cl = tree.centerline(1.0)
    assert 30_000 < len(cl) < 80_000
    assert LungPair.default().contains(cl.points).all()
    same = np.diff(cl.arrays["branch"]) == 0
    assert np.linalg.norm(np.diff(cl.points, axis=0), axis=1)[same].max() <= 1.0 + 1e-9
    points, branch = tree.bifurcations()
    assert len(points) == inner.sum() and np.allclose(points, tree.end[branch])
    # the tree reaches every part of each lung: no lung sample is far from a vessel
    d, _ = cKDTree(cl.points).query(lung_samples(LungPair.default(), 4000, 9))
    assert np.percentile(d, 99) < 12.0


def test_same_seed_gives_the_same_tree(tree):
    again = grow_tree(seed=0)
    np.testing.assert_array_equal(again.end, tree.end)
    np.testing.assert_array_equal(again.radius, tree.radius)
    other = grow_tree(LungPair.default(0.5), seed=1, **SMALL_TREE)
    assert not np.array_equal(other.end, grow_tree(LungPair.default(0.5), seed=2, **SMALL_TREE).end)


def test_lung_volume_and_mask_match_the_ellipsoid_formula():
    lung = Lung((0.0, 0.0, 0.0), (30.0, 40.0, 50.0), (0.0, 0.0, 0.0), taper=0.0, base=1.0)
    exact = 4.0 / 3.0 * np.pi * 30 * 40 * 50
    assert lung.volume(400_000) == pytest.approx(exact, rel=0.01)
    grid = VolumeGrid.centered((70, 90, 60), (1.0, 1.0, 2.0))
    mask = lung_mask(LungPair(lung, Lung((200.0, 0, 0), (1.0, 1.0, 1.0), (200.0, 0, 0))), grid)
    assert mask.sum() * 2.0 == pytest.approx(exact, rel=0.01)


def test_dirlab_field_of_view_grids_keep_the_extent_and_centre():
    full = VolumeGrid.centered()
    half = VolumeGrid.dirlab_field_of_view((256, 256, 121))
    assert VolumeGrid.dirlab_field_of_view((512, 512, 121)) == full
    assert half.spacing == (1.25, 1.25, 2.5) and half.size == (256, 256, 121)
    for grid in (full, half):  # a voxel centre at +-(n - 1) s / 2: the same 320 x 320 x 302.5 mm box, centred
        np.testing.assert_allclose(np.array(grid.size) * grid.spacing, (320.0, 320.0, 302.5))
        np.testing.assert_allclose(np.array(grid.origin), -(np.array(grid.size) - 1) * grid.spacing / 2)


def test_axis_aligned_geometry_of_a_volume_grid_is_simpleitks():
    """``io.ImageGeometry.axis_aligned(grid)``: the geometry SimpleITK gives the grid's own image, and the voxel
    centres the grid's axes give (LPS, mm)."""
    from RobotSlicer.Logic.io import ImageGeometry

    grid = VolumeGrid((6, 5, 4), (1.25, 1.5, 2.5), (-3.0, 7.5, 20.0))
    geometry = ImageGeometry.axis_aligned(grid)
    assert geometry == ImageGeometry.of(grid.to_sitk(np.zeros(grid.shape, dtype=np.float32)))
    index = np.array([[0, 0, 0], [5, 4, 3], [2, 1, 3]])
    expected = np.stack([grid.axis(k)[index[:, k]] for k in range(3)], axis=1)
    np.testing.assert_allclose(geometry.index_to_world(index), expected)


# --------------------------------------------------------------------------------------------- breathing
def test_breathing_is_invertible_with_positive_jacobian_on_a_dense_grid():
    lungs = LungPair.default()
    motion = BreathingMotion.with_mean_displacement(lungs, 30.0)
    low, high = lungs.bounds()
    grid = VolumeGrid((int((high[0] - low[0]) / 2) + 1, int((high[1] - low[1]) / 2) + 1,
                       int((high[2] - low[2]) / 2) + 1), (2.0, 2.0, 2.0), tuple(low))
    pts = next(grid.slabs(10**9))[1]
    field = motion.apply(pts) - pts  # forward displacement on a 2 mm grid over the lungs
    jac_itk = sitk.GetArrayFromImage(sitk.DisplacementFieldJacobianDeterminant(grid.to_sitk(field)))
    jac = motion.jacobian_determinant(pts)
    assert jac.min() > 0 and jac_itk.min() > 0
    inside = lungs.contains(pts)
    inside[[0, -1]] = inside[:, [0, -1]] = inside[..., [0, -1]] = False  # ITK uses one-sided differences there
    np.testing.assert_allclose(jac_itk[inside], jac[inside], rtol=2e-3)
    x = pts[inside]
    np.testing.assert_allclose(motion.inverse(motion.apply(x)), x, atol=1e-7)
    y = np.random.default_rng(0).uniform(low - 40, high + 40, size=(5000, 3))
    np.testing.assert_allclose(motion.apply(motion.inverse(y)), y, atol=1e-7)


@pytest.mark.parametrize("mean_mm", [10.0, 20.0, 30.0])
def test_breathing_displacement_statistics_and_directions(mean_mm):
    lungs = LungPair.default()
    motion = BreathingMotion.with_mean_displacement(lungs, mean_mm)
    x = lung_samples(lungs, 20_000, seed=42)  # other points than those the amplitude was fitted on
    u = motion.apply(x) - x
    assert np.linalg.norm(u, axis=1).mean() == pytest.approx(mean_mm, rel=0.02)
    mean_abs = np.abs(u).mean(axis=0)
    assert mean_abs[2] > 2 * mean_abs[1] and mean_abs[2] > 2 * mean_abs[0]  # craniocaudal dominates
    assert (u[:, 2] <= 0).all()  # LPS: the diaphragm descends at inhale (towards -S)
    base, apex = x[:, 2] < np.percentile(x[:, 2], 10), x[:, 2] > np.percentile(x[:, 2], 90)
    assert -u[base, 2].mean() > 3 * -u[apex, 2].mean()  # largest at the lung base
    anterior = x[:, 1] < motion.y_center - 20
    assert (u[anterior, 1] < 0).all()  # the anterior chest wall moves to -P
    assert (np.sign(u[:, 0]) == np.sign(x[:, 0])).all()  # lateral expansion away from the midline


def test_warping_a_volume_matches_simpleitk_resampling_with_the_itk_convention():
    lungs = LungPair.default(0.4)
    motion = BreathingMotion.with_mean_displacement(lungs, 10.0)
    grid = VolumeGrid.centered((48, 44, 40), (2.5, 2.5, 3.0))
    rng = np.random.default_rng(0)
    from scipy.ndimage import gaussian_filter

    image = gaussian_filter(rng.standard_normal(grid.shape), 2.0).astype(np.float64) * 100
    (ours,) = warp_volumes([image], grid, motion, orders=(1,), fills=(0.0,))
    field = grid.to_sitk(motion.displacement_field(grid))  # u(y) = phi^-1(y) - y on the fixed grid (ITK convention)
    transform = sitk.DisplacementFieldTransform(sitk.Cast(field, sitk.sitkVectorFloat64))
    ref = sitk.GetArrayFromImage(sitk.Resample(grid.to_sitk(image), grid.to_sitk(image), transform,
                                               sitk.sitkLinear, 0.0))
    inner = (slice(3, -3),) * 3
    np.testing.assert_allclose(ours[inner], ref[inner], atol=1e-6 * np.abs(image).max())


def test_breathing_transform_is_a_library_transform_and_a_translation_reads_as_itk_expects():
    lungs = LungPair.default()
    motion = BreathingMotion.with_mean_displacement(lungs, 15.0)
    phi = BreathingTransform(motion)
    x = lung_samples(lungs, 1000, 1).astype(np.float32)
    assert phi(x).dtype == np.float32
    np.testing.assert_allclose(phi(x), motion.apply(x), rtol=1e-6, atol=1e-4)
    shift = AffineTransform(np.eye(3), [0.0, 0.0, 5.0])
    np.testing.assert_allclose(phi.then(shift)(x.astype(np.float64)), motion.apply(x) + [0, 0, 5.0], atol=1e-9)
    # the ITK-convention field of a pure diaphragm descent points up (+S): inhale voxels look higher in the exhale
    grid = VolumeGrid.centered((20, 20, 30), (8.0, 8.0, 6.0))
    field = motion.displacement_field(grid)
    assert (field[..., 2] >= 0).all() and field[..., 2].max() > 10


# ------------------------------------------------------------------------------------- CT phantom & pair
def test_vessel_fraction_of_a_straight_tube_matches_the_analytic_profile():
    """A tube of radius r along x: fraction ~1 on the axis, 1/2 at distance r, ~0 at r + 3 sigma; volume pi r^2 L."""
    r, length = 2.0, 40.0
    tube = VesselTree(start=np.array([[-length / 2, 0.0, 0.0]]), end=np.array([[length / 2, 0.0, 0.0]]),
                      radius=np.array([r]), parent=np.array([-1]), lung=np.array([0]), generation=np.array([0]))
    grid = VolumeGrid.centered((121, 41, 41), (0.5, 0.5, 0.5))
    f = vessel_fraction(tube, grid, psf_mm=0.4)
    sigma = np.sqrt(0.5**2 / 12 + 0.4**2)
    row = f[:, 20, 60][20:]  # along +z from the axis, at mid-length: distances 0, 0.5, 1, ...
    assert row[0] > 0.99
    assert row[4] == pytest.approx(0.5, abs=0.03)  # d = r
    assert row[int(np.ceil((r + 3 * sigma) / 0.5))] < 0.01
    mid = f[:, :, 30:91].sum() * 0.5**3  # the middle 30 mm, away from the tube ends
    assert mid == pytest.approx(np.pi * (r * r + sigma * sigma) * 30.5, rel=0.03)  # int Phi((r-d)/s) dA


def test_same_seed_gives_the_same_pair(small_pair):
    again = make_breathing_pair(3, lungs=SMALL_LUNGS, grid=SMALL_GRID, mean_displacement_mm=8.0, n_landmarks=30,
                                tree_options=SMALL_TREE)
    for name in ("exhale_ct", "inhale_ct", "exhale_mask", "inhale_mask", "exhale_landmarks", "inhale_landmarks"):
        np.testing.assert_array_equal(getattr(again, name), getattr(small_pair, name))
    assert again.labels == small_pair.labels
    other = make_breathing_pair(4, lungs=SMALL_LUNGS, mean_displacement_mm=8.0, n_landmarks=30,
                                tree_options=SMALL_TREE, volumes=False)
    assert not np.array_equal(other.exhale_landmarks, small_pair.exhale_landmarks)


def test_ct_trees_and_landmarks_of_a_pair_agree(small_pair):
    p = small_pair
    grid = p.grid
    assert p.exhale_ct.dtype == np.int16 and p.exhale_mask.dtype == np.uint8
    np.testing.assert_allclose(p.inhale_landmarks, p.motion.apply(p.exhale_landmarks))
    np.testing.assert_allclose(p.inhale_centerline.points, p.motion.apply(p.exhale_centerline.points))
    for side in ("exhale", "inhale"):
        ct = getattr(p, f"{side}_ct").astype(np.float64)
        coords = grid.world_to_array_coordinates(getattr(p, f"{side}_landmarks"))
        hu = map_coordinates(ct, coords, order=1)
        # parenchyma is about -850 HU; partial volume between 2 mm slices lowers thin vessels to about -400
        assert hu.min() > -550, f"{side}: a landmark is not on a vessel (HU {hu.min():.0f})"
        assert np.median(hu) > -300
        assert map_coordinates(getattr(p, f"{side}_mask"), coords, order=0).all()
        lung_hu = ct[getattr(p, f"{side}_mask") > 0]
        assert -900 < np.median(lung_hu) < -750  # parenchyma
    # away from every vessel, the lungs are parenchyma
    far = lung_samples(SMALL_LUNGS, 2000, 5)
    d, i = cKDTree(p.exhale_centerline.points).query(far)
    far = far[d > p.exhale_centerline.radius[i] + 3.0]
    hu = map_coordinates(p.exhale_ct.astype(np.float64), grid.world_to_array_coordinates(far), order=1)
    assert np.median(hu) < -750
    vol = p.info["lung_volume_ml"]
    assert vol["inhale"] > 1.05 * vol["exhale"]  # the lungs fill with air
    assert np.median(p.inhale_ct[p.inhale_mask > 0]) < np.median(p.exhale_ct[p.exhale_mask > 0]) - 10  # less dense


def test_inhale_parenchyma_keeps_its_mass():
    """Change of variables: sum_y rho(phi^-1(y)) / det D phi(phi^-1(y)) dV = sum_x rho(x) dV."""
    tree = grow_tree(SMALL_LUNGS, **SMALL_TREE)
    exhale = render_ct(tree, SMALL_LUNGS, SMALL_GRID)
    motion = BreathingMotion.with_mean_displacement(SMALL_LUNGS, 8.0)
    warped, det = warp_volumes([exhale.parenchyma], SMALL_GRID, motion, orders=(1,), fills=(0.0,), jacobian=True)
    assert det.min() > 1.0  # the lungs expand everywhere
    assert (warped / det).sum() == pytest.approx(float(exhale.parenchyma.sum()), rel=0.01)
    assert warped.sum() > 1.1 * exhale.parenchyma.sum()  # without the dilution the mass would grow


def test_written_pair_is_lps_and_readable(small_pair, tmp_path):
    paths = write_breathing_pair(tmp_path / "pair", small_pair)
    assert not [f for f in (tmp_path / "pair").iterdir() if f.name.startswith(".")]  # no temporary leftovers
    image = sitk.ReadImage(str(paths["inhale_ct"]))
    assert "left-posterior-superior" in paths["inhale_ct"].read_bytes()[:400].decode("ascii", "replace")
    assert image.GetSize() == SMALL_GRID.size and image.GetSpacing() == pytest.approx(SMALL_GRID.spacing)
    labels, inhale = io.read_landmarks(paths["inhale_landmarks"])
    assert labels == small_pair.labels
    np.testing.assert_allclose(inhale, small_pair.inhale_landmarks, atol=1e-5)
    # SimpleITK's own LPS point -> index mapping finds the vessel at each landmark
    hu = [image.GetPixel(image.TransformPhysicalPointToIndex(tuple(q))) for q in inhale]
    assert np.median(hu) > -300
    cloud = io.read_cloud(paths["exhale_centerlines"])
    np.testing.assert_allclose(cloud.points, small_pair.exhale_centerline.points, atol=1e-9)
    info = json.loads(paths["info"].read_text())
    assert info["coordinate_system"] == "LPS" and info["files"]["exhale_ct"] == "exhale_ct.nrrd"


def test_command_writes_a_picture_and_rejects_bad_arguments(tmp_path, capsys):
    import matplotlib.image

    out = tmp_path / "cmd"
    code = synthetic_main(["--out", str(out), "--size", "64", "56", "30", "--spacing", "1.5", "1.5", "3",
                           "--scale", "0.35", "--mean-displacement", "8", "--landmarks", "20", "--seed", "1"])
    assert code == 0
    picture = matplotlib.image.imread(out / "pair.png")
    assert picture.ndim == 3 and picture.shape[0] > 500 and picture.std() > 0.05
    assert (out / "exhale_ct.nrrd").is_file() and (out / "inhale_landmarks.csv").is_file()
    capsys.readouterr()
    assert synthetic_main(["--out", str(tmp_path / "bad"), "--spacing", "0", "1", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "spacing" in err[0]
    assert not (tmp_path / "bad" / "pair.json").exists()


@pytest.mark.parametrize(("make", "argument"), [
    (lambda: VolumeGrid((10, 10, 10), (1.0, 0.0, 1.0), (0, 0, 0)), "spacing"),
    (lambda: VolumeGrid((10, 0, 10), (1.0, 1.0, 1.0), (0, 0, 0)), "size"),
    (lambda: BreathingMotion.with_mean_displacement(LungPair.default(), -5.0), "mean_mm"),
    (lambda: BreathingMotion.for_lungs(LungPair.default(), diaphragm_mm=-1.0), "diaphragm_mm"),
    (lambda: BreathingMotion.for_lungs(LungPair.default(), lateral_mm=float("nan")), "lateral_mm"),
    (lambda: Lung((0, 0, 0), (0.0, 10.0, 10.0), (0, 0, 0)), "semi_axes"),
    (lambda: Lung((0, 0, 0), (10.0, 10.0, 10.0), (50.0, 0, 0)), "hilum"),
    (lambda: LungPair.default(-1.0), "scale"),
    (lambda: grow_tree(hilum_radius=1.0, terminal_radius=2.0), "terminal_radius"),
    (lambda: render_ct(grow_tree(SMALL_LUNGS, **SMALL_TREE), SMALL_LUNGS,
                       VolumeGrid((8, 8, 8), (1.0, 1.0, 1.0), (500.0, 500.0, 500.0))), "grid"),
    (lambda: PhantomParameters(noise_hu=-1.0), "noise_hu"),
    (lambda: make_breathing_pair(0, lungs=SMALL_LUNGS, tree_options=SMALL_TREE, n_landmarks=10**6,
                                 volumes=False), "n_landmarks"),
    (lambda: aug.AugmentationParameters(d_local=-3.0), "d_local"),
    (lambda: aug.AugmentationParameters(s_local=0.0), "s_local"),
    (lambda: aug.AugmentationParameters(d_global=-1.0), "d_global"),
    (lambda: aug.AugmentationParameters(voxel_spacing=0.0), "voxel_spacing"),
    (lambda: aug.voxel_grid_resample(VesselCloud(np.zeros((3, 3))), -1.0), "spacing"),
    (lambda: aug.voxel_grid_resample(VesselCloud(np.zeros((0, 3))), 1.0), "cloud"),
    (lambda: aug.augment_pair(VesselCloud(np.zeros((0, 3)))), "cloud"),
])
def test_bad_parameters_raise_errors_naming_the_argument(make, argument):
    with pytest.raises(ValueError, match=argument):
        make()


# ------------------------------------------------------------------------------------------ augmentation
def test_voxel_grid_resample_keeps_mass_and_barycenter():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 20, size=(5000, 3))
    cloud = VesselCloud(pts, radius=rng.uniform(0.5, 2.0, 5000))
    out = aug.voxel_grid_resample(cloud, 2.0)
    cells = {tuple(c) for c in np.floor((pts - pts.min(0)) / 2.0).astype(int)}
    assert len(out) == len(cells)
    assert out.weights.sum() == pytest.approx(cloud.radius.sum())
    np.testing.assert_allclose(out.weights @ out.points / out.weights.sum(),
                               cloud.radius @ pts / cloud.radius.sum(), rtol=1e-10)
    assert len({tuple(c) for c in np.floor((out.points - pts.min(0)) / 2.0).astype(int)}) == len(out)


def test_deformations_stay_within_their_magnitudes(tree):
    cloud = tree.centerline(2.0)
    rng = np.random.default_rng(1)
    local = aug.local_deformation(cloud, rng, n_control=300)
    assert np.linalg.norm(local, axis=1).max() <= 3.0 + 1e-4  # a convex combination of vectors in the 3 mm ball
    assert np.linalg.norm(local, axis=1).mean() > 0.5
    glob = aug.global_deformation(cloud, rng, d_global=25.0, sigma_global=25.0)
    assert np.linalg.norm(glob, axis=1).max() <= 25.0 + 1e-3
    pairs = cKDTree(cloud.points).query_pairs(3.0, output_type="ndarray")
    stretch = np.linalg.norm(glob[pairs[:, 0]] - glob[pairs[:, 1]], axis=1) / np.linalg.norm(
        cloud.points[pairs[:, 0]] - cloud.points[pairs[:, 1]], axis=1)
    assert stretch.max() < 2.0  # smooth: neighbours stay neighbours


def test_anisotropic_local_deformation_moves_one_vessel_together(tree):
    """Points 2-4 mm apart on one branch move together more than points on unrelated neighbouring branches."""
    cloud = tree.centerline(1.5)
    branch = cloud.arrays["branch"].astype(int)
    pairs = cKDTree(cloud.points).query_pairs(4.0, output_type="ndarray")
    dist = np.linalg.norm(cloud.points[pairs[:, 0]] - cloud.points[pairs[:, 1]], axis=1)
    pairs = pairs[dist > 2.0]
    b0, b1, parent = branch[pairs[:, 0]], branch[pairs[:, 1]], tree.parent
    same = b0 == b1
    unrelated = ~same & (parent[b0] != b1) & (parent[b1] != b0) & (parent[b0] != parent[b1])
    ratio = {}
    for name, floor, second in (("anisotropic", 0.2, True), ("isotropic", 1.0, False)):
        u = aug.local_deformation(cloud, np.random.default_rng(0), n_control=3000, eigenvalue_min=floor,
                                  second_pass=second)
        du = np.linalg.norm(u[pairs[:, 0]] - u[pairs[:, 1]], axis=1)
        ratio[name] = du[same].mean() / du[unrelated].mean()
    assert ratio["isotropic"] > 0.85  # an isotropic kernel only sees distances
    assert ratio["anisotropic"] < 0.75


def direct_nadaraya_watson(pts, ctr, val, cov):
    d = pts[:, None, :] - ctr[None]
    m2 = np.einsum("ica,cab,icb->ic", d, np.linalg.inv(cov), d)
    w = np.exp(-0.5 * (m2 - m2.min(axis=1, keepdims=True)))
    return w @ val / w.sum(1)[:, None]


def test_nadaraya_watson_matches_the_direct_formula(tree):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-100, 100, size=(3000, 3))
    ctr = rng.uniform(-100, 100, size=(50, 3))
    a = rng.standard_normal((50, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 4.0 * np.eye(3)
    val = rng.standard_normal((50, 2))
    np.testing.assert_allclose(aug.nadaraya_watson(pts, ctr, val, cov, chunk=500),
                               direct_nadaraya_watson(pts, ctr, val, cov), atol=1e-4)
    # vessel kernels on a tree: most centers are pruned in every chunk, the result must not change
    cloud = tree.centerline(1.0).points
    ctr = cloud[rng.choice(len(cloud), 1000, replace=False)]
    cov = aug.vessel_covariances(cloud, ctr)
    val = aug.uniform_ball(1000, 3.0, rng)
    sub = rng.choice(len(cloud), 1500, replace=False)
    np.testing.assert_allclose(aug.nadaraya_watson(cloud, ctr, val, cov)[sub],
                               direct_nadaraya_watson(cloud[sub], ctr, val, cov), atol=2e-3)


def test_augment_pair_on_the_shared_real_cloud(vessel_pair):
    source, _ = vessel_pair
    params = aug.AugmentationParameters(n_points=20_000)
    pair = aug.augment_pair(source, seed=5, parameters=params)
    assert len(pair.source) == len(pair.target) == 20_000
    assert not np.array_equal(pair.source_index, pair.target_index)  # inconsistent sampling
    common, i_s, i_t = np.intersect1d(pair.source_index, pair.target_index, return_indices=True)
    assert len(common) > 5000
    np.testing.assert_allclose(pair.source.points[i_s] + pair.flow[i_s], pair.target.points[i_t])
    ratio = pair.target.radius[i_t] / pair.source.radius[i_s]
    assert ratio.min() >= 0.9 - 1e-12 and ratio.max() <= 1.1 + 1e-12 and ratio.std() > 0.03
    assert 5.0 < np.linalg.norm(pair.flow, axis=1).mean() < 30.0
    again = aug.augment_pair(source, seed=5, parameters=params)
    np.testing.assert_array_equal(again.flow, pair.flow)
    np.testing.assert_array_equal(again.target.points, pair.target.points)
    assert not np.allclose(aug.augment_pair(source, seed=6, parameters=params).flow[:100], pair.flow[:100])
