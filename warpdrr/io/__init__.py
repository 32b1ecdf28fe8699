"""Real CT loading: NIfTI and DICOM series -> :class:`warpdrr.Volume` in warpdrr's storage frame.

:func:`load_ct` is the entry point; :func:`hu_to_mu` documents the HU -> attenuation mapping;
:func:`read_image` returns the raw HU array and its RAS affine for users who need the file's grid.
"""

from .ct import MU_WATER, STORAGE_FROM_RAS, TOTALSEGMENTATOR_PELVIS, hu_to_mu, load_ct
from .readers import read_dicom_series, read_image, read_nifti

__all__ = [
    "load_ct",
    "hu_to_mu",
    "read_image",
    "read_nifti",
    "read_dicom_series",
    "MU_WATER",
    "STORAGE_FROM_RAS",
    "TOTALSEGMENTATOR_PELVIS",
]
