"""``report.png``: the vessel trees before and after registration in three orthogonal views, landmarks by error.

Top row: the fixed (inhale) tree in grey under the moving (exhale) tree in orange; bottom row: the fixed tree under
the warped moving tree phi(moving). Views are projections of the world LPS coordinates (mm): axial (L right,
anterior up: radiological display), coronal (L right, superior up) and sagittal (anterior left, superior up).
Landmarks, when given, are drawn at their fixed position, coloured by their error before (top) and after (bottom)
on one colour scale, so that the two rows compare directly.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..io import atomic_output

#: (name, horizontal axis, vertical axis, flip vertical): LPS axis indices of each view.
VIEWS = (("axial", 0, 1, True), ("coronal", 0, 2, False), ("sagittal", 1, 2, False))
AXIS_NAMES = ("L (mm)", "P (mm)", "S (mm)")
MAX_DRAWN = 30000


def _thin(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """At most :data:`MAX_DRAWN` of ``points`` (a seeded subset), for a figure that draws in seconds."""
    if len(points) <= MAX_DRAWN:
        return points
    return points[rng.choice(len(points), MAX_DRAWN, replace=False)]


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

    rng = np.random.default_rng(0)
    fixed_d, moving_d, warped_d = (_thin(np.asarray(p, dtype=np.float64), rng) for p in (fixed, moving, warped))
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5), constrained_layout=True)
    errors = None
    if landmarks is not None:
        lm_moving, lm_warped, lm_fixed = (np.asarray(a, dtype=np.float64) for a in landmarks)
        errors = (np.linalg.norm(lm_moving - lm_fixed, axis=1), np.linalg.norm(lm_warped - lm_fixed, axis=1))
        vmax = float(np.percentile(errors[0], 99)) or 1.0
    rows = (("before", moving_d, "moving (exhale)"), ("after", warped_d, "phi(moving)"))
    scatter = None
    for r, (when, shown, label) in enumerate(rows):
        for c, (view, h, v, flip) in enumerate(VIEWS):
            ax = axes[r, c]
            ax.scatter(fixed_d[:, h], fixed_d[:, v], s=0.3, c="0.55", alpha=0.5, linewidths=0, label="fixed (inhale)")
            ax.scatter(shown[:, h], shown[:, v], s=0.3, c="tab:orange", alpha=0.5, linewidths=0, label=label)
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
                ax.legend(loc="lower left", markerscale=12, fontsize=8, framealpha=0.8)
    if scatter is not None:
        fig.colorbar(scatter, ax=axes, shrink=0.6, label="landmark error (mm)")
    fig.suptitle(f"{title}  (world LPS mm)" if title else "world LPS mm")
    target = Path(path)
    with atomic_output(target) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return target
