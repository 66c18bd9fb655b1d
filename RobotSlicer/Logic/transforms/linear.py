r"""The linear S-RobOT models of paper Sec. 3.1, fitted to a weighted matching in closed form.

A matching gives, for each moving point ``x_i`` (mm, LPS), a desired displacement ``v_i`` and a weight ``w_i``.
Points are rows: ``phi(x) = x A^T + t`` (column-vector matrix ``A``, as ITK).

- :func:`fit_rigid`  -- Eq. ``rigid``, weighted Kabsch (reflection-safe), optional isotropic scale (Umeyama).
- :func:`fit_affine` -- Eq. ``affine``, weighted least squares.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ..arrays import as_tensor, check_points, check_weights, reference_tensor
from ..errors import InputError
from .base import Transform


class AffineTransform(Transform):
    """``phi(x) = A x + t`` (column vectors), stored in float64. ``A`` must be invertible (condition < 1e12)."""

    def __init__(self, matrix: Any, translation: Any) -> None:
        self.matrix = torch.as_tensor(np.asarray(matrix, dtype=np.float64))
        self.translation = torch.as_tensor(np.asarray(translation, dtype=np.float64))
        if self.matrix.shape != (3, 3) or self.translation.shape != (3,):
            raise InputError("matrix, translation: expected shapes (3, 3) and (3,)")
        if not bool(torch.isfinite(self.matrix).all()) or float(torch.linalg.cond(self.matrix)) > 1e12:
            raise InputError(f"matrix: the affine matrix is singular or not finite (det = "
                             f"{float(torch.linalg.det(self.matrix)):.3g}); a transform must be invertible")

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        a = self.matrix.to(points.device, points.dtype)
        return points @ a.T + self.translation.to(points.device, points.dtype)

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        """``A^{-1} (y - t)``, exact (float64)."""
        y = points.double() - self.translation.to(points.device)
        return torch.linalg.solve(self.matrix.to(points.device), y.T).T.to(points.dtype)

    def parameters(self) -> dict:
        return {"type": "affine", "matrix": self.matrix.tolist(), "translation_mm": self.translation.tolist()}


class RigidTransform(AffineTransform):
    """``phi(x) = s R x + t`` with a rotation ``R`` (det +1) and an isotropic scale ``s`` (1 for a rigid motion)."""

    def __init__(self, rotation: Any, translation: Any, scale: float = 1.0) -> None:
        super().__init__(np.asarray(rotation, dtype=np.float64) * float(scale), translation)
        self.rotation = torch.as_tensor(np.asarray(rotation, dtype=np.float64))
        self.scale = float(scale)

    @property
    def angle_deg(self) -> float:
        """Rotation angle of ``R`` in degrees."""
        c = (float(torch.trace(self.rotation)) - 1.0) / 2.0
        return math.degrees(math.acos(max(-1.0, min(1.0, c))))

    def parameters(self) -> dict:
        return {
            "type": "rigid",
            "rotation": self.rotation.tolist(),
            "scale": self.scale,
            "translation_mm": self.translation.tolist(),
            "angle_deg": self.angle_deg,
        }


def _weighted_frames(x: Any, v: Any, w: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                                                       torch.Tensor]:
    """Float64 ``X = x - x_c``, ``Y = x + v - x_c - v_c``, normalised weights ``w``, ``x_c`` and ``v_c``."""
    device, _ = reference_tensor(x)
    xt = check_points(as_tensor(x, "x", device, torch.float64), "x", dim=3).detach()
    vt = check_points(as_tensor(v, "v", device, torch.float64), "v", dim=3).detach()
    if vt.shape[0] != xt.shape[0]:
        raise InputError(f"v: expected {xt.shape[0]} displacements (one per point), got {vt.shape[0]}")
    if w is None:
        wt = torch.ones(xt.shape[0], dtype=torch.float64, device=device)
    else:
        wt = check_weights(as_tensor(w, "w", device, torch.float64).detach(), "w", xt.shape[0])
    wt = wt / wt.sum()
    x_c = (wt[:, None] * xt).sum(0)
    v_c = (wt[:, None] * vt).sum(0)
    return xt - x_c, xt + vt - x_c - v_c, wt, x_c, v_c


def fit_rigid(x: Any, v: Any, w: Any = None, *, scale: bool = False) -> RigidTransform:
    r"""Weighted rigid fit of Eq. ``rigid``: ``x -> (x - x_c) s U D V^T + x_c + v_c`` (row vectors).

    ``U S V^T`` is the SVD of ``X^T W Y``; ``D = diag(1, 1, sign det(U V^T))`` excludes reflections (Kabsch). With
    ``scale=True`` the isotropic scale of Umeyama, ``s = tr(S D) / sum_i w_i |X_i|^2``, is fitted too.

    Parameters
    ----------
    x : (N, 3) array or tensor
        Moving points (mm).
    v : (N, 3) array or tensor
        Their desired displacements (mm): the fit maps ``x_i`` near ``x_i + v_i``.
    w : (N,) optional
        Non-negative weights (default 1); ``X``, ``Y`` are the points centred on their weighted means ``x_c``,
        ``x_c + v_c``.
    scale : bool
        Also fit an isotropic scale.

    Returns
    -------
    RigidTransform
        ``phi(x) = s R x + t`` (column vectors), ``R`` a rotation.

    References
    ----------
    Kabsch, Acta Cryst. A32 (1976); Umeyama, IEEE TPAMI 13(4) (1991).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(0).normal(size=(50, 3))
    >>> c, s = np.cos(0.5), np.sin(0.5)
    >>> rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    >>> phi = fit_rigid(x, x @ rotation.T + [1.0, 2.0, 3.0] - x)
    >>> bool(np.allclose(phi.matrix.numpy(), rotation)), np.round(phi.translation.numpy(), 6).tolist()
    (True, [1.0, 2.0, 3.0])
    """
    xc, yc, wt, x_c, v_c = _weighted_frames(x, v, w)
    u, sv, vh = torch.linalg.svd(xc.T @ (wt[:, None] * yc))
    d = torch.ones(3, dtype=torch.float64, device=xc.device)
    if float(torch.linalg.det(u @ vh)) < 0:
        d[2] = -1.0
    rotation = (u @ torch.diag(d) @ vh).T  # row-vector U D V^T -> column-vector R
    s = float((sv * d).sum() / (wt * (xc**2).sum(1)).sum()) if scale else 1.0
    return RigidTransform(rotation.cpu(), (x_c + v_c - s * rotation @ x_c).cpu(), scale=s)


def fit_affine(x: Any, v: Any, w: Any = None) -> AffineTransform:
    r"""Weighted affine fit of Eq. ``affine``: ``x -> (x - x_c) (X^T W X)^{-1} (X^T W Y) + x_c + v_c``.

    Parameters
    ----------
    x : (N, 3) array or tensor
        Moving points (mm).
    v : (N, 3) array or tensor
        Their desired displacements (mm).
    w : (N,) optional
        Non-negative weights (default 1); ``X``, ``Y`` are the points centred on their weighted means.

    Returns
    -------
    AffineTransform
        ``phi(x) = A x + t`` (column vectors), the weighted least-squares fit of ``x_i -> x_i + v_i``.

    Raises
    ------
    InputError
        The weighted moving points do not span 3D (``X^T W X`` singular).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(0).normal(size=(50, 3))
    >>> a = np.array([[1.1, 0.1, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 1.0]])
    >>> phi = fit_affine(x, x @ a.T + [3.0, -2.0, 1.0] - x)
    >>> bool(np.allclose(phi.matrix.numpy(), a)), np.round(phi.translation.numpy(), 6).tolist()
    (True, [3.0, -2.0, 1.0])
    """
    xc, yc, wt, x_c, v_c = _weighted_frames(x, v, w)
    gram = xc.T @ (wt[:, None] * xc)
    eig = torch.linalg.eigvalsh(gram)
    if float(eig[0]) <= 1e-10 * max(float(eig[-1]), 1e-300):
        raise InputError("x: the weighted points are (nearly) coplanar; an affine transform is not determined")
    b_row = torch.linalg.solve(gram, xc.T @ (wt[:, None] * yc))
    matrix = b_row.T
    return AffineTransform(matrix.cpu(), (x_c + v_c - matrix @ x_c).cpu())

