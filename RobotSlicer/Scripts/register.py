"""Headless registration inside 3D Slicer, the results saved as a scene.

``Slicer --no-main-window --python-script RobotSlicer/Scripts/register.py -- OPTIONS [--mrb scene.mrb]``

OPTIONS are exactly those of ``robotslicer register`` (parsed by :func:`RobotSlicer.Logic.app.cli.build_parser`):
``--moving``, ``--fixed``, ``--out`` and the rest. The registration runs in the module's worker process, as from the
GUI, and writes ``--out`` as the command does; then the fixed and moving clouds (model nodes coloured by radius),
(or CT volumes), the landmarks, the transform (ITK displacement field, "from parent") with the moving cloud or CT
and landmarks under it,
and the transformed moving landmarks are loaded into the scene, saved as a Medical Reality Bundle with ``--mrb``.
Missing Python packages are installed first. Exit code: the command's (0 done, 2 bad input, 1 internal error; 2 with
the Slicer version needed on a Slicer whose Python is older than the library's). This file runs on Python 3.9.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
from pathlib import Path

MODULE_FILE = Path(__file__).resolve().parents[1] / "RobotSlicer.py"


def robotslicer_module():
    """The scripted module: the one Slicer loaded, else ``RobotSlicer.py`` loaded as Slicer loads it."""
    module = sys.modules.get("RobotSlicer")
    if module is None or not hasattr(module, "RobotSlicerLogic"):
        spec = importlib.util.spec_from_file_location("RobotSlicer", MODULE_FILE)
        module = importlib.util.module_from_spec(spec)
        sys.modules["RobotSlicer"] = module
        spec.loader.exec_module(module)
    return module


def _landmarks(args, side: str):
    """``(labels, LPS points)`` of ``--{side}-landmarks``, DIR-Lab voxel indices on their grid; None without."""
    from RobotSlicer.Logic import io

    path = getattr(args, f"{side}_landmarks")
    if not path:
        return None
    image = getattr(args, f"{side}_image")
    grid = (io.dirlab_geometry(args.dirlab_case) if args.dirlab_case
            else io.read_volume_geometry(image, f"--{side}-image") if image else None)
    return io.read_landmarks(path, f"--{side}-landmarks", geometry=grid)


def main(argv: list[str]) -> int:
    """Register, load the results into the scene, save it; returns the exit code."""
    import slicer

    module = robotslicer_module()
    if module.VERSION_PROBLEM:  # Slicer 5.6 / 5.8 (Python 3.9): say which Slicer is needed
        print(f"register.py: error: {module.VERSION_PROBLEM}", file=sys.stderr)
        return 2
    from RobotSlicer.SlicerBridge.parameters import headless_arguments

    try:
        mrb, options = headless_arguments(argv)
    except ValueError as exc:
        print(f"register.py: error: {exc}", file=sys.stderr)
        return 2
    logic = module.RobotSlicerLogic()
    logic.ensureDependencies(confirm=False)
    from RobotSlicer.Logic import io
    from RobotSlicer.Logic.app import cli
    from RobotSlicer.Logic.io.files import full_suffix

    try:
        args = cli.build_parser().parse_args(["register", *options])
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except ValueError as exc:  # the command's own one-line error
        print(f"register.py: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    code, summary = logic.runJob(module.WorkerJob("register", ["register", *options], out, {}))
    if code != 0:
        return code
    p = logic.getParameterNode()
    with tempfile.TemporaryDirectory(dir=slicer.app.temporaryPath) as scratch:
        for side in ("fixed", "moving"):
            path = getattr(args, side)
            if full_suffix(path) in io.CLOUD_SUFFIXES:  # any cloud format, shown through an LPS .vtk copy
                copy = io.write_cloud(Path(scratch) / f"{side}.vtk", io.read_cloud(path, f"--{side}"))
                setattr(p, f"{side}Particles", logic.loadParticles(copy, f"{side} particles"))
            else:  # a CT
                setattr(p, f"{side}Volume", slicer.util.loadVolume(path))
    for side in ("fixed", "moving"):
        landmarks = _landmarks(args, side)
        if landmarks is not None:
            setattr(p, f"{side}Landmarks", logic.landmarksNode(*landmarks, f"{side} landmarks"))
    print(logic.loadRegistration(out, p, summary))
    logic.applyTransform(p)
    if mrb and not slicer.util.saveScene(mrb):
        print(f"register.py: error: --mrb: Slicer could not save the scene as {mrb}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    import slicer

    slicer.util.exit(main(sys.argv[1:]))
