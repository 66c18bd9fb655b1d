r"""The transform interface: a map phi from moving (exhale) to fixed (inhale) space, in mm, LPS, and compositions.

Points are rows (N, 3). Every model of the package implements ``_apply`` (phi) and may implement ``_invert``; the
default inverse is the fixed-point iteration of :meth:`Transform._invert`. ``ComposedTransform([a, b])`` is
``b o a``: the transforms are applied in list order.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch

from ..arrays import as_tensor, check_points, like_input, reference_tensor
from ..errors import InputError

log = logging.getLogger(__name__)

#: Fixed-point inverse (:meth:`Transform._invert`): residual |phi(x) - y| to reach (mm) and most iterations.
INVERSE_TOL_MM = 1e-4
INVERSE_MAX_ITER = 100


class Transform:
    """A map phi from moving (exhale) space to fixed (inhale) space, in mm, LPS."""

    def transform_points(self, points: Any) -> Any:
        """phi(points) for an (N, 3) array or tensor; output of the same kind as the input."""
        device, dtype = self._device_dtype(points)
        pts = check_points(as_tensor(points, "points", device, dtype), "points", dim=3)
        return like_input(self._apply(pts), points)

    __call__ = transform_points

    def _device_dtype(self, points: Any) -> tuple[torch.device, torch.dtype]:
        return reference_tensor(points)

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def inverse_points(self, points: Any) -> Any:
        """phi^{-1}(points): fixed -> moving for an (N, 3) array or tensor (mm, LPS); see :meth:`_invert`."""
        device, dtype = self._device_dtype(points)
        pts = check_points(as_tensor(points, "points", device, dtype), "points", dim=3)
        return like_input(self._invert(pts), points)

    def inverse_with_residual(self, points: Any) -> tuple[Any, np.ndarray]:
        """``(phi^{-1}(y), |phi(phi^{-1}(y)) - y|)``: the inverse and its residual per point (mm, float64)."""
        device, dtype = self._device_dtype(points)
        y = check_points(as_tensor(points, "points", device, dtype), "points", dim=3)
        with torch.no_grad():
            x = self._invert(y)
            residual = (self._apply(x) - y).norm(dim=1)
        return like_input(x, points), residual.double().cpu().numpy()

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        r"""Fixed-point iteration ``x_{k+1} = x_k - (phi(x_k) - y)`` for ``phi(x) = y``, i.e. ``x = y - u(x)``.

        It converges where the displacement ``u = phi - id`` is a contraction (``|Du| < 1``: no folds). Each point
        keeps its iterate of smallest residual ``|phi(x) - y|``; iterations stop when every residual is below
        :data:`INVERSE_TOL_MM` or after :data:`INVERSE_MAX_ITER` rounds, and a warning counts the points left
        above it. Transforms with an exact inverse override this.
        """
        y = points
        x = y.clone()
        best = y.clone()
        best_residual = torch.full((y.shape[0],), math.inf, dtype=y.dtype, device=y.device)
        todo = torch.arange(y.shape[0], device=y.device)  # points still above the tolerance
        for _ in range(INVERSE_MAX_ITER):
            r = self._apply(x[todo]) - y[todo]
            norm = r.norm(dim=1)
            better = norm < best_residual[todo]
            best[todo[better]], best_residual[todo[better]] = x[todo[better]], norm[better]
            x[todo] = x[todo] - r
            todo = todo[best_residual[todo] > INVERSE_TOL_MM]
            if todo.numel() == 0:
                break
        bad = int((best_residual > INVERSE_TOL_MM).sum())
        if bad:
            log.warning("%s inverse: %d of %d points did not converge (largest residual %.3g mm)",
                        type(self).__name__, bad, y.shape[0], float(best_residual.max()))
        return best

    def then(self, other: Transform) -> ComposedTransform:
        """The composition ``other o self``: apply this transform first."""
        return ComposedTransform([self, other])

    def parameters(self) -> dict:
        """JSON-ready description of the transform (type and parameters, mm)."""
        raise NotImplementedError


class ComposedTransform(Transform):
    """``phi = phi_K o ... o phi_1``: the transforms are applied in list order."""

    def __init__(self, transforms: list[Transform]) -> None:
        flat: list[Transform] = []
        for t in transforms:
            flat.extend(t.transforms if isinstance(t, ComposedTransform) else [t])
        if not flat:
            raise InputError("transforms: a composition needs at least one transform")
        self.transforms = flat

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        for t in self.transforms:
            points = t._apply(points)
        return points

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        """``phi_1^{-1} o ... o phi_K^{-1}``: each factor's own inverse, in reverse order."""
        for t in reversed(self.transforms):
            points = t._invert(points)
        return points

    def parameters(self) -> dict:
        return {"type": "composition", "transforms": [t.parameters() for t in self.transforms]}

