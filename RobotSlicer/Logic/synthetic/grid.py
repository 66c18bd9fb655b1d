"""The voxel grid of a synthetic CT volume: size, spacing and origin in mm, LPS, identity direction.

Arrays follow SimpleITK's ``GetArrayFromImage`` layout, shape ``(nz, ny, nx)``; voxel ``(i, j, k)`` (x, y, z
indices) sits at ``origin + spacing * (i, j, k)`` in LPS world mm.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..arrays import check_positive
from ..errors import InputError

#: DIR-Lab COPD case 1: 512 x 512 x 121 voxels of 0.625 x 0.625 x 2.5 mm.
DIRLAB_SIZE = (512, 512, 121)
DIRLAB_SPACING = (0.625, 0.625, 2.5)


@dataclass(frozen=True)
class VolumeGrid:
    """``size`` (nx, ny, nz) voxels, ``spacing`` (mm), ``origin`` (mm, LPS, centre of voxel 0)."""

    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.size) != 3 or any(int(n) < 1 for n in self.size):
            raise InputError(f"size: expected three positive voxel counts, got {self.size}")
        if len(self.spacing) != 3:
            raise InputError(f"spacing: expected three values, got {self.spacing}")
        for s in self.spacing:
            check_positive(s, "spacing")
        object.__setattr__(self, "size", tuple(int(n) for n in self.size))
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))

    @classmethod
    def centered(cls, size: tuple[int, int, int] = DIRLAB_SIZE,
                 spacing: tuple[float, float, float] = DIRLAB_SPACING) -> VolumeGrid:
        """A grid whose centre is the world origin (default: DIR-Lab-like 512 x 512 x 121, 0.625 x 0.625 x 2.5)."""
        probe = cls(size, spacing, (0.0, 0.0, 0.0))
        origin = tuple(-(n - 1) * s / 2.0 for n, s in zip(probe.size, probe.spacing, strict=True))
        return cls(probe.size, probe.spacing, origin)

    @classmethod
    def dirlab_field_of_view(cls, size: tuple[int, int, int]) -> VolumeGrid:
        """A centred grid of ``size`` voxels (nx, ny, nz) over DIR-Lab's field of view: the spacing is
        ``DIRLAB_SIZE * DIRLAB_SPACING / size`` mm (320 x 320 x 302.5 mm whatever the size)."""
        spacing = tuple(float(n0) * s0 / int(n) for n0, s0, n in zip(DIRLAB_SIZE, DIRLAB_SPACING, size, strict=True))
        return cls.centered(tuple(int(n) for n in size), spacing)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(nz, ny, nx)``."""
        return self.size[2], self.size[1], self.size[0]

    def axis(self, k: int) -> np.ndarray:
        """World coordinates (mm) of the voxel centres along axis ``k`` (0 = x/L, 1 = y/P, 2 = z/S)."""
        return self.origin[k] + self.spacing[k] * np.arange(self.size[k])

    def slabs(self, voxels_per_slab: int = 2_000_000) -> Iterator[tuple[slice, np.ndarray]]:
        """Yield ``(z slice, points)``: slabs of whole slices and their voxel centres, (nz_slab, ny, nx, 3) mm."""
        nx, ny, nz = self.size
        step = max(1, voxels_per_slab // (nx * ny))
        x, y = self.axis(0), self.axis(1)
        for k0 in range(0, nz, step):
            zs = self.axis(2)[k0:k0 + step]
            pts = np.empty((zs.size, ny, nx, 3))
            pts[..., 0] = x[None, None, :]
            pts[..., 1] = y[None, :, None]
            pts[..., 2] = zs[:, None, None]
            yield slice(k0, k0 + zs.size), pts

    def crop(self, lower: np.ndarray, upper: np.ndarray) -> tuple[VolumeGrid, tuple[slice, slice, slice]]:
        """The sub-grid of the voxels whose centres lie in the box ``[lower, upper]`` (mm), and its array slices.

        Raises ``ValueError`` when the box holds no voxel centre.
        """
        lo = np.ceil((np.asarray(lower) - self.origin) / self.spacing).astype(np.int64)
        hi = np.floor((np.asarray(upper) - self.origin) / self.spacing).astype(np.int64) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, self.size)
        if np.any(hi <= lo):
            raise InputError(f"lower, upper: the box {lower} - {upper} mm holds no voxel of the grid")
        origin = tuple(float(o + s * k) for o, s, k in zip(self.origin, self.spacing, lo, strict=True))
        sub = VolumeGrid(tuple(int(n) for n in hi - lo), self.spacing, origin)
        return sub, (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))

    def continuous_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel index ``(i, j, k)`` of world points (..., 3)."""
        return (np.asarray(points) - np.asarray(self.origin)) / np.asarray(self.spacing)

    def world_to_array_coordinates(self, points: np.ndarray) -> np.ndarray:
        """Coordinates for ``scipy.ndimage.map_coordinates`` on a ``(nz, ny, nx)`` array: shape (3, ...), (k, j, i)."""
        idx = self.continuous_index(points)
        return np.moveaxis(idx[..., ::-1], -1, 0)

    def to_sitk(self, array: np.ndarray):
        """A SimpleITK image of ``array`` (shape ``(nz, ny, nx)``) on this grid (LPS, identity direction)."""
        import SimpleITK as sitk  # noqa: N813 - the usual name

        if tuple(array.shape[:3]) != self.shape:
            raise InputError(f"array: expected shape {self.shape}, got {array.shape}")
        image = sitk.GetImageFromArray(array, isVector=array.ndim == 4)
        image.SetSpacing(self.spacing)
        image.SetOrigin(self.origin)
        return image
