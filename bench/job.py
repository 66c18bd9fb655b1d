"""The whole ``robotslicer register`` job, timed per stage, on the demo CT pair and on the shared vessel pair.

Cases (same run, same machine):

- ``demo CT``: the ``robotslicer demo`` pair (synthetic exhale / inhale CT, 512 x 512 x 121 at 0.625 x 0.625 x 2.5 mm,
  300 landmarks, 20 mm mean motion): particle extraction of both CTs (cache off), registration, transfer
  (transform.h5 on the fixed CT extent at 4 mm, warped landmarks), the moving CT warped at full resolution, quality,
  report figure.
- ``demo centerlines``: the same pair registered through its *true* centerlines instead of the extracted particles,
  with the same method: the landmark error difference is what particle extraction costs (issue: within 0.5 mm).
  The inhale centerline is phi of the exhale samples (point-to-point correspondence, an optimistic reference).
- ``demo resampled``: the true centerlines, each side resampled on its own 1 mm voxel grid (inconsistent sampling,
  as two extractions have) -- the fairer reference.
- ``shared pair``: the shared synthetic vessel pair (30k points, 300 landmarks picked as in the tests).
- ``copd1``: the real pair DIR-Lab copd1 as released in PVT1010 (``<shared>/data/copd1_vessels``, 60k exhale =
  moving and 60k inhale = fixed particles, the 300 expert landmarks); skipped with a message when absent.

The table gives every stage of the job (reading, registration, transfer, quality, figure) and, under it, the
registration's own stages (``registration_timings_s`` of ``report.json``: pre-alignment, matchings, fits, density).

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/job.py [--preset lung] [--method auto]
        [--cases "shared pair,copd1"] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# extraction timed from scratch: a fresh particle cache (read when the library is imported)
os.environ["ROBOTSLICER_CACHE"] = tempfile.mkdtemp(prefix="robotslicer-bench-cache-")

from RobotSlicer.Logic import io  # noqa: E402
from RobotSlicer.Logic.app.config import PRESETS, build_config  # noqa: E402
from RobotSlicer.Logic.app.job import JobInputs, run_job  # noqa: E402
from RobotSlicer.Logic.io import read_synthetic_vessel_pair  # noqa: E402
from RobotSlicer.Logic.progress import Reporter  # noqa: E402
from RobotSlicer.Logic.synthetic import voxel_grid_resample  # noqa: E402

CASES = ("demo CT", "demo centerlines", "demo resampled", "shared pair", "copd1")


def _demo_pair(folder: Path) -> dict[str, Path]:
    from RobotSlicer.Logic.synthetic import make_breathing_pair, write_breathing_pair

    start = time.perf_counter()
    paths = write_breathing_pair(folder, make_breathing_pair(0))
    print(f"demo pair generated in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return paths


def _shared_pair(shared: Path, folder: Path) -> dict[str, Path]:
    source, target = read_synthetic_vessel_pair(shared / "data" / "synthetic_vessel_pair")
    idx = np.sort(np.random.default_rng(0).choice(len(source), size=300, replace=False))
    labels = [f"P{i}" for i in idx]
    paths = {"moving": folder / "moving.vtk", "fixed": folder / "fixed.vtk",
             "moving_landmarks": folder / "moving.csv", "fixed_landmarks": folder / "fixed.csv"}
    io.write_cloud(paths["moving"], source)
    io.write_cloud(paths["fixed"], target)
    io.write_landmarks(paths["moving_landmarks"], labels, source.points[idx])
    io.write_landmarks(paths["fixed_landmarks"], labels, target.points[idx])
    return paths


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lung", choices=tuple(PRESETS))
    parser.add_argument("--method", default="auto", help="the job's method (default auto: the product's default)")
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("ROBOTSLICER_SHARED", "../shared")))
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {', '.join(CASES)}")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    chosen = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = sorted(set(chosen) - set(CASES))
    if unknown:
        parser.error(f"--cases: unknown {unknown}; known: {', '.join(CASES)}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = build_config(args.preset, [{"method": args.method}])
    work = Path(tempfile.mkdtemp(prefix="robotslicer-bench-job-"))
    cases: dict[str, JobInputs] = {}
    if any(c.startswith("demo") for c in chosen):
        cases.update(_demo_cases(work / "demo"))
    if "shared pair" in chosen:
        cases["shared pair"] = JobInputs(**_shared_pair(args.shared, work / "shared"))
    copd1 = args.shared / "data" / "copd1_vessels"
    if "copd1" in chosen:
        if (copd1 / "copd1_exhale_vessels.vtk").is_file():
            cases["copd1"] = JobInputs(
                moving=copd1 / "copd1_exhale_vessels.vtk", fixed=copd1 / "copd1_inhale_vessels.vtk",
                moving_landmarks=copd1 / "copd1_exhale_landmarks.csv",
                fixed_landmarks=copd1 / "copd1_inhale_landmarks.csv")
        else:
            print(f"copd1: skipped ({copd1} is absent; read ../shared/data/README.md)", file=sys.stderr)
    cases = {name: cases[name] for name in chosen if name in cases}
    reports = {}
    for name, inputs in cases.items():
        reports[name] = run_job(inputs, config, work / name.replace(" ", "_"), Reporter(bars=False))
        print(f"{name}: done in {reports[name]['timings_s']['total']:.1f} s", file=sys.stderr)
    if not reports:
        print("no case to run", file=sys.stderr)
        return 0
    stages = list(dict.fromkeys(k for r in reports.values() for k in r["timings_s"] if k != "total"))
    inner = list(dict.fromkeys(k for r in reports.values() for k in r.get("registration_timings_s", {})
                               if k != "total"))
    width = max(len(s) for s in [*stages, *(f"  {k}" for k in inner), "points moving/fixed"]) + 2
    threads = args.threads or "torch's default"
    print(f"\nFull job per stage, method {args.method} ({config.resolved_method}), preset {args.preset}; "
          f"{platform.machine()}, {os.cpu_count()} CPUs, threads {threads}; seconds")
    print(f"{'stage':<{width}}" + "".join(f"{n:>18}" for n in reports))
    for stage in [*stages, "total"]:
        cells = [r["timings_s"].get(stage) for r in reports.values()]
        print(f"{stage:<{width}}" + "".join(f"{'' if c is None else f'{c:.1f}':>18}" for c in cells))
        if stage == "registration":
            for k in inner:
                cells = [r.get("registration_timings_s", {}).get(k) for r in reports.values()]
                print(f"{'  ' + k:<{width}}" + "".join(f"{'' if c is None else f'{c:.1f}':>18}" for c in cells))
    print(f"{'points moving/fixed':<{width}}" + "".join(f"{r['n_moving']:>9}/{r['n_fixed']:<8}"
                                                         for r in reports.values()))
    for key in ("initial_tre_mm", "tre_mm"):
        print(f"{key + ' mean':<{width}}" + "".join(f"{r[key]['mean']:>18.2f}" for r in reports.values()))
    for reference in ("demo centerlines", "demo resampled"):
        if "demo CT" in reports and reference in reports:
            cost = reports["demo CT"]["tre_mm"]["mean"] - reports[reference]["tre_mm"]["mean"]
            print(f"landmark error of extracted particles minus {reference}: {cost:+.2f} mm (target <= 0.5 mm)")
    print(f"outputs under {work}")
    return 0


def _demo_cases(folder: Path) -> dict[str, JobInputs]:
    """The three demo cases: the CT pair, its true centerlines, and those resampled on 1 mm voxel grids."""
    demo = _demo_pair(folder)
    for side in ("exhale", "inhale"):
        resampled = voxel_grid_resample(io.read_cloud(demo[f"{side}_centerlines"]), 1.0)
        demo[f"{side}_resampled"] = io.write_cloud(folder / f"{side}_centerlines_1mm.vtk", resampled)
    return {
        "demo CT": JobInputs(moving=demo["exhale_ct"], fixed=demo["inhale_ct"],
                             moving_landmarks=demo["exhale_landmarks"], fixed_landmarks=demo["inhale_landmarks"]),
        "demo centerlines": JobInputs(moving=demo["exhale_centerlines"], fixed=demo["inhale_centerlines"],
                                      moving_landmarks=demo["exhale_landmarks"],
                                      fixed_landmarks=demo["inhale_landmarks"], fixed_image=demo["inhale_ct"],
                                      warp_image=demo["exhale_ct"]),
        "demo resampled": JobInputs(moving=demo["exhale_resampled"], fixed=demo["inhale_resampled"],
                                    moving_landmarks=demo["exhale_landmarks"],
                                    fixed_landmarks=demo["inhale_landmarks"], fixed_image=demo["inhale_ct"]),
    }


if __name__ == "__main__":
    sys.exit(main())
