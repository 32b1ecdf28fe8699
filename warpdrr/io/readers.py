"""Readers: a NIfTI file or a DICOM series folder -> (array, affine) in patient RAS mm.

Both readers return a float array indexed by voxel (i, j, k) and a 4x4 ``affine`` that maps a voxel
index (i, j, k, 1) to the voxel centre in NIfTI's RAS+ world, mm: +x towards the patient's Right,
+y towards Anterior, +z towards Superior. DICOM's patient frame is LPS, so the
DICOM reader flips x and y. Rescale slope and intercept are applied (nibabel's ``scl_slope`` /
``scl_inter``; DICOM's RescaleSlope / RescaleIntercept, per slice).

Errors name the file and the problem: FileNotFoundError for a missing path, ValueError for a file
that cannot be read, is corrupt, is not 3-D, or a folder holding several DICOM series.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = ["read_image", "read_nifti", "read_dicom_series", "LPS_TO_RAS"]

# DICOM patient coordinates are LPS (+x left, +y posterior, +z superior); NIfTI's are RAS.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def read_image(path, series_uid: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(array, affine): a NIfTI file (any file nibabel reads) or, for a folder, a DICOM series."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such CT file or DICOM folder: {str(path)!r}")
    if path.is_dir():
        return read_dicom_series(path, series_uid=series_uid)
    if series_uid is not None:
        raise ValueError(f"series_uid is only meaningful for a DICOM folder, but {str(path)!r} is a file")
    return read_nifti(path)


def _squeeze_to_3d(data: np.ndarray, path) -> np.ndarray:
    # A trailing singleton "time" axis (x, y, z, 1) is common in NIfTI files; anything else is not a CT.
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{str(path)!r} holds a {data.ndim}-D image of shape {data.shape}; a CT must be 3-D")
    if min(data.shape) < 1:
        raise ValueError(f"{str(path)!r} holds an empty image of shape {data.shape}")
    return data


def read_nifti(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a NIfTI (or other nibabel-readable) image: float32 (I, J, K) values after the header's
    scl_slope / scl_inter, and the RAS affine (nibabel's choice of sform / qform)."""
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such CT file: {str(path)!r}")
    try:
        image = nib.load(str(path))
        # get_fdata applies scl_slope / scl_inter; float32 halves memory and is what Volume stores.
        data = np.asarray(image.get_fdata(dtype=np.float32))
        affine = np.asarray(image.affine, dtype=np.float64)
    except Exception as exc:  # nibabel raises many types (ImageFileError, EOFError, zlib.error, OSError ...)
        raise ValueError(f"cannot read {str(path)!r} as a NIfTI image (corrupt or not an image?): {exc}") from exc
    data = _squeeze_to_3d(data, path)
    _check_affine(affine, path)
    if not np.isfinite(data).all():
        raise ValueError(f"{str(path)!r} contains NaN or infinite voxel values")
    return data, affine


def _check_affine(affine: np.ndarray, path) -> None:
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise ValueError(f"{str(path)!r} has an invalid affine: {affine!r}")
    if abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise ValueError(f"{str(path)!r} has a singular affine (zero voxel size or collapsed axes): {affine[:3, :3]!r}")


def read_dicom_series(folder, series_uid: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read one DICOM CT series from ``folder`` (not recursive): float32 (rows, columns, slices) in
    HU after RescaleSlope / RescaleIntercept, and the RAS affine built from ImagePositionPatient,
    ImageOrientationPatient and PixelSpacing.

    Slices are sorted along the slice normal (row cosine x column cosine) by ImagePositionPatient, not
    by InstanceNumber or file name. Files that are not DICOM (or have no pixel data, such as DICOMDIR)
    are skipped. Raises ValueError when the folder holds no DICOM image, several series (and no
    ``series_uid`` picks one), slices of different size or orientation, duplicate positions, or
    unevenly spaced slices (gaps): those would otherwise be stacked into a wrong geometry.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no such DICOM folder: {str(folder)!r}")
    by_series: dict[str, list] = defaultdict(list)
    for name in sorted(os.listdir(folder)):
        file = folder / name
        if not file.is_file():
            continue
        try:
            ds = pydicom.dcmread(str(file))
        except InvalidDicomError:
            continue  # not a DICOM file (README, thumbnails ...)
        except Exception as exc:
            raise ValueError(f"cannot read DICOM file {str(file)!r} (corrupt?): {exc}") from exc
        if "PixelData" not in ds:
            continue  # DICOMDIR, structured reports, presentation states
        by_series[str(ds.get("SeriesInstanceUID", "<no SeriesInstanceUID>"))].append((file, ds))
    if not by_series:
        raise ValueError(f"no DICOM image files in {str(folder)!r}")
    if series_uid is not None:
        if series_uid not in by_series:
            raise ValueError(f"series {series_uid!r} is not in {str(folder)!r}; it holds {sorted(by_series)}")
        slices = by_series[series_uid]
    elif len(by_series) > 1:
        summary = ", ".join(
            f"{uid} ({len(v)} files, {v[0][1].get('SeriesDescription', 'no description')!s})"
            for uid, v in sorted(by_series.items())
        )
        raise ValueError(
            f"{str(folder)!r} mixes {len(by_series)} DICOM series: {summary}. "
            "Pass series_uid=... to choose one, or put each series in its own folder"
        )
    else:
        slices = next(iter(by_series.values()))

    first_file, first = slices[0]
    for key in ("ImageOrientationPatient", "ImagePositionPatient", "PixelSpacing"):
        for file, ds in slices:
            if key not in ds:
                raise ValueError(f"DICOM file {str(file)!r} has no {key}: cannot place it in patient space")
    orientation = np.array([float(v) for v in first.ImageOrientationPatient])
    row_cos, col_cos = orientation[:3], orientation[3:]
    normal = np.cross(row_cos, col_cos)
    rows, cols = int(first.Rows), int(first.Columns)
    pixel = np.array([float(v) for v in first.PixelSpacing])  # (between rows, between columns) mm
    for file, ds in slices:
        if (int(ds.Rows), int(ds.Columns)) != (rows, cols):
            raise ValueError(
                f"DICOM series in {str(folder)!r} mixes image sizes: {str(first_file)!r} is {rows}x{cols}, "
                f"{str(file)!r} is {int(ds.Rows)}x{int(ds.Columns)}"
            )
        if not np.allclose([float(v) for v in ds.ImageOrientationPatient], orientation, atol=1e-4):
            raise ValueError(f"DICOM series in {str(folder)!r} mixes slice orientations ({str(file)!r})")
        if not np.allclose([float(v) for v in ds.PixelSpacing], pixel, rtol=1e-4):
            raise ValueError(f"DICOM series in {str(folder)!r} mixes pixel spacings ({str(file)!r})")

    positions = np.array([[float(v) for v in ds.ImagePositionPatient] for _, ds in slices])
    depth = positions @ normal
    order = np.argsort(depth, kind="stable")
    slices = [slices[i] for i in order]
    positions, depth = positions[order], depth[order]
    if len(slices) > 1:
        gaps = np.diff(depth)
        if (gaps < 1e-3).any():
            dup = [str(slices[i][0]) for i in np.nonzero(gaps < 1e-3)[0][:2]]
            raise ValueError(f"DICOM series in {str(folder)!r} has two slices at the same position (e.g. {dup})")
        if gaps.max() - gaps.min() > 1e-2 * max(gaps.mean(), 1e-6) + 1e-3:
            raise ValueError(
                f"DICOM series in {str(folder)!r} has unevenly spaced slices (gaps {gaps.min():.3f} to "
                f"{gaps.max():.3f} mm): missing slices or a mixed series"
            )
        step = (positions[-1] - positions[0]) / (len(slices) - 1)
    else:
        thickness = float(first.get("SpacingBetweenSlices", first.get("SliceThickness", 1.0)) or 1.0)
        step = normal * thickness

    volume = np.empty((rows, cols, len(slices)), dtype=np.float32)
    for k, (file, ds) in enumerate(slices):
        try:
            pixels = ds.pixel_array
        except Exception as exc:
            raise ValueError(f"cannot decode the pixel data of {str(file)!r}: {exc}") from exc
        if pixels.ndim != 2:
            raise ValueError(
                f"{str(file)!r} holds a {pixels.ndim}-D pixel array {pixels.shape}; "
                "multi-frame (enhanced) DICOM is not supported, only one slice per file"
            )
        slope = float(ds.get("RescaleSlope", 1.0))
        intercept = float(ds.get("RescaleIntercept", 0.0))
        volume[:, :, k] = pixels.astype(np.float32) * slope + intercept

    # Voxel (r, c, k) sits at IPP_0 + r * dr * col_cos + c * dc * row_cos + k * step (DICOM PS3.3 C.7.6.2.1.1).
    lps = np.eye(4)
    lps[:3, 0] = col_cos * pixel[0]
    lps[:3, 1] = row_cos * pixel[1]
    lps[:3, 2] = step
    lps[:3, 3] = positions[0]
    affine = LPS_TO_RAS @ lps
    _check_affine(affine, folder)
    return volume, affine
