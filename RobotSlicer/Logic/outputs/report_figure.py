"""``report.png``: the vessel trees before and after registration in three orthogonal views, landmarks by error.

Top row: the fixed (inhale) tree in grey under the moving (exhale) tree in orange; bottom row: the fixed tree under
the warped moving tree phi(moving). Views are projections of the world LPS coordinates (mm): axial (L right,
anterior up: radiological display), coronal (L right, superior up) and sagittal (anterior left, superior up).
Landmarks, when given, are drawn at their fixed position, coloured by their error before (top) and after (bottom)
on one colour scale, so that the two rows compare directly. The trees are drawn as projections of every point on
a 1 mm pixel grid (opacity grows with the number of points per pixel), not as one marker per point.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..io import atomic_output

#: (name, horizontal axis, vertical axis, flip vertical): LPS axis indices of each view.
VIEWS = (("axial", 0, 1, True), ("coronal", 0, 2, False), ("sagittal", 1, 2, False))
AXIS_NAMES = ("L (mm)", "P (mm)", "S (mm)")
#: Pixel of the projected trees (mm) and the number of points per pixel that makes a pixel 63 % opaque.
PIXEL_MM = 1.0
POINTS_PER_OPAQUE_PIXEL = 2.0
FIXED_RGB = np.array([0.55, 0.55, 0.55])
MOVING_RGB = np.array([1.0, 0.5, 0.05])


def _projection(points: np.ndarray, h: int, v: int, edges: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Opacity ``1 - exp(-n / POINTS_PER_OPAQUE_PIXEL)`` of the ``n`` points projected on each pixel, indexed
    ``[vertical, horizontal]``."""
    counts, _, _ = np.histogram2d(points[:, v], points[:, h], bins=(edges[1], edges[0]))
    return 1.0 - np.exp(-counts / POINTS_PER_OPAQUE_PIXEL)


def _trees_image(a_fixed: np.ndarray, shown: np.ndarray, h: int, v: int, edges: tuple[np.ndarray, np.ndarray]
                 ) -> np.ndarray:
    """RGB image of the fixed tree (grey, its :func:`_projection` ``a_fixed``) under the shown tree (orange) on
    white, every point counted (a projection, not a sample of the points)."""
    a_fixed = a_fixed[..., None]
    a_shown = _projection(shown, h, v, edges)[..., None]
    under = (1.0 - a_fixed) * 1.0 + a_fixed * FIXED_RGB
    return (1.0 - a_shown) * under + a_shown * MOVING_RGB


def write_report_figure(path: str | os.PathLike, moving: np.ndarray, fixed: np.ndarray, warped: np.ndarray,
                        landmarks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, *,
                        title: str = "", dpi: int = 100) -> Path:
    """Write the figure (module docstring) to ``path`` (PNG) and return it.

    ``moving``, ``fixed``, ``warped``: (N, 3) points, mm LPS. ``landmarks``: ``(moving, warped, fixed)`` landmark
    positions, (L, 3) each, row i corresponding.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    fixed_d, moving_d, warped_d = (np.asarray(p, dtype=np.float64) for p in (fixed, moving, warped))
    # a fixed layout: matplotlib's constrained layout costs a second full draw of the figure
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    fig.subplots_adjust(left=0.05, right=0.86, bottom=0.06, top=0.92, wspace=0.28, hspace=0.25)
    errors = None
    if landmarks is not None:
        lm_moving, lm_warped, lm_fixed = (np.asarray(a, dtype=np.float64) for a in landmarks)
        errors = (np.linalg.norm(lm_moving - lm_fixed, axis=1), np.linalg.norm(lm_warped - lm_fixed, axis=1))
        vmax = float(np.percentile(errors[0], 99)) or 1.0
    everything = np.concatenate([fixed_d, moving_d, warped_d])
    low, high = everything.min(0) - 2.0, everything.max(0) + 2.0
    rows = (("before", moving_d, "moving (exhale)"), ("after", warped_d, "phi(moving)"))
    scatter = None
    # per view: its pixel grid and the fixed tree's projection, drawn under both rows
    grids = [(np.arange(low[h], high[h] + PIXEL_MM, PIXEL_MM), np.arange(low[v], high[v] + PIXEL_MM, PIXEL_MM))
             for _, h, v, _ in VIEWS]
    fixed_alpha = [_projection(fixed_d, h, v, edges) for (_, h, v, _), edges in zip(VIEWS, grids, strict=True)]
    for r, (when, shown, label) in enumerate(rows):
        for c, (view, h, v, flip) in enumerate(VIEWS):
            ax = axes[r, c]
            edges = grids[c]
            ax.imshow(_trees_image(fixed_alpha[c], shown, h, v, edges), origin="lower", interpolation="nearest",
                      extent=(edges[0][0], edges[0][-1], edges[1][0], edges[1][-1]))
            if errors is not None:
                scatter = ax.scatter(lm_fixed[:, h], lm_fixed[:, v], s=9, c=errors[r], cmap="viridis", vmin=0,
                                     vmax=vmax, edgecolors="k", linewidths=0.2)
            ax.set_aspect("equal")
            if flip:
                ax.invert_yaxis()
            ax.set_xlabel(AXIS_NAMES[h])
            ax.set_ylabel(AXIS_NAMES[v])
            summary = "" if errors is None else f", landmark error mean {errors[r].mean():.2f} mm"
            ax.set_title(f"{view}, {when}{summary}", fontsize=10)
            if c == 0:
                handles = [Patch(color=FIXED_RGB, label="fixed (inhale)"), Patch(color=MOVING_RGB, label=label)]
                ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.8)
    if scatter is not None:
        fig.colorbar(scatter, cax=fig.add_axes((0.89, 0.25, 0.015, 0.5)), label="landmark error (mm)")
    fig.suptitle(f"{title}  (world LPS mm)" if title else "world LPS mm")
    target = Path(path)
    with atomic_output(target) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return target
