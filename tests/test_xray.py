"""read_xray: radiograph files (DICOM DX / CR / XA / RF, PNG / TIFF / NPY) -> line integrals + Geometry.

DICOM files are written with pydicom by tests/dicom_files.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import warpdrr
from warpdrr import Geometry, read_xray

from dicom_files import write_xray


def _ramp(h=30, w=28, lo=100, hi=3000):
    """A smooth, asymmetric test image of stored values (no two rows or columns alike)."""
    i, j = np.mgrid[0:h, 0:w]
    value = lo + (hi - lo) * (0.6 * i / (h - 1) + 0.4 * (j / (w - 1)) ** 2)
    return np.round(value).astype(np.uint16)


# ---------------------------------------------------------------- geometry from the header


def test_geometry_equals_the_header_tags(tmp_path):
    path = write_xray(tmp_path / "a.dcm", _ramp(), sdd=1100.0, sid=750.0, pixel=(0.15, 0.14))
    image, g = read_xray(path)
    assert image.shape == (30, 28) and image.dtype == torch.float32
    assert (g.height, g.width) == (30, 28)
    assert g.sdd == 1100.0 and g.sid == 750.0
    assert g.pixel_size_y == pytest.approx(0.15) and g.pixel_size == pytest.approx(0.14)  # DICOM: row, column
    assert g.x0 == 0.0 and g.y0 == 0.0


def test_pixel_spacing_fallback_and_patient_calibrated_spacing(tmp_path):
    plain = write_xray(tmp_path / "p.dcm", _ramp(), modality="CR", pixel=(0.2, 0.25), spacing_tag="PixelSpacing")
    _, g = read_xray(plain)
    assert (g.pixel_size_y, g.pixel_size) == pytest.approx((0.2, 0.25))
    # PixelSpacing calibrated at the patient is smaller than the detector pitch by the magnification.
    calibrated = write_xray(tmp_path / "c.dcm", _ramp(), pixel=(0.2, 0.25), spacing_tag="PixelSpacing",
                            tags=dict(PixelSpacingCalibrationType="GEOMETRY", EstimatedRadiographicMagnificationFactor=1.2))
    _, g = read_xray(calibrated)
    assert (g.pixel_size_y, g.pixel_size) == pytest.approx((0.24, 0.3))


def test_enhanced_geometry_in_functional_groups_and_isocenter_distance(tmp_path):
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    geometry = Dataset()
    geometry.DistanceSourceToIsocenter = 700.0
    geometry.DistanceSourceToDetector = 1150.0
    item = Dataset()
    item.XRayGeometrySequence = Sequence([geometry])
    path = write_xray(tmp_path / "e.dcm", _ramp(), modality="XA", sdd=None, sid=900.0,
                      tags=dict(SharedFunctionalGroupsSequence=Sequence([item])))
    _, g = read_xray(path)
    assert g.sdd == 1150.0 and g.sid == 700.0  # DistanceSourceToIsocenter wins over DistanceSourceToPatient


def test_overrides_replace_header_values(tmp_path):
    path = write_xray(tmp_path / "a.dcm", _ramp(), sdd=None, sid=None)
    with pytest.raises(ValueError, match=r"no DistanceSourceToDetector \(0018,1110\).*sdd="):
        read_xray(path)
    _, g = read_xray(path, sdd=1000.0, sid=600.0, x0=1.5)
    assert (g.sdd, g.sid, g.x0, g.y0) == (1000.0, 600.0, 1.5, 0.0)


# ---------------------------------------------------------------- principal point


def _placed(tmp_path, name, rotation=0, flip="NO", isocentre=True, modality="XA"):
    tags = dict(FieldOfViewOrigin=[100, 60], DetectorElementSpacing=[0.2, 0.2])
    if rotation or flip != "NO":
        tags.update(FieldOfViewRotation=str(rotation), FieldOfViewHorizontalFlip=flip)
    if isocentre:
        tags["PositionOfIsocenterProjection"] = [140.5, 110.5]
    else:
        tags.update(DetectorActiveOrigin=[2.0, 4.0], DetectorActiveDimensions=[52.4, 36.4])
    return write_xray(tmp_path / name, _ramp(40, 50), modality=modality, pixel=(0.4, 0.4), tags=tags)


def test_principal_point_from_the_isocentre_projection(tmp_path):
    # Field of view: top-left corner 100 rows, 60 columns of 0.2 mm elements into the detector, 40 x 50
    # pixels of 0.4 mm, so its centre is at (20 + 8, 12 + 10) = (28, 22) mm (row, column). The isocentre
    # projects to element (140.5, 110.5) from the top-left element's centre: (141 * 0.2, 111 * 0.2)
    # = (28.2, 22.2) mm. The image centre sits 0.2 mm up and 0.2 mm left of the principal point.
    _, g = read_xray(_placed(tmp_path, "a.dcm"))
    assert (g.x0, g.y0) == pytest.approx((-0.2, -0.2))
    # Rotated 90 deg clockwise: before rotation the field is 50 rows x 40 columns, centre (20 + 10,
    # 12 + 8) = (30, 20) mm: (dx, dy) = (-2.2, +1.8) on the detector, which the rotation turns into
    # (-dy, dx) = (-1.8, -2.2) in the stored image.
    _, g = read_xray(_placed(tmp_path, "b.dcm", rotation=90))
    assert (g.x0, g.y0) == pytest.approx((-1.8, -2.2))
    _, g = read_xray(_placed(tmp_path, "c.dcm", rotation=90, flip="YES"))
    assert (g.x0, g.y0) == pytest.approx((1.8, -2.2))


def test_principal_point_at_the_active_area_centre_without_isocentre(tmp_path):
    # Active area centre: (2 + 26.2, 4 + 18.2) = (28.2, 22.2) mm, as the isocentre above.
    _, g = read_xray(_placed(tmp_path, "a.dcm", isocentre=False, modality="DX"))
    assert (g.x0, g.y0) == pytest.approx((-0.2, -0.2))


# ---------------------------------------------------------------- intensities


def test_monochrome1_is_inverted(tmp_path):
    stored = _ramp()
    a, _ = read_xray(write_xray(tmp_path / "m2.dcm", stored, photometric="MONOCHROME2"))
    b, _ = read_xray(write_xray(tmp_path / "m1.dcm", 4095 - stored, bits=12, photometric="MONOCHROME1"))
    torch.testing.assert_close(b, a, atol=1e-6, rtol=0)
    assert float(a[-1, -1]) == 1.0 and float(a[0, 0]) == 0.0  # bright stays bright: bone bright
    c, _ = read_xray(write_xray(tmp_path / "m2i.dcm", stored), invert=True)
    torch.testing.assert_close(c, 1 - a, atol=1e-6, rtol=0)


def test_rescale_and_voi_window_are_applied(tmp_path):
    stored = _ramp(lo=0, hi=4000)
    centre, width = 1100.0, 1001.0  # the rescaled values run 100..2100
    path = write_xray(tmp_path / "w.dcm", stored, slope=0.5, intercept=100.0, window=(centre, width))
    image, _ = read_xray(path)
    x = stored * 0.5 + 100.0  # the modality LUT
    expected = np.clip((x - (centre - 0.5)) / (width - 1) + 0.5, 0, 1)  # DICOM's linear window
    np.testing.assert_allclose(image.numpy(), expected, atol=1e-5)
    assert (image == 0).any() and (image == 1).any()  # the window clips at both ends
    raw, _ = read_xray(path, voi_lut=False)
    np.testing.assert_allclose(raw.numpy(), (x - x.min()) / (x.max() - x.min()), atol=1e-6)


def test_voi_lut_sequence_is_applied(tmp_path):
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    stored = (np.arange(30 * 28).reshape(30, 28) % 256).astype(np.uint16)
    lut = Dataset()
    lut.LUTDescriptor = [256, 0, 16]
    table = (np.arange(256) ** 2 // 16).astype(np.uint16)  # a curved display LUT
    lut.LUTData = table.tobytes()
    lut["LUTData"].VR = "OW"
    path = write_xray(tmp_path / "l.dcm", stored, bits=8, tags=dict(VOILUTSequence=Sequence([lut])))
    image, _ = read_xray(path)
    mapped = table[stored].astype(np.float64)
    np.testing.assert_allclose(image.numpy(), (mapped - mapped.min()) / (mapped.max() - mapped.min()), atol=1e-6)


def test_multi_frame_takes_a_frame_index(tmp_path):
    frames = np.stack([_ramp(), _ramp()[::-1].copy(), _ramp()[:, ::-1].copy()])
    path = write_xray(tmp_path / "mf.dcm", frames, modality="XA")
    one, _ = read_xray(path, frame=1)
    alone, _ = read_xray(write_xray(tmp_path / "f1.dcm", frames[1], modality="XA"))
    torch.testing.assert_close(one, alone)
    with pytest.raises(ValueError, match="holds 3 frames: pass frame=0..2"):
        read_xray(path)
    with pytest.raises(ValueError, match="frame=3 is out of range"):
        read_xray(path, frame=3)


def test_linear_image_becomes_line_integrals(tmp_path):
    lines = np.zeros((30, 28))
    lines[5:25, 6:22] = np.linspace(0.2, 3.0, 16)[None, :]  # a body beside unattenuated air
    i0 = 60000.0
    stored = np.round(i0 * np.exp(-lines)).astype(np.uint16)
    path = write_xray(tmp_path / "raw.dcm", stored, relationship="LIN", sign=1,
                      tags=dict(PresentationIntentType="FOR PROCESSING"))
    image, _ = read_xray(path)  # "auto": PixelIntensityRelationship LIN
    np.testing.assert_allclose(image.numpy(), lines, atol=2e-3)  # 16-bit rounding of I
    given, _ = read_xray(path, i0=2 * i0)
    np.testing.assert_allclose(given.numpy(), lines + np.log(2.0), atol=2e-3)
    with pytest.raises(ValueError, match="Sign .*-1"):
        read_xray(write_xray(tmp_path / "neg.dcm", stored, relationship="LIN", sign=-1))


# ---------------------------------------------------------------- crop and resample


def test_header_shutter_crops_and_moves_the_detector_centre(tmp_path):
    tags = dict(ShutterShape="RECTANGULAR", ShutterLeftVerticalEdge=4, ShutterRightVerticalEdge=26,
                ShutterUpperHorizontalEdge=2, ShutterLowerHorizontalEdge=24)
    path = write_xray(tmp_path / "s.dcm", _ramp(), pixel=(0.3, 0.2), tags=tags)
    full, g_full = read_xray(path, crop=None)
    image, g = read_xray(path)  # crop="header"
    # 1-based edges: rows 2..24 and columns 4..26 are exposed -> (top, bottom, left, right) = (1, 6, 3, 2).
    assert image.shape == (23, 23) and (g.height, g.width) == (23, 23)
    raw_full, _ = read_xray(path, crop=None, intensity="line_integral")
    raw, _ = read_xray(path, intensity="line_integral")
    torch.testing.assert_close(raw, raw_full[1:24, 3:26])
    assert g.x0 == pytest.approx((3 - 2) / 2 * 0.2) and g.y0 == pytest.approx((1 - 6) / 2 * 0.3)
    # Pixel centres stay where they were on the detector: the cropped detector's first pixel is the
    # full detector's pixel (1, 3).
    def centre(geom, i, j):
        return (geom.x0 + (j - (geom.width - 1) / 2) * geom.pixel_size,
                geom.y0 + (i - (geom.height - 1) / 2) * geom.pixel_size_y)
    assert centre(g, 0, 0) == pytest.approx(centre(g_full, 1, 3))


def test_auto_crop_removes_flat_borders(tmp_path):
    stored = _ramp()
    stored[:3] = 4000  # a blanked shutter band at the top
    stored[:, -2:] = 0  # and at the right
    image, g = read_xray(write_xray(tmp_path / "b.dcm", stored), crop="auto")
    assert image.shape == (27, 26)
    explicit, g2 = read_xray(write_xray(tmp_path / "b2.dcm", stored), crop=(3, 0, 0, 2))
    torch.testing.assert_close(image, explicit)
    assert g == g2


def test_resampling_keeps_the_field_of_view(tmp_path):
    path = write_xray(tmp_path / "r.dcm", _ramp(60, 56), pixel=(0.3, 0.2), tags=dict(
        FieldOfViewOrigin=[100, 60], DetectorElementSpacing=[0.1, 0.1], DetectorActiveOrigin=[0.0, 0.0],
        DetectorActiveDimensions=[30.0, 20.0]))
    full, g_full = read_xray(path)
    small, g = read_xray(path, detector=(15, 14))
    assert small.shape == (15, 14)
    assert g == g_full.with_detector(15, 14)
    assert g.width * g.pixel_size == pytest.approx(g_full.width * g_full.pixel_size)
    assert (g.x0, g.y0) == (g_full.x0, g_full.y0)
    # Area averaging by 4 x 4: each coarse pixel is the mean of its block.
    np.testing.assert_allclose(small.numpy(), full.numpy().reshape(15, 4, 14, 4).mean((1, 3)), atol=1e-5)


# ---------------------------------------------------------------- other files


def test_png_and_npy_take_the_callers_geometry(tmp_path):
    geometry = Geometry.paper().with_detector(24, 20)
    drr = np.random.default_rng(0).random((24, 20)).astype(np.float32)
    np.save(tmp_path / "d.npy", drr)
    image, g = read_xray(tmp_path / "d.npy", geometry=geometry)
    assert g == geometry
    np.testing.assert_array_equal(image.numpy(), drr)  # line integrals as they are
    png = tmp_path / "d.png"
    Image.fromarray(np.round(drr * 255).astype(np.uint8), mode="L").save(png)
    image, g = read_xray(png, sdd=1000.0, sid=700.0, pixel_size=0.5)
    assert (g.sdd, g.sid, g.pixel_size, g.pixel_size_y, g.height, g.width) == (1000.0, 700.0, 0.5, 0.5, 24, 20)
    np.testing.assert_allclose(image.numpy(), (np.round(drr * 255) - np.round(drr * 255).min())
                               / np.ptp(np.round(drr * 255)), atol=1e-6)


def test_a_drr_written_as_a_raw_dx_reads_back_as_the_drr(tmp_path):
    volume = warpdrr.pelvis_phantom(21, shape=32)
    geometry = Geometry.paper().with_detector(24)
    pose = torch.tensor([[5.0, -3.0, 2.0, 4.0, -6.0, 10.0]])
    drr = warpdrr.render(volume, pose, geometry)[0].double().numpy()
    stored = np.round(50000 * np.exp(-drr)).astype(np.uint16)
    path = write_xray(tmp_path / "drr.dcm", stored, sdd=geometry.sdd, sid=geometry.sid,
                      pixel=(geometry.pixel_size_y, geometry.pixel_size), relationship="LIN", sign=1)
    image, g = read_xray(path, i0=50000)
    assert g == geometry
    np.testing.assert_allclose(image.numpy(), drr, atol=1e-3)


# ---------------------------------------------------------------- errors: one line naming the tag or value


@pytest.mark.parametrize(
    "write, read, message",
    [
        (dict(modality="CT"), {}, r"Modality \(0008,0060\) 'CT' is not a radiograph"),
        (dict(sid=None), {}, r"no DistanceSourceToPatient \(0018,1111\)"),
        (dict(sid=1200.0, sdd=1000.0), {}, "1200 mm is not less than"),
        (dict(sdd=-5.0), {}, r"DistanceSourceToDetector \(0018,1110\) -5 mm must be positive"),
        (dict(pixel=(-0.1, 0.1)), {}, r"ImagerPixelSpacing \(0018,1164\) \[-0.1, 0.1\] must be two positive"),
        (dict(spacing_tag=None), {}, r"no ImagerPixelSpacing \(0018,1164\) or PixelSpacing"),
        (dict(photometric="PALETTE COLOR"), {}, r"PhotometricInterpretation \(0028,0004\) 'PALETTE COLOR'"),
        (dict(tags=dict(FieldOfViewOrigin=[1, 2], DetectorElementSpacing=[0.2, 0.2], FieldOfViewRotation="45",
                        DetectorActiveDimensions=[10.0, 10.0])), {}, r"FieldOfViewRotation \(0018,7032\) 45"),
        ({}, dict(frame=1), "frame=1 is out of range"),
        ({}, dict(crop=(15, 15, 0, 0)), "leaves nothing"),
        ({}, dict(intensity="bright"), "intensity must be one of"),
        ({}, dict(geometry=Geometry.paper()), "128 x 128 detector but"),
        ({}, dict(invert=True, intensity="linear"), "invert=True is for display"),
        ({}, dict(i0=100.0), "i0 is the unattenuated intensity of a linear"),
        ({}, dict(detector=0), "detector must be a positive"),
    ],
)
def test_errors_are_one_line_naming_the_tag_or_value(tmp_path, write, read, message):
    path = write_xray(tmp_path / "x.dcm", _ramp(), **write)
    with pytest.raises((ValueError, TypeError), match=message) as info:
        read_xray(path, **read)
    assert len(str(info.value).splitlines()) == 1


def test_file_level_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such radiograph file"):
        read_xray(tmp_path / "missing.dcm")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(ValueError, match="read_xray reads DICOM"):
        read_xray(tmp_path / "x.bmp", sdd=1000.0, sid=700.0, pixel_size=0.5)
    np.save(tmp_path / "x.npy", np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match="carries no C-arm geometry: .*sid=.*pixel_size="):
        read_xray(tmp_path / "x.npy", sdd=1000.0)
    Image.fromarray(np.zeros((6, 6, 3), np.uint8) + np.array([10, 20, 30], np.uint8)).save(tmp_path / "c.png")
    with pytest.raises(ValueError, match="colour image"):
        read_xray(tmp_path / "c.png", sdd=1000.0, sid=700.0, pixel_size=0.5)
    rgba = np.zeros((6, 6, 4), np.uint8) + np.array([90, 90, 90, 255], np.uint8)
    rgba[0, 0] = (10, 10, 10, 255)
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    assert read_xray(tmp_path / "opaque.png", sdd=1000.0, sid=700.0, pixel_size=0.5)[0].shape == (6, 6)
    rgba[2, 3, 3] = 0
    Image.fromarray(rgba).save(tmp_path / "alpha.png")
    with pytest.raises(ValueError, match="has transparent pixels"):
        read_xray(tmp_path / "alpha.png", sdd=1000.0, sid=700.0, pixel_size=0.5)
    huge = np.ones((6, 6), np.float32)
    huge[2, 2] = 1e30
    np.save(tmp_path / "huge.npy", huge)
    with pytest.raises(ValueError, match="pixel values up to 1e\\+30, too large to compare in float32"):
        read_xray(tmp_path / "huge.npy", sdd=1000.0, sid=700.0, pixel_size=0.5)
    Image.fromarray(np.full((6, 6), 7, np.uint8)).save(tmp_path / "flat.png")
    with pytest.raises(ValueError, match="no contrast"):
        read_xray(tmp_path / "flat.png", sdd=1000.0, sid=700.0, pixel_size=0.5)
    (tmp_path / "broken.dcm").write_bytes(b"\0" * 128 + b"DICM" + b"\x02\x00")
    with pytest.raises(ValueError, match="broken.dcm.* is truncated"):
        read_xray(tmp_path / "broken.dcm")
    whole = write_xray(tmp_path / "whole.dcm", _ramp()).read_bytes()
    (tmp_path / "cut.dcm").write_bytes(whole[:300])  # cut inside its header
    with pytest.raises(ValueError, match=r"cut.dcm.* has neither Modality .* it is truncated"):
        read_xray(tmp_path / "cut.dcm")


@pytest.mark.skipif(not hasattr(warpdrr, "simulate_xray"), reason="warpdrr.simulate_xray (branch sim) not merged")
def test_a_simulated_radiograph_as_a_dx_reads_back_bone_bright(tmp_path):
    volume = warpdrr.pelvis_phantom(21, shape=32)
    geometry = Geometry.paper().with_detector(32)
    pose = torch.zeros(1, 6)
    xray = warpdrr.simulate_xray(volume, pose, geometry, seed=0)[0].double().numpy()
    stored = np.round((xray - xray.min()) / np.ptp(xray) * 4095).astype(np.uint16)
    path = write_xray(tmp_path / "sim.dcm", 4095 - stored, bits=12, photometric="MONOCHROME1",
                      sdd=geometry.sdd, sid=geometry.sid, pixel=(geometry.pixel_size_y, geometry.pixel_size))
    image, g = read_xray(path)
    assert g == geometry
    drr = warpdrr.render(volume, pose, geometry)[0].numpy()
    assert np.corrcoef(image.numpy().ravel(), drr.ravel())[0, 1] > 0.8  # bone bright, like the DRR
