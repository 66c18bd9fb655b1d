r"""The raw matching as a transform, extended to other points by their nearest moving point."""

from __future__ import annotations

from typing import Any

import torch

from ..arrays import as_tensor, check_points, reference_tensor
from ..errors import InputError
from .base import Transform


class NearestNeighbourTransform(Transform):
    """The raw matching as a transform: ``phi(x) = x + v_{i*(x)}`` with ``i*(x)`` the nearest moving point.

    At the moving points themselves this is exactly ``x_i + v_i``. Nearest neighbours come from scipy's cKDTree.
    """

    def __init__(self, points: Any, displacements: Any) -> None:
        from scipy.spatial import cKDTree

        device, dtype = reference_tensor(points)
        self.points = check_points(as_tensor(points, "points", device, dtype), "points", dim=3).detach()
        self.displacements = as_tensor(displacements, "displacements", device, dtype).detach()
        if self.displacements.shape != self.points.shape:
            raise InputError(f"displacements: expected shape {tuple(self.points.shape)}, got "
                             f"{tuple(self.displacements.shape)}")
        self._tree = cKDTree(self.points.cpu().double().numpy())

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        _, idx = self._tree.query(points.detach().cpu().double().numpy())
        disp = self.displacements[torch.as_tensor(idx, device=self.displacements.device)]
        return points + disp.to(points.device, points.dtype)

    def parameters(self) -> dict:
        return {"type": "nearest-neighbour displacement field", "n_points": int(self.points.shape[0])}
