"""Readers and writers of volumes, vessel clouds, landmarks and transforms; every coordinate conversion lives here.

Inside the library, coordinates are millimetres in LPS; every file written states its coordinate system; a file read
without one gets the documented default and a warning. Writers write to a temporary name beside the target and rename,
so a failure leaves no partial file. See the modules for the formats:

- :mod:`.volumes` -- :class:`Volume`, :class:`ImageGeometry`, SimpleITK formats, DICOM series, DIR-Lab ``.img``;
- :mod:`.clouds` -- vessel clouds (``.vtk``, ``.vtp``, ``.csv``, ``.npz``), CIP particle radius, the RobOT authors'
  synthetic vessel pair;
- :mod:`.landmarks` -- ``.csv``, ``.fcsv``, ``.mrk.json``, DIR-Lab ``.txt``;
- :mod:`.transforms` -- ITK displacement fields (``.h5``, ``.nrrd``) and affine files, resampling convention.
"""

from .clouds import CLOUD_SUFFIXES, cip_vessel_radius, read_cloud, read_synthetic_vessel_pair, write_cloud
from .files import atomic_output, ras_to_lps
from .landmarks import LANDMARK_SUFFIXES, read_landmarks, write_landmarks
from .transforms import DisplacementField, read_transform, write_transform
from .volumes import (
    DIRLAB_COPD,
    DirLabCase,
    ImageGeometry,
    Volume,
    dirlab_geometry,
    dirlab_like_geometry,
    read_dirlab_image,
    read_volume,
    read_volume_geometry,
    write_volume,
)

__all__ = [
    "CLOUD_SUFFIXES", "DIRLAB_COPD", "DirLabCase", "DisplacementField", "ImageGeometry", "LANDMARK_SUFFIXES",
    "Volume", "atomic_output", "cip_vessel_radius", "dirlab_geometry", "dirlab_like_geometry", "ras_to_lps",
    "read_cloud", "read_dirlab_image", "read_landmarks", "read_synthetic_vessel_pair", "read_transform",
    "read_volume", "read_volume_geometry", "write_cloud", "write_landmarks", "write_transform", "write_volume",
]
