r"""The paper's augmentation of lung vessel clouds (Suppl. ``sec:suppl_synth_data``, steps 1 to 4.b), in mm.

A real (or synthetic) vessel cloud becomes a training pair with dense ground truth:

1. **Voxel-grid sampling** (:func:`voxel_grid_resample`): one mass-weighted barycenter per cubic cell of side
   ``s_voxelgrid``, carrying the summed weights of the cell.
2. **Local deformation** (:func:`local_deformation`): ``C = 1000`` control points ``x_c`` drawn uniformly from the
   cloud; local covariances in an isotropic Gaussian window; eigenvalues ``e_c^k`` normalised, floored at 0.2 and
   normalised again; ``Sigma_c = sum_k (s_local e_c^k)^2 v_c^k v_c^k^T`` (``s_local = 4`` mm); a second pass with the
   anisotropic window ``k_{Sigma_c}``; displacements ``Delta x_c`` uniform in the ball of radius ``d_local = 3`` mm,
   spread to every point by the anisotropic Nadaraya--Watson interpolator (Eq. in step 2.7)::

       x_i <- x_i + sum_c k_{Sigma_c}(x_c, x_i) Delta x_c / sum_c k_{Sigma_c}(x_c, x_i),
       k_{Sigma}(x_c, x) = exp(-(x - x_c)^T Sigma^-1 (x - x_c) / 2).

3. **Global deformation** (:func:`global_deformation`): control points from a voxel grid of spacing
   ``s_global = 90`` mm, displacements uniform in the ball of radius ``d_global``, interpolated with an isotropic
   Gaussian Nadaraya--Watson kernel of deviation ``sigma_global`` (25 / 25 mm for the target, 8 / 15 mm for the
   source's own augmentation).
4. a. **Radius distortion** (:func:`distort_radius`): ``alpha_i <- alpha_i + U[-s_radius alpha_i, s_radius
   alpha_i]``, ``s_radius = 0.1``, on the radius and the weights (the RobOT masses) of the target.
   b. **Inconsistent sampling**: ``N = M = 60k`` points drawn independently from the source and the target; the
   ground-truth flow stays attached to the source sample.

Choices where the paper is silent or ambiguous are parameters (:class:`AugmentationParameters`): the isotropic
window of the first covariance pass (``window_sigma``, default 2 mm as the authors' code), the voxel-grid cell
(the paper's "0.03 mm" is read as a unit slip; default 1 mm, about the particle spacing) and the eigenvalue floor,
applied to the norm-normalised eigenvalues (a floor on raw variances would depend on the unit).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..arrays import check_non_negative, check_positive
from ..cloud import VesselCloud
from ..errors import InputError
from ..kernels import nadaraya_watson, vessel_covariances


@dataclass(frozen=True)
class AugmentationParameters:
    """Parameters of the augmentation, paper values by default (lengths in mm)."""

    voxel_spacing: float = 1.0
    n_control: int = 1000
    s_local: float = 4.0
    d_local: float = 3.0
    eigenvalue_min: float = 0.2
    window_sigma: float = 2.0
    second_pass: bool = True
    global_spacing: float = 90.0
    d_global: float = 25.0
    sigma_global: float = 25.0
    source_d_global: float = 8.0
    source_sigma_global: float = 15.0
    s_radius: float = 0.1
    n_points: int = 60_000

    def __post_init__(self) -> None:
        for name in ("voxel_spacing", "s_local", "window_sigma", "global_spacing", "sigma_global",
                     "source_sigma_global"):
            check_positive(getattr(self, name), name)
        for name in ("d_local", "d_global", "source_d_global", "s_radius"):
            check_non_negative(getattr(self, name), name)
        if not 0.0 < self.eigenvalue_min <= 1.0:
            raise InputError(f"eigenvalue_min: must lie in (0, 1], got {self.eigenvalue_min}")
        if self.s_radius >= 1.0:
            raise InputError(f"s_radius: must be < 1 (radii stay positive), got {self.s_radius}")
        for name in ("n_control", "n_points"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: must be >= 1, got {getattr(self, name)}")


# ------------------------------------------------------------------------------------ 1. voxel-grid sampling
def _base_weights(cloud: VesselCloud) -> np.ndarray:
    """The cloud's point masses before normalisation: ``weights``, else ``radius``, else ones."""
    if cloud.weights is not None:
        return cloud.weights
    if cloud.radius is not None:
        return cloud.radius
    return np.ones(len(cloud))


def voxel_grid_resample(cloud: VesselCloud, spacing: float) -> VesselCloud:
    """One barycenter per cubic cell of side ``spacing`` mm (step 1).

    Each output point is the mass-weighted mean of the points in its cell, with ``weights`` the summed masses
    (``weights``, else ``radius``, else 1 per point) and ``radius`` the mass-weighted mean radius. Other per-point
    arrays are dropped (they have no meaning for a merged point).
    """
    h = check_positive(spacing, "spacing")
    if len(cloud) == 0:
        raise InputError("cloud: the vessel cloud is empty")
    w = _base_weights(cloud)
    cells = np.floor((cloud.points - cloud.points.min(axis=0)) / h).astype(np.int64)
    extent = cells.max(axis=0) + 1
    _, inverse = np.unique((cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2], return_inverse=True)
    total = np.bincount(inverse, weights=w)
    count = np.bincount(inverse).astype(np.float64)
    massless = total <= 0  # cells whose points all have zero mass take the plain mean
    wts = np.where(massless[inverse], 1.0, w)
    norm = np.where(massless, count, total)
    centers = np.stack([np.bincount(inverse, weights=wts * cloud.points[:, k]) for k in range(3)], 1) / norm[:, None]
    radius = None
    if cloud.radius is not None:
        radius = np.bincount(inverse, weights=wts * cloud.radius) / norm
    weights = total if cloud.weights is not None or cloud.radius is not None else count
    return VesselCloud(centers, radius=radius, weights=weights)


# ---------------------------------------------------------------------------------- 2. local deformation
def uniform_ball(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` vectors drawn uniformly in the 3D ball of ``radius`` mm, (n, 3)."""
    direction = rng.standard_normal((n, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    return direction * (radius * np.cbrt(rng.uniform(size=(n, 1))))


def local_deformation(cloud: VesselCloud, rng: np.random.Generator, *, n_control: int = 1000, s_local: float = 4.0,
                      d_local: float = 3.0, eigenvalue_min: float = 0.2, window_sigma: float = 2.0,
                      second_pass: bool = True) -> np.ndarray:
    """The vessel-preserving local displacement of every point (step 2), (N, 3) mm."""
    check_non_negative(d_local, "d_local")
    if int(n_control) < 1:
        raise InputError(f"n_control: must be >= 1, got {n_control}")
    pts = cloud.points
    control = pts[rng.choice(len(pts), size=min(int(n_control), len(pts)), replace=False)]
    sigma = vessel_covariances(pts, control, _base_weights(cloud), s_local=s_local, eigenvalue_min=eigenvalue_min,
                               window_sigma=window_sigma, second_pass=second_pass)
    return nadaraya_watson(pts, control, uniform_ball(len(control), d_local, rng), sigma)


# --------------------------------------------------------------------------------- 3. global deformation
def global_deformation(cloud: VesselCloud, rng: np.random.Generator, *, spacing: float = 90.0,
                       d_global: float = 25.0, sigma_global: float = 25.0) -> np.ndarray:
    """The smooth large-scale displacement of every point (step 3), (N, 3) mm.

    Control points: :func:`voxel_grid_resample` of the cloud with cells of ``spacing`` mm; displacements uniform
    in the ball of radius ``d_global``; isotropic Gaussian Nadaraya--Watson interpolation of deviation
    ``sigma_global``.
    """
    check_non_negative(d_global, "d_global")
    sig = check_positive(sigma_global, "sigma_global")
    control = voxel_grid_resample(cloud, spacing).points
    cov = np.broadcast_to(np.eye(3) * sig * sig, (len(control), 3, 3))
    return nadaraya_watson(cloud.points, control, uniform_ball(len(control), d_global, rng), cov)


# ----------------------------------------------------------------------------------- 4. property distortion
def distort_radius(cloud: VesselCloud, s_radius: float, rng: np.random.Generator) -> VesselCloud:
    """Multiply radius and weights by ``1 + U[-s_radius, s_radius]`` (step 4.a), independently per point."""
    s = check_non_negative(s_radius, "s_radius")
    if s >= 1.0:
        raise InputError(f"s_radius: must be < 1 (radii stay positive), got {s_radius}")
    factor = 1.0 + rng.uniform(-s, s, size=len(cloud))
    return VesselCloud(cloud.points, None if cloud.radius is None else cloud.radius * factor,
                       None if cloud.weights is None else cloud.weights * factor, dict(cloud.arrays))


@dataclass
class AugmentedPair:
    """A synthetic training pair with dense ground truth (mm, LPS).

    Attributes
    ----------
    source, target : VesselCloud
        The independently sampled source and target clouds (step 4.b).
    flow : (N, 3) float64
        Ground truth: ``source.points + flow`` is where each source point lies in the target's frame.
    source_index, target_index : (N,), (M,) int64
        Indices of the samples in the voxel-grid cloud of step 1 (equal indices: the same physical point).
    """

    source: VesselCloud
    target: VesselCloud
    flow: np.ndarray
    source_index: np.ndarray
    target_index: np.ndarray
    parameters: dict


def augment_pair(cloud: VesselCloud, seed: int = 0,
                 parameters: AugmentationParameters | None = None) -> AugmentedPair:
    """Steps 1 to 4.b: a (source, target) pair from one vessel cloud, reproducible from ``seed``.

    The source is the voxel-grid cloud ``x`` with its own small global deformation, ``s = x + G_s(x)``; the target
    is ``t = u + G_t(u)`` with ``u = s + L(s)`` (local, then global deformation) and distorted radii; the flow of
    source point ``i`` is ``t_i - s_i``.
    """
    p = AugmentationParameters() if parameters is None else parameters
    rng = np.random.default_rng(seed)
    base = voxel_grid_resample(cloud, p.voxel_spacing)
    source = VesselCloud(base.points + global_deformation(base, rng, spacing=p.global_spacing,
                                                          d_global=p.source_d_global,
                                                          sigma_global=p.source_sigma_global),
                         base.radius, base.weights)
    moved = VesselCloud(source.points + local_deformation(
        source, rng, n_control=p.n_control, s_local=p.s_local, d_local=p.d_local, eigenvalue_min=p.eigenvalue_min,
        window_sigma=p.window_sigma, second_pass=p.second_pass), source.radius, source.weights)
    target = distort_radius(
        VesselCloud(moved.points + global_deformation(moved, rng, spacing=p.global_spacing, d_global=p.d_global,
                                                      sigma_global=p.sigma_global), moved.radius, moved.weights),
        p.s_radius, rng)
    n = min(int(p.n_points), len(base))
    i_src = np.sort(rng.choice(len(base), size=n, replace=False))
    i_tgt = np.sort(rng.choice(len(base), size=n, replace=False))
    return AugmentedPair(source.subset(i_src), target.subset(i_tgt), target.points[i_src] - source.points[i_src],
                         i_src, i_tgt, {"seed": int(seed), **asdict(p)})
