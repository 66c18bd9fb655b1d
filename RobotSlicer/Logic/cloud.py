"""The VesselCloud: vessel particles (or any weighted point cloud) in world mm, LPS."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError


@dataclass
class VesselCloud:
    """Points on vessel centerlines with optional radius and point masses.

    Attributes
    ----------
    points : (N, 3) float64
        World coordinates in mm, LPS.
    radius : (N,) float64 or None
        Vessel radius in mm.
    weights : (N,) float64 or None
        Point masses as given by the file (for example the ``weights`` array of the RobOT authors' clouds).
    arrays : dict
        Other per-point arrays, kept for round trips (names as in the file).

    A cloud may be empty (N = 0: a CT without vessels); the registration and the file readers reject empty input.
    """

    points: np.ndarray
    radius: np.ndarray | None = None
    weights: np.ndarray | None = None
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise InputError(f"points: expected an (N, 3) array, got shape {self.points.shape}")
        if not np.isfinite(self.points).all():
            raise InputError("points: NaN or infinite coordinates")
        n = self.points.shape[0]
        for name in ("radius", "weights"):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64).reshape(-1)
            if value.shape[0] != n:
                raise InputError(f"{name}: expected {n} values (one per point), got {value.shape[0]}")
            if not np.isfinite(value).all() or (value < 0).any():
                raise InputError(f"{name}: values must be finite and non-negative")
            setattr(self, name, value)

    def __len__(self) -> int:
        return self.points.shape[0]

    def masses(self) -> np.ndarray:
        """Point masses alpha_i summing to 1: the file's ``weights``, else proportional to ``radius``, else uniform.

        The paper takes vessel radii into account as point weights (Suppl., lung experiments).
        """
        base = self.weights if self.weights is not None else self.radius
        if base is None or base.sum() <= 0:
            base = np.ones(len(self))
        return base / base.sum()

    def subset(self, index: np.ndarray) -> VesselCloud:
        """The cloud restricted to ``index`` (all per-point arrays follow)."""
        return VesselCloud(
            self.points[index],
            None if self.radius is None else self.radius[index],
            None if self.weights is None else self.weights[index],
            {k: v[index] for k, v in self.arrays.items()},
        )

    def subsample(self, max_points: int | None, seed: int = 0) -> VesselCloud:
        """A seeded uniform random subset of at most ``max_points`` points (the whole cloud when it is smaller)."""
        if max_points is None or len(self) <= max_points:
            return self
        if max_points < 1:
            raise InputError(f"max_points: must be >= 1, got {max_points}")
        index = np.sort(np.random.default_rng(seed).choice(len(self), size=max_points, replace=False))
        return self.subset(index)
