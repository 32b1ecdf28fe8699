"""DICOM files for the tests, written with pydicom: CT series and radiographs (DX / CR / XA / RF).

Not a test module: imported by tests/test_io.py, tests/test_xray.py and tests/test_cli.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_ct_series", "write_xray", "dicom_dataset"]


def dicom_dataset(path: Path, sop_class: str):
    """An empty file dataset with file meta information, explicit VR little endian."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    return ds


def write_ct_series(folder: Path, hu: np.ndarray, spacing=(0.8, 0.7), thickness=2.5, uid="1.2.3.4", slope=2.0,
                    intercept=-1024.0, description="synthetic", shuffle=True, extra=None, z0=30.0,
                    prefix="im"):
    """One axial LPS DICOM CT slice per file, stored values (hu - intercept) / slope.

    ``uid=None`` writes no SeriesInstanceUID; ``extra``: a function (slice index k, dataset) that
    edits each slice before it is saved (to break a tag on purpose).
    """
    from pydicom.uid import CTImageStorage

    folder.mkdir(parents=True, exist_ok=True)
    rows, cols, n = hu.shape
    order = np.random.default_rng(0).permutation(n) if shuffle else np.arange(n)
    files = []
    for file_index, k in enumerate(order):
        path = folder / f"{prefix}{file_index:03d}.dcm"
        ds = dicom_dataset(path, CTImageStorage)
        ds.Modality = "CT"
        if uid is not None:
            ds.SeriesInstanceUID = uid
        ds.SeriesDescription = description
        ds.InstanceNumber = int(file_index + 1)  # deliberately not the spatial order
        ds.Rows, ds.Columns = rows, cols
        ds.PixelSpacing = [spacing[0], spacing[1]]
        ds.SliceThickness = thickness
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [-50.0, -40.0, z0 + k * thickness]
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        stored = np.round((hu[:, :, k] - intercept) / slope).astype(np.int16)
        ds.PixelData = stored.tobytes()
        if extra is not None:
            extra(int(k), ds)
        ds.save_as(str(path), enforce_file_format=True)
        files.append(path)
    return files


_SOP = {
    "DX": "1.2.840.10008.5.1.4.1.1.1.1",  # Digital X-Ray Image Storage - For Presentation
    "CR": "1.2.840.10008.5.1.4.1.1.1",
    "XA": "1.2.840.10008.5.1.4.1.1.12.1",
    "RF": "1.2.840.10008.5.1.4.1.1.12.2",
    "CT": "1.2.840.10008.5.1.4.1.1.2",
}


def write_xray(path: Path, stored: np.ndarray, *, modality="DX", sdd=1020.0, sid=800.0, pixel=(0.4, 0.4),
               photometric="MONOCHROME2", slope=None, intercept=None, relationship=None, sign=None, window=None,
               bits=16, tags=None, spacing_tag="ImagerPixelSpacing"):
    """A radiograph DICOM file of the unsigned integer pixel values ``stored`` ((H, W), or (F, H, W)
    for a multi-frame XA / RF) with its C-arm geometry: ``sdd``, ``sid`` (DistanceSourceToDetector /
    DistanceSourceToPatient, mm; None leaves the tag out), ``pixel`` (row spacing, column spacing mm,
    in ``spacing_tag``). ``window``: (centre, width). ``tags``: more keyword -> value pairs, set last.
    """
    path = Path(path)
    ds = dicom_dataset(path, _SOP[modality])
    stored = np.asarray(stored)
    frames = stored.shape[0] if stored.ndim == 3 else None
    ds.Modality = modality
    ds.Rows, ds.Columns = stored.shape[-2:]
    if frames is not None:
        ds.NumberOfFrames = frames
    if spacing_tag is not None:
        setattr(ds, spacing_tag, [float(pixel[0]), float(pixel[1])])
    if sdd is not None:
        ds.DistanceSourceToDetector = float(sdd)
    if sid is not None:
        ds.DistanceSourceToPatient = float(sid)
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.BitsAllocated = 16 if bits > 8 else 8
    ds.BitsStored, ds.HighBit, ds.PixelRepresentation = bits, bits - 1, 0
    if slope is not None:
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept or 0.0
    if relationship is not None:
        ds.PixelIntensityRelationship = relationship
    if sign is not None:
        ds.PixelIntensityRelationshipSign = sign
    if window is not None:
        ds.WindowCenter, ds.WindowWidth = float(window[0]), float(window[1])
    for key, value in (tags or {}).items():
        setattr(ds, key, value)
    dtype = np.uint16 if ds.BitsAllocated == 16 else np.uint8
    if stored.min() < 0 or stored.max() >= 2**bits:
        raise ValueError(f"stored values {stored.min()}..{stored.max()} do not fit {bits} bits")
    ds.PixelData = stored.astype(dtype).tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path
