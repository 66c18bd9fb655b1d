"""The RobotSlicer worker process: ``PythonSlicer worker.py COMMAND ARGS`` runs ``robotslicer --log-json COMMAND ARGS``.

The 3D Slicer module starts it (a ``QProcess``) for long work and reads its JSON progress lines on stderr and its
summary JSON on stdout (protocol: :mod:`RobotSlicer.SlicerBridge.process`); the exit code is the command's (0 done,
2 bad input, 1 internal error). It imports the package from the module folder it lives in (``Scripts/..``), whether
that folder is this repository's ``RobotSlicer/`` or an installed extension's ``qt-scripted-modules/``, so it never
picks up another copy and needs nothing on ``sys.path``. The module folder has no ``__init__.py`` (3D Slicer would
take it for a module candidate): the package is made from the folder, as a namespace package is. SIGTERM (Cancel)
makes the command unwind, remove the files it was writing and exit with 143. KeOps prints its messages on stdout,
which carries the summary JSON: they are turned off (``KEOPS_VERBOSE=0``; KeOps failures still raise). On a Python
older than the library's (Slicer 5.6 and 5.8) it reports which Slicer is needed as an error event and exits with 2.

This file runs on Python 3.9 (the version check must be reached there).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

PACKAGE_FOLDER = Path(__file__).resolve().parents[1]


def load_package(folder: Path = PACKAGE_FOLDER):
    """The folder holding ``Logic/`` and ``SlicerBridge/`` as the package ``RobotSlicer`` (no ``__init__.py``: a
    package whose only search location is ``folder``, so no other copy on ``sys.path`` is picked up)."""
    spec = importlib.machinery.ModuleSpec("RobotSlicer", None, is_package=True)
    spec.submodule_search_locations = [str(folder)]
    package = importlib.util.module_from_spec(spec)
    sys.modules["RobotSlicer"] = package
    return package


def refuse_old_python() -> int | None:
    """Exit code 2 with an error event naming the Slicer needed, when this Python is older than the library's."""
    from RobotSlicer.SlicerBridge.dependencies import version_problem

    problem = version_problem()
    if problem is None:
        return None
    print(json.dumps({"time": time.time(), "level": "ERROR", "logger": "robotslicer", "message": problem,
                      "event": "error", "exit_code": 2}), file=sys.stderr, flush=True)
    return 2


if __name__ == "__main__":
    os.environ.setdefault("KEOPS_VERBOSE", "0")
    load_package()
    if refuse_old_python() is not None:
        sys.exit(2)
    # The compiled libraries first, before the command turns SIGTERM into an exception: a Cancel interrupting the
    # first import of one (vtk while the clouds are read, torch ...) leaves it half-initialised and the process
    # crashing (SIGSEGV, no cleanup) instead of unwinding. Until the command runs, SIGTERM ends the worker at once
    # (it has written nothing yet).
    for name in ("torch", "vtk", "SimpleITK"):
        try:
            importlib.import_module(name)
        except ImportError:  # the command reports its missing dependencies itself
            pass
    from RobotSlicer.Logic.app.cli import main

    sys.exit(main(["--log-json", *sys.argv[1:]]))
