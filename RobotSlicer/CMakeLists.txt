# The RobotSlicer scripted module. Every .py file under this folder (the module, the RobotSlicer.Logic library, the
# Slicer bridge and the scripts) and every resource is listed: tests/test_slicer_module.py checks that none is
# forgotten and none is stale. They are installed with their relative paths into the module folder, so the module's
# __path__ (see RobotSlicer.py) reaches Logic/ as RobotSlicer.Logic there too. The folder holds no __init__.py:
# Slicer takes every .py file directly in a module folder for a module (RobotSlicer.py is the only one).
set(MODULE_NAME RobotSlicer)

set(MODULE_PYTHON_SCRIPTS
  RobotSlicer.py
  Logic/__init__.py
  Logic/app/__init__.py
  Logic/app/batch.py
  Logic/app/cli.py
  Logic/app/config.py
  Logic/app/demo.py
  Logic/app/job.py
  Logic/arrays.py
  Logic/backends.py
  Logic/cloud.py
  Logic/drobot/__init__.py
  Logic/drobot/data.py
  Logic/drobot/inference.py
  Logic/drobot/network.py
  Logic/drobot/training.py
  Logic/drobot/weights.py
  Logic/errors.py
  Logic/io/__init__.py
  Logic/io/clouds.py
  Logic/io/files.py
  Logic/io/landmarks.py
  Logic/io/transforms.py
  Logic/io/volumes.py
  Logic/kernels.py
  Logic/optim.py
  Logic/ot/__init__.py
  Logic/ot/features.py
  Logic/ot/matching.py
  Logic/ot/projection.py
  Logic/ot/reductions.py
  Logic/ot/sinkhorn.py
  Logic/ot/sparse.py
  Logic/ot/sparse_kernels.py
  Logic/ot/support_index.py
  Logic/outputs/__init__.py
  Logic/outputs/evaluation.py
  Logic/outputs/report_figure.py
  Logic/outputs/transfer.py
  Logic/particles/__init__.py
  Logic/particles/centerlines.py
  Logic/particles/extract.py
  Logic/particles/lungmask.py
  Logic/particles/resample.py
  Logic/particles/scores.py
  Logic/particles/vesselness.py
  Logic/progress.py
  Logic/registration/__init__.py
  Logic/registration/density.py
  Logic/registration/options.py
  Logic/registration/pipeline.py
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
  Logic/transforms/__init__.py
  Logic/transforms/base.py
  Logic/transforms/flow.py
  Logic/transforms/flow_kernels.py
  Logic/transforms/grid_kernels.py
  Logic/transforms/grids.py
  Logic/transforms/lddmm.py
  Logic/transforms/linear.py
  Logic/transforms/nearest.py
  Logic/transforms/spline.py
  Logic/transforms/velocity.py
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
