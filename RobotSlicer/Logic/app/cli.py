"""The ``robotslicer`` command.

``robotslicer register --moving EXHALE --fixed INHALE [--moving-landmarks M] [--fixed-landmarks F] [--method NAME]
--out DIR``: two CT volumes (vessel particles are extracted first, cached by content) or two vessel clouds; writes
the outputs of :mod:`RobotSlicer.Logic.app.job` into DIR.

``robotslicer batch MANIFEST.csv --out DIR [--scheduler ADDRESS]``: many pairs (:mod:`RobotSlicer.Logic.app.batch`).

``robotslicer extract CT [--mask M] --out particles.vtk``: the vessel particles of a chest CT (LPS, mm).

``robotslicer evaluate --moving-landmarks A --fixed-landmarks B [--dirlab-case copdN] [--snap-to-voxel]``: the TRE
of two landmark files; ``robotslicer evaluate --dirlab-folder F [--results R]``: the DIR-Lab COPD table.

``robotslicer demo [--out DIR]``: a synthetic exhale / inhale CT pair with landmarks, registered end to end.

``robotslicer train [--network cpu|gpu] --out DIR [--resume] [--export FILE]``: train the D-RobOT network on
synthetic pairs (:mod:`RobotSlicer.Logic.drobot.training`).

Parameters come from a preset (``--preset lung``), a JSON/YAML file (``--config``), then flags (``--blur``,
``--param registration.lddmm.iterations=50``, ...): :mod:`RobotSlicer.Logic.app.config`. Every command takes
``--quiet``, ``--verbose``, ``--log-json`` (JSON lines on stderr, :mod:`RobotSlicer.Logic.progress`), ``--device``,
``--threads`` and ``--seed``. Exit codes: 0 done; 2 bad input (the library's
:class:`~RobotSlicer.Logic.errors.InputError`, an argument argparse refuses, a file that cannot be read or written:
one line on stderr naming the problem and the flag, nothing written); 1 any other exception, an internal error
(traceback in the log); 130 / 143 interrupted (nothing written).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import signal
import sys
import threading
import traceback
from pathlib import Path

from .. import io
from ..errors import InputError, leading_name
from ..outputs.evaluation import dirlab_table, snap_to_voxel, tre_stats
from ..progress import LOGGER, logging_to_stderr
from ..registration.pipeline import BACKENDS
from .config import JOB_METHODS, PRESETS, build_config, parse_assignment, read_config_file

#: Register flags that are shortcuts of nested configuration names.
SHORTCUTS = {
    "method": "method", "blur": "registration.blur", "reach": "registration.reach",
    "backend": "registration.backend", "max_points": "registration.max_points", "seed": "registration.seed",
    "device": "registration.device", "smoothing_passes": "registration.smoothing_passes",
    "field_spacing": "outputs.field_spacing", "quality_spacing": "outputs.quality_spacing",
    "snap_to_voxel": "outputs.snap_to_voxel", "particle_spacing": "particles.spacing_mm",
    "particle_count": "particles.count",
}


class BadInputError(InputError):
    """A command-line error (exit code 2); its message starts with the flag."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints its usage too by default)
        raise BadInputError(message)


def _reach(text: str) -> float | None:
    if text.lower() in ("none", "inf", "balanced"):
        return None
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number or 'inf', got {text!r}")
    return value


def _common_arguments(parser: argparse.ArgumentParser, top: bool) -> None:
    """The options every command takes, before or after the command name (``SUPPRESS`` keeps the top-level value
    when a subcommand does not repeat it)."""
    default = (lambda value: value) if top else (lambda value: argparse.SUPPRESS)
    parser.add_argument("-v", "--verbose", action="store_true", default=default(False), help="log each step")
    parser.add_argument("-q", "--quiet", action="store_true", default=default(False),
                        help="no progress bars, errors only")
    parser.add_argument("--log-json", action="store_true", default=default(False),
                        help="log JSON lines on stderr (machine-readable progress), no bars")
    parser.add_argument("--threads", type=int, default=default(None), help="CPU threads for torch (default: all)")
    parser.add_argument("--device", default=default(None), help="auto (default), cpu, cuda or cuda:N")
    parser.add_argument("--seed", type=int, default=default(None), help="seed of every random step (default 0)")


def _job_arguments(parser: argparse.ArgumentParser) -> None:
    """Configuration options shared by ``register`` and ``batch``."""
    s = argparse.SUPPRESS
    parser.add_argument("--method", choices=JOB_METHODS, default=s,
                        help="registration method (default auto: the most accurate available)")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="lung", help="parameter preset (default lung)")
    parser.add_argument("--config", help="JSON or YAML file of parameters (the layout of a saved config.json)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="set any parameter, e.g. registration.lddmm.iterations=50 (repeatable)")
    parser.add_argument("--blur", type=float, default=s, help="RobOT blur sigma, mm (default: sampling distance)")
    parser.add_argument("--reach", type=_reach, default=s,
                        help="RobOT reach tau of the pre-alignment, mm, or 'inf' (balanced, the default); the "
                        "refinements use registration.refine_reach and registration.spline_reaches")
    parser.add_argument("--backend", default=s, choices=BACKENDS)
    parser.add_argument("--max-points", type=int, default=s, help="match on at most this many points per cloud")
    parser.add_argument("--smoothing-passes", type=int, default=s,
                        help="vessel-preserving RobOT + anisotropic spline post-processing passes (paper: 2)")
    parser.add_argument("--field-spacing", type=float, default=s, help="spacing of transform.h5, mm (default 4)")
    parser.add_argument("--quality-spacing", type=float, default=s,
                        help="spacing of the quality grid and jacobian.nrrd, mm (default 8)")
    parser.add_argument("--snap-to-voxel", action="store_true", default=s,
                        help="also report the TRE with warped landmarks rounded to fixed voxel centres (DIR-Lab)")
    parser.add_argument("--no-figure", dest="figure", action="store_false", default=s, help="skip report.png")
    target = parser.add_mutually_exclusive_group()
    target.add_argument("--particle-spacing", type=float, default=s, help="particle spacing for CT inputs, mm")
    target.add_argument("--particle-count", type=int, default=s, help="about this many particles per CT instead")


def _geometry_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dirlab-case", choices=tuple(io.DIRLAB_COPD),
                        help="DIR-Lab COPD case whose voxel grid .txt landmarks index (both files)")
    parser.add_argument("--moving-image", help="volume the moving .txt landmarks index (geometry only)")
    parser.add_argument("--fixed-image", help="volume the fixed .txt landmarks index; also the field's grid")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser of every command (also used by the Slicer module's headless script). Given the
    command line ``argv``, the ``train`` command's own options (which import the training code, its synthetic
    pairs and their scipy modules) are added only when ``argv`` names ``train`` or asks for help: a parser for
    any other command line parses it as the full parser does."""
    parser = _Parser(prog="robotslicer", description="Lung vessel-tree registration with robust optimal transport.")
    _common_arguments(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    reg = sub.add_parser("register", help="register a moving (exhale) CT or cloud onto a fixed (inhale) one")
    reg.add_argument("--moving", required=True, help="moving (exhale) CT volume or vessel cloud")
    reg.add_argument("--fixed", required=True, help="fixed (inhale) CT volume or vessel cloud")
    reg.add_argument("--moving-landmarks", help="moving landmarks (.csv, .fcsv, .mrk.json, DIR-Lab .txt)")
    reg.add_argument("--fixed-landmarks", help="fixed landmarks, row i corresponding to moving row i")
    reg.add_argument("--moving-mask", help="lung mask of the moving CT (segmented when absent)")
    reg.add_argument("--fixed-mask", help="lung mask of the fixed CT (segmented when absent)")
    reg.add_argument("--warp-image", help="with cloud inputs: a moving CT to resample onto the fixed grid")
    _geometry_arguments(reg)
    _job_arguments(reg)
    reg.add_argument("--out", required=True, help="output folder")
    _common_arguments(reg, top=False)

    batch = sub.add_parser("batch", help="register every pair of a manifest (resumable; local or Dask cluster)")
    batch.add_argument("manifest", help="csv with columns id, moving, fixed and optional moving_landmarks, "
                                        "fixed_landmarks, moving_mask, fixed_mask, dirlab_case, method")
    batch.add_argument("--out", required=True, help="output folder (one sub-folder per pair, summary.csv)")
    batch.add_argument("--scheduler", help="address of a Dask distributed scheduler (default: local processes)")
    batch.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count / 2)")
    _job_arguments(batch)
    _common_arguments(batch, top=False)

    ev = sub.add_parser("evaluate", help="target registration error of landmark files, or the DIR-Lab table")
    ev.add_argument("--moving-landmarks", help="moving (for example warped exhale) landmarks")
    ev.add_argument("--fixed-landmarks", help="fixed landmarks, row i corresponding to moving row i")
    _geometry_arguments(ev)
    ev.add_argument("--snap-to-voxel", action="store_true",
                    help="round the moving landmarks to the nearest voxel centre of the fixed image (DIR-Lab)")
    ev.add_argument("--dirlab-folder", help="folder of DIR-Lab copdN_300_{eBH,iBH}_xyz_r1.txt files: print the table")
    ev.add_argument("--results", help="with --dirlab-folder: folder of register outputs, one copdN/ per case")
    _common_arguments(ev, top=False)

    ex = sub.add_parser("extract", help="vessel particles of a chest CT (HU)")
    ex.add_argument("ct", help="chest CT volume in HU (.nrrd, .nii, .mha, DICOM folder ...)")
    ex.add_argument("--mask", help="lung mask on the CT grid (non-zero inside); segmented when absent")
    ex.add_argument("--out", required=True, help="output cloud (.vtk, .vtp, .csv, .npz), LPS mm")
    target = ex.add_mutually_exclusive_group()
    target.add_argument("--spacing", type=float, default=None, help="particle spacing, mm (default 1)")
    target.add_argument("--count", type=int, default=None, help="about this many particles instead")
    cache = ex.add_mutually_exclusive_group()
    cache.add_argument("--cache-dir", default=None, help="cache folder (default ~/.cache/robotslicer/particles)")
    cache.add_argument("--no-cache", action="store_true", help="always extract, store nothing")
    _common_arguments(ex, top=False)

    demo = sub.add_parser("demo", help="generate a synthetic CT pair with landmarks and register it end to end")
    demo.add_argument("--out", default="demo_output", help="output folder (default demo_output)")
    demo.add_argument("--size", type=int, nargs=3, default=None, metavar=("NX", "NY", "NZ"),
                      help="CT size in voxels (default DIR-Lab 512 512 121)")
    demo.add_argument("--spacing", type=float, nargs=3, default=None, metavar=("SX", "SY", "SZ"),
                      help="voxel spacing, mm (default DIR-Lab 0.625 0.625 2.5)")
    demo.add_argument("--scale", type=float, default=1.0, help="lung size factor (1 = adult)")
    _job_arguments(demo)
    _common_arguments(demo, top=False)

    train = sub.add_parser("train", help="train the D-RobOT network on synthetic pairs (seeded, resumable)")
    if argv is None or {"train", "-h", "--help"} & set(argv):
        from ..drobot.training import add_train_arguments

        add_train_arguments(train)
        _common_arguments(train, top=False)
    return parser


def job_config(args: argparse.Namespace):
    """The :class:`~RobotSlicer.Logic.app.config.JobConfig` of parsed ``register`` / ``batch`` / ``demo`` arguments."""
    layers = [read_config_file(args.config)] if getattr(args, "config", None) else []
    layers += [parse_assignment(text) for text in getattr(args, "param", [])]
    flags: dict = {}
    for dest, name in SHORTCUTS.items():
        if dest in vars(args) and (getattr(args, dest) is not None or dest == "reach"):
            node = flags
            *parents, leaf = name.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = getattr(args, dest)
    if "figure" in vars(args):
        flags.setdefault("outputs", {})["figure"] = args.figure
    if "particle_count" in vars(args):
        flags["particles"]["spacing_mm"] = None
    layers.append(flags)
    return build_config(args.preset, layers)


def _check_numbers(args: argparse.Namespace) -> None:
    for name in ("blur", "field_spacing", "quality_spacing", "particle_spacing"):
        value = getattr(args, name, None)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise BadInputError(f"--{name.replace('_', '-')}: must be a positive number of mm, got {value}")
    for name, least in (("max_points", 1), ("particle_count", 1), ("smoothing_passes", 0), ("threads", 1),
                        ("workers", 1)):
        value = getattr(args, name, None)
        if value is not None and value < least:
            raise BadInputError(f"--{name.replace('_', '-')}: must be >= {least}, got {value}")


def _job_inputs(args: argparse.Namespace):
    from .job import JobInputs

    paths = {name: Path(getattr(args, name)) for name in ("moving", "fixed", "moving_landmarks", "fixed_landmarks",
                                                           "moving_mask", "fixed_mask", "moving_image",
                                                           "fixed_image", "warp_image") if getattr(args, name)}
    return JobInputs(dirlab_case=args.dirlab_case, **paths)


def _reporter(args: argparse.Namespace):
    from ..progress import Reporter

    return Reporter(bars=not (args.quiet or args.log_json))


def _summary(report: dict, out: Path) -> dict:
    keys = ("method", "input_kind", "n_moving", "n_fixed", "timings_s", "initial_tre_mm", "tre_mm",
            "tre_snapped_to_voxel_mm")
    return {"out": str(out), **{k: report[k] for k in keys if k in report}}


def _register(args: argparse.Namespace) -> tuple[int, str]:
    from .job import run_job

    config = job_config(args)
    report = run_job(_job_inputs(args), config, Path(args.out), _reporter(args))
    return 0, json.dumps(_summary(report, Path(args.out)), indent=2)


def _batch(args: argparse.Namespace) -> tuple[int, str]:
    from .batch import read_manifest, run_batch

    config = job_config(args)
    pairs = read_manifest(args.manifest)
    summary = run_batch(pairs, config, Path(args.out), scheduler=args.scheduler, workers=args.workers,
                        reporter=_reporter(args))
    return (0 if all(row["status"] == "done" for row in summary["pairs"]) else 1), json.dumps(summary, indent=2)


def _extract(args: argparse.Namespace) -> tuple[int, str]:
    from ..particles import DEFAULT_CACHE, ParticleParameters, extract_particles

    if args.spacing is not None and not (math.isfinite(args.spacing) and args.spacing > 0):
        raise BadInputError(f"--spacing: must be a positive number, got {args.spacing}")
    if args.count is not None and args.count < 1:
        raise BadInputError(f"--count: must be >= 1, got {args.count}")
    if Path(args.out).suffix.lower() not in io.CLOUD_SUFFIXES:
        raise BadInputError(f"--out: expected one of {io.CLOUD_SUFFIXES}, got {args.out!r}")
    ct = io.read_volume(args.ct, "ct")
    mask = io.read_volume(args.mask, "--mask") if args.mask else None
    parameters = ParticleParameters(spacing_mm=None if args.count else (args.spacing or 1.0), count=args.count)
    cache = None if args.no_cache else (args.cache_dir or DEFAULT_CACHE)
    with _reporter(args).stage("extract") as stage:
        cloud = extract_particles(ct, mask, parameters, cache_dir=cache, progress=stage.message)
    if len(cloud) == 0:
        raise InputError(f"ct: no vessel found in {args.ct}; nothing written")
    io.write_cloud(args.out, cloud)
    return 0, json.dumps({"particles": len(cloud), "out": str(args.out), "coordinate_system": "LPS", "units": "mm"})


def _landmark_pair(args: argparse.Namespace) -> tuple[io.ImageGeometry | None, tuple, tuple]:
    """Read --moving-landmarks / --fixed-landmarks (with their image grids) and check that their rows pair up."""
    from .job import landmark_grids, read_landmark_pair

    if not (args.moving_landmarks and args.fixed_landmarks):
        raise BadInputError("--moving-landmarks, --fixed-landmarks: both are needed (or --dirlab-folder)")
    moving_grid, fixed_grid = landmark_grids(args.dirlab_case, args.moving_image, args.fixed_image)
    lm_moving, lm_fixed = read_landmark_pair(args.moving_landmarks, args.fixed_landmarks, moving_grid, fixed_grid)
    return fixed_grid, lm_moving, lm_fixed


def _evaluate(args: argparse.Namespace) -> tuple[int, str]:
    if args.dirlab_folder:
        table = dirlab_table(Path(args.dirlab_folder), Path(args.results) if args.results else None,
                             snap=args.snap_to_voxel, name="--dirlab-folder")
        print(table["markdown"], file=sys.stderr)
        return 0, json.dumps({k: v for k, v in table.items() if k != "markdown"}, indent=2)
    fixed_grid, lm_moving, lm_fixed = _landmark_pair(args)
    moving_points = lm_moving[1]
    if args.snap_to_voxel:
        if fixed_grid is None:
            raise BadInputError("--snap-to-voxel: needs the fixed image grid (--dirlab-case or --fixed-image)")
        moving_points = snap_to_voxel(moving_points, fixed_grid)
    return 0, json.dumps({"n_landmarks": len(lm_fixed[0]), "coordinate_system": "LPS", "units": "mm",
                          "snap_to_voxel": bool(args.snap_to_voxel), "tre_mm": tre_stats(moving_points, lm_fixed[1])},
                         indent=2)


def _demo(args: argparse.Namespace) -> tuple[int, str]:
    from .demo import run_demo

    return 0, run_demo(Path(args.out), job_config(args), size=args.size, spacing=args.spacing, scale=args.scale,
                       seed=args.seed or 0, reporter=_reporter(args))


def flag_of(parameter: str | None) -> str | None:
    """The flag that sets the library parameter ``parameter`` (:attr:`InputError.parameter`): a flag itself, the
    flag of a configuration name (``registration.blur`` -> ``--blur``, :data:`SHORTCUTS`; names under
    ``config.`` are those of --config / --param), else the configuration name itself; None where there is none."""
    if not parameter:
        return None
    if parameter.startswith("--"):
        return parameter
    if not parameter.startswith("config."):
        return None
    name = parameter.removeprefix("config.")
    flags = {path: "--" + dest.replace("_", "-") for dest, path in SHORTCUTS.items()}
    return flags.get(name, name)


def input_error_line(exc: BaseException) -> str:
    """The one line of a bad-input error: its message's first line, the leading library names replaced by the
    flag (``config.registration: blur: must be ...`` -> ``--blur: must be ...``) where one sets the parameter."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    parameter = getattr(exc, "parameter", None)
    flag = flag_of(parameter)
    if flag is None or flag == parameter:
        return text
    rest, names = text, []
    while (name := leading_name(rest)) is not None and parameter.startswith(".".join([*names, name])):
        names.append(name)
        rest = rest[len(name) + 2:]
        if ".".join(names) == parameter:
            return f"{flag}: {rest}"
    return f"{flag}: {text}"


def _train(args: argparse.Namespace) -> tuple[int, str]:
    from ..drobot.training import run_train_command

    return 0, run_train_command(args, _reporter(args))


#: Each command returns its exit code and its result, printed on stdout.
COMMANDS = {"register": _register, "batch": _batch, "evaluate": _evaluate, "extract": _extract, "demo": _demo,
            "train": _train}


def _interrupted(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def _terminate_unwinds():
    """While a command runs in the main thread, SIGTERM (the Slicer module's Cancel, a cluster killing a job)
    unwinds like Ctrl-C, so that staged outputs are removed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _fail(message: str, code: int, log_json: bool, trace: str | None = None) -> int:
    if log_json:
        extra = {"event": "error", "exit_code": code} | ({"traceback": trace} if trace else {})
        LOGGER.error(message, extra=extra)
    else:
        if trace:
            print(trace, file=sys.stderr, end="")
        print(f"robotslicer: error: {message}", file=sys.stderr)
    return code


def keep_freed_memory() -> bool:
    """Let glibc's allocator keep freed blocks of up to 32 MB for reuse (``M_MMAP_THRESHOLD``) and up to 1 GB of free
    heap (``M_TRIM_THRESHOLD``) instead of returning them to the system: a fit reallocates its grids (MBs each) at
    every step, and each block handed back is page-faulted in afresh by the next step. True when both settings
    were taken (Linux with glibc); elsewhere nothing changes."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-3, 32 << 20)) and bool(libc.mallopt(-1, 1 << 30))  # M_MMAP_ / M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc
        return False


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``robotslicer`` console script; returns the exit code (module docstring).

    The objects of the modules imported so far (torch and the library) live as long as the process: they are moved
    to the collector's permanent generation (``gc.freeze``), so that the run's full collections do not traverse
    them again; freed memory is kept for reuse (:func:`keep_freed_memory`)."""
    gc.freeze()
    keep_freed_memory()
    argv = sys.argv[1:] if argv is None else list(argv)
    log_json = "--log-json" in argv
    with logging_to_stderr(verbose="-v" in argv or "--verbose" in argv, quiet="-q" in argv or "--quiet" in argv,
                           log_json=log_json):
        return _run(argv, log_json)


def _run(argv: list[str], log_json: bool) -> int:
    try:
        args = build_parser(argv).parse_args(argv)
        _check_numbers(args)
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        stdout = sys.stdout
        with _terminate_unwinds(), contextlib.redirect_stdout(sys.stderr):  # libraries' chatter off stdout
            code, result = COMMANDS[args.command](args)
        print(result, file=stdout)
        return code
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    except KeyboardInterrupt as exc:
        code = 143 if "signal" in str(exc) else 130
        return _fail(f"interrupted ({exc or 'Ctrl-C'}); nothing written", code, log_json)
    except (InputError, OSError) as exc:  # bad input: the library's InputError (BadInputError, argparse's errors
        # included), a file that cannot be read or written (FileNotFoundError, PermissionError, ...)
        return _fail(input_error_line(exc), 2, log_json)
    except Exception as exc:  # an internal error, a plain ValueError included: the traceback goes to the log
        return _fail(f"internal error: {type(exc).__name__}: {exc}", 1, log_json, traceback.format_exc())


if __name__ == "__main__":
    sys.exit(main())
