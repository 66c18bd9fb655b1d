r"""Training pairs for D-RobOT, generated online by the synthetic engine, with dense ground truth (mm, LPS).

One pair (:func:`make_pair`, reproducible from its seed) is built from a **base tree**: the shared synthetic
pair's source tree (a real-tree stand-in, ``shared/data/synthetic_vessel_pair``) or a tree of
:func:`~RobotSlicer.Logic.synthetic.grow_tree` with random size, radii and branching (its centerline every 1 mm).
Then, in order:

1. the paper's augmentation (Suppl. A.2, :func:`~RobotSlicer.Logic.synthetic.augment_pair`): voxel-grid sampling,
   the source's own small global deformation, local vessel-preserving and global deformations of the target,
   radius distortion, independent sampling of source and target;
2. a **breathing motion** exhale -> inhale (:class:`~RobotSlicer.Logic.synthetic.BreathingMotion`, fitted to the
   tree's bounding box; diaphragm descent ``A_s`` uniform in ``diaphragm_mm``, AP and lateral amplitudes random
   fractions of it) applied to the target, so that ``y = B(t)`` and the ground truth of source point ``i`` is
   ``B(s_i + u_i) - s_i``;
3. **dropped peripheral vessels on one side**: with probability ``drop_moving`` the source (exhale) loses the points
   whose radius is below a random quantile (up to ``drop_quantile``), with ``drop_fixed`` the target likewise (the
   inhale tree usually reaches further into the periphery);
4. **inconsistent resampling**: ``n_points`` points drawn independently from each side (the base tree is first
   subsampled to ``max(base_points, 2 n_points)`` points; a side with fewer than ``n_points`` points left is drawn
   with repeats, as for the paper's 60k-point configuration on the 30k-point shared tree);
5. a **pre-alignment stand-in**: the source is mapped by the weighted affine least-squares fit of its ground truth
   (what a perfect affine RobOT would find), composed with a random small affine error (rotation up to
   ``prealign_deg``, scale up to ``prealign_scale``, translation up to ``prealign_mm``), and the ground truth is
   recomputed from the mapped points; the network thus learns the residual deformation it sees after step 1 of
   D-RobOT.

A share ``ct_fraction`` of the pairs not built on the shared tree are instead **particles extracted from a
synthetic CT pair** (:func:`ct_particle_pair`): a :func:`~RobotSlicer.Logic.synthetic.make_breathing_pair` exhale /
inhale CT pair (its own grown tree and breathing motion ``M``, mean displacement 10-25 mm) on a ``ct_size`` grid of
DIR-Lab's field of view, each CT run through :func:`~RobotSlicer.Logic.particles.extract_particles` with its lung
mask. The moving side is the exhale particles, the fixed side the inhale particles: two independent extractions
(different counts, vessels found on one side only, the extractor's own position and radius errors), as in a real
pair. Both are then moved by a random breathing motion ``B`` (as step 2) and a global deformation ``G`` (as step 1's
target, one field evaluated on both sides), so the ground truth of exhale particle ``x`` is ``G(B(M(x))) - x``,
exact since ``M`` is known in closed form. Steps 3 to 5 follow as above.

Seeds: a pair is a function of its integer seed only; :data:`VALIDATION_SEED_BASE` starts the validation seeds,
which training never draws (training seeds are ``< VALIDATION_SEED_BASE``). Base trees and CT pairs are cached per
process (their seeds: training grown trees ``0 .. TREE_POOL - 1``, training CT pairs ``CT_SEED_BASE + (0 ..
CT_POOL - 1)``, validation ``VALIDATION_TREE_BASE + j``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cloud import VesselCloud
from ..errors import InputError
from ..synthetic import AugmentationParameters, BreathingMotion, LungPair, augment_pair, grow_tree
from ..synthetic.augmentation import global_deformation
from ..transforms import fit_affine

#: First validation seed; training seeds are below it.
VALIDATION_SEED_BASE = 1_000_000_000
#: Grown training trees are drawn among this many seeds; validation trees start at VALIDATION_TREE_BASE.
TREE_POOL = 48
#: Synthetic CT pairs of the training pairs are drawn among the seeds CT_SEED_BASE + (0 .. CT_POOL - 1), away
#: from the small seeds of the demo and the benchmarks' CT pairs (validation: VALIDATION_TREE_BASE + j).
CT_POOL = 12
CT_SEED_BASE = 2_000_000
VALIDATION_TREE_BASE = 1_000_000


@dataclass(frozen=True)
class DataConfig:
    """Parameters of :func:`make_pair` (mm). ``shared_fraction``: share of pairs built on the shared source tree
    (the rest on grown trees; 0 when ``shared_tree`` is None); ``ct_fraction``: share of the other pairs built on
    particles extracted from a synthetic CT pair of ``ct_size`` voxels (nx, ny, nz) (module docstring); 0 draws
    exactly the pairs of a configuration without the field. ``prealign=False`` skips step 5 (evaluation pairs for
    the whole D-RobOT pipeline, which pre-aligns them itself)."""

    n_points: int = 4096
    base_points: int = 16_000
    shared_fraction: float = 0.5
    diaphragm_mm: tuple[float, float] = (5.0, 35.0)
    drop_moving: float = 0.6
    drop_fixed: float = 0.2
    drop_quantile: float = 0.35
    prealign_deg: float = 3.0
    prealign_scale: float = 0.03
    prealign_mm: float = 4.0
    prealign: bool = True
    ct_fraction: float = 0.0
    ct_size: tuple[int, int, int] = (256, 256, 121)

    def __post_init__(self) -> None:
        for name in ("shared_fraction", "ct_fraction", "drop_moving", "drop_fixed"):
            value = getattr(self, name)
            if not 0.0 <= float(value) <= 1.0:
                raise InputError(f"{name}: must be a probability in [0, 1], got {value!r}")
        if len(self.ct_size) != 3 or min(int(n) for n in self.ct_size) < 16:
            raise InputError(f"ct_size: expected three voxel counts >= 16, got {self.ct_size!r}")


@dataclass
class TrainingPair:
    """Moving (source) and fixed (target) samples of ``n_points`` points each, with the ground-truth displacement
    ``flow`` of every moving point (mm): ``moving + flow`` lies on the fixed tree. ``kind``: ``"shared"``,
    ``"grown"`` or ``"ct"``."""

    moving: np.ndarray
    moving_radius: np.ndarray
    fixed: np.ndarray
    fixed_radius: np.ndarray
    flow: np.ndarray
    kind: str
    seed: int


@functools.lru_cache(maxsize=4)
def load_shared_tree(folder: str) -> VesselCloud:
    """The source cloud of the shared synthetic pair (mm, radius in mm)."""
    from ..io import read_synthetic_vessel_pair

    return read_synthetic_vessel_pair(Path(folder))[0]


def shared_source_tree(shared: str | Path | None) -> VesselCloud | None:
    """The base tree of a shared data folder (the one holding ``data/synthetic_vessel_pair``): the source cloud of
    the shared synthetic pair, cached per process; None for no folder (grown trees only)."""
    return None if shared is None else load_shared_tree(str(Path(shared) / "data" / "synthetic_vessel_pair"))


@functools.lru_cache(maxsize=TREE_POOL + 16)
def grown_tree(seed: int) -> VesselCloud:
    """A grown tree with seeded random lungs (scale 0.85-1.15), hilum radius 5-8 mm, 3-6 points per leaf and
    branch length fraction 0.35-0.55; its centerline every 1 mm."""
    rng = np.random.default_rng([seed, 7])
    lungs = LungPair.default(float(rng.uniform(0.85, 1.15)))
    tree = grow_tree(lungs, hilum_radius=float(rng.uniform(5.0, 8.0)), terminal_radius=0.5,
                     points_per_leaf=int(rng.integers(3, 7)), length_fraction=float(rng.uniform(0.35, 0.55)),
                     seed=int(seed))
    return tree.centerline(1.0)


def motion_for_points(points: np.ndarray, diaphragm_mm: float, rng: np.random.Generator) -> BreathingMotion:
    """A :class:`BreathingMotion` fitted to the bounding box of ``points`` (both lungs), with AP and lateral
    amplitudes ``U[0.2, 0.5] A_s`` and ``U[0.1, 0.3] A_s`` (the model's midline is x = 0: the library's lungs and
    the shared tree are centred there)."""
    low, high = points.min(0), points.max(0)
    return BreathingMotion(
        diaphragm_mm=diaphragm_mm, anterior_mm=float(rng.uniform(0.2, 0.5)) * diaphragm_mm,
        lateral_mm=float(rng.uniform(0.1, 0.3)) * diaphragm_mm, z_base=float(low[2]), z_apex=float(high[2]),
        y_center=float(0.5 * (low[1] + high[1])), y_post=float(high[1]), ap_depth=float(high[1] - low[1]),
        x_medial=float(0.12 * (high[0] - low[0])), x_lateral=float(max(abs(low[0]), abs(high[0]))))


def _random_rotation(max_deg: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rng.uniform(0.0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _drop_peripheral(cloud: VesselCloud, quantile: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of the points kept when those of radius below a random quantile in [0, ``quantile``] are dropped."""
    q = rng.uniform(0.0, quantile)
    keep = np.flatnonzero(cloud.radius >= np.quantile(cloud.radius, q))
    return keep


@dataclass(frozen=True)
class CtParticlePair:
    """The particles extracted from both CTs of one synthetic pair (mm, LPS) and its exhale -> inhale motion."""

    exhale: VesselCloud
    inhale: VesselCloud
    motion: BreathingMotion


@functools.lru_cache(maxsize=CT_POOL + 4)
def ct_particle_pair(seed: int, size: tuple[int, int, int]) -> CtParticlePair:
    """The synthetic CT pair of ``seed`` on a ``size`` (nx, ny, nz) grid of DIR-Lab's field of view, mean motion
    ``U[10, 25]`` mm, and the particles :func:`~RobotSlicer.Logic.particles.extract_particles` finds in each CT
    within its lung mask (default particle parameters; the particle cache is used). Cached per process."""
    from ..io import ImageGeometry, Volume
    from ..particles import DEFAULT_CACHE, extract_particles
    from ..synthetic import VolumeGrid, make_breathing_pair

    rng = np.random.default_rng([int(seed), 17])
    pair = make_breathing_pair(int(seed), grid=VolumeGrid.dirlab_field_of_view(size),
                               mean_displacement_mm=float(rng.uniform(10.0, 25.0)), n_landmarks=1)
    grid = pair.grid
    geometry = ImageGeometry.axis_aligned(grid)
    exhale, inhale = (extract_particles(Volume(ct, geometry), mask, cache_dir=DEFAULT_CACHE)
                      for ct, mask in ((pair.exhale_ct, pair.exhale_mask), (pair.inhale_ct, pair.inhale_mask)))
    return CtParticlePair(exhale, inhale, pair.motion)


def _tree_seed(seed: int, validation: bool, pool: int, rng: np.random.Generator, base: int = 0) -> int:
    """The seed of the base tree (or CT pair) of pair ``seed``: ``VALIDATION_TREE_BASE + j`` for validation pair
    ``j``, else ``base`` + a draw among ``pool``."""
    return VALIDATION_TREE_BASE + int(seed - VALIDATION_SEED_BASE) if validation else base + int(rng.integers(pool))


def make_pair(seed: int, config: DataConfig | None = None, shared_tree: VesselCloud | None = None) -> TrainingPair:
    """The training (or validation) pair of ``seed`` (module docstring)."""
    cfg = config or DataConfig()
    rng = np.random.default_rng([int(seed), 11])
    validation = seed >= VALIDATION_SEED_BASE
    use_shared = shared_tree is not None and rng.uniform() < cfg.shared_fraction
    n = int(cfg.n_points)
    if not use_shared and cfg.ct_fraction > 0 and np.random.default_rng([int(seed), 13]).uniform() < cfg.ct_fraction:
        ct = ct_particle_pair(_tree_seed(seed, validation, CT_POOL, rng, CT_SEED_BASE), tuple(cfg.ct_size))
        source, target = (c.subsample(max(cfg.base_points, 2 * n), int(rng.integers(2**31)))
                          for c in (ct.exhale, ct.inhale))
        extra = motion_for_points(source.points, float(rng.uniform(*cfg.diaphragm_mm)), rng)
        moved = np.concatenate([extra.apply(ct.motion.apply(source.points)), extra.apply(target.points)])
        p = AugmentationParameters()
        moved = moved + global_deformation(VesselCloud(moved, np.concatenate([source.radius, target.radius])), rng,
                                           spacing=p.global_spacing, d_global=p.d_global, sigma_global=p.sigma_global)
        return _finish(source, target, moved[len(source):], moved[:len(source)], cfg, rng, "ct", int(seed))
    if use_shared:
        base, kind = shared_tree, "shared"
    else:
        base, kind = grown_tree(_tree_seed(seed, validation, TREE_POOL, rng)), "grown"
    assert base is not None and base.radius is not None
    if len(base) > max(cfg.base_points, 2 * n):
        base = base.subsample(max(cfg.base_points, 2 * n), int(rng.integers(2**31)))
    params = AugmentationParameters(voxel_spacing=float(rng.uniform(0.8, 1.5)), n_points=len(base))
    aug = augment_pair(base, seed=int(rng.integers(2**31)), parameters=params)
    motion = motion_for_points(aug.source.points, float(rng.uniform(*cfg.diaphragm_mm)), rng)
    goal = motion.apply(aug.source.points + aug.flow)
    return _finish(aug.source, aug.target, motion.apply(aug.target.points), goal, cfg, rng, kind, int(seed))


def _finish(source: VesselCloud, target: VesselCloud, fixed_pts: np.ndarray, goal: np.ndarray, cfg: DataConfig,
            rng: np.random.Generator, kind: str, seed: int) -> TrainingPair:
    """Steps 3 to 5 of the module docstring: ``source`` (moving, with ``goal`` the true image of each of its points)
    and ``target`` (whose points are at ``fixed_pts`` in the fixed space)."""
    assert source.radius is not None and target.radius is not None
    n = int(cfg.n_points)
    src_keep = (_drop_peripheral(source, cfg.drop_quantile, rng) if rng.uniform() < cfg.drop_moving
                else np.arange(len(source)))
    tgt_keep = (_drop_peripheral(target, cfg.drop_quantile, rng) if rng.uniform() < cfg.drop_fixed
                else np.arange(len(target)))
    i = rng.choice(src_keep, size=n, replace=len(src_keep) < n)
    j = rng.choice(tgt_keep, size=n, replace=len(tgt_keep) < n)
    x, rx = source.points[i], source.radius[i]
    y, ry = fixed_pts[j], target.radius[j]
    y_goal = goal[i]
    if not cfg.prealign:
        return TrainingPair(x, rx, y, ry, y_goal - x, kind, seed)
    # pre-alignment stand-in: the affine fit of the ground truth, then a small random affine error about the centroid
    fit = fit_affine(x, y_goal - x, rx)
    a, t = fit.matrix.numpy(), fit.translation.numpy()
    x_aligned = x @ a.T + t
    c = x_aligned.mean(0)
    err = _random_rotation(cfg.prealign_deg, rng) * (1.0 + rng.uniform(-cfg.prealign_scale, cfg.prealign_scale))
    shift = rng.standard_normal(3)
    shift *= rng.uniform(0.0, cfg.prealign_mm) / max(np.linalg.norm(shift), 1e-12)
    x_aligned = (x_aligned - c) @ err.T + c + shift
    return TrainingPair(x_aligned, rx, y, ry, y_goal - x_aligned, kind, seed)


def validation_seeds(n: int) -> list[int]:
    """The first ``n`` validation seeds."""
    return [VALIDATION_SEED_BASE + k for k in range(int(n))]
