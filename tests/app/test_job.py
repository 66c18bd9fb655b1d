"""The main job through the real ``robotslicer`` command (subprocess): CT pair and cloud pair to every output,
the transform file read back by SimpleITK, configuration layers, bad input, and the resumable batch on Dask."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813

from RobotSlicer.Logic import VesselCloud, io
from RobotSlicer.Logic.app.cli import main
from RobotSlicer.Logic.synthetic import LungPair, VolumeGrid, make_breathing_pair, write_breathing_pair

EXE = str(Path(sys.executable).parent / "robotslicer")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
OUTPUTS = ("transform.h5", "moving_points_warped.vtk", "moving_landmarks_warped.fcsv",
           "moving_landmarks_warped.mrk.json", "moving_landmarks_warped.csv", "config.json", "report.json",
           "report.png")


def _run(args: list[str], env: dict | None = None, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, *args], capture_output=True, text=True, env={**os.environ, **(env or {})},
                          **kwargs)


def _no_partial(folder: Path) -> None:
    leftovers = [p.name for p in folder.rglob("*") if ".partial-" in p.name or ".tmp" in p.name]
    assert not leftovers, leftovers


@pytest.fixture(scope="module")
def ct_pair(tmp_path_factory) -> dict[str, Path]:
    """A small synthetic exhale / inhale CT pair (8 mm mean motion) with 40 corresponding landmarks."""
    folder = tmp_path_factory.mktemp("ct_pair")
    pair = make_breathing_pair(5, lungs=LungPair.default(0.45), grid=VolumeGrid.centered((128, 104, 56),
                                                                                         (1.25, 1.25, 2.5)),
                               mean_displacement_mm=8.0, n_landmarks=40,
                               tree_options={"hilum_radius": 4.0, "terminal_radius": 0.8})
    return write_breathing_pair(folder, pair)


@pytest.fixture(scope="module")
def ct_job(ct_pair, tmp_path_factory):
    """``robotslicer register`` on the CT pair: (result, out folder, cache folder)."""
    out = tmp_path_factory.mktemp("ct_job") / "out"
    cache = tmp_path_factory.mktemp("cache")
    args = ["register", "--moving", str(ct_pair["exhale_ct"]), "--fixed", str(ct_pair["inhale_ct"]),
            "--moving-landmarks", str(ct_pair["exhale_landmarks"]), "--fixed-landmarks",
            str(ct_pair["inhale_landmarks"]), "--method", "srobot-spline", "--preset", "lung-fast",
            "--max-points", "4000", "--field-spacing", "5", "--quality-spacing", "10", "--snap-to-voxel",
            "--out", str(out), "--log-json"]
    result = _run(args, env={"ROBOTSLICER_CACHE": str(cache)})
    return result, out, cache, args


def test_ct_pair_writes_every_output_and_reduces_the_landmark_error(ct_job, ct_pair):
    result, out, cache, _ = ct_job
    assert result.returncode == 0, result.stderr[-3000:]
    for name in (*OUTPUTS, "moving_warped.nrrd", "jacobian.nrrd", "moving_particles.vtk", "fixed_particles.vtk"):
        assert (out / name).is_file(), name
    _no_partial(out.parent)
    report = json.loads((out / "report.json").read_text())
    assert report["input_kind"] == "ct" and report["method"] == "srobot-spline"
    assert report["tre_mm"]["mean"] < report["initial_tre_mm"]["mean"]
    assert report["tre_mm"]["mean"] < 0.5 * report["initial_tre_mm"]["mean"], report["tre_mm"]
    assert set(report["tre_mm"]) == {"mean", "std", "p25", "median", "p75", "max"}
    assert "tre_snapped_to_voxel_mm" in report
    assert {"extract moving", "extract fixed", "registration", "transfer", "warp moving CT",
            "total"} <= set(report["timings_s"])
    assert {"numpy", "torch", "SimpleITK", "python"} <= set(report["versions"])
    assert report["n_moving"] > 1000 and report["displacement_field"]["grid"] == "fixed image extent"
    # the warped moving CT lies on the fixed CT's grid
    fixed = io.read_volume(ct_pair["inhale_ct"])
    warped = io.read_volume(out / "moving_warped.nrrd")
    assert warped.geometry.size == fixed.geometry.size
    np.testing.assert_allclose(warped.geometry.origin, fixed.geometry.origin)
    # it resembles the fixed CT more than the unwarped moving CT does (inside the fixed lungs)
    moving = io.read_volume(ct_pair["exhale_ct"])
    lung = io.read_volume(ct_pair["inhale_lung_mask"]).array > 0
    before = np.abs(moving.array[lung].astype(float) - fixed.array[lung]).mean()
    after = np.abs(warped.array[lung].astype(float) - fixed.array[lung]).mean()
    assert after < before
    # progress: JSON lines with stage start / end events
    events = [json.loads(line) for line in result.stderr.splitlines() if line.startswith("{")]
    stages = {(e["stage"], e["status"]) for e in events if e["event"] == "stage"}
    assert ("registration", "start") in stages and ("registration", "end") in stages
    # the particles were cached by content: a second job extracts nothing
    assert len(list(cache.rglob("*.npz"))) == 2


def test_written_transform_maps_fixed_points_back_as_itk_resamples(ct_job):
    """transform.h5 in the resampling convention: SimpleITK maps phi(x) (fixed space) back to x (moving space)."""
    _, out, _, _ = ct_job
    transform = sitk.ReadTransform(str(out / "transform.h5"))
    report = json.loads((out / "report.json").read_text())
    _, warped = io.read_landmarks(out / "moving_landmarks_warped.csv")
    _, original = io.read_landmarks(Path(report["inputs"]["moving_landmarks"]))
    back = np.array([transform.TransformPoint(tuple(map(float, p))) for p in warped])
    error = np.linalg.norm(back - original, axis=1)
    assert np.median(error) < 0.5 and error.max() < 2.0, error
    moved = np.linalg.norm(warped - original, axis=1)
    assert moved.mean() > 3.0  # the check is not trivially passed by an identity


def test_report_png_is_a_real_figure(ct_job):
    _, out, _, _ = ct_job
    data = (out / "report.png").read_bytes()
    assert data[:8] == PNG_SIGNATURE
    from skimage import io as skio

    image = skio.imread(out / "report.png")
    assert image.shape[0] > 600 and image.shape[1] > 900
    assert image[..., :3].std() > 20  # not a blank canvas
    assert len(np.unique(image[..., :3].reshape(-1, 3), axis=0)) > 200


def test_config_json_reproduces_the_job(ct_job, ct_pair, tmp_path):
    """The saved configuration, given back with --config, gives the same parameters (and, cached, the same TRE)."""
    _, out, cache, args = ct_job
    config = json.loads((out / "config.json").read_text())
    assert config["preset"] == "lung-fast" and config["registration"]["max_points"] == 4000
    assert config["outputs"]["field_spacing"] == 5.0 and config["resolved_method"] == "srobot-spline"
    again = tmp_path / "again"
    rerun = ["register", "--moving", str(ct_pair["exhale_ct"]), "--fixed", str(ct_pair["inhale_ct"]),
             "--moving-landmarks", str(ct_pair["exhale_landmarks"]), "--fixed-landmarks",
             str(ct_pair["inhale_landmarks"]), "--preset", "lung-fast", "--config", str(out / "config.json"),
             "--no-figure", "--out", str(again), "-q"]
    result = _run(rerun, env={"ROBOTSLICER_CACHE": str(cache)})
    assert result.returncode == 0, result.stderr[-2000:]
    first, second = (json.loads((f / "report.json").read_text()) for f in (out, again))
    assert second["parameters"] == first["parameters"]
    assert second["tre_mm"]["mean"] == pytest.approx(first["tre_mm"]["mean"], abs=1e-3)
    assert "extract moving" in second["timings_s"] and not (again / "report.png").exists()


# ------------------------------------------------------------------------------------------------ clouds
@pytest.fixture(scope="module")
def cloud_pair(vessel_pair, tmp_path_factory) -> Path:
    """2,000 corresponding points of the shared vessel pair as two .vtk clouds and 60 landmark pairs (.csv)."""
    folder = tmp_path_factory.mktemp("clouds")
    source, target = vessel_pair
    idx = np.sort(np.random.default_rng(4).choice(len(source), size=2000, replace=False))
    io.write_cloud(folder / "moving.vtk", source.subset(idx))
    io.write_cloud(folder / "fixed.vtk", target.subset(idx))
    lm = idx[:60]
    io.write_landmarks(folder / "moving.csv", [f"L{i}" for i in lm], source.points[lm])
    io.write_landmarks(folder / "fixed.csv", [f"L{i}" for i in lm], target.points[lm])
    return folder


def _cloud_args(folder: Path, out: Path, *extra: str) -> list[str]:
    return ["register", "--moving", str(folder / "moving.vtk"), "--fixed", str(folder / "fixed.vtk"),
            "--moving-landmarks", str(folder / "moving.csv"), "--fixed-landmarks", str(folder / "fixed.csv"),
            "--out", str(out), *extra]


def test_cloud_pair_through_the_command(cloud_pair, tmp_path):
    out = tmp_path / "out"
    result = _run(_cloud_args(cloud_pair, out, "--method", "robot-affine", "--field-spacing", "8"))
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["tre_mm"]["mean"] < summary["initial_tre_mm"]["mean"]
    for name in OUTPUTS:
        assert (out / name).is_file(), name
    assert not (out / "moving_warped.nrrd").exists() and not (out / "jacobian.nrrd").exists()
    report = json.loads((out / "report.json").read_text())
    assert report["input_kind"] == "cloud" and report["displacement_field"]["spacing"] == [8.0, 8.0, 8.0]
    field = io.read_transform(out / "transform.h5")
    warped = io.read_cloud(out / "moving_points_warped.vtk")
    index = field.geometry.world_to_index(warped.points)  # the field covers the warped cloud
    assert (index >= 0).all() and (index <= np.asarray(field.geometry.size) - 1).all()
    _no_partial(tmp_path)


def test_default_method_is_resolved_and_recorded(cloud_pair, tmp_path):
    out = tmp_path / "auto"
    assert main(_cloud_args(cloud_pair, out, "--max-points", "600", "--no-figure", "--param",
                            "registration.max_iter=50", "--param",
                            "registration.density.levels=[[8, 8, 24, 15], [4, 6, 12, 15]]")) == 0
    report = json.loads((out / "report.json").read_text())
    config = json.loads((out / "config.json").read_text())
    assert report["requested_method"] == "auto" and report["method"] == config["resolved_method"]
    assert report["method"] == "density"
    assert config["registration"]["max_iter"] == 50 and report["parameters"]["max_iter"] == 50
    # report.json names the options as config.json does; only what the run resolved differs
    assert set(report["parameters"]) == set(config["registration"])
    changed = {k for k in config["registration"] if report["parameters"][k] != config["registration"][k]}
    assert changed <= {"blur", "device"} and report["parameters"]["blur"] > 0
    assert [level["steps"] for level in config["registration"]["density"]["levels"]] == [15, 15]


def test_yaml_config_and_command_line_layers(cloud_pair, tmp_path):
    (tmp_path / "c.yaml").write_text("method: robot-rigid\nregistration:\n  max_points: 500\n  iterations: 2\n")
    out = tmp_path / "out"
    assert main(_cloud_args(cloud_pair, out, "--config", str(tmp_path / "c.yaml"), "--max-points", "700",
                            "--no-figure")) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["method"] == "robot-rigid" and config["registration"]["iterations"] == 2
    assert config["registration"]["max_points"] == 700  # the flag overrides the file


# --------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"--moving": "missing.vtk"}, "--moving: no such file"),
        ({"--fixed": "fixed.xyz"}, "--fixed: fixed.xyz is neither"),
        ({"--fixed": "broken.vtk"}, "--fixed"),
        ({"--moving": "ct.nrrd"}, "--fixed: is a vessel cloud but --moving is a CT volume"),
        ({"--fixed-landmarks": "short.csv"}, "--fixed-landmarks: 1 landmarks, but --moving-landmarks has 60"),
        ({"--method": "bogus"}, "--method"),
        ({"--config": "bad.yaml"}, "--config"),
        ({"--param": "registration.blurr=1"}, "registration.blurr: unknown parameter"),
        ({"--param": "registration.density_spline_reaches=[10]"},
         "registration.density_spline_reaches: renamed; use registration.density.spline_reaches"),
        ({"--field-spacing": "0"}, "--field-spacing"),
        ({"--blur": "-1"}, "--blur"),
        ({"--moving-landmarks": "nan.csv"}, "--moving-landmarks"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(cloud_pair, tmp_path, change, message, capsys):
    (tmp_path / "short.csv").write_text("label,l,p,s\nA,1,2,3\n")
    (tmp_path / "nan.csv").write_text("label,l,p,s\nA,1,nan,3\n")
    (tmp_path / "fixed.xyz").write_text("1 2 3\n")
    (tmp_path / "broken.vtk").write_text("# vtk DataFile Version 3.0\ngarbage\n")
    (tmp_path / "bad.yaml").write_text("registration: [unclosed\n")
    image = sitk.Image([8, 8, 8], sitk.sitkInt16)
    sitk.WriteImage(image, str(tmp_path / "ct.nrrd"))
    args = _cloud_args(cloud_pair, tmp_path / "out")
    for flag, value in change.items():
        path_like = flag not in ("--method", "--param", "--field-spacing", "--blur")
        if flag in args:
            args[args.index(flag) + 1] = str(tmp_path / value) if path_like else value
        else:
            args += [flag, str(tmp_path / value) if path_like else value]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "out").exists()
    _no_partial(tmp_path)


def test_internal_error_exits_1_with_a_traceback(cloud_pair, tmp_path, monkeypatch, capsys):
    import RobotSlicer.Logic.app.job as job

    def broken(*args, **kwargs):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(job, "register", broken)
    assert main(_cloud_args(cloud_pair, tmp_path / "out", "--method", "nn")) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "simulated failure" in err.splitlines()[-1]
    assert not (tmp_path / "out").exists()
    _no_partial(tmp_path)


@pytest.mark.parametrize(
    ("param", "line"),
    [
        ("registration.blur=-1", "--blur: must be a positive finite number, got -1"),
        ("registration.max_points=0", "--max-points: must be an integer >= 1 or None, got 0"),
        ("registration.lddmm.control=0", "registration.lddmm.control: must be an integer >= 1, got 0"),
    ],
)
def test_library_input_error_exits_2_naming_the_flag(cloud_pair, tmp_path, param, line, capsys):
    """The options' own check raises InputError("blur: ...", parameter "blur"); the CLI names the flag that sets
    it (a configuration name where no flag does)."""
    assert main(_cloud_args(cloud_pair, tmp_path / "out", "--param", param)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"robotslicer: error: {line}"]
    assert not (tmp_path / "out").exists()


def test_internal_value_error_exits_1_not_2(cloud_pair, tmp_path, monkeypatch, capsys):
    """A plain ValueError inside the library is a bug, not bad input: exit 1 and the traceback."""
    import RobotSlicer.Logic.app.job as job

    def broken(*args, **kwargs):
        raise ValueError("blur: a bug that reads like bad input")

    monkeypatch.setattr(job, "register", broken)
    assert main(_cloud_args(cloud_pair, tmp_path / "out", "--method", "nn", "--log-json")) == 1
    records = [json.loads(line) for line in capsys.readouterr().err.splitlines() if line.startswith("{")]
    errors = [r for r in records if r.get("event") == "error"]
    assert len(errors) == 1 and errors[0]["exit_code"] == 1
    assert "internal error: ValueError: blur: a bug" in errors[0]["message"] and "Traceback" in errors[0]["traceback"]
    assert not (tmp_path / "out").exists()
    _no_partial(tmp_path)


# ------------------------------------------------------------------------------------------------- batch
@pytest.fixture(scope="module")
def manifest(vessel_pair, tmp_path_factory) -> Path:
    """Three small cloud pairs (1,200 corresponding points each, different subsets) with landmarks."""
    folder = tmp_path_factory.mktemp("batch_inputs")
    source, target = vessel_pair
    rows = ["id,moving,fixed,moving_landmarks,fixed_landmarks,method"]
    for k in range(3):
        idx = np.sort(np.random.default_rng(10 + k).choice(len(source), size=1200, replace=False))
        io.write_cloud(folder / f"m{k}.vtk", VesselCloud(source.points[idx], source.radius[idx]))
        io.write_cloud(folder / f"f{k}.vtk", VesselCloud(target.points[idx], target.radius[idx]))
        io.write_landmarks(folder / f"m{k}.csv", [f"P{i}" for i in idx[:30]], source.points[idx[:30]])
        io.write_landmarks(folder / f"f{k}.csv", [f"P{i}" for i in idx[:30]], target.points[idx[:30]])
        rows.append(f"pair{k},m{k}.vtk,f{k}.vtk,m{k}.csv,f{k}.csv,{'robot-affine' if k else 'robot-rigid'}")
    (folder / "manifest.csv").write_text("\n".join(rows) + "\n")
    return folder / "manifest.csv"


def _summary(folder: Path) -> list[dict]:
    with (folder / "summary.csv").open() as f:
        return [{k: v for k, v in row.items() if not k.startswith("time_")} for row in csv.DictReader(f)]


def test_batch_on_a_dask_cluster_resumes_after_an_interruption(manifest, tmp_path):
    from dask.distributed import LocalCluster

    flags = ["--no-figure", "--field-spacing", "10", "--max-points", "800"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        interrupted = tmp_path / "interrupted"
        proc = subprocess.Popen([EXE, "batch", str(manifest), "--out", str(interrupted), "--scheduler", address,
                                 *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 240
        while not (interrupted / "pair0" / "report.json").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
        assert proc.returncode != 0
        assert not (interrupted / "summary.csv").exists()
        for pair in interrupted.iterdir():  # every pair folder is complete (hidden: a task still running)
            if pair.is_dir() and not pair.name.startswith("."):
                assert (pair / "report.json").is_file(), pair
        resumed = _run(["batch", str(manifest), "--out", str(interrupted), "--scheduler", address, *flags,
                        "--log-json"], timeout=400)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
        assert "finished already" in resumed.stderr
        whole = tmp_path / "whole"
        full = _run(["batch", str(manifest), "--out", str(whole), "--scheduler", address, *flags], timeout=400)
        assert full.returncode == 0, full.stderr[-2000:]
    rows = _summary(interrupted)
    assert rows == _summary(whole)
    assert [r["id"] for r in rows] == ["pair0", "pair1", "pair2"] and {r["status"] for r in rows} == {"done"}
    assert rows[0]["method"] == "robot-rigid" and rows[1]["method"] == "robot-affine"
    assert all(float(r["tre_mean_mm"]) < float(r["initial_tre_mean_mm"]) for r in rows)
    _no_partial(tmp_path)


def test_batch_refuses_a_bad_manifest_before_running(manifest, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text(manifest.read_text().replace("m2.vtk", "nowhere.vtk"))
    bad = bad.rename(manifest.parent / "bad.csv")
    assert main(["batch", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 4 (pair2): moving" in err[0], err
    assert not (tmp_path / "out").exists()


def test_batch_on_local_processes_writes_the_summary(manifest, tmp_path, capsys):
    out = tmp_path / "local"
    assert main(["batch", str(manifest), "--out", str(out), "--workers", "1", "--no-figure", "--field-spacing", "10",
                 "--max-points", "800", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert [row["status"] for row in summary["pairs"]] == ["done"] * 3
    rows = _summary(out)
    assert [r["id"] for r in rows] == ["pair0", "pair1", "pair2"]
    assert all(float(r["tre_mean_mm"]) < float(r["initial_tre_mean_mm"]) for r in rows)
    assert all((out / r["id"] / "transform.h5").is_file() for r in rows)
    _no_partial(tmp_path)


def test_evaluate_reproduces_the_published_dirlab_table(dirlab_folder, capsys):
    assert main(["evaluate", "--dirlab-folder", str(dirlab_folder)]) == 0
    table = json.loads(capsys.readouterr().out)
    assert len(table["cases"]) == 10
    for case in table["cases"]:
        assert case["initial"]["mean"] == pytest.approx(case["published_initial"]["mean"], abs=0.01), case["case"]
        assert case["initial"]["std"] == pytest.approx(case["published_initial"]["std"], abs=0.01), case["case"]
