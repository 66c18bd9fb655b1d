"""Stand-ins for the parts of 3D Slicer that RobotSlicer.py uses, to run its scene sequences outside Slicer.

Not Slicer: small Python classes that keep the state and the rules the module's code depends on, taken from Slicer's
sources (v5.6 - v5.10):

- MRML nodes (``Node``) with node references (storage node, parent transform), attributes and a modification clock:
  ``GetModifiedSinceRead`` is ``vtkMRMLStorableNode``'s rule (the newest stored time of its storage nodes is older than
  its storable content; no storage node: stored time 0, so modified), which the Save dialog uses to check a node;
- ``slicer.util.loadModel`` / ``loadTransform`` as Slicer's readers leave a node: a storage node holding the file name,
  stored after the content (unmodified); the content kept in memory (the model's real vtkPolyData);
- ``vtkSlicerTransformLogic.hardenTransform`` bakes the parent transform in (counted) and removes it;
- ``qt.QProcess`` over ``subprocess.Popen``: ``start``, ``processId``, ``terminate`` (SIGTERM to that one process),
  ``kill``, ``waitForFinished`` (emits ``readyReadStandardError()`` and ``finished(int,QProcess::ExitStatus)``),
  ``errorOccurred(QProcess::ProcessError)`` with ``FailedToStart`` (and no ``finished``) when the program cannot run,
  PythonQt's ``connect`` / ``disconnect`` of a signal signature to a callable, ``deleteLater``;
- the GUI widgets as attribute holders (PythonQt exposes Qt properties as attributes).

:func:`install` puts ``slicer``, ``slicer.util`` ... and ``qt`` into ``sys.modules`` (vtk is the real one).
"""

# ruff: noqa: N802 (Slicer's and Qt's API names are camelCase)

from __future__ import annotations

import contextlib
import itertools
import subprocess
import sys
import tempfile
import threading
import types
import unittest
from pathlib import Path

import numpy as np

_clock = itertools.count(1)  # vtkTimeStamp: one global modification clock


# ------------------------------------------------------------------------------------------------ MRML
class Node:
    """A MRML node: storable (storage node reference), transformable (parent transform reference), markups or
    transform content as plain Python state."""

    def __init__(self, cls: str, name: str = "") -> None:
        self.cls, self.name, self.id, self.scene = cls, name, None, None
        self.attributes: dict[str, str] = {}
        self.storage_id = None
        self.transform_id = None
        self.storable_time = next(_clock)
        self.stored_time = 0  # a storage node's: when the file was read or written
        self.file_name = None  # a storage node's
        self.points = np.zeros((0, 3))
        self.labels: list[str] = []
        self.polydata = None
        self.display = None
        self.transform_from_parent = None
        self.hardened: list[str] = []  # IDs of the transforms hardened into this node, in order

    def GetID(self):
        return self.id

    def GetName(self):
        return self.name

    def SetName(self, name):
        self.name = name

    def GetClassName(self):
        return self.cls

    def IsA(self, cls):
        return cls == self.cls

    def GetAttribute(self, name):
        return self.attributes.get(name)

    def SetAttribute(self, name, value):
        self.attributes[name] = value

    # storable
    def GetStorageNode(self):
        return self.scene.GetNodeByID(self.storage_id) if self.storage_id and self.scene else None

    def SetAndObserveStorageNodeID(self, node_id):
        self.storage_id = node_id

    def StorableModified(self):
        self.storable_time = next(_clock)

    def GetModifiedSinceRead(self):
        storage = self.GetStorageNode()
        return (storage.stored_time if storage else 0) < self.storable_time

    # transformable
    def SetAndObserveTransformNodeID(self, node_id):
        self.transform_id = node_id

    def GetTransformNodeID(self):
        return self.transform_id

    def GetParentTransformNode(self):
        return self.scene.GetNodeByID(self.transform_id) if self.transform_id and self.scene else None

    # transform
    def GetTransformFromParent(self):
        return self.transform_from_parent

    # model
    def GetPolyData(self):
        return self.polydata

    def GetDisplayNode(self):
        return self.display

    # markups
    def GetNumberOfControlPoints(self):
        return len(self.points)

    def GetNthControlPointLabel(self, i):
        return self.labels[i]

    def SetNthControlPointLabel(self, i, label):
        self.labels[i] = label


class DisplayNode:
    def __getattr__(self, name):  # SetActiveScalar, SetPointSize, ...: accepted, recorded
        return lambda *args: self.__dict__.setdefault("calls", []).append((name, args))


class GridTransform:
    """vtkOrientedGridTransform: only its interpolation mode (Slicer's ITK reader sets it to cubic)."""

    def __init__(self) -> None:
        self.interpolation = "cubic"

    def SetInterpolationModeToLinear(self):
        self.interpolation = "linear"

    def SetInterpolationModeToCubic(self):
        self.interpolation = "cubic"

    def Modified(self):
        pass


class Scene:
    StartCloseEvent, EndCloseEvent = "StartCloseEvent", "EndCloseEvent"

    def __init__(self) -> None:
        self.nodes: dict[str, Node] = {}
        self._ids = itertools.count(1)

    def AddNode(self, node):
        node.id, node.scene = f"{node.cls}{next(self._ids)}", self
        self.nodes[node.id] = node
        return node

    def AddNewNodeByClass(self, cls, name=""):
        return self.AddNode(Node(cls, name))

    def RemoveNode(self, node):
        self.nodes.pop(node.GetID(), None)
        node.scene = None

    def GetNodeByID(self, node_id):
        return self.nodes.get(node_id)

    def GenerateUniqueName(self, name):
        return name

    def Clear(self):
        self.nodes.clear()


# ------------------------------------------------------------------------------------------------ slicer.util
def _read(scene: Scene, cls: str, path: str) -> Node:
    """A node as Slicer's readers leave it: content set, then a storage node naming the file, stored after."""
    node = scene.AddNewNodeByClass(cls, Path(path).name.split(".")[0])
    storage = scene.AddNewNodeByClass(cls.replace("Node", "StorageNode"))
    storage.file_name = str(path)
    node.SetAndObserveStorageNodeID(storage.GetID())
    storage.stored_time = next(_clock)
    return node


class Util(types.ModuleType):
    def __init__(self, scene: Scene) -> None:
        super().__init__("slicer.util")
        self.scene = scene
        self.errors: list[str] = []
        self.VTKObservationMixin = VTKObservationMixin

    def loadModel(self, path):
        import vtk

        reader = vtk.vtkPolyDataReader()
        reader.SetFileName(str(path))
        reader.Update()
        node = _read(self.scene, "vtkMRMLModelNode", path)
        node.polydata, node.display = reader.GetOutput(), DisplayNode()
        return node

    def loadTransform(self, path):
        if not Path(path).is_file():
            raise RuntimeError(f"no such file {path}")
        node = _read(self.scene, "vtkMRMLGridTransformNode", path)
        node.transform_from_parent = GridTransform()
        return node

    def updateMarkupsControlPointsFromArray(self, node, array):
        node.points = np.array(array, dtype=float)
        node.labels = [""] * len(node.points)
        node.StorableModified()

    def arrayFromMarkupsControlPoints(self, node, world=False):
        return np.array(node.points)

    def arrayFromModelPoints(self, node):
        from vtk.util.numpy_support import vtk_to_numpy

        return vtk_to_numpy(node.polydata.GetPoints().GetData())

    def arrayFromModelPointData(self, node, name):
        from vtk.util.numpy_support import vtk_to_numpy

        return vtk_to_numpy(node.polydata.GetPointData().GetArray(name))

    def errorDisplay(self, text, **kwargs):
        self.errors.append(text)

    def confirmOkCancelDisplay(self, text, **kwargs):
        return True

    def mainWindow(self):
        return None

    def saveNode(self, node, path):
        Path(path).write_bytes(b"saved")
        return True

    @contextlib.contextmanager
    def tryWithErrorDisplay(self, message, waitCursor=False):
        try:
            yield
        except Exception as exc:
            self.errors.append(f"{message} {exc}")


class VTKObservationMixin:
    def __init__(self) -> None:
        self.observations = []

    def addObserver(self, obj, event, callback):
        self.observations.append((obj, event, callback))

    def removeObserver(self, obj, event, callback):
        with contextlib.suppress(ValueError):
            self.observations.remove((obj, event, callback))

    def removeObservers(self):
        self.observations = []


class TransformLogic:
    def hardenTransform(self, node):
        node.hardened.append(node.transform_id)
        node.transform_id = None
        node.StorableModified()


# ------------------------------------------------------------------------------------------------ qt
class _Bytes:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def data(self):
        return self._data


class QProcess:
    """QProcess over subprocess.Popen; signals are emitted from waitForFinished (Qt does so too)."""

    SeparateChannels = 0
    NormalExit, CrashExit = 0, 1
    FailedToStart, Crashed = 0, 1
    instances: list[QProcess] = []

    def __init__(self) -> None:
        self.slots: dict[str, list] = {}
        self.popen = None
        self.deleted = False
        self.ended = False
        self._buffers = {"out": bytearray(), "err": bytearray()}
        self._lock = threading.Lock()
        self._readers: list[threading.Thread] = []
        self._error = ""
        QProcess.instances.append(self)

    def setProcessChannelMode(self, mode):
        pass

    def connect(self, signal, slot):
        self.slots.setdefault(signal, []).append(slot)

    def disconnect(self, signal, slot):
        self.slots[signal].remove(slot)

    def emit(self, signal, *args):
        for slot in list(self.slots.get(signal, [])):
            slot(*args)

    def _read(self, stream, key):
        for chunk in iter(lambda: stream.read1(65536), b""):
            with self._lock:
                self._buffers[key] += chunk

    def start(self, program, arguments):
        try:
            self.popen = subprocess.Popen([program, *arguments], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as exc:
            self._error = str(exc)
            self.emit("errorOccurred(QProcess::ProcessError)", QProcess.FailedToStart)
            return
        self._readers = [threading.Thread(target=self._read, args=(s, k), daemon=True)
                         for s, k in ((self.popen.stdout, "out"), (self.popen.stderr, "err"))]
        for reader in self._readers:
            reader.start()

    def processId(self):
        return self.popen.pid if self.popen is not None and not self.ended else 0

    def errorString(self):
        return self._error

    def terminate(self):
        if self.popen is not None and self.popen.poll() is None:
            self.popen.terminate()

    def kill(self):
        if self.popen is not None and self.popen.poll() is None:
            self.popen.kill()

    def _take(self, key):
        with self._lock:
            data = bytes(self._buffers[key])
            self._buffers[key].clear()
        return _Bytes(data)

    def readAllStandardError(self):
        return self._take("err")

    def readAllStandardOutput(self):
        return self._take("out")

    def waitForFinished(self, msecs=30000):
        if self.popen is None or self.ended:
            threading.Event().wait(msecs / 1000)  # Qt returns at once; waiting keeps a polling loop from spinning
            return False
        try:
            self.popen.wait(msecs / 1000)
        except subprocess.TimeoutExpired:
            if self._buffers["err"]:
                self.emit("readyReadStandardError()")
            return False
        for reader in self._readers:
            reader.join()
        self.ended = True
        code = self.popen.returncode
        self.emit("readyReadStandardError()")
        self.emit("finished(int,QProcess::ExitStatus)", max(code, 0), QProcess.NormalExit if code >= 0
                  else QProcess.CrashExit)
        return True

    def deleteLater(self):
        self.deleted = True


class Widget:
    """A GUI widget: properties as attributes (PythonQt), plus the few methods the module calls."""

    def __init__(self) -> None:
        self.enabled, self.text, self.value, self.lines = True, "", 0, []

    def connect(self, signal, slot):
        pass

    def clear(self):
        self.lines = []

    def appendPlainText(self, line):
        self.lines.append(line)


class Layout:
    def __init__(self) -> None:
        self.widgets = []

    def addWidget(self, widget):
        self.widgets.append(widget)

    def addStretch(self, stretch=0):
        pass


class QLabel(Widget):
    def __init__(self, text="") -> None:
        super().__init__()
        self.text, self.wordWrap = text, False


# ------------------------------------------------------------------------------------------------ modules
def install(temporary: Path | None = None) -> types.ModuleType:
    """Put the stand-in ``slicer`` (a fresh scene) and ``qt`` modules into ``sys.modules``; returns ``slicer``."""
    scene = Scene()
    slicer = types.ModuleType("slicer")
    slicer.mrmlScene = scene
    slicer.util = Util(scene)
    slicer.app = types.SimpleNamespace(temporaryPath=str(temporary or tempfile.gettempdir()),
                                       processEvents=lambda: None, testingEnabled=lambda: True)
    slicer.vtkSlicerTransformLogic = TransformLogic
    for name in ("vtkMRMLScalarVolumeNode", "vtkMRMLModelNode", "vtkMRMLMarkupsFiducialNode",
                 "vtkMRMLTransformNode"):
        setattr(slicer, name, type(name, (), {}))

    slm = types.ModuleType("slicer.ScriptedLoadableModule")

    class ScriptedLoadableModule:
        def __init__(self, parent):
            self.parent = parent

    class ScriptedLoadableModuleWidget:
        def __init__(self, parent=None):
            self.parent = parent or types.SimpleNamespace(isEntered=True)
            self.layout = Layout()

        def setup(self):
            pass

    class ScriptedLoadableModuleLogic:
        def getParameterNode(self):
            return None

    class ScriptedLoadableModuleTest(unittest.TestCase):
        def delayDisplay(self, message, msec=0):
            self.__dict__.setdefault("messages", []).append(message)

    for cls in (ScriptedLoadableModule, ScriptedLoadableModuleWidget, ScriptedLoadableModuleLogic,
                ScriptedLoadableModuleTest):
        setattr(slm, cls.__name__, cls)

    pnw = types.ModuleType("slicer.parameterNodeWrapper")

    def parameterNodeWrapper(cls):
        fields = dict(cls.__annotations__)

        def init(self, node=None):
            for name in fields:
                setattr(self, name, getattr(cls, name, None))

        return type(cls.__name__, (), {"__init__": init, "__annotations__": fields,
                                       "connectGui": lambda self, ui: "gui", "disconnectGui": lambda self, tag: None})

    pnw.parameterNodeWrapper = parameterNodeWrapper
    pnw.Choice = lambda choices: ("choice", tuple(choices))
    pnw.WithinRange = lambda lo, hi: ("range", lo, hi)
    slicer.ScriptedLoadableModule, slicer.parameterNodeWrapper = slm, pnw

    qt = types.ModuleType("qt")
    qt.QProcess, qt.QLabel = QProcess, QLabel
    qt.QFileDialog = types.SimpleNamespace(getExistingDirectory=lambda *args: "")
    sys.modules.update({"slicer": slicer, "slicer.util": slicer.util, "slicer.ScriptedLoadableModule": slm,
                        "slicer.parameterNodeWrapper": pnw, "qt": qt})
    return slicer


UI_WIDGETS = ("extractButton", "registerButton", "applyButton", "exportButton", "cancelButton", "progressBar",
              "statusLabel", "logTextEdit")


def widget_ui() -> types.SimpleNamespace:
    """The module's ``self.ui``: the widgets its code touches."""
    return types.SimpleNamespace(**{name: Widget() for name in UI_WIDGETS})
