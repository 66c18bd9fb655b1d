"""RobotSlicer, the 3D Slicer module: lung CT registration through vessel trees with robust optimal transport.

A thin layer over :mod:`RobotSlicer.Logic`: the Widget binds the GUI to a parameter node, the Logic adapter converts
MRML nodes to library files (RAS <-> LPS at this boundary only, :mod:`RobotSlicer.SlicerBridge.mrml`) and runs the
long work in a separate ``PythonSlicer`` process (``Scripts/worker.py``, protocol in
:mod:`RobotSlicer.SlicerBridge.process`), and loads the results into the scene: vessel particles as model nodes
coloured by radius, the registration as a displacement-field transform ("from parent", ITK resampling convention),
the moving (exhale) volume and landmarks placed under it.

**How the logic is imported.** Slicer executes this file as the top-level module ``RobotSlicer`` (with this folder
on ``sys.path``), so ``sys.modules["RobotSlicer"]`` is this module. Giving it a package's ``__path__`` (this folder)
makes ``RobotSlicer.Logic`` and ``RobotSlicer.SlicerBridge`` its submodules; the library is never imported as a bare
``Logic``. The folder has no ``__init__.py`` (Slicer takes every ``*.py`` file of a module folder for a module);
outside Slicer ``RobotSlicer`` is a namespace package. The library itself (torch, pykeops ...) is imported only
after :meth:`RobotSlicerLogic.ensureDependencies`, never at import time.

**Slicer versions.** The library needs Python 3.11: Slicer 5.10 or later. This file and the bridge modules it imports
at load time run on Python 3.9 too (Slicer 5.6, 5.8), where the module shows which Slicer it needs instead of its GUI
(:data:`VERSION_PROBLEM`).

**Scene.** Results are copied into the scene (their scratch files are deleted after the job), so Save writes them;
closing the scene cancels a running job; inputs are read in their own coordinates, and an input under a transform
that is not a RobotSlicer result is refused (harden it first), so what is registered is what is shown.
"""

# ruff: noqa: N802 (Slicer's API and its module conventions are camelCase: setup, enter, onSceneStartClose, ...)

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Annotated

import qt
import slicer
import vtk
from slicer.parameterNodeWrapper import Choice, WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (
    ScriptedLoadableModule,
    ScriptedLoadableModuleLogic,
    ScriptedLoadableModuleTest,
    ScriptedLoadableModuleWidget,
)
from slicer.util import VTKObservationMixin

__path__ = [os.path.dirname(os.path.abspath(__file__))]  # this module is also the package RobotSlicer (see above)

from RobotSlicer.SlicerBridge import parameters as bridge  # noqa: E402 (needs __path__)
from RobotSlicer.SlicerBridge.dependencies import (  # noqa: E402
    missing_distributions,
    requirement_specs,
    version_problem,
)
from RobotSlicer.SlicerBridge.process import (  # noqa: E402
    WorkerProgress,
    parse_summary,
    terminate_tree,
    worker_command,
)

MODULE_FOLDER = Path(__path__[0])
REQUIREMENTS = MODULE_FOLDER / "Resources" / "requirements.txt"
PAPER = ("Z. Shen, J. Feydy, P. Liu, A. H. Curiale, R. San Jose Estepar, R. San Jose Estepar, M. Niethammer. "
         "Accurate Point Cloud Registration with Robust Optimal Transport. NeurIPS 2021.")
RADIUS_COLOR_NODE = "vtkMRMLColorTableNodeFileViridis.txt"
#: Milliseconds Cancel waits for the worker to stop after SIGTERM (it removes its temporary files) before killing it.
CANCEL_GRACE_MS = 3000
#: None when this Slicer's Python runs the library, else why not and which Slicer is needed (shown instead of the GUI).
VERSION_PROBLEM = version_problem()
#: Node attributes: on a result transform, the method (a RobotSlicer result); on a moving node, the ID of the result
#: transform hardened into it; on the transformed landmarks, the ID of the transform that produced them.
RESULT_ATTRIBUTE = "RobotSlicer.result"
HARDENED_ATTRIBUTE = "RobotSlicer.hardenedTransform"
PRODUCED_BY_ATTRIBUTE = "RobotSlicer.transform"


# ---------------------------------------------------------------------------------------------------- module
class RobotSlicer(ScriptedLoadableModule):
    """Module description shown by Slicer."""

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = "RobotSlicer"
        self.parent.categories = ["Registration"]
        self.parent.dependencies = []
        self.parent.contributors = ["RobotSlicer developers"]
        self.parent.helpText = """
Registers an exhale (moving) chest CT to an inhale (fixed) chest CT through their pulmonary vessel trees, with robust
optimal transport (RobOT).
<ol>
<li>Select the fixed (inhale) and moving (exhale) CT volumes, optionally lung masks (segmented otherwise).</li>
<li><b>Extract particles</b>: the vessel particles of both scans become model nodes coloured by vessel radius (or
select existing particle models).</li>
<li>Optionally select corresponding moving and fixed landmarks (point i matches point i); choose the method.</li>
<li><b>Register</b>: progress is shown below; Cancel stops it. The result is a displacement-field transform.</li>
<li><b>Apply to landmarks and volume</b> places the moving volume and landmarks under the transform (hardened when
checked); <b>Export</b> writes the transformed landmarks (.mrk.json, .fcsv, .csv) and the transform.</li>
</ol>
Headless: <code>Slicer --no-main-window --python-script RobotSlicer/Scripts/register.py -- (robotslicer register
options) --mrb scene.mrb</code>.
"""
        self.parent.acknowledgementText = f"The method is that of: {PAPER}"
        if VERSION_PROBLEM:
            self.parent.helpText = f"<p><b>{VERSION_PROBLEM}</b></p>" + self.parent.helpText
            logging.error(VERSION_PROBLEM)


# ------------------------------------------------------------------------------------------- parameter node
def _annotated(p: bridge.Parameter):
    """The parameter node wrapper type of a bridge parameter: its choices or range as annotations."""
    if p.choices:
        return Annotated[p.type, Choice(list(p.choices))]
    if p.minimum is not None:
        return Annotated[p.type, WithinRange(p.minimum, p.maximum)]
    return p.type


#: The node fields of the parameter node: inputs, and the result transform.
NODE_FIELDS = {
    "fixedVolume": slicer.vtkMRMLScalarVolumeNode, "movingVolume": slicer.vtkMRMLScalarVolumeNode,
    "fixedMask": slicer.vtkMRMLScalarVolumeNode, "movingMask": slicer.vtkMRMLScalarVolumeNode,
    "fixedParticles": slicer.vtkMRMLModelNode, "movingParticles": slicer.vtkMRMLModelNode,
    "fixedLandmarks": slicer.vtkMRMLMarkupsFiducialNode, "movingLandmarks": slicer.vtkMRMLMarkupsFiducialNode,
    "outputTransform": slicer.vtkMRMLTransformNode, "warpedLandmarks": slicer.vtkMRMLMarkupsFiducialNode,
}
SETTINGS = bridge.REGISTER_PARAMETERS + bridge.EXTRACT_PARAMETERS
RobotSlicerParameterNode = parameterNodeWrapper(type("RobotSlicerParameterNode", (), {
    "__annotations__": {**NODE_FIELDS, **{p.name: _annotated(p) for p in SETTINGS}, "hardenTransform": bool},
    **{p.name: p.default for p in SETTINGS}, "hardenTransform": False,
    "__doc__": "Inputs, settings (the robotslicer options of SlicerBridge.parameters) and results of the module.",
}))


# ---------------------------------------------------------------------------------------------------- widget
class RobotSlicerWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """Binds Resources/UI/RobotSlicer.ui to the parameter node; runs the logic's worker without blocking the GUI."""

    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._job = None

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        if VERSION_PROBLEM:  # this Slicer's Python cannot run the library: say which Slicer is needed, nothing else
            label = qt.QLabel(VERSION_PROBLEM)
            label.wordWrap = True
            self.layout.addWidget(label)
            self.layout.addStretch(1)
            return
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/RobotSlicer.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)
        self.logic = RobotSlicerLogic()
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
        self.ui.extractButton.connect("clicked(bool)", self.onExtractButton)
        self.ui.registerButton.connect("clicked(bool)", self.onRegisterButton)
        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.exportButton.connect("clicked(bool)", self.onExportButton)
        self.ui.cancelButton.connect("clicked(bool)", self.onCancelButton)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        self.onCancelButton()
        self.removeObservers()

    def onReload(self) -> None:
        """Developer reload: Slicer re-executes only this file, so drop the cached bridge and library modules too."""
        for name in [n for n in sys.modules if n.startswith("RobotSlicer.")]:
            del sys.modules[name]
        ScriptedLoadableModuleWidget.onReload(self)

    def enter(self) -> None:
        if not VERSION_PROBLEM:
            self.initializeParameterNode()

    def exit(self) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)

    def onSceneStartClose(self, caller, event) -> None:
        """The scene closes: a running job is cancelled (its inputs and its parameter node go with the scene; its
        results are not loaded into the next scene)."""
        if self._job is not None:
            self.logic.cancel(self._job)
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())

    def setParameterNode(self, parameterNode) -> None:
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
        self._parameterNode = parameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
        self._updateButtons()

    def _updateButtons(self, caller=None, event=None) -> None:
        p = self._parameterNode
        idle = self._job is None
        hasVolumes = bool(p and p.fixedVolume and p.movingVolume)
        hasParticles = bool(p and p.fixedParticles and p.movingParticles)
        self.ui.extractButton.enabled = idle and hasVolumes
        self.ui.registerButton.enabled = idle and hasParticles
        self.ui.applyButton.enabled = idle and bool(p and p.outputTransform)
        self.ui.exportButton.enabled = idle and bool(p and p.warpedLandmarks)
        self.ui.cancelButton.enabled = not idle

    # ------------------------------------------------------------------------------------- running the worker
    def _start(self, makeJob) -> None:
        """Run the job ``makeJob(parameterNode)`` builds (a :class:`WorkerJob`: it writes the input nodes with the
        library, so the dependencies come first) with the progress bar, status line, log and Cancel. Any error on
        the way (installing the dependencies, no ``PythonSlicer``, an unreadable input node) is shown."""
        try:
            if not self.logic.ensureDependencies(confirm=True):
                return
            self.ui.logTextEdit.clear()
            self.ui.progressBar.value = 0
            self.ui.statusLabel.text = "Starting ..."
            job = makeJob(self._parameterNode)
            job.context["parameterNode"] = self._parameterNode  # the results go where the inputs came from
            self._job = job  # before the start: a worker that fails to start finishes the job at once
            self.logic.startJob(job, self._onWorkerOutput, self._onWorkerFinished)
        except Exception as exc:
            self._job = None
            self._showError("Could not start", exc)
        finally:
            self._updateButtons()

    def _showError(self, what: str, exc: Exception) -> None:
        """The error on the status line and in a message box (the traceback as its details)."""
        logging.error("RobotSlicer: %s: %s", what, traceback.format_exc())
        self.ui.statusLabel.text = f"{what}: {exc}"
        slicer.util.errorDisplay(f"{what}: {exc}", detailedText=traceback.format_exc())

    def _onWorkerOutput(self, progress: WorkerProgress, lines: list[str]) -> None:
        for line in lines:
            self.ui.logTextEdit.appendPlainText(line)
        self.ui.statusLabel.text = progress.status
        self.ui.progressBar.value = int(round(100 * progress.fraction))

    def _onWorkerFinished(self, job, exitCode: int, summary: dict | None) -> None:
        if self._job is job:
            self._job = None
        try:
            if job.cancelled:  # Cancel, or the scene closed: nothing is loaded, even if the worker had just ended
                self.ui.statusLabel.text = "Cancelled."
            elif exitCode == 0:
                message = self.logic.finishJob(job, job.context.get("parameterNode"), summary)
                self.ui.statusLabel.text = message
                self.ui.progressBar.value = 100
            else:
                self.ui.statusLabel.text = f"Failed (exit code {exitCode}): {job.progress.error or 'see the log'}"
        except Exception as exc:
            self._showError("Could not load the results", exc)
        finally:
            job.cleanup()
            self._updateButtons()

    def onExtractButton(self) -> None:
        self._start(self.logic.extractionJob)

    def onRegisterButton(self) -> None:
        self._start(self.logic.registrationJob)

    def onCancelButton(self) -> None:
        if self._job is not None:
            self.logic.cancel(self._job)

    def onApplyButton(self) -> None:
        with slicer.util.tryWithErrorDisplay("Could not apply the transform.", waitCursor=True):
            self.logic.applyTransform(self._parameterNode)

    def onExportButton(self) -> None:
        folder = qt.QFileDialog.getExistingDirectory(slicer.util.mainWindow(), "Export the transformed landmarks")
        if folder:
            with slicer.util.tryWithErrorDisplay("Could not export.", waitCursor=True):
                written = self.logic.export(self._parameterNode, folder)
                self.ui.statusLabel.text = f"Wrote {', '.join(Path(w).name for w in written)} to {folder}"


# ----------------------------------------------------------------------------------------------------- logic
class WorkerJob:
    """One worker run: its arguments, its scratch folder (inputs and outputs; removed when the job ends), progress."""

    def __init__(self, kind: str, arguments: list[str], folder: Path, context: dict) -> None:
        self.kind = kind
        self.arguments = arguments
        self.folder = folder
        self.context = context
        self.progress = WorkerProgress()
        self.cancelled = False

    def cleanup(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


class RobotSlicerLogic(ScriptedLoadableModuleLogic):
    """MRML nodes <-> library files, the worker process, and the results in the scene. Usable without the GUI."""

    def getParameterNode(self):
        return RobotSlicerParameterNode(super().getParameterNode())

    # -------------------------------------------------------------------------------------- dependencies
    @staticmethod
    def missingDependencies() -> list[str]:
        """Distributions the library needs (torch and ``Resources/requirements.txt``) missing from Slicer's Python."""
        return missing_distributions(["torch", *requirement_specs(REQUIREMENTS.read_text())])

    def ensureDependencies(self, confirm: bool = True) -> bool:
        """Install what is missing, on first use: torch through the SlicerPyTorch extension when it is installed,
        the rest from ``Resources/requirements.txt`` with pip. Returns False when the user declines; raises when
        this Slicer's Python is too old for the library or the installation fails."""
        if VERSION_PROBLEM:
            raise RuntimeError(VERSION_PROBLEM)
        missing = self.missingDependencies()
        if not missing:
            return True
        if confirm and not slicer.util.confirmOkCancelDisplay(
                f"RobotSlicer needs these Python packages: {', '.join(missing)}. Install them now (several minutes)?"):
            return False
        if "torch" in missing:
            self._installTorch()
        slicer.util.pip_install(["-r", str(REQUIREMENTS)])
        still = self.missingDependencies()
        if still:
            raise RuntimeError(f"RobotSlicer: could not install {', '.join(still)}")
        return True

    @staticmethod
    def _installTorch() -> None:
        try:
            import PyTorchUtils  # the SlicerPyTorch extension picks the CUDA / CPU build for this computer
        except ImportError:
            slicer.util.pip_install("torch")
            return
        if PyTorchUtils.PyTorchUtilsLogic().installTorch(askConfirmation=False) is None:
            raise RuntimeError("RobotSlicer: SlicerPyTorch could not install torch")

    # ------------------------------------------------------------------------------ MRML nodes -> files
    @staticmethod
    def checkFrame(node) -> None:
        """Inputs are written in their own coordinates: refuse a node under a transform (other than a RobotSlicer
        result, whose inputs these are), which would be registered where it is not shown."""
        parent = node.GetParentTransformNode()
        if parent is not None and parent.GetAttribute(RESULT_ATTRIBUTE) is None:
            raise ValueError(f"{node.GetName()} is under the transform {parent.GetName()}: harden it first (Data "
                             "module, right-click the transform: Harden transform) so that what is shown is registered")

    @classmethod
    def writeVolume(cls, node, path: Path) -> Path:
        """A scalar volume node as an LPS NRRD file through the library (``[k, j, i]`` array, IJKToRAS -> LPS)."""
        from RobotSlicer.Logic import io
        from RobotSlicer.SlicerBridge.mrml import volume_from_mrml

        cls.checkFrame(node)
        matrix = vtk.vtkMatrix4x4()
        node.GetIJKToRASMatrix(matrix)
        volume = volume_from_mrml(slicer.util.arrayFromVolume(node), slicer.util.arrayFromVTKMatrix(matrix))
        return io.write_volume(path, volume)

    @classmethod
    def writeCloud(cls, node, path: Path) -> Path:
        """A particle model node (points RAS, point arrays such as ``radius``) as an LPS vessel cloud file."""
        from RobotSlicer.Logic import io
        from RobotSlicer.SlicerBridge.mrml import cloud_from_model

        cls.checkFrame(node)
        data = node.GetPolyData().GetPointData()
        names = [data.GetArrayName(k) for k in range(data.GetNumberOfArrays()) if data.GetArrayName(k)]
        arrays = {name: slicer.util.arrayFromModelPointData(node, name) for name in names}
        return io.write_cloud(path, cloud_from_model(slicer.util.arrayFromModelPoints(node), arrays))

    @classmethod
    def writeLandmarks(cls, node, path: Path) -> Path:
        """A markups point list (RAS, its own frame) as an LPS landmark file with its labels."""
        from RobotSlicer.Logic import io

        cls.checkFrame(node)
        labels = [node.GetNthControlPointLabel(i) for i in range(node.GetNumberOfControlPoints())]
        return io.write_landmarks(path, labels, io.ras_to_lps(slicer.util.arrayFromMarkupsControlPoints(node)))

    # ------------------------------------------------------------------------------------------ jobs
    @staticmethod
    def _scratch() -> Path:
        return Path(tempfile.mkdtemp(prefix="RobotSlicer-", dir=slicer.app.temporaryPath))

    def extractionJob(self, p) -> WorkerJob:
        """Particles of the fixed and moving CTs: one worker runs ``extract`` for each, in turn."""
        folder = self._scratch()
        steps = []
        for side in ("fixed", "moving"):
            ct = self.writeVolume(getattr(p, f"{side}Volume"), folder / f"{side}_ct.nrrd")
            mask = getattr(p, f"{side}Mask")
            maskPath = self.writeVolume(mask, folder / f"{side}_mask.nrrd") if mask else None
            steps.append(bridge.extract_arguments(_values(p), ct=str(ct), out=str(folder / f"{side}_particles.vtk"),
                                                  mask=str(maskPath) if maskPath else None))
        return WorkerJob("extract", steps[0], folder, {"remaining": steps[1:], "sides": ["fixed", "moving"]})

    def registrationJob(self, p) -> WorkerJob:
        """``register`` of the moving particles onto the fixed particles (with landmarks when given)."""
        if not (p.fixedParticles and p.movingParticles):
            raise ValueError("Select or extract the fixed and moving particles first")
        folder = self._scratch()
        paths = {"moving": self.writeCloud(p.movingParticles, folder / "moving.vtk"),
                 "fixed": self.writeCloud(p.fixedParticles, folder / "fixed.vtk")}
        if p.movingLandmarks and p.fixedLandmarks:
            paths["fixed_landmarks"] = self.writeLandmarks(p.fixedLandmarks, folder / "fixed_landmarks.csv")
        if p.movingLandmarks:
            paths["moving_landmarks"] = self.writeLandmarks(p.movingLandmarks, folder / "moving_landmarks.csv")
        if p.fixedVolume:
            paths["fixed_image"] = self.writeVolume(p.fixedVolume, folder / "fixed_ct.nrrd")
        arguments = bridge.register_arguments(_values(p), out=str(folder / "result"),
                                              **{k: str(v) for k, v in paths.items()})
        return WorkerJob("register", arguments, folder, {})

    @staticmethod
    def pythonSlicer() -> str:
        """The ``PythonSlicer`` executable (Slicer's Python without the application)."""
        found = shutil.which("PythonSlicer")
        if not found:
            raise RuntimeError("PythonSlicer was not found on the PATH of this Slicer")
        return found

    #: The signals of the worker's QProcess and the names of the closures ``startJob`` connects to them.
    SIGNALS = {"readyReadStandardError()": "readStderr", "finished(int,QProcess::ExitStatus)": "finished",
               "errorOccurred(QProcess::ProcessError)": "errorOccurred"}

    def startJob(self, job: WorkerJob, onOutput, onFinished):
        """Start the worker for ``job`` as a QProcess; ``onOutput(progress, new log lines)`` while it runs,
        ``onFinished(job, exit code, summary or None)`` exactly once at the end (after the last step of a multi-step
        job; exit code -1 when the worker was killed, crashed or could not start, 1 when its output is unreadable).
        At the end the process is disconnected and deleted: the closures PythonQt holds for the connections would
        otherwise keep it, the job and the widget alive."""
        process = qt.QProcess()
        process.setProcessChannelMode(qt.QProcess.SeparateChannels)
        command = worker_command(self.pythonSlicer(), job.arguments)
        logging.info("RobotSlicer worker: %s", " ".join(command))
        done = []

        def readStderr():
            text = bytes(process.readAllStandardError().data()).decode("utf-8", "replace")
            before = len(job.progress.log)
            job.progress.feed(text)
            onOutput(job.progress, job.progress.log[before:])

        def release():
            done.append(True)
            for signal, name in self.SIGNALS.items():
                process.disconnect(signal, slots[name])
            if job.context.get("process") is process:
                del job.context["process"]
            process.deleteLater()

        def end(code, summary):
            release()
            onFinished(job, code, summary)

        def finished(exitCode, exitStatus):
            if done:
                return
            try:
                readStderr()
                job.progress.finish()
                code = exitCode if exitStatus == qt.QProcess.NormalExit else -1  # -1: killed or crashed
                summary = None
                if code == 0 and not job.cancelled:
                    try:
                        summary = parse_summary(bytes(process.readAllStandardOutput().data()))
                    except ValueError as exc:
                        code, job.progress.error = 1, str(exc)
            except Exception as exc:  # never leave the job running: the GUI would stay busy
                logging.error("RobotSlicer: reading the worker's output: %s", traceback.format_exc())
                code, summary, job.progress.error = 1, None, f"reading the worker's output: {exc}"
            remaining = job.context.get("remaining", [])
            if summary is not None and remaining:  # the next step of a multi-step job
                job.context.setdefault("summaries", []).append(summary)
                job.arguments = remaining.pop(0)
                release()
                try:
                    self.startJob(job, onOutput, onFinished)
                except Exception as exc:
                    job.progress.error = str(exc)
                    onFinished(job, -1, None)
                return
            end(code, summary)

        def errorOccurred(error):
            # FailedToStart is the one error no finished() follows (Crashed, Timedout, ... come with finished()).
            if error == qt.QProcess.FailedToStart and not done:
                job.progress.error = f"the worker could not start ({command[0]}): {process.errorString()}"
                end(-1, None)

        slots = {"readStderr": readStderr, "finished": finished, "errorOccurred": errorOccurred}
        for signal, name in self.SIGNALS.items():
            process.connect(signal, slots[name])
        job.context["process"] = process
        process.start(command[0], command[1:])
        return job

    @staticmethod
    def cancel(job: WorkerJob) -> None:
        """Stop the worker and everything it started. ``PythonSlicer`` is a launcher running the real Python as its
        child and forwarding no signal: SIGTERM goes to the launcher's descendants (the worker removes the files it
        was writing), SIGKILL to those left after the grace period, then to the launcher (Windows: ``taskkill
        /T``); :func:`RobotSlicer.SlicerBridge.process.terminate_tree`."""
        job.cancelled = True
        job.context.get("remaining", []).clear()
        process = job.context.get("process")
        if process is None:  # not started, or already ended
            return
        pid = int(process.processId() or 0)
        if pid > 0:
            terminate_tree(pid, CANCEL_GRACE_MS / 1000)
        if not process.waitForFinished(CANCEL_GRACE_MS):
            process.kill()
            process.waitForFinished(CANCEL_GRACE_MS)

    def runJob(self, job: WorkerJob) -> tuple[int, dict | None]:
        """Run ``job`` to the end, blocking (self-test, headless script); worker log lines go to the Python log."""
        result = {}
        self.startJob(job, lambda progress, lines: [logging.info(line) for line in lines],
                      lambda job, code, summary: result.update(code=code, summary=summary))
        while "code" not in result:
            process = job.context.get("process")
            if process is not None:
                process.waitForFinished(200)
            slicer.app.processEvents()
        if job.progress.error:
            logging.error("RobotSlicer worker: %s", job.progress.error)
        return result["code"], result["summary"]

    # -------------------------------------------------------------------------------- files -> scene
    def finishJob(self, job: WorkerJob, p, summary: dict | None) -> str:
        """Load the results of a successful job into the scene (copies: the job's folder is removed after);
        returns a status line."""
        if p is None:
            raise RuntimeError("the module's parameter node is gone (the scene was closed): results not loaded")
        if job.kind == "extract":
            for side in job.context["sides"]:
                setattr(p, f"{side}Particles", self.loadParticles(job.folder / f"{side}_particles.vtk",
                                                                  f"{side} particles"))
            counts = [s["particles"] for s in job.context.get("summaries", []) + [summary]]
            sides = job.context["sides"]
            return "Particles: " + ", ".join(f"{n} {side}" for n, side in zip(counts, sides))
        return self.loadRegistration(job.folder / "result", p, summary)

    @staticmethod
    def keepInScene(node):
        """Detach a node loaded from a scratch file from that file: its content stays in the scene, and without a
        storage node it counts as modified, so Save writes it (the file is deleted with the job's folder)."""
        storage = node.GetStorageNode()
        node.SetAndObserveStorageNodeID(None)
        if storage is not None:
            slicer.mrmlScene.RemoveNode(storage)
        node.StorableModified()
        return node

    @classmethod
    def loadParticles(cls, path: Path, name: str):
        """A vessel cloud file (LPS, ``SPACE`` in the header) as a model node shown as points coloured by radius."""
        node = cls.keepInScene(slicer.util.loadModel(str(path)))
        node.SetName(slicer.mrmlScene.GenerateUniqueName(name))
        display = node.GetDisplayNode()
        if node.GetPolyData().GetPointData().GetArray("radius") is not None:
            display.SetActiveScalar("radius", vtk.vtkAssignAttribute.POINT_DATA)
            display.SetAndObserveColorNodeID(RADIUS_COLOR_NODE)
            display.SetScalarVisibility(True)
        display.SetPointSize(3)
        return node

    def loadRegistration(self, folder: Path, p, summary: dict | None) -> str:
        """The transform (ITK displacement field, loaded "from parent", interpolated linearly as ITK and the library
        do) and the warped landmarks; without moving landmarks, the previous run's warped landmarks are unset."""
        from RobotSlicer.Logic import io

        method = json.loads((folder / "report.json").read_text())["method"]
        transform = self.keepInScene(slicer.util.loadTransform(str(folder / "transform.h5")))
        transform.SetName(slicer.mrmlScene.GenerateUniqueName(f"RobotSlicer {method}"))
        transform.SetAttribute(RESULT_ATTRIBUTE, method)
        field = transform.GetTransformFromParent()
        if hasattr(field, "SetInterpolationModeToLinear"):  # Slicer reads ITK fields as cubic grids
            field.SetInterpolationModeToLinear()
            field.Modified()
        p.outputTransform = transform
        warped = folder / "moving_landmarks_warped.csv"
        p.warpedLandmarks = None
        if warped.exists():
            node = self.landmarksNode(*io.read_landmarks(warped, "warped landmarks"), "moving landmarks registered")
            node.SetAttribute(PRODUCED_BY_ATTRIBUTE, transform.GetID())
            p.warpedLandmarks = node
        message = f"Registered ({method}, {summary['timings_s'].get('total', 0):.0f} s)" if summary else "Registered"
        if summary and "tre_mm" in summary:
            message += (f"; landmark error {summary['initial_tre_mm']['mean']:.2f} -> "
                        f"{summary['tre_mm']['mean']:.2f} mm")
        return message

    @staticmethod
    def landmarksNode(labels: list[str], points_lps, name: str):
        """A new markups point list of landmarks given in LPS (shown in RAS), labels kept."""
        from RobotSlicer.Logic import io

        node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode",
                                                  slicer.mrmlScene.GenerateUniqueName(name))
        slicer.util.updateMarkupsControlPointsFromArray(node, io.ras_to_lps(points_lps))
        for i, label in enumerate(labels):
            node.SetNthControlPointLabel(i, label)
        return node

    @staticmethod
    def applyTransform(p) -> None:
        """Place the moving volume, particles and landmarks under the result transform (it maps them onto the fixed
        scan: a "from parent" resampling field); harden it into them if asked. Each node is warped once by a
        result: applying again changes nothing; a node under another transform, or with an earlier result hardened
        into it, is refused (nothing is changed)."""
        transform = p.outputTransform
        if not transform:
            raise ValueError("Register first: there is no result transform")
        nodes = [node for node in (p.movingVolume, p.movingParticles, p.movingLandmarks) if node]
        for node in nodes:
            hardened = node.GetAttribute(HARDENED_ATTRIBUTE)
            parent = node.GetParentTransformNode()
            if hardened and hardened != transform.GetID():
                raise ValueError(f"{node.GetName()} already has an earlier registration hardened into it: load it "
                                 "again to apply this one")
            if parent is not None and parent.GetID() != transform.GetID() and (
                    parent.GetAttribute(RESULT_ATTRIBUTE) is None or hardened):
                raise ValueError(f"{node.GetName()} is under the transform {parent.GetName()}: harden or remove it "
                                 "first (Apply would replace it)")
        for node in nodes:
            if node.GetAttribute(HARDENED_ATTRIBUTE) == transform.GetID():
                continue  # already warped by this transform
            node.SetAndObserveTransformNodeID(transform.GetID())  # replaces an earlier result, never another one
            if p.hardenTransform:
                slicer.vtkSlicerTransformLogic().hardenTransform(node)
                node.SetAttribute(HARDENED_ATTRIBUTE, transform.GetID())

    def export(self, p, folder: str) -> list[Path]:
        """Write the transformed moving landmarks (.mrk.json, .fcsv, .csv; LPS, stated in each) and the transform."""
        from RobotSlicer.Logic import io

        node = p.warpedLandmarks
        if not node:
            raise ValueError("Register with moving landmarks first: there are no transformed landmarks")
        if p.outputTransform and node.GetAttribute(PRODUCED_BY_ATTRIBUTE) != p.outputTransform.GetID():
            raise ValueError(f"{node.GetName()} are not the landmarks of {p.outputTransform.GetName()}: register "
                             "again with moving landmarks")
        labels = [node.GetNthControlPointLabel(i) for i in range(node.GetNumberOfControlPoints())]
        points = io.ras_to_lps(slicer.util.arrayFromMarkupsControlPoints(node))
        written = [io.write_landmarks(Path(folder) / f"moving_landmarks_registered{suffix}", labels, points)
                   for suffix in (".mrk.json", ".fcsv", ".csv")]
        if p.outputTransform:
            target = Path(folder) / "transform.h5"
            if not slicer.util.saveNode(p.outputTransform, str(target)):
                raise RuntimeError(f"Slicer could not write {target}")
            written.append(target)
        return written


def _values(p) -> dict:
    """The settings of the parameter node by name (the fields of SlicerBridge.parameters)."""
    return {s.name: getattr(p, s.name) for s in SETTINGS}


# ------------------------------------------------------------------------------------------------------ test
class RobotSlicerTest(ScriptedLoadableModuleTest):
    """Self-test on a small synthetic pair: extract particles, register, the landmark error falls.

    Runs headless: ``Slicer --no-main-window --python-code "slicer.selfTests['RobotSlicer'](); slicer.util.exit()"``,
    or as the extension's ctest (``slicer_add_python_unittest``)."""

    def setUp(self) -> None:
        slicer.mrmlScene.Clear()

    def runTest(self) -> None:
        self.setUp()
        self.test_extract_register_landmarks()

    def test_extract_register_landmarks(self) -> None:
        logic = RobotSlicerLogic()
        if VERSION_PROBLEM:
            self.fail(VERSION_PROBLEM)
        missing = logic.missingDependencies()
        if missing and slicer.app.testingEnabled() and os.environ.get("ROBOTSLICER_INSTALL_DEPENDENCIES") != "1":
            # an extension build machine runs this as a ctest: no multi-GB torch download there
            self.delayDisplay(f"RobotSlicer self-test skipped: {', '.join(missing)} not installed (set "
                              "ROBOTSLICER_INSTALL_DEPENDENCIES=1 to install them and run it)")
            return
        self.assertTrue(logic.ensureDependencies(confirm=False))
        from RobotSlicer.Logic import io
        from RobotSlicer.Logic.synthetic.grid import VolumeGrid
        from RobotSlicer.Logic.synthetic.pair import make_breathing_pair, write_breathing_pair

        folder = Path(tempfile.mkdtemp(prefix="RobotSlicerTest-", dir=slicer.app.temporaryPath))
        grid = VolumeGrid.centered((128, 128, 60), (2.5, 2.5, 5.0))
        paths = write_breathing_pair(folder, make_breathing_pair(0, grid=grid, n_landmarks=30))
        p = logic.getParameterNode()
        p.fixedVolume = slicer.util.loadVolume(str(paths["inhale_ct"]))
        p.movingVolume = slicer.util.loadVolume(str(paths["exhale_ct"]))
        p.fixedMask = slicer.util.loadVolume(str(paths["inhale_lung_mask"]))
        p.movingMask = slicer.util.loadVolume(str(paths["exhale_lung_mask"]))
        for side, role in (("fixed", "inhale"), ("moving", "exhale")):
            landmarks = io.read_landmarks(paths[f"{role}_landmarks"])
            setattr(p, f"{side}Landmarks", logic.landmarksNode(*landmarks, f"{role} landmarks"))
        p.particleSpacing = 2.0
        p.method = "robot-affine"
        p.maxPoints = 1000

        job = logic.extractionJob(p)
        code, summary = logic.runJob(job)
        self.assertEqual(code, 0, job.progress.log)
        logic.finishJob(job, p, summary)
        job.cleanup()
        self.assertGreater(p.fixedParticles.GetPolyData().GetNumberOfPoints(), 100)

        job = logic.registrationJob(p)
        code, summary = logic.runJob(job)
        self.assertEqual(code, 0, job.progress.log)
        logic.finishJob(job, p, summary)
        job.cleanup()
        self.assertLess(summary["tre_mm"]["mean"], 0.7 * summary["initial_tre_mm"]["mean"])
        # the moving landmarks placed under the transform land where the worker put them
        logic.applyTransform(p)
        moved = slicer.util.arrayFromMarkupsControlPoints(p.movingLandmarks, world=True)
        warped = slicer.util.arrayFromMarkupsControlPoints(p.warpedLandmarks)
        self.assertLess(float(abs(moved - warped).max()), 0.5)
        shutil.rmtree(folder, ignore_errors=True)
        self.delayDisplay("RobotSlicer self-test passed")
