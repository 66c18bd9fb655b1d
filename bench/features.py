"""Geometric features in the RobOT cost on the synthetic sets of bench/density.py (never on copd1's landmarks).

For each set (``shared``, ``inconsistent``) and each feature setting ``radius,direction`` (mm-equivalents, see
:mod:`RobotSlicer.Logic.ot.features`; ``0,0`` = off):

- (a) ``srobot-spline`` at ``--max-points`` (features in every matching: affine pre-alignment and spline passes);
- (b) the density method's post-processing pass: one ``fit_density`` (library defaults, from a RobOT affine on
  ``--prealign-points``, both without features, shared by all settings), then one D-RobOT post-processing pass
  (matching at reach 10 mm + anisotropic spline) with that setting's features.

Exact light rows of the sparse backend run on chunked torch here (KeOps off), so that each feature dimension does not
cost a KeOps compilation.

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/features.py [--sets shared,inconsistent]
        [--settings "0,0;2,0;0,2;0,4;2,2"] [--parts spline,density] [--threads 1]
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from density import SETS, SHARED  # noqa: E402

from RobotSlicer.Logic import backends  # noqa: E402
from RobotSlicer.Logic.ot.features import FeatureOptions  # noqa: E402
from RobotSlicer.Logic.outputs.evaluation import tre_stats  # noqa: E402
from RobotSlicer.Logic.registration.density import fit_density  # noqa: E402
from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, Run, register  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="shared,inconsistent")
    parser.add_argument("--settings", default="0,0;2,0;0,2;0,4;2,2")
    parser.add_argument("--parts", default="spline,density")
    parser.add_argument("--max-points", type=int, default=10000)
    parser.add_argument("--prealign-points", type=int, default=5000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    backends.keops_available = lambda: False
    if not (SHARED / "data" / "synthetic_vessel_pair").is_dir():
        print(f"skipped: {SHARED / 'data' / 'synthetic_vessel_pair'} not found (set ROBOTSLICER_SHARED)")
        return
    settings = [FeatureOptions(*(float(v) for v in s.split(","))) for s in args.settings.split(";")]
    parts = args.parts.split(",")
    print(f"# bench/features.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}, {args.threads} threads")
    print("| set | stage | features r,d (mm) | mean | median | p75 | p95 | max | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.sets.split(","):
        moving, fixed, lm, lf = SETS[name]()

        def row(stage: str, feats: FeatureOptions | None, transform, seconds: float, name: str = name,
                lm=lm, lf=lf) -> None:
            warped = lm if transform is None else np.asarray(transform.transform_points(torch.as_tensor(lm)))
            s = tre_stats(warped, lf)
            p95 = float(np.percentile(np.linalg.norm(warped - lf, axis=1), 95))
            label = "" if feats is None else f"{feats.radius:g},{feats.direction:g}"
            print(f"| {name} | {stage} | {label} | {s['mean']:.2f} | {s['median']:.2f} | {s['p75']:.2f} | "
                  f"{p95:.2f} | {s['max']:.2f} | {seconds:.1f} |", flush=True)

        row("initial", None, None, 0.0)
        if "spline" in parts:
            for feats in settings:
                t0 = time.perf_counter()
                result = register(moving, fixed, "srobot-spline",
                                  RegistrationOptions(max_points=args.max_points, features=feats))
                row(f"srobot-spline {args.max_points}", feats, result.transform, time.perf_counter() - t0)
        if "density" in parts:
            t0 = time.perf_counter()
            affine = register(moving, fixed, "robot-affine",
                              RegistrationOptions(max_points=args.prealign_points)).transform
            dense = fit_density(torch.as_tensor(moving.points), torch.as_tensor(fixed.points),
                                torch.as_tensor(moving.masses()), torch.as_tensor(fixed.masses()), start=affine)
            row("density fit (no post-processing)", None, dense, time.perf_counter() - t0)
            for feats in settings:
                t0 = time.perf_counter()
                transform = Run(moving, fixed, RegistrationOptions(features=feats), None).smooth(dense, 1)
                row("+ post-processing pass", feats, transform, time.perf_counter() - t0)


if __name__ == "__main__":
    main()
