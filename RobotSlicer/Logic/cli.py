"""The ``robotslicer`` command.

``robotslicer register --moving M --fixed F [--moving-landmarks LM] [--fixed-landmarks LF] [--method NAME] --out DIR``

``robotslicer evaluate --moving-landmarks A --fixed-landmarks B [--dirlab-case copdN] [--snap-to-voxel]``

``robotslicer extract CT [--mask M] --out particles.vtk [--spacing MM | --count N] [--cache-dir DIR | --no-cache]``

Clouds in mm: ``.vtk``/``.vtp`` polydata (a ``radius`` or ``weights`` point array, or Chest Imaging Platform particles),
``.csv``, ``.npz``. Landmarks: ``.csv``, ``.fcsv``, ``.mrk.json`` or DIR-Lab ``.txt`` voxel indices, which need the
image they index: ``--dirlab-case copdN`` or ``--moving-image`` / ``--fixed-image`` (any volume SimpleITK reads).
``register`` writes ``DIR/moving_points_warped.vtk``, the warped moving landmarks as
``DIR/moving_landmarks_warped.{csv,fcsv,mrk.json}`` (LPS), ``DIR/transform.h5`` (ITK displacement field,
resampling convention, on the ``--fixed-image`` grid or, without one, on the clouds' bounding box, at
``--field-spacing`` mm), ``DIR/moving_image_warped.nrrd`` when ``--warp-image`` is given, and ``DIR/report.json``
(with a ``quality`` object for the spline and LDDMM methods); ``evaluate`` prints the TRE as JSON; ``extract`` writes
the vessel particles of a CT (LPS, mm; ``radius``, ``hevec0``, ``val``, ...). Bad input: one
line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from . import io
from .evaluation import snap_to_voxel, tre_stats
from .pipeline import METHODS, RegistrationOptions, register, warp_cloud
from .transfer import bounding_geometry, displacement_field, quality, resampled_geometry, warp_volume

WARPED_LANDMARK_SUFFIXES = (".csv", ".fcsv", ".mrk.json")
#: Methods whose report carries the ``quality`` object (Jacobian, folds, inverse consistency).
SMOOTH_METHODS = ("srobot-spline", "srobot-lddmm")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints usage too by default)
        raise SystemExit(_fail(message))


def _fail(message: str) -> int:
    print(f"robotslicer: error: {message}", file=sys.stderr)
    return 2


def _reach(text: str) -> float | None:
    if text.lower() in ("none", "inf", "balanced"):
        return None
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number or 'inf', got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="robotslicer", description="Lung vessel-tree registration with robust optimal transport.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    reg = sub.add_parser("register", help="register a moving (exhale) cloud onto a fixed (inhale) cloud")
    reg.add_argument("--moving", required=True, help="moving (exhale) vessel cloud, mm")
    reg.add_argument("--fixed", required=True, help="fixed (inhale) vessel cloud, mm")
    reg.add_argument("--moving-landmarks", help="moving landmarks (.csv, .fcsv, .mrk.json, DIR-Lab .txt)")
    reg.add_argument("--fixed-landmarks", help="fixed landmarks, row i corresponding to moving row i")
    _geometry_arguments(reg)
    reg.add_argument("--method", default="srobot-spline", choices=METHODS)
    reg.add_argument("--out", required=True, help="output folder")
    reg.add_argument("--blur", type=float, default=None,
                     help="RobOT blur sigma, mm (default: the mean sampling distance of the moving cloud, >= 1 mm)")
    reg.add_argument("--reach", type=_reach, default=None, help="RobOT reach tau, mm, or 'inf' (default: balanced)")
    reg.add_argument("--backend", default="auto", choices=("auto", "tensorized", "online", "multiscale", "sparse"))
    reg.add_argument("--max-points", type=int, default=None, help="match on at most this many points per cloud")
    reg.add_argument("--seed", type=int, default=0, help="seed of the point subsampling")
    reg.add_argument("--field-spacing", type=float, default=4.0,
                     help="spacing (mm) of the displacement field written as transform.h5 (default 4)")
    reg.add_argument("--quality-spacing", type=float, default=8.0,
                     help="spacing (mm) of the moving-space grid of the quality report (default 8)")
    reg.add_argument("--smoothing-passes", type=int, default=0,
                     help="vessel-preserving RobOT + anisotropic spline post-processing passes (paper: 2)")
    reg.add_argument("--warp-image", help="moving (exhale) CT to resample onto the fixed grid through the transform")
    ev = sub.add_parser("evaluate", help="target registration error between two landmark files")
    ev.add_argument("--moving-landmarks", required=True, help="moving (for example warped exhale) landmarks")
    ev.add_argument("--fixed-landmarks", required=True, help="fixed landmarks, row i corresponding to moving row i")
    _geometry_arguments(ev)
    ev.add_argument("--snap-to-voxel", action="store_true",
                    help="round the moving landmarks to the nearest voxel centre of the fixed image (DIR-Lab)")
    _extract_arguments(sub.add_parser("extract", help="vessel particles of a chest CT (HU)"))
    return parser


def _extract_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("ct", help="chest CT volume in HU (.nrrd, .nii, .mha, DICOM folder ...)")
    parser.add_argument("--mask", help="lung mask on the CT grid (non-zero inside); segmented when absent")
    parser.add_argument("--out", required=True, help="output cloud (.vtk, .vtp, .csv, .npz), LPS mm")
    target = parser.add_mutually_exclusive_group()
    target.add_argument("--spacing", type=float, default=None, help="particle spacing, mm (default 1)")
    target.add_argument("--count", type=int, default=None, help="about this many particles instead")
    cache = parser.add_mutually_exclusive_group()
    cache.add_argument("--cache-dir", default=None, help="cache folder (default ~/.cache/robotslicer/particles)")
    cache.add_argument("--no-cache", action="store_true", help="always extract, store nothing")


def _extract(args: argparse.Namespace) -> int:
    from .particles import DEFAULT_CACHE, ParticleParameters, extract_particles

    if args.spacing is not None and not (math.isfinite(args.spacing) and args.spacing > 0):
        return _fail(f"--spacing: must be a positive number, got {args.spacing}")
    if args.count is not None and args.count < 1:
        return _fail(f"--count: must be >= 1, got {args.count}")
    if Path(args.out).suffix.lower() not in io.CLOUD_SUFFIXES:
        return _fail(f"--out: expected one of {io.CLOUD_SUFFIXES}, got {args.out!r}")
    ct = io.read_volume(args.ct, "ct")
    mask = io.read_volume(args.mask, "--mask") if args.mask else None
    parameters = ParticleParameters(spacing_mm=None if args.count else (args.spacing or 1.0), count=args.count)
    cache = None if args.no_cache else (args.cache_dir or DEFAULT_CACHE)
    cloud = extract_particles(ct, mask, parameters, cache_dir=cache, progress=logging.getLogger("robotslicer").info)
    if len(cloud) == 0:
        raise ValueError(f"ct: no vessel found in {args.ct}; nothing written")
    io.write_cloud(args.out, cloud)
    print(json.dumps({"particles": len(cloud), "out": str(args.out), "coordinate_system": "LPS", "units": "mm"}))
    return 0


def _geometry_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dirlab-case", choices=tuple(io.DIRLAB_COPD),
                        help="DIR-Lab COPD case whose voxel grid .txt landmarks index (both files)")
    parser.add_argument("--moving-image", help="volume the moving .txt landmarks index (geometry only)")
    parser.add_argument("--fixed-image", help="volume the fixed .txt landmarks index (geometry only)")


def _geometries(args: argparse.Namespace) -> tuple[io.ImageGeometry | None, io.ImageGeometry | None]:
    """The image grids of the moving and fixed landmarks: the DIR-Lab case, else each given image."""
    if args.dirlab_case and (args.moving_image or args.fixed_image):
        raise ValueError("--dirlab-case: give either a DIR-Lab case or --moving-image/--fixed-image, not both")
    if args.dirlab_case:
        grid = io.dirlab_geometry(args.dirlab_case)
        return grid, grid
    moving = io.read_volume_geometry(args.moving_image, "--moving-image") if args.moving_image else None
    fixed = io.read_volume_geometry(args.fixed_image, "--fixed-image") if args.fixed_image else None
    return moving, fixed


def _landmark_pair(args: argparse.Namespace, required: bool) -> tuple[io.ImageGeometry | None, tuple | None,
                                                                        tuple | None]:
    """Read --moving-landmarks / --fixed-landmarks (with their image grids) and check that their rows pair up."""
    moving_grid, fixed_grid = _geometries(args)
    lm_moving = lm_fixed = None
    if args.moving_landmarks or required:
        lm_moving = io.read_landmarks(args.moving_landmarks, "--moving-landmarks", geometry=moving_grid)
    if args.fixed_landmarks or required:
        lm_fixed = io.read_landmarks(args.fixed_landmarks, "--fixed-landmarks", geometry=fixed_grid)
    if lm_moving is not None and lm_fixed is not None and len(lm_moving[0]) != len(lm_fixed[0]):
        raise ValueError(f"--fixed-landmarks: {len(lm_fixed[0])} landmarks, but --moving-landmarks has "
                         f"{len(lm_moving[0])}; rows must correspond")
    return fixed_grid, lm_moving, lm_fixed


def _register(args: argparse.Namespace) -> int:
    if args.blur is not None and (args.blur <= 0 or not math.isfinite(args.blur)):
        return _fail(f"--blur: must be a positive number, got {args.blur}")
    if args.max_points is not None and args.max_points < 1:
        return _fail(f"--max-points: must be >= 1, got {args.max_points}")
    if not (math.isfinite(args.field_spacing) and args.field_spacing > 0):
        return _fail(f"--field-spacing: must be a positive number of mm, got {args.field_spacing}")
    if not (math.isfinite(args.quality_spacing) and args.quality_spacing > 0):
        return _fail(f"--quality-spacing: must be a positive number of mm, got {args.quality_spacing}")
    if args.smoothing_passes < 0:
        return _fail(f"--smoothing-passes: must be >= 0, got {args.smoothing_passes}")
    moving = io.read_cloud(args.moving, "--moving")
    fixed = io.read_cloud(args.fixed, "--fixed")
    fixed_grid, lm_moving, lm_fixed = _landmark_pair(args, required=False)
    moving_image = io.read_volume(args.warp_image, "--warp-image") if args.warp_image else None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _fail(f"--out: {out} exists and is not a folder")

    options = RegistrationOptions(blur=args.blur, reach=args.reach, backend=args.backend,
                                  max_points=args.max_points, seed=args.seed,
                                  smoothing_passes=args.smoothing_passes)
    result = register(moving, fixed, args.method, options, progress=logging.getLogger("robotslicer").info)

    report: dict = {
        "method": args.method, "coordinate_system": "LPS", "units": "mm",
        "n_moving": len(moving), "n_fixed": len(fixed),
        "parameters": result.options.describe(), "transform": result.transform.parameters(),
        "matchings": result.matchings, "timings_s": result.timings_s,
    }
    warped_cloud = warp_cloud(result.transform, moving)
    io.write_cloud(out / "moving_points_warped.vtk", warped_cloud)
    if lm_moving is not None:
        warped = np.asarray(result.transform.transform_points(lm_moving[1]))
        for suffix in WARPED_LANDMARK_SUFFIXES:
            io.write_landmarks(out / f"moving_landmarks_warped{suffix}", lm_moving[0], warped)
        if lm_fixed is not None:
            report["initial_tre_mm"] = tre_stats(lm_moving[1], lm_fixed[1])
            report["tre_mm"] = tre_stats(warped, lm_fixed[1])
    report.update(_transfer(args, result.transform, moving.points, np.concatenate([fixed.points, warped_cloud.points]),
                            fixed_grid, moving_image, out))
    with io.atomic_output(out / "report.json") as tmp:
        tmp.write_text(json.dumps(report, indent=2))
    print(json.dumps({k: report[k] for k in ("method", "n_moving", "n_fixed", "timings_s")
                      + (("initial_tre_mm", "tre_mm") if "tre_mm" in report else ())}, indent=2))
    return 0


def _transfer(args: argparse.Namespace, transform, moving: np.ndarray, fixed_space: np.ndarray,
              fixed_grid: io.ImageGeometry | None, moving_image: io.Volume | None, out: Path) -> dict:
    """Write transform.h5 (and the warped moving CT); return the report's field, image and quality entries.

    ``moving``: the moving cloud (mm); ``fixed_space``: the fixed and warped moving points, bounding the field grid
    when there is no fixed image."""
    if fixed_grid is not None:
        grid = resampled_geometry(fixed_grid, args.field_spacing)
        where = "fixed image extent"
    else:
        grid = bounding_geometry(fixed_space, args.field_spacing)
        where = "bounding box of the fixed and warped moving clouds + 10 mm"
    field = displacement_field(transform, grid)
    io.write_transform(out / "transform.h5", field)
    entries: dict = {"displacement_field": {"file": "transform.h5", "grid": where, **field.parameters()}}
    if moving_image is not None:
        warped = warp_volume(moving_image, field, fixed_grid or grid)
        io.write_volume(out / "moving_image_warped.nrrd", warped)
        entries["moving_image_warped"] = "moving_image_warped.nrrd"
    if args.method in SMOOTH_METHODS:
        entries["quality"] = {"region": "bounding box of the moving cloud",
                              **quality(transform, moving, args.quality_spacing)}
    return entries


def _evaluate(args: argparse.Namespace) -> int:
    fixed_grid, lm_moving, lm_fixed = _landmark_pair(args, required=True)
    moving_points = lm_moving[1]
    if args.snap_to_voxel:
        if fixed_grid is None:
            raise ValueError("--snap-to-voxel: needs the fixed image grid (--dirlab-case or --fixed-image)")
        moving_points = snap_to_voxel(moving_points, fixed_grid)
    print(json.dumps({"n_landmarks": len(lm_fixed[0]), "coordinate_system": "LPS", "units": "mm",
                      "snap_to_voxel": bool(args.snap_to_voxel), "tre_mm": tre_stats(moving_points, lm_fixed[1])},
                     indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``robotslicer`` console script; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    try:
        commands = {"evaluate": _evaluate, "register": _register, "extract": _extract}
        return commands[args.command](args)
    except (ValueError, FileNotFoundError, OSError) as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


if __name__ == "__main__":
    sys.exit(main())
