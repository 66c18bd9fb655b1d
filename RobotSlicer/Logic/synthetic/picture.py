"""A picture of a synthetic pair: maximum-intensity projections of both CTs with their landmarks (PNG).

Coronal MIPs (patient's right on the image's left, superior up) and sagittal MIPs (anterior on the left) of the
CT inside the lung mask (the rest shown as air, so that the vessel tree is visible), exhale on the left, inhale on
the right; landmarks drawn at their LPS positions, mm axes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import io
from ..errors import InputError
from .pair import BreathingPair


def write_pair_picture(path: str | os.PathLike, pair: BreathingPair, dpi: int = 110) -> Path:
    """Write the 2 x 2 MIP picture of ``pair`` (which must hold volumes) as PNG; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if pair.grid is None or pair.exhale_ct is None:
        raise InputError("pair: the pair holds no CT volumes (make it with volumes=True)")
    target = Path(path)
    if target.suffix.lower() != ".png":
        raise InputError(f"path: expected a .png file name, got {target.name!r}")
    g = pair.grid
    x, y, z = (g.axis(k) for k in range(3))
    half = np.asarray(g.spacing) / 2
    fig, axes = plt.subplots(2, 2, figsize=(11, 10), constrained_layout=True)
    for col, side in enumerate(("exhale", "inhale")):
        ct = getattr(pair, f"{side}_ct").astype(np.float32)
        lungs = np.where(getattr(pair, f"{side}_mask") > 0, ct, -1000.0)
        marks = getattr(pair, f"{side}_landmarks")
        views = (
            (lungs.max(axis=1), (x[0] - half[0], x[-1] + half[0]), marks[:, 0], "x (L) mm", ("R", "L")),
            (lungs.max(axis=2), (y[0] - half[1], y[-1] + half[1]), marks[:, 1], "y (P) mm", ("A", "P")),
        )
        for row, (mip, (h0, h1), hx, xlabel, ends) in enumerate(views):
            ax = axes[row, col]
            ax.imshow(mip, cmap="gray", vmin=-750, vmax=-50, origin="lower", interpolation="nearest",
                      extent=(h0, h1, z[0] - half[2], z[-1] + half[2]))
            ax.scatter(hx, marks[:, 2], s=6, c="tab:red", linewidths=0)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("z (S) mm")
            ax.set_title(f"{side} {'coronal' if row == 0 else 'sagittal'} MIP, {len(marks)} landmarks")
            ax.text(0.02, 0.97, ends[0], transform=ax.transAxes, color="w", va="top")
            ax.text(0.96, 0.97, ends[1], transform=ax.transAxes, color="w", va="top")
    d = pair.info.get("landmark_displacement_mm", {})
    fig.suptitle(f"Synthetic breathing pair (seed {pair.info.get('seed')}): landmark displacement "
                 f"mean {d.get('mean', float('nan')):.1f} mm, max {d.get('max', float('nan')):.1f} mm (LPS)")
    try:
        with io.atomic_output(target) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return target
