"""Transformation models phi: moving (exhale) -> fixed (inhale) space, mm, LPS (paper Sec. 3.1 and Suppl.).

- :mod:`.base` -- the :class:`Transform` interface (apply, inverse, parameters) and :class:`ComposedTransform`.
- :mod:`.linear` -- rigid and affine models, fitted in closed form to a weighted matching.
- :mod:`.spline` -- the Nadaraya--Watson spline, the vessel-preserving anisotropic spline and their grid-sampled form.
- :mod:`.nearest` -- the raw matching extended by nearest neighbour.
- :mod:`.lddmm` -- geodesic shooting of control-point momenta (LDDMM) and its fit.
- :mod:`.flow` -- the truncated kernel sums of LDDMM on CPU: flows of many passive points, shooting with gradients.
- :mod:`.grids` -- regular grids: splatting, separable Gaussian blur, trilinear sampling, dense displacement fields.
- :mod:`.velocity` -- stationary velocity fields on grids: the exponential by scaling and squaring, and the
  diffeomorphic stand-in of a small correction (a post-processing spline).
"""

from .base import ComposedTransform, Transform
from .linear import AffineTransform, RigidTransform, fit_affine, fit_rigid
from .nearest import NearestNeighbourTransform
from .spline import AnisotropicSplineTransform, SampledTransform, SplineTransform, fit_anisotropic_spline, fit_spline
from .velocity import SAMPLED_MARGIN, as_velocity, exponential, sampled_velocity

__all__ = [
    "SAMPLED_MARGIN", "AffineTransform", "AnisotropicSplineTransform", "ComposedTransform",
    "NearestNeighbourTransform", "RigidTransform", "SampledTransform", "SplineTransform", "Transform", "as_velocity",
    "exponential", "fit_affine", "fit_anisotropic_spline", "fit_rigid", "fit_spline", "sampled_velocity",
]
