r"""Geometric features of vessel points for the RobOT cost (paper Sec. 2, Eq. with features).

The matching layer (:mod:`~RobotSlicer.Logic.ot.matching`) takes a feature vector per point and the cost
``|p_i - q_j|^2 / 2``. With the feature vectors built here::

    p_i = [x_i, s_r f_r(i), s_d F(d_i)]

the cost of a pair is, in mm^2::

    C_ij = |x_i - y_j|^2 / 2  +  s_r^2 (f_r(i) - f_r(j))^2 / 2  +  s_d^2 sin^2(angle(d_i, d_j))

- ``f_r = log(radius) - median(log radius)`` of its own cloud (dimensionless; the median removes a global change of
  calibre between the two scans, such as inhale vessels being wider). ``s_r`` (mm, ``radius``) is the displacement
  whose cost equals that of a factor e between the two radii (a factor 2: ``0.69 s_r``).
- ``d_i``: the local vessel direction, the principal axis of the covariance of the ``neighbours`` nearest points
  (scipy's cKDTree) -- a PCA computed the same way for every cloud, CT particles (whose ``hevec0`` array is ignored)
  and plain clouds alike, and for the warped moving points. ``F(d)`` is the sign-invariant embedding of ``d d^T``:
  its 6 unique entries (off-diagonals times sqrt(2), so that ``|F(d1) - F(d2)|^2 = |d1 d1^T - d2 d2^T|_F^2 =
  2 sin^2(angle)``), written in an orthonormal basis of the 5-dimensional space of trace-zero symmetric matrices
  (``d d^T`` has trace 1: the sixth coordinate is constant), which keeps the distances and saves the sparse backend a
  dimension. ``s_d`` (mm, ``direction``) is the displacement whose cost equals that of perpendicular vessels.

A scale of 0 leaves its feature out; with both at 0 the cost is the plain ``|x_i - y_j|^2 / 2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..cloud import VesselCloud
from ..errors import InputError

#: Radii below this (mm) are raised to it before the logarithm (a radius of 0 in a file).
RADIUS_FLOOR_MM = 0.05


@dataclass(frozen=True)
class FeatureOptions:
    """Scales of the geometric features in the RobOT cost (mm-equivalents; 0: feature off; see module docstring).

    ``radius``: s_r, mm per unit of log radius. ``direction``: s_d, mm for perpendicular vessels.
    ``neighbours``: points (the point itself included) of the PCA of the local direction.
    """

    radius: float = 0.0
    direction: float = 0.0
    neighbours: int = 8

    def __post_init__(self) -> None:
        for name in ("radius", "direction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < math.inf:
                raise InputError(f"features.{name}: expected a scale >= 0 (mm), got {value!r}")
        k = self.neighbours
        if isinstance(k, bool) or not isinstance(k, int) or k < 3:
            raise InputError(f"features.neighbours: expected an integer >= 3, got {k!r}")

    @property
    def enabled(self) -> bool:
        return self.radius > 0 or self.direction > 0

    @property
    def dimension(self) -> int:
        """D of the feature vectors: 3 + 1 (radius) + 5 (direction)."""
        return 3 + (self.radius > 0) + 5 * (self.direction > 0)


def local_directions(points: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """(N, 3) unit vectors: the principal axis of the covariance of each point's ``neighbours`` nearest points
    (itself included), sign arbitrary. Fewer points than ``neighbours``: all of them."""
    points = _points(points, "points")
    n = len(points)
    if n < 2:
        raise InputError(f"points: at least two points are needed for a local direction, got {n}")
    k = min(int(neighbours), n)
    _, idx = cKDTree(points).query(points, k=k)
    local = points[idx]
    local = local - local.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local)
    _, vec = np.linalg.eigh(cov)
    return np.ascontiguousarray(vec[:, :, -1])


def direction_embedding(directions: np.ndarray) -> np.ndarray:
    """(N, 5) sign-invariant embedding of unit directions: ``|F(d1) - F(d2)|^2 = 2 sin^2(angle(d1, d2))``.

    The coordinates of ``d d^T`` in an orthonormal basis (Frobenius) of the trace-zero symmetric 3 x 3 matrices:
    ``(d0^2 - d1^2) / sqrt(2)``, ``(d0^2 + d1^2 - 2 d2^2) / sqrt(6)``, ``sqrt(2) d0 d1``, ``sqrt(2) d0 d2``,
    ``sqrt(2) d1 d2``. Directions need not be normalised (they are here); a zero vector is refused.
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise InputError(f"directions: expected an (N, 3) array, got shape {d.shape}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if not np.isfinite(d).all() or (norm == 0).any():
        raise InputError("directions: NaN, infinite or zero vectors")
    d = d / norm
    s2 = math.sqrt(2.0)
    return np.stack([(d[:, 0] ** 2 - d[:, 1] ** 2) / s2,
                     (d[:, 0] ** 2 + d[:, 1] ** 2 - 2 * d[:, 2] ** 2) / math.sqrt(6.0),
                     s2 * d[:, 0] * d[:, 1], s2 * d[:, 0] * d[:, 2], s2 * d[:, 1] * d[:, 2]], axis=1)


def radius_feature(radius: np.ndarray, n: int | None = None) -> np.ndarray:
    """(N,) ``log(radius) - median(log radius)`` (radii floored at ``RADIUS_FLOOR_MM``)."""
    r = np.asarray(radius, dtype=np.float64).reshape(-1) if radius is not None else None
    if r is None:
        raise InputError("radius: the radius feature needs a radius per point; this cloud has none")
    if n is not None and r.shape[0] != n:
        raise InputError(f"radius: expected {n} values (one per point), got {r.shape[0]}")
    if not np.isfinite(r).all() or (r < 0).any():
        raise InputError("radius: values must be finite and non-negative (NaN or negative radius)")
    log_r = np.log(np.maximum(r, RADIUS_FLOOR_MM))
    return log_r - (np.median(log_r) if len(log_r) else 0.0)


def point_features(points: np.ndarray, radius: np.ndarray | None, options: FeatureOptions) -> np.ndarray:
    """(N, D) feature vectors ``[x, s_r f_r, s_d F(d)]`` (mm) of the points of one cloud (see module docstring)."""
    x = _points(points, "points")
    parts = [x]
    if options.radius > 0:
        parts.append(options.radius * radius_feature(radius, len(x))[:, None])
    if options.direction > 0:
        parts.append(options.direction * direction_embedding(local_directions(x, options.neighbours)))
    return np.hstack(parts)


def cloud_features(cloud: VesselCloud, options: FeatureOptions) -> np.ndarray:
    """:func:`point_features` of a :class:`VesselCloud` (its ``points`` and ``radius``; other arrays unused)."""
    return point_features(cloud.points, cloud.radius, options)


def _points(points: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"{name}: expected an (N, 3) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise InputError(f"{name}: NaN or infinite coordinates")
    return x
