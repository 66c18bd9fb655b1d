"""Registration accuracy: target registration error (TRE) statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def tre_stats(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Statistics of the Euclidean distances ``|a_i - b_i|`` between corresponding points (mm).

    Returns ``{mean, std, p25, median, p75, max}`` (population std, as DIR-Lab tables).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"a, b: expected two (N, 3) arrays of corresponding points, got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        raise InputError("a, b: no landmark pairs")
    d = np.linalg.norm(a - b, axis=1)
    p25, median, p75 = np.percentile(d, [25, 50, 75])
    return {"mean": float(d.mean()), "std": float(d.std()), "p25": float(p25), "median": float(median),
            "p75": float(p75), "max": float(d.max())}


def tre_summary(a: np.ndarray, b: np.ndarray, thresholds_mm: tuple[float, ...] = (2.0, 5.0)) -> dict[str, float]:
    """:func:`tre_stats` plus the 95th percentile (``p95``) and, for each threshold ``t`` of ``thresholds_mm``, the
    share of pairs closer than ``t`` mm (``under_2mm``, ``under_5mm`` by default; fractions in [0, 1])."""
    stats = tre_stats(a, b)
    d = np.linalg.norm(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64), axis=1)
    stats["p95"] = float(np.percentile(d, 95))
    for t in thresholds_mm:
        stats[f"under_{t:g}mm"] = float((d < t).mean())
    return stats


def snap_to_voxel(points: np.ndarray, geometry) -> np.ndarray:
    """The centres of the voxels of ``geometry`` (an :class:`~RobotSlicer.Logic.io.ImageGeometry`) nearest to
    ``points`` (N, 3) mm LPS, as DIR-Lab evaluates warped landmarks (rounded to voxel indices of the fixed image)."""
    return geometry.index_to_world(np.round(geometry.world_to_index(points)))


def dirlab_table(folder: Path, results: Path | None = None, snap: bool = False, name: str = "folder") -> dict:
    """The DIR-Lab COPD table: per case, the initial TRE of the expert landmarks beside the published value, and
    (``results``: a folder with one ``copdN/`` register output per case) the TRE of ``moving_landmarks_warped.csv``
    (``snap``: rounded to the fixed voxel centres first, as DIR-Lab evaluates).

    ``folder`` holds DIR-Lab's ``copdN_300_eBH_xyz_r1.txt`` / ``copdN_300_iBH_xyz_r1.txt`` (1-based voxel indices).
    Returns ``{"cases": [...], "mean": {...}, "markdown": str}``; mm. A folder without any such pair is refused,
    naming the argument ``name``.
    """
    from .. import io

    rows = []
    for case, info in io.DIRLAB_COPD.items():
        exhale, inhale = (Path(folder) / f"{case}_300_{b}_xyz_r1.txt" for b in ("eBH", "iBH"))
        if not (exhale.is_file() and inhale.is_file()):
            continue
        grid = io.dirlab_geometry(case)
        _, moving = io.read_landmarks(exhale, "exhale landmarks", geometry=grid)
        _, fixed = io.read_landmarks(inhale, "inhale landmarks", geometry=grid)
        row = {"case": case, "initial": tre_stats(moving, fixed),
               "published_initial": {"mean": info.initial_tre_mean, "std": info.initial_tre_std}}
        warped_file = None if results is None else Path(results) / case / "moving_landmarks_warped.csv"
        if warped_file is not None and warped_file.is_file():
            _, warped = io.read_landmarks(warped_file, str(warped_file))
            row["registered"] = tre_stats(snap_to_voxel(warped, grid) if snap else warped, fixed)
        rows.append(row)
    if not rows:
        raise InputError(f"{name}: no copdN_300_eBH_xyz_r1.txt / _iBH_ pair in {folder}")
    columns = ("initial", "registered")
    mean = {c: float(np.mean([r[c]["mean"] for r in rows if c in r])) for c in columns if any(c in r for r in rows)}
    lines = ["| case | initial mean (sd) mm | published initial | registered mean (sd) mm |", "|---|---|---|---|"]
    for r in rows:
        reg = f"{r['registered']['mean']:.2f} ({r['registered']['std']:.2f})" if "registered" in r else "—"
        lines.append(f"| {r['case']} | {r['initial']['mean']:.2f} ({r['initial']['std']:.2f}) | "
                     f"{r['published_initial']['mean']:.2f} ({r['published_initial']['std']:.2f}) | {reg} |")
    lines.append(f"| mean | {mean['initial']:.2f} | | {mean['registered']:.2f} |" if "registered" in mean
                 else f"| mean | {mean['initial']:.2f} | | — |")
    return {"cases": rows, "mean": mean, "snap_to_voxel": snap, "units": "mm", "markdown": "\n".join(lines)}
