"""Benchmark of S-RobOT spline and S-RobOT LDDMM on lung vessel clouds, beside the paper's GPU timings.

What is measured
----------------
:func:`RobotSlicer.Logic.registration.register` with ``srobot-spline`` and ``srobot-lddmm`` (affine pre-alignment
included in both; the pipeline's default options unless given: lung kernel 3/6/9 mm; LDDMM on 1,000 farthest-point
control points, a 4,000-point data term, RK4 with 4 steps, 10 L-BFGS evaluations from the first-order momentum,
refitted at the reaches of ``lddmm.reaches``),
followed by ``--smoothing-passes`` (default 2, as the paper) vessel-preserving post-processing passes (unbalanced
RobOT, reach 10 mm, then the anisotropic spline with s_local = 8 mm). One row per stage of the same run: the model
alone, after pass 1, after pass 2; ``time s`` is the registration time until that stage ended.

Two tables in one:

- **Accuracy** (``--pair-points``): the shared synthetic vessel pair (30,000 points per cloud, point i of the source
  corresponds to point i of the target: dense ground truth). The registration matches ``max_points`` = N points of
  each cloud (independent seeded subsets, as two scans sample a tree differently; N = 30,000 uses all points); the
  errors are those of the fitted transform on all 30,000 source points against their partners (mean, median, p95).
- **Scale** (``--sizes``): 60,000-point clouds (the pair plus jittered copies, 0.5 mm, as
  ``bench/robot_matching.py`` builds them) registered in full, beside the paper's Tab. ``fig:dirlab`` timings for
  60k points on a GPU (S-RobOT spline 2.77 s, S-RobOT LDDMM 42.30 s). Errors are against the jittered partners.

``--figure PATH`` also writes the PNG of paper Fig. ``fig:reg_regress`` (sphere onto cube: source, spline, LDDMM,
raw RobOT, target) at the paper's sizes (N = 1,922, M = 1,538, blur 0.005, balanced, kernel 0.05/0.2/0.3;
LDDMM on 300 control points, 20 L-BFGS evaluations, for CPU time).

Run from the repository root (one thread: the machine is shared)::

    OMP_NUM_THREADS=1 .venv/bin/python bench/lddmm.py --pair-points 10000 30000 --sizes 60000
    OMP_NUM_THREADS=1 .venv/bin/python bench/lddmm.py --pair-points --sizes --figure bench/fig_reg_regress.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robot_matching import default_shared, make_pair  # noqa: E402 (the bench folder is not a package)

from RobotSlicer.Logic.cloud import VesselCloud  # noqa: E402
from RobotSlicer.Logic.io import read_synthetic_vessel_pair  # noqa: E402
from RobotSlicer.Logic.kernels import MultiGaussianKernel  # noqa: E402
from RobotSlicer.Logic.ot.matching import RobotMatching  # noqa: E402
from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, register  # noqa: E402
from RobotSlicer.Logic.synthetic.toy import cube_points, sphere_points  # noqa: E402
from RobotSlicer.Logic.transforms import ComposedTransform, fit_spline  # noqa: E402
from RobotSlicer.Logic.transforms.lddmm import LddmmFitOptions, fit_lddmm  # noqa: E402

PAPER_GPU_S = {"srobot-spline": 2.77, "srobot-lddmm": 42.3}


def register_in_stages(source: VesselCloud, target: VesselCloud, method: str, options: RegistrationOptions,
                       truth: tuple[VesselCloud, VesselCloud]) -> list[dict]:
    """Register ``source`` onto ``target``; one row per stage of the fitted chain: the model alone, then after each
    smoothing pass. ``time s`` is the registration time until that stage ended (same run); the errors are those of
    the chain up to that stage on the ground-truth pair ``truth`` (moving point i -> fixed point i)."""
    start = time.perf_counter()
    stamps: list[float] = []

    def progress(message: str) -> None:
        if message.startswith("smoothing: pass"):
            stamps.append(time.perf_counter() - start)

    result = register(source, target, method, options, progress=progress)
    stamps.append(time.perf_counter() - start)
    chain = result.transform.transforms
    n_model = len(chain) - options.smoothing_passes
    moving, fixed = truth
    rows = []
    for k, seconds in enumerate(stamps):
        warped = np.asarray(ComposedTransform(chain[:n_model + k]).transform_points(torch.as_tensor(moving.points)))
        error = np.linalg.norm(warped - fixed.points, axis=1)
        rows.append({"method": method + (f" + smoothing x{k}" if k else ""), "seconds": seconds,
                     "mean_mm": float(error.mean()), "p50_mm": float(np.median(error)),
                     "p95_mm": float(np.percentile(error, 95))})
    return rows


def bench_options(args: argparse.Namespace, **changes: object) -> RegistrationOptions:
    """The registration options of the bench: the pipeline's defaults unless given on the command line."""
    defaults = RegistrationOptions()
    solver = {name: value for name, value in (("iterations", args.lddmm_iterations),
                                              ("regularization", args.lddmm_regularization)) if value is not None}
    lddmm = dataclasses.replace(
        defaults.lddmm, **solver, control=args.lddmm_control or defaults.lddmm.control,
        fit_points=args.lddmm_fit_points or defaults.lddmm.fit_points,
        blur_schedule=tuple(args.blur_schedule or defaults.lddmm.blur_schedule))
    return dataclasses.replace(defaults, seed=args.seed, smoothing_passes=args.smoothing_passes, lddmm=lddmm,
                               **changes)


def print_rows(points: str, rows: list[dict], paper: bool) -> None:
    for r in rows:
        gpu = PAPER_GPU_S.get(r["method"], float("nan")) if paper else float("nan")
        print(f"| {points} | {r['method']} | {r['mean_mm']:.2f} | {r['p50_mm']:.2f} | {r['p95_mm']:.2f} | "
              f"{r['seconds']:.1f} | " + (f"{gpu:.2f} |" if gpu == gpu else "- |"), flush=True)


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
    parser.add_argument("--pair-points", type=int, nargs="*", default=[10000],
                        help="matched points per cloud on the shared pair (independent seeded subsets; default 10000)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[60000], help="timing sizes (jittered copies)")
    parser.add_argument("--methods", nargs="+", default=list(PAPER_GPU_S))
    parser.add_argument("--smoothing-passes", type=int, default=2, help="vessel-preserving passes (paper: 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shared", type=Path, default=default_shared())
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--lddmm-control", type=int, default=None, help="LDDMM control points")
    parser.add_argument("--lddmm-fit-points", type=int, default=None, help="LDDMM data-term points")
    parser.add_argument("--lddmm-iterations", type=int, default=None, help="L-BFGS evaluations per fit")
    parser.add_argument("--lddmm-regularization", type=float, default=None, help="lambda_reg of Eq. shooting")
    parser.add_argument("--blur-schedule", type=float, nargs="+", default=None)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print(f"# options: {json.dumps(bench_options(args).describe())}")
    print("| points | method | mean error mm | p50 mm | p95 mm | time s (this CPU) | paper GPU s (60k) |")
    print("|---|---|---|---|---|---|---|")
    pair = read_synthetic_vessel_pair(args.shared / "data" / "synthetic_vessel_pair")
    for n in args.pair_points:
        for method in args.methods:
            rows = register_in_stages(*pair, method, bench_options(args, max_points=n), pair)
            print_rows(f"{n} of {len(pair[0])} (pair)", rows, paper=False)
    for size in args.sizes:
        clouds = make_pair(args.shared, size, args.seed, 0.5)
        for method in args.methods:
            print_rows(f"{size} (jittered copies)", register_in_stages(*clouds, method, bench_options(args), clouds),
                       paper=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")
    if args.figure is not None:
        figure(args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
