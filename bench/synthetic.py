"""Benchmark of the synthetic lung data engine: one augmented 60k-point pair and one DIR-Lab-sized CT pair.

What is measured
----------------
- ``tree``: :func:`RobotSlicer.Logic.synthetic.trees.grow_tree` with the defaults (hilum radius 7 mm, terminal
  0.5 mm) and its 1 mm centerline.
- ``augment 60k``: :func:`RobotSlicer.Logic.synthetic.augmentation.augment_pair` (the paper's Suppl. A.2 steps 1 to
  4.b with its parameters: C = 1000, s_local = 4 mm, d_local = 3 mm, 90 mm global grid, d_global = sigma_global =
  25 mm, source 8 / 15 mm, s_radius = 0.1, N = M = 60k) on a synthetic tree (terminal radius 0.42 mm, centerline
  every 0.5 mm, 70k points after the 1 mm voxel grid). Wall time of the whole call; the median of ``--repeats``
  calls after one warm-up call (torch start-up). Target: <= 1 s.
- ``augment real 30k``: the same on the shared real vessel tree (``synthetic_vessel_pair/synth_source.vtk``, in mm),
  which has 30,000 points, so the pair has fewer than 60k.
- ``CT pair``: :func:`RobotSlicer.Logic.synthetic.pair.make_breathing_pair` on the DIR-Lab-like grid 512 x 512 x 121,
  0.625 x 0.625 x 2.5 mm, mean displacement 20 mm, 300 landmarks: tree, motion, landmarks, exhale phantom, inhale
  warp (phi^-1 then linear resampling of the CT and nearest-neighbour resampling of the mask), noise; one call,
  stage times from ``pair.info["timings_s"]``. Target: <= 60 s. ``write`` is the time of
  :func:`write_breathing_pair` (gzip NRRD, landmarks, centerlines) into a temporary folder, not part of the target.

Threads: ``--threads N`` (default 1) sets ``OMP_NUM_THREADS`` before numpy / torch load and
``torch.set_num_threads``; the machine is shared, so single-thread numbers are the steady ones.

Run from the repository root::

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/synthetic.py [--threads 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("ROBOTSLICER_SHARED", "../shared")))
    parser.add_argument("--skip-ct", action="store_true", help="only the tree and augmentation rows")
    args = parser.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair
    from RobotSlicer.Logic.synthetic.augmentation import AugmentationParameters, augment_pair
    from RobotSlicer.Logic.synthetic.pair import make_breathing_pair, write_breathing_pair
    from RobotSlicer.Logic.synthetic.trees import grow_tree

    rows: list[tuple[str, str, float, str]] = []

    clock = time.perf_counter()
    tree = grow_tree()
    cl = tree.centerline(1.0)
    rows.append(("tree", f"{len(tree)} branches, {len(cl)} points", time.perf_counter() - clock, "-"))

    def timed_augment(name: str, cloud) -> None:
        params = AugmentationParameters()
        augment_pair(cloud, seed=0, parameters=params)  # warm-up
        times, pair = [], None
        for k in range(args.repeats):
            clock = time.perf_counter()
            pair = augment_pair(cloud, seed=k + 1, parameters=params)
            times.append(time.perf_counter() - clock)
        flow = np.linalg.norm(pair.flow, axis=1).mean()
        rows.append((name, f"{len(cloud)} in, {len(pair.source)} + {len(pair.target)} out, flow {flow:.1f} mm",
                     statistics.median(times), "<= 1 s"))

    timed_augment("augment 60k", grow_tree(terminal_radius=0.42).centerline(0.5))
    pair_dir = args.shared / "data" / "synthetic_vessel_pair"
    if pair_dir.is_dir():
        timed_augment("augment real 30k", read_synthetic_vessel_pair(pair_dir)[0])

    if not args.skip_ct:
        clock = time.perf_counter()
        pair = make_breathing_pair(0)
        total = time.perf_counter() - clock
        t = pair.info["timings_s"]
        d = pair.info["landmark_displacement_mm"]
        rows.append(("CT pair 512x512x121", f"landmarks mean {d['mean']:.1f} mm, max {d['max']:.1f} mm", total,
                     "<= 60 s"))
        for stage in ("tree_motion_landmarks", "exhale_phantom", "inhale_warp", "noise"):
            rows.append((f"  {stage}", "", t[stage], ""))
        with tempfile.TemporaryDirectory() as tmp:
            clock = time.perf_counter()
            write_breathing_pair(tmp, pair)
            rows.append(("  write (not in target)", "gzip NRRD x4 + csv + vtk", time.perf_counter() - clock, ""))

    cpu = platform.machine()
    if Path("/proc/cpuinfo").is_file():
        names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    print(f"\nSynthetic data engine on {cpu}, {os.cpu_count()} cores, "
          f"OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}, torch threads {torch.get_num_threads()}, "
          f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'case':<26}{'size':<52}{'time s':>9}  target")
    for name, size, secs, target in rows:
        print(f"{name:<26}{size:<52}{secs:>9.2f}  {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
