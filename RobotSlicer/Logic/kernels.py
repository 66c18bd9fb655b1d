"""Gaussian, multi-Gaussian and vessel-preserving anisotropic kernels (paper Suppl., lung experiments).

The lung spline and LDDMM models of the paper use the multi-Gaussian kernel, with ``x, y`` in mm::

    k(x, y) = 0.2 exp(-|x-y|^2 / (2 * 3^2)) + 0.3 exp(-|x-y|^2 / (2 * 6^2)) + 0.5 exp(-|x-y|^2 / (2 * 9^2))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from . import backends
from .arrays import check_positive
from .errors import InputError


@dataclass(frozen=True)
class MultiGaussianKernel:
    """``k(x, y) = sum_s a_s exp(-|x - y|^2 / (2 sigma_s^2))``; ``sigmas`` in mm, ``weights`` a_s > 0."""

    sigmas: tuple[float, ...]
    weights: tuple[float, ...]

    def __init__(self, sigmas: Sequence[float], weights: Sequence[float] | None = None) -> None:
        sig = tuple(check_positive(s, "sigmas") for s in sigmas)
        if not sig:
            raise InputError("sigmas: at least one kernel scale is needed")
        wts = tuple(1.0 / len(sig) for _ in sig) if weights is None else tuple(
            check_positive(a, "weights") for a in weights
        )
        if len(wts) != len(sig):
            raise InputError(f"weights: expected {len(sig)} values (one per sigma), got {len(wts)}")
        object.__setattr__(self, "sigmas", sig)
        object.__setattr__(self, "weights", wts)

    def __call__(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Dense kernel matrix ``k(x_i, y_j)``, shape (N, M): for small problems and tests."""
        d2 = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
        return sum(a * torch.exp(-d2 / (2 * s * s)) for s, a in zip(self.sigmas, self.weights, strict=True))

    def weighted_sum(self, x: torch.Tensor, c: torch.Tensor, values: torch.Tensor, backend: str = "auto"
                     ) -> torch.Tensor:
        """``sum_j k(x_i, c_j) values_j``: (N, 3), (M, 3), (M, K) -> (N, K), O(N + M) memory with KeOps."""
        name = backends.choose(x.shape[0] * c.shape[0], backend, device=x.device)
        return backends.gaussian_sum(x, c, values, self.sigmas, self.weights, name)

    def describe(self) -> dict:
        return {"type": "multi-gaussian", "sigmas_mm": list(self.sigmas), "weights": list(self.weights)}


def GaussianKernel(sigma: float) -> MultiGaussianKernel:  # noqa: N802 - reads as a kernel type
    """The Gaussian (RBF) kernel ``exp(-|x - y|^2 / (2 sigma^2))``."""
    return MultiGaussianKernel((sigma,), (1.0,))


#: The paper's lung spline / LDDMM kernel: sigma = 3, 6, 9 mm with weights 0.2, 0.3, 0.5.
LUNG_KERNEL = MultiGaussianKernel((3.0, 6.0, 9.0), (0.2, 0.3, 0.5))


# ------------------------------------------------------------------ vessel-preserving anisotropic kernel
# Paper Suppl. ``sec:suppl_synth_data`` step 2: local covariance windows, eigenvalue floor, second pass, scale
# s_local. The synthetic augmentation (s_local = 4 mm) and the spline post-processing (s_local = 8 mm) share it.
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
        raise InputError(f"eigenvalue_min: must lie in (0, 1], got {eigenvalue_min}")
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
        prec = np.linalg.inv(sigma)  # m^2 = d^T P_c d from P_c's 6 distinct entries, gathered per pair
        m2 = sum(prec[c, a, a] * d[:, a] ** 2 for a in range(3)) + 2.0 * sum(
            prec[c, a, b] * d[:, a] * d[:, b] for a, b in ((0, 1), (0, 2), (1, 2)))
        sigma = _anisotropic_covariances(
            _weighted_covariances(pts, c, i, w_pt[i] * np.exp(-0.5 * m2), len(ctr)), s, eigenvalue_min)
    return sigma


def _quadratic_form_coefficients(centers: np.ndarray, precisions: np.ndarray) -> np.ndarray:
    """``theta_c`` such that ``(x - x_c)^T P_c (x - x_c) = F(x) . theta_c`` with ``F(x) = (x_a^2, 2 x_a x_b, x, 1)``."""
    pc = np.einsum("cab,cb->ca", precisions, centers)
    return np.concatenate([precisions[:, [0, 1, 2], [0, 1, 2]], precisions[:, [0, 0, 1], [1, 2, 2]], -2 * pc,
                           np.einsum("ca,ca->c", centers, pc)[:, None]], axis=1)


def nadaraya_watson(points: np.ndarray, centers: np.ndarray, values: np.ndarray, covariances: np.ndarray,
                    chunk: int = 128, tail: float = 30.0) -> np.ndarray:
    r"""``sum_c k_c(x_c, x_i) v_c / sum_c k_c(x_c, x_i)`` with ``k_c = exp(-(x - x_c)^T Sigma_c^-1 (x - x_c) / 2)``.

    The sum runs over all ``C`` centers, normalised in the log domain (a point far from every center takes the
    value of its closest center in the Mahalanobis sense rather than 0 / 0), up to centers whose weight relative
    to the best one is provably below ``exp(-tail)``: points are processed in spatially coherent chunks
    (:func:`~RobotSlicer.Logic.backends.spatial_blocks`) of centre ``o`` and radius ``rho``; a center has
    ``m^2 >= (|x_c - o| - rho)_+^2 / lambda_max(Sigma_c)``
    on the whole chunk, and is dropped when this bound exceeds ``U + 2 tail``, ``U`` an upper bound of every
    point's smallest ``m^2`` (from its 32 most promising centers).

    In each chunk the quadratic forms are one float32 matrix product ``m^2_ic = F(x_i - o) . theta_c`` with
    coordinates relative to ``o``, so that the terms that matter (small ``m^2``) carry no cancellation. Small
    chunks keep few centers active per chunk and the (chunk, active) blocks in cache.
    ``points`` (N, 3), ``centers`` (C, 3), ``values`` (C, K), ``covariances`` (C, 3, 3) mm^2; returns (N, K).
    """
    pts = np.asarray(points, dtype=np.float64)
    ctr = np.asarray(centers, dtype=np.float64)
    cov = np.asarray(covariances, dtype=np.float64)
    prec = np.linalg.inv(cov)
    lam_max = np.linalg.eigvalsh(cov)[:, -1]
    vals = torch.from_numpy(np.asarray(values, dtype=np.float32))
    out = np.empty((len(pts), vals.shape[1]))
    n_first = min(32, len(ctr))
    for idx, o, rho in backends.spatial_blocks(pts, chunk):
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
