"""CT -> vessel particles (mm, LPS): the module's first step, in place of the Chest Imaging Platform's particles.

- :mod:`.lungmask` -- lung masks from CT: air threshold, body exterior, trachea and main bronchi, left / right;
- :mod:`.vesselness` -- multiscale Hessian (Frangi) vesselness for bright tubes on anisotropic grids;
- :mod:`.centerlines` -- ridge non-maximum suppression, sub-voxel centerlines, bias-corrected radius from scale;
- :mod:`.resample` -- radius-weighted voxel-grid resampling to a spacing or a count;
- :mod:`.extract` -- :func:`extract_particles`: the whole step, input checks and the content-addressed cache.
"""

from .centerlines import radius_from_scale
from .extract import DEFAULT_CACHE, ParticleParameters, check_ct, check_mask, extract_particles
from .lungmask import LEFT_LUNG, RIGHT_LUNG, segment_lungs

__all__ = ["DEFAULT_CACHE", "LEFT_LUNG", "RIGHT_LUNG", "ParticleParameters", "check_ct", "check_mask",
           "extract_particles", "radius_from_scale", "segment_lungs"]
