"""``python -m RobotSlicer.Logic.synthetic``: generate a synthetic exhale / inhale CT pair and its picture.

Writes the pair folder of :func:`RobotSlicer.Logic.synthetic.pair.write_breathing_pair` plus ``pair.png``
(MIPs of both CTs with the landmarks). Bad arguments: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..errors import InputError
from .grid import DIRLAB_SIZE, DIRLAB_SPACING, VolumeGrid
from .pair import make_breathing_pair, write_breathing_pair
from .picture import write_pair_picture
from .trees import LungPair


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m RobotSlicer.Logic.synthetic", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, nargs=3, default=DIRLAB_SIZE, metavar=("NX", "NY", "NZ"))
    parser.add_argument("--spacing", type=float, nargs=3, default=DIRLAB_SPACING, metavar=("SX", "SY", "SZ"),
                        help="voxel spacing in mm (default DIR-Lab 0.625 0.625 2.5)")
    parser.add_argument("--scale", type=float, default=1.0, help="lung size factor (1 = adult)")
    parser.add_argument("--mean-displacement", type=float, default=20.0, help="mean lung displacement, mm")
    parser.add_argument("--landmarks", type=int, default=300, help="number of bifurcation landmarks")
    args = parser.parse_args(argv)
    try:
        start = time.perf_counter()
        pair = make_breathing_pair(args.seed, lungs=LungPair.default(args.scale),
                                   grid=VolumeGrid.centered(tuple(args.size), tuple(args.spacing)),
                                   mean_displacement_mm=args.mean_displacement, n_landmarks=args.landmarks,
                                   progress=lambda stage: print(f"{time.perf_counter() - start:6.1f} s  {stage}"))
        paths = write_breathing_pair(args.out, pair)
        picture = write_pair_picture(args.out / "pair.png", pair)
    except (InputError, OSError) as exc:  # bad input; any other exception is a bug (traceback)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    d = pair.info["landmark_displacement_mm"]
    print(f"wrote {len(paths) + 1} files to {args.out} in {time.perf_counter() - start:.1f} s "
          f"({pair.info['tree']['centerline_points']} centerline points, {len(pair.labels)} landmarks, "
          f"mean displacement {d['mean']:.1f} mm); picture: {picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
