r"""A smooth, invertible breathing motion phi from exhale (moving) to inhale (fixed), mm, LPS.

The motion is the composition of three monotone one-coordinate maps, each of which moves one axis only
(``x`` left, ``y`` posterior, ``z`` superior)::

    phi = phi_L o phi_P o phi_S

    phi_S:  z' = z - A_s h(x, y) g(z)                  diaphragm: craniocaudal descent, largest at the lung base
    phi_P:  y' = y - A_p m(z) (y_post - y) / D_ap      anterior expansion about the posterior wall ("pump handle")
    phi_L:  x' = x + A_l m(z) x / X_lat                lateral expansion about the midline ("bucket handle")

with ``g(z) = 1 - smoothstep((z - z_base) / (z_apex - z_base))`` (1 below the lung base, 0 above the apex),
``h(x, y) = (1 + 0.25 tanh((y - y_c) / 40)) (0.8 + 0.2 tanh((sqrt(x^2 + 1) - x_med) / 20))`` (the dorsal and lateral
diaphragm move more than the ventral and medial parts) and ``m(z) = 0.5 + 0.5 g(z)`` (the lower chest expands more).
``D_ap`` is the antero-posterior depth of the lungs' bounding box and ``X_lat`` its lateral half-width, so that the
box's anterior face moves by ``A_p`` and its lateral faces by ``A_l`` at the base.

Each factor changes one coordinate monotonically (``g' <= 0``, amplitudes ``>= 0``), so the Jacobian determinant is
the product of three diagonal terms, all >= 1::

    det D phi = (1 + A_s h |g'(z)|) (1 + A_p m(z') / D_ap) (1 + A_l m(z') / X_lat) > 0

and the inverse is ``phi_S^-1 o phi_P^-1 o phi_L^-1``: the last two are linear in their coordinate (closed form),
``phi_S^-1`` solves the monotone scalar equation ``z - a g(z) = z'`` by Newton's method (``f' >= 1``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import brentq

from ..arrays import check_non_negative
from ..errors import InputError
from ..transforms import Transform
from .grid import VolumeGrid
from .trees import LungPair


def _smoothstep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``3t^2 - 2t^3`` on [0, 1], clamped outside, and its derivative in t."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t)


@dataclass(frozen=True)
class BreathingMotion:
    """The exhale -> inhale map of the module docstring; lengths in mm (LPS).

    Attributes
    ----------
    diaphragm_mm, anterior_mm, lateral_mm : float
        ``A_s, A_p, A_l``: descent of the lung base, anterior and lateral motion of the chest wall, all >= 0.
    z_base, z_apex : float
        Craniocaudal levels of the lung base and apex at exhale.
    y_center, y_post, ap_depth : float
        Antero-posterior centre of the lungs, posterior wall level and depth ``D_ap``.
    x_medial, x_lateral : float
        Distance of the medial lung surfaces from the midline and lateral half-width ``X_lat``.
    """

    diaphragm_mm: float
    anterior_mm: float
    lateral_mm: float
    z_base: float
    z_apex: float
    y_center: float
    y_post: float
    ap_depth: float
    x_medial: float
    x_lateral: float

    def __post_init__(self) -> None:
        for name in ("diaphragm_mm", "anterior_mm", "lateral_mm"):
            check_non_negative(getattr(self, name), name)
        if not self.z_apex > self.z_base:
            raise InputError(f"z_apex: must lie above z_base ({self.z_apex} <= {self.z_base})")
        if not (self.ap_depth > 0 and self.x_lateral > 0):
            raise InputError("ap_depth, x_lateral: must be positive (empty lung domain)")

    # ------------------------------------------------------------------------------------------ construction
    @classmethod
    def for_lungs(cls, lungs: LungPair, diaphragm_mm: float = 25.0, anterior_mm: float | None = None,
                  lateral_mm: float | None = None) -> BreathingMotion:
        """The motion fitted to the exhale ``lungs``; AP and lateral amplitudes default to 35 % and 20 % of A_s."""
        a_s = check_non_negative(diaphragm_mm, "diaphragm_mm")
        low, high = lungs.bounds()
        if not np.all(high > low):
            raise InputError("lungs: the domain is empty")
        return cls(
            diaphragm_mm=a_s,
            anterior_mm=0.35 * a_s if anterior_mm is None else check_non_negative(anterior_mm, "anterior_mm"),
            lateral_mm=0.2 * a_s if lateral_mm is None else check_non_negative(lateral_mm, "lateral_mm"),
            z_base=float(low[2]), z_apex=float(high[2]),
            y_center=float((low[1] + high[1]) / 2), y_post=float(high[1]), ap_depth=float(high[1] - low[1]),
            x_medial=float(min(abs(lung.bounds()[0][0] if lung.center[0] > 0 else lung.bounds()[1][0])
                               for lung in lungs.lungs)),
            x_lateral=float(max(abs(low[0]), abs(high[0]))),
        )

    @classmethod
    def with_mean_displacement(cls, lungs: LungPair, mean_mm: float = 20.0, *, ap_ratio: float = 0.35,
                               lateral_ratio: float = 0.2, n_samples: int = 20_000,
                               seed: int = 0) -> BreathingMotion:
        """The motion whose mean displacement ``mean |phi(x) - x|`` over the exhale lung volume is ``mean_mm``.

        The three amplitudes keep the ratios ``A_p = ap_ratio A_s``, ``A_l = lateral_ratio A_s``; ``A_s`` is found
        by Brent's method on a seeded uniform sample of ``n_samples`` lung points. DIR-Lab COPD pairs have mean
        landmark displacements of 10-30 mm.
        """
        target = check_non_negative(mean_mm, "mean_mm")
        check_non_negative(ap_ratio, "ap_ratio")
        check_non_negative(lateral_ratio, "lateral_ratio")
        if target == 0:
            return cls.for_lungs(lungs, 0.0, 0.0, 0.0)
        from .trees import sample_uniform

        rng = np.random.default_rng(seed)
        pts = np.concatenate([sample_uniform(lung, n_samples // 2, rng) for lung in lungs.lungs])

        def motion(a_s: float) -> BreathingMotion:
            return cls.for_lungs(lungs, a_s, ap_ratio * a_s, lateral_ratio * a_s)

        def excess(a_s: float) -> float:
            return float(np.linalg.norm(motion(a_s).apply(pts) - pts, axis=1).mean()) - target

        high = 2.0 * target
        while excess(high) < 0:
            high *= 2.0
            if high > 1e4:
                raise InputError(f"mean_mm: {target} mm cannot be reached by this motion model")
        return motion(brentq(excess, 0.0, high, xtol=1e-6))

    # ----------------------------------------------------------------------------------------- the profiles
    def _g(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``g(z)`` and ``g'(z)`` (1/mm)."""
        height = self.z_apex - self.z_base
        s, ds = _smoothstep((z - self.z_base) / height)
        return 1.0 - s, -ds / height

    def _h(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        dorsal = 1.0 + 0.25 * np.tanh((y - self.y_center) / 40.0)
        lateral = 0.8 + 0.2 * np.tanh((np.sqrt(x * x + 1.0) - self.x_medial) / 20.0)
        return dorsal * lateral

    def _expansion(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Relative AP and lateral stretch factors ``A_p m / D_ap`` and ``A_l m / X_lat`` at level z."""
        m = 0.5 + 0.5 * self._g(z)[0]
        return self.anterior_mm * m / self.ap_depth, self.lateral_mm * m / self.x_lateral

    # ----------------------------------------------------------------------------------------------- the map
    def apply(self, points: np.ndarray) -> np.ndarray:
        """``phi(points)``: exhale -> inhale for (..., 3) points in mm (LPS)."""
        p = np.asarray(points, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        z1 = z - self.diaphragm_mm * self._h(x, y) * self._g(z)[0]
        e_ap, e_lat = self._expansion(z1)
        return np.stack([x * (1.0 + e_lat), y + e_ap * (y - self.y_post), z1], axis=-1)

    __call__ = apply

    def inverse(self, points: np.ndarray, tol: float = 1e-9, max_iter: int = 50) -> np.ndarray:
        """``phi^-1(points)``: inhale -> exhale, (..., 3) mm; Newton's method for the craniocaudal factor.

        Raises ``RuntimeError`` if Newton's method does not reach ``tol`` mm (it converges in a few steps:
        ``f(z) = z - a g(z) - z'`` has ``f' >= 1``).
        """
        q = np.asarray(points, dtype=np.float64)
        z1 = q[..., 2]
        e_ap, e_lat = self._expansion(z1)
        x = q[..., 0] / (1.0 + e_lat)
        y = (q[..., 1] + e_ap * self.y_post) / (1.0 + e_ap)
        a = self.diaphragm_mm * self._h(x, y)
        z = z1 + a * self._g(z1)[0]
        for _ in range(max_iter):
            g, dg = self._g(z)
            step = (z - a * g - z1) / (1.0 - a * dg)
            z = z - step
            if np.all(np.abs(step) < tol):
                break
        else:
            raise RuntimeError(f"BreathingMotion.inverse: Newton's method did not reach {tol} mm")
        return np.stack([x, y, z], axis=-1)

    def jacobian_determinant(self, points: np.ndarray) -> np.ndarray:
        """``det D phi`` at exhale points (...,3): the product of the three one-axis stretches (module docstring)."""
        p = np.asarray(points, dtype=np.float64)
        a = self.diaphragm_mm * self._h(p[..., 0], p[..., 1])
        g, dg = self._g(p[..., 2])
        e_ap, e_lat = self._expansion(p[..., 2] - a * g)
        return (1.0 - a * dg) * (1.0 + e_ap) * (1.0 + e_lat)

    def displacement_field(self, grid: VolumeGrid, tol: float = 1e-6) -> np.ndarray:
        """``u(y) = phi^-1(y) - y`` at the voxel centres of the fixed (inhale) ``grid``, (nz, ny, nx, 3) mm, LPS.

        This is the ITK resampling convention of transform files (``sitk.DisplacementFieldTransform`` of this
        field resamples an exhale image onto the inhale grid).
        """
        field = np.empty((*grid.shape, 3))
        for zs, pts in grid.slabs():
            field[zs] = self.inverse(pts, tol=tol) - pts
        return field

    def parameters(self) -> dict:
        """JSON-ready description (mm, LPS)."""
        return {"type": "breathing", "phi": "exhale->inhale", "coordinate_system": "LPS", "units": "mm",
                **{k: float(v) for k, v in self.__dict__.items()}}


class BreathingTransform(Transform):
    """A :class:`BreathingMotion` as a library :class:`~RobotSlicer.Logic.transforms.Transform` (exhale -> inhale):
    the ground-truth phi of a synthetic pair, to compose with or compare against registration results."""

    def __init__(self, motion: BreathingMotion) -> None:
        self.motion = motion

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        moved = self.motion.apply(points.detach().cpu().to(torch.float64).numpy())
        return torch.from_numpy(moved).to(device=points.device, dtype=points.dtype)

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        """The analytic inverse ``BreathingMotion.inverse`` (inhale -> exhale)."""
        moved = self.motion.inverse(points.detach().cpu().to(torch.float64).numpy())
        return torch.from_numpy(moved).to(device=points.device, dtype=points.dtype)

    def parameters(self) -> dict:
        return self.motion.parameters()


def warp_volumes(volumes: Sequence[np.ndarray], grid: VolumeGrid, motion: BreathingMotion, *,
                 orders: Sequence[int], fills: Sequence[float], tol: float = 1e-6,
                 jacobian: bool = False) -> list[np.ndarray]:
    """Exhale volumes seen at inhale: ``inhale(y) = exhale(phi^-1(y))`` on the same ``grid``.

    Each volume has shape ``(nz, ny, nx)``; ``orders`` are the spline orders of ``scipy.ndimage.map_coordinates``
    (1 for CT, 0 for masks), ``fills`` the values given to voxels whose pre-image falls outside the volume.
    ``phi^-1`` is evaluated once per slab of the grid (Newton tolerance ``tol`` mm) for all volumes. With
    ``jacobian``, one more float32 array is appended: ``det D phi`` at the pre-image ``phi^-1(y)`` of each voxel.
    """
    from scipy.ndimage import map_coordinates

    if not len(volumes) == len(orders) == len(fills):
        raise InputError("orders, fills: expected one order and one fill value per volume")
    for v in volumes:
        if tuple(v.shape) != grid.shape:
            raise InputError(f"volumes: expected arrays of shape {grid.shape}, got {v.shape}")
    out = [np.empty(grid.shape, dtype=v.dtype) for v in volumes]
    det = np.empty(grid.shape, dtype=np.float32) if jacobian else None
    for zs, pts in grid.slabs():
        pre = motion.inverse(pts, tol=tol)
        coords = grid.world_to_array_coordinates(pre)
        for src, dst, order, fill in zip(volumes, out, orders, fills, strict=True):
            dst[zs] = map_coordinates(src, coords, order=order, mode="constant", cval=fill)
        if det is not None:
            det[zs] = motion.jacobian_determinant(pre)
    return out if det is None else [*out, det]
