"""RobotSlicer computation library: importable as ``RobotSlicer.Logic`` without 3D Slicer.

Coordinates are world mm in LPS; phi maps moving (exhale) points to fixed (inhale) points.
"""

from .cloud import VesselCloud
from .kernels import LUNG_KERNEL, GaussianKernel, MultiGaussianKernel
from .ot import MatchingResult, Potentials, RobotMatching, nearest_neighbour_matching, robot_matching
from .registration import METHODS, RegistrationOptions, RegistrationResult, register
from .transforms import (
    AffineTransform,
    ComposedTransform,
    NearestNeighbourTransform,
    RigidTransform,
    SplineTransform,
    Transform,
    fit_affine,
    fit_rigid,
    fit_spline,
)

__all__ = [
    "LUNG_KERNEL", "METHODS", "AffineTransform", "ComposedTransform", "GaussianKernel", "MatchingResult",
    "MultiGaussianKernel", "NearestNeighbourTransform", "Potentials", "RegistrationOptions", "RegistrationResult",
    "RigidTransform", "RobotMatching", "SplineTransform", "Transform", "VesselCloud", "fit_affine", "fit_rigid",
    "fit_spline", "nearest_neighbour_matching", "register", "robot_matching",
]
