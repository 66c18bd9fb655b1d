cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(RobotSlicer)

#-----------------------------------------------------------------------------
# Extension meta-information
# The public repository's URL is not settled yet: set EXTENSION_HOMEPAGE (and the icon / screenshot URLs below,
# which point into that repository) before submitting to the Slicer Extensions Index.
set(EXTENSION_HOMEPAGE "https://github.com/RobotSlicer/RobotSlicer")
set(EXTENSION_CATEGORY "Registration")
set(EXTENSION_CONTRIBUTORS "RobotSlicer developers")
set(EXTENSION_DESCRIPTION "Registration of inhale and exhale chest CT through their pulmonary vessel trees with robust optimal transport (RobOT; Shen, Feydy et al., NeurIPS 2021): vessel particle extraction, RobOT pre-alignment and spline / LDDMM registration, the result as a displacement-field transform applied to the exhale CT and landmarks.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/RobotSlicer/RobotSlicer/main/RobotSlicer/Resources/Icons/RobotSlicer.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/RobotSlicer/RobotSlicer/main/bench/fig_reg_regress.png")
# torch comes through the PyTorch extension (SlicerPyTorch) when installed, else pip: no hard dependency.
set(EXTENSION_DEPENDS "NA")

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(RobotSlicer)

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
