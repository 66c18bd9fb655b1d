"""Does extraction cost registration accuracy? Register extracted particles vs the true centerlines of a CT pair.

A synthetic exhale / inhale pair (:func:`RobotSlicer.Logic.synthetic.make_breathing_pair`: lungs scaled by
``--scale``, DIR-Lab spacing 0.625 x 0.625 x 2.5 mm, mean displacement ``--displacement`` mm, 100 bifurcation
landmarks of radius >= 1 mm, noise 20 HU) is registered twice with the same method (``--method``, default
``srobot-spline``) and options: (a) the true centerlines (1 mm), (b) the particles
:func:`RobotSlicer.Logic.particles.extract_particles` extracts from the two CTs (phantom lung masks, 1 mm spacing,
identical parameters for both scans). The table gives the landmark error (TRE, mm) before and after each; the issue's
target is TRE(b) - TRE(a) <= 0.5 mm.

Run from the repository root::

    .venv/bin/python bench/particle_registration.py [--threads 1] [--scale 0.6] [--max-points 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--scale", type=float, default=0.6)
    parser.add_argument("--displacement", type=float, default=10.0)
    parser.add_argument("--method", default="srobot-spline")
    parser.add_argument("--max-points", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=4)
    args = parser.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import numpy as np
    import torch

    from RobotSlicer.Logic import io
    from RobotSlicer.Logic.evaluation import tre_stats
    from RobotSlicer.Logic.particles import extract_particles
    from RobotSlicer.Logic.pipeline import RegistrationOptions, register
    from RobotSlicer.Logic.synthetic import LungPair, VolumeGrid, make_breathing_pair

    torch.set_num_threads(args.threads)
    lungs = LungPair.default(args.scale)
    low, high = lungs.bounds()
    spacing = (0.625, 0.625, 2.5)
    extent = (high - low) * 1.25 + 2 * args.displacement
    grid = VolumeGrid.centered(tuple(int(np.ceil(e / s)) for e, s in zip(extent, spacing, strict=True)), spacing)
    clock = time.perf_counter()
    pair = make_breathing_pair(args.seed, lungs=lungs, grid=grid, mean_displacement_mm=args.displacement,
                               n_landmarks=100, tree_options={"hilum_radius": 7.0 * args.scale})
    print(f"pair: grid {grid.size}, {len(pair.exhale_centerline)} centerline points, "
          f"{time.perf_counter() - clock:.1f} s")
    geometry = io.ImageGeometry(grid.size, grid.spacing, grid.origin)
    clouds = {}
    for side in ("exhale", "inhale"):
        clock = time.perf_counter()
        ct = io.Volume(getattr(pair, f"{side}_ct"), geometry)
        clouds[side] = extract_particles(ct, getattr(pair, f"{side}_mask"), cache_dir=None)
        print(f"{side}: {len(clouds[side])} particles, {time.perf_counter() - clock:.1f} s")
    options = RegistrationOptions(max_points=args.max_points, seed=0)
    before = tre_stats(pair.exhale_landmarks, pair.inhale_landmarks)
    print(f"{'input':>22} {'TRE mean':>9} {'median':>7} {'p75':>7} {'time s':>7}")
    print(f"{'none (initial)':>22} {before['mean']:9.2f} {before['median']:7.2f} {before['p75']:7.2f} {'':>7}")
    results = {}
    for name, moving, fixed in (("true centerlines", pair.exhale_centerline, pair.inhale_centerline),
                                ("extracted particles", clouds["exhale"], clouds["inhale"])):
        clock = time.perf_counter()
        result = register(moving, fixed, args.method, options)
        warped = np.asarray(result.transform.transform_points(pair.exhale_landmarks))
        results[name] = tre_stats(warped, pair.inhale_landmarks)
        t = results[name]
        print(f"{name:>22} {t['mean']:9.2f} {t['median']:7.2f} {t['p75']:7.2f} {time.perf_counter() - clock:7.1f}",
              flush=True)
    gap = results["extracted particles"]["mean"] - results["true centerlines"]["mean"]
    print(f"TRE(extracted) - TRE(true) = {gap:+.2f} mm (target <= 0.5 mm), method {args.method}, "
          f"max_points {args.max_points}, threads {args.threads}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
