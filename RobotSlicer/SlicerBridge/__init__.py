"""The 3D Slicer module's testable parts, importable without Slicer.

- :mod:`.parameters` -- the parameter node's scalar fields and their ``robotslicer`` command-line options;
- :mod:`.process` -- the worker process: its command line and the JSON progress lines it writes on stderr;
- :mod:`.dependencies` -- the library's requirements inside Slicer (``Resources/requirements.txt``), installed on use;
- :mod:`.mrml` -- MRML conventions (RAS world, ``IJKToRAS`` matrices, ``[k, j, i]`` arrays) to the library's
  (LPS, :class:`~RobotSlicer.Logic.io.ImageGeometry`).

:mod:`.parameters`, :mod:`.process` and :mod:`.dependencies` need only the standard library, so the module's GUI
builds before the library's dependencies (torch, pykeops, ...) are installed into Slicer; :mod:`.mrml` imports the
library.
"""
