"""Accuracy of extracted particles against known centerlines (synthetic phantoms): precision, recall, radius error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from ..cloud import VesselCloud
from ..io import ImageGeometry


@dataclass(frozen=True)
class CenterlineScores:
    """``precision``: fraction of particles of radius >= ``min_radius`` within ``tolerance`` mm of a true
    centerline; ``recall``: fraction of the true centerline of radius >= ``min_radius`` that lies farther than
    ``2 mm + sqrt(2) r`` inside the lung mask (where the filters stay in the lung) with a particle within
    ``tolerance``; ``radius_error``: median |r - r_true| (mm) of the particles within ``tolerance`` of a centerline
    of radius >= ``min_radius``; and the counts behind them."""

    precision: float
    recall: float
    radius_error: float
    particles: int
    centerline_points: int


def mask_depth(mask: np.ndarray, geometry: ImageGeometry, points: np.ndarray) -> np.ndarray:
    """Distance (mm) from ``points`` (N, 3, LPS) to the outside of ``mask``, at their nearest voxel (0 off-grid)."""
    depth = ndi.distance_transform_edt(mask, sampling=geometry.spacing[::-1])
    index = np.rint(geometry.world_to_index(points)).astype(np.int64)[:, ::-1]
    inside = np.all((index >= 0) & (index < depth.shape), axis=1)
    out = np.zeros(len(points))
    out[inside] = depth[tuple(index[inside].T)]
    return out


def centerline_scores(cloud: VesselCloud, truth: np.ndarray, truth_radius: np.ndarray, mask: np.ndarray,
                      geometry: ImageGeometry, tolerance: float = 1.0, min_radius: float = 1.0) -> CenterlineScores:
    """Scores of ``cloud`` against the densely sampled true centerline ``truth`` (M, 3) with radii (M,) (class doc)."""
    dist, nearest = cKDTree(truth).query(cloud.points)
    thick = cloud.radius >= min_radius
    depth = mask_depth(mask, geometry, truth)
    reachable = (truth_radius >= min_radius) & (depth >= 2.0 + np.sqrt(2.0) * truth_radius)
    recall = np.mean(cKDTree(cloud.points).query(truth[reachable])[0] <= tolerance)
    matched = (dist <= tolerance) & (truth_radius[nearest] >= min_radius)
    error = np.median(np.abs(cloud.radius[matched] - truth_radius[nearest[matched]]))
    return CenterlineScores(float(np.mean(dist[thick] <= tolerance)), float(recall), float(error), int(thick.sum()),
                            int(reachable.sum()))
