"""A synthetic exhale / inhale pair with known correspondence, laid out on disk like real data (mm, LPS).

The exhale (moving) side is a vessel tree grown in the exhale lungs and its CT phantom; the inhale (fixed) side is
its image under a :class:`BreathingMotion` phi: tree points and landmarks are mapped by phi, volumes are resampled
with phi^-1 (``inhale(y) = exhale(phi^-1(y))``), the parenchyma's density above air is divided by ``det D phi``
(its mass is conserved while the lungs fill with air; vessels and body keep their HU), and both get fresh noise.
Landmarks are labelled bifurcations of the tree, so row i of the exhale file corresponds to row i of the inhale
file, as in DIR-Lab.

Folder written by :func:`write_breathing_pair`::

    exhale_ct.nrrd, inhale_ct.nrrd                 int16 HU, NRRD (space: left-posterior-superior)
    exhale_lung_mask.nrrd, inhale_lung_mask.nrrd   uint8 0/1
    exhale_landmarks.csv, inhale_landmarks.csv     label,l,p,s (LPS, mm)
    exhale_centerlines.vtk, inhale_centerlines.vtk true centerlines, legacy VTK (SPACE=LPS), radius, branch
    pair.json                                      parameters, seeds, statistics, coordinate system
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import io
from ..cloud import VesselCloud
from ..errors import InputError
from .breathing import BreathingMotion, warp_volumes
from .grid import VolumeGrid
from .phantom import PhantomParameters, add_noise, render_ct
from .trees import LungPair, VesselTree, grow_tree


@dataclass
class BreathingPair:
    """One synthetic pair; arrays are (nz, ny, nx) on ``grid``, points (N, 3) mm LPS. CT fields are None when the
    pair was made without volumes."""

    lungs: LungPair
    tree: VesselTree
    motion: BreathingMotion
    labels: list[str]
    exhale_landmarks: np.ndarray
    inhale_landmarks: np.ndarray
    exhale_centerline: VesselCloud
    inhale_centerline: VesselCloud
    grid: VolumeGrid | None = None
    exhale_ct: np.ndarray | None = None
    inhale_ct: np.ndarray | None = None
    exhale_mask: np.ndarray | None = None
    inhale_mask: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def select_landmarks(tree: VesselTree, n: int, rng: np.random.Generator,
                     min_radius: float = 1.0) -> tuple[list[str], np.ndarray]:
    """``n`` bifurcations of ``tree`` as landmarks ``(labels, points)``: a seeded choice among those whose parent
    branch has radius >= ``min_radius`` mm (visible in CT), completed with the thickest others if too few.

    Labels are ``"B<branch index>"``; rows are sorted by branch index.
    """
    points, branch = tree.bifurcations()
    if n < 1:
        raise InputError(f"n_landmarks: must be >= 1, got {n}")
    if len(branch) < n:
        raise InputError(f"n_landmarks: the tree has only {len(branch)} bifurcations, {n} requested")
    thick = np.flatnonzero(tree.radius[branch] >= min_radius)
    if len(thick) >= n:
        chosen = rng.choice(thick, size=n, replace=False)
    else:
        rest = np.setdiff1d(np.arange(len(branch)), thick)
        rest = rest[np.argsort(-tree.radius[branch[rest]], kind="stable")]
        chosen = np.concatenate([thick, rest[:n - len(thick)]])
    chosen = np.sort(chosen)
    return [f"B{b}" for b in branch[chosen]], points[chosen]


def _stats(d: np.ndarray) -> dict:
    return {"mean": float(d.mean()), "std": float(d.std()), "p50": float(np.median(d)), "max": float(d.max())}


def make_breathing_pair(seed: int = 0, *, lungs: LungPair | None = None, grid: VolumeGrid | None = None,
                        mean_displacement_mm: float = 20.0, n_landmarks: int = 300, centerline_spacing: float = 1.0,
                        tree_options: dict | None = None, phantom: PhantomParameters | None = None,
                        volumes: bool = True, progress: Callable[[str], None] | None = None) -> BreathingPair:
    """Generate a pair: tree, breathing motion, landmarks, centerlines and (``volumes``) both CTs and masks.

    Parameters
    ----------
    seed : int
        One seed for everything (tree, landmark choice, texture, noise): the same seed gives the same pair.
    lungs : LungPair
        Exhale lungs (default :meth:`LungPair.default`).
    grid : VolumeGrid
        CT grid (default :meth:`VolumeGrid.centered`, DIR-Lab-like 512 x 512 x 121, 0.625 x 0.625 x 2.5 mm).
    mean_displacement_mm : float
        Mean ``|phi(x) - x|`` over the exhale lung volume (DIR-Lab COPD: 10-30 mm).
    tree_options : dict
        Keyword arguments of :func:`grow_tree` (``hilum_radius``, ``terminal_radius``, ...).
    progress : callable
        Called with the name of each stage as it finishes (``"tree"``, ``"exhale CT"``, ``"inhale CT"``).
    """
    report = progress or (lambda stage: None)
    lungs = LungPair.default() if lungs is None else lungs
    seeds = np.random.SeedSequence(int(seed)).generate_state(4)
    clock = time.perf_counter()
    tree = grow_tree(lungs, seed=int(seeds[0]), **(tree_options or {}))
    motion = BreathingMotion.with_mean_displacement(lungs, mean_displacement_mm)
    labels, exhale_lm = select_landmarks(tree, n_landmarks, np.random.default_rng(seeds[1]))
    exhale_cl = tree.centerline(centerline_spacing)
    inhale_cl = VesselCloud(motion.apply(exhale_cl.points), exhale_cl.radius, None, dict(exhale_cl.arrays))
    pair = BreathingPair(lungs, tree, motion, labels, exhale_lm, motion.apply(exhale_lm), exhale_cl, inhale_cl)
    leaves = tree.children_count() == 0
    pair.info = {
        "seed": int(seed), "coordinate_system": "LPS", "units": "mm", "phi": "exhale (moving) -> inhale (fixed)",
        "motion": motion.parameters(),
        "tree": {**tree.info, "branches": len(tree), "bifurcations": int((~leaves).sum()),
                 "centerline_points": len(exhale_cl), "centerline_spacing_mm": float(centerline_spacing),
                 "root_radius_mm": tree.radius[tree.parent < 0].tolist(),
                 "terminal_radius_mm": _stats(tree.radius[leaves]), "total_length_mm": float(tree.length.sum())},
        "landmark_displacement_mm": _stats(np.linalg.norm(pair.inhale_landmarks - exhale_lm, axis=1)),
        "centerline_displacement_mm": _stats(np.linalg.norm(inhale_cl.points - exhale_cl.points, axis=1)),
        "timings_s": {"tree_motion_landmarks": time.perf_counter() - clock},
    }
    report("tree")
    if volumes:
        grid = VolumeGrid.centered() if grid is None else grid
        phantom = PhantomParameters() if phantom is None else phantom
        clock = time.perf_counter()
        exhale = render_ct(tree, lungs, grid, phantom, seed=int(seeds[2]))
        clean, mask = exhale.hu, exhale.mask
        pair.info["timings_s"]["exhale_phantom"] = time.perf_counter() - clock
        report("exhale CT")
        clock = time.perf_counter()
        inhale_clean, inhale_mask, parenchyma, det = warp_volumes(
            [clean, mask, exhale.parenchyma], grid, motion, orders=(1, 0, 1), fills=(phantom.air_hu, 0, 0.0),
            jacobian=True)
        inhale_clean += parenchyma * (1.0 / det - 1.0)  # the parenchyma's mass is spread over det D phi
        del parenchyma, det
        pair.info["timings_s"]["inhale_warp"] = time.perf_counter() - clock
        clock = time.perf_counter()
        rng = np.random.default_rng(seeds[3])
        pair.grid = grid
        pair.exhale_ct, pair.exhale_mask = add_noise(clean, phantom.noise_hu, rng), mask
        pair.inhale_ct, pair.inhale_mask = add_noise(inhale_clean, phantom.noise_hu, rng), inhale_mask
        pair.info["timings_s"]["noise"] = time.perf_counter() - clock
        report("inhale CT")
        voxel_ml = float(np.prod(grid.spacing)) / 1000.0
        pair.info["grid"] = asdict(grid)
        pair.info["phantom"] = asdict(phantom)
        pair.info["lung_volume_ml"] = {"exhale": float(mask.sum()) * voxel_ml,
                                       "inhale": float(inhale_mask.sum()) * voxel_ml}
    return pair


def write_nrrd(path: str | os.PathLike, array: np.ndarray, grid: VolumeGrid, compress: bool = True) -> Path:
    """Write a ``(nz, ny, nx)`` array on ``grid`` as NRRD (SimpleITK; the header states ``space:
    left-posterior-superior``) under a temporary name, then rename."""
    import SimpleITK as sitk  # noqa: N813 - the usual name

    target = Path(path)
    if target.suffix.lower() != ".nrrd":
        raise InputError(f"path: expected a .nrrd file name, got {target.name!r}")
    writer = sitk.ImageFileWriter()
    writer.SetImageIO("NrrdImageIO")
    writer.SetUseCompression(compress)
    with io.atomic_output(target) as tmp:
        writer.SetFileName(str(tmp))
        writer.Execute(grid.to_sitk(array))
    return target


def write_breathing_pair(folder: str | os.PathLike, pair: BreathingPair, compress: bool = True) -> dict[str, Path]:
    """Write ``pair`` into ``folder`` (layout in the module docstring); returns the written paths by role."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for side in ("exhale", "inhale"):
        paths[f"{side}_landmarks"] = io.write_landmarks(out / f"{side}_landmarks.csv", pair.labels,
                                                        getattr(pair, f"{side}_landmarks"))
        paths[f"{side}_centerlines"] = io.write_cloud(out / f"{side}_centerlines.vtk",
                                                      getattr(pair, f"{side}_centerline"))
        if pair.grid is not None:
            paths[f"{side}_ct"] = write_nrrd(out / f"{side}_ct.nrrd", getattr(pair, f"{side}_ct"), pair.grid,
                                             compress)
            paths[f"{side}_lung_mask"] = write_nrrd(out / f"{side}_lung_mask.nrrd", getattr(pair, f"{side}_mask"),
                                                    pair.grid, compress)
    info = {**pair.info, "files": {k: v.name for k, v in paths.items()}}
    with io.atomic_output(out / "pair.json") as tmp:
        tmp.write_text(json.dumps(info, indent=2))
    paths["info"] = out / "pair.json"
    return paths
