"""Registration accuracy: target registration error (TRE) statistics."""

from __future__ import annotations

import numpy as np


def tre_stats(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Statistics of the Euclidean distances ``|a_i - b_i|`` between corresponding points (mm).

    Returns ``{mean, std, p25, median, p75, max}`` (population std, as DIR-Lab tables).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"a, b: expected two (N, 3) arrays of corresponding points, got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        raise ValueError("a, b: no landmark pairs")
    d = np.linalg.norm(a - b, axis=1)
    p25, median, p75 = np.percentile(d, [25, 50, 75])
    return {"mean": float(d.mean()), "std": float(d.std()), "p25": float(p25), "median": float(median),
            "p75": float(p75), "max": float(d.max())}


def snap_to_voxel(points: np.ndarray, geometry) -> np.ndarray:
    """The centres of the voxels of ``geometry`` (an :class:`~RobotSlicer.Logic.io.ImageGeometry`) nearest to
    ``points`` (N, 3) mm LPS, as DIR-Lab evaluates warped landmarks (rounded to voxel indices of the fixed image)."""
    return geometry.index_to_world(np.round(geometry.world_to_index(points)))
