r"""Regular resampling of centerline particles: radius-weighted voxel-grid barycenters, to a spacing or a count.

The particles of :mod:`.extract` sample each vessel every ``step_mm`` along it, particle i carrying the mass
:math:`w_i = r_i \ell_i` (radius times the length of vessel it stands for). They are merged in cubic cells of side
``spacing`` (mm, world axes): a cell holds the barycenter of its particles weighted by :math:`w_i`, the weighted
mean radius and other arrays, the summed mass (proportional to vessel radius times length, the paper's
radius-weighted sampling), and the principal direction of the weighted
direction tensor :math:`\sum_i w_i d_i d_i^T` (directions have no sign). For a target ``count`` the cell side is
found by bisection on :math:`\log h` (the number of occupied cells decreases with :math:`h`).
"""

from __future__ import annotations

import numpy as np


def _cells(points: np.ndarray, spacing: float) -> np.ndarray:
    """Cell number of each point in a grid of cubic cells of side ``spacing`` (mm)."""
    cells = np.floor((points - points.min(axis=0)) / spacing).astype(np.int64)
    extent = cells.max(axis=0) + 1
    return (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]


def cell_count(points: np.ndarray, spacing: float) -> int:
    """Number of occupied cells of side ``spacing`` mm."""
    return int(np.unique(_cells(points, spacing)).size)


def grid_resample(points: np.ndarray, radius: np.ndarray, mass: np.ndarray, direction: np.ndarray,
                  scalars: dict[str, np.ndarray], spacing: float) -> dict[str, np.ndarray]:
    """Merge particles (N, 3) mm of masses ``mass`` (N,) in cells of side ``spacing`` (module docstring).

    Returns ``points`` (M, 3), ``radius``, ``weights`` (M,, the summed masses), ``direction`` (M, 3) unit vectors
    and the mass-weighted cell mean of every array in ``scalars``.
    """
    _, inverse = np.unique(_cells(points, spacing), return_inverse=True)
    w = np.maximum(mass, 1e-9)
    mass = np.bincount(inverse, weights=w)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(inverse, weights=w * values) / mass

    tensor = np.empty((mass.size, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            tensor[:, a, b] = tensor[:, b, a] = mean(direction[:, a] * direction[:, b])
    merged = {name: mean(values) for name, values in scalars.items()}
    return {**merged, "points": np.stack([mean(points[:, k]) for k in range(3)], axis=1), "radius": mean(radius),
            "weights": mass, "direction": np.linalg.eigh(tensor)[1][:, :, -1]}


def spacing_for_count(points: np.ndarray, count: int, iterations: int = 30) -> float:
    """The cell side (mm) whose voxel grid keeps about ``count`` of the ``points`` (bisection on log side)."""
    if count >= len(points):
        return 1e-3
    lo, hi = np.log(1e-3), np.log(float(np.ptp(points, axis=0).max()) + 1.0)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if cell_count(points, float(np.exp(mid))) > count:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))
