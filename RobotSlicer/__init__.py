"""RobotSlicer: lung CT registration through pulmonary vessel trees with robust optimal transport (RobOT).

The computation lives in :mod:`RobotSlicer.Logic`, importable without 3D Slicer.
"""
