"""``load_ct``: a real CT (NIfTI file or DICOM series) -> :class:`warpdrr.Volume` in warpdrr's frame.

Pipeline, each step a small function below:

1. estimate the memory the call needs and refuse it above ``max_bytes`` before allocating anything
   (the output from ``shape``; the input from the file's header);
2. read the file(s) -> HU array and RAS affine (:mod:`warpdrr.io.readers`: compressed data verified
   in full, slope / intercept applied, DICOM series checked for geometry and for one acquisition);
3. reorder and flip the array axes to the storage convention of :class:`warpdrr.Volume` (axis 0
   anterior -> posterior, axis 1 superior -> inferior, axis 2 patient's right -> left), whatever the
   file's orientation (RAS, LPS, LAS, sagittal or coronal acquisitions ...);
4. optional mask: label ids or TotalSegmentator names of a label map on the same grid (``labels`` +
   ``keep``) or an HU threshold; masked-out voxels become air (-1000 HU, mu = 0), as the authors'
   ``CT * (seg > 0)``;
5. crop to the mask's bounding box plus ``margin`` mm, and resample (trilinear, anti-aliased) onto an
   isotropic cube of ``shape``^3 voxels centred on that box: the HU (``Volume.hu``), and from them
   the attenuation (``Volume.values``, :func:`hu_to_mu`); optionally each kept structure's
   occupancy (a :class:`warpdrr.LabelMap`).

Oblique scans (direction cosines not along the patient axes) are resampled exactly through the affine
in step 5, so step 3 only snaps to the nearest axes and step 5 removes the residual rotation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from ..geometry import Volume
from ..labels import LabelMap
from .readers import read_image
from .totalsegmentator import TOTALSEGMENTATOR_IDS, TOTALSEGMENTATOR_PELVIS

__all__ = [
    "load_ct",
    "whole_ct_on_grid",
    "hu_to_mu",
    "label_ids",
    "LabelMapError",
    "estimate_load_bytes",
    "MU_WATER",
    "STORAGE_FROM_RAS",
    "TOTALSEGMENTATOR_PELVIS",
    "DEFAULT_MAX_BYTES",
]

# Linear attenuation of water at ~70 keV effective energy, 1/mm (NIST XCOM: 0.193 cm^2/g * 1 g/cm^3;
# nanodrr and DiffDRR use the same order of magnitude).
MU_WATER = 0.0192

# Storage coordinates q = (q0, q1, q2) mm along (posterior, inferior, patient's left) from RAS (x, y, z):
# q0 = -y, q1 = -z, q2 = -x.
STORAGE_FROM_RAS = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])

# load_ct refuses a call that would need more memory than this (bytes), unless max_bytes is raised.
DEFAULT_MAX_BYTES = 4 * 2**30

# Bytes per voxel of the file held at once while loading: the float32 HU, the file's own dtype while
# nibabel converts it, the air mask, the cropped and filtered copies and (with labels) the label
# array and its masks. Bounds measured with tracemalloc on the real CT
# (tests/test_bad_input_io.py::test_memory_estimate_bounds_the_peak_on_the_real_ct).
_SOURCE_BYTES = 36
_SOURCE_BYTES_LABELS = 60
# Output bytes per voxel: float32 attenuation + float32 HU + a float32 or bool temporary
# (+ float32 per label channel).
_OUTPUT_BYTES = 12
# The resampler works in slabs of at most this many output voxels: float64 sample positions and
# source coordinates (48 B) and the float32 samples.
_SLAB_VOXELS = 1 << 20
_SLAB_BYTES = 56


# Above any CT scale: 12-bit scanners stop at 3,071 HU, extended scales for metal at a few 10,000.
MAX_HU = 1.0e6


def check_hu_range(hu: np.ndarray, path) -> None:
    """ValueError naming ``path`` when a voxel exceeds :data:`MAX_HU`: not CT numbers (a corrupt
    file, or values in other units), which would render as images of 1e20 and more."""
    top = float(np.max(hu)) if hu.size else 0.0
    if top > MAX_HU:
        raise ValueError(f"{str(path)!r} has voxel values up to {top:.3g}, above any CT scale ({MAX_HU:g} HU); "
                         "is it a CT in Hounsfield units?")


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
    _check_mu_water(mu_water)
    mu = np.float32(mu_water) * (1.0 + hu / np.float32(1000.0))
    mu = np.maximum(mu, np.float32(0.0))
    if hu_floor is not None:
        _check_hu_floor(hu_floor)
        mu = np.where(hu < hu_floor, np.float32(0.0), mu)
    return mu.astype(np.float32, copy=False)


def _check_mu_water(mu_water) -> None:
    if not (isinstance(mu_water, (int, float)) and not isinstance(mu_water, bool) and math.isfinite(mu_water)
            and mu_water > 0):
        raise ValueError(f"mu_water must be a positive attenuation in 1/mm, got {mu_water!r}")


def _check_hu_floor(hu_floor) -> None:
    if not (isinstance(hu_floor, (int, float)) and not isinstance(hu_floor, bool) and math.isfinite(hu_floor)):
        raise ValueError(f"hu_floor must be a finite HU value or None, got {hu_floor!r}")


def label_ids(keep) -> tuple[tuple[int, ...], tuple[str | None, ...]]:
    """``keep`` -> (label ids, the name each was given by or None), or TypeError / ValueError.

    ``keep`` is a label id (a Python or numpy integer >= 1), a TotalSegmentator "total" name (e.g.
    ``"sacrum"``, see :mod:`warpdrr.io.totalsegmentator`), or a sequence of those. Nothing else is
    guessed at: a string of digits (``"25"`` is not label 25, nor labels 2 and 5), a bool, a float
    or an unknown name is an error.
    """
    if isinstance(keep, torch.Tensor):
        if keep.is_floating_point() or keep.dtype == torch.bool:
            raise TypeError(f"keep must hold integer label ids, got a {keep.dtype} tensor")
        keep = keep.reshape(-1).tolist()
    elif isinstance(keep, np.ndarray):
        if not np.issubdtype(keep.dtype, np.integer):
            raise TypeError(f"keep must hold integer label ids, got a {keep.dtype} array")
        keep = keep.reshape(-1).tolist()
    items = [keep] if isinstance(keep, (str, int, np.integer, bool, np.bool_, float)) else keep
    if not isinstance(items, Iterable):
        raise TypeError(f"keep must be a label id, a label name or a sequence of them, got {type(keep).__name__}")
    ids, names = [], []
    for item in items:
        if isinstance(item, (bool, np.bool_)):
            raise TypeError(f"keep={item!r}: a label id must be an integer, not a bool")
        if isinstance(item, (int, np.integer)):
            if item < 1:
                raise ValueError(f"keep={int(item)}: label ids start at 1 (0 is the background)")
            ids.append(int(item))
            names.append(None)
        elif isinstance(item, str):
            if item.strip().lstrip("+-").isdigit():
                raise ValueError(
                    f"keep={item!r} is a string: give label ids as integers (keep={int(item)}) or structures by "
                    "TotalSegmentator name (e.g. 'sacrum')"
                )
            if item not in TOTALSEGMENTATOR_IDS:
                close = [n for n in TOTALSEGMENTATOR_IDS if item.lower().replace(" ", "_") in n.lower()][:5]
                more = f"; did you mean {close}?" if close else " (see warpdrr.io.totalsegmentator.TOTALSEGMENTATOR_NAMES)"
                raise ValueError(f"keep={item!r} is not a TotalSegmentator label name{more}")
            ids.append(TOTALSEGMENTATOR_IDS[item])
            names.append(item)
        else:
            raise TypeError(f"keep must hold label ids (integers) or label names (strings), got {item!r}")
    if not ids:
        raise ValueError("keep is empty: the mask would keep nothing")
    seen: dict[int, str | None] = {}
    for i, n in zip(ids, names):
        seen.setdefault(i, n)
    return tuple(seen), tuple(seen.values())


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


class LabelMapError(ValueError):
    """A problem with the label map ``load_ct`` was given (``option`` "labels") or with the labels
    ``keep`` asks of it ("keep"), so that a caller can name its own input at fault."""

    def __init__(self, message: str, option: str = "labels") -> None:
        super().__init__(message)
        self.option = option


# A label map has a few labels (TotalSegmentator: 117); an image stored as integers has thousands of values.
_MAX_DISTINCT_LABELS = 1000


def _read_labels(labels, shape: tuple, affine: np.ndarray, ct_path=None, **read_options) -> np.ndarray:
    """Label map (path or array) -> integer array on the storage-ordered CT grid, or ValueError."""
    if isinstance(labels, (np.ndarray, torch.Tensor)):
        arr = labels.detach().cpu().numpy() if isinstance(labels, torch.Tensor) else labels
        if arr.shape != shape:
            raise ValueError(
                f"label array has shape {arr.shape} but the CT (in storage order, posterior/inferior/left) "
                f"has {shape}; pass a label map file to have its affine checked and reoriented"
            )
        lab, lab_affine = arr, affine
        where = "the label array"
    else:
        if ct_path is not None and Path(labels).exists() and Path(ct_path).exists():
            if Path(labels).resolve() == Path(ct_path).resolve():
                raise ValueError(f"labels={str(labels)!r} is the CT file itself, not a label map")
        raw, raw_affine = read_image(labels, **read_options)
        lab, lab_affine = _to_storage_axes(raw, raw_affine)
        if lab.shape != shape or not np.allclose(lab_affine, affine, atol=1e-3, rtol=1e-5):
            apart = float(np.abs(lab_affine - affine).max()) if lab.shape == shape else None
            raise ValueError(
                f"label map {str(labels)!r} is on another grid than the CT: "
                + (f"shape {lab.shape} vs {shape}" if apart is None else f"affines up to {apart:.4g} mm apart")
                + "; resample it onto the CT grid first"
            )
        where = f"label map {str(labels)!r}"
    if not np.isfinite(lab).all():
        raise ValueError(f"{where} contains NaN or infinite values")
    rounded = np.rint(lab)
    if not np.allclose(lab, rounded, atol=1e-3):
        raise ValueError(f"{where} holds non-integer values: is it a label map (not a CT or a probability map)?")
    low = float(rounded.min())
    if low < 0:
        raise ValueError(f"{where} holds negative values (down to {low:g}): is it a CT (HU) rather than a label map?")
    values = np.unique(rounded)
    if values.size > _MAX_DISTINCT_LABELS:
        raise ValueError(
            f"{where} holds {values.size:,} distinct values, more than any label map "
            f"(TotalSegmentator writes at most 118): is it an image rather than a label map?"
        )
    return rounded.astype(np.int32)


def _bone_mask(hu, labels, keep, threshold_hu, affine, ct_path=None, **read_options):
    """(mask or None, label array or None, kept ids, their names)."""
    if labels is None:
        if keep is not None:
            raise ValueError("keep=... selects label ids, so it needs labels=<label map>")
        if threshold_hu is None:
            return None, None, (), ()
        if not (isinstance(threshold_hu, (int, float)) and not isinstance(threshold_hu, bool)
                and math.isfinite(threshold_hu)):
            raise ValueError(f"threshold_hu must be a finite HU value or None, got {threshold_hu!r}")
        mask = hu >= threshold_hu
        if not mask.any():
            raise ValueError(f"threshold_hu={threshold_hu} keeps nothing: the CT's maximum is {hu.max():.0f} HU")
        return mask, None, (), ()
    if threshold_hu is not None:
        raise ValueError("give either labels (with keep) or threshold_hu, not both")
    ids, names = (None, None) if keep is None else label_ids(keep)  # before reading: bad keep costs nothing
    try:
        lab = _read_labels(labels, hu.shape, affine, ct_path=ct_path, **read_options)
    except ValueError as exc:
        raise LabelMapError(str(exc)) from exc
    present = np.unique(lab)
    if keep is None:
        mask = lab > 0  # the authors' CT * (seg > 0)
        if not mask.any():
            raise LabelMapError("the label map has no positive label: the mask keeps nothing")
        ids = tuple(int(i) for i in present if i > 0)
        return mask, lab, ids, (None,) * len(ids)
    mask = np.isin(lab, ids)
    if not mask.any():
        raise LabelMapError(f"none of the labels {list(ids)} occurs in the label map (present: {present.tolist()})",
                            option="keep")
    return mask, lab, ids, names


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


def estimate_load_bytes(shape: int, source_voxels: int = 0, label_channels: int = 0, labels: bool = False) -> int:
    """Bytes :func:`load_ct` holds at its peak for an output cube of ``shape``^3 voxels from a file of
    ``source_voxels`` voxels, with ``label_channels`` structures resampled (``return_labels``) and
    ``labels`` telling whether a label map is read. An estimate for refusing huge calls early."""
    out = shape**3 * (_OUTPUT_BYTES + 4 * label_channels)
    src = source_voxels * (_SOURCE_BYTES_LABELS if labels else _SOURCE_BYTES)
    return int(out + src + min(shape**3, _SLAB_VOXELS) * _SLAB_BYTES)


class _Resampler:
    """Trilinear (anti-aliased) resampling of arrays on the storage grid onto the output cube."""

    def __init__(self, affine, grid_shape, centre, spacing, shape, antialias):
        ticks = (np.arange(shape) - (shape - 1) / 2) * spacing
        # source index = lin @ q + off, with q = centre + (ticks_k, ticks_i, ticks_j) in storage mm.
        inv_affine = np.linalg.inv(affine)
        self.lin = inv_affine[:3, :3] @ np.linalg.inv(STORAGE_FROM_RAS)
        off = inv_affine[:3, 3]
        self.ticks, self.centre, self.shape = ticks, centre, shape
        # Only the part of the source the cube reaches is filtered and sampled (real CTs are large).
        cube = np.array([[ticks[0] if b == 0 else ticks[-1] for b in bits] for bits in np.ndindex(2, 2, 2)]) + centre
        src = (self.lin @ cube.T).T + off
        zoom = spacing / np.sqrt((affine[:3, :3] ** 2).sum(0))  # output voxel / source voxel, per source axis
        self.sigma = np.where(zoom > 1, (zoom - 1) / 2, 0.0) if antialias else np.zeros(3)
        pad = np.ceil(3 * self.sigma + 2).astype(int)
        limit = np.array(grid_shape)
        self.start = np.clip(np.floor(src.min(0)).astype(int) - pad, 0, limit - 1)
        self.stop = np.clip(np.ceil(src.max(0)).astype(int) + pad + 1, 1, limit)
        if (self.stop <= self.start).any():
            raise ValueError("the crop box lies outside the CT grid")  # cannot happen for a box from the grid
        self.off = off - self.start

    def crop(self, array: np.ndarray) -> np.ndarray:
        a, b = self.start, self.stop
        return array[a[0]:b[0], a[1]:b[1], a[2]:b[2]]

    def __call__(self, sub: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Resample ``sub`` (a :meth:`crop`, zero outside) into ``out`` (shape^3 float32), slab by slab."""
        sub = np.ascontiguousarray(sub, dtype=np.float32)
        if self.sigma.any():
            sub = ndimage.gaussian_filter(sub, sigma=self.sigma, mode="constant", cval=0.0)
        n = self.shape
        rows = max(1, _SLAB_VOXELS // (n * n))
        qi, qj = np.meshgrid(self.ticks + self.centre[1], self.ticks + self.centre[2], indexing="ij")
        q = np.empty((3, rows * n * n))
        for k0 in range(0, n, rows):
            k1 = min(n, k0 + rows)
            m = (k1 - k0) * n * n
            q[0, :m] = np.repeat(self.ticks[k0:k1] + self.centre[0], n * n)
            q[1, :m] = np.tile(qi.ravel(), k1 - k0)
            q[2, :m] = np.tile(qj.ravel(), k1 - k0)
            coords = self.lin @ q[:, :m]
            coords += self.off[:, None]
            # "grid-constant": trilinear towards zero beyond the outermost voxel centres, as Volume interpolates.
            out[k0:k1] = ndimage.map_coordinates(
                sub, coords, order=1, mode="grid-constant", cval=0.0, prefilter=False
            ).reshape(k1 - k0, n, n)
            del coords
        return out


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
    return_labels: bool = False,
    max_bytes: float = DEFAULT_MAX_BYTES,
):
    """Load a CT into a :class:`warpdrr.Volume` of linear attenuation (1/mm) and HU in warpdrr's frame.

    The result is stored as :class:`warpdrr.Volume` documents (axis 0 anterior -> posterior, axis 1
    superior -> inferior, axis 2 patient's right -> left), so the identity pose renders an AP view with
    the head towards image row 0 and the patient's right on the image's left, whatever the file's
    orientation. It is an isotropic cube of ``shape``^3 voxels centred on the crop box. ``Volume.hu``
    holds the resampled CT numbers (HU); ``Volume.values`` is :func:`hu_to_mu` of them. Voxels the
    mask or ``hu_floor`` removes are air in both (-1000 HU, 0 /mm).

    Args:
        path: a NIfTI file (``.nii``, ``.nii.gz``, anything nibabel reads) or a folder holding one DICOM
            series (one slice per file; the slope / intercept of each slice is applied).
        labels: optional label map on the CT's voxel grid: a file (its affine must match the CT's, up
            to axis order) or an integer array already in storage order with the returned shape
            conventions (posterior, inferior, left) of the CT grid. It must look like a label map:
            integer values >= 0 and at most 1000 distinct ones (a CT given here is refused).
        keep: which labels to keep: label ids (integers >= 1), TotalSegmentator "total" names (e.g.
            ``"sacrum"``), or a sequence of either (e.g. :data:`TOTALSEGMENTATOR_PELVIS`); default with
            ``labels``: every positive label (the authors' ``CT * (seg > 0)``). Voxels outside the
            mask become air. Strings of digits and bools are refused (see :func:`label_ids`).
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
        return_labels: also return a :class:`warpdrr.LabelMap` on the output grid: one channel per
            kept label (``keep``'s order, or every positive label present), the fraction of each
            output voxel inside that structure (resampled like the HU). Needs ``labels``.
        max_bytes: refuse (ValueError, before allocating) a call whose estimated peak memory
            (:func:`estimate_load_bytes`) is above this many bytes; default 4 GiB.

    Returns:
        :class:`warpdrr.Volume` (CPU, float32, with ``hu``); with ``return_affine`` and / or
        ``return_labels`` a tuple ``(volume, world_from_volume, label_map)`` of the asked-for items
        in that order.

    Raises:
        FileNotFoundError: ``path`` or ``labels`` does not exist.
        ValueError: an unreadable, corrupt (gzip CRC) or truncated file, a FIFO or device, an image
            that is not 3-D or has a single slice, implausible voxel sizes, a label map on another grid
            or that is not a label map, a mask that keeps nothing, a DICOM folder with mixed series or
            acquisitions or broken geometry, a crop that does not fit ``spacing``, a call above
            ``max_bytes``, bad option values.
        TypeError: ``keep`` of the wrong kind (bool, float, ...).
    """
    if not isinstance(shape, (int, np.integer)) or isinstance(shape, bool) or shape < 2:
        raise ValueError(f"shape must be an integer number of voxels per side >= 2, got {shape!r}")
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a non-negative number of mm, got {margin!r}")
    if spacing is not None and not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive number of mm or None, got {spacing!r}")
    if not (isinstance(max_bytes, (int, float)) and not isinstance(max_bytes, bool) and max_bytes > 0):
        raise ValueError(f"max_bytes must be a positive number of bytes, got {max_bytes!r}")
    _check_mu_water(mu_water)
    if hu_floor is not None:
        _check_hu_floor(hu_floor)
    if return_labels and labels is None:
        raise ValueError("return_labels=True needs labels=<label map>")
    if keep is not None:
        label_ids(keep)  # a bad keep is an error before any file is read
    shape = int(shape)
    channels = len(label_ids(keep)[0]) if (return_labels and keep is not None) else 0
    need = estimate_load_bytes(shape, 0, channels)
    if need > max_bytes:
        raise ValueError(
            f"load_ct(shape={shape}) would need about {need / 2**30:.3g} GiB for its {shape}^3 output "
            f"(attenuation and HU), above the limit of max_bytes={max_bytes / 2**30:.3g} GiB: lower shape "
            "or raise max_bytes"
        )
    per_voxel = (_SOURCE_BYTES_LABELS if labels is not None else _SOURCE_BYTES)
    read_options = dict(max_bytes=max_bytes - need, bytes_per_voxel=per_voxel)

    raw, raw_affine = read_image(path, series_uid=series_uid, **read_options)
    if min(raw.shape) < 2:
        raise ValueError(
            f"{str(path)!r} holds {raw.shape[int(np.argmin(raw.shape))]} slice along an axis (shape {raw.shape}): "
            "a CT volume needs at least 2 voxels along every axis"
        )
    check_hu_range(raw, path)
    hu, affine = _to_storage_axes(raw, raw_affine)
    mask, lab, ids, names = _bone_mask(hu, labels, keep, threshold_hu, affine,
                                       ct_path=None if isinstance(labels, (np.ndarray, torch.Tensor)) else path,
                                       **read_options)
    # Air is -1000 HU: below it (noise, scanner padding), outside the mask and below hu_floor alike.
    air = hu < -1000.0
    if hu_floor is not None:
        air |= hu < hu_floor
    if mask is not None:
        air |= ~mask
    if air.all():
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

    resample = _Resampler(affine, hu.shape, centre, spacing, shape, antialias)
    # HU + 1000 is >= 0 and zero for air, so resampling it with zero outside the grid is resampling
    # HU with air outside; the attenuation is linear in it (hu_to_mu), so it is resampled with it.
    shifted = np.where(resample.crop(air), np.float32(0.0), resample.crop(hu).astype(np.float32) + np.float32(1000.0))
    above_air = resample(shifted, np.empty((shape,) * 3, np.float32))
    del shifted
    if not (above_air > 0).any():
        raise ValueError("the resampled volume is empty (all air)")
    values = above_air * np.float32(mu_water / 1000.0)
    hu_out = above_air
    hu_out -= np.float32(1000.0)
    volume = Volume(values, (spacing, spacing, spacing), hu=hu_out)
    result = [volume]
    if return_affine:
        # Volume frame (x, y, z) = (q2, q1, q0) - centre; RAS = ras_from_storage @ q.
        ras_from_storage = np.linalg.inv(STORAGE_FROM_RAS)
        storage_from_volume = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
        world = np.eye(4)
        world[:3, :3] = ras_from_storage @ storage_from_volume
        world[:3, 3] = ras_from_storage @ centre
        result.append(world)
    if return_labels:
        label_need = estimate_load_bytes(shape, 0, len(ids))
        if label_need > max_bytes:
            raise ValueError(
                f"return_labels with {len(ids)} structures at shape={shape} would need about "
                f"{label_need / 2**30:.3g} GiB, above max_bytes={max_bytes / 2**30:.3g} GiB: pass keep=... to "
                "choose fewer structures, lower shape or raise max_bytes"
            )
        occupancy = np.empty((len(ids), shape, shape, shape), np.float32)
        sub_labels = resample.crop(lab)
        for c, label in enumerate(ids):
            resample((sub_labels == label).astype(np.float32), occupancy[c])
        np.clip(occupancy, 0.0, 1.0, out=occupancy)  # trilinear weights of 0/1 data stay in [0, 1] up to rounding
        result.append(LabelMap(occupancy, volume.spacing, ids,
                               [n if n is not None else f"label {i}" for i, n in zip(ids, names)]))
    return result[0] if len(result) == 1 else tuple(result)


def whole_ct_on_grid(path, grid: Volume, world_from_volume) -> Volume:
    """The whole CT at ``path`` (soft tissue, table and all), resampled trilinearly onto the voxel
    grid of ``grid``: ``grid`` and ``world_from_volume`` (4 x 4, mm) as ``load_ct(...,
    return_affine=True)`` returned them, e.g. for a bone-only volume. Voxels outside the scan get
    -1000 HU (air). The result carries ``hu`` and mu from :func:`hu_to_mu`, so a radiograph of the
    whole CT and a DRR of the bone-only volume share one frame."""
    hu, affine = read_image(path)
    check_hu_range(hu, path)
    d, h, w = grid.shape
    s0, s1, s2 = grid.spacing
    k, i, j = np.meshgrid(np.arange(d), np.arange(h), np.arange(w), indexing="ij")
    xyz = np.stack([(j - (w - 1) / 2) * s2, (i - (h - 1) / 2) * s1, (k - (d - 1) / 2) * s0, np.ones_like(k, float)])
    index = np.linalg.inv(affine) @ np.asarray(world_from_volume) @ xyz.reshape(4, -1)
    values = ndimage.map_coordinates(np.asarray(hu, np.float32), index[:3], order=1, mode="constant", cval=-1000.0)
    values = values.reshape(d, h, w).astype(np.float32)
    mu = torch.from_numpy(np.asarray(hu_to_mu(values), np.float32))
    return Volume(mu, grid.spacing, hu=torch.from_numpy(values))
