r"""Lung masks from chest CT (HU): air threshold, body exterior, trachea and main bronchi, holes, left / right.

:func:`segment_lungs` follows the classical threshold-and-components scheme (Hu, Hoffman & Reinhardt, IEEE TMI
2001):

1. **air**: voxels below ``air_hu`` (-400 HU: lung parenchyma and air, not tissue);
2. **body exterior**: air components (26-connected) that touch the in-plane border of the volume (array axes j and
   i; axial acquisitions) are outside the body and dropped;
3. **trachea and main bronchi**: the large airways hold pure air. Seeds are the small dark blobs (below
   ``airway_hu`` after a 1 mm Gaussian, cross-section below ``trachea_area_mm2``) in the most cranial slice of the
   remaining air; the dark component grown from them (26-connected, ``airway_hu``), dilated by one voxel for the
   wall's partial volume, is removed -- unless it exceeds ``airway_max_ml`` (it leaked into the parenchyma; then
   nothing is removed and a warning is logged);
4. **lungs**: the largest remaining components, kept while larger than ``min_lung_fraction`` of the largest (at
   most two); **hole filling** of vessels slice by slice (axial) and in 3D;
5. **left / right**: label 1 is the right lung (world LPS x < the other's), 2 the left lung. When the lungs touch
   (one component), they are cut at the thinnest sagittal plane of the central part when it is narrower than
   ``junction_fraction`` of the median section; otherwise the component is one lung, right when it lies at
   x below the centre of the field of view.

Cranial means larger world z (LPS S); the direction matrix is honoured.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage as ndi

from ..io import ImageGeometry

log = logging.getLogger("RobotSlicer.Logic.particles")

RIGHT_LUNG, LEFT_LUNG = 1, 2
_FULL = np.ones((3, 3, 3), dtype=bool)


def voxel_world_coordinate(shape: tuple[int, ...], geometry: ImageGeometry, axis: int,
                           flat_index: np.ndarray) -> np.ndarray:
    """World coordinate ``axis`` (0 L, 1 P, 2 S; mm) of the voxels ``flat_index`` of an array of ``shape`` (k, j, i)."""
    k, j, i = np.unravel_index(flat_index, shape)
    row = geometry.matrix[axis]
    return geometry.origin[axis] + row[0] * i + row[1] * j + row[2] * k


def _remove_exterior(air: np.ndarray) -> np.ndarray:
    labels, _ = ndi.label(air, structure=_FULL)
    border = np.unique(np.concatenate([labels[:, 0].ravel(), labels[:, -1].ravel(), labels[:, :, 0].ravel(),
                                       labels[:, :, -1].ravel()]))
    return air & ~np.isin(labels, border[border > 0])


def _airways(hu: np.ndarray, inside: np.ndarray, geometry: ImageGeometry, airway_hu: float,
             trachea_area_mm2: float, airway_max_ml: float) -> np.ndarray:
    """The trachea and main bronchi (module docstring, step 3) as a boolean mask, possibly empty."""
    spacing = np.asarray(geometry.spacing)[::-1]
    dark = inside & (ndi.gaussian_filter(hu, 1.0 / spacing) < airway_hu)
    if not dark.any():
        return dark
    flat = np.flatnonzero(dark.ravel())
    z = voxel_world_coordinate(hu.shape, geometry, 2, flat)
    top = np.unravel_index(flat[np.argmax(z)], hu.shape)[0]  # the array slice holding the most cranial dark voxel
    blobs, n = ndi.label(dark[top])
    if n == 0:
        return np.zeros_like(dark)
    area = np.bincount(blobs.ravel(), minlength=n + 1)[1:] * spacing[1] * spacing[2]
    seeds = np.zeros_like(dark)
    seeds[top] = np.isin(blobs, 1 + np.flatnonzero(area <= trachea_area_mm2))
    components, _ = ndi.label(dark, structure=_FULL)
    airway = np.isin(components, np.unique(components[seeds & dark]))
    volume_ml = float(airway.sum()) * float(np.prod(spacing)) / 1000.0
    if volume_ml > airway_max_ml:
        log.warning("lung mask: the airway region grown from the trachea (%.0f ml) leaked into the parenchyma; "
                    "trachea and bronchi were not removed", volume_ml)
        return np.zeros_like(dark)
    return ndi.binary_dilation(airway, structure=_FULL) if airway.any() else airway


def left_right_labels(mask: np.ndarray, geometry: ImageGeometry, min_lung_fraction: float = 0.1,
                      junction_fraction: float = 0.25, keep_all: bool = False) -> np.ndarray:
    """uint8 labels of a binary lung ``mask``: 1 right lung, 2 left lung (module docstring, steps 4-5).

    With ``keep_all`` (a mask given by the user) every voxel of ``mask`` is kept: the voxels outside the two lungs
    take the label of the nearest lung voxel; otherwise they are dropped (small air pockets, bowel gas).
    """
    components, n = ndi.label(mask, structure=_FULL)
    out = np.zeros(mask.shape, dtype=np.uint8)
    if n == 0:
        return out
    sizes = np.bincount(components.ravel(), minlength=n + 1)[1:]
    order = np.argsort(-sizes)
    kept = [int(c) + 1 for c in order[:2] if sizes[c] >= min_lung_fraction * sizes[order[0]]]
    if len(kept) == 2:
        centroids = np.asarray(ndi.center_of_mass(mask, components, kept))  # (2, 3) array index (k, j, i)
        x = geometry.index_to_world(centroids[:, ::-1])[:, 0]
        right, left = (kept[0], kept[1]) if x[0] < x[1] else (kept[1], kept[0])
        out[components == right] = RIGHT_LUNG
        out[components == left] = LEFT_LUNG
    else:
        flat = np.flatnonzero(components.ravel() == kept[0])
        x = voxel_world_coordinate(mask.shape, geometry, 0, flat)
        lo, hi = np.percentile(x, [30.0, 70.0])
        counts, edges = np.histogram(x, bins=max(int((hi - lo) / 1.0), 1), range=(lo, hi))
        if counts.min() < junction_fraction * np.median(counts):  # two lungs joined by a narrow junction
            cut = edges[np.argmin(counts)] + 0.5 * (edges[1] - edges[0])
            out.ravel()[flat] = np.where(x < cut, RIGHT_LUNG, LEFT_LUNG)
        else:  # one lung: its side from the centre of the field of view
            centre = geometry.index_to_world((np.asarray(geometry.size) - 1.0)[None] / 2.0)[0, 0]
            out.ravel()[flat] = RIGHT_LUNG if x.mean() < centre else LEFT_LUNG
    rest = mask & (out == 0)
    if keep_all and rest.any():
        nearest = ndi.distance_transform_edt(out == 0, sampling=geometry.spacing[::-1], return_distances=False,
                                             return_indices=True)
        out[rest] = out[tuple(axis[rest] for axis in nearest)]
    return out


def segment_lungs(hu: np.ndarray, geometry: ImageGeometry, *, air_hu: float = -400.0, airway_hu: float = -950.0,
                  trachea_area_mm2: float = 800.0, airway_max_ml: float = 200.0,
                  min_lung_fraction: float = 0.1) -> np.ndarray:
    """Lung labels (uint8, array shape; 1 right, 2 left, 0 elsewhere) of a CT ``hu`` (HU) on ``geometry``.

    Steps and parameters in the module docstring. Returns an all-zero array when no lung is found.
    """
    hu = np.asarray(hu, dtype=np.float32)
    inside = _remove_exterior(hu < air_hu)
    labels = np.zeros(hu.shape, dtype=np.uint8)
    if not inside.any():
        return labels
    box = tuple(slice(int(a.min()), int(a.max()) + 1) for a in np.nonzero(inside))  # the rest runs on this box
    start = np.array([b.start for b in box], dtype=np.float64)
    sub_geometry = ImageGeometry(tuple(b.stop - b.start for b in box)[::-1], geometry.spacing,
                                 tuple(geometry.index_to_world(start[None, ::-1])[0]), geometry.direction)
    inside = inside[box]
    inside &= ~_airways(hu[box], inside, sub_geometry, airway_hu, trachea_area_mm2, airway_max_ml)
    sub = left_right_labels(inside, sub_geometry, min_lung_fraction)
    for lung in (RIGHT_LUNG, LEFT_LUNG):
        part = sub == lung
        if part.any():  # vessels: holes slice by slice, then in 3D
            sub[_fill_holes(_fill_holes(part, in_plane=True), in_plane=False) & (sub == 0)] = lung
    labels[box] = sub
    return labels


def _fill_holes(mask: np.ndarray, in_plane: bool) -> np.ndarray:
    """``mask`` with its holes filled: components of the background (4-connected within each axial slice when
    ``in_plane``, else 6-connected in 3D) that do not touch the border of the array (of the slice)."""
    structure = ndi.generate_binary_structure(3, 1)
    if in_plane:
        structure[0] = structure[2] = False
    background, _ = ndi.label(~mask, structure=structure)
    faces = [background[:, 0], background[:, -1], background[:, :, 0], background[:, :, -1]]
    if not in_plane:
        faces += [background[0], background[-1]]
    border = np.unique(np.concatenate([f.ravel() for f in faces]))
    return mask | ((background > 0) & ~np.isin(background, border))
