"""``make demo``: register the shared synthetic lung vessel pair and print the error before / after.

The pair (``shared/data/synthetic_vessel_pair``) is a real lung vessel tree and a synthetic deformation of it, with
point i of the target corresponding to point i of the source. Its files are in the RobOT authors' normalised units
(1 unit = 100 mm; radius about ``weights * 30000`` mm): the demo converts them to mm clouds with a ``radius`` array,
picks 300 corresponding points as landmarks, and runs ``robotslicer register`` for several methods. The error is
reported on the 300 landmarks (from ``report.json``) and on all points (from the warped cloud).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import cli, io
from .cloud import VesselCloud

MM_PER_UNIT = 100.0
RADIUS_PER_WEIGHT = 30000.0


def load_synthetic_pair(folder: Path) -> tuple[VesselCloud, VesselCloud]:
    """The shared source / target clouds in mm (LPS), with ``radius`` in mm from the authors' ``weights``."""
    clouds = []
    for name in ("synth_source.vtk", "synth_target.vtk"):
        raw = io.read_cloud(folder / name, name)
        radius = None if raw.weights is None else raw.weights * RADIUS_PER_WEIGHT
        clouds.append(VesselCloud(raw.points * MM_PER_UNIT, radius=radius))
    return clouds[0], clouds[1]


def prepare_inputs(shared: Path, work: Path, n_landmarks: int = 300, seed: int = 0) -> dict[str, Path]:
    """Write the demo inputs (mm clouds and corresponding landmark csv files) into ``work``."""
    source, target = load_synthetic_pair(shared / "data" / "synthetic_vessel_pair")
    idx = np.sort(np.random.default_rng(seed).choice(len(source), size=n_landmarks, replace=False))
    labels = [f"P{i}" for i in idx]
    paths = {"moving": work / "exhale_vessels.vtk", "fixed": work / "inhale_vessels.vtk",
             "moving_landmarks": work / "exhale_landmarks.csv", "fixed_landmarks": work / "inhale_landmarks.csv"}
    io.write_cloud(paths["moving"], source)
    io.write_cloud(paths["fixed"], target)
    io.write_landmarks(paths["moving_landmarks"], labels, source.points[idx])
    io.write_landmarks(paths["fixed_landmarks"], labels, target.points[idx])
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="robotslicer-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, required=True, help="the shared/ folder beside the checkout")
    parser.add_argument("--out", type=Path, default=Path("demo_output"))
    parser.add_argument("--max-points", type=int, default=2000, help="points per cloud used for matching")
    parser.add_argument("--methods", nargs="+", default=["nn", "robot-affine", "srobot-spline"])
    args = parser.parse_args(argv)

    paths = prepare_inputs(args.shared, args.out / "inputs")
    target = io.read_cloud(paths["fixed"]).points
    rows = []
    for method in args.methods:
        out = args.out / method
        code = cli.main(["register", "--method", method, "--out", str(out), "--max-points", str(args.max_points)]
                        + [f"--{k.replace('_', '-')}={v}" for k, v in paths.items()])
        if code != 0:
            return code
        report = json.loads((out / "report.json").read_text())
        warped = io.read_cloud(out / "moving_points_warped.vtk").points
        all_err = float(np.linalg.norm(warped - target, axis=1).mean())
        rows.append((method, report["initial_tre_mm"]["mean"], report["tre_mm"]["mean"], all_err,
                     report["timings_s"]["total"]))
    initial_all = float(np.linalg.norm(io.read_cloud(paths["moving"]).points - target, axis=1).mean())
    print(f"\nSynthetic lung vessel pair: {len(target)} points, mean displacement {initial_all:.2f} mm")
    print(f"{'method':<16}{'landmarks before':>18}{'after':>10}{'all points after':>18}{'time s':>9}")
    for method, before, after, all_err, secs in rows:
        print(f"{method:<16}{before:>18.2f}{after:>10.2f}{all_err:>18.2f}{secs:>9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
