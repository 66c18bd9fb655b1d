"""Registration methods end to end: robustness of rigid S-RobOT, and the ``robotslicer register`` command."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
from scipy.spatial.transform import Rotation

from RobotSlicer.Logic import RegistrationOptions, VesselCloud, io, register
from RobotSlicer.Logic.app.cli import main
from RobotSlicer.Logic.outputs.evaluation import snap_to_voxel
from RobotSlicer.Logic.registration import LddmmOptions
from RobotSlicer.Logic.synthetic import make_breathing_pair


def _rotated_with_outliers(points: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    c = points.mean(0)
    rot = Rotation.from_rotvec(np.radians(30) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14)).as_matrix()
    y = (points - c) @ rot.T + c + np.array([10.0, -5.0, 8.0])
    n_out = len(y) // 5
    lo, hi = y.min(0) - 50, y.max(0) + 50
    y[rng.choice(len(y), n_out, replace=False)] = rng.uniform(lo, hi, (n_out, 3))
    return y, rot


def _rotation_error_deg(found: np.ndarray, true: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(found @ true.T).magnitude()))


def test_rigid_robot_with_reach_rejects_outliers_and_balanced_does_worse(vessel_subset):
    """30 degree rotation + translation, 20% of the target replaced by outliers (paper Sec. 2.2, partial matching)."""
    x = vessel_subset[0].points
    y, rot = _rotated_with_outliers(x)
    robust = register(VesselCloud(x), VesselCloud(y), "robot-rigid",
                      RegistrationOptions(reach=20.0, iterations=30, max_iter=300))
    balanced = register(VesselCloud(x), VesselCloud(y), "robot-rigid",
                        RegistrationOptions(reach=None, refine_reach=None, iterations=10, max_iter=100))
    # the default: balanced until settled, then refined at refine_reach = 10 mm
    refined = register(VesselCloud(x), VesselCloud(y), "robot-rigid", RegistrationOptions(iterations=10, max_iter=100))
    err_robust, err_balanced, err_refined = (_rotation_error_deg(r.transform.rotation.numpy(), rot)
                                             for r in (robust, balanced, refined))
    assert err_robust < 1.0 and err_refined < 1.0
    assert err_balanced > 2 * max(err_robust, err_refined) and err_balanced > 1.0
    assert [m["stage"] for m in refined.matchings][-1] == "rigid refine"


@pytest.mark.parametrize("method", ["srobot-spline", "srobot-lddmm"])
def test_unbalanced_refinements_remove_the_bias_of_an_inhale_mass_excess(method):
    """Where the lung expands, an inhale CT shows longer, wider vessels: its particles weigh more (radius x length
    ~ det(D phi)^(2/3)). Balanced OT turns that mass excess into displacement; the default schedule (balanced affine,
    then refine_reach and the spline_reaches passes or the lddmm.reaches refits) does not. Synthetic breathing pair,
    true motion known; independent 4,000-point samplings of the two centerlines (LDDMM on 200 control points)."""
    pair = make_breathing_pair(0, volumes=False)
    rng = np.random.default_rng(0)
    exhale, inhale = pair.exhale_centerline, pair.inhale_centerline
    i = np.sort(rng.choice(len(exhale), 4000, replace=False))
    j = np.sort(rng.choice(len(inhale), 4000, replace=False))
    det = pair.motion.jacobian_determinant(exhale.points[j])  # inhale point j is phi(exhale point j)
    moving = VesselCloud(exhale.points[i], radius=exhale.radius[i])
    fixed = VesselCloud(inhale.points[j], radius=inhale.radius[j] * det ** (1 / 3),
                        weights=inhale.radius[j] * det ** (2 / 3))
    errors = {}
    small = RegistrationOptions(lddmm=LddmmOptions(control=200, fit_points=1000))
    balanced = dataclasses.replace(small, refine_reach=None, spline_reaches=(None,),
                                   lddmm=dataclasses.replace(small.lddmm, reaches=()))
    for name, options in (("balanced", balanced),
                          ("default", small)):
        result = register(moving, fixed, method, options)
        errors[name] = result.transform(pair.exhale_landmarks) - pair.inhale_landmarks
    mean = {k: float(np.linalg.norm(e, axis=1).mean()) for k, e in errors.items()}
    bias = {k: float(np.linalg.norm(e.mean(axis=0))) for k, e in errors.items()}
    assert mean["default"] < 0.7 * mean["balanced"], mean
    assert bias["default"] < 0.5 < bias["balanced"], bias


@pytest.fixture(scope="module")
def cli_inputs(vessel_subset, tmp_path_factory):
    """The 1,500-point shared subset as mm clouds with 100 corresponding landmarks (csv, LPS)."""
    source, target = vessel_subset
    folder = tmp_path_factory.mktemp("inputs")
    io.write_cloud(folder / "moving.vtk", source)
    io.write_cloud(folder / "fixed.vtk", target)
    labels = [f"L{i}" for i in range(100)]
    io.write_landmarks(folder / "moving.csv", labels, source.points[:100])
    io.write_landmarks(folder / "fixed.csv", labels, target.points[:100])
    return folder


def _args(folder, out, method):
    return ["register", "--moving", str(folder / "moving.vtk"), "--fixed", str(folder / "fixed.vtk"),
            "--moving-landmarks", str(folder / "moving.csv"), "--fixed-landmarks", str(folder / "fixed.csv"),
            "--method", method, "--out", str(out), "--max-points", "800"]


@pytest.mark.parametrize("method", ["nn", "robot-raw", "robot-affine", "srobot-spline"])
def test_register_command_writes_outputs_and_report(cli_inputs, tmp_path, method, capsys):
    out = tmp_path / method
    assert main(_args(cli_inputs, out, method)) == 0
    report = json.loads((out / "report.json").read_text())
    for key in ("method", "n_moving", "n_fixed", "parameters", "timings_s", "initial_tre_mm", "tre_mm"):
        assert key in report
    assert report["method"] == method and report["n_moving"] == 1500 and report["n_fixed"] == 1500
    assert set(report["tre_mm"]) == {"mean", "std", "p25", "median", "p75", "max"}
    assert report["timings_s"]["total"] > 0
    warped = io.read_cloud(out / "moving_points_warped.vtk")
    assert len(warped) == 1500 and warped.radius is not None
    assert b"SPACE=LPS" in (out / "moving_points_warped.vtk").read_bytes()[:200]
    labels, points = io.read_landmarks(out / "moving_landmarks_warped.csv")
    assert labels[:2] == ["L0", "L1"] and points.shape == (100, 3)
    if method == "srobot-spline":
        assert report["tre_mm"]["mean"] < 0.5 * report["initial_tre_mm"]["mean"]
        assert report["transform"]["type"] == "composition"
    if method == "robot-affine":
        assert report["tre_mm"]["mean"] < report["initial_tre_mm"]["mean"]


def test_console_script_is_installed_and_reports_usage_errors():
    result = subprocess.run([sys.executable, "-m", "RobotSlicer.Logic.app.cli", "register"], capture_output=True,
                            text=True)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "required" in result.stderr
    exe = subprocess.run([str(Path(sys.executable).parent / "robotslicer"), "--help"], capture_output=True, text=True)
    assert exe.returncode == 0 and "register" in exe.stdout


def test_library_imports_without_slicer():
    code = "import sys, RobotSlicer.Logic as L; assert 'slicer' not in sys.modules; print(L.robot_matching.__name__)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and "robot_matching" in result.stdout


def test_register_reads_any_landmark_format_and_writes_all_three(cli_inputs, tmp_path):
    """Moving landmarks as RAS .mrk.json, fixed as DIR-Lab voxel indices of a --fixed-image; warped landmarks come
    out as .csv, .fcsv and .mrk.json with the same labels and points."""
    labels, moving = io.read_landmarks(cli_inputs / "moving.csv")
    _, fixed = io.read_landmarks(cli_inputs / "fixed.csv")
    io.write_landmarks(tmp_path / "moving.mrk.json", labels, moving, coordinate_system="RAS")
    grid = io.ImageGeometry((400, 400, 400), (0.5, 0.5, 0.5), fixed.min(0) - 10.0)
    image = sitk.Image(list(grid.size), sitk.sitkUInt8)
    grid.apply_to(image)
    sitk.WriteImage(image, str(tmp_path / "fixed.nrrd"))
    io.write_landmarks(tmp_path / "fixed.txt", labels, snap_to_voxel(fixed, grid), geometry=grid)
    out = tmp_path / "out"
    args = _args(cli_inputs, out, "nn")
    args[args.index("--moving-landmarks") + 1] = str(tmp_path / "moving.mrk.json")
    args[args.index("--fixed-landmarks") + 1] = str(tmp_path / "fixed.txt")
    assert main([*args, "--fixed-image", str(tmp_path / "fixed.nrrd")]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["initial_tre_mm"]["mean"] == pytest.approx(np.linalg.norm(moving - fixed, axis=1).mean(), abs=0.5)
    results = [io.read_landmarks(out / f"moving_landmarks_warped{suffix}") for suffix in (".csv", ".fcsv", ".mrk.json")]
    for lab, pts in results:
        assert lab == labels
        np.testing.assert_array_equal(pts, results[0][1])


def test_a_cloud_too_small_to_be_in_mm_is_reported(caplog):
    """Clouds in another unit (here the shared pair's normalised units, 1 = 100 mm) get a warning naming the cloud
    and the likely cause; lung-sized clouds none."""
    rng = np.random.default_rng(0)
    lung = rng.uniform(0.0, 200.0, (300, 3))
    with caplog.at_level(logging.WARNING, logger="RobotSlicer"):
        register(VesselCloud(lung / 100.0), VesselCloud(lung), "nn")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and warnings[0].startswith("moving: the cloud spans 3.")
    assert "another unit" in warnings[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="RobotSlicer"):
        register(VesselCloud(lung), VesselCloud(lung + 1.0), "nn")
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]
