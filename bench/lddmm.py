"""Benchmark of S-RobOT spline and S-RobOT LDDMM on lung vessel clouds, beside the paper's GPU timings.

What is measured
----------------
:func:`RobotSlicer.Logic.pipeline.register` with ``srobot-spline`` and ``srobot-lddmm`` (affine pre-alignment
included in both, default options unless given: lung kernel 3/6/9 mm, LDDMM with 1,000 control points, a 5,000-point
data term, RK4 with 5 steps, L-BFGS 30 evaluations per blur of the schedule 4/2/1 x blur), optionally followed by
the vessel-preserving smoothing (``--smoothing-passes``, paper: 2), on N = M points of the shared synthetic vessel
pair (30,000 points; 60,000 by jittered copies, as ``bench/robot_matching.py`` builds them). Reported: wall time,
the mean and 95th-percentile error of the warped moving points against their ground-truth partners (point i <-> i),
and the paper's figures (Tab. ``lung``, 60k points on a GPU: spline 2.77 s, LDDMM 42.3 s).

``--figure PATH`` also writes the PNG of paper Fig. ``fig:reg_regress`` (sphere onto cube: source, spline, LDDMM,
raw RobOT, target) at the paper's sizes (N = 1,922, M = 1,538, blur 0.005, balanced, kernel 0.05/0.2/0.3;
LDDMM on 300 control points, 20 L-BFGS evaluations, for CPU time).

Run from the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python bench/lddmm.py --sizes 10000 --figure bench/fig_reg_regress.png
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robot_matching import default_shared, make_pair  # noqa: E402 (the bench folder is not a package)

from RobotSlicer.Logic.kernels import MultiGaussianKernel  # noqa: E402
from RobotSlicer.Logic.lddmm import LddmmFitOptions, fit_lddmm  # noqa: E402
from RobotSlicer.Logic.models import fit_spline  # noqa: E402
from RobotSlicer.Logic.ot import RobotMatching  # noqa: E402
from RobotSlicer.Logic.pipeline import RegistrationOptions, register  # noqa: E402
from RobotSlicer.Logic.synthetic.toy import cube_points, sphere_points  # noqa: E402

PAPER_GPU_S = {"srobot-spline": 2.77, "srobot-lddmm": 42.3}


def run(size: int, method: str, args: argparse.Namespace) -> dict:
    source, target = make_pair(args.shared, size, args.seed, 0.5)
    start = time.perf_counter()
    options = RegistrationOptions(seed=args.seed, smoothing_passes=args.smoothing_passes,
                                  lddmm_control=args.lddmm_control, lddmm_fit_points=args.lddmm_fit_points,
                                  lddmm=LddmmFitOptions(iterations=args.lddmm_iterations),
                                  blur_schedule=tuple(args.blur_schedule), max_points=args.max_points)
    result = register(source, target, method, options)
    seconds = time.perf_counter() - start
    warped = np.asarray(result.transform.transform_points(torch.as_tensor(source.points)))
    error = np.linalg.norm(warped - target.points, axis=1)
    return {"size": size, "method": method, "seconds": seconds, "mean_mm": float(error.mean()),
            "p95_mm": float(np.percentile(error, 95)),
            "initial_mm": float(np.linalg.norm(source.points - target.points, axis=1).mean()),
            "stages": result.timings_s}


def figure(path: Path) -> None:
    """Paper Fig. ``fig:reg_regress`` at the paper's sizes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = torch.as_tensor(sphere_points(1922) * 0.7)
    y = torch.as_tensor(cube_points(17) * 0.8)  # 1,538 points
    kernel = MultiGaussianKernel((0.05, 0.2, 0.3), (0.2, 0.3, 0.5))
    match = RobotMatching(blur=0.005, tol=1e-3, max_iter=500).match(x, y)
    spline = fit_spline(x, match.v, match.w, kernel=kernel).transform_points(x)
    lddmm = fit_lddmm(x.float(), match.v.float(), match.w.float(), n_control=300, kernel=kernel,
                      options=LddmmFitOptions(regularization=0.1, iterations=20))
    panels = [("(a) source", x), ("(b) spline S-RobOT", spline),
              ("(c) LDDMM S-RobOT", lddmm.transform_points(x.float())), ("(d) raw RobOT", x + match.v),
              ("(e) target", y)]
    fig = plt.figure(figsize=(17, 3.6))
    for k, (title, pts) in enumerate(panels):
        ax = fig.add_subplot(1, 5, k + 1, projection="3d")
        p = np.asarray(pts, dtype=np.float64)
        colour = {"c": x[:, 2].numpy(), "cmap": "viridis"} if len(p) == len(x) else {"color": "k"}
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, **colour)
        ax.set_title(title)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10000, 60000])
    parser.add_argument("--methods", nargs="+", default=list(PAPER_GPU_S))
    parser.add_argument("--smoothing-passes", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shared", type=Path, default=default_shared())
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--lddmm-control", type=int, default=1000, help="LDDMM control points (default 1000)")
    parser.add_argument("--lddmm-fit-points", type=int, default=5000, help="LDDMM data-term points (default 5000)")
    parser.add_argument("--lddmm-iterations", type=int, default=30, help="L-BFGS evaluations per blur (default 30)")
    parser.add_argument("--blur-schedule", type=float, nargs="+", default=[4.0, 2.0, 1.0])
    parser.add_argument("--max-points", type=int, default=None, help="matching subsample (default: all)")
    parser.add_argument("--no-table", action="store_true", help="only write --figure")
    args = parser.parse_args(argv)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print("| points | method | time s (this CPU) | paper GPU s (60k) | mean error mm | p95 mm | initial mm |")
    print("|---|---|---|---|---|---|---|")
    for size in [] if args.no_table else args.sizes:
        for method in args.methods:
            r = run(size, method, args)
            print(f"| {size} | {method} | {r['seconds']:.1f} | {PAPER_GPU_S.get(method, float('nan')):.2f} | "
                  f"{r['mean_mm']:.2f} | {r['p95_mm']:.2f} | {r['initial_mm']:.2f} |", flush=True)
    if args.figure is not None:
        figure(args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
