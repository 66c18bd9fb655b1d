# The RobotSlicer scripted module. Every .py file under this folder (the module, the RobotSlicer.Logic library, the
# Slicer bridge and the scripts) and every resource is listed: tests/test_slicer_module.py checks that none is
# forgotten and none is stale. They are installed with their relative paths into the module folder, so the module's
# __path__ (see RobotSlicer.py) reaches Logic/ as RobotSlicer.Logic there too. The folder holds no __init__.py:
# Slicer takes every .py file directly in a module folder for a module (RobotSlicer.py is the only one).
set(MODULE_NAME RobotSlicer)

set(MODULE_PYTHON_SCRIPTS
  RobotSlicer.py
  Logic/__init__.py
  Logic/arrays.py
  Logic/backends.py
  Logic/batch.py
  Logic/cli.py
  Logic/cloud.py
  Logic/config.py
  Logic/demo.py
  Logic/density.py
  Logic/errors.py
  Logic/drobot/__init__.py
  Logic/drobot/data.py
  Logic/drobot/inference.py
  Logic/drobot/network.py
  Logic/drobot/training.py
  Logic/drobot/weights.py
  Logic/evaluation.py
  Logic/features.py
  Logic/grids.py
  Logic/io/__init__.py
  Logic/io/clouds.py
  Logic/io/files.py
  Logic/io/landmarks.py
  Logic/io/transforms.py
  Logic/io/volumes.py
  Logic/job.py
  Logic/kernels.py
  Logic/lddmm.py
  Logic/models.py
  Logic/ot.py
  Logic/particles/__init__.py
  Logic/particles/centerlines.py
  Logic/particles/extract.py
  Logic/particles/lungmask.py
  Logic/particles/resample.py
  Logic/particles/scores.py
  Logic/particles/vesselness.py
  Logic/pipeline.py
  Logic/progress.py
  Logic/projection.py
  Logic/report_figure.py
  Logic/sparse_ot.py
  Logic/support_index.py
  Logic/synthetic/__init__.py
  Logic/synthetic/__main__.py
  Logic/synthetic/augmentation.py
  Logic/synthetic/breathing.py
  Logic/synthetic/grid.py
  Logic/synthetic/pair.py
  Logic/synthetic/phantom.py
  Logic/synthetic/picture.py
  Logic/synthetic/toy.py
  Logic/synthetic/trees.py
  Logic/transfer.py
  Scripts/register.py
  Scripts/worker.py
  SlicerBridge/__init__.py
  SlicerBridge/dependencies.py
  SlicerBridge/mrml.py
  SlicerBridge/parameters.py
  SlicerBridge/process.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/RobotSlicer.png
  Resources/drobot_cpu.json
  Resources/drobot_cpu.pt
  Resources/UI/RobotSlicer.ui
  Resources/requirements.txt
  )

slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

if(BUILD_TESTING)
  # The module's ScriptedLoadableModuleTest (RobotSlicerTest) as a ctest, run headless.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)
endif()
