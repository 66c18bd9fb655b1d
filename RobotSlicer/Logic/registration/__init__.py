"""Registration methods: a moving (exhale) and a fixed (inhale) vessel cloud in, a :class:`Transform` phi out.

- :mod:`.pipeline` -- :func:`register` and the method names (:data:`METHODS`): RobOT raw / rigid / affine,
  S-RobOT spline and LDDMM with coarse-to-fine matchings, density alignment, D-RobOT, and the paper's
  post-processing (matching at a large reach + vessel-preserving anisotropic spline).
- :mod:`.density` -- density alignment: the clouds splatted and blurred on a grid, a diffeomorphic displacement
  (scaling and squaring of a smoothed velocity) fitted to their mismatch, coarse to fine.
"""

from .pipeline import METHODS, RegistrationOptions, RegistrationResult, register, warp_cloud

__all__ = ["METHODS", "RegistrationOptions", "RegistrationResult", "register", "warp_cloud"]
