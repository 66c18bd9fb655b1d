"""D-RobOT: the network, its training loss, the shipped weights and the drobot-* methods (fast: tiny configurations,
small clouds; one thread)."""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from RobotSlicer.Logic.drobot import data as drobot_data
from RobotSlicer.Logic.drobot.data import DataConfig, make_pair, validation_seeds
from RobotSlicer.Logic.drobot.inference import deep_transform, sample_cloud
from RobotSlicer.Logic.drobot.network import CPU_CONFIG, GPU_CONFIG, DrobotNet, NetworkConfig
from RobotSlicer.Logic.drobot.training import TrainConfig, endpoint_errors, training_loss, validation_pairs
from RobotSlicer.Logic.drobot.weights import DEFAULT_RECORD, load_network, read_record
from RobotSlicer.Logic.registration import DrobotOptions

TINY = NetworkConfig(levels=(256, 64, 32, 16), channels=(8, 8, 12, 12), k_feature=8, k_cost=8, hidden=16)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_pair(vessel_pair):
    source = vessel_pair[0]
    return make_pair(3, DataConfig(n_points=TINY.n_points, base_points=3000, shared_fraction=1.0), source)


def _tensors(pair):
    return [torch.as_tensor(a, dtype=torch.float32)
            for a in (pair.moving, pair.moving_radius, pair.fixed, pair.fixed_radius, pair.flow)]


def test_pairs_are_seeded_and_validation_seeds_are_disjoint(vessel_pair):
    cfg = DataConfig(n_points=200, base_points=2000, shared_fraction=1.0)
    a, b = make_pair(5, cfg, vessel_pair[0]), make_pair(5, cfg, vessel_pair[0])
    np.testing.assert_array_equal(a.moving, b.moving)
    np.testing.assert_array_equal(a.flow, b.flow)
    assert a.moving.shape == a.fixed.shape == a.flow.shape == (200, 3)
    assert not np.allclose(a.moving, make_pair(6, cfg, vessel_pair[0]).moving)
    run = TrainConfig(epochs=999, steps_per_epoch=1000, seed=998)
    assert run.seed * 1_000_000 + run.epochs * run.steps_per_epoch < min(validation_seeds(4))
    with pytest.raises(ValueError, match="validation seeds"):
        TrainConfig(seed=999, epochs=1000, steps_per_epoch=1000)


def test_training_loss_decreases_on_a_tiny_configuration(tiny_pair):
    torch.manual_seed(0)
    model = DrobotNet(TINY)
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    x, rx, y, ry, flow = _tensors(tiny_pair)
    losses = []
    for _ in range(8):
        loss, terms = training_loss(model(x, rx, y, ry), flow, rx)
        assert set(terms) == {"level0", "level1", "level2", "level3", "spline", "reg"}
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.9 * losses[0] and int((np.diff(losses) < 0).sum()) >= 6, losses


def test_eval_forward_is_deterministic(tiny_pair):
    torch.manual_seed(1)
    model = DrobotNet(TINY).eval()
    x, rx, y, ry, _ = _tensors(tiny_pair)
    with torch.no_grad():
        a, b = model(x, rx, y, ry), model(x, rx, y, ry)
    assert torch.equal(a.spline, b.spline) and torch.equal(a.flows[0], b.flows[0])
    assert a.control.shape == (TINY.n_control, 3) and a.theta.shape == (TINY.n_control, 3)


def test_configurations_and_wrong_point_counts():
    assert (CPU_CONFIG.n_points, CPU_CONFIG.n_control) == (4096, 1024)
    assert (GPU_CONFIG.n_points, GPU_CONFIG.n_control) == (60_000, 8192)
    assert NetworkConfig.from_dict(json.loads(json.dumps(GPU_CONFIG.to_dict()))) == GPU_CONFIG
    with pytest.raises(ValueError, match="decreasing"):
        NetworkConfig(levels=(64, 128, 16, 8))
    model = DrobotNet(TINY)
    pts = torch.randn(100, 3)
    with pytest.raises(ValueError, match="exactly 256 points"):
        model(pts, torch.ones(100), pts, torch.ones(100))


def test_small_clouds_and_missing_radius(caplog):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="moving: 50 points, fewer than the 64"):
        sample_cloud(rng.normal(size=(50, 3)), None, 256, 64, 0, "moving")
    with caplog.at_level(logging.WARNING):
        pts, radius = sample_cloud(rng.normal(size=(100, 3)), None, 256, 64, 0, "fixed")
    assert pts.shape == (256, 3) and np.all(radius == 1.0)
    assert "no radius" in caplog.text and "repeated" in caplog.text


@pytest.fixture(scope="module")
def shared(data) -> Path:
    """The folder holding ``data/synthetic_vessel_pair`` (the training's ``shared`` root): the shared copy or
    ``tests``, whose ``data/`` holds the repository's copy."""
    return data("synthetic_vessel_pair").parent.parent


# ------------------------------------------------------------------------------------------- shipped weights
def test_shipped_model_reproduces_its_validation_error(shared):
    model, record = load_network(expected=CPU_CONFIG)
    run = TrainConfig.from_dict(record["training"])
    run = replace(run, shared=str(shared), n_validation=record["training"]["n_validation"])
    errors = endpoint_errors(model, validation_pairs(run))
    for name in ("spline", "raw", "spline2"):
        assert errors[name] == pytest.approx(record["validation"][name], rel=0.05), (name, errors)
    assert errors["spline2"] < errors["spline"]  # trained for two passes (residual pairs)
    assert errors["spline"] < errors["identity"]


def test_corrupted_missing_or_mismatched_weights_are_refused(tmp_path: Path):
    record = read_record()
    weights = DEFAULT_RECORD.parent / record["weights"]
    rec_copy, w_copy = tmp_path / DEFAULT_RECORD.name, tmp_path / record["weights"]
    shutil.copy(DEFAULT_RECORD, rec_copy)
    blob = bytearray(weights.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    w_copy.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match=rf"{w_copy.name}: SHA-256 .* does not match"):
        load_network(rec_copy)
    w_copy.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{w_copy.name} is missing"):
        load_network(rec_copy)
    shutil.copy(weights, w_copy)
    with pytest.raises(ValueError, match="is not the expected"):
        load_network(rec_copy, expected=TINY)
    other = dict(record, network=TINY.to_dict())
    rec_copy.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="architecture differs"):
        load_network(rec_copy)
    with pytest.raises(FileNotFoundError, match="record .* is missing"):
        load_network(tmp_path / "absent.json")


def test_drobot_methods_register_small_clouds(vessel_subset):
    from RobotSlicer.Logic.registration.pipeline import METHODS, RegistrationOptions, register
    from RobotSlicer.Logic.transforms import Transform

    assert {"drobot-raw", "drobot-spline", "drobot-lddmm"} <= set(METHODS)
    source, target = vessel_subset
    landmarks = source.points[::15]
    before = np.linalg.norm(landmarks - target.points[::15], axis=1).mean()
    opts = RegistrationOptions(drobot=DrobotOptions(smoothing_passes=1, refine=None))
    result = register(source, target, "drobot-spline", opts)
    assert isinstance(result.transform, Transform)
    warped = result.transform.transform_points(landmarks)
    assert warped.shape == landmarks.shape
    after = np.linalg.norm(warped - target.points[::15], axis=1).mean()
    assert after < 0.5 * before, (before, after)
    assert "network" in result.timings_s and result.options.drobot.smoothing_passes == 1
    # the network's spline and the post-processing pass are stored as exponentials of sampled fields (no fold)
    kinds = [type(t).__name__ for t in result.transform.transforms]
    assert kinds == ["AffineTransform", "GridTransform", "GridTransform", "GridTransform"], kinds  # 2 passes
    from RobotSlicer.Logic.outputs.transfer import dense_view

    dense = dense_view(result.transform).transform_points(landmarks)  # what fields and Jacobian maps evaluate
    assert np.linalg.norm(dense - warped, axis=1).mean() < 0.5


def _small_density_options():
    from RobotSlicer.Logic.registration import DensityMethodOptions
    from RobotSlicer.Logic.registration.density import DensityLevel
    from RobotSlicer.Logic.registration.pipeline import RegistrationOptions

    density = DensityMethodOptions(levels=(DensityLevel(8.0, 10.0, 24.0, 30), DensityLevel(5.0, 10.0, 16.0, 30)),
                                   min_voxel=4.0, smoothing_passes=1, spline_reaches=(10.0,))
    return RegistrationOptions(density=density, prealign_points=1500, post_centres=1500)


def test_density_refinement_goes_on_from_the_network_map(vessel_subset):
    """``drobot.refine = "density"`` (the default) with ``refine_start = "network"``: the density fit starts
    from the network's map ``N o A`` (the composed start of its grid transform), lowers its density loss at every
    level, ends closer to the target than the paper's post-processing alone (``refine = None``) on the same pair,
    and phi^{-1} o phi = id."""
    from RobotSlicer.Logic.registration.pipeline import register

    source, target = vessel_subset
    check, truth = source.points[::10], target.points[::10]
    base = _small_density_options()
    paper = register(source, target, "drobot-spline", replace(base, drobot=DrobotOptions(refine=None)))
    refined = register(source, target, "drobot-spline", replace(base, drobot=DrobotOptions(refine_start="network")))
    assert refined.options.drobot.refine == "density"
    stages = [m["stage"] for m in refined.matchings]
    assert stages[-2:] == ["smoothing 1", "spline 1"], stages
    levels = [m for m in refined.matchings if m["stage"].startswith("density sigma")]
    assert len(levels) == 2 and all(m["loss_last"] < m["loss_first"] for m in levels)
    assert {"network", "density"} <= set(refined.timings_s)
    factors = refined.transform.transforms
    assert [type(f).__name__ for f in factors] == ["GridTransform"] * 3, factors  # density fit, smoothing, spline
    start = factors[0].start  # exp(v) o N o A: the network's map is the fit's start
    assert [type(t).__name__ for t in start.transforms] == ["AffineTransform", "GridTransform", "GridTransform"]
    error = {name: np.linalg.norm(r.transform.transform_points(check) - truth, axis=1).mean()
             for name, r in (("paper", paper), ("refined", refined))}
    assert error["refined"] < 0.8 * error["paper"], error
    back = refined.transform.inverse_points(refined.transform.transform_points(check))
    np.testing.assert_allclose(back, check, atol=0.05)


def test_density_refinement_keeps_the_start_of_lower_mismatch(vessel_subset, monkeypatch):
    """``drobot.refine_start = "best"`` (the default): the velocity is fitted from ``N o A`` and from ``A``, both
    fits are logged with their start, and the corrections go on from the one of lower density mismatch. A network
    map that mirrors the cloud left-right (a start no smooth velocity undoes) loses to ``A``: the result is then the
    ``density`` method's, to float precision, and better than going on from the mirrored start."""
    from RobotSlicer.Logic.drobot import inference
    from RobotSlicer.Logic.registration.pipeline import register
    from RobotSlicer.Logic.transforms import AffineTransform

    source, target = vessel_subset
    check, truth = source.points[::10], target.points[::10]
    base = _small_density_options()
    honest = register(source, target, "drobot-spline", base)  # the shipped network: either start may win
    entry = [m for m in honest.matchings if m["stage"] == "density start"]
    assert len(entry) == 1 and set(entry[0]["mismatch"]) == {"given", "affine"}
    assert entry[0]["chosen"] == min(entry[0]["mismatch"], key=entry[0]["mismatch"].get)
    levels = [m for m in honest.matchings if m["stage"].startswith("density sigma")]
    assert [m["start"] for m in levels] == ["given", "given", "affine", "affine"]

    centre = source.points.mean(0)
    mirror = AffineTransform(np.diag([-1.0, 1.0, 1.0]), [2.0 * centre[0], 0.0, 0.0])
    monkeypatch.setattr(inference, "deep_transform", lambda *args, **kwargs: mirror)
    # raw: the network's map used as it is returned; one pass (two mirrors would be the identity)
    best = register(source, target, "drobot-raw", replace(base, drobot=DrobotOptions(network_passes=1)))
    stuck = register(source, target, "drobot-raw",
                     replace(base, drobot=DrobotOptions(refine_start="network", network_passes=1)))
    density = register(source, target, "density", base)
    entry = [m for m in best.matchings if m["stage"] == "density start"][0]
    assert entry["chosen"] == "affine" and entry["mismatch"]["affine"] < entry["mismatch"]["given"], entry
    assert not any(m["stage"] == "density start" for m in stuck.matchings)
    np.testing.assert_allclose(best.transform.transform_points(check), density.transform.transform_points(check),
                               atol=1e-4)
    error = {name: np.linalg.norm(r.transform.transform_points(check) - truth, axis=1).mean()
             for name, r in (("best", best), ("stuck", stuck))}
    assert error["best"] < 0.5 * error["stuck"], error


def test_density_refinement_chooses_its_start_after_the_screening_levels(vessel_subset, monkeypatch):
    """``drobot.refine_choose_after = k``: both fits run through the first ``k`` levels only, the mismatch is
    scored at the blur of level ``k`` (the first level's for ``k = 0``), and only the chosen fit goes on through
    every level: a mirrored network map loses to ``A`` after one level as after all, and the result is then the
    ``density`` method's."""
    from RobotSlicer.Logic.drobot import inference
    from RobotSlicer.Logic.registration.pipeline import register
    from RobotSlicer.Logic.transforms import AffineTransform

    source, target = vessel_subset
    check = source.points[::10]
    base = _small_density_options()
    centre = source.points.mean(0)
    mirror = AffineTransform(np.diag([-1.0, 1.0, 1.0]), [2.0 * centre[0], 0.0, 0.0])
    monkeypatch.setattr(inference, "deep_transform", lambda *args, **kwargs: mirror)
    density = register(source, target, "density", base)
    sigmas = [lvl.sigma for lvl in base.density.levels]
    for after, expected_sigma in ((1, sigmas[0]), (0, sigmas[0])):
        options = replace(base, drobot=DrobotOptions(refine_choose_after=after, network_passes=1))
        result = register(source, target, "drobot-raw", options)
        entry = [m for m in result.matchings if m["stage"] == "density start"][0]
        assert entry["chosen"] == "affine" and entry["sigma_mm"] == expected_sigma, entry
        levels = [(m["start"], m["sigma_mm"]) for m in result.matchings if m["stage"].startswith("density sigma")]
        given = [(s, sigma) for s, sigma in levels if s == "given"]
        assert given == [("given", sigma) for sigma in sigmas[:after]], levels
        assert [sigma for s, sigma in levels if s == "affine"] == sigmas, levels
        np.testing.assert_allclose(result.transform.transform_points(check),
                                   density.transform.transform_points(check), atol=1e-4)


def test_lddmm_deformation_model_is_a_diffeomorphism_of_the_prediction(tiny_pair):
    torch.manual_seed(2)
    model = DrobotNet(TINY).eval()
    p = tiny_pair
    spline = deep_transform(model, p.moving, p.moving_radius, p.fixed, p.fixed_radius, "spline")
    lddmm = deep_transform(model, p.moving, p.moving_radius, p.fixed, p.fixed_radius, "lddmm")
    pts = p.moving[:50]
    a, b = spline.transform_points(pts), lddmm.transform_points(pts)
    assert np.abs(a - pts).max() > 0.1  # the gated soft correspondences move points from the start
    assert np.linalg.norm(a - b, axis=1).mean() < np.linalg.norm(a - pts, axis=1).mean()
    back = lddmm.inverse_points(b)
    np.testing.assert_allclose(back, pts, atol=1e-2)
    raw = deep_transform(model, p.moving, p.moving_radius, p.fixed, p.fixed_radius, "raw")
    assert raw.transform_points(pts).shape == pts.shape


def test_data_module_never_draws_validation_trees_in_training():
    assert drobot_data.TREE_POOL < drobot_data.VALIDATION_TREE_BASE


def test_training_resumes_exactly(tmp_path: Path, shared):
    """A run resumed from its checkpoint (residual pairs included) ends as the straight run does."""
    from RobotSlicer.Logic.drobot.training import train

    def config(epochs: int) -> TrainConfig:
        return TrainConfig(network=TINY.to_dict(), epochs=epochs, steps_per_epoch=2, lr=1e-3, lr_final=1e-3,
                           n_validation=1, shared=str(shared), prewarp=0.5,
                           data=DataConfig(base_points=3000, shared_fraction=1.0))

    straight = train(config(2), tmp_path / "a")
    # with residual pairs the best checkpoint is the one of the lowest two-pass validation error
    assert straight["best_by"] == "spline2"
    best = json.loads(torch.load(tmp_path / "a" / "best.pt", weights_only=True)["validation"])
    assert best["spline2"] == min(h["val_epe_spline2_mm"] for h in straight["history"])
    train(config(1), tmp_path / "b")
    resumed = train(config(2), tmp_path / "b", resume=True)
    assert [h["step"] for h in resumed["history"]] == [2, 4]
    assert resumed["history"][-1]["loss"] == pytest.approx(straight["history"][-1]["loss"], rel=1e-6)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert len((tmp_path / "b" / "log.jsonl").read_text().splitlines()) == 2


def test_training_continues_from_a_weights_record(tmp_path: Path, shared, monkeypatch):
    """A run started from exported weights (``init``) begins with exactly those weights and counts its steps on
    from the record's step, so that it trains on pairs the first run never drew."""
    from RobotSlicer.Logic.drobot.training import train
    from RobotSlicer.Logic.drobot.weights import export_weights

    def config(**kw) -> TrainConfig:
        return TrainConfig(network=TINY.to_dict(), epochs=1, steps_per_epoch=2, n_validation=1, shared=str(shared),
                           data=DataConfig(base_points=3000, shared_fraction=1.0), **kw)

    train(config(), tmp_path / "first")
    record = export_weights(tmp_path / "first" / "best.pt", tmp_path / "w" / "tiny.pt")
    assert record["step"] == 2
    import RobotSlicer.Logic.drobot.training as training

    seeds: list[int] = []
    real_make_pair = training.make_pair

    def spy(seed, *args):
        seeds.append(seed)
        return real_make_pair(seed, *args)

    init = str(tmp_path / "w" / "tiny.json")
    start = load_network(init, expected=TINY)[0].state_dict()
    monkeypatch.setattr(training, "make_pair", spy)
    run = train(config(init=init, start_step=2), tmp_path / "second")
    monkeypatch.undo()
    assert [h["step"] for h in run["history"]] == [4]
    assert [s for s in seeds if s < drobot_data.VALIDATION_SEED_BASE] == [2, 3]
    second = torch.load(tmp_path / "second" / "last.pt", weights_only=True)["model"]
    assert any(not torch.equal(start[k], second[k]) for k in start)  # it trained
    zero = train(config(init=init, start_step=2, lr=0.0, lr_final=0.0), tmp_path / "frozen")["history"]
    frozen = torch.load(tmp_path / "frozen" / "last.pt", weights_only=True)["model"]
    assert zero[-1]["step"] == 4 and all(torch.equal(start[k], frozen[k]) for k in start)
    other = replace(TINY, hidden=8)
    with pytest.raises(ValueError, match="architecture"):
        train(replace(config(init=init, start_step=2), network=other.to_dict()), tmp_path / "bad")


def test_train_command_refuses_bad_input(tmp_path: Path, capsys, monkeypatch):
    from RobotSlicer.Logic.app.cli import main

    monkeypatch.delenv("ROBOTSLICER_SHARED", raising=False)  # a shared folder the command would check first

    assert main(["train", "--out", str(tmp_path / "run"), "--resume"]) == 2
    assert "--resume: no checkpoint" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "run"), "--epochs", "0"]) == 2
    assert main(["train", "--network", "tpu"]) == 2
    capsys.readouterr()
    assert main(["train", "--out", str(tmp_path / "run"), "--init", str(tmp_path / "none.json")]) == 2
    assert "none.json is missing" in capsys.readouterr().err
    for args in (["--prewarp", "1.5"], ["--resume", "--prewarp", "0.5"]):
        assert main(["train", "--out", str(tmp_path / "run"), *args]) == 2
        assert "--prewarp" in capsys.readouterr().err, args


def test_pair_workers_and_time_limit_leave_the_run_unchanged(tmp_path: Path, shared):
    """Pairs generated ahead in worker processes are those of the serial run (same losses, same weights), and a
    run stopped by its time limit resumes to the same end."""
    from RobotSlicer.Logic.drobot.training import train

    config = TrainConfig(network=TINY.to_dict(), epochs=2, steps_per_epoch=2, lr=1e-3, lr_final=1e-3,
                         n_validation=1, shared=str(shared), data=DataConfig(base_points=3000, shared_fraction=0.5))
    serial = train(config, tmp_path / "serial")
    ahead = train(config, tmp_path / "ahead", workers=2)
    assert serial["stopped"] == ahead["stopped"] == "done"
    assert [h["loss"] for h in ahead["history"]] == pytest.approx([h["loss"] for h in serial["history"]], rel=1e-6)
    a = torch.load(tmp_path / "serial" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "ahead" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    limited = train(config, tmp_path / "limited", time_limit_s=1e-3)
    assert limited["stopped"] == "time limit" and [h["step"] for h in limited["history"]] == [2]
    resumed = train(config, tmp_path / "limited", resume=True)
    assert resumed["stopped"] == "done" and [h["step"] for h in resumed["history"]] == [2, 4]
    c = torch.load(tmp_path / "limited" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(ValueError, match="workers"):
        train(config, tmp_path / "bad", workers=-1)


def test_train_command_refuses_bad_workers_and_time_limit(tmp_path: Path, capsys):
    from RobotSlicer.Logic.app.cli import main

    assert main(["train", "--out", str(tmp_path / "run"), "--data-workers", "-1"]) == 2
    assert "--data-workers" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "run"), "--time-limit", "0"]) == 2
    assert "--time-limit" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "run"), "--ct-fraction", "1.5"]) == 2
    assert "--ct-fraction" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "run"), "--resume", "--ct-fraction", "0.5"]) == 2
    assert "--ct-fraction: a resumed run" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_ct_particle_pairs_carry_the_ct_motion(vessel_pair):
    """A ``ct`` pair is two independent extractions (exhale, inhale) of one synthetic CT pair: the moving particles
    moved by their ground truth lie on the fixed particles, much nearer than unmoved or moved the wrong way; with
    ``ct_fraction`` the other pairs are drawn exactly as without it."""
    from scipy.spatial import cKDTree

    size = (96, 96, 48)
    cfg = DataConfig(n_points=2048, base_points=3000, ct_fraction=1.0, ct_size=size, prealign=False)
    pair = make_pair(3, cfg)
    assert pair.kind == "ct" and pair.moving.shape == pair.fixed.shape == pair.flow.shape == (2048, 3)
    assert (pair.moving_radius > 0).all() and (pair.fixed_radius > 0).all()
    np.testing.assert_array_equal(pair.flow, make_pair(3, cfg).flow)
    tree = cKDTree(pair.fixed)
    moved, still, wrong = (float(np.median(tree.query(pts)[0]))
                           for pts in (pair.moving + pair.flow, pair.moving, pair.moving - pair.flow))
    assert np.linalg.norm(pair.flow, axis=1).mean() > 5.0
    assert moved < 0.6 * still and moved < 0.5 * wrong, (moved, still, wrong)
    ct = drobot_data.ct_particle_pair(drobot_data.VALIDATION_TREE_BASE, size)
    assert len(ct.exhale) != len(ct.inhale)  # two extractions, not one cloud resampled
    mixed = replace(cfg, n_points=200, ct_fraction=0.5, prealign=True, shared_fraction=0.5)
    plain = replace(mixed, ct_fraction=0.0)
    kinds = []
    for seed in range(8):
        a = make_pair(seed, mixed, vessel_pair[0])
        kinds.append(a.kind)
        b = make_pair(seed, plain, vessel_pair[0])
        assert b.kind != "ct"
        if a.kind != "ct":
            np.testing.assert_array_equal(a.flow, b.flow)
        else:
            assert b.kind == "grown"  # the shared tree is drawn first: ct pairs replace grown trees only
    assert {"ct", "shared"} <= set(kinds), kinds
    with pytest.raises(ValueError, match="ct_fraction"):
        DataConfig(ct_fraction=1.5)


def test_residual_pairs_move_the_moving_points_part_of_the_way():
    """``prewarp``: a step's pair is ``(x + a u, (1 - a) u)`` with ``a`` in ``prewarp_fraction`` for a share
    ``prewarp`` of the steps, the same targets ``x + u``; a function of (seed, step); ``prewarp = 0`` changes
    nothing."""
    from RobotSlicer.Logic.drobot.training import residual_pair

    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(0)) * 40.0
    u = torch.randn(50, 3, generator=torch.Generator().manual_seed(1)) * 5.0
    plain = TrainConfig()
    assert residual_pair(plain, 7, x, u) == (x, u)
    config = TrainConfig(prewarp=0.5, prewarp_fraction=(0.3, 0.9))
    moved = 0
    for step in range(200):
        x2, u2 = residual_pair(config, step, x, u)
        torch.testing.assert_close(x2 + u2, x + u)
        a = float((x2 - x).norm() / u.norm())
        if a > 0:
            moved += 1
            assert 0.3 - 1e-6 <= a <= 0.9 + 1e-6
            torch.testing.assert_close(x2 - x, a * u, rtol=1e-5, atol=1e-5)
        x3, _ = residual_pair(config, step, x, u)
        torch.testing.assert_close(x3, x2)
    assert 70 <= moved <= 130, moved
    assert TrainConfig.from_dict(config.to_dict()) == config
    for bad in ({"prewarp": 1.5}, {"prewarp_fraction": (0.5, 1.0)}, {"prewarp_fraction": (0.6, 0.2)}):
        with pytest.raises(ValueError, match="prewarp"):
            TrainConfig(**bad)


def test_network_passes_run_the_network_again_on_the_moved_cloud(vessel_subset):
    """``drobot.network_passes = 2``: ``N = N_2 o N_1``, ``N_1`` the one-pass map and ``N_2`` the network on the
    moving cloud moved by ``A`` then ``N_1``."""
    from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, register

    source, target = vessel_subset
    check = source.points[::10]
    maps = {}
    for passes in (1, 2):
        opts = RegistrationOptions(drobot=DrobotOptions(smoothing_passes=0, refine=None, network_passes=passes))
        maps[passes] = register(source, target, "drobot-raw", opts).transform
    one, two = maps[1], maps[2]
    kinds = [type(t).__name__ for t in two.transforms]
    assert kinds == ["AffineTransform", "NearestNeighbourTransform", "NearestNeighbourTransform"], kinds
    first = two.transforms[0].then(two.transforms[1])
    np.testing.assert_allclose(first.transform_points(check), one.transform_points(check), atol=1e-9)
    assert not np.allclose(two.transform_points(check), one.transform_points(check), atol=1e-3)
    with pytest.raises(ValueError, match="network_passes"):
        DrobotOptions(network_passes=0)
