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
import torch
from scipy.spatial import cKDTree

from ..arrays import check_non_negative, check_positive
from ..cloud import VesselCloud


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
            raise ValueError(f"eigenvalue_min: must lie in (0, 1], got {self.eigenvalue_min}")
        if self.s_radius >= 1.0:
            raise ValueError(f"s_radius: must be < 1 (radii stay positive), got {self.s_radius}")
        for name in ("n_control", "n_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")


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


def _neighbour_pairs(points: np.ndarray, centers: np.ndarray, reach: float,
                     tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All pairs ``(c, i)`` with ``|points_i - centers_c| <= reach``, as two index arrays."""
    tree = cKDTree(points) if tree is None else tree
    lists = tree.query_ball_point(centers, r=reach, return_sorted=False)
    counts = np.fromiter((len(a) for a in lists), dtype=np.int64, count=len(lists))
    c = np.repeat(np.arange(len(centers)), counts)
    i = np.concatenate([np.asarray(a, dtype=np.int64) for a in lists]) if counts.sum() else np.zeros(0, np.int64)
    return c, i


def _weighted_covariances(points: np.ndarray, c: np.ndarray, i: np.ndarray, w: np.ndarray,
                          n_centers: int) -> np.ndarray:
    """Per-center weighted covariance of ``points[i]`` with pair weights ``w``, (C, 3, 3) mm^2."""
    mass = np.bincount(c, weights=w, minlength=n_centers)
    mass = np.where(mass > 0, mass, 1.0)
    mean = np.stack([np.bincount(c, weights=w * points[i, k], minlength=n_centers) for k in range(3)], 1)
    mean /= mass[:, None]
    d = points[i] - mean[c]
    cov = np.empty((n_centers, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(c, weights=w * d[:, a] * d[:, b], minlength=n_centers)
    return cov / mass[:, None, None]


def _anisotropic_covariances(cov: np.ndarray, s_local: float, eigenvalue_min: float) -> np.ndarray:
    """``Sigma_c = sum_k (s_local e_k)^2 v_k v_k^T`` from local covariances (steps 2.3-2.4)."""
    values, vectors = np.linalg.eigh(cov)
    values = np.maximum(values, 0.0)
    values = values / np.maximum(np.linalg.norm(values, axis=1, keepdims=True), 1e-300)
    values = np.maximum(values, eigenvalue_min)
    values = values / np.linalg.norm(values, axis=1, keepdims=True)
    return np.einsum("cak,ck,cbk->cab", vectors, (s_local * values) ** 2, vectors)


def vessel_covariances(points: np.ndarray, centers: np.ndarray, weights: np.ndarray | None = None, *,
                       s_local: float = 4.0, eigenvalue_min: float = 0.2, window_sigma: float = 2.0,
                       second_pass: bool = True) -> np.ndarray:
    """The vessel-preserving kernel covariances ``Sigma_c`` at ``centers`` (steps 2.2-2.5), (C, 3, 3) mm^2.

    Pass 1 weighs the points by ``weights_i exp(-|x_i - x_c|^2 / (2 window_sigma^2))``; pass 2 (``second_pass``)
    by ``weights_i k_{Sigma_c}(x_c, x_i)`` with the pass-1 ``Sigma_c``. Windows are truncated at 3 deviations.
    """
    s = check_positive(s_local, "s_local")
    win = check_positive(window_sigma, "window_sigma")
    if not 0.0 < eigenvalue_min <= 1.0:
        raise ValueError(f"eigenvalue_min: must lie in (0, 1], got {eigenvalue_min}")
    pts = np.asarray(points, dtype=np.float64)
    ctr = np.asarray(centers, dtype=np.float64)
    w_pt = np.ones(len(pts)) if weights is None else np.asarray(weights, dtype=np.float64)
    tree = cKDTree(pts)
    c, i = _neighbour_pairs(pts, ctr, 3.0 * win, tree)
    d2 = ((pts[i] - ctr[c]) ** 2).sum(1)
    sigma = _anisotropic_covariances(
        _weighted_covariances(pts, c, i, w_pt[i] * np.exp(-d2 / (2 * win * win)), len(ctr)), s, eigenvalue_min)
    if second_pass:
        c, i = _neighbour_pairs(pts, ctr, 3.0 * s, tree)  # the largest deviation of Sigma_c is <= s_local
        d = pts[i] - ctr[c]
        m2 = np.einsum("na,nab,nb->n", d, np.linalg.inv(sigma)[c], d)
        sigma = _anisotropic_covariances(
            _weighted_covariances(pts, c, i, w_pt[i] * np.exp(-0.5 * m2), len(ctr)), s, eigenvalue_min)
    return sigma


def _quadratic_form_coefficients(centers: np.ndarray, precisions: np.ndarray) -> np.ndarray:
    """``theta_c`` such that ``(x - x_c)^T P_c (x - x_c) = F(x) . theta_c`` with ``F(x) = (x_a^2, 2 x_a x_b, x, 1)``."""
    pc = np.einsum("cab,cb->ca", precisions, centers)
    return np.concatenate([precisions[:, [0, 1, 2], [0, 1, 2]], precisions[:, [0, 0, 1], [1, 2, 2]], -2 * pc,
                           np.einsum("ca,ca->c", centers, pc)[:, None]], axis=1)


def nadaraya_watson(points: np.ndarray, centers: np.ndarray, values: np.ndarray, covariances: np.ndarray,
                    chunk: int = 1024, tail: float = 30.0) -> np.ndarray:
    r"""``sum_c k_c(x_c, x_i) v_c / sum_c k_c(x_c, x_i)`` with ``k_c = exp(-(x - x_c)^T Sigma_c^-1 (x - x_c) / 2)``.

    The sum runs over all ``C`` centers, normalised in the log domain (a point far from every center takes the
    value of its closest center in the Mahalanobis sense rather than 0 / 0), up to centers whose weight relative
    to the best one is provably below ``exp(-tail)``: points are processed in spatially coherent chunks (k-d tree
    order) of centre ``o`` and radius ``rho``; a center has ``m^2 >= (|x_c - o| - rho)_+^2 / lambda_max(Sigma_c)``
    on the whole chunk, and is dropped when this bound exceeds ``U + 2 tail``, ``U`` an upper bound of every
    point's smallest ``m^2`` (from its 32 most promising centers).

    In each chunk the quadratic forms are one float32 matrix product ``m^2_ic = F(x_i - o) . theta_c`` with
    coordinates relative to ``o``, so that the terms that matter (small ``m^2``) carry no cancellation.
    ``points`` (N, 3), ``centers`` (C, 3), ``values`` (C, K), ``covariances`` (C, 3, 3) mm^2; returns (N, K).
    """
    pts = np.asarray(points, dtype=np.float64)
    ctr = np.asarray(centers, dtype=np.float64)
    cov = np.asarray(covariances, dtype=np.float64)
    prec = np.linalg.inv(cov)
    lam_max = np.linalg.eigvalsh(cov)[:, -1]
    vals = torch.from_numpy(np.asarray(values, dtype=np.float32))
    order = cKDTree(pts, leafsize=64).indices
    out = np.empty((len(pts), vals.shape[1]))
    n_first = min(32, len(ctr))
    for k0 in range(0, len(pts), chunk):
        idx = order[k0:k0 + chunk]
        o = pts[idx].mean(axis=0)
        rho = np.sqrt(((pts[idx] - o) ** 2).sum(1).max())
        lower = np.maximum(np.linalg.norm(ctr - o, axis=1) - rho, 0.0) ** 2 / lam_max
        x = torch.from_numpy((pts[idx] - o).astype(np.float32))
        feats = torch.cat([x * x, 2 * x[:, [0, 0, 1]] * x[:, [1, 2, 2]], x, torch.ones(len(x), 1)], dim=1)

        def forms(active: np.ndarray, feats: torch.Tensor = feats, o: np.ndarray = o) -> torch.Tensor:
            theta = _quadratic_form_coefficients(ctr[active] - o, prec[active])
            return feats @ torch.from_numpy(theta.T.astype(np.float32))

        first = np.argpartition(lower, n_first - 1)[:n_first]
        bound = float(forms(first).min(dim=1).values.max())
        active = np.flatnonzero(lower <= bound + 2.0 * tail)
        weights = torch.softmax(-0.5 * forms(active), dim=1)
        out[idx] = (weights @ vals[torch.from_numpy(active)]).numpy()
    return out


def local_deformation(cloud: VesselCloud, rng: np.random.Generator, *, n_control: int = 1000, s_local: float = 4.0,
                      d_local: float = 3.0, eigenvalue_min: float = 0.2, window_sigma: float = 2.0,
                      second_pass: bool = True) -> np.ndarray:
    """The vessel-preserving local displacement of every point (step 2), (N, 3) mm."""
    check_non_negative(d_local, "d_local")
    if int(n_control) < 1:
        raise ValueError(f"n_control: must be >= 1, got {n_control}")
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
        raise ValueError(f"s_radius: must be < 1 (radii stay positive), got {s_radius}")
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
