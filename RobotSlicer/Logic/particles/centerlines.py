r"""Vessel centerlines from the multiscale responses: ridge localisation, direction and radius (mm).

**Ridge non-maximum suppression.** Around a voxel the smoothed image is :math:`L(x + \delta) \approx L + g^T\delta +
\tfrac12 \delta^T H \delta`. On a bright ridge the cross-section eigenvectors :math:`e_2, e_3` of :math:`H`
(:math:`\lambda_2, \lambda_3 < 0`) span the plane across the vessel and the ridge point is the maximum of the
quadratic in that plane,

.. math::  \delta = -\sum_{k = 2, 3} \frac{e_k^T g}{\lambda_k}\, e_k \qquad (\text{mm}),

a Newton step across the vessel. The vessel direction is :math:`e_1`. A voxel is a centerline voxel when the local
centerline, the line :math:`\delta + t e_1`, runs through the voxel (its box :math:`|x_a| \le h_a / 2`): every
vessel keeps exactly the voxels its centerline crosses, each with the chord :math:`t \in [t_0, t_1]` (mm) of that
line inside it, so that particles placed along the chords cover the centerline once, without gaps, on any grid
(a z-oriented vessel crosses one 2.5 mm voxel per slice; testing only whether the ridge point lies in the voxel
leaves gaps along oblique vessels). The boxes are grown by :data:`CHORD_SLACK` for this test, so that the
Newton step's overshoot leaves no gap where a centerline runs along a voxel face (the chords then overlap a little
there, and the voxel-grid resampling merges the particles).

**Radius from the scale (bias-corrected).** Model the vessel as a cylinder of radius :math:`r` (a uniform disk in
cross-section) seen through a Gaussian point-spread function of variance :math:`p` (mm^2), and filtered at
scale :math:`s = \sigma^2`. The blurred disk has total variance :math:`e = s + p`, and its second derivative across
the vessel at the centre is (divergence theorem over the disk)

.. math::  \partial_{xx} (G_e * D_r)(0) = \tfrac12 \nabla^2 (G_e * D_r)(0) = -\frac{r^2}{2 e^2}\, e^{-r^2 / 2e}.

The normalised response :math:`s\, |\partial_{xx}|` is largest where
:math:`\tfrac{d}{ds} \log = \tfrac1s - \tfrac2e + \tfrac{r^2}{2e^2} = 0`, i.e. :math:`s^2 - \tfrac{r^2}{2} s - p^2
= 0`:

.. math::  s^* = \frac{r^2}{4} + \sqrt{\frac{r^4}{16} + p^2}
           \quad\Longleftrightarrow\quad r = \sqrt{2\, \frac{s^{*2} - p^2}{s^*}} .

Without blur (:math:`p = 0`) this is the classical :math:`r = \sqrt2\, \sigma^*`; the point-spread function makes
the plain rule overestimate thin vessels -- at r = 1 mm by 0.12 mm in-plane (p = 0.28 mm^2: 0.625 mm voxels, 0.5 mm
blur) and by 0.46 mm across 2.5 mm slices (p = 0.77 mm^2) -- which the formula removes. On an anisotropic grid
:math:`s` and :math:`p` are taken along the cross-section direction :math:`e_k` (k = 2 or 3) that the filter floor
widens least (smallest :math:`e_k^T \mathrm{diag}(\sigma_a^2) e_k`: on 2.5 mm slices the in-plane one, whose
response alone varies with the scale below the floor), each as :math:`e_k^T \mathrm{diag}(\cdot) e_k` of the
per-axis variances; the point-spread variance per axis is
:math:`h_a^2 / 12 + \text{psf}^2` (box slice profile plus in-plane blur, mm). :math:`s^*` is refined between the
sampled scales by a parabola through the strengths of the neighbouring scales (in :math:`\log \sigma`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vesselness import HESSIAN_PAIRS, ScaleResponses, filter_sigmas, sorted_eigen

#: Each voxel's box is grown by this fraction of its side on every face for the chord test: the Newton step
#: overshoots the ridge of a Gaussian-like profile of width s by the factor s^2 / (s^2 - x^2) (5 % at x = 0.3 mm,
#: s = 1.3 mm), so a centerline running along a voxel face would otherwise be rejected by both voxels.
CHORD_SLACK = 0.1


def psf_variances(spacing: np.ndarray, psf_mm: float) -> np.ndarray:
    """Per-axis point-spread variance (mm^2) :math:`h_a^2 / 12 + \\text{psf}^2` of a CT with ``spacing`` (mm)."""
    return np.asarray(spacing, dtype=np.float64) ** 2 / 12.0 + float(psf_mm) ** 2


def radius_from_scale(s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Vessel radius (mm) from the filter variance ``s`` of the maximum response and the point-spread variance
    ``p`` (mm^2): :math:`r = \\sqrt{2 (s^2 - p^2) / s}` (module docstring), 0 where :math:`s \\le p`."""
    s = np.asarray(s, dtype=np.float64)
    return np.sqrt(np.maximum(2.0 * (s**2 - np.asarray(p) ** 2) / np.maximum(s, 1e-12), 0.0))


def refined_sigma(responses: ScaleResponses) -> np.ndarray:
    """Scale of the maximum strength (mm), refined by a parabola in :math:`\\log\\sigma` through the neighbours."""
    log_s = np.log(responses.sigmas)
    k = responses.scale
    inner = (k > 0) & (k < len(log_s) - 1)
    out = log_s[k].copy()
    i = np.flatnonzero(inner)
    r = responses.strength
    lo, mid, hi = r[i, k[i] - 1], r[i, k[i]], r[i, k[i] + 1]
    curv = lo - 2.0 * mid + hi
    step = 0.5 * (log_s[k[i] + 1] - log_s[k[i] - 1])
    shift = np.where(curv < 0, 0.5 * (lo - hi) / np.where(curv < 0, curv, -1.0), 0.0)
    out[i] += np.clip(shift, -0.5, 0.5) * step
    return np.exp(out)


@dataclass
class Centerline:
    """Centerline voxels at sub-voxel positions (array-axis order k, j, i; mm along the axes).

    ``index`` (N, 3) float64 continuous array index; ``direction`` (N, 3) unit vessel axis; ``radius`` (N,) mm;
    ``sigma`` (N,) selected scale (mm); ``eigenvalues`` (N, 3) normalised Hessian eigenvalues (HU), by magnitude;
    ``vectors`` (N, 3, 3) their eigenvectors (columns); ``vesselness`` (N,); ``chord`` (N, 2) mm, the range of
    ``t`` for which ``index + t direction / spacing`` lies in the voxel.
    """

    index: np.ndarray
    direction: np.ndarray
    radius: np.ndarray
    sigma: np.ndarray
    eigenvalues: np.ndarray
    vectors: np.ndarray
    vesselness: np.ndarray
    chord: np.ndarray


def box_chord(start: np.ndarray, direction: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Range ``[t0, t1]`` (N, 2) of the lines ``start + t direction`` (mm, relative to the box centre) inside the
    box of side ``size`` (mm) centred on 0; ``t1 <= t0`` when a line misses the box (slab method)."""
    half = 0.5 * np.asarray(size, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (-half - start) / direction
        b = (half - start) / direction
    parallel = np.abs(direction) < 1e-12  # a line parallel to a slab is inside it everywhere or nowhere
    outside = parallel & (np.abs(start) > half)
    lo = np.where(parallel, -np.inf, np.minimum(a, b)).max(axis=1)
    hi = np.where(parallel, np.inf, np.maximum(a, b)).min(axis=1)
    hi = np.where(outside.any(axis=1), -np.inf, hi)
    return np.stack([lo, hi], axis=1)


def ridge_centerline(responses: ScaleResponses, shape: tuple[int, int, int], spacing: np.ndarray, *,
                     min_voxels: float, psf_mm: float, threshold: float) -> Centerline:
    """The centerline voxels among ``responses`` with ``vesselness >= threshold`` (module docstring)."""
    keep = responses.vesselness >= threshold
    sub = ScaleResponses(responses.index[keep], responses.scale[keep], responses.strength[keep],
                         responses.vesselness[keep], responses.gradient[keep], responses.hessian[keep],
                         responses.sigmas)
    h = np.asarray(spacing, dtype=np.float64)
    fs = filter_sigmas(sub.sigmas, h, min_voxels)[sub.scale]  # (N, 3) mm
    physical = np.stack([sub.hessian[:, c] / (fs[:, a] * fs[:, b]) for c, (a, b) in enumerate(HESSIAN_PAIRS)], 1)
    grad = sub.gradient / fs
    values, vectors = sorted_eigen(physical.astype(np.float64))
    delta = np.zeros((len(values), 3))
    for k in (1, 2):
        e = vectors[:, :, k]
        delta -= ((e * grad).sum(1) / np.minimum(values[:, k], -1e-12))[:, None] * e
    chord = box_chord(delta, vectors[:, :, 0], (1.0 + 2.0 * CHORD_SLACK) * h)
    inside = (chord[:, 1] > chord[:, 0]) & (values[:, 1] < 0)
    voxel = np.stack(np.unravel_index(sub.index[inside], shape), axis=1).astype(np.float64)
    vectors, delta = vectors[inside], delta[inside]
    sigma = refined_sigma(sub)[inside]
    cross = vectors[:, :, 1:] ** 2  # (N, 3, 2): squared components of the cross-section directions
    s_dir = np.einsum("nak,na->nk", cross, filter_sigmas(sigma, h, min_voxels) ** 2)
    p_dir = np.einsum("nak,a->nk", cross, psf_variances(h, psf_mm))
    finest = np.argmin(s_dir, axis=1)[:, None]  # the cross-section direction least widened by the filter floor
    radius = radius_from_scale(np.take_along_axis(s_dir, finest, 1)[:, 0], np.take_along_axis(p_dir, finest, 1)[:, 0])
    norm_values, _ = sorted_eigen(sub.hessian[inside].astype(np.float64))
    return Centerline(voxel + delta / h, vectors[:, :, 0], radius, sigma, norm_values, vectors,
                      sub.vesselness[inside], chord[inside])
