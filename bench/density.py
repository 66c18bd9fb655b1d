"""Density alignment on synthetic pairs: how its schedule and post-processing were chosen (never on copd1).

Synthetic sets with a dense ground truth, the first three built from the shared synthetic pair (the RobOT authors'
demo tree, a different lung from DIR-Lab copd1), the last from a synthetic CT pair of its own grown tree:

- ``shared``: the pair itself (source -> target, 30k points, 26.6 mm mean displacement), 300 seeded points;
- ``inconsistent``: the source tree resampled on a 1 mm voxel grid, moved by the paper's local deformation, a 10 mm
  global deformation and a breathing motion (diaphragm 45 mm, anterior and lateral expansion), both sides sampled
  independently with 0.3 mm jitter, radius noise on the fixed side, and 95 % of the thin points near 150 random
  seeds (10 mm) removed from the moving tree only: vessels that only the fixed (inhale) tree holds;
- ``resampled``: ``inconsistent`` with the fixed tree resampled after the motion, one point per 1 mm cell of the
  inhale tree (masses from the radius alone): a stretched vessel holds more points at inhale, as two extractions
  from two scans sample it, so the moving cloud's mass is no longer pushed forward onto the fixed one's;
- ``ct``: particles extracted from a synthetic exhale / inhale CT pair (256 x 256 x 121 voxels, 1.25 x 1.25 x 2.5
  mm), the first held-out CT pair of ``bench/drobot.py`` (20k points a side, 300 exhale particles as landmarks):
  two independent extractions of thick vessels only (mean radius about 1.5 mm against 0.85 on copd1).

For each set: the RobOT affine start (cached per run), then ``fit_density`` with the library's options and with
each ``--schedule`` / ``--option`` variant, then the RobOT corrections the ``density`` method can add after it
(``CORRECTIONS`` of ``registration/options.py``, ``lung-fast``'s; off in ``lung``): ``--passes`` post-processing
passes (sampled, with the zero-displacement prior; ``--exact-post`` for the exact anisotropic spline) and the
spline passes (sampled and exponentiated; not with ``--exact-post``); the table gives the TRE after every stage,
the Jacobian minimum and folded share on the 8 mm quality grid, and its time.

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/density.py [--sets shared,inconsistent,resampled,ct]
        [--passes 1] [--schedule "8,8,24,60;5,6,16,60;3,6,10,60"] [--option "squarings=4 min_voxel=3"] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from RobotSlicer.Logic.cloud import VesselCloud  # noqa: E402
from RobotSlicer.Logic.io import read_synthetic_vessel_pair  # noqa: E402
from RobotSlicer.Logic.outputs.evaluation import tre_stats  # noqa: E402
from RobotSlicer.Logic.outputs.transfer import quality  # noqa: E402
from RobotSlicer.Logic.registration.density import DensityLevel, DensityOptions, fit_density  # noqa: E402
from RobotSlicer.Logic.registration.options import CORRECTIONS  # noqa: E402
from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, Run, register  # noqa: E402
from RobotSlicer.Logic.synthetic.augmentation import (  # noqa: E402
    global_deformation,
    local_deformation,
    voxel_grid_resample,
)
from RobotSlicer.Logic.synthetic.breathing import BreathingMotion  # noqa: E402
from RobotSlicer.Logic.transforms import fit_spline, sampled_velocity  # noqa: E402

SHARED = Path(os.environ.get("ROBOTSLICER_SHARED", REPO.parent / "shared"))


def shared_set(seed: int = 0):
    source, target = read_synthetic_vessel_pair(SHARED / "data" / "synthetic_vessel_pair")
    idx = np.random.default_rng(seed).choice(len(source), 300, replace=False)
    return source, target, source.points[idx], target.points[idx]


def inconsistent_set(seed: int = 0, diaphragm_mm: float = 45.0, n_points: int = 30000, resample_fixed: bool = False):
    rng = np.random.default_rng(seed)
    source, _ = read_synthetic_vessel_pair(SHARED / "data" / "synthetic_vessel_pair")
    base = voxel_grid_resample(source, 1.0)
    p = base.points
    low, high = p.min(0), p.max(0)
    c = p.mean(0)
    motion = BreathingMotion(diaphragm_mm=diaphragm_mm, anterior_mm=0.35 * diaphragm_mm,
                             lateral_mm=0.2 * diaphragm_mm, z_base=float(low[2] - c[2]),
                             z_apex=float(high[2] - c[2]), y_center=0.0, y_post=float(high[1] - c[1]),
                             ap_depth=float(high[1] - low[1]), x_medial=20.0,
                             x_lateral=float(max(c[0] - low[0], high[0] - c[0])))
    local = local_deformation(base, rng)
    moved = VesselCloud(p + local, base.radius)
    glob = global_deformation(moved, rng, spacing=90.0, d_global=10.0, sigma_global=25.0)
    fixed_points = motion.apply(p + local + glob - c) + c
    thin = base.radius < np.percentile(base.radius, 40)
    seeds = p[rng.choice(len(p), 150, replace=False)]
    near = cKDTree(seeds).query(p)[0] < 10.0
    keep = ~(thin & near & (rng.random(len(p)) < 0.95))
    im = np.sort(rng.choice(np.flatnonzero(keep), min(n_points, int(keep.sum())), replace=False))
    jf = np.sort(rng.choice(len(p), min(n_points, len(p)), replace=False))
    radius_f = base.radius * np.exp(0.1 * rng.standard_normal(len(p)))
    moving = VesselCloud(p[im] + 0.3 * rng.standard_normal((len(im), 3)), base.radius[im])
    fixed = VesselCloud(fixed_points[jf] + 0.3 * rng.standard_normal((len(jf), 3)), radius_f[jf])
    if resample_fixed:  # one point per 1 mm cell of the inhale tree, as an extraction from the inhale scan samples it
        cells = voxel_grid_resample(VesselCloud(fixed_points, radius_f), 1.0)
        jr = np.sort(rng.choice(len(cells), min(n_points, len(cells)), replace=False))
        fixed = VesselCloud(cells.points[jr] + 0.3 * rng.standard_normal((len(jr), 3)), cells.radius[jr])
    landmarks = rng.choice(np.flatnonzero(keep & (base.radius > np.median(base.radius))), 300, replace=False)
    return moving, fixed, p[landmarks], fixed_points[landmarks]


def ct_set():
    from drobot import heldout_cases  # bench/drobot.py's held-out pairs

    _, moving, fixed, lm, lf = heldout_cases(SHARED, 1, 20000, ct=True)[0]
    return moving, fixed, lm, lf


SETS = {"shared": shared_set, "inconsistent": inconsistent_set, "ct": ct_set,
        "resampled": lambda: inconsistent_set(resample_fixed=True)}


class _Identity:
    def transform_points(self, points):
        return points


def parse_schedule(text: str) -> tuple[DensityLevel, ...]:
    return tuple(DensityLevel(*(float(v) for v in part.split(",")[:3]), int(part.split(",")[3]))
                 for part in text.split(";"))


def parse_option(text: str) -> dict:
    """``name=value`` of a :class:`DensityOptions` field (numbers), or ``levels=<schedule>``."""
    name, _, value = text.partition("=")
    if name == "levels":
        return {"levels": parse_schedule(value)}
    return {name: type(getattr(DensityOptions(), name))(float(value))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="shared,inconsistent")
    parser.add_argument("--schedule", action="append", help="sigma,spacing,smoothing,steps;... (default: library's)")
    parser.add_argument("--option", action="append", default=[],
                        help="name=value name=value: a variant of DensityOptions (e.g. 'squarings=4 min_voxel=3')")
    parser.add_argument("--passes", type=int, default=1, help="post-processing passes after each fit")
    parser.add_argument("--exact-post", action="store_true", help="exact anisotropic post-processing spline")
    parser.add_argument("--prealign-points", type=int, default=RegistrationOptions().prealign_points)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not (SHARED / "data" / "synthetic_vessel_pair").is_dir():
        print(f"skipped: {SHARED / 'data' / 'synthetic_vessel_pair'} not found (set ROBOTSLICER_SHARED)")
        return
    print(f"# bench/density.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}, {args.threads} threads")
    variants = [DensityOptions()] + [DensityOptions(levels=parse_schedule(s)) for s in (args.schedule or [])]
    for text in args.option:
        changes: dict = {}
        for part in text.split():
            changes |= parse_option(part)
        variants.append(DensityOptions(**changes))
    defaults = RegistrationOptions()
    print("| set | stage | mean | median | p75 | p95 | max | Jacobian min | folded % | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.sets.split(","):
        moving, fixed, lm, lf = SETS[name]()

        def row(stage: str, transform, seconds: float, name: str = name, lm=lm, lf=lf, region=moving.points,
                jacobian: bool = True) -> None:
            warped = np.asarray(transform.transform_points(torch.as_tensor(lm)))
            s = tre_stats(warped, lf)
            p95 = float(np.percentile(np.linalg.norm(warped - lf, axis=1), 95))
            q = quality(transform, region) if jacobian else None
            jac = f"{q['jacobian_min']:.3f} | {100 * q['folded_fraction']:.4f}" if q else " | "
            print(f"| {name} | {stage} | {s['mean']:.2f} | {s['median']:.2f} | {s['p75']:.2f} | {p95:.2f} | "
                  f"{s['max']:.2f} | {jac} | {seconds:.1f} |", flush=True)

        row("initial", _Identity(), 0.0, jacobian=False)
        t0 = time.perf_counter()
        affine = register(moving, fixed, "robot-affine",
                          RegistrationOptions(max_points=args.prealign_points)).transform
        row(f"robot-affine ({args.prealign_points} points)", affine, time.perf_counter() - t0)
        for options in variants:
            label = ";".join(f"{lvl.sigma:g},{lvl.spacing:g},{lvl.smoothing:g},{lvl.steps}" for lvl in options.levels)
            others = {k: v for k, v in vars(options).items() if k != "levels" and v != getattr(DensityOptions(), k)}
            label += "".join(f" {k}={v:g}" for k, v in others.items())
            t0 = time.perf_counter()
            transform = fit_density(torch.as_tensor(moving.points), torch.as_tensor(fixed.points),
                                    torch.as_tensor(moving.masses()), torch.as_tensor(fixed.masses()),
                                    start=affine, options=options)
            row(f"density {label}", transform, time.perf_counter() - t0)
            run = Run(moving, fixed, RegistrationOptions(), None)
            for k in range(args.passes):
                t0 = time.perf_counter()
                if args.exact_post:
                    transform = run.smooth(transform, 1)
                else:
                    transform = run.smooth(transform, 1, defaults.post_centres, sampled=True,
                                           prior=defaults.post_prior)
                row(f"+ post-processing pass {k + 1}{' (exact)' if args.exact_post else ''}", transform,
                    time.perf_counter() - t0, jacobian=not args.exact_post)
            if CORRECTIONS["spline_reaches"] and not args.exact_post:
                t0 = time.perf_counter()
                transform = run.passes(transform, "spline", CORRECTIONS["spline_reaches"],
                                       lambda x, v, w: sampled_velocity(fit_spline(x, v, w, kernel=defaults.kernel),
                                                                        x, defaults.post_prior))
                reaches = ", ".join(f"{r:g}" for r in CORRECTIONS["spline_reaches"])
                row(f"+ spline passes (reach {reaches})", transform, time.perf_counter() - t0)


if __name__ == "__main__":
    main()
