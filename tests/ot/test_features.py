"""Geometric features of the RobOT cost: radius and local direction, the same for particles and bare clouds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from RobotSlicer.Logic import backends
from RobotSlicer.Logic.app.config import build_config, merged, to_dict
from RobotSlicer.Logic.cloud import VesselCloud
from RobotSlicer.Logic.ot.features import (
    FeatureOptions,
    cloud_features,
    direction_embedding,
    local_directions,
    point_features,
    radius_feature,
)
from RobotSlicer.Logic.ot.matching import RobotMatching
from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, Run, register

ON = FeatureOptions(radius=2.0, direction=3.0)


@pytest.fixture
def no_keops(monkeypatch):
    """Exact reductions on chunked torch: no KeOps compilation for each feature dimension."""
    monkeypatch.setattr(backends, "keops_available", lambda: False)


def _unit(rng, n):
    d = rng.standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_features_of_particles_equal_those_of_the_bare_cloud(vessel_subset):
    # CT particles carry hevec0 (and other arrays): the features ignore them and use the PCA of the neighbours
    source, _ = vessel_subset
    rng = np.random.default_rng(0)
    particles = VesselCloud(source.points, source.radius, source.weights,
                            {"hevec0": _unit(rng, len(source)).astype(np.float32),
                             "scale": rng.random(len(source)).astype(np.float32)})
    bare = VesselCloud(source.points.copy(), source.radius.copy())
    a, b = cloud_features(particles, ON), cloud_features(bare, ON)
    assert a.shape == (len(source), ON.dimension) == (len(source), 9)
    assert np.array_equal(a, b)
    assert np.array_equal(a[:, :3], source.points)
    # and so does the registration run, which subsamples and computes them on the matched points
    opts = RegistrationOptions(features=ON, max_points=1000)
    q_particles = Run(particles, particles, opts, None).q
    q_bare = Run(bare, bare, RegistrationOptions(features=ON, max_points=1000), None).q
    assert torch.equal(q_particles, q_bare)


def test_direction_embedding_is_sign_invariant_and_gives_twice_the_squared_sine():
    rng = np.random.default_rng(1)
    d1, d2 = _unit(rng, 500), _unit(rng, 500)
    f1, f2 = direction_embedding(d1), direction_embedding(d2)
    assert np.allclose(direction_embedding(-d1), f1)
    assert np.allclose(direction_embedding(3.0 * d1), f1)  # the direction, not its length
    cos = np.abs((d1 * d2).sum(1))
    assert np.allclose(((f1 - f2) ** 2).sum(1), 2 * (1 - cos**2))
    # an isometric image of d d^T (its 6 unique entries, off-diagonals times sqrt(2)), minus its constant part
    six = np.stack([d1[:, 0] ** 2, d1[:, 1] ** 2, d1[:, 2] ** 2, *(np.sqrt(2) * d1[:, i] * d1[:, j]
                                                                   for i, j in ((0, 1), (0, 2), (1, 2)))], 1)
    six2 = np.stack([d2[:, 0] ** 2, d2[:, 1] ** 2, d2[:, 2] ** 2, *(np.sqrt(2) * d2[:, i] * d2[:, j]
                                                                    for i, j in ((0, 1), (0, 2), (1, 2)))], 1)
    assert np.allclose(((six - six2) ** 2).sum(1), ((f1 - f2) ** 2).sum(1))
    # perpendicular vessels cost s_d^2 in the matching cost |p - q|^2 / 2 (s_d in mm)
    opts = FeatureOptions(direction=3.0, neighbours=3)
    x = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 10, 0], [0, 11, 0], [0, 12, 0]])
    p = point_features(x, None, opts)
    assert np.isclose(((p[0, 3:] - p[3, 3:]) ** 2).sum() / 2, 9.0)


def test_local_direction_follows_a_noisy_vessel_and_ignores_the_order_of_points():
    rng = np.random.default_rng(2)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    t = np.linspace(0, 60, 61)
    points = t[:, None] * axis + 0.1 * rng.standard_normal((61, 3))
    d = local_directions(points, 8)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.abs(d @ axis).min() > 0.99
    perm = rng.permutation(61)
    assert np.allclose(direction_embedding(local_directions(points[perm], 8)), direction_embedding(d)[perm])


def test_radius_feature_is_the_centred_log_radius():
    r = np.array([0.5, 1.0, 2.0, 4.0, 1.0])
    assert np.allclose(radius_feature(r), np.log(r))  # median radius 1 mm
    assert np.allclose(radius_feature(3 * r), radius_feature(r))  # a global change of calibre costs nothing
    assert np.isfinite(radius_feature(np.array([0.0, 1.0, 1.0]))).all()  # floored, not log(0)


def test_bad_input_names_the_argument():
    x = np.random.default_rng(3).standard_normal((20, 3))
    with pytest.raises(ValueError, match="radius"):
        point_features(x, np.ones(19), FeatureOptions(radius=1.0))
    with pytest.raises(ValueError, match="radius"):
        point_features(x, np.r_[np.ones(19), np.nan], FeatureOptions(radius=1.0))
    with pytest.raises(ValueError, match="radius"):
        point_features(x, None, FeatureOptions(radius=1.0))
    with pytest.raises(ValueError, match="points"):
        point_features(np.r_[x, [[np.nan, 0, 0]]], None, FeatureOptions(direction=1.0))
    with pytest.raises(ValueError, match="points"):
        point_features(x[:, :2], None, FeatureOptions(direction=1.0))
    with pytest.raises(ValueError, match="directions"):
        direction_embedding(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="features.direction"):
        FeatureOptions(direction=-1.0)
    with pytest.raises(ValueError, match="features.neighbours"):
        FeatureOptions(neighbours=2)
    # the matching layer: features of the wrong length or dimension
    layer = RobotMatching(blur=1.0, reach=5.0, backend="tensorized")
    p = point_features(x, None, FeatureOptions(direction=1.0))
    with pytest.raises(ValueError, match="p:"):
        layer.match(x, x, p=p[:-1], q=p)
    with pytest.raises(ValueError, match="p, q"):
        layer.match(x, x, p=p, q=p[:, :5])
    with pytest.raises(ValueError, match="p, q"):
        layer.match(x, x, p=p)


@pytest.mark.parametrize(("blur", "reach"), [(2.0, 10.0), (1.0, 5.0)])
def test_sparse_backend_with_features_equals_tensorized(vessel_pair, no_keops, blur, reach):
    # 600 points of one lung region, D = 3 + 1 + 5 = 9; unbalanced, where the dense reference converges in a few
    # iterations (checked once at 1,000 points, also balanced: p99 of |dv| 0.004 mm at blur 2 mm balanced, 0.001 mm at
    # blur 1 mm, reach 5 mm)
    source, target = vessel_pair
    idx = np.sort(np.argsort(np.linalg.norm(source.points - source.points.mean(0), axis=1))[:600])
    src, tgt = source.subset(idx), target.subset(idx)
    p, q = torch.tensor(cloud_features(src, ON)), torch.tensor(cloud_features(tgt, ON))
    x, y = torch.tensor(src.points), torch.tensor(tgt.points)
    a, b = torch.tensor(src.masses()), torch.tensor(tgt.masses())
    ref = RobotMatching(blur=blur, reach=reach, backend="tensorized", tol=1e-5, max_iter=5000).match(
        x, y, alpha=a, beta=b, p=p, q=q)
    got = RobotMatching(blur=blur, reach=reach, backend="sparse", tol=1e-5, max_iter=5000).match(
        x, y, alpha=a, beta=b, p=p, q=q)
    assert got.potentials.backend == "sparse+sparse" and got.potentials.converged and ref.potentials.converged
    dv = (got.v - ref.v).norm(dim=1).numpy()
    assert np.quantile(dv, 0.99) <= 0.05 and dv.max() <= 0.1, (np.quantile(dv, 0.99), dv.max())
    assert float((got.w - ref.w).abs().max() / ref.w.abs().max()) <= 1e-3
    # the features change the matching: not the same as the positions alone
    plain = RobotMatching(blur=blur, reach=reach, backend="sparse", tol=1e-5, max_iter=5000).match(
        x, y, alpha=a, beta=b)
    assert float((plain.v - ref.v).norm(dim=1).mean()) > 0.05


def test_registration_options_carry_features_through_config_and_describe():
    config = build_config("lung", [{"registration": {"features": {"radius": 2, "direction": 3.0}}}])
    feats = config.registration.features
    assert feats == FeatureOptions(radius=2.0, direction=3.0) and feats.enabled
    saved = json.loads(json.dumps(to_dict(config)))
    assert saved["registration"]["features"] == {"radius": 2.0, "direction": 3.0, "neighbours": 8}
    saved.pop("method")
    assert build_config("lung", [saved]).registration == config.registration
    assert config.registration.describe()["features"] == saved["registration"]["features"]
    assert not RegistrationOptions().features.enabled  # default off
    with pytest.raises(ValueError, match="features.direction"):
        merged(RegistrationOptions(), {"features": {"direction": -2.0}})
    with pytest.raises(ValueError, match="unknown parameter"):
        merged(RegistrationOptions(), {"features": {"angle": 2.0}})


@pytest.mark.parametrize("method", ["srobot-spline", "density"])
def test_registration_with_features_recovers_the_deformation(vessel_subset, no_keops, method):
    source, target = vessel_subset
    opts = RegistrationOptions(features=ON, spline_reaches=(10.0,), iterations=2, prealign_points=1000)
    if method == "density":
        from RobotSlicer.Logic.registration.density import DensityLevel, DensityOptions

        opts = RegistrationOptions(features=ON, iterations=2, prealign_points=1000,
                                   density=DensityOptions(levels=(DensityLevel(8.0, 8.0, 24.0, 20),)))
    result = register(source, target, method, opts)
    warped = np.asarray(result.transform.transform_points(torch.as_tensor(source.points)))
    before = np.linalg.norm(source.points - target.points, axis=1).mean()
    after = np.linalg.norm(warped - target.points, axis=1).mean()
    assert after < 0.6 * before, (before, after)
    assert "features" in result.timings_s
