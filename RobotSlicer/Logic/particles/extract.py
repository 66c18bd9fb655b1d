r"""CT -> vessel particles: the whole extraction, its parameters, input checks and the content-addressed cache.

:func:`extract_particles` runs, on the bounding box of the lungs only (float32):

1. the lung mask (given, or :func:`.lungmask.segment_lungs`), labelled right (1) / left (2);
2. outside the lungs the CT is replaced by the median lung HU and that median is subtracted, so that the chest
   wall, mediastinum and lung surface give no Hessian response (vessels then end at the lung boundary);
3. multiscale Frangi vesselness (:mod:`.vesselness`), ridge non-maximum suppression, direction and bias-corrected
   radius (:mod:`.centerlines`);
4. removal of particles closer than ``boundary_mm`` plus three times their scale to the outside of the mask
   (lung-boundary responses: the filters' reach must stay in the lung) and of airway responses: a particle on pure
   air (below ``airway_hu`` after a 0.5 mm Gaussian) or with pure air within ``radius + airway_wall_mm`` across the
   vessel sits in or on the wall of an airway (vessels lie in parenchyma);
5. radius-weighted voxel-grid resampling to ``spacing_mm`` or ``count`` (:mod:`.resample`).

The result is a :class:`~RobotSlicer.Logic.cloud.VesselCloud` in world LPS mm with ``radius`` (mm), ``weights``
(the summed radius x centerline length of the merged particles, mm^2), and arrays named as the Chest Imaging
Platform's particles: ``hevec0`` (unit vessel direction), ``h0 >= h1 >= h2`` (scale-normalised Hessian eigenvalues,
HU; ``h0`` ~ 0 along the vessel), ``val`` (vesselness in [0, 1]), ``scale`` (the selected scale in voxels of the
geometric-mean spacing), plus ``lung`` (0 right, 1 left, as :meth:`~RobotSlicer.Logic.synthetic.VesselTree.centerline`).

**Cache.** The cloud is stored in ``cache_dir`` under the SHA-256 of the CT array bytes, its dtype and geometry, the
mask (bytes and geometry, or "segmented"), the parameters and :data:`CACHE_VERSION`; the same input never runs
twice. Both scans of a pair go through the same function with the same parameters.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from ..cloud import VesselCloud
from ..errors import InputError
from ..io import ImageGeometry, Volume, read_cloud, write_cloud
from .centerlines import Centerline, ridge_centerline
from .lungmask import left_right_labels, segment_lungs
from .resample import grid_resample, spacing_for_count
from .vesselness import multiscale_vesselness

log = logging.getLogger("RobotSlicer.Logic.particles")

#: Bumped whenever the algorithm changes what it returns, so that old cache entries are not reused.
CACHE_VERSION = "particles-1"
#: Default cache folder: ``$ROBOTSLICER_CACHE`` or ``~/.cache/robotslicer``, sub-folder ``particles``.
DEFAULT_CACHE = Path(os.environ.get("ROBOTSLICER_CACHE", Path.home() / ".cache" / "robotslicer")) / "particles"

Progress = Callable[[str], None]


@dataclass(frozen=True)
class ParticleParameters:
    """Parameters of the extraction (lengths in mm, intensities in HU); module docstring for the steps.

    ``sigmas_mm``: the scales, geometric (vessel radii about 0.7 to 8 mm). ``alpha``, ``beta``, ``c_hu``: Frangi's
    constants. ``threshold``: least vesselness of a centerline voxel; ``min_vesselness``: least vesselness for a
    scale to count. ``min_voxels``: floor of the filter deviation in voxels. ``psf_mm``: in-plane blur of the
    scanner (radius correction). ``boundary_mm``, ``airway_hu``, ``airway_wall_mm``: step 4. ``step_mm``: largest
    distance between particles along the chord of a centerline voxel. ``spacing_mm`` or ``count``: step 5 (both
    None: the particles of the chords, unmerged).
    """

    sigmas_mm: tuple[float, ...] = (0.6, 0.85, 1.2, 1.7, 2.4, 3.4, 4.8)
    alpha: float = 0.5
    beta: float = 0.5
    c_hu: float = 100.0
    threshold: float = 0.2
    min_vesselness: float = 0.05
    min_voxels: float = 0.8
    psf_mm: float = 0.5
    boundary_mm: float = 1.0
    airway_hu: float = -960.0
    airway_wall_mm: float = 1.5
    step_mm: float = 0.5
    spacing_mm: float | None = 1.0
    count: int | None = None

    def __post_init__(self) -> None:
        sig = np.asarray(self.sigmas_mm, dtype=np.float64)
        if sig.ndim != 1 or sig.size < 3 or np.any(sig <= 0) or np.any(np.diff(np.log(sig)) <= 0):
            raise InputError(f"sigmas_mm: expected at least three increasing positive scales, got {self.sigmas_mm}")
        for name in ("alpha", "beta", "c_hu", "min_voxels", "psf_mm", "step_mm"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_vesselness <= self.threshold <= 1:
            raise InputError(f"threshold: need 0 <= min_vesselness <= threshold <= 1, got {self.min_vesselness}, "
                             f"{self.threshold}")
        if self.spacing_mm is not None and self.count is not None:
            raise InputError("spacing_mm, count: give at most one resampling target")
        if self.spacing_mm is not None and not self.spacing_mm > 0:
            raise InputError(f"spacing_mm: must be positive, got {self.spacing_mm}")
        if self.count is not None and int(self.count) < 1:
            raise InputError(f"count: must be >= 1, got {self.count}")


# ------------------------------------------------------------------------------------------------ checks
def check_ct(ct: Volume, name: str = "ct") -> np.ndarray:
    """The CT array as float32 after checking it is a 3D volume in Hounsfield units (ValueError naming ``name``)."""
    if not isinstance(ct, Volume):
        raise InputError(f"{name}: expected a Volume (array with its geometry), got {type(ct).__name__}")
    array = np.asarray(ct.array)
    if array.ndim != 3 or min(array.shape) < 5:
        raise InputError(f"{name}: expected a 3D volume of at least 5 voxels per axis, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise InputError(f"{name}: expected real intensities, got dtype {array.dtype}")
    hu = array.astype(np.float32, copy=False)
    lo, hi = float(hu.min()), float(hu.max())
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError(f"{name}: the volume holds NaN or infinite values")
    if lo > -500.0 or hi - lo < 500.0:
        raise InputError(f"{name}: intensities span [{lo:g}, {hi:g}], which is not a CT in Hounsfield units "
                         "(air near -1000 HU, lung about -850 HU, vessels about 40 HU)")
    return hu


def check_mask(mask: Volume | np.ndarray, geometry: ImageGeometry, name: str = "mask") -> np.ndarray:
    """A boolean lung mask of the CT grid from a Volume (same geometry) or an array (same shape)."""
    if isinstance(mask, Volume):
        g = mask.geometry
        same = (g.size == geometry.size and np.allclose(g.spacing, geometry.spacing, atol=1e-4)
                and np.allclose(g.origin, geometry.origin, atol=1e-3)
                and np.allclose(g.direction, geometry.direction, atol=1e-5))
        if not same:
            raise InputError(f"{name}: its geometry {g} does not match the CT's {geometry}")
        array = mask.array
    else:
        array = np.asarray(mask)
        shape = tuple(reversed(geometry.size))
        if array.shape != shape:
            raise InputError(f"{name}: shape {array.shape} does not match the CT array shape {shape}")
    out = array != 0
    if not out.any():
        raise InputError(f"{name}: the lung mask is empty")
    return out


# ------------------------------------------------------------------------------------------------- cache
def cache_key(hu: np.ndarray, geometry: ImageGeometry, mask: np.ndarray | None, parameters: ParticleParameters) -> str:
    """SHA-256 (hex) of everything the extraction depends on (module docstring)."""
    digest = hashlib.sha256(CACHE_VERSION.encode())
    digest.update(np.ascontiguousarray(hu).tobytes())
    digest.update(repr((str(hu.dtype), hu.shape, geometry, asdict(parameters))).encode())
    digest.update(b"segmented" if mask is None else np.packbits(mask).tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------- steps
def _lung_box(labels: np.ndarray, margin: np.ndarray) -> tuple[slice, ...]:
    """Array slices of the bounding box of ``labels > 0`` grown by ``margin`` voxels per axis."""
    box = []
    for axis, m in enumerate(margin):
        used = np.flatnonzero(np.any(labels, axis=tuple(a for a in range(3) if a != axis)))
        box.append(slice(max(int(used[0]) - int(m), 0), min(int(used[-1]) + 1 + int(m), labels.shape[axis])))
    return tuple(box)


def _off_wall(line: Centerline, smoothed: np.ndarray, spacing: np.ndarray, airway_hu: float,
              wall_mm: float) -> np.ndarray:
    """False for the particles on pure air or with pure air across the vessel within ``radius + wall_mm``: airway
    walls, and airway axes (a ring of wall seen at a large scale looks like a tube)."""
    reach = line.radius + wall_mm
    clean = ndi.map_coordinates(smoothed, line.index.T, order=1, mode="nearest") >= airway_hu
    for angle in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
        offset = np.cos(angle) * line.vectors[:, :, 1] + np.sin(angle) * line.vectors[:, :, 2]  # mm, unit
        where = line.index + reach[:, None] * offset / spacing
        clean &= ndi.map_coordinates(smoothed, where.T, order=1, mode="nearest") >= airway_hu
    return clean


def _along_vessel(line: Centerline, spacing: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, Centerline]:
    """Particles at most ``step`` mm apart along the chord of the centerline inside each centerline voxel:
    continuous array indices (M, 3), masses ``radius x chord length / n`` (M,), and the centerline rows repeated."""
    length = line.chord[:, 1] - line.chord[:, 0]
    n = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    row = np.repeat(np.arange(len(n)), n)
    u = (np.arange(row.size) - np.repeat(np.cumsum(n) - n, n) + 0.5) / n[row]  # in (0, 1)
    t = line.chord[row, 0] + u * length[row]
    index = line.index[row] + t[:, None] * line.direction[row] / spacing
    repeated = Centerline(*(getattr(line, f.name)[row] for f in fields(Centerline)))
    return index, line.radius[row] * length[row] / n[row], repeated


def _extract(hu: np.ndarray, geometry: ImageGeometry, lung: np.ndarray | None, p: ParticleParameters,
             progress: Progress) -> VesselCloud:
    labels = segment_lungs(hu, geometry) if lung is None else left_right_labels(lung, geometry, keep_all=True)
    progress("lung mask")
    if not labels.any():
        raise InputError("ct: no lung found (no air region inside the body below -400 HU)")
    spacing = np.asarray(geometry.spacing, dtype=np.float64)[::-1]  # array-axis order (k, j, i)
    margin = np.ceil(3.0 * max(p.sigmas_mm) / spacing).astype(np.int64) + 2
    box = _lung_box(labels, margin)
    sub_labels = labels[box]
    inside = sub_labels > 0
    sub = hu[box]
    background = np.float32(np.median(sub[inside]))
    image = np.where(inside, sub, background) - background
    responses = multiscale_vesselness(image, inside, spacing, np.asarray(p.sigmas_mm), alpha=p.alpha, beta=p.beta,
                                      c=p.c_hu, min_vesselness=p.min_vesselness, min_voxels=p.min_voxels,
                                      progress=progress)
    del image
    line = ridge_centerline(responses, sub.shape, spacing, min_voxels=p.min_voxels, psf_mm=p.psf_mm,
                            threshold=p.threshold)
    del responses
    depth = ndi.distance_transform_edt(inside, sampling=spacing)
    nearest = np.clip(np.rint(line.index).astype(np.int64), 0, np.asarray(sub.shape) - 1)
    keep = depth[tuple(nearest.T)] >= p.boundary_mm + 3.0 * line.sigma
    smoothed = ndi.gaussian_filter(sub.astype(np.float32), 0.5 / spacing)  # noise down, lumen of 2 mm airways kept
    keep &= _off_wall(line, smoothed, spacing, p.airway_hu, p.airway_wall_mm)
    progress("centerlines")
    if not keep.any():
        log.warning("ct: no vessel found in the lungs; returning an empty cloud")
        return VesselCloud(np.zeros((0, 3)), radius=np.zeros(0), weights=np.zeros(0))
    line = Centerline(*(getattr(line, f.name)[keep] for f in fields(Centerline)))
    index, mass, line = _along_vessel(line, spacing, p.step_mm)
    nearest = np.clip(np.rint(index).astype(np.int64), 0, np.asarray(sub.shape) - 1)
    side = sub_labels[tuple(nearest.T)].astype(np.float64) - 1.0
    axes = np.reshape(geometry.direction, (3, 3))
    points = geometry.index_to_world((index + [s.start for s in box])[:, ::-1])
    direction = line.direction[:, ::-1] @ axes.T
    h_mean = float(np.prod(spacing) ** (1.0 / 3.0))
    ev = line.eigenvalues
    scalars = {"val": line.vesselness.astype(np.float64), "scale": line.sigma / h_mean,
               "h0": ev[:, 0], "h1": ev[:, 1], "h2": ev[:, 2], "lung": side}
    radius = line.radius
    target = p.spacing_mm if p.count is None else spacing_for_count(points, int(p.count))
    if target is not None:
        merged = grid_resample(points, radius, mass, direction, scalars, target)
        points, radius, direction = merged.pop("points"), merged.pop("radius"), merged.pop("direction")
        weights = merged.pop("weights")
        scalars = merged
        scalars["lung"] = np.rint(scalars["lung"])
    else:
        weights = mass
    arrays = {"hevec0": direction.astype(np.float32), **{k: v.astype(np.float32) for k, v in scalars.items()}}
    progress("particles")
    return VesselCloud(points, radius=radius, weights=weights, arrays=arrays)


def extract_particles(ct: Volume, mask: Volume | np.ndarray | None = None,
                      parameters: ParticleParameters | None = None, *,
                      cache_dir: str | os.PathLike | None = DEFAULT_CACHE,
                      progress: Progress | None = None) -> VesselCloud:
    r"""Vessel particles of a chest CT: points on the vessel centerlines, in world LPS mm, with their radii.

    The steps of the module docstring run on the lungs' bounding box: the lung mask (``mask``, else
    :func:`.lungmask.segment_lungs`); the CT outside the lungs flattened to the median lung HU; multiscale Frangi
    vesselness of bright tubes over the scales ``sigmas_mm`` (:mod:`.vesselness`,
    ``V = (1 - exp(-R_A^2 / 2 alpha^2)) exp(-R_B^2 / 2 beta^2) (1 - exp(-S^2 / 2 c^2))``); ridge non-maximum
    suppression, sub-voxel centerlines and the radius ``r = sqrt(2 (s^2 - p^2) / s)`` from the variance ``s`` of
    the strongest scale and the variance ``p`` of the scanner blur (:mod:`.centerlines`); removal of lung-boundary
    and airway-wall responses; particles at most ``step_mm`` apart along each centerline voxel's chord, each of
    mass radius x the chord length it stands for (mm^2); the mass-weighted voxel-grid resampling to
    ``spacing_mm`` or ``count`` (:mod:`.resample`). Array indices become world coordinates through the CT's
    geometry (origin, spacing, any orthonormal direction), so the cloud lies where the scanner put the vessels
    whatever the voxel order.

    Deterministic: the same CT, mask and parameters give the same cloud, which is stored in ``cache_dir`` under
    the SHA-256 of all of them (:func:`cache_key`) and read back instead of recomputed.

    Parameters
    ----------
    ct : Volume
        The CT in Hounsfield units (air near -1000 HU), with its geometry (mm, LPS, any orthonormal direction);
        any real dtype, computed in float32.
    mask : Volume or ndarray, optional
        Lung mask, non-zero inside: a Volume on the CT's geometry, or an array of the CT array's shape
        (``[k, j, i]``). None: segmented from the CT.
    parameters : ParticleParameters, optional
        Scales, Frangi constants, thresholds and the resampling target (default :class:`ParticleParameters`:
        particles resampled at 1 mm).
    cache_dir : path or None
        Cache folder (default :data:`DEFAULT_CACHE`); None disables the cache. Empty clouds are not cached.
    progress : callable, optional
        Called with the name of each finished step (``"lung mask"``, one per vesselness scale, ``"centerlines"``,
        ``"particles"``; ``"cache"`` on a cache hit).

    Returns
    -------
    VesselCloud
        ``points`` (N, 3) float64 mm LPS; ``radius`` (N,) mm; ``weights`` (N,) the summed masses of the merged
        particles (mm^2: radius x centerline length); ``arrays`` named as the Chest Imaging Platform's particles:
        ``hevec0`` (unit vessel direction, LPS), ``h0``, ``h1``, ``h2`` (scale-normalised Hessian eigenvalues, HU),
        ``val`` (vesselness in [0, 1]), ``scale`` (voxels of the geometric-mean spacing) and ``lung`` (0 right,
        1 left). Empty (N = 0, with a logged warning) when no vessel survives the thresholds.

    Raises
    ------
    InputError
        (a ``ValueError``) naming the argument: ``ct`` not a 3D :class:`Volume` of at least 5 voxels per axis,
        not finite, or not in HU; ``mask`` empty, or not on the CT's grid; ``ct`` with no lung found when the
        mask is segmented.

    Examples
    --------
    A vessel of radius 2.5 mm along S through a block of lung (1 mm voxels):

    >>> import numpy as np
    >>> from RobotSlicer.Logic.io import ImageGeometry, Volume
    >>> k, j, i = np.mgrid[:40, :40, :40]
    >>> tube = (i - 20.0) ** 2 + (j - 20.0) ** 2 <= 2.5 ** 2
    >>> ct = Volume(np.where(tube, 40.0, -850.0), ImageGeometry((40, 40, 40), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)))
    >>> mask = np.zeros((40, 40, 40), bool)
    >>> mask[2:-2, 2:-2, 2:-2] = True
    >>> cloud = extract_particles(ct, mask, ParticleParameters(spacing_mm=2.0), cache_dir=None)
    >>> bool(np.abs(cloud.points[:, :2] - 20.0).max() < 0.5), bool(abs(np.median(cloud.radius) - 2.5) < 0.5)
    (True, True)
    """
    p = ParticleParameters() if parameters is None else parameters
    hu = check_ct(ct)
    lung = None if mask is None else check_mask(mask, ct.geometry)
    report = progress or (lambda step: None)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{cache_key(hu, ct.geometry, lung, p)}.npz"
        if path.is_file():
            log.info("particles: cache hit %s", path)
            report("cache")
            return read_cloud(path, "cache")
    cloud = _extract(hu, ct.geometry, lung, p, report)
    if path is not None and len(cloud):
        path.parent.mkdir(parents=True, exist_ok=True)
        write_cloud(path, cloud)
    return cloud
