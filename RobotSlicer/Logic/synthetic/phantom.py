r"""Chest CT phantoms rendered from a vessel tree: HU volumes and lung masks on a :class:`VolumeGrid` (LPS).

The volume is built in layers (all intensities in HU, lengths in mm):

- air (``air_hu``) outside an elliptic-cylinder body; a subcutaneous fat layer (``fat_hu``, ``fat_mm`` thick);
  soft tissue (``soft_tissue_hu``) for the chest wall and the mediastinum; a vertebral column (``bone_hu``);
- the lungs (``LungPair``), with partial volume at their surface (the binary mask blurred by the scanner's
  point-spread function), filled with parenchyma ``parenchyma_hu`` plus a gravity-dependent gradient (denser
  posteriorly, ``gravity_hu`` across the lung depth) and a texture: white noise smoothed with a Gaussian of
  ``texture_mm``, scaled to ``texture_hu`` standard deviation;
- the vessels as tubes of ``vessel_hu`` with partial volume: a voxel at distance ``d`` from the centerline of a
  branch of radius ``r`` holds the vessel fraction ``f = Phi((r - d) / sigma_n)``, ``Phi`` the normal CDF and
  ``sigma_n^2 = sum_k n_k^2 sigma_k^2`` the point-spread variance along the unit direction ``n`` from the centerline
  to the voxel, with ``sigma_k^2 = spacing_k^2 / 12 + psf_mm^2`` (box slice profile plus in-plane blur);
  ``HU <- HU + L f (vessel_hu - HU)`` with ``L`` the lung fraction (vessels end at the lung surface);
- Gaussian noise of ``noise_hu`` (:func:`add_noise`), added separately so that a warped copy gets fresh noise.

Vessel fractions are rasterised by splatting: the centerline is sampled densely (spacing ``clip(r / 2, 0.5,
1)`` mm), and each sample writes ``f`` into the voxels of a stencil of radius ``r + 3 sigma`` around it with
``numpy.maximum.at`` (the largest fraction wins) -- vectorised by radius class, no loop over voxels. Everything
that concerns the lungs is computed on the sub-grid of their bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.special import ndtr

from ..arrays import check_non_negative, check_positive
from ..errors import InputError
from .grid import VolumeGrid
from .trees import LungPair, VesselTree


@dataclass(frozen=True)
class PhantomParameters:
    """Intensities (HU) and lengths (mm) of the phantom; see the module docstring."""

    air_hu: float = -1000.0
    fat_hu: float = -100.0
    soft_tissue_hu: float = 40.0
    bone_hu: float = 700.0
    parenchyma_hu: float = -850.0
    gravity_hu: float = 40.0
    texture_hu: float = 25.0
    texture_mm: float = 2.0
    vessel_hu: float = 40.0
    noise_hu: float = 20.0
    psf_mm: float = 0.5
    wall_mm: float = 18.0
    fat_mm: float = 10.0
    spine_radius_mm: float = 16.0

    def __post_init__(self) -> None:
        for name in ("texture_mm", "psf_mm", "wall_mm", "fat_mm", "spine_radius_mm"):
            check_positive(getattr(self, name), name)
        for name in ("texture_hu", "noise_hu"):
            check_non_negative(getattr(self, name), name)


def _psf_sigmas(grid: VolumeGrid, psf_mm: float) -> np.ndarray:
    """Per-axis point-spread deviation ``sigma_k`` in mm (box slice profile plus Gaussian blur)."""
    return np.sqrt(np.asarray(grid.spacing) ** 2 / 12.0 + psf_mm**2)


def lung_mask(lungs: LungPair, grid: VolumeGrid) -> np.ndarray:
    """Binary lung mask (uint8, (nz, ny, nx)): 1 for a voxel centre inside either lung, 0 elsewhere."""
    mask = np.zeros(grid.shape, dtype=np.uint8)
    for lung in lungs.lungs:
        try:
            sub, box = grid.crop(*lung.bounds())
        except ValueError:
            continue  # the lung lies outside the grid
        for zs, pts in sub.slabs():
            mask[box][zs] |= lung.contains(pts).astype(np.uint8)
    return mask


def _stencil(reach: float, spacing: np.ndarray) -> np.ndarray:
    """Integer voxel offsets (O, 3) that can lie within ``reach`` mm of a point inside the central voxel."""
    half = np.ceil(reach / spacing + 0.5).astype(np.int64)
    grids = np.meshgrid(*[np.arange(-h, h + 1) for h in half], indexing="ij")
    offsets = np.stack([g.ravel() for g in grids], axis=1)
    gap = np.maximum(np.abs(offsets) * spacing - spacing / 2.0, 0.0)  # distance to the central voxel's box
    return offsets[np.sqrt((gap**2).sum(1)) <= reach]


def vessel_fraction(tree: VesselTree, grid: VolumeGrid, psf_mm: float = 0.5,
                    max_candidates: int = 4_000_000) -> np.ndarray:
    """The partial-volume vessel fraction ``f`` in [0, 1] on ``grid`` (float32, (nz, ny, nx)); module docstring."""
    sig2 = (_psf_sigmas(grid, check_positive(psf_mm, "psf_mm")) ** 2).astype(np.float32)
    spacing = np.asarray(grid.spacing)
    # h = clip(r / 2, 0.5, 1) mm: the distance to the sampled centerline exceeds the distance to the branch by at
    # most h^2 / (8 r) at the tube surface (0.06 mm for r = 0.5 mm)
    points, branch = tree.sample(np.clip(tree.radius / 2.0, 0.5, 1.0))
    radius = tree.radius[branch]
    base = np.rint(grid.continuous_index(points)).astype(np.int64)
    size = np.asarray(grid.size)
    keep = np.all((base >= 0) & (base < size), axis=1)
    points, radius, base = points[keep], radius[keep], base[keep]
    # a margin around the array makes every stencil fit; it is cropped at the end
    pad = _stencil(float(radius.max(initial=0.0)) + 3.0 * float(np.sqrt(sig2.max())), spacing).max(axis=0,
                                                                                                  initial=0)
    padded = size + 2 * pad
    frac = np.zeros(int(np.prod(padded)), dtype=np.float32)
    strides = np.array([1, padded[0], padded[0] * padded[1]])
    base_flat = (base + pad) @ strides
    delta = (points - (base * spacing + np.asarray(grid.origin))).astype(np.float32)  # sample - voxel centre
    edges = np.concatenate([[0.0], 2.0 ** np.arange(-1, 4), [np.inf]])  # radius classes, one stencil each
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = np.flatnonzero((radius > lo) & (radius <= hi))
        if not sel.size:
            continue
        offsets = _stencil(float(radius[sel].max()) + 3.0 * float(np.sqrt(sig2.max())), spacing)
        off_mm = (offsets * spacing).astype(np.float32)
        off_flat = offsets @ strides
        per_chunk = max(1, max_candidates // len(offsets))
        for k0 in range(0, sel.size, per_chunk):
            s = sel[k0:k0 + per_chunk]
            vec = off_mm[None, :, :] - delta[s, None, :]  # voxel centre - sample, (S, O, 3) mm
            sq = vec * vec
            d2 = sq.sum(axis=2)
            var_n = (sq @ sig2) / np.maximum(d2, np.float32(1e-12))
            var_n = np.where(d2 > 1e-12, var_n, sig2.mean())
            f = ndtr((radius[s, None].astype(np.float32) - np.sqrt(d2)) / np.sqrt(var_n))
            hit = f > 1e-3
            np.maximum.at(frac, (base_flat[s, None] + off_flat[None, :])[hit], f[hit])
    frac = frac.reshape(padded[::-1])
    return np.ascontiguousarray(frac[pad[2]:pad[2] + size[2], pad[1]:pad[1] + size[1], pad[0]:pad[0] + size[0]])


def _smoothed_noise(grid: VolumeGrid, sigma_mm: float, rng: np.random.Generator) -> np.ndarray:
    """White noise smoothed by a Gaussian of ``sigma_mm``, rescaled to unit standard deviation, float32."""
    field = rng.standard_normal(grid.shape, dtype=np.float32)
    sig_vox = [sigma_mm / s for s in (grid.spacing[2], grid.spacing[1], grid.spacing[0])]
    field = gaussian_filter(field, sig_vox, truncate=3.0)
    return field / max(float(field.std()), 1e-12)


def _body(lungs: LungPair, grid: VolumeGrid, p: PhantomParameters) -> np.ndarray:
    """Air, fat, soft tissue and spine of one axial slice (float32, (ny, nx)); the body is a z-invariant cylinder."""
    low, high = lungs.bounds()
    x = grid.axis(0)[None, :]
    y = grid.axis(1)[:, None]
    yc = 0.5 * (low[1] + high[1])
    semi_x = max(abs(low[0]), abs(high[0])) + 0.5 * p.wall_mm
    semi_y = 0.5 * (high[1] - low[1]) + 0.5 * p.wall_mm
    rho = np.sqrt((x / semi_x) ** 2 + ((y - yc) / semi_y) ** 2)  # 1 inside the chest wall, mid-depth
    margin = min(semi_x, semi_y)
    body = np.where(rho <= 1.0 + 0.5 * p.wall_mm / margin, p.soft_tissue_hu,
                    np.where(rho <= 1.0 + (0.5 * p.wall_mm + p.fat_mm) / margin, p.fat_hu, p.air_hu))
    spine = np.hypot(x, y - (high[1] + p.spine_radius_mm)) <= p.spine_radius_mm
    return np.where(spine, p.bone_hu, body).astype(np.float32)


@dataclass
class PhantomVolumes:
    """A noise-free phantom on its grid, arrays (nz, ny, nx).

    Attributes
    ----------
    hu : float32
        CT values in HU.
    mask : uint8
        Lung mask (1 inside either lung).
    parenchyma : float32
        ``L (1 - f) (P + 1000)``: the part of ``hu + 1000`` that belongs to the lung parenchyma (``L`` lung
        fraction, ``f`` vessel fraction, ``P`` parenchyma HU). Breathing dilutes it: at inhale it becomes
        ``parenchyma / det D phi`` (mass conservation), while vessels and the body keep their density.
    """

    hu: np.ndarray
    mask: np.ndarray
    parenchyma: np.ndarray


def render_ct(tree: VesselTree, lungs: LungPair, grid: VolumeGrid, parameters: PhantomParameters | None = None,
              seed: int = 0) -> PhantomVolumes:
    """The noise-free phantom of ``tree`` in ``lungs`` on ``grid`` (module docstring).

    The lung-related layers (partial-volume lung fraction, parenchyma, vessels) are computed on the sub-grid of
    the lungs' bounding box plus a margin of three point-spread deviations; the rest is the body.
    Raises ``ValueError`` when no voxel of ``grid`` lies inside the lungs.
    """
    p = PhantomParameters() if parameters is None else parameters
    rng = np.random.default_rng(seed)
    low, high = lungs.bounds()
    sig_mm = _psf_sigmas(grid, p.psf_mm)
    margin = 3.0 * sig_mm + np.asarray(grid.spacing)
    try:
        sub, box = grid.crop(low - margin, high + margin)
    except ValueError:
        raise InputError("grid: no voxel of the grid lies inside the lungs") from None
    mask_sub = lung_mask(lungs, sub)
    if not mask_sub.any():
        raise InputError("grid: no voxel of the grid lies inside the lungs")
    hu = np.broadcast_to(_body(lungs, grid, p), grid.shape).copy()
    lung_part = gaussian_filter(mask_sub.astype(np.float32), sig_mm[::-1] / np.asarray(grid.spacing)[::-1],
                                truncate=3.0)
    depth = ((sub.axis(1) - 0.5 * (low[1] + high[1])) / (0.5 * (high[1] - low[1])))[None, :, None]
    paren = (p.parenchyma_hu + 0.5 * p.gravity_hu * depth).astype(np.float32)
    paren = paren + np.float32(p.texture_hu) * _smoothed_noise(sub, p.texture_mm, rng)
    lung_tissue = lung_part * (1.0 - vessel_fraction(tree, sub, p.psf_mm))  # L (1 - f)
    inner = hu[box]  # a view: the updates below write into hu
    inner += lung_part * (paren - inner)
    inner += (lung_part - lung_tissue) * (np.float32(p.vessel_hu) - inner)
    mask = np.zeros(grid.shape, dtype=np.uint8)
    mask[box] = mask_sub
    parenchyma = np.zeros(grid.shape, dtype=np.float32)
    parenchyma[box] = lung_tissue * (paren - np.float32(p.air_hu))
    return PhantomVolumes(hu, mask, parenchyma)


def add_noise(hu: np.ndarray, noise_hu: float, rng: np.random.Generator) -> np.ndarray:
    """``hu`` plus white Gaussian noise of ``noise_hu``, rounded to int16 HU (clipped to [-1024, 3071])."""
    check_non_negative(noise_hu, "noise_hu")
    noisy = hu + np.float32(noise_hu) * rng.standard_normal(hu.shape, dtype=np.float32)
    return np.clip(np.rint(noisy), -1024, 3071).astype(np.int16)
