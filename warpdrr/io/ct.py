"""``load_ct``: a real CT (NIfTI file or DICOM series) -> :class:`warpdrr.Volume` in warpdrr's frame.

Pipeline, each step a small function below:

1. read the file(s) -> HU array and RAS affine (:mod:`warpdrr.io.readers`; slope / intercept applied);
2. reorder and flip the array axes to the storage convention of :class:`warpdrr.Volume` (axis 0
   anterior -> posterior, axis 1 superior -> inferior, axis 2 patient's right -> left), whatever the
   file's orientation (RAS, LPS, LAS, sagittal or coronal acquisitions ...);
3. HU -> linear attenuation per mm (:func:`hu_to_mu`, documented there);
4. optional mask: label ids of a label map on the same grid (``labels`` + ``keep``) or an HU threshold;
   masked-out voxels become air (mu = 0), as the authors' ``CT * (seg > 0)``;
5. crop to the mask's bounding box plus ``margin`` mm, and resample (trilinear, anti-aliased) onto an
   isotropic cube of ``shape``^3 voxels centred on that box.

Oblique scans (direction cosines not along the patient axes) are resampled exactly through the affine
in step 5, so step 2 only snaps to the nearest axes and step 5 removes the residual rotation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch
from scipy import ndimage

from ..geometry import Volume
from .readers import read_image

__all__ = ["load_ct", "hu_to_mu", "MU_WATER", "STORAGE_FROM_RAS", "TOTALSEGMENTATOR_PELVIS"]

# Linear attenuation of water at ~70 keV effective energy, 1/mm (NIST XCOM: 0.193 cm^2/g * 1 g/cm^3;
# nanodrr and DiffDRR use the same order of magnitude).
MU_WATER = 0.0192

# TotalSegmentator "total" task ids of the pelvis as the paper renders it: sacrum, S1, L5,
# femur_left, femur_right, hip_left, hip_right.
TOTALSEGMENTATOR_PELVIS = (25, 26, 27, 75, 76, 77, 78)

# Storage coordinates q = (q0, q1, q2) mm along (posterior, inferior, patient's left) from RAS (x, y, z):
# q0 = -y, q1 = -z, q2 = -x.
STORAGE_FROM_RAS = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def hu_to_mu(hu, mu_water: float = MU_WATER, hu_floor: float | None = None) -> np.ndarray:
    """Hounsfield units -> linear attenuation coefficient, 1/mm (float32).

    ``mu = mu_water * (1 + HU / 1000)``: the definition of HU inverted, linear in HU (water 0 HU ->
    mu_water, air -1000 HU -> 0, dense cortical bone ~1500 HU -> 2.5 mu_water ~ 0.048 /mm).

    Part of the mapping, not a silent loss: HU below -1000 (reconstruction noise in air, scanners'
    -2048 / -3024 padding outside the field of view) would give a physically impossible negative
    attenuation and map to 0 (air). With ``hu_floor`` (the authors used -130, which removes fat and
    air and leaves soft tissue and bone), every voxel below ``hu_floor`` HU also maps to 0.
    """
    hu = np.asarray(hu, dtype=np.float32)
    if not (isinstance(mu_water, (int, float)) and math.isfinite(mu_water) and mu_water > 0):
        raise ValueError(f"mu_water must be a positive attenuation in 1/mm, got {mu_water!r}")
    mu = np.float32(mu_water) * (1.0 + hu / np.float32(1000.0))
    mu = np.maximum(mu, np.float32(0.0))
    if hu_floor is not None:
        if not (isinstance(hu_floor, (int, float)) and math.isfinite(hu_floor)):
            raise ValueError(f"hu_floor must be a finite HU value or None, got {hu_floor!r}")
        mu = np.where(hu < hu_floor, np.float32(0.0), mu)
    return mu.astype(np.float32, copy=False)


def _to_storage_axes(data: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Permute / flip array axes so that they run (nearly) posterior, inferior, patient's left.

    Returns the reordered array (a view) and the affine of the new index order, still to RAS mm.
    """
    import nibabel.orientations as nio

    start = nio.io_orientation(affine)
    # nibabel's axis codes name the direction each axis points *towards*.
    target = nio.axcodes2ornt(("P", "I", "L"))
    transform = nio.ornt_transform(start, target)
    out = nio.apply_orientation(data, transform)
    new_affine = affine @ nio.inv_ornt_aff(transform, data.shape)
    return out, new_affine


def _read_labels(labels, shape: tuple, affine: np.ndarray) -> np.ndarray:
    """Label map (path or array) -> integer array on the storage-ordered CT grid, or ValueError."""
    if isinstance(labels, (np.ndarray, torch.Tensor)):
        arr = labels.detach().cpu().numpy() if isinstance(labels, torch.Tensor) else labels
        if arr.shape != shape:
            raise ValueError(
                f"label array has shape {arr.shape} but the CT (in storage order, posterior/inferior/left) "
                f"has {shape}; pass a label map file to have its affine checked and reoriented"
            )
        lab, lab_affine = arr, affine
    else:
        raw, raw_affine = read_image(labels)
        lab, lab_affine = _to_storage_axes(raw, raw_affine)
        if lab.shape != shape or not np.allclose(lab_affine, affine, atol=1e-3, rtol=1e-5):
            raise ValueError(
                f"label map {str(labels)!r} is on another grid than the CT: shape {lab.shape} vs {shape}, "
                f"affine\n{np.round(lab_affine, 4)}\nvs\n{np.round(affine, 4)}\n(resample it onto the CT grid first)"
            )
    if not np.isfinite(lab).all():
        raise ValueError("label map contains NaN or infinite values")
    rounded = np.rint(lab)
    if not np.allclose(lab, rounded, atol=1e-3):
        raise ValueError("label map holds non-integer values: is it a label map (not a CT or a probability map)?")
    return rounded.astype(np.int64)


def _bone_mask(hu, labels, keep, threshold_hu, affine) -> np.ndarray | None:
    if labels is None:
        if keep is not None:
            raise ValueError("keep=... selects label ids, so it needs labels=<label map>")
        if threshold_hu is None:
            return None
        mask = hu >= threshold_hu
        if not mask.any():
            raise ValueError(f"threshold_hu={threshold_hu} keeps nothing: the CT's maximum is {hu.max():.0f} HU")
        return mask
    if threshold_hu is not None:
        raise ValueError("give either labels (with keep) or threshold_hu, not both")
    lab = _read_labels(labels, hu.shape, affine)
    present = np.unique(lab)
    if keep is None:
        mask = lab > 0  # the authors' CT * (seg > 0)
        if not mask.any():
            raise ValueError("the label map has no positive label: the mask keeps nothing")
        return mask
    if isinstance(keep, (int, np.integer)):
        keep = (int(keep),)
    if not isinstance(keep, Iterable):
        raise TypeError(f"keep must be a label id or a sequence of label ids, got {type(keep).__name__}")
    keep = tuple(int(k) for k in keep)
    if len(keep) == 0:
        raise ValueError("keep is empty: the mask would keep nothing")
    mask = np.isin(lab, keep)
    if not mask.any():
        raise ValueError(f"none of the labels {list(keep)} occurs in the label map (present: {present.tolist()})")
    return mask


def _crop_box(mask: np.ndarray | None, shape, affine) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) in storage coordinates q, mm, of the mask's voxels (or the whole grid),
    including each voxel's footprint of half a voxel around its centre."""
    if mask is None:
        lo_idx, hi_idx = np.zeros(3), np.array(shape, dtype=float) - 1
    else:
        nz = np.nonzero(mask.any((1, 2)))[0], np.nonzero(mask.any((0, 2)))[0], np.nonzero(mask.any((0, 1)))[0]
        lo_idx = np.array([a[0] for a in nz], dtype=float)
        hi_idx = np.array([a[-1] for a in nz], dtype=float)
    corners = np.array(
        [[(lo_idx if b == 0 else hi_idx)[a] + (0.5 if b else -0.5) for a, b in enumerate(bits)]
         for bits in np.ndindex(2, 2, 2)]
    )
    q = (STORAGE_FROM_RAS @ (affine[:3, :3] @ corners.T + affine[:3, 3:4])).T
    return q.min(0), q.max(0)


def load_ct(
    path,
    labels=None,
    keep=None,
    shape: int = 128,
    *,
    threshold_hu: float | None = None,
    margin: float = 10.0,
    spacing: float | None = None,
    hu_floor: float | None = None,
    mu_water: float = MU_WATER,
    antialias: bool = True,
    series_uid: str | None = None,
    return_affine: bool = False,
):
    """Load a CT into a :class:`warpdrr.Volume` of linear attenuation (1/mm) in warpdrr's frame.

    The result is stored as :class:`warpdrr.Volume` documents (axis 0 anterior -> posterior, axis 1
    superior -> inferior, axis 2 patient's right -> left), so the identity pose renders an AP view with
    the head towards image row 0 and the patient's right on the image's left, whatever the file's
    orientation. It is an isotropic cube of ``shape``^3 voxels centred on the crop box.

    Args:
        path: a NIfTI file (``.nii``, ``.nii.gz``, anything nibabel reads) or a folder holding one DICOM
            series (one slice per file; the slope / intercept of each slice is applied).
        labels: optional label map on the CT's voxel grid: a file (its affine must match the CT's, up
            to axis order) or an integer array already in storage order with the returned shape
            conventions (posterior, inferior, left) of the CT grid.
        keep: label ids to keep (e.g. :data:`TOTALSEGMENTATOR_PELVIS`); default with ``labels``: every
            positive label (the authors' ``CT * (seg > 0)``). Voxels outside the mask become air (0).
        shape: voxels per side of the output cube.
        threshold_hu: instead of ``labels``, keep voxels at or above this HU (e.g. 200 for bone).
        margin: mm added on every side of the mask's bounding box before cropping (default 10 mm).
        spacing: output voxel size in mm. Default: the crop box's longest side divided by ``shape``
            (shorter sides are padded with air). If given, the cube has side ``shape * spacing`` mm and
            a ValueError is raised when the crop box does not fit in it (nothing is cut off silently).
        hu_floor: HU below which voxels become air; None (default) keeps everything above -1000 HU;
            the authors used -130. See :func:`hu_to_mu`.
        mu_water: attenuation of water, 1/mm (default 0.0192, ~70 keV).
        antialias: Gaussian pre-filter (sigma = (zoom - 1) / 2 source voxels) along axes that are
            downsampled, so that thin cortices do not alias into the coarse grid.
        series_uid: pick one series from a DICOM folder that holds several.
        return_affine: also return the 4x4 matrix mapping the Volume frame (x, y, z) mm, origin at the
            grid centre (see :class:`warpdrr.Volume`), to the file's RAS world mm, to place landmarks.

    Returns:
        :class:`warpdrr.Volume` (CPU, float32), or ``(volume, world_from_volume)`` with ``return_affine``.

    Raises:
        FileNotFoundError: ``path`` or ``labels`` does not exist.
        ValueError: an unreadable or corrupt file, an image that is not 3-D, a label map on another grid,
            a mask that keeps nothing, a DICOM folder with mixed series, a crop that does not fit
            ``spacing``, bad option values.
    """
    if not isinstance(shape, (int, np.integer)) or isinstance(shape, bool) or shape < 2:
        raise ValueError(f"shape must be an integer number of voxels per side >= 2, got {shape!r}")
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a non-negative number of mm, got {margin!r}")
    if spacing is not None and not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive number of mm or None, got {spacing!r}")

    raw, raw_affine = read_image(path, series_uid=series_uid)
    hu, affine = _to_storage_axes(raw, raw_affine)
    mask = _bone_mask(hu, labels, keep, threshold_hu, affine)
    mu = hu_to_mu(hu, mu_water=mu_water, hu_floor=hu_floor)
    if mask is not None:
        mu = np.where(mask, mu, np.float32(0.0))
        if not (mu > 0).any():
            raise ValueError("the mask keeps only voxels of zero attenuation (all below hu_floor or -1000 HU)")

    lo, hi = _crop_box(mask, hu.shape, affine)
    lo, hi = lo - margin, hi + margin
    centre = (lo + hi) / 2
    side = float((hi - lo).max())
    if spacing is None:
        spacing = side / shape
    elif shape * spacing < side - 1e-6:
        raise ValueError(
            f"the crop box (mask plus {margin} mm margin) is {np.round(hi - lo, 1).tolist()} mm but a cube of "
            f"{shape} voxels of {spacing} mm is only {shape * spacing:.1f} mm: raise spacing or shape, or lower margin"
        )

    # Output voxel (k, i, j) centre in storage coordinates, then in source voxel indices.
    ticks = (np.arange(shape) - (shape - 1) / 2) * spacing
    # Affine part: source index = A_lin @ q + a_off, with q = centre + (ticks_k, ticks_i, ticks_j).
    ras_from_storage = np.linalg.inv(STORAGE_FROM_RAS)
    inv_affine = np.linalg.inv(affine)
    lin = inv_affine[:3, :3] @ ras_from_storage
    off = inv_affine[:3, 3]

    # Only the part of the source the cube reaches is filtered and sampled (real CTs are large).
    cube = np.array([[ticks[0] if b == 0 else ticks[-1] for b in bits] for bits in np.ndindex(2, 2, 2)]) + centre
    src = (lin @ cube.T).T + off
    zoom = spacing / np.sqrt((affine[:3, :3] ** 2).sum(0))  # output voxel / source voxel, per source axis
    sigma = np.where(zoom > 1, (zoom - 1) / 2, 0.0) if antialias else np.zeros(3)
    pad = np.ceil(3 * sigma + 2).astype(int)
    start = np.clip(np.floor(src.min(0)).astype(int) - pad, 0, np.array(hu.shape) - 1)
    stop = np.clip(np.ceil(src.max(0)).astype(int) + pad + 1, 1, np.array(hu.shape))
    if (stop <= start).any():
        raise ValueError("the crop box lies outside the CT grid")  # cannot happen for a box from the grid
    sub = np.ascontiguousarray(mu[start[0]:stop[0], start[1]:stop[1], start[2]:stop[2]])
    if sigma.any():
        sub = ndimage.gaussian_filter(sub, sigma=sigma, mode="constant", cval=0.0)

    qk, qi, qj = np.meshgrid(ticks + centre[0], ticks + centre[1], ticks + centre[2], indexing="ij")
    q = np.stack([qk.ravel(), qi.ravel(), qj.ravel()])
    coords = lin @ q + (off - start)[:, None]
    # "grid-constant": trilinear towards air beyond the outermost voxel centres, as Volume interpolates.
    values = ndimage.map_coordinates(sub, coords, order=1, mode="grid-constant", cval=0.0, prefilter=False)
    values = values.reshape(shape, shape, shape).astype(np.float32)
    if not (values > 0).any():
        raise ValueError("the resampled volume is empty (all air)")
    volume = Volume(values, (spacing, spacing, spacing))
    if not return_affine:
        return volume
    # Volume frame (x, y, z) = (q2, q1, q0) - centre; RAS = ras_from_storage @ q.
    storage_from_volume = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    world = np.eye(4)
    world[:3, :3] = ras_from_storage @ storage_from_volume
    world[:3, 3] = ras_from_storage @ centre
    return volume, world
