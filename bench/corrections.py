"""The sampled corrections of the ``density`` method on copd1: cost and error of each way of sampling them.

The registration runs once (``density``, preset ``lung`` with ``registration.options.CORRECTIONS``: the corrections
are off in ``lung``); each correction spline it stores as a diffeomorphism
(one anisotropic post-processing spline, two lung-kernel splines) is then sampled on its velocity grid (3 mm over
the matched points' box + 10 mm) and exponentiated two ways:

- ``on grid``: what the library does, :func:`~RobotSlicer.Logic.transforms.velocity.sampled_velocity`
  (``displacement_on`` the grid's nodes, then ``velocity_transform``);
- ``interpolated``: the previous construction, ``as_velocity(spline.sampled(prior), low, high, squarings=6)``
  (the spline's own fine box grids interpolated at the nodes).

For each: CPU seconds, and the displacement's error at up to ``--exact-nodes`` seeded grid nodes within 15 mm of
a control point against the exact kernel sums (``backends`` truncated Gaussian sums, the prior from the exact
``den`` at the control points; slow on the lung kernel: about a minute per correction), and the two
exponentials' difference at the moving points.

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/corrections.py [--threads 1] [--exact-nodes 20000]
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

from RobotSlicer.Logic import backends, io  # noqa: E402
from RobotSlicer.Logic.app.config import build_config  # noqa: E402
from RobotSlicer.Logic.registration import pipeline  # noqa: E402
from RobotSlicer.Logic.registration.options import CORRECTIONS  # noqa: E402
from RobotSlicer.Logic.transforms import AnisotropicSplineTransform, SplineTransform  # noqa: E402
from RobotSlicer.Logic.transforms.velocity import SAMPLED_MARGIN, as_velocity, sampled_velocity  # noqa: E402

SHARED = Path(os.environ.get("ROBOTSLICER_SHARED", REPO.parent / "shared"))


def exact_displacement(spline: SplineTransform, nodes: torch.Tensor, fraction: float) -> np.ndarray:
    """``num / (den + fraction * median den(control points))`` at ``nodes`` from exact (truncated) kernel sums."""
    c = spline.control_points.double()
    values = torch.cat([spline.weights[:, None] * spline.displacements, spline.weights[:, None]], dim=1).double()
    k = spline.kernel
    sums = backends.gaussian_sum(nodes, c, values, k.sigmas, k.weights, "truncated").numpy()
    prior = 0.0
    if fraction > 0:
        prior = fraction * float(np.median(backends.gaussian_sum(c, c, values, k.sigmas, k.weights,
                                                                 "truncated")[:, 3]))
    return sums[:, :3] / (sums[:, 3:] + prior)


def errors(a: np.ndarray, b: np.ndarray) -> str:
    e = np.linalg.norm(a - b, axis=1)
    return f"{np.median(e):8.4f} {np.percentile(e, 95):8.4f} {e.max():8.4f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--exact-nodes", type=int, default=20000, help="nodes checked against exact sums (0: none)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    folder = SHARED / "data" / "copd1_vessels"
    if not folder.is_dir():
        print(f"skipped: {folder} is absent (set ROBOTSLICER_SHARED)")
        return 0
    moving = io.read_cloud(folder / "copd1_exhale_vessels.vtk", "moving")
    fixed = io.read_cloud(folder / "copd1_inhale_vessels.vtk", "fixed")
    calls = []

    def capture(spline, x, prior):  # noqa: ANN001, ANN202 - the pipeline's own arguments
        calls.append((spline, x.detach().clone(), prior))
        return sampled_velocity(spline, x, prior)

    pipeline.sampled_velocity = capture
    # the density method with its RobOT corrections (off in the lung preset; lung-fast's, after a coarser fit)
    config = build_config("lung", [{"registration": {"density": dict(CORRECTIONS)}}])
    result = pipeline.register(moving, fixed, config.resolved_method, config.registration)
    print(f"copd1 {config.resolved_method}: registration {result.timings_s['total']:.1f} s; "
          f"{len(calls)} sampled corrections; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"{args.threads} torch thread(s)\n")
    print(f"{'correction':<28}{'way':<14}{'cpu s':>7}   error vs exact (mm): median / p95 / max   "
          "exp vs interpolated at the points (mm): median / max")
    for k, (spline, x, fraction) in enumerate(calls):
        name = f"{k + 1} {'anisotropic' if isinstance(spline, AnisotropicSplineTransform) else 'lung kernel'}"
        pts = x.double().numpy()
        low, high = pts.min(0) - SAMPLED_MARGIN, pts.max(0) + SAMPLED_MARGIN
        start = time.process_time()
        new = sampled_velocity(spline, x, fraction)
        t_new = time.process_time() - start
        start = time.process_time()
        old = as_velocity(spline.sampled(prior=fraction), low, high, squarings=6)
        t_old = time.process_time() - start
        grid = new.grid
        nodes = grid.nodes(torch.float64, torch.device("cpu")).reshape(-1, 3)
        iso = spline.stand_in() if isinstance(spline, AnisotropicSplineTransform) else spline
        exact_cells = ["", ""]
        if args.exact_nodes > 0:
            near = np.flatnonzero(cKDTree(iso.control_points.numpy()).query(nodes.numpy())[0] < 15.0)
            near = np.sort(np.random.default_rng(0).choice(near, min(args.exact_nodes, len(near)), replace=False))
            truth = exact_displacement(iso, nodes[near], fraction)
            on_grid = spline.displacement_on(grid, prior=fraction).reshape(3, -1).T.double().numpy()[near]
            interpolated = (iso.sampled(prior=fraction).transform_points(nodes[near]) - nodes[near]).numpy()
            exact_cells = [errors(on_grid, truth), errors(interpolated, truth)]
        moved = (new.transform_points(x.double()) - old.transform_points(x.double())).norm(dim=1).numpy()
        print(f"{name:<28}{'on grid':<14}{t_new:7.2f}   {exact_cells[0]:<40}"
              f"{np.median(moved):8.4f} {moved.max():8.4f}")
        print(f"{'':<28}{'interpolated':<14}{t_old:7.2f}   {exact_cells[1]:<40}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
