"""Registration methods: a moving (exhale) and a fixed (inhale) vessel cloud in, a :class:`Transform` phi out.

- :mod:`.pipeline` -- :func:`register` and the method registry (:data:`METHODS`): RobOT raw / rigid / affine,
  S-RobOT spline and LDDMM with coarse-to-fine matchings, density alignment, D-RobOT, and the paper's
  post-processing (matching at a large reach + vessel-preserving anisotropic spline).
- :mod:`.options` -- :class:`RegistrationOptions`: the settings every method shares and, nested, each method
  family's own (:class:`LddmmOptions`, :class:`DensityMethodOptions`, :class:`DrobotOptions`).
- :mod:`.density` -- density alignment: the clouds splatted and blurred on a grid, a diffeomorphic displacement
  (scaling and squaring of a smoothed velocity) fitted to their mismatch, coarse to fine.
"""

from .options import DensityMethodOptions, DrobotOptions, LddmmOptions, RegistrationOptions
from .pipeline import METHODS, RegistrationResult, register, warp_cloud

__all__ = ["METHODS", "DensityMethodOptions", "DrobotOptions", "LddmmOptions", "RegistrationOptions",
           "RegistrationResult", "register", "warp_cloud"]
