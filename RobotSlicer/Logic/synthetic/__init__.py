"""Synthetic lung data: vessel trees, CT phantoms, breathing motion and the paper's augmentation (mm, LPS).

- :mod:`.trees` -- lung-shaped domains and vessel trees grown by volume partitioning, Murray's law radii;
- :mod:`.breathing` -- a smooth, invertible exhale -> inhale motion with a closed-form Jacobian;
- :mod:`.augmentation` -- the paper's Suppl. A.2 augmentation of vessel clouds (steps 1 to 4.b);
- :mod:`.phantom` -- chest CT volumes rendered from a tree, lung masks;
- :mod:`.pair` -- an exhale / inhale pair (CTs, masks, landmarks, true centerlines) and its writer;
- :mod:`.picture` -- a PNG of a pair (MIPs with landmarks); ``python -m RobotSlicer.Logic.synthetic`` writes both.
"""

from .augmentation import AugmentationParameters, AugmentedPair, augment_pair, voxel_grid_resample
from .breathing import BreathingMotion, BreathingTransform, warp_volumes
from .grid import VolumeGrid
from .pair import BreathingPair, make_breathing_pair, write_breathing_pair
from .phantom import PhantomParameters, PhantomVolumes, render_ct
from .trees import Lung, LungPair, VesselTree, grow_tree

__all__ = [
    "AugmentationParameters", "AugmentedPair", "BreathingMotion", "BreathingPair", "BreathingTransform", "Lung",
    "LungPair", "PhantomParameters", "PhantomVolumes", "VesselTree", "VolumeGrid", "augment_pair", "grow_tree",
    "make_breathing_pair", "render_ct", "voxel_grid_resample", "warp_volumes", "write_breathing_pair",
]
