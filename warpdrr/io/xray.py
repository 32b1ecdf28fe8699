"""``read_xray``: a radiograph file -> (line-integral image, :class:`warpdrr.Geometry`).

The image :func:`warpdrr.register` compares with DRRs is a float (H, W) tensor in the DRR's
convention: bone bright, air dark, growing with the attenuation along each ray. What a file stores
is one of three things, and ``intensity`` says which (``"auto"`` reads it from the header):

* ``"line_integral"``: already -log(I / I0) per pixel (a ``.npy`` written by ``warpdrr render``);
  returned as is.
* ``"linear"``: proportional to the transmitted intensity I (raw "for processing" detector images,
  DICOM PixelIntensityRelationship ``LIN``): returned as ``-log(I / I0)``, with ``I0`` (the
  unattenuated intensity) given or estimated from the brightest pixels of the field (the median
  of those at or above its 99.5th percentile: direct exposure beside the patient).
* ``"log"``: display values, logarithmic in I ("for presentation" DICOM, PNG / TIFF exports): after
  the DICOM Modality LUT (rescale) and VOI LUT (window), MONOCHROME1 and an INVERSE Presentation
  LUT Shape are inverted so that bone is bright, and the field is scaled linearly to [0, 1]. A
  presentation image carries no calibration to the true line integrals; it is an increasing,
  roughly affine function of them, which the NCC-type similarities ignore.

Geometry from a DICOM header (PS3.3 tags; per-frame and shared functional groups of enhanced
multi-frame objects are searched too):

* ``sdd``: DistanceSourceToDetector (0018,1110), source to detector centre, mm.
* ``sid``: DistanceSourceToIsocenter (0018,9402) of the X-Ray Geometry Sequence, else
  DistanceSourceToPatient (0018,1111) (source to isocentre / centre of the field of view), mm.
* pixel sizes: ImagerPixelSpacing (0018,1164) (at the detector, row spacing then column spacing);
  else PixelSpacing (0028,0030), which is at the detector unless PixelSpacingCalibrationType
  (0028,0A02) says it was calibrated at the patient, when it is scaled back by
  EstimatedRadiographicMagnificationFactor (0018,1114) or else sdd / sid.
* ``height``, ``width``: Rows (0028,0010), Columns (0028,0011).
* principal point: the foot of the perpendicular from the source on the detector. Where the header
  places the stored field of view on the physical detector - FieldOfViewOrigin (0018,7030) in
  detector elements of DetectorElementSpacing (0018,7022), with FieldOfViewRotation (0018,7032) and
  FieldOfViewHorizontalFlip (0018,7034) - the principal point is PositionOfIsocenterProjection
  (0018,9430) when given (enhanced XA / XRF: the central ray through the isocentre is normal to the
  detector), else the centre of the active detector area, DetectorActiveOrigin (0018,7028) +
  DetectorActiveDimensions (0018,7026) / 2 (DistanceSourceToDetector is defined to the detector
  centre). ``x0, y0`` are the offset of the stored image's centre from it. Without those tags the
  principal point is the image centre (x0 = y0 = 0).
* collimation: a RECTANGULAR ShutterShape (0018,1600) / CollimatorShape (0018,1700) with their
  edges (0018,1602-1608 / 0018,1702-1708; 1-based pixel columns and rows) gives the exposed field.

Cropping a border of ``top, bottom, left, right`` pixels moves the detector centre, so
``x0 += (left - right) / 2 * pixel_size`` and ``y0 += (top - bottom) / 2 * pixel_size_y``; resampling
to ``detector`` pixels keeps the field of view (:meth:`warpdrr.Geometry.with_detector`).

Every value it cannot interpret is a ValueError of one line naming the file and the tag or value.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..geometry import Geometry
from .readers import check_regular_file, read_dicom_file

__all__ = [
    "read_xray", "resample_xray", "is_dicom_file", "xray_shape", "RADIOGRAPH_MODALITIES", "IMAGE_SUFFIXES", "INTENSITIES",
]

RADIOGRAPH_MODALITIES = ("DX", "CR", "XA", "RF")
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
INTENSITIES = ("auto", "log", "linear", "line_integral")

# Linear images: I0 is the median of the pixels at or above this percentile of the field.
I0_PERCENTILE = 99.5
# Linear images: refuse when more than this fraction of the field is <= 0 (no finite line integral).
MAX_NONPOSITIVE_FRACTION = 0.05
# crop="auto": an edge row / column is border when its standard deviation is below this fraction of
# the image's 1st-99th percentile range (electronic shutters and blanked collimator shadows are flat).
BORDER_FLATNESS = 0.01



# The largest pixel magnitude read_xray accepts: the similarities' sums of squared Sobel gradients
# (up to 8 times a pixel's value) over a 4096^2 detector stay finite in float32 below it.
MAX_PIXEL_MAGNITUDE = 1.0e14

def _find(ds, keyword: str, frame: int | None):
    """A tag's value from the dataset's top level, else this frame's per-frame functional groups,
    else the shared functional groups (enhanced multi-frame objects keep geometry there)."""
    if keyword in ds and ds[keyword].value not in (None, ""):
        return ds[keyword].value
    groups = []
    per_frame = ds.get("PerFrameFunctionalGroupsSequence")
    if per_frame is not None and frame is not None and frame < len(per_frame):
        groups.append(per_frame[frame])
    shared = ds.get("SharedFunctionalGroupsSequence")
    if shared:
        groups.append(shared[0])
    for group in groups:
        for element in group:
            if element.VR != "SQ":
                continue
            for item in element.value:
                if keyword in item and item[keyword].value not in (None, ""):
                    return item[keyword].value
    return None


def _numbers(value, n: int, name: str, where: str) -> np.ndarray:
    values = np.atleast_1d(np.array(value if not isinstance(value, str) else value.split("\\"), dtype=object))
    try:
        out = np.array([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {name} {value!r} is not {n} number(s)") from None
    if out.shape != (n,) or not np.isfinite(out).all():
        raise ValueError(f"{where}: {name} {list(values)} is not {n} finite number(s)")
    return out


def _positive_mm(value, name: str, where: str) -> float:
    v = float(_numbers(value, 1, name, where)[0])
    if v <= 0:
        raise ValueError(f"{where}: {name} {v:g} mm must be positive")
    return v


def _check_distance(value, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a number of mm, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _dicom_geometry(ds, frame, where, shape, overrides) -> dict:
    """Geometry fields from the header (a dict for :class:`Geometry`), overrides taking precedence."""
    out = {}
    rows, cols = int(ds.get("Rows", shape[0])), int(ds.get("Columns", shape[1]))
    if (rows, cols) != tuple(shape):
        raise ValueError(f"{where}: Rows {rows} / Columns {cols} do not match its pixel data of shape {tuple(shape)}")
    out["height"], out["width"] = rows, cols

    sdd = overrides.get("sdd")
    if sdd is None:
        tag = _find(ds, "DistanceSourceToDetector", frame)
        if tag is None:
            raise ValueError(f"{where} has no DistanceSourceToDetector (0018,1110): pass sdd=... (mm)")
        sdd = _positive_mm(tag, "DistanceSourceToDetector (0018,1110)", where)
    sid = overrides.get("sid")
    if sid is None:
        tag = _find(ds, "DistanceSourceToIsocenter", frame)
        name = "DistanceSourceToIsocenter (0018,9402)"
        if tag is None:
            tag, name = _find(ds, "DistanceSourceToPatient", frame), "DistanceSourceToPatient (0018,1111)"
        if tag is None:
            raise ValueError(
                f"{where} has no DistanceSourceToPatient (0018,1111) or DistanceSourceToIsocenter (0018,9402): "
                "pass sid=... (mm, source to isocentre)"
            )
        sid = _positive_mm(tag, name, where)
        if sid >= sdd:
            raise ValueError(
                f"{where}: {name} {sid:g} mm is not less than the source-detector distance {sdd:g} mm"
            )
    out["sdd"], out["sid"] = sdd, sid

    if overrides.get("pixel_size") is not None:
        out["pixel_size"] = overrides["pixel_size"]
        out["pixel_size_y"] = overrides.get("pixel_size_y") or overrides["pixel_size"]
    else:
        tag, name = _find(ds, "ImagerPixelSpacing", frame), "ImagerPixelSpacing (0018,1164)"
        scale = 1.0
        if tag is None:
            tag, name = _find(ds, "PixelSpacing", frame), "PixelSpacing (0028,0030)"
            if tag is not None and _find(ds, "PixelSpacingCalibrationType", frame):
                # Calibrated at the patient: the detector pitch is larger by the magnification.
                mag = _find(ds, "EstimatedRadiographicMagnificationFactor", frame)
                scale = float(mag) if mag else sdd / sid
        if tag is None:
            raise ValueError(
                f"{where} has no ImagerPixelSpacing (0018,1164) or PixelSpacing (0028,0030): pass pixel_size=... (mm)"
            )
        spacing = _numbers(tag, 2, name, where)
        if (spacing <= 0).any():
            raise ValueError(f"{where}: {name} {spacing.tolist()} must be two positive mm values (row, column)")
        out["pixel_size_y"], out["pixel_size"] = spacing[0] * scale, spacing[1] * scale  # DICOM: row, column
    x0, y0 = _principal_point_offset(ds, frame, where, out)
    out["x0"] = overrides["x0"] if overrides.get("x0") is not None else x0
    out["y0"] = overrides["y0"] if overrides.get("y0") is not None else y0
    return out


def _principal_point_offset(ds, frame, where, g) -> tuple[float, float]:
    """(x0, y0) mm: the stored image's centre relative to the principal point, from the header's
    placement of the field of view on the physical detector; (0, 0) when it does not give one."""
    origin = _find(ds, "FieldOfViewOrigin", frame)
    element = _find(ds, "DetectorElementSpacing", frame)
    isocentre = _find(ds, "PositionOfIsocenterProjection", frame)
    active = _find(ds, "DetectorActiveDimensions", frame)
    if origin is None or element is None or (isocentre is None and active is None):
        return 0.0, 0.0
    origin = _numbers(origin, 2, "FieldOfViewOrigin (0018,7030)", where)  # detector elements, (row, column)
    element = _numbers(element, 2, "DetectorElementSpacing (0018,7022)", where)  # mm, (row, column)
    if (element <= 0).any():
        raise ValueError(f"{where}: DetectorElementSpacing (0018,7022) {element.tolist()} must be positive mm")
    rotation = int(float(_find(ds, "FieldOfViewRotation", frame) or 0))
    if rotation not in (0, 90, 180, 270):
        raise ValueError(f"{where}: FieldOfViewRotation (0018,7032) {rotation} is not 0, 90, 180 or 270")
    flip = str(_find(ds, "FieldOfViewHorizontalFlip", frame) or "NO").upper() == "YES"
    # The stored image's extent on the detector, before rotation, in mm (row extent, column extent).
    extent = np.array([g["height"] * g["pixel_size_y"], g["width"] * g["pixel_size"]])
    if rotation in (90, 270):
        extent = extent[::-1]
    centre = origin * element + extent / 2  # mm from the detector's top-left corner, (row, column)
    if isocentre is not None:
        # Fractional elements from the centre of the top-left element, (column direction, row direction)
        # i.e. a row offset then a column offset, as FieldOfViewOrigin.
        point = (_numbers(isocentre, 2, "PositionOfIsocenterProjection (0018,9430)", where) + 0.5) * element
    else:
        dims = _numbers(active, 2, "DetectorActiveDimensions (0018,7026)", where)
        start = _find(ds, "DetectorActiveOrigin", frame)
        start = np.zeros(2) if start is None else _numbers(start, 2, "DetectorActiveOrigin (0018,7028)", where)
        point = start + dims / 2
    dy, dx = centre - point  # on the detector: +x along its rows (right), +y down its columns
    # Into the stored image's axes: rotated clockwise by `rotation`, then flipped left-right.
    for _ in range(rotation // 90):
        dx, dy = -dy, dx
    if flip:
        dx = -dx
    return float(dx), float(dy)


def _rectangle(ds, prefix: str, frame, shape):
    """(top, bottom, left, right) border pixels outside a RECTANGULAR shutter / collimator, or None."""
    shape_tag = _find(ds, f"{prefix}Shape", frame)
    if shape_tag is None or "RECTANGULAR" not in str(shape_tag).upper():
        return None
    edges = [_find(ds, f"{prefix}{n}", frame) for n in
             ("UpperHorizontalEdge", "LowerHorizontalEdge", "LeftVerticalEdge", "RightVerticalEdge")]
    if any(e is None for e in edges):
        return None
    upper, lower, left, right = (int(float(e)) for e in edges)
    rows, cols = shape
    return max(upper - 1, 0), max(rows - lower, 0), max(left - 1, 0), max(cols - right, 0)


def _flat_border(image: np.ndarray) -> tuple[int, int, int, int]:
    """Edge rows / columns that are flat (shutter or blanked collimator): (top, bottom, left, right).

    Peels one flat edge line at a time from whichever side has one, each judged over the rows and
    columns still kept, so that a flat band along one side does not hide a band along the next.
    """
    lo, hi = np.percentile(image, [1, 99])
    tolerance = BORDER_FLATNESS * max(hi - lo, np.finfo(np.float64).tiny)
    rows, cols = image.shape
    top, bottom, left, right = 0, 0, 0, 0
    while rows - top - bottom > 2 and cols - left - right > 2:
        inner = image[top:rows - bottom, left:cols - right]
        if inner[0].std() <= tolerance:
            top += 1
        elif inner[-1].std() <= tolerance:
            bottom += 1
        elif inner[:, 0].std() <= tolerance:
            left += 1
        elif inner[:, -1].std() <= tolerance:
            right += 1
        else:
            break
    return top, bottom, left, right


def is_dicom_file(path) -> bool:
    """Whether :func:`read_xray` reads ``path`` as DICOM: a .dcm / .dicom name or the DICOM signature
    ("DICM" after the 128-byte preamble). ValueError / FileNotFoundError for what is not a file."""
    path = check_regular_file(path, "radiograph file")
    if path.suffix.lower() in (".dcm", ".dicom"):
        return True
    with open(path, "rb") as fh:
        head = fh.read(132)
    return len(head) == 132 and head[128:] == b"DICM"


def xray_shape(path) -> tuple[int, int]:
    """(rows, columns) of a radiograph file without decoding its pixels (DICOM Rows / Columns, the
    .npy header, the image header)."""
    path = check_regular_file(path, "radiograph file")
    where = repr(str(path))
    try:
        if is_dicom_file(path):
            import pydicom

            ds = pydicom.dcmread(str(path), stop_before_pixels=True)
            return int(ds.Rows), int(ds.Columns)
        if path.suffix.lower() == ".npy":
            try:
                shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
            except Exception as exc:
                raise ValueError(f"cannot read {where} as a .npy array: {exc}") from exc
            shape = shape[1:] if len(shape) == 3 and shape[0] == 1 else shape
            if len(shape) != 2:
                raise ValueError(f"{where} holds an array of shape {shape}; a radiograph is 2-D (H, W)")
            return int(shape[0]), int(shape[1])
        from PIL import Image

        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"cannot read the size of {where}: {exc}") from exc


def _read_dicom(path: Path, frame, voi_lut: bool, where: str):
    """(modality-LUT pixel values (H, W) float64, dataset, number of frames)."""
    from pydicom.pixels import apply_modality_lut

    ds = read_dicom_file(path)  # a damaged DICOM file is a ValueError naming it
    if ds is None:
        raise ValueError(f"{where} is not a readable DICOM file (no DICOM signature or header)")
    modality = str(ds.get("Modality", "")).upper()
    if "PixelData" not in ds and not modality:
        # pydicom reads a file cut inside its header as a short dataset without error.
        raise ValueError(f"{where} has neither Modality (0008,0060) nor PixelData (7FE0,0010): it is truncated "
                         "or not a radiograph")
    if modality not in RADIOGRAPH_MODALITIES:
        hint = "; read a CT series with warpdrr.load_ct" if modality == "CT" else ""
        raise ValueError(
            f"{where}: Modality (0008,0060) {modality or '<missing>'!r} is not a radiograph "
            f"({', '.join(RADIOGRAPH_MODALITIES)}){hint}"
        )
    photometric = str(ds.get("PhotometricInterpretation", "")).upper()
    if photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise ValueError(
            f"{where}: PhotometricInterpretation (0028,0004) {photometric or '<missing>'!r} is not a grayscale "
            "radiograph (MONOCHROME1 or MONOCHROME2)"
        )
    if "PixelData" not in ds:
        raise ValueError(f"{where} has no PixelData (7FE0,0010)")
    frames = int(ds.get("NumberOfFrames", 1) or 1)
    if frames > 1 and frame is None:
        raise ValueError(f"{where} holds {frames} frames: pass frame=0..{frames - 1}")
    if frame is not None:
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
            raise TypeError(f"frame must be an integer frame index, got {frame!r}")
        if not 0 <= frame < frames:
            raise ValueError(f"frame={frame} is out of range: {where} holds {frames} frame(s) (0..{frames - 1})")
    try:
        pixels = ds.pixel_array
    except Exception as exc:
        syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        name = getattr(syntax, "name", syntax)
        raise ValueError(f"{where}: cannot decode its pixel data (transfer syntax {name}): {exc}") from exc
    if frames > 1:
        pixels = pixels[frame]
    if pixels.ndim != 2:
        raise ValueError(f"{where}: pixel data of shape {pixels.shape} is not one grayscale image")
    index = 0 if frame is None else int(frame)
    slope = _find(ds, "RescaleSlope", index)
    if "RescaleSlope" not in ds and "ModalityLUTSequence" not in ds and slope is not None:
        # Enhanced objects keep the rescale in the Pixel Value Transformation functional group.
        intercept = _find(ds, "RescaleIntercept", index) or 0.0
        values = pixels.astype(np.float64) * float(slope) + float(intercept)
    else:
        values = np.asarray(apply_modality_lut(pixels, ds), dtype=np.float64)
    return values, ds, frames


def _apply_voi(values: np.ndarray, ds, frame) -> np.ndarray:
    """The VOI LUT / window of the header (top level, else this frame's Frame VOI LUT group)."""
    from pydicom.dataset import Dataset
    from pydicom.pixels import apply_voi_lut

    if np.array_equal(values, np.round(values)):
        values = values.astype(np.int64)  # LUTs are indexed by integers (pydicom warns on floats)
    if "VOILUTSequence" in ds or "WindowCenter" in ds:
        return np.asarray(apply_voi_lut(values, ds), dtype=np.float64)
    centre, width = _find(ds, "WindowCenter", frame), _find(ds, "WindowWidth", frame)
    if centre is None or width is None:
        return values
    window = Dataset()
    window.WindowCenter, window.WindowWidth = centre, width
    function = _find(ds, "VOILUTFunction", frame)
    if function:
        window.VOILUTFunction = function
    window.BitsStored = ds.get("BitsStored", 16)
    window.PixelRepresentation = ds.get("PixelRepresentation", 0)
    return np.asarray(apply_voi_lut(values, window), dtype=np.float64)


def _read_plain(path: Path, where: str) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            image = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"cannot read {where} as a .npy array: {exc}") from exc
        if image.dtype.kind not in "fiu":
            raise ValueError(f"{where} holds a {image.dtype} array, not numbers")
    else:
        from PIL import Image

        try:
            with Image.open(path) as im:
                if im.mode in ("RGB", "RGBA", "P", "LA", "CMYK", "YCbCr"):
                    if im.mode in ("RGBA", "LA", "P"):
                        alpha = np.asarray(im.convert("RGBA"))[..., 3]
                        if (alpha != 255).any():
                            # Dropping it would change what the image shows; keeping it is not a radiograph.
                            raise ValueError(f"{where} has transparent pixels (mode {im.mode}): save the radiograph "
                                             "without an alpha channel")
                    rgb = np.asarray(im.convert("RGB"), dtype=np.float64)
                    if np.abs(rgb - rgb.mean(-1, keepdims=True)).max() > 0:
                        raise ValueError(f"{where} is a colour image (mode {im.mode}); a radiograph is grayscale")
                    image = rgb[..., 0]
                else:
                    image = np.asarray(im.convert("F") if im.mode not in ("I;16", "I;16B", "I", "F") else im)
        except ValueError:
            raise
        except Exception as exc:
            raise ValueError(f"cannot read {where} as an image: {exc}") from exc
    image = np.asarray(image, dtype=np.float64)
    if image.ndim == 3 and image.shape[0] == 1:
        image = image[0]
    if image.ndim != 2:
        raise ValueError(f"{where} holds an array of shape {image.shape}; a radiograph is 2-D (H, W)")
    return image


def _line_integrals_from_linear(values: np.ndarray, i0, where: str) -> np.ndarray:
    if i0 is None:
        top = np.percentile(values, I0_PERCENTILE)
        i0 = float(np.median(values[values >= top]))
        if not i0 > 0:
            raise ValueError(f"{where}: the estimated unattenuated intensity I0 is {i0:g}; pass i0=... for this image")
    else:
        i0 = _check_distance(i0, "i0")
        if not i0 > 0:
            raise ValueError(f"i0 must be a positive intensity, got {i0!r}")
    positive = values > 0
    bad = 1.0 - positive.mean()
    if bad > MAX_NONPOSITIVE_FRACTION:
        raise ValueError(
            f"{where}: {bad:.1%} of the pixels are <= 0, which has no line integral: is it a linear "
            "(transmitted intensity) image? Crop the collimated border (crop=...) or choose intensity='log'"
        )
    lines = np.zeros_like(values)
    lines[positive] = np.log(i0) - np.log(values[positive])
    if not positive.all():
        # No transmitted signal (dead pixels, full collimator shadow): the strongest attenuation seen.
        lines[~positive] = lines[positive].max()
    return lines


def resample_xray(image: torch.Tensor, geometry: Geometry, detector) -> tuple[torch.Tensor, Geometry]:
    """An (H, W) image and its geometry on a detector of ``detector`` pixels (an int N for N x N, or
    (height, width)) over the same field of view (:meth:`warpdrr.Geometry.with_detector`): area
    averages where the detector shrinks (each new pixel the mean of the old pixels it covers),
    bilinear where it grows; the principal point stays where it is."""
    size = (detector, detector) if isinstance(detector, (int, np.integer)) else tuple(detector)
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s > 0 for s in size):
        raise ValueError(f"detector must be a positive pixel count or (height, width), got {detector!r}")
    if tuple(image.shape) != (geometry.height, geometry.width):
        raise ValueError(f"the image is {tuple(image.shape)} pixels but the geometry's detector is "
                         f"({geometry.height}, {geometry.width})")
    h, w = int(size[0]), int(size[1])
    x = image[None, None]
    shrink = (min(h, x.shape[-2]), min(w, x.shape[-1]))
    if shrink != tuple(x.shape[-2:]):
        x = torch.nn.functional.interpolate(x, size=shrink, mode="area")
    if shrink != (h, w):
        x = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    return x[0, 0].contiguous(), geometry.with_detector(h, w)


def read_xray(
    path,
    *,
    geometry: Geometry | None = None,
    sdd: float | None = None,
    sid: float | None = None,
    pixel_size: float | None = None,
    pixel_size_y: float | None = None,
    x0: float | None = None,
    y0: float | None = None,
    frame: int | None = None,
    intensity: str = "auto",
    i0: float | None = None,
    invert: bool | None = None,
    voi_lut: bool = True,
    crop="header",
    detector=None,
    step: float = 1.0,
) -> tuple[torch.Tensor, Geometry]:
    """Read a radiograph: ``(image, geometry)``, the image a float32 (H, W) CPU tensor of line
    integrals (bone bright; see the module docstring for what each ``intensity`` means) and the
    :class:`warpdrr.Geometry` of the C-arm that took it, at the returned image's size.

    Args:
        path: a DICOM file (DX, CR, XA or RF; ``.dcm`` or any file with the DICOM signature), or a
            ``.png`` / ``.tif`` / ``.jpg`` image or a ``.npy`` array whose geometry the caller gives.
        geometry: the C-arm for a non-DICOM file (its detector size must be the image's), or to
            replace a DICOM header's geometry entirely.
        sdd, sid, pixel_size, pixel_size_y, x0, y0: mm, each replacing the header's value (or, for a
            non-DICOM file without ``geometry``, giving it: sdd, sid and pixel_size are then needed).
            ``pixel_size`` is the column pitch, ``pixel_size_y`` the row pitch (default: square).
        frame: frame index of a multi-frame file (required there, refused beyond its frames).
        intensity: ``"auto"``, ``"log"``, ``"linear"`` or ``"line_integral"`` (module docstring).
            ``"auto"``: DICOM PixelIntensityRelationship (0028,1040) ``LIN`` -> linear, otherwise
            log; ``.npy`` -> line_integral; images -> log.
        i0: unattenuated intensity of a linear image, in the file's values after the Modality LUT
            (default: estimated from the brightest pixels).
        invert: flip the polarity of a log image (default: DICOM MONOCHROME1 or an INVERSE
            PresentationLUTShape inverts; other files are taken as bone bright). ``invert=True``
            flips that default.
        voi_lut: apply the header's VOI LUT / window to a log image (default True).
        crop: border to remove before anything else: ``"header"`` (default: the exposed field of a
            RECTANGULAR shutter / collimator in a DICOM header, else nothing), ``"auto"`` (the
            header's, else flat edge rows and columns), None (no crop), or ``(top, bottom, left,
            right)`` pixels.
        detector: None (keep the file's pixels), an int N (N x N) or (height, width): resample
            to that detector over the same field of view (:func:`resample_xray`).
        step: ray sampling step of the returned geometry, mm.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: one line naming the file and the tag or value it cannot interpret: not a
            radiograph modality, colour data, missing or non-positive distances or spacings,
            sid >= sdd, a frame out of range, an undecodable transfer syntax, a linear image with too
            many non-positive pixels, a crop that leaves nothing, an image without contrast, a
            geometry that does not match the image, an unknown file type.
        TypeError: an option of the wrong type.
    """
    path = check_regular_file(path, "radiograph file")
    where = repr(str(path))
    if intensity not in INTENSITIES:
        raise ValueError(f"intensity must be one of {INTENSITIES}, got {intensity!r}")
    if invert is not None and not isinstance(invert, (bool, np.bool_)):
        raise TypeError(f"invert must be True, False or None, got {invert!r}")
    if geometry is not None and not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    overrides = {name: _check_distance(value, name) for name, value in
                 dict(sdd=sdd, sid=sid, pixel_size=pixel_size, pixel_size_y=pixel_size_y, x0=x0, y0=y0).items()}
    if pixel_size_y is not None and pixel_size is None:
        raise ValueError("pixel_size_y needs pixel_size (the column pitch) as well")

    polarity_inverted = False
    if is_dicom_file(path):
        values, ds, _ = _read_dicom(path, frame, voi_lut, where)
        relationship = str(ds.get("PixelIntensityRelationship", "")).upper()
        kind = intensity if intensity != "auto" else ("linear" if relationship == "LIN" else "log")
        if kind == "linear" and int(ds.get("PixelIntensityRelationshipSign", 1) or 1) == -1:
            raise ValueError(
                f"{where}: PixelIntensityRelationship LIN with PixelIntensityRelationshipSign (0028,1041) -1 "
                "(higher values = less intensity) has no known zero; pass intensity='log'"
            )
        fields = _dicom_geometry(ds, frame, where, values.shape, overrides) if geometry is None else None
        polarity_inverted = str(ds.get("PhotometricInterpretation", "")).upper() == "MONOCHROME1"
        if str(ds.get("PresentationLUTShape", "")).upper() == "INVERSE":
            polarity_inverted = not polarity_inverted
        header_crop = [r for r in (_rectangle(ds, "Shutter", frame, values.shape),
                                   _rectangle(ds, "Collimator", frame, values.shape)) if r is not None]
    else:
        suffix = path.suffix.lower()
        if suffix != ".npy" and suffix not in IMAGE_SUFFIXES:
            raise ValueError(
                f"cannot read {where}: read_xray reads DICOM (.dcm or files with the DICOM signature), "
                f"{', '.join(IMAGE_SUFFIXES)} and .npy"
            )
        if frame is not None:
            raise ValueError(f"frame is only meaningful for a multi-frame DICOM file, not {where}")
        values = _read_plain(path, where)
        kind = intensity if intensity != "auto" else ("line_integral" if suffix == ".npy" else "log")
        ds, header_crop = None, []
        fields = None
        if geometry is None:
            missing = [n for n in ("sdd", "sid", "pixel_size") if overrides[n] is None]
            if missing:
                raise ValueError(
                    f"{where} carries no C-arm geometry: pass geometry=warpdrr.Geometry(...) or "
                    f"{', '.join(m + '=...' for m in missing)} (mm)"
                )
            fields = dict(height=values.shape[0], width=values.shape[1], sdd=overrides["sdd"], sid=overrides["sid"],
                          pixel_size=overrides["pixel_size"],
                          pixel_size_y=overrides["pixel_size_y"] or overrides["pixel_size"],
                          x0=overrides["x0"] or 0.0, y0=overrides["y0"] or 0.0)
    if not np.isfinite(values).all():
        raise ValueError(f"{where} contains NaN or infinite pixel values")
    largest = float(np.abs(values).max()) if values.size else 0.0
    if largest > MAX_PIXEL_MAGNITUDE:
        # The similarities sum squares of (gradients of) pixel values in float32, which overflow.
        raise ValueError(f"{where} has pixel values up to {largest:.3g}, too large to compare in float32 "
                         f"(at most {MAX_PIXEL_MAGNITUDE:g}): rescale the image")
    if geometry is not None:
        if (geometry.height, geometry.width) != values.shape:
            raise ValueError(
                f"geometry has a {geometry.height} x {geometry.width} detector but {where} is "
                f"{values.shape[0]} x {values.shape[1]} pixels"
            )
        if any(v is not None for v in overrides.values()):
            raise ValueError("give either geometry or sdd / sid / pixel_size / x0 / y0, not both")
        fields = {k: v for k, v in geometry.to_dict().items() if k != "step"}
    if kind in ("linear", "line_integral") and invert:
        raise ValueError(f"invert=True is for display (log) images; {where} is read as {kind}")
    if i0 is not None and kind != "linear":
        raise ValueError(f"i0 is the unattenuated intensity of a linear (raw) image; {where} is read as {kind} "
                         "(pass intensity='linear' with it)")

    # ---- crop
    rows, cols = values.shape
    if crop is None:
        border = (0, 0, 0, 0)
    elif isinstance(crop, str):
        if crop not in ("header", "auto"):
            raise ValueError(f"crop must be 'header', 'auto', None or (top, bottom, left, right), got {crop!r}")
        border = tuple(max(r[k] for r in header_crop) for k in range(4)) if header_crop else (0, 0, 0, 0)
        if crop == "auto" and not header_crop:
            border = _flat_border(values)
    else:
        try:
            border = tuple(int(b) for b in crop)
        except (TypeError, ValueError):
            raise ValueError(f"crop must be 'header', 'auto', None or (top, bottom, left, right), got {crop!r}") from None
        if len(border) != 4 or min(border) < 0 or any(float(b) != int(b) for b in crop):
            raise ValueError(f"crop must be four non-negative pixel counts (top, bottom, left, right), got {crop!r}")
    top, bottom, left, right = border
    if top + bottom >= rows - 1 or left + right >= cols - 1:
        raise ValueError(f"crop {border} (top, bottom, left, right) leaves nothing of the {rows} x {cols} image of {where}")
    values = values[top:rows - bottom, left:cols - right]
    fields["height"], fields["width"] = values.shape
    fields["x0"] = fields.get("x0", 0.0) + (left - right) / 2 * fields["pixel_size"]
    fields["y0"] = fields.get("y0", 0.0) + (top - bottom) / 2 * fields["pixel_size_y"]

    # ---- intensities -> line integrals
    if kind == "line_integral":
        image = values
    elif kind == "linear":
        image = _line_integrals_from_linear(values, i0, where)
    else:
        if ds is not None and voi_lut:
            image = _apply_voi(values, ds, 0 if frame is None else int(frame))
        else:
            image = values
        if polarity_inverted != bool(invert):
            image = -image
        lo, hi = float(image.min()), float(image.max())
        if not hi > lo:
            raise ValueError(f"{where} has no contrast in the field (every pixel is {lo:g})")
        image = (image - lo) / (hi - lo)

    try:
        out = Geometry(step=step, **fields)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: its geometry is invalid: {exc}") from exc
    tensor = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
    if detector is not None:
        tensor, out = resample_xray(tensor, out, detector)
    return tensor.contiguous(), out
