"""The 3D Slicer module outside Slicer: its .ui file, packaging, MRML conversions, worker protocol and imports.

Slicer cannot be installed here. The .ui file is loaded with Qt's own QUiLoader (PySide6, offscreen); RobotSlicer.py is
imported the way Slicer imports it, with minimal stand-ins for the ``slicer`` and ``qt`` modules; the worker script
runs with this Python on a small pair of vessel clouds.
"""

from __future__ import annotations

import ast
import builtins
import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk  # noqa: N813
import slicer_standins  # tests/slicer/ is on sys.path
from scipy.spatial import cKDTree

from RobotSlicer.Logic import io
from RobotSlicer.Logic.app.cli import build_parser
from RobotSlicer.Logic.registration.pipeline import METHODS
from RobotSlicer.SlicerBridge import parameters as bridge
from RobotSlicer.SlicerBridge.dependencies import requirement_names
from RobotSlicer.SlicerBridge.mrml import (
    cloud_from_model,
    geometry_from_ijk_to_ras,
    ijk_to_ras_matrix,
    mrml_from_volume,
    volume_from_mrml,
)
from RobotSlicer.SlicerBridge.process import WorkerProgress, parse_summary, parse_worker_line, worker_command

REPO = Path(__file__).resolve().parents[2]
MODULE = REPO / "RobotSlicer"
MODULE_FILE = MODULE / "RobotSlicer.py"
UI_FILE = MODULE / "Resources" / "UI" / "RobotSlicer.ui"
SLICER_CLASSES = {"qMRMLNodeComboBox", "qMRMLWidget", "ctkCollapsibleButton"}

# Minimal stand-ins for what RobotSlicer.py needs from Slicer at import time (vtk is the real one).
SLICER_STUBS = """
import sys, types
slicer = types.ModuleType("slicer")
def _mrml_class(name):  # MRML node classes: vtkMRMLScalarVolumeNode, ...
    if not name.startswith("vtkMRML"):
        raise AttributeError(name)
    return type(name, (), {})
slicer.__getattr__ = _mrml_class
slm = types.ModuleType("slicer.ScriptedLoadableModule")
for name in ("ScriptedLoadableModule", "ScriptedLoadableModuleWidget", "ScriptedLoadableModuleLogic",
             "ScriptedLoadableModuleTest"):
    setattr(slm, name, type(name, (), {}))
util = types.ModuleType("slicer.util")
util.VTKObservationMixin = type("VTKObservationMixin", (), {})
pnw = types.ModuleType("slicer.parameterNodeWrapper")
pnw.parameterNodeWrapper = lambda cls: cls
pnw.Choice = type("Choice", (), {"__init__": lambda self, choices: setattr(self, "choices", choices)})
pnw.WithinRange = type("WithinRange", (), {"__init__": lambda self, lo, hi: setattr(self, "range", (lo, hi))})
slicer.ScriptedLoadableModule, slicer.util, slicer.parameterNodeWrapper = slm, util, pnw
sys.modules.update({"slicer": slicer, "slicer.ScriptedLoadableModule": slm, "slicer.util": util,
                    "slicer.parameterNodeWrapper": pnw, "qt": types.ModuleType("qt")})
"""

# Slicer's loader: the module folder on sys.path, the file executed as the top-level module named after it.
SLICER_IMPORT = """
import importlib.util
sys.path.insert(0, MODULE_FOLDER)
spec = importlib.util.spec_from_file_location("RobotSlicer", MODULE_FOLDER + "/RobotSlicer.py")
module = importlib.util.module_from_spec(spec)
sys.modules["RobotSlicer"] = module
spec.loader.exec_module(module)
"""


# ------------------------------------------------------------------------------------------------ helpers
def _ui_widgets() -> dict[str, ET.Element]:
    return {w.get("name"): w for w in ET.parse(UI_FILE).getroot().iter("widget")}


def _ui_property(widget: ET.Element, name: str):
    for prop in widget.findall("property"):
        if prop.get("name") == name:
            value = prop[0]
            if value.tag == "stringlist":
                return [s.text for s in value]
            return {"number": int, "double": float, "bool": lambda t: t == "true"}.get(value.tag, str)(value.text)
    return None


def _ui_references(source: str) -> dict[str, set[str]]:
    """``self.ui.NAME.ATTR`` in the module: widget name -> attributes used on it."""
    used: dict[str, set[str]] = {}
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute)
                and isinstance(node.value.value, ast.Attribute) and node.value.value.attr == "ui"):
            used.setdefault(node.value.attr, set()).add(node.attr)
    return used


@pytest.fixture()
def slicer_module():
    """RobotSlicer.py imported as Slicer imports it (stand-in slicer/qt modules); the package and sys.path restored
    after (modules imported meanwhile, such as vtk's, stay: extension modules cannot be imported twice)."""
    package = sys.modules["RobotSlicer"]
    saved_path = list(sys.path)
    namespace = {"MODULE_FOLDER": str(MODULE)}
    exec(SLICER_STUBS + SLICER_IMPORT, namespace)  # noqa: S102 (the test's own code)
    try:
        yield namespace["module"]
    finally:
        for name in [n for n in sys.modules if n.split(".")[0] in ("slicer", "qt")]:
            del sys.modules[name]
        sys.modules["RobotSlicer"] = package
        sys.path[:] = saved_path


@pytest.fixture(scope="module")
def qt_app():
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PySide6.QtWidgets import QApplication

    return QApplication.instance() or QApplication([])


def _load_ui(qt_app):
    from PySide6.QtCore import QFile
    from PySide6.QtUiTools import QUiLoader

    loader = QUiLoader()
    ui = QFile(str(UI_FILE))
    assert ui.open(QFile.ReadOnly)
    widget = loader.load(ui)
    ui.close()
    assert widget is not None, loader.errorString()
    return widget


# ------------------------------------------------------------------------------------------------ .ui file
def test_ui_loads_and_has_every_widget_and_member_the_module_uses(qt_app):
    """QUiLoader builds the .ui; every self.ui.NAME of RobotSlicer.py is there, of a class offering what is used."""
    from PySide6 import QtWidgets
    from PySide6.QtWidgets import QWidget

    widget = _load_ui(qt_app)
    declared = _ui_widgets()
    references = _ui_references(MODULE_FILE.read_text())
    assert {"registerButton", "cancelButton", "progressBar", "statusLabel", "logTextEdit"} <= set(references)
    for name, attributes in references.items():
        assert name in declared, f"RobotSlicer.py uses self.ui.{name}, not in the .ui file"
        assert widget.findChild(QWidget, name) is not None, name
        cls = declared[name].get("class")
        assert cls not in SLICER_CLASSES, f"{name}: members of {cls} cannot be checked here; bind it by parameter"
        qt_class = getattr(QtWidgets, cls)
        meta = qt_class.staticMetaObject
        for attribute in attributes - {"connect"}:  # PythonQt: properties are attributes, plus connect(signal, slot)
            assert hasattr(qt_class, attribute) or meta.indexOfProperty(attribute) >= 0, f"{cls}.{attribute}"


def test_every_slicer_parameter_name_is_a_connectable_parameter_node_field(qt_app, slicer_module):
    """Each SlicerParameterName names a field whose type the parameterNodeWrapper binds to that widget class, with the
    choices / range / default the bridge declares; every setting has its widget."""
    from PySide6.QtWidgets import QWidget

    fields = slicer_module.RobotSlicerParameterNode.__annotations__
    settings = {p.name: p for p in bridge.REGISTER_PARAMETERS + bridge.EXTRACT_PARAMETERS}
    loaded = _load_ui(qt_app)
    bound = {}
    for name, w in _ui_widgets().items():
        parameter = _ui_property(w, "SlicerParameterName")
        if parameter is None:
            continue
        assert loaded.findChild(QWidget, name).property("SlicerParameterName") == parameter
        assert parameter in fields, f"{name}: SlicerParameterName {parameter!r} is not a parameter node field"
        bound[parameter] = w
        field, cls = fields[parameter], w.get("class")
        base = getattr(field, "__origin__", field)
        extras = getattr(field, "__metadata__", ())
        if cls == "qMRMLNodeComboBox":
            assert base.__name__ in _ui_property(w, "nodeTypes"), parameter
        else:
            connectable = {"QComboBox": str, "QLineEdit": str, "QDoubleSpinBox": float, "QSpinBox": int,
                           "QCheckBox": bool}
            assert connectable[cls] is base, name
        if parameter in settings:
            p = settings[parameter]
            assert getattr(slicer_module.RobotSlicerParameterNode, parameter) == p.default
            if cls == "QComboBox":
                assert [e.choices for e in extras] == [list(p.choices)]
                assert [i.find("property/string").text for i in w.findall("item")] == list(p.choices)
            elif cls == "QLineEdit":
                assert extras == () and _ui_property(w, "text") in (None, p.default)
            else:
                assert [e.range for e in extras] == [(p.minimum, p.maximum)]
                assert (_ui_property(w, "minimum"), _ui_property(w, "maximum")) == (p.minimum, p.maximum)
                assert _ui_property(w, "value") == p.default
    assert set(settings) <= set(bound), f"settings without a widget: {set(settings) - set(bound)}"


# ------------------------------------------------------------------------------------------- packaging
def _cmake_list(text: str, variable: str) -> list[str]:
    start = text.index(f"set({variable}")
    return text[start:text.index(")", start)].split()[1:]


def test_cmakelists_lists_every_python_file_and_resource():
    """RobotSlicer/CMakeLists.txt: every .py under RobotSlicer/ and every resource, none forgotten, none stale."""
    text = (MODULE / "CMakeLists.txt").read_text()
    scripts = _cmake_list(text, "MODULE_PYTHON_SCRIPTS")
    resources = _cmake_list(text, "MODULE_PYTHON_RESOURCES")
    on_disk = {p.relative_to(MODULE).as_posix() for p in MODULE.rglob("*.py") if "__pycache__" not in p.parts}
    assert len(scripts) == len(set(scripts)) and set(scripts) == on_disk
    files = {p.relative_to(MODULE).as_posix() for p in MODULE.rglob("*")
             if p.is_file() and "__pycache__" not in p.parts}
    assert {f for f in files if f.startswith("Resources/")} == set(resources)
    assert files - on_disk - set(resources) == {"CMakeLists.txt"}, "a file the extension would not install"
    assert "WITH_GENERIC_TESTS" in text and "slicerMacroBuildScriptedModule" in text
    top = (REPO / "CMakeLists.txt").read_text()
    for key in ("EXTENSION_HOMEPAGE", "EXTENSION_CATEGORY", "EXTENSION_CONTRIBUTORS", "EXTENSION_DESCRIPTION",
                "EXTENSION_ICONURL", "EXTENSION_SCREENSHOTURLS", "find_package(Slicer REQUIRED)",
                "add_subdirectory(RobotSlicer)"):
        assert key in top


def test_requirements_are_the_runtime_dependencies_but_torch_and_slicers_own():
    """requirements.txt = pyproject's dependencies but torch (SlicerPyTorch) and vtk, SimpleITK (built into Slicer)."""
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    requirements = (MODULE / "Resources" / "requirements.txt").read_text()
    assert [r for r in dependencies if requirement_names(r)[0] not in ("torch", "vtk", "SimpleITK")] == [
        line for line in requirements.splitlines() if line and not line.startswith("#")]
    png = (MODULE / "Resources" / "Icons" / "RobotSlicer.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------- parameters -> command
def _register_parser():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sub.choices["register"]


def test_method_and_backend_choices_are_the_commands():
    from RobotSlicer.Logic.app.config import PRESETS

    options = {a.option_strings[-1]: a for a in _register_parser()._actions if a.option_strings}
    assert bridge.METHOD_CHOICES == ("auto", *METHODS) == tuple(options["--method"].choices)
    assert bridge.PRESET_CHOICES == tuple(PRESETS) == tuple(options["--preset"].choices)
    assert bridge.BACKEND_CHOICES == tuple(options["--backend"].choices)
    for p in bridge.REGISTER_PARAMETERS:
        assert p.option in options, p.option


def test_parameter_node_values_become_the_commands_configuration():
    """The arguments built from parameter-node values, parsed and resolved by the command itself, give back the
    values (mm); unset fields (0, "", auto) leave the preset's values."""
    from RobotSlicer.Logic.app.cli import job_config

    def config(values, **paths):
        args = build_parser().parse_args(bridge.register_arguments(values, moving="m.vtk", fixed="f.vtk", out="o",
                                                                   **paths))
        return args, job_config(args)

    args, preset = config({})
    assert (preset.preset, preset.method, preset.registration.blur, preset.registration.reach) == ("lung", "auto",
                                                                                                  None, None)
    assert getattr(args, "device", None) is None and getattr(args, "param", []) == []
    values = {"method": "srobot-lddmm", "preset": "lung-fast", "blur": 2.5, "reach": 30.0, "backend": "sparse",
              "maxPoints": 5000, "seed": 7, "fieldSpacing": 2.0, "smoothingPasses": 2, "kernelScales": "2, 4; 8",
              "controlPoints": 500, "device": "cpu"}
    args, c = config(values, moving_landmarks="m.csv", fixed_landmarks="f.csv", fixed_image="f.nrrd")
    assert (args.command, args.moving, args.fixed, args.out) == ("register", "m.vtk", "f.vtk", "o")
    assert (args.moving_landmarks, args.fixed_landmarks, args.fixed_image) == ("m.csv", "f.csv", "f.nrrd")
    assert (args.device, args.seed) == ("cpu", 7)
    r = c.registration
    assert (c.preset, c.method, r.blur, r.reach, r.backend, r.max_points, r.seed, r.smoothing_passes) == (
        "lung-fast", "srobot-lddmm", 2.5, 30.0, "sparse", 5000, 7, 2)
    assert tuple(r.kernel.sigmas) == (2.0, 4.0, 8.0) and r.lddmm.control == 500
    assert c.outputs.field_spacing == 2.0
    with pytest.raises(ValueError, match="kernelScales"):
        bridge.register_arguments({"kernelScales": "3, six"}, moving="m", fixed="f", out="o")
    from RobotSlicer.Logic.registration.options import DROBOT_REFINEMENTS

    assert bridge.REFINE_CHOICES == (*DROBOT_REFINEMENTS, "null")
    assert preset.registration.drobot.refine == "density"
    assert config({"method": "drobot-lddmm", "drobotRefine": "null"})[1].registration.drobot.refine is None
    assert config({"drobotRefine": "density"})[1].registration.drobot.refine == "density"
    ext = build_parser().parse_args(bridge.extract_arguments({"particleSpacing": 1.5}, ct="ct.nrrd", out="p.vtk",
                                                             mask="m.nrrd"))
    assert (ext.command, ext.ct, ext.out, ext.mask, ext.spacing) == ("extract", "ct.nrrd", "p.vtk", "m.nrrd", 1.5)


def test_headless_script_takes_the_register_options_and_mrb():
    argv = ["--", "--moving", "m.vtk", "--mrb", "scene.mrb", "--fixed", "f.vtk", "--out", "o", "--method", "nn"]
    mrb, options = bridge.headless_arguments(argv)
    assert mrb == "scene.mrb"
    args = build_parser().parse_args(["register", *options])
    assert (args.moving, args.fixed, args.out, args.method) == ("m.vtk", "f.vtk", "o", "nn")
    assert bridge.headless_arguments(["--out", "o"]) == (None, ["--out", "o"])
    with pytest.raises(ValueError, match="--mrb"):
        bridge.headless_arguments(["--mrb", "scene.mrml"])
    with pytest.raises(ValueError, match="--bogus"):  # an option robotslicer register lacks: the command's error
        build_parser().parse_args(["register", *bridge.headless_arguments(["--moving", "m", "--fixed", "f", "--out",
                                                                           "o", "--bogus", "1"])[1]])
    assert "add_argument" not in (MODULE / "Scripts" / "register.py").read_text()


# ---------------------------------------------------------------------------------- MRML <-> library
def _oblique_image() -> sitk.Image:
    image = sitk.Image(7, 5, 4, sitk.sitkInt16)
    image.SetSpacing((0.7, 0.9, 2.5))
    image.SetOrigin((-12.0, 30.5, -101.25))
    c, s = np.cos(0.3), np.sin(0.3)
    image.SetDirection(tuple((np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1, -1, -1])).ravel()))
    image[2, 3, 1] = 1000  # SimpleITK indexes images [i, j, k]
    return image


def test_ijk_to_ras_and_kji_arrays_agree_with_simpleitk():
    """A voxel (i, j, k) of array[k, j, i] lies where SimpleITK puts it, with x, y negated for RAS (an oblique, flipped
    grid); the matrix round-trips, and a Slicer default axial grid has IJKToRAS = diag(-sx, -sy, sz)."""
    image = _oblique_image()
    geometry = io.ImageGeometry.of(image)
    m = ijk_to_ras_matrix(geometry)
    lps = np.array(image.TransformIndexToPhysicalPoint((2, 3, 1)))
    assert np.allclose(m @ [2, 3, 1, 1], [-lps[0], -lps[1], lps[2], 1.0])
    volume = volume_from_mrml(sitk.GetArrayFromImage(image), m)
    k, j, i = np.argwhere(volume.array == 1000)[0]
    assert (i, j, k) == (2, 3, 1)
    assert np.allclose(volume.geometry.index_to_world([[i, j, k]])[0], lps)
    assert volume.geometry.size == image.GetSize()
    assert np.allclose(volume.geometry.direction, image.GetDirection())
    assert np.allclose(volume.geometry.spacing, image.GetSpacing()) and np.allclose(volume.geometry.origin,
                                                                                    image.GetOrigin())
    array, matrix = mrml_from_volume(volume)
    assert array is volume.array and np.array_equal(matrix, m)
    axial_ras = np.diag([-0.6, -0.6, 2.5, 1.0])
    axial_ras[:3, 3] = (10.0, 20.0, -30.0)
    axial = geometry_from_ijk_to_ras(axial_ras, (4, 4, 3))
    assert np.allclose(np.reshape(axial.direction, (3, 3)), np.eye(3)) and np.allclose(axial.spacing, (0.6, 0.6, 2.5))
    assert np.allclose(axial.origin, (-10.0, -20.0, -30.0))


def test_mrml_conversions_refuse_bad_input():
    with pytest.raises(ValueError, match="ijk_to_ras"):
        geometry_from_ijk_to_ras(np.ones((4, 4)), (2, 2, 2))
    with pytest.raises(ValueError, match="ijk_to_ras"):
        geometry_from_ijk_to_ras(np.diag([1.0, 0.0, 1.0, 1.0]), (2, 2, 2))
    with pytest.raises(ValueError, match="array"):
        volume_from_mrml(np.zeros((3, 4)), np.eye(4))


def test_model_points_and_arrays_become_an_lps_cloud():
    """RAS model points -> LPS cloud (x, y negated); radius and weights become fields, other point arrays are kept."""
    ras = np.array([[10.0, -20.0, 30.0], [-1.5, 2.5, -3.5]])
    cloud = cloud_from_model(ras, {"radius": np.array([1.0, 2.0]), "weights": np.array([0.3, 0.7]),
                                   "hevec0": np.eye(3)[:2]})
    assert np.array_equal(cloud.points, ras * [-1, -1, 1])
    assert np.array_equal(cloud.radius, [1.0, 2.0]) and np.array_equal(cloud.weights, [0.3, 0.7])
    assert set(cloud.arrays) == {"hevec0"}
    assert np.array_equal(io.ras_to_lps(cloud.points), ras)


# ------------------------------------------------------------------------------------ worker protocol
def test_progress_lines_are_parsed_into_gui_state():
    progress = WorkerProgress()
    lines = [{"time": 1.0, "level": "INFO", "logger": "robotslicer", "message": "start", "event": "stage",
              "stage": "matching", "status": "start"},
             {"event": "progress", "stage": "matching", "fraction": 0.25, "message": ""},
             {"event": "progress", "stage": "matching", "fraction": 7, "message": ""},
             {"event": "log", "level": "WARNING", "message": "slow backend"},
             {"event": "stage", "stage": "matching", "status": "end", "seconds": 2.5, "message": ""}]
    text = "".join(json.dumps(d) + "\n" for d in lines) + "not json\n"
    cut = len(text) // 2
    events = progress.feed(text[:cut]) + progress.feed(text[cut:].encode())
    assert [e.event for e in events] == ["stage", "progress", "progress", "log", "stage", "text"]
    assert events[1].fraction == 0.25 and events[2].fraction == 1.0
    assert progress.stage == "matching" and progress.fraction == 1.0 and progress.stage_seconds == {"matching": 2.5}
    assert progress.status == "matching: 100 %" and "slow backend" in progress.log and "not json" in progress.log
    progress.feed('{"event": "error", "exit_code": 2, "message": "--moving: no such file: x"}')
    assert progress.error is None and progress.finish()[0].exit_code == 2
    assert progress.status == "Error: --moving: no such file: x"
    assert parse_worker_line("   \n") is None
    assert parse_summary('{"method": "nn"}') == {"method": "nn"}
    with pytest.raises(ValueError, match="worker"):
        parse_summary("Traceback ...")


@pytest.fixture(scope="module")
def worker_inputs(tmp_path_factory):
    """A synthetic breathing pair (vessel centerlines, 30 corresponding bifurcation landmarks), no CT."""
    from RobotSlicer.Logic.synthetic.pair import make_breathing_pair, write_breathing_pair

    folder = tmp_path_factory.mktemp("worker_inputs")
    write_breathing_pair(folder, make_breathing_pair(0, n_landmarks=30, centerline_spacing=4.0, volumes=False))
    return folder


def _worker(folder: Path, out: Path, method: str, moving: str = "exhale_centerlines.vtk") -> subprocess.Popen:
    arguments = bridge.register_arguments({"method": method, "maxPoints": 200, "backend": "tensorized"},
                                          moving=str(folder / moving), fixed=str(folder / "inhale_centerlines.vtk"),
                                          out=str(out), moving_landmarks=str(folder / "exhale_landmarks.csv"),
                                          fixed_landmarks=str(folder / "inhale_landmarks.csv"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.Popen(worker_command(sys.executable, arguments), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=out.parent, env={**env, "OMP_NUM_THREADS": "1"})


def _events(stderr: bytes):
    events = [parse_worker_line(line) for line in stderr.splitlines()]
    return [e for e in events if e is not None]


@pytest.fixture(scope="module")
def worker_run(worker_inputs, tmp_path_factory):
    """One robot-affine run of the worker: (exit code, stdout, stderr, output folder)."""
    out = tmp_path_factory.mktemp("worker_run") / "out"
    process = _worker(worker_inputs, out, "robot-affine")
    stdout, stderr = process.communicate(timeout=120)
    return process.returncode, stdout, stderr, out


def test_worker_streams_progress_and_writes_the_results(worker_run):
    """Exit 0; stage start/end and progress events on stderr; stdout is exactly the summary JSON; the outputs."""
    code, stdout, stderr, out = worker_run
    assert code == 0, stderr.decode()[-2000:]
    events = _events(stderr)
    stages = [(e.stage, e.status) for e in events if e.event == "stage"]
    assert stages and all(status in ("start", "end") for _, status in stages)
    assert {s for s, status in stages if status == "start"} == {s for s, status in stages if status == "end"}
    assert all(0.0 <= e.fraction <= 1.0 for e in events if e.event == "progress")
    progress = WorkerProgress()
    progress.feed(stderr)
    assert progress.error is None and progress.stage_seconds and progress.fraction == 1.0
    summary = json.loads(stdout)  # nothing else on stdout (KeOps messages included)
    assert summary == parse_summary(stdout)
    assert summary["method"] == "robot-affine" and summary["tre_mm"]["mean"] < summary["initial_tre_mm"]["mean"]
    for name in ("transform.h5", "report.json", "moving_points_warped.vtk", "moving_landmarks_warped.csv"):
        assert (out / name).is_file(), name
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "no temporary file left"


def test_worker_stderr_is_only_json_lines(worker_run):
    code, _, stderr, _ = worker_run
    text = [e.message for e in _events(stderr) if e.event == "text"]
    assert code == 0 and text == [], f"{len(text)} stderr lines are not JSON events, e.g. {text[:2]}"


def test_worker_reports_bad_input_as_an_error_event(worker_inputs, tmp_path):
    out = tmp_path / "out"
    process = _worker(worker_inputs, out, "nn", moving="missing.vtk")
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 2
    errors = [e for e in _events(stderr) if e.event == "error"]
    assert len(errors) == 1 and errors[0].exit_code == 2 and "--moving" in errors[0].message
    assert not out.exists() or not any(out.iterdir())


def test_worker_extracts_the_particles_of_a_ct(tmp_path):
    """The Extract button's command: particles of a small synthetic inhale CT (HU) with its lung mask, as an LPS cloud
    with radii that the module loads as a model; the summary gives the count the status line shows."""
    from RobotSlicer.Logic.synthetic.grid import VolumeGrid
    from RobotSlicer.Logic.synthetic.pair import make_breathing_pair, write_breathing_pair

    grid = VolumeGrid.centered((96, 96, 48), (3.4, 3.4, 6.4))
    paths = write_breathing_pair(tmp_path, make_breathing_pair(0, grid=grid, n_landmarks=10, centerline_spacing=4.0))
    out = tmp_path / "fixed_particles.vtk"
    arguments = bridge.extract_arguments({"particleSpacing": 2.0}, ct=str(paths["inhale_ct"]), out=str(out),
                                         mask=str(paths["inhale_lung_mask"]))
    run = subprocess.run(worker_command(sys.executable, [*arguments, "--no-cache"]), capture_output=True,
                         timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr.decode()[-2000:]
    summary = parse_summary(run.stdout)
    cloud = io.read_cloud(out)
    assert summary["particles"] == len(cloud) > 100 and cloud.radius is not None
    assert b"SPACE=LPS" in out.read_bytes()[:200]
    truth = cKDTree(io.read_cloud(paths["inhale_centerlines"]).points)  # the true centerlines, LPS
    near, flipped = (np.median(truth.query(points)[0]) for points in (cloud.points, io.ras_to_lps(cloud.points)))
    assert near < 3.0 < 2 * near < flipped, (near, flipped)  # on the vessels, and not in the other frame


@pytest.mark.parametrize("stop", ["terminate", "kill"])
def test_cancelled_worker_leaves_no_file(worker_inputs, tmp_path, stop):
    """Cancel once the job works in its staging folder (the first stage that starts after another one ended): the
    process ends and no output exists. SIGTERM (the module's Cancel) unwinds the job, which removes its staging
    folder; after SIGKILL (the module's fallback) the hidden staging folder ``.out.partial-*`` remains, inside the
    module's scratch folder, which the module deletes."""
    out = tmp_path / "out"
    process = _worker(worker_inputs, out, "srobot-spline")
    ended = False
    for line in process.stderr:
        event = parse_worker_line(line)
        if event is not None and event.event == "stage":
            if event.status == "start" and ended:
                break
            ended = ended or event.status == "end"
    else:
        pytest.fail(f"the worker ended (code {process.wait()}) before a second stage")
    getattr(process, stop)()
    code = process.wait(timeout=20)
    assert code == (-signal.SIGKILL if stop == "kill" else 128 + signal.SIGTERM)
    assert not out.exists(), sorted(out.rglob("*"))
    staging = list(tmp_path.glob(".out.partial-*"))
    assert len(staging) == (1 if stop == "kill" else 0)
    assert [p for p in tmp_path.iterdir() if p not in staging] == []


# -------------------------------------------------------------------------------------------- imports
def test_slicer_import_reaches_robotslicer_logic_without_a_bare_logic():
    """In a fresh Python: load RobotSlicer.py as Slicer does; the library is not imported then (dependencies are
    installed on first use); imported afterwards it is RobotSlicer.Logic from this folder, 'Logic' is never a
    top-level module and the module put nothing on sys.path. The worker imports the package from its own folder."""
    probe = SLICER_STUBS + textwrap.dedent("""
        import json, os
        MODULE_FOLDER = os.environ["MODULE_FOLDER"]
        path_before = list(sys.path)
        """) + SLICER_IMPORT + textwrap.dedent("""
        after_import = {"torch": "torch" in sys.modules, "logic": "RobotSlicer.Logic" in sys.modules,
                        "path_added": [p for p in sys.path if p not in path_before]}
        import RobotSlicer.Logic.app.cli, RobotSlicer.SlicerBridge.mrml
        mine = sorted(n for n, m in sys.modules.items()
                      if (getattr(m, "__file__", None) or "").startswith(MODULE_FOLDER))
        print(json.dumps({**after_import, "mine": mine, "bare": [n for n in sys.modules if n.split(".")[0] == "Logic"],
                          "logic_file": RobotSlicer.Logic.__file__, "module": module is sys.modules["RobotSlicer"]}))
        """)
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MODULE_FOLDER": str(MODULE)}, cwd="/")
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.splitlines()[-1])
    assert result["torch"] is False and result["logic"] is False
    assert result["path_added"] == [str(MODULE)]  # Slicer's own entry only
    assert result["bare"] == [] and result["module"] is True
    assert result["logic_file"] == str(MODULE / "Logic" / "__init__.py")
    assert "RobotSlicer.Logic.app.cli" in result["mine"] and all(n.startswith("RobotSlicer") for n in result["mine"])

    worker = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
        import importlib.util, sys
        spec = importlib.util.spec_from_file_location("worker", {str(MODULE / "Scripts" / "worker.py")!r})
        worker = importlib.util.module_from_spec(spec); spec.loader.exec_module(worker)
        worker.load_package()
        import RobotSlicer.SlicerBridge.parameters as p
        print(p.__file__)
        """)], capture_output=True, text=True, timeout=60, cwd="/")
    assert worker.returncode == 0, worker.stderr
    assert worker.stdout.strip() == str(MODULE / "SlicerBridge" / "parameters.py")


def test_readme_has_the_slicer_section():
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## 3D Slicer"):]
    section = section[:section.index("\n## ", 1)]
    for needed in ("Additional module paths", "CMakeLists.txt", "Extract particles", "Register", "Apply to landmarks",
                   "Export", "--no-main-window --python-script RobotSlicer/Scripts/register.py", "--mrb",
                   "Supported Slicer versions", "5.10 or later", "Slicer 5.6 and 5.8",
                   "ROBOTSLICER_INSTALL_DEPENDENCIES"):
        assert needed in section, needed


# ------------------------------------------------------------------------------- issue 22: inside a real Slicer
# Each test is named after the item of issue 22 it settles. Slicer's behaviour is reproduced: its module discovery
# rule, CTK's launcher (a parent that runs the worker as its child and forwards no signal), Python 3.9, and MRML
# nodes / QProcess as stand-ins (tests/slicer/slicer_standins.py) with the rules the module's code depends on.


@pytest.fixture()
def standin(tmp_path):
    """RobotSlicer.py loaded as Slicer loads it over the stand-ins: (module, slicer stand-in)."""
    package = sys.modules["RobotSlicer"]
    saved_path = list(sys.path)
    slicer = slicer_standins.install(tmp_path)
    namespace = {"MODULE_FOLDER": str(MODULE), "sys": sys}
    exec(SLICER_IMPORT, namespace)  # noqa: S102 (the test's own code)
    try:
        yield namespace["module"], slicer
    finally:
        for name in [n for n in sys.modules if n.split(".")[0] in ("slicer", "qt")]:
            del sys.modules[name]
        sys.modules["RobotSlicer"] = package
        sys.path[:] = saved_path


def _widget(module):
    widget = module.RobotSlicerWidget()
    widget.ui = slicer_standins.widget_ui()
    widget.logic = module.RobotSlicerLogic()
    widget._parameterNode = widget.logic.getParameterNode()
    return widget


def _alive(pid: int) -> bool:
    """Process ``pid`` runs (not a zombie)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not stat.exists() or stat.read_text().rpartition(")")[2].split()[0] != "Z"


def _children(pid: int) -> list[int]:
    listing = subprocess.run(["ps", "-A", "-o", "pid=", "-o", "ppid="], capture_output=True, text=True).stdout
    return [int(c) for c, p in (line.split() for line in listing.splitlines()) if int(p) == pid]


def _script(path: Path, body: str) -> Path:
    """An executable Python script (a stand-in for ``PythonSlicer``)."""
    path.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
    path.chmod(0o755)
    return path


#: CTK's AppLauncher as far as Cancel is concerned: runs the real interpreter as its child with the same arguments,
#: forwards no signal (SIGTERM is caught and dropped), exits with the child's code once the child has ended.
LAUNCHER = """
    import signal, subprocess, sys
    signal.signal(signal.SIGTERM, lambda *args: None)
    child = subprocess.Popen([sys.executable, *sys.argv[1:]])
    code = child.wait()
    sys.exit(code if code >= 0 else 128 - code)
"""


def test_item1_slicer_module_discovery_finds_only_robotslicer_py(tmp_path):
    """Slicer registers every file directly in a module path (QDir::Files, no recursion) that its scripted module
    factory accepts (suffix .py, or .pyc without its .py) as a module keyed by its lowercased base name. Applied to
    the module folder and to the installed tree (CMake's lists, installed with their relative paths), the only
    candidate is RobotSlicer.py; the library is still ``import RobotSlicer.Logic`` outside Slicer."""
    def candidates(folder: Path) -> set[str]:
        files = [f for f in folder.iterdir() if f.is_file()]
        return {f.name.split(".")[0].lower() for f in files
                if f.suffix.lower() == ".py" or (f.suffix.lower() == ".pyc" and not f.with_suffix(".py").exists())}

    assert candidates(MODULE) == {"robotslicer"}
    installed = tmp_path / "qt-scripted-modules"
    for name in _cmake_list((MODULE / "CMakeLists.txt").read_text(), "MODULE_PYTHON_SCRIPTS"):
        (installed / name).parent.mkdir(parents=True, exist_ok=True)
        (installed / name).write_bytes((MODULE / name).read_bytes())
    assert candidates(installed) == {"robotslicer"}
    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert "RobotSlicer" not in packages and "RobotSlicer.Logic" in packages  # a namespace package: no __init__.py
    run = subprocess.run([sys.executable, "-c", "import RobotSlicer.Logic.app.cli as c, RobotSlicer; "
                          "print(c.__file__, RobotSlicer.__file__)"], capture_output=True, text=True, cwd=REPO,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == [str(MODULE / "Logic" / "app" / "cli.py"), "None"]


#: A worker stand-in: reports a stage, then works until SIGTERM, whose handler does the cleanup (records it) and exits
#: with 143 as the real worker does; with ``stubborn`` it ignores SIGTERM (a worker stuck in C code).
WORKER = """
    import json, signal, sys, time
    from pathlib import Path
    marker = Path(sys.argv[-1])
    def stop(*args):
        marker.write_text("cleaned up")
        sys.exit(143)
    signal.signal(signal.SIGTERM, signal.SIG_IGN if "stubborn" in sys.argv else stop)
    print(json.dumps({"event": "stage", "stage": "matching", "status": "start"}), file=sys.stderr, flush=True)
    time.sleep(30)
    print(json.dumps({"method": "nn"}))
"""


@pytest.mark.parametrize("stubborn", [False, True])
def test_item2_cancel_ends_the_launcher_and_the_worker_it_runs(standin, tmp_path, stubborn):
    """Cancel a worker started through a CTK-like launcher (the launcher ignores SIGTERM): the worker, the launcher's
    child, gets SIGTERM, its cleanup runs and its exit code comes back through the launcher; a worker that ignores
    SIGTERM is killed after the grace period. Either way no process of the tree runs on."""
    module, _ = standin
    logic = module.RobotSlicerLogic()
    launcher_script = _script(tmp_path / "PythonSlicer", LAUNCHER)
    logic.pythonSlicer = lambda: str(launcher_script)
    worker_script = _script(tmp_path / "worker.py", WORKER)
    marker = tmp_path / "marker"
    job = module.WorkerJob("register", [str(worker_script), *(["stubborn"] if stubborn else []), str(marker)],
                           tmp_path, {})
    module.worker_command = lambda python, arguments: [python, *arguments]  # the stand-in worker, not worker.py
    ended = []
    logic.startJob(job, lambda progress, lines: None, lambda job, code, summary: ended.append(code))
    launcher = job.context["process"]
    worker = []
    try:
        for _ in range(200):  # until the worker runs (its SIGTERM handler installed)
            if job.progress.log:
                break
            assert not launcher.waitForFinished(50)
        worker = _children(launcher.processId())
        assert len(worker) == 1
        logic.cancel(job)
        assert not _alive(worker[0]), "the worker runs on after Cancel"
        assert launcher.ended and len(ended) == 1
        if stubborn:
            assert ended == [128 + signal.SIGKILL] and not marker.exists()
        else:
            assert ended == [143] and marker.read_text() == "cleaned up", "the worker's SIGTERM cleanup did not run"
    finally:
        for pid in worker:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


#: The files 3D Slicer imports before the version check: they must run on Slicer 5.6 / 5.8's Python 3.9.
SLICER_IMPORTED = ["RobotSlicer.py", "SlicerBridge/__init__.py", "SlicerBridge/parameters.py",
                   "SlicerBridge/process.py", "SlicerBridge/dependencies.py", "Scripts/worker.py",
                   "Scripts/register.py"]
#: Standard modules and names that are newer than Python 3.9.
NEWER_THAN_39 = {"tomllib", "typing.TypeAlias", "typing.ParamSpec", "typing.Concatenate", "typing.TypeGuard",
                 "typing.Self", "typing.Never", "typing.LiteralString", "typing.Required", "typing.NotRequired",
                 "typing.assert_never", "typing.reveal_type", "itertools.pairwise", "enum.StrEnum",
                 "datetime.UTC", "contextlib.chdir", "typing.override"}


def _python39_problems(path: Path) -> list[str]:
    """What would fail on Python 3.9 in ``path``: 3.10+ grammar, and run-time 3.10+ use of X | Y (outside the lazy
    annotations of ``from __future__ import annotations``), zip(strict=), dataclass(slots=, kw_only=), 3.10+ names."""
    source = path.read_text()
    try:
        tree = ast.parse(source, feature_version=(3, 9))
    except SyntaxError as exc:
        return [f"{path.name}:{exc.lineno}: 3.10+ syntax: {exc.msg}"]
    problems = []
    future = any(isinstance(n, ast.ImportFrom) and n.module == "__future__" and
                 any(a.name == "annotations" for a in n.names) for n in tree.body)
    annotations = set()
    for node in ast.walk(tree):
        for ann in ([node.annotation] if isinstance(node, ast.AnnAssign | ast.arg) and node.annotation else []) + (
                [node.returns] if isinstance(node, ast.FunctionDef) and node.returns else []):
            annotations |= {id(n) for n in ast.walk(ann)}
    if annotations and not future:
        problems.append(f"{path.name}: annotations evaluated at definition without from __future__ import annotations")
    for node in ast.walk(tree):
        where = f"{path.name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr) and id(node) not in annotations:
            sides = [node.left, node.right]
            if any(isinstance(s, ast.Name) and s.id in {*dir(builtins), "None"} or
                   isinstance(s, ast.Constant) and s.value is None or isinstance(s, ast.Subscript) for s in sides):
                problems.append(f"{where}: X | Y of types at run time")
        if isinstance(node, ast.Call):
            name = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", "")
            keywords = {k.arg for k in node.keywords}
            if name == "zip" and "strict" in keywords:
                problems.append(f"{where}: zip(strict=)")
            if name == "dataclass" and keywords & {"slots", "kw_only", "match_args"}:
                problems.append(f"{where}: dataclass({', '.join(keywords)})")
        if isinstance(node, ast.Import):
            problems += [f"{where}: import {a.name}" for a in node.names if a.name in NEWER_THAN_39]
        if isinstance(node, ast.ImportFrom):
            problems += [f"{where}: from {node.module} import {a.name}" for a in node.names
                         if node.module in NEWER_THAN_39 or f"{node.module}.{a.name}" in NEWER_THAN_39]
    return problems


def test_item3_what_slicer_imports_runs_on_python39_and_the_module_names_the_slicer_needed(standin, tmp_path):
    """The files Slicer imports hold no 3.10+ syntax or run-time construct; on an older Python the module, the
    worker and the headless script say that Slicer 5.10 or later is needed (the GUI shows only that)."""
    problems = [p for name in SLICER_IMPORTED for p in _python39_problems(MODULE / name)]
    assert problems == []
    from RobotSlicer.SlicerBridge.dependencies import MINIMUM_PYTHON, version_problem

    requires = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["requires-python"]
    assert requires == ">=" + ".".join(map(str, MINIMUM_PYTHON))
    assert version_problem(sys.version_info) is None
    message = version_problem((3, 9, 10, "final", 0))
    assert "Slicer 5.10 or later" in message and "3.9.10" in message
    module, slicer = standin
    assert module.VERSION_PROBLEM is None
    module.VERSION_PROBLEM = message  # as on Slicer 5.8
    widget = module.RobotSlicerWidget()
    widget.setup()
    assert [w.text for w in widget.layout.widgets] == [message] and not hasattr(widget, "ui")
    widget.enter()
    with pytest.raises(RuntimeError, match="5.10"):
        module.RobotSlicerLogic().ensureDependencies(confirm=False)


def _python39() -> str | None:
    """A Python 3.9 interpreter, if this machine has one (on PATH, or pyenv's)."""
    import shutil

    root = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    candidates = sorted(map(str, root.glob("3.9*/bin/python3.9"))) if root.is_dir() else []
    for python in [*candidates, shutil.which("python3.9")]:
        if python and subprocess.run([python, "-c", "import sys; assert sys.version_info[:2] == (3, 9)"],
                                     capture_output=True, timeout=30).returncode == 0:
            return python
    return None


def test_item3_on_a_real_python39_the_module_loads_and_the_worker_refuses(worker_inputs, tmp_path):
    """With a Python 3.9 interpreter (Slicer 5.6 / 5.8's version): RobotSlicer.py loads over stand-in slicer / qt /
    vtk modules and sets VERSION_PROBLEM; the worker's progress parser reads progress lines; the worker exits with 2
    and one error event naming Slicer 5.10."""
    python = _python39()
    if python is None:
        pytest.skip("no Python 3.9 interpreter here (the AST check of item 3 still ran)")
    probe = SLICER_STUBS + textwrap.dedent("""
        import json, os
        sys.modules["vtk"] = types.ModuleType("vtk")
        MODULE_FOLDER = os.environ["MODULE_FOLDER"]
        """) + SLICER_IMPORT + textwrap.dedent("""
        from RobotSlicer.SlicerBridge.process import WorkerProgress
        progress = WorkerProgress()
        progress.feed('{"event": "progress", "stage": "matching", "fraction": 0.5, "seconds": 1}\\n')
        print(json.dumps({"problem": module.VERSION_PROBLEM, "status": progress.status}))
        """)
    run = subprocess.run([python, "-c", probe], capture_output=True, text=True, timeout=60, cwd="/",
                         env={"MODULE_FOLDER": str(MODULE), "PATH": os.environ["PATH"]})
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.splitlines()[-1])
    assert "Slicer 5.10 or later" in result["problem"] and result["status"] == "matching: 50 %"
    worker = subprocess.run([python, str(MODULE / "Scripts" / "worker.py"), "register", "--moving", "m.vtk"],
                            capture_output=True, timeout=60, cwd=tmp_path, env={"PATH": os.environ["PATH"]})
    errors = [e for e in _events(worker.stderr) if e.event == "error"]
    assert worker.returncode == 2 and len(errors) == 1 and "Slicer 5.10" in errors[0].message, worker.stderr


def _registration_result(folder: Path, landmarks: bool = True) -> Path:
    """A worker's ``register`` output folder as the module reads it."""
    folder.mkdir(parents=True)
    (folder / "report.json").write_text(json.dumps({"method": "robot-affine"}))
    (folder / "transform.h5").write_bytes(b"HDF")
    if landmarks:
        io.write_landmarks(folder / "moving_landmarks_warped.csv", ["1", "2"], np.array([[1.0, 2, 3], [4, 5, 6]]))
    return folder


def test_item4_results_are_kept_when_the_scene_is_saved(standin, tmp_path):
    """After extraction and registration, with the job folders deleted, every result node is what Save writes:
    checked as modified (vtkMRMLStorableNode's rule) and tied to no file of the deleted scratch folders."""
    from RobotSlicer.Logic.cloud import VesselCloud

    module, slicer = standin
    logic = module.RobotSlicerLogic()
    p = logic.getParameterNode()
    extraction = module.WorkerJob("extract", [], tmp_path / "extract", {"sides": ["fixed", "moving"],
                                                                          "summaries": [{"particles": 3}]})
    extraction.folder.mkdir()
    for side in ("fixed", "moving"):
        io.write_cloud(extraction.folder / f"{side}_particles.vtk",
                       VesselCloud(np.random.default_rng(0).normal(size=(3, 3)), radius=np.ones(3)))
    assert logic.finishJob(extraction, p, {"particles": 3}) == "Particles: 3 fixed, 3 moving"
    registration = module.WorkerJob("register", [], tmp_path / "register", {})
    _registration_result(registration.folder / "result")
    logic.finishJob(registration, p, None)
    for job in (extraction, registration):
        job.cleanup()
    results = [p.fixedParticles, p.movingParticles, p.outputTransform, p.warpedLandmarks]
    for node in results:
        storage = node.GetStorageNode()
        assert storage is None or Path(storage.file_name).exists(), f"{node.GetName()}: refers to a deleted file"
        assert node.GetModifiedSinceRead(), f"{node.GetName()}: left unchecked by Save"
    assert p.fixedParticles.GetPolyData().GetNumberOfPoints() == 3  # the content is in the scene
    assert not [n for n in slicer.mrmlScene.nodes.values() if n.file_name], "storage nodes of deleted files remain"


def test_item5_closing_the_scene_during_a_run_cancels_it(standin, tmp_path, request):
    """Close the scene while the worker runs (the module shown or not): the run is cancelled at once, its cleanup
    runs, nothing is loaded into the next scene, no error, the buttons come back."""
    module, slicer = standin
    widget = _widget(module)
    widget.logic.pythonSlicer = lambda: str(_script(tmp_path / "PythonSlicer", WORKER))
    marker = tmp_path / "marker"
    folder = tmp_path / "job"
    folder.mkdir()
    widget._start(lambda p: module.WorkerJob("register", [str(marker)], folder, {}))
    job = widget._job
    request.addfinalizer(lambda: job.context.get("process") and job.context["process"].kill())
    assert job is not None and widget.ui.cancelButton.enabled
    process = job.context["process"]
    for _ in range(200):  # until the worker runs (its SIGTERM handler installed)
        if job.progress.log:
            break
        assert not process.waitForFinished(50)
    before = dict(slicer.mrmlScene.nodes)
    widget.onSceneStartClose(None, None)
    slicer.mrmlScene.Clear()
    widget.parent.isEntered = False
    widget.onSceneEndClose(None, None)
    assert process.waitForFinished(0) is False and process.ended, "the run goes on after the scene closed"
    assert marker.read_text() == "cleaned up"
    assert widget._job is None and widget.ui.statusLabel.text == "Cancelled." and not widget.ui.cancelButton.enabled
    assert slicer.mrmlScene.nodes == {} and before == {} and not folder.exists()


def test_item6_apply_with_harden_twice_warps_once_and_keeps_other_transforms(standin, tmp_path):
    """Apply (Harden checked) twice: each moving node is warped by the result exactly once. A node under another
    transform is refused, with nothing changed."""
    module, slicer = standin
    scene = slicer.mrmlScene
    logic = module.RobotSlicerLogic()
    p = logic.getParameterNode()
    logic.loadRegistration(_registration_result(tmp_path / "result", landmarks=False), p, None)
    p.movingVolume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "exhale")
    p.movingLandmarks = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "exhale landmarks")
    p.hardenTransform = True
    logic.applyTransform(p)
    logic.applyTransform(p)
    for node in (p.movingVolume, p.movingLandmarks):
        assert node.hardened == [p.outputTransform.GetID()], f"{node.GetName()} warped {len(node.hardened)} times"
    user = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "initial alignment")
    p.movingParticles = scene.AddNewNodeByClass("vtkMRMLModelNode", "exhale particles")
    p.movingParticles.SetAndObserveTransformNodeID(user.GetID())
    with pytest.raises(ValueError, match="initial alignment"):
        logic.applyTransform(p)
    assert p.movingParticles.GetTransformNodeID() == user.GetID() and p.movingParticles.hardened == []


def test_item7_a_rerun_without_landmarks_drops_the_previous_warped_landmarks(standin, tmp_path):
    """Register with landmarks, then again without: the previous warped landmarks are no longer the result, and
    Export refuses rather than writing them beside the new transform."""
    module, slicer = standin
    logic = module.RobotSlicerLogic()
    p = logic.getParameterNode()
    logic.loadRegistration(_registration_result(tmp_path / "first"), p, None)
    first = p.outputTransform
    assert p.warpedLandmarks is not None
    (tmp_path / "export1").mkdir()
    assert len(logic.export(p, str(tmp_path / "export1"))) == 4
    logic.loadRegistration(_registration_result(tmp_path / "second", landmarks=False), p, None)
    assert p.outputTransform is not first and p.warpedLandmarks is None
    out = tmp_path / "export2"
    out.mkdir()
    with pytest.raises(ValueError, match="landmarks"):
        logic.export(p, str(out))
    assert list(out.iterdir()) == []
    p.warpedLandmarks = next(n for n in slicer.mrmlScene.nodes.values() if n.GetName() == "moving landmarks registered")
    with pytest.raises(ValueError, match="not the landmarks of"):  # stale landmarks selected by hand
        logic.export(p, str(out))


def test_item8_a_worker_that_fails_to_start_ends_the_job(standin, tmp_path):
    """QProcess emits errorOccurred(FailedToStart) and no finished() when the program cannot run: the headless
    runJob returns (code -1, the reason), and the GUI is not left busy."""
    import threading

    module, slicer = standin
    logic = module.RobotSlicerLogic()
    logic.pythonSlicer = lambda: str(tmp_path / "no-such-PythonSlicer")
    job = module.WorkerJob("register", ["register"], tmp_path / "job", {})
    result = []
    thread = threading.Thread(target=lambda: result.append(logic.runJob(job)), daemon=True)
    thread.start()
    thread.join(10)
    assert result == [(-1, None)], "runJob still waits for a process that never started"
    assert "could not start" in job.progress.error
    widget = _widget(module)
    widget.logic.pythonSlicer = logic.pythonSlicer
    widget._parameterNode.fixedParticles = widget._parameterNode.movingParticles = object()
    (tmp_path / "job2").mkdir()
    widget._start(lambda p: module.WorkerJob("register", ["register"], tmp_path / "job2", {}))
    assert widget._job is None and widget.ui.registerButton.enabled and not widget.ui.cancelButton.enabled
    assert "could not start" in widget.ui.statusLabel.text


def test_item9_errors_are_shown(standin, tmp_path):
    """A failing dependency installation (or a missing PythonSlicer) and a failure while loading the results are
    shown (message box, status line); the GUI stays usable."""
    module, slicer = standin
    widget = _widget(module)

    def pip_fails(confirm=True):
        raise RuntimeError("RobotSlicer: could not install pykeops")

    widget.logic.ensureDependencies = pip_fails
    widget.onRegisterButton()
    assert slicer.util.errors and "could not install pykeops" in slicer.util.errors[-1]
    assert "could not install pykeops" in widget.ui.statusLabel.text and widget._job is None
    widget.logic.ensureDependencies = lambda confirm=True: True
    widget.logic.pythonSlicer = lambda: (_ for _ in ()).throw(RuntimeError("PythonSlicer was not found"))
    widget._start(lambda p: module.WorkerJob("register", ["register"], tmp_path, {}))
    assert "PythonSlicer was not found" in slicer.util.errors[-1] and widget._job is None
    job = module.WorkerJob("register", [], tmp_path / "job", {"parameterNode": widget._parameterNode})
    job.folder.mkdir()
    widget.ui.statusLabel.text = "matching: 40 %"
    widget._onWorkerFinished(job, 0, {"timings_s": {}})  # no result folder: loading fails
    assert widget.ui.statusLabel.text.startswith("Could not load the results"), widget.ui.statusLabel.text
    assert "Could not load the results" in slicer.util.errors[-1] and not job.folder.exists()


# ----------------------------------------------------------------------------------- issue 22: probable items
def test_probable_grid_transforms_are_interpolated_linearly_as_itk(standin, tmp_path):
    """Slicer reads an ITK displacement field as a cubic grid (vtkITKTransformConverter); the library and ITK
    interpolate it linearly: the loaded result is set to linear, so what is shown is what was exported."""
    module, _ = standin
    logic = module.RobotSlicerLogic()
    p = logic.getParameterNode()
    logic.loadRegistration(_registration_result(tmp_path / "result"), p, None)
    assert p.outputTransform.GetTransformFromParent().interpolation == "linear"
    assert p.outputTransform.GetAttribute(module.RESULT_ATTRIBUTE) == "robot-affine"


def test_probable_inputs_under_a_transform_are_refused_not_sent_in_local_coordinates(standin, tmp_path):
    """An input under a transform would be registered where it is not shown: it is refused (harden it first); under
    a RobotSlicer result (a re-run after Apply) its own coordinates are the registration's inputs."""
    module, slicer = standin
    scene = slicer.mrmlScene
    logic = module.RobotSlicerLogic()
    landmarks = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "exhale landmarks")
    slicer.util.updateMarkupsControlPointsFromArray(landmarks, np.array([[1.0, 2.0, 3.0]]))
    user = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "initial alignment")
    landmarks.SetAndObserveTransformNodeID(user.GetID())
    with pytest.raises(ValueError, match="harden it first"):
        logic.writeLandmarks(landmarks, tmp_path / "l.csv")
    assert not (tmp_path / "l.csv").exists()
    user.SetAttribute(module.RESULT_ATTRIBUTE, "robot-affine")
    logic.writeLandmarks(landmarks, tmp_path / "l.csv")
    assert np.allclose(io.read_landmarks(tmp_path / "l.csv")[1], [[-1.0, -2.0, 3.0]])  # RAS -> LPS


def test_probable_selftest_installs_nothing_on_a_build_machine(standin, monkeypatch):
    """As a ctest (Slicer --testing) with the dependencies missing, the self-test is skipped with a message instead
    of downloading torch; ROBOTSLICER_INSTALL_DEPENDENCIES=1 lets it install them."""
    module, _ = standin
    monkeypatch.delenv("ROBOTSLICER_INSTALL_DEPENDENCIES", raising=False)
    monkeypatch.setattr(module.RobotSlicerLogic, "missingDependencies", staticmethod(lambda: ["torch"]))

    def install(self, confirm=True):
        raise AssertionError("the self-test installs packages on a build machine")

    monkeypatch.setattr(module.RobotSlicerLogic, "ensureDependencies", install)
    test = module.RobotSlicerTest("test_extract_register_landmarks")
    test.test_extract_register_landmarks()
    assert "skipped" in test.messages[-1] and "ROBOTSLICER_INSTALL_DEPENDENCIES=1" in test.messages[-1]
    monkeypatch.setenv("ROBOTSLICER_INSTALL_DEPENDENCIES", "1")
    with pytest.raises(AssertionError, match="installs packages"):
        test.test_extract_register_landmarks()


def test_probable_requirement_extras_are_checked(standin, monkeypatch):
    """``dask[distributed]`` is missing when ``distributed`` is, though ``dask`` is installed."""
    import importlib.metadata

    module, _ = standin
    assert module.RobotSlicerLogic.missingDependencies() == []  # this venv has the library's dependencies
    real = importlib.metadata.version

    def version(name):
        if name.lower() == "distributed":
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(importlib.metadata, "version", version)
    assert module.RobotSlicerLogic.missingDependencies() == ["dask[distributed]"]


def test_probable_worker_processes_and_their_closures_are_released(standin, tmp_path):
    """When a job ends its QProcess is disconnected (PythonQt holds the connected closures, which hold the process,
    the job and the widget) and handed to deleteLater; the job no longer refers to it."""
    module, slicer = standin
    logic = module.RobotSlicerLogic()
    logic.pythonSlicer = lambda: str(_script(tmp_path / "PythonSlicer", 'print(\'{"method": "nn"}\')\n'))
    job = module.WorkerJob("register", ["register"], tmp_path, {})
    code, summary = logic.runJob(job)
    assert (code, summary) == (0, {"method": "nn"})
    process = slicer_standins.QProcess.instances[-1]
    assert process.deleted and all(slots == [] for slots in process.slots.values()) and "process" not in job.context
