"""Time integration of srobot-lddmm's geodesic on a real lung: the flow's error and cost for each integrator.

The LDDMM of ``srobot-lddmm`` (preset ``lung``: affine pre-alignment, then the coarse-to-fine momentum fits of
:meth:`~RobotSlicer.Logic.registration.pipeline.Run.lddmm`) is fitted once on a pair, with the library's default
integrator (``LddmmFitOptions().integrator``). Its geodesic ``(q_0, p_0)`` then carries every pre-aligned moving
point, forwards, with each integrator of ``--integrators``; the reference is RK4 in ``--reference`` steps. Columns:
the seconds of the flow (CPU, this machine), the largest displacement of the reference, and the distance of each
flow's end points to the reference's (mean, p99, max, mm). Landmark errors (mean TRE of ``A`` then the flow) are
printed for each integrator too: the evaluation only, the fit is the default integrator's.

Pairs (``--pair``): ``copd1`` (the real DIR-Lab pair, default) or ``shared-pair`` (the shared synthetic pair), read
as ``bench/real_lung.py`` reads them; skipped with a message when ``$ROBOTSLICER_SHARED`` lacks them.

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/integrator.py [--threads 1] [--pair copd1]
        [--integrators rk4:3,rk4:4,rk4:5,rk4:10,euler:20] [--reference 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from real_lung import load_copd1, load_shared_pair, machine_line  # noqa: E402

from RobotSlicer.Logic.app.config import build_config  # noqa: E402
from RobotSlicer.Logic.registration.pipeline import Run  # noqa: E402
from RobotSlicer.Logic.transforms import fit_affine  # noqa: E402
from RobotSlicer.Logic.transforms.lddmm import Integrator, LddmmFitOptions, LddmmTransform  # noqa: E402

SHARED = Path(os.environ.get("ROBOTSLICER_SHARED", REPO.parent / "shared"))


def parse_integrators(text: str) -> list[Integrator]:
    """``method:steps`` items, comma-separated."""
    out = []
    for item in text.split(","):
        method, _, steps = item.partition(":")
        out.append(Integrator(method.strip(), int(steps)))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--pair", choices=("copd1", "shared-pair"), default="copd1")
    parser.add_argument("--integrators", default="rk4:3,rk4:4,rk4:5,rk4:10,euler:20")
    parser.add_argument("--reference", type=int, default=20, help="RK4 steps of the reference flow")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    folder = SHARED / "data" / ("copd1_vessels" if args.pair == "copd1" else "synthetic_vessel_pair")
    if not folder.is_dir():
        print(f"skipped: {folder} is absent (set ROBOTSLICER_SHARED)")
        return 0
    case = load_copd1(SHARED) if args.pair == "copd1" else load_shared_pair(SHARED, 0, 300)
    integrators = parse_integrators(args.integrators)
    options = build_config("lung", []).registration
    run = Run(case.moving, case.fixed, options, None)
    start = time.perf_counter()
    prealign = run.linear("affine", fit_affine)
    x0 = prealign._apply(run.x)
    fitted = run.lddmm(x0)
    fit_s = time.perf_counter() - start
    landmarks = prealign._apply(torch.as_tensor(case.landmarks_moving, dtype=x0.dtype))
    print(f"{case.name}: {len(x0)} moving points, {fitted.control_points.shape[0]} control points; affine + LDDMM "
          f"fitted with {LddmmFitOptions().integrator.describe()} in {fit_s:.1f} s\n{machine_line(args.threads)}")

    def flow(integrator: Integrator) -> tuple[torch.Tensor, float, float]:
        phi = LddmmTransform(fitted.control_points, fitted.momentum, kernel=fitted.kernel, integrator=integrator)
        t0 = time.perf_counter()
        moved = phi._apply(x0)
        seconds = time.perf_counter() - t0
        warped = phi._apply(landmarks).numpy()
        tre = float(np.linalg.norm(warped - case.landmarks_fixed, axis=1).mean())
        return moved, seconds, tre

    reference, ref_s, ref_tre = flow(Integrator("rk4", args.reference))
    largest = float((reference - x0).norm(dim=1).max())
    print(f"reference rk4 x {args.reference}: {ref_s:.1f} s, largest displacement {largest:.2f} mm, "
          f"TRE {ref_tre:.4f} mm\n")
    print(f"{'integrator':<14}{'flow s':>8}{'mean mm':>11}{'p99 mm':>11}{'max mm':>11}{'TRE mm':>10}")
    for integrator in integrators:
        moved, seconds, tre = flow(integrator)
        e = (moved - reference).norm(dim=1).numpy()
        print(f"{integrator.method + ' x ' + str(integrator.steps):<14}{seconds:8.1f}{e.mean():11.2e}"
              f"{np.percentile(e, 99):11.2e}{e.max():11.2e}{tre:10.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
