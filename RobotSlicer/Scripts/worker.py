"""The RobotSlicer worker process: ``PythonSlicer worker.py COMMAND ARGS`` runs ``robotslicer --log-json COMMAND ARGS``.

The 3D Slicer module starts it (a ``QProcess``) for long work and reads its JSON progress lines on stderr and its
summary JSON on stdout (protocol: :mod:`RobotSlicer.SlicerBridge.process`); the exit code is the command's (0 done,
2 bad input, 1 internal error). It imports the package from the module folder it lives in (``Scripts/..``), whether
that folder is this repository's ``RobotSlicer/`` or an installed extension's ``qt-scripted-modules/``, so it never
picks up another copy and needs nothing on ``sys.path``. SIGTERM (Cancel) makes the command unwind, remove the files
it was writing and exit with 143. KeOps prints its messages on stdout, which carries the summary JSON: they are
turned off (``KEOPS_VERBOSE=0``; KeOps failures still raise).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

PACKAGE_FOLDER = Path(__file__).resolve().parents[1]


def load_package(folder: Path = PACKAGE_FOLDER):
    """Import the folder holding ``__init__.py`` and ``Logic/`` as the package ``RobotSlicer``."""
    spec = importlib.util.spec_from_file_location("RobotSlicer", folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["RobotSlicer"] = package
    spec.loader.exec_module(package)
    return package


if __name__ == "__main__":
    os.environ.setdefault("KEOPS_VERBOSE", "0")
    load_package()
    from RobotSlicer.Logic.cli import main

    sys.exit(main(["--log-json", *sys.argv[1:]]))
