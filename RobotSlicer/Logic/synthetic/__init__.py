"""Synthetic lung data: vessel trees, CT phantoms, breathing motion and the paper's augmentation (mm, LPS).

- :mod:`.trees` -- lung-shaped domains and vessel trees grown by volume partitioning, Murray's law radii;
- :mod:`.breathing` -- a smooth, invertible exhale -> inhale motion with a closed-form Jacobian;
- :mod:`.augmentation` -- the paper's Suppl. A.2 augmentation of vessel clouds (steps 1 to 4.b);
- :mod:`.phantom` -- chest CT volumes rendered from a tree, lung masks;
- :mod:`.pair` -- an exhale / inhale pair (CTs, masks, landmarks, true centerlines) and its writer.
"""

from .augmentation import AugmentationParameters, AugmentedPair, augment_pair, voxel_grid_resample
from .breathing import BreathingMotion
from .grid import VolumeGrid
from .trees import Lung, LungPair, VesselTree, grow_tree

__all__ = [
    "AugmentationParameters", "AugmentedPair", "BreathingMotion", "Lung", "LungPair", "VesselTree", "VolumeGrid",
    "augment_pair", "grow_tree", "voxel_grid_resample",
]
