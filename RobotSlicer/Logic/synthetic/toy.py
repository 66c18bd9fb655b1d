"""The toy shapes of paper Fig. ``fig:reg_regress``: a sphere (source) and a cube (target) in [-1, 1]^3 (unitless).

The paper samples N = 1,922 sphere points and M = 1,538 cube-surface points; here both are deterministic samplings
of any size: a Fibonacci spiral on the sphere, a regular grid on each of the six cube faces.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def sphere_points(n: int, radius: float = 1.0) -> np.ndarray:
    """``n`` points evenly spread on the sphere of ``radius`` about 0 (Fibonacci spiral), (n, 3)."""
    if int(n) < 1:
        raise InputError(f"n: must be >= 1, got {n}")
    k = np.arange(int(n)) + 0.5
    z = 1.0 - 2.0 * k / n
    theta = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return radius * np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)


def cube_points(per_side: int, half_width: float = 1.0) -> np.ndarray:
    """A ``per_side`` x ``per_side`` grid on each face of the cube ``[-h, h]^3`` (edges shared once), (M, 3)."""
    if int(per_side) < 2:
        raise InputError(f"per_side: must be >= 2, got {per_side}")
    t = np.linspace(-half_width, half_width, int(per_side))
    a, b = (g.ravel() for g in np.meshgrid(t, t, indexing="ij"))
    faces = [np.stack([np.full_like(a, s * half_width), a, b], 1) for s in (-1, 1)]
    faces += [np.stack([a, np.full_like(a, s * half_width), b], 1) for s in (-1, 1)]
    faces += [np.stack([a, b, np.full_like(a, s * half_width)], 1) for s in (-1, 1)]
    return np.unique(np.round(np.concatenate(faces), 12), axis=0)
