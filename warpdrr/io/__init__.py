"""Reading what warpdrr works on: CTs (NIfTI, DICOM series) and radiographs (DICOM DX/CR/XA/RF, images).

:func:`load_ct` turns a CT into a :class:`warpdrr.Volume` (attenuation and HU) in warpdrr's frame,
optionally with a :class:`warpdrr.LabelMap` of its segmented structures; :func:`hu_to_mu` documents
the HU -> attenuation mapping; :func:`read_image` returns the raw HU array and its RAS affine for
users who need the file's grid. :func:`read_xray` turns a radiograph into a line-integral image and
the :class:`warpdrr.Geometry` of the C-arm that took it.
"""

from .ct import (
    DEFAULT_MAX_BYTES,
    MU_WATER,
    LabelMapError,
    STORAGE_FROM_RAS,
    TOTALSEGMENTATOR_PELVIS,
    estimate_load_bytes,
    hu_to_mu,
    label_ids,
    load_ct,
    whole_ct_on_grid,
)
from .readers import read_dicom_series, read_image, read_nifti, verify_compressed
from .totalsegmentator import TOTALSEGMENTATOR_IDS, TOTALSEGMENTATOR_NAMES
from .xray import read_xray, resample_xray

__all__ = [
    "load_ct",
    "whole_ct_on_grid",
    "read_xray",
    "resample_xray",
    "hu_to_mu",
    "label_ids",
    "LabelMapError",
    "estimate_load_bytes",
    "read_image",
    "read_nifti",
    "read_dicom_series",
    "verify_compressed",
    "MU_WATER",
    "STORAGE_FROM_RAS",
    "TOTALSEGMENTATOR_PELVIS",
    "TOTALSEGMENTATOR_NAMES",
    "TOTALSEGMENTATOR_IDS",
    "DEFAULT_MAX_BYTES",
]
