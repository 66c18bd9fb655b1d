"""The peers of ``bench/real_lung.py`` (CPD, ICP) on a known transform of 500 points, and the TRE summary."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from RobotSlicer.Logic.outputs.evaluation import tre_summary


@pytest.fixture(scope="module")
def real_lung():
    path = Path(__file__).resolve().parents[2] / "bench" / "real_lung.py"
    spec = importlib.util.spec_from_file_location("bench_real_lung", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    """Points in an anisotropic ellipsoid (mm), lung-sized."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u *= rng.uniform(0, 1, n)[:, None] ** (1 / 3) / np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.array([60.0, 45.0, 80.0]) + np.array([10.0, -20.0, 5.0])


def _rotation(deg: float, axis: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


AFFINE = _rotation(4.0, np.array([1.0, 2.0, 0.5])) @ np.diag([1.06, 0.96, 1.03])
RIGID = _rotation(4.0, np.array([1.0, 2.0, 0.5]))
SHIFT = np.array([4.0, -3.0, 6.0])


def _errors(transform, moving: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(transform.transform_points(moving)) - fixed, axis=1)


def _needs(package: str) -> None:
    try:
        __import__(package)
    except Exception as exc:  # ImportError, or Open3D's missing system library
        pytest.skip(f"{package} not importable ({exc}); pip install -e '.[bench]'")


def test_icp_affine_recovers_a_known_affine(real_lung):
    moving = _cloud()
    fixed = moving @ AFFINE.T + SHIFT
    assert _errors(real_lung.icp_affine(moving, fixed), moving, fixed).max() < 0.05


def test_icp_rigid_recovers_a_known_rigid_motion(real_lung):
    _needs("open3d")
    moving = _cloud()
    fixed = moving @ RIGID.T + SHIFT
    transform = real_lung.icp_rigid(moving, fixed)
    assert _errors(transform, moving, fixed).max() < 0.05
    np.testing.assert_allclose(transform.matrix.numpy(), RIGID, atol=1e-3)


def test_cpd_affine_recovers_a_known_affine(real_lung):
    _needs("pycpd")
    moving = _cloud()
    fixed = moving @ AFFINE.T + SHIFT
    transform = real_lung.cpd_affine(moving, fixed)
    assert _errors(transform, moving, fixed).mean() < 0.2
    np.testing.assert_allclose(transform.matrix.numpy(), AFFINE, atol=5e-3)


def test_cpd_nonrigid_follows_a_smooth_deformation_and_maps_new_points(real_lung):
    _needs("pycpd")
    moving = _cloud()
    bend = np.stack([3.0 * np.sin(moving[:, 2] / 40.0), 2.0 * np.cos(moving[:, 0] / 50.0), 0 * moving[:, 0]], 1)
    fixed = moving @ AFFINE.T + SHIFT + bend
    transform = real_lung.cpd_nonrigid(moving, fixed)
    before = np.linalg.norm(moving - fixed, axis=1).mean()
    assert _errors(transform, moving, fixed).mean() < 0.1 * before
    # points that CPD never saw (another sample of the same volume) follow the same displacement field
    other = _cloud(200, seed=1)
    truth = other @ AFFINE.T + SHIFT + np.stack([3.0 * np.sin(other[:, 2] / 40.0), 2.0 * np.cos(other[:, 0] / 50.0),
                                                 0 * other[:, 0]], 1)
    assert _errors(transform, other, truth).mean() < 0.1 * np.linalg.norm(other - truth, axis=1).mean()


def test_tre_summary_adds_p95_and_shares_to_tre_stats():
    a = np.zeros((4, 3))
    b = np.array([[1.0, 0, 0], [0, 3.0, 0], [0, 0, 4.0], [6.0, 0, 0]])
    stats = tre_summary(a, b)
    assert stats["mean"] == pytest.approx(3.5) and stats["max"] == pytest.approx(6.0)
    assert stats["under_2mm"] == pytest.approx(0.25) and stats["under_5mm"] == pytest.approx(0.75)
    assert stats["p95"] == pytest.approx(np.percentile([1, 3, 4, 6], 95))
    assert set(tre_summary(a, b, (1.5,))) >= {"p95", "under_1.5mm"}


def test_variants_are_valid_options_of_registered_methods(real_lung):
    """Every variant names a registered method and changes the preset only where it says."""
    from RobotSlicer.Logic.app.config import build_config, merged
    from RobotSlicer.Logic.registration.pipeline import METHODS

    base = build_config("lung").registration
    for name, (method, changes) in real_lung.VARIANTS.items():
        assert method in METHODS and name.startswith(method)
        options = merged(base, changes, "registration")
        changed = {k for k in vars(base) if getattr(options, k) != getattr(base, k)}
        assert changed == set(changes), name
    from RobotSlicer.Logic.registration.options import CORRECTIONS

    post = merged(base, real_lung.VARIANTS["density+post"][1], "registration").density
    assert (post.smoothing_passes, tuple(post.spline_reaches)) == (CORRECTIONS["smoothing_passes"],
                                                                   CORRECTIONS["spline_reaches"])
    assert (base.density.smoothing_passes, base.density.spline_reaches) == (0, ())  # the default: the fit alone
