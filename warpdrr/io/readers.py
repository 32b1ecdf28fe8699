"""Readers: a NIfTI file or a DICOM series folder -> (array, affine) in patient RAS mm.

Both readers return a float array indexed by voxel (i, j, k) and a 4x4 ``affine`` that maps a voxel
index (i, j, k, 1) to the voxel centre in NIfTI's RAS+ world, mm: +x towards the patient's Right,
+y towards Anterior, +z towards Superior. DICOM's patient frame is LPS, so the
DICOM reader flips x and y. Rescale slope and intercept are applied (nibabel's ``scl_slope`` /
``scl_inter``; DICOM's RescaleSlope / RescaleIntercept, per slice).

What is read is checked before it is used, so that a damaged or inconsistent input is an error
rather than a wrong volume:

* compressed files (gzip, bzip2) are decompressed once in full first, which verifies their CRC;
  nibabel alone reads only as far as the voxels it needs and never reaches the checksum;
* a NIfTI header's spatial unit (metres, microns) is converted to mm, and voxel sizes no CT has
  (below 1 um or above 100 mm) are refused with the sizes named;
* a DICOM series must have unit, orthogonal direction cosines, positive pixel spacing, one frame of
  reference and one acquisition (acquisition numbers and times may not interleave along the slices);
  a file that looks like DICOM but does not parse, or an image object without its pixel data, is an
  error naming the file, never a skipped slice (files that are not DICOM at all are skipped);
* the size is known from the header before the voxels are read, so ``max_bytes`` refuses a huge
  image before allocating it.

Errors name the file and the problem: FileNotFoundError for a missing path, ValueError for a file
that cannot be read, is corrupt, is not 3-D, is a FIFO or device, or a folder holding several DICOM
series.
"""

from __future__ import annotations

import bz2
import gzip
import math
import os
import stat
import struct
import zlib
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = [
    "read_image", "read_nifti", "read_dicom_series", "read_dicom_file", "verify_compressed", "check_regular_file",
    "check_affine", "LPS_TO_RAS",
]

# DICOM patient coordinates are LPS (+x left, +y posterior, +z superior); NIfTI's are RAS.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

# Voxel sizes outside this range (mm) are no CT's: a unit mix-up (metres read as mm) or a broken affine.
PLAUSIBLE_VOXEL_MM = (1e-3, 100.0)

# Direction cosines: length within this of 1 and pairwise dot products below it.
COSINE_TOLERANCE = 1e-3

# Acquisition times (s) that run backwards by more than this along the slice order interleave.
ACQUISITION_TIME_TOLERANCE = 0.5


def _gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.3g} GiB"


def check_regular_file(path, what: str = "file") -> Path:
    """``path`` as a Path if it is an existing regular file; FileNotFoundError if nothing is there,
    ValueError naming the kind of thing it is otherwise (folder, FIFO, socket, device)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"no such {what}: {str(path)!r}") from None
    except OSError as exc:
        raise ValueError(f"cannot access {what} {str(path)!r}: {exc.strerror or exc}") from exc
    if stat.S_ISREG(mode):
        return path
    kind = (
        "a folder" if stat.S_ISDIR(mode)
        else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
        else "a socket" if stat.S_ISSOCK(mode)
        else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
        else "not a regular file"
    )
    raise ValueError(f"{what} {str(path)!r} is {kind}, not a regular file")


def read_image(path, series_uid: str | None = None, *, max_bytes: float | None = None,
               bytes_per_voxel: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """(array, affine): a NIfTI file (any file nibabel reads) or, for a folder, a DICOM series.

    ``max_bytes``: refuse (ValueError) an image whose voxel count times ``bytes_per_voxel`` exceeds
    it, before its voxels are read.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"no such CT file or DICOM folder: {str(path)!r}") from None
    if stat.S_ISDIR(mode):
        return read_dicom_series(path, series_uid=series_uid, max_bytes=max_bytes, bytes_per_voxel=bytes_per_voxel)
    if series_uid is not None:
        raise ValueError(f"series_uid is only meaningful for a DICOM folder, but {str(path)!r} is a file")
    return read_nifti(path, max_bytes=max_bytes, bytes_per_voxel=bytes_per_voxel)


def _squeeze_to_3d(data: np.ndarray, path) -> np.ndarray:
    # A trailing singleton "time" axis (x, y, z, 1) is common in NIfTI files; anything else is not a CT.
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{str(path)!r} holds a {data.ndim}-D image of shape {data.shape}; a CT must be 3-D")
    if min(data.shape) < 1:
        raise ValueError(f"{str(path)!r} holds an empty image of shape {data.shape}")
    return data


def verify_compressed(path) -> None:
    """Decompress a gzip or bzip2 file to its end, so its CRC is checked; no-op for other files.

    Raises ValueError naming the file when the data are corrupt (CRC or length mismatch, invalid
    stream) or truncated. Reads in 1 MiB pieces: memory stays small whatever the file's size.
    """
    path = check_regular_file(path)
    with open(path, "rb") as fh:
        magic = fh.read(3)
    if magic[:2] == b"\x1f\x8b":
        opener, kind = gzip.open, "gzip"
    elif magic == b"BZh":
        opener, kind = bz2.open, "bzip2"
    else:
        return
    try:
        with opener(path, "rb") as stream:
            while stream.read(1 << 20):
                pass
    except EOFError as exc:
        raise ValueError(f"{str(path)!r} is truncated: its {kind} stream ends early ({exc})") from exc
    except (OSError, zlib.error, ValueError) as exc:  # gzip.BadGzipFile is an OSError
        raise ValueError(f"{str(path)!r} is corrupt: its {kind} data fail the integrity check ({exc})") from exc


# NIfTI xyzt_units spatial codes nibabel names -> mm per unit; "unknown" is read as mm (the common case).
_UNIT_MM = {"mm": 1.0, "meter": 1000.0, "micron": 1e-3, "unknown": 1.0}


def _check_nifti1_voxel_size(path: Path) -> None:
    """ValueError for a NIfTI-1 header with a voxel size of 0 and no sform or qform: its affine comes
    from pixdim alone, and nibabel reads a 0 there as 1 mm (with a warning only), so the header's own
    bytes are read here."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rb") as fh:
        raw = fh.read(348)
    if len(raw) < 348:
        return  # nibabel has read the file; whatever it is, it is not a NIfTI-1 header
    for order in "<>":
        if struct.unpack(order + "i", raw[:4])[0] == 348:
            qform_code, sform_code = struct.unpack(order + "hh", raw[252:256])
            pixdim = struct.unpack(order + "8f", raw[76:108])[1:4]
            if qform_code == 0 and sform_code == 0 and 0.0 in pixdim:
                raise ValueError(f"{str(path)!r} has a voxel size of 0 in its header (pixdim {list(pixdim)}) and no "
                                 "sform or qform to take one from")
            return


def read_nifti(path, *, max_bytes: float | None = None, bytes_per_voxel: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Read a NIfTI (or other nibabel-readable) image: float32 (I, J, K) values after the header's
    scl_slope / scl_inter, and the RAS affine in mm (nibabel's choice of sform / qform, scaled from
    the header's spatial unit when it says metres or microns)."""
    import nibabel as nib

    path = check_regular_file(path, "CT file")
    verify_compressed(path)
    try:
        image = nib.load(str(path))
        shape = tuple(int(n) for n in image.shape)
    except Exception as exc:  # nibabel raises many types (ImageFileError, EOFError, zlib.error, OSError ...)
        raise ValueError(f"cannot read {str(path)!r} as a NIfTI image (corrupt or not an image?): {exc}") from exc
    if max_bytes is not None:
        need = math.prod(shape) * bytes_per_voxel
        if need > max_bytes:
            raise ValueError(
                f"{str(path)!r} holds {math.prod(shape):,} voxels {shape}: loading it needs about {_gib(need)}, "
                f"above the limit of {_gib(max_bytes)} (raise max_bytes to allow it)"
            )
    try:
        # get_fdata applies scl_slope / scl_inter; float32 halves memory and is what Volume stores.
        data = np.asarray(image.get_fdata(dtype=np.float32))
        affine = np.asarray(image.affine, dtype=np.float64)
    except Exception as exc:
        raise ValueError(f"cannot read {str(path)!r} as a NIfTI image (corrupt or not an image?): {exc}") from exc
    _check_nifti1_voxel_size(path)
    unit = "unknown"
    if hasattr(image.header, "get_xyzt_units"):
        unit = image.header.get_xyzt_units()[0] or "unknown"
    if unit not in _UNIT_MM:
        raise ValueError(f"{str(path)!r} declares the spatial unit {unit!r}, which warpdrr cannot convert to mm")
    affine = affine.copy()
    affine[:3, :] *= _UNIT_MM[unit]
    data = _squeeze_to_3d(data, path)
    check_affine(affine, path, unit=unit)
    if not np.isfinite(data).all():
        raise ValueError(f"{str(path)!r} contains NaN or infinite voxel values")
    return data, affine


def check_affine(affine: np.ndarray, path, unit: str = "mm") -> None:
    """ValueError naming the problem for an affine no CT has: non-finite, zero or implausible voxel
    sizes (with the header's ``unit``, since a metre affine read as mm is the usual cause), or axes
    that collapse onto each other."""
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise ValueError(f"{str(path)!r} has an invalid affine: {affine!r}")
    sizes = np.sqrt((affine[:3, :3] ** 2).sum(0))
    shown = " x ".join(f"{s:.4g}" for s in sizes)
    if (sizes == 0).any():
        raise ValueError(f"{str(path)!r} has a zero voxel size along axis {int(np.argmin(sizes))} (voxel sizes {shown} mm)")
    lo, hi = PLAUSIBLE_VOXEL_MM
    if sizes.min() < lo or sizes.max() > hi:
        hint = ""
        if sizes.min() < lo:
            hint = f"; is the affine in metres? (the header's spatial unit is {unit!r}, read as mm)" if unit == "unknown" else ""
        raise ValueError(
            f"{str(path)!r} has voxel sizes {shown} mm, outside the {lo:g}-{hi:g} mm of any CT{hint}"
        )
    directions = affine[:3, :3] / sizes
    if abs(np.linalg.det(directions)) < 1e-6:
        raise ValueError(f"{str(path)!r} has axes that collapse onto each other (linearly dependent directions): {affine[:3, :3]!r}")


def _is_image_sop_class(uid) -> bool:
    """True for SOP classes that hold an image (their registered name says so) or an unknown one."""
    if not uid:
        return True
    from pydicom.uid import UID

    name = UID(str(uid)).name
    return name == str(uid) or "Image" in name  # an unregistered UID: assume an image


def read_dicom_file(file: Path):
    """The dataset of a DICOM file, None for a file that is not DICOM at all.

    A file that carries the DICOM signature ("DICM" after the 128-byte preamble), or a DICOM name
    (.dcm, .dicom), but does not parse, is a damaged DICOM file: ValueError naming it.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    with open(file, "rb") as fh:
        head = fh.read(132)
    signed = len(head) == 132 and head[128:132] == b"DICM"
    named = file.suffix.lower() in (".dcm", ".dicom")
    try:
        ds = pydicom.dcmread(str(file))
    except InvalidDicomError as exc:
        # A short file of zeros is a DICOM file cut inside its preamble.
        if signed or named or (head and len(head) < 132 and not head.strip(b"\0")):
            raise ValueError(f"DICOM file {str(file)!r} is truncated or corrupt: {exc}") from exc
        return None
    except Exception as exc:
        raise ValueError(f"DICOM file {str(file)!r} is truncated or corrupt: {exc}") from exc
    meta = getattr(ds, "file_meta", None)
    if signed and (meta is None or "TransferSyntaxUID" not in meta):
        raise ValueError(f"DICOM file {str(file)!r} is truncated: its file meta information has no TransferSyntaxUID")
    return ds


def _float_list(ds, keyword: str, n: int, file) -> np.ndarray:
    try:
        values = np.array([float(v) for v in ds[keyword].value], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"DICOM file {str(file)!r} has an unreadable {keyword}: {ds[keyword].value!r}") from exc
    if values.shape != (n,) or not np.isfinite(values).all():
        raise ValueError(
            f"DICOM file {str(file)!r} has {keyword} {values.tolist()}: expected {n} finite numbers"
        )
    return values


def _check_slice_geometry(ds, file) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(orientation (6,), position (3,), pixel spacing (2,)) of one slice, checked."""
    for key in ("ImageOrientationPatient", "ImagePositionPatient", "PixelSpacing"):
        if key not in ds:
            raise ValueError(f"DICOM file {str(file)!r} has no {key}: cannot place it in patient space")
    orientation = _float_list(ds, "ImageOrientationPatient", 6, file)
    row_cos, col_cos = orientation[:3], orientation[3:]
    for name, vec in (("row", row_cos), ("column", col_cos)):
        if abs(np.linalg.norm(vec) - 1.0) > COSINE_TOLERANCE:
            raise ValueError(
                f"DICOM file {str(file)!r}: ImageOrientationPatient's {name} direction {vec.tolist()} has length "
                f"{np.linalg.norm(vec):.4g}, not 1"
            )
    if abs(float(row_cos @ col_cos)) > COSINE_TOLERANCE:
        raise ValueError(
            f"DICOM file {str(file)!r}: ImageOrientationPatient's row {row_cos.tolist()} and column "
            f"{col_cos.tolist()} directions are not orthogonal (dot product {float(row_cos @ col_cos):.4g})"
        )
    position = _float_list(ds, "ImagePositionPatient", 3, file)
    pixel = _float_list(ds, "PixelSpacing", 2, file)
    if (pixel <= 0).any():
        raise ValueError(f"DICOM file {str(file)!r} has PixelSpacing {pixel.tolist()}: spacings must be positive mm")
    return orientation, position, pixel


def _seconds(value) -> float | None:
    """DICOM TM (HHMMSS.FFFFFF, also HH:MM:SS) -> seconds since midnight, None when absent or unreadable."""
    text = str(value or "").strip().replace(":", "")
    if len(text) < 2 or not text[:2].isdigit():
        return None
    try:
        hh = int(text[0:2])
        mm = int(text[2:4]) if len(text) >= 4 else 0
        ss = float(text[4:]) if len(text) > 4 else 0.0
    except ValueError:
        return None
    return hh * 3600 + mm * 60 + ss


def _series_key(ds) -> str:
    uid = ds.get("SeriesInstanceUID")
    if uid:
        return str(uid)
    # Without SeriesInstanceUID, the series number (and the study) still tell series apart.
    return f"<no SeriesInstanceUID: SeriesNumber {ds.get('SeriesNumber', '?')}, study {ds.get('StudyInstanceUID', '?')}>"


def _check_one_acquisition(slices, folder) -> None:
    """ValueError when the (position-sorted) slices hold more than one acquisition: several frames of
    reference, or acquisition numbers / times that interleave along the slice order (two
    acquisitions' slices merged). A single acquisition's times may rise along the slices (helical
    scans) but never run backwards and forwards."""
    frames = {str(ds.FrameOfReferenceUID) for _, ds in slices if ds.get("FrameOfReferenceUID")}
    if len(frames) > 1:
        raise ValueError(
            f"DICOM series in {str(folder)!r} mixes {len(frames)} frames of reference (FrameOfReferenceUID "
            f"{sorted(frames)}): these are different acquisitions"
        )
    numbers = [ds.get("AcquisitionNumber") for _, ds in slices]
    if all(n not in (None, "") for n in numbers):
        numbers = [int(n) for n in numbers]
        if len(set(numbers)) > 1:
            steps = np.sign(np.diff(numbers))
            steps = steps[steps != 0]
            if (steps != steps[0]).any():
                raise ValueError(
                    f"DICOM series in {str(folder)!r} interleaves {len(set(numbers))} acquisitions along the slices "
                    f"(AcquisitionNumber {sorted(set(numbers))}): pass one acquisition per folder"
                )
    times = [_seconds(ds.get("AcquisitionTime")) for _, ds in slices]
    if all(t is not None for t in times) and len(set(times)) > 1:
        moves = [(i, d) for i, d in enumerate(np.diff(times)) if abs(d) > ACQUISITION_TIME_TOLERANCE]
        back = [i for i, d in moves if np.sign(d) != np.sign(moves[0][1])]
        if back:
            i = back[0]
            raise ValueError(
                f"DICOM series in {str(folder)!r} has AcquisitionTime going back and forth along the slices "
                f"(e.g. {slices[i][1].get('AcquisitionTime')} then {slices[i + 1][1].get('AcquisitionTime')}): "
                "two acquisitions interleaved? Pass one acquisition per folder"
            )


def read_dicom_series(folder, series_uid: str | None = None, *, max_bytes: float | None = None,
                      bytes_per_voxel: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Read one DICOM CT series from ``folder`` (not recursive): float32 (rows, columns, slices) in
    HU after RescaleSlope / RescaleIntercept, and the RAS affine built from ImagePositionPatient,
    ImageOrientationPatient and PixelSpacing.

    Slices are sorted along the slice normal (row cosine x column cosine) by ImagePositionPatient, not
    by InstanceNumber or file name. Files that are not DICOM at all, and DICOM objects that hold no
    image (DICOMDIR, structured reports, presentation states), are skipped. Raises ValueError when
    the folder holds no DICOM image, several series (and no ``series_uid`` picks one), a damaged
    DICOM file (named), an image object without pixel data, direction cosines that are not unit or
    not orthogonal, a non-positive pixel spacing, slices of different size or orientation, more than
    one acquisition (frames of reference, interleaved AcquisitionNumber or AcquisitionTime),
    duplicate positions, or unevenly spaced slices (gaps): those would otherwise be stacked into a
    wrong geometry.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no such DICOM folder: {str(folder)!r}")
    by_series: dict[str, list] = defaultdict(list)
    missing_pixels: list[tuple[Path, object]] = []
    for name in sorted(os.listdir(folder)):
        file = folder / name
        try:
            mode = file.stat().st_mode
        except OSError:
            continue
        if not stat.S_ISREG(mode):
            if not stat.S_ISDIR(mode):
                raise ValueError(f"{str(file)!r} in the DICOM folder is not a regular file (a FIFO or device?)")
            continue
        ds = read_dicom_file(file)
        if ds is None:
            continue  # not a DICOM file (README, thumbnails ...)
        if "PixelData" not in ds:
            sop = ds.get("SOPClassUID") or getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
            if _is_image_sop_class(sop):
                missing_pixels.append((file, ds))
            continue  # DICOMDIR, structured reports, presentation states
        by_series[_series_key(ds)].append((file, ds))
    if not by_series:
        if missing_pixels:
            raise ValueError(f"DICOM file {str(missing_pixels[0][0])!r} is an image without pixel data (truncated?)")
        raise ValueError(f"no DICOM image files in {str(folder)!r}")
    if series_uid is not None:
        if series_uid not in by_series:
            raise ValueError(f"series {series_uid!r} is not in {str(folder)!r}; it holds {sorted(by_series)}")
        chosen = series_uid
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
        chosen = next(iter(by_series))
    slices = by_series[chosen]
    for file, ds in missing_pixels:
        # An image object of this series without its pixel data is a slice lost to truncation.
        if _series_key(ds) == chosen or not ds.get("SeriesInstanceUID"):
            raise ValueError(f"DICOM file {str(file)!r} is an image without pixel data (truncated?)")

    first_file, first = slices[0]
    geometry = [_check_slice_geometry(ds, file) for file, ds in slices]
    orientation, _, pixel = geometry[0]
    row_cos, col_cos = orientation[:3], orientation[3:]
    normal = np.cross(row_cos, col_cos)
    rows, cols = int(first.Rows), int(first.Columns)
    for (file, ds), (orient, _, spacing) in zip(slices, geometry):
        if (int(ds.Rows), int(ds.Columns)) != (rows, cols):
            raise ValueError(
                f"DICOM series in {str(folder)!r} mixes image sizes: {str(first_file)!r} is {rows}x{cols}, "
                f"{str(file)!r} is {int(ds.Rows)}x{int(ds.Columns)}"
            )
        if not np.allclose(orient, orientation, atol=1e-4):
            raise ValueError(f"DICOM series in {str(folder)!r} mixes slice orientations ({str(file)!r})")
        if not np.allclose(spacing, pixel, rtol=1e-4):
            raise ValueError(f"DICOM series in {str(folder)!r} mixes pixel spacings ({str(file)!r})")

    positions = np.array([g[1] for g in geometry])
    depth = positions @ normal
    order = np.argsort(depth, kind="stable")
    slices = [slices[i] for i in order]
    positions, depth = positions[order], depth[order]
    _check_one_acquisition(slices, folder)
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

    if max_bytes is not None:
        need = rows * cols * len(slices) * bytes_per_voxel
        if need > max_bytes:
            raise ValueError(
                f"the DICOM series in {str(folder)!r} holds {rows * cols * len(slices):,} voxels "
                f"({rows} x {cols} x {len(slices)}): loading it needs about {_gib(need)}, above the limit of "
                f"{_gib(max_bytes)} (raise max_bytes to allow it)"
            )
    volume = np.empty((rows, cols, len(slices)), dtype=np.float32)
    for k, (file, ds) in enumerate(slices):
        try:
            pixels = ds.pixel_array
        except Exception as exc:
            raise ValueError(f"cannot decode the pixel data of {str(file)!r} (truncated?): {exc}") from exc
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
    check_affine(affine, folder)
    return volume, affine
