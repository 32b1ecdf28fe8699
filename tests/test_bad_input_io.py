"""Reading: corrupt or inconsistent CTs and label maps never load silently, and every message
names the real cause.
"""

from __future__ import annotations

import gzip
import os
import tracemalloc
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch

from warpdrr.io import TOTALSEGMENTATOR_PELVIS, estimate_load_bytes, hu_to_mu, label_ids, load_ct, read_image

from dicom_files import write_ct_series

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"
CT = DATA / "example_ct.nii.gz"
SEG = DATA / "example_seg_fast_force_split.nii.gz"
needs_ct = pytest.mark.skipif(not CT.exists(), reason=f"real CT not found at {DATA}")


def _ct(n=(16, 18, 20)):
    hu = np.full(n, -1000.0, np.float32)
    hu[3:13, 3:15, 3:17] = 40.0
    hu[5:9, 6:10, 8:14] = 900.0
    return hu, np.diag([2.0, 2.0, 2.0, 1.0])


def _series_hu():
    hu = np.full((12, 10, 8), -1000.0, np.float32)
    hu[2:10, 2:8, 1:7] = 300.0
    return hu


# ---------------------------------------------------------------- compressed files


def test_a_nifti_with_voxel_size_0_and_no_sform_or_qform_is_refused(tmp_path):
    # nibabel reads such a pixdim as 1 mm with only a warning; the file's own header says 0.
    volume = (np.arange(12 * 12 * 12, dtype=np.float32).reshape(12, 12, 12) % 7) * 100
    path = tmp_path / "zero.nii"
    nib.save(nib.Nifti1Image(volume, None), path)  # no affine: sform and qform codes 0
    raw = bytearray(path.read_bytes())
    raw[80:92] = np.zeros(3, "<f4").tobytes()  # pixdim[1:4]
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"zero.nii' has a voxel size of 0 in its header"):
        load_ct(path)
    spacings = []
    for size in (1.0, 2.0):
        raw[80:92] = np.full(3, size, "<f4").tobytes()
        path.write_bytes(bytes(raw))
        spacings.append(load_ct(path, shape=16).spacing)
    assert spacings[1][0] > spacings[0][0]  # the header's size is used


def test_values_above_any_ct_scale_are_refused(tmp_path):
    volume = np.full((12, 12, 12), -1000.0, np.float32)
    volume[4:8, 4:8, 4:8] = 400.0
    volume[6, 6, 6] = 1e30
    nib.save(nib.Nifti1Image(volume, np.diag([2.0, 2.0, 2.0, 1.0])), tmp_path / "huge.nii.gz")
    with pytest.raises(ValueError, match=r"huge.nii.gz' has voxel values up to 1e\+30, above any CT scale"):
        load_ct(tmp_path / "huge.nii.gz")


def test_gzip_with_flipped_bytes_is_refused_not_loaded(tmp_path):
    hu, affine = _ct()
    plain = tmp_path / "ct.nii"
    nib.save(nib.Nifti1Image(hu, affine), plain)
    raw = plain.read_bytes()
    # Stored (level 0) deflate blocks decode whatever their bytes: only the CRC can tell.
    data = bytearray(gzip.compress(raw, compresslevel=0, mtime=0))
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    bad = tmp_path / "flipped.nii.gz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt.*integrity|CRC"):
        load_ct(bad, shape=8)


# ---------------------------------------------------------------- DICOM series integrity


@pytest.mark.parametrize("keep_bytes", [700, 100])
def test_a_truncated_file_in_a_series_is_an_error_naming_it(tmp_path, keep_bytes):
    files = write_ct_series(tmp_path / "s", _series_hu(), shuffle=False)
    victim = files[-1]
    victim.write_bytes(victim.read_bytes()[:keep_bytes])
    (tmp_path / "s" / "README.txt").write_text("not DICOM, skipped")
    with pytest.raises(ValueError, match=rf"{victim.name}.*truncated|truncated.*{victim.name}"):
        read_image(tmp_path / "s")


def test_a_non_dicom_file_beside_a_series_is_skipped_but_a_truncated_one_is_not_called_non_dicom(tmp_path):
    files = write_ct_series(tmp_path / "s", _series_hu(), shuffle=False)
    (tmp_path / "s" / "notes.txt").write_text("hello")
    data, _ = read_image(tmp_path / "s")
    assert data.shape == (12, 10, 8)
    files[3].write_bytes(files[3].read_bytes()[:900])  # cut inside the pixel data
    with pytest.raises(ValueError, match=files[3].name):
        read_image(tmp_path / "s")


def _edit(key, value, only=None):
    def edit(k, ds):
        if only is None or k == only:
            setattr(ds, key, value)
    return edit


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("PixelSpacing", [-0.8, 0.7], "PixelSpacing .* positive"),
        ("ImageOrientationPatient", [2, 0, 0, 0, 2, 0], "length 2"),
        ("ImageOrientationPatient", [1, 0, 0, 1, 0, 0], "not orthogonal"),
        ("ImageOrientationPatient", [1, 0, 0, 0, 1], "6 finite numbers"),
    ],
)
def test_dicom_series_geometry_is_checked(tmp_path, key, value, message):
    write_ct_series(tmp_path / "s", _series_hu(), extra=_edit(key, value))
    with pytest.raises(ValueError, match=message):
        read_image(tmp_path / "s")


def test_two_interleaved_acquisitions_without_series_uid_are_refused(tmp_path):
    hu = _series_hu()

    def acquisition(number, time):
        def edit(k, ds):
            ds.AcquisitionNumber = number
            ds.AcquisitionTime = time
        return edit

    # Two acquisitions, slices 2.5 mm apart each, offset by 1.25 mm: merged they look like one
    # evenly spaced series of 1.25 mm slices.
    write_ct_series(tmp_path / "s", hu, uid=None, thickness=2.5, extra=acquisition(1, "101500.00"), prefix="a")
    write_ct_series(tmp_path / "s", hu + 5.0, uid=None, thickness=2.5, z0=31.25,
                    extra=acquisition(2, "102000.00"), prefix="b")
    with pytest.raises(ValueError, match="interleaves 2 acquisitions|back and forth"):
        read_image(tmp_path / "s")


def test_acquisition_times_interleaving_are_refused_without_acquisition_numbers(tmp_path):
    hu = _series_hu()
    write_ct_series(tmp_path / "s", hu, uid=None, extra=_edit("AcquisitionTime", "080000"), prefix="a")
    write_ct_series(tmp_path / "s", hu, uid=None, z0=31.25, extra=_edit("AcquisitionTime", "090000"), prefix="b")
    with pytest.raises(ValueError, match="back and forth"):
        read_image(tmp_path / "s")


def test_one_helical_acquisition_with_rising_times_loads(tmp_path):
    write_ct_series(tmp_path / "s", _series_hu(),
                    extra=lambda k, ds: setattr(ds, "AcquisitionTime", f"1000{k:02d}.50"))
    data, _ = read_image(tmp_path / "s")
    assert data.shape == (12, 10, 8)


def test_series_without_uid_are_told_apart_by_series_number(tmp_path):
    hu = _series_hu()
    write_ct_series(tmp_path / "s", hu, uid=None, extra=_edit("SeriesNumber", 3), prefix="a")
    write_ct_series(tmp_path / "s", hu, uid=None, extra=_edit("SeriesNumber", 4), prefix="b")
    with pytest.raises(ValueError, match="mixes 2 DICOM series"):
        read_image(tmp_path / "s")


# ---------------------------------------------------------------- labels and keep


@pytest.fixture()
def ct_and_labels(tmp_path):
    hu, affine = _ct()
    nib.save(nib.Nifti1Image(hu, affine), tmp_path / "ct.nii.gz")
    labels = np.zeros(hu.shape, np.uint8)
    labels[5:9, 6:10, 8:14] = 25  # sacrum
    labels[3:5, 3:6, 3:6] = 2
    labels[10:12, 3:6, 3:6] = 5
    nib.save(nib.Nifti1Image(labels, affine), tmp_path / "seg.nii.gz")
    return tmp_path / "ct.nii.gz", tmp_path / "seg.nii.gz", hu, affine


@pytest.mark.parametrize("keep, error", [("25", ValueError), (True, TypeError), ([25, False], TypeError),
                                         (25.0, TypeError), ("not_a_bone", ValueError), (0, ValueError), ([], ValueError)])
def test_keep_accepts_only_integers_and_label_names(ct_and_labels, keep, error):
    ct, seg, _, _ = ct_and_labels
    with pytest.raises(error, match="keep"):
        load_ct(ct, labels=seg, keep=keep, shape=8)


def test_keep_by_name_is_keep_by_id(ct_and_labels):
    ct, seg, _, _ = ct_and_labels
    by_id = load_ct(ct, labels=seg, keep=25, shape=12)
    by_name = load_ct(ct, labels=seg, keep="sacrum", shape=12)
    torch.testing.assert_close(by_name.values, by_id.values)
    assert label_ids(["sacrum", 2, np.int64(5)]) == ((25, 2, 5), ("sacrum", None, None))
    assert label_ids(["sacrum", "vertebrae_S1", "vertebrae_L5", "femur_left", "femur_right", "hip_left",
                      "hip_right"])[0] == TOTALSEGMENTATOR_PELVIS


def test_the_ct_given_as_its_own_label_map_is_refused(ct_and_labels, tmp_path):
    ct, _, hu, affine = ct_and_labels
    with pytest.raises(ValueError, match="CT file itself"):
        load_ct(ct, labels=ct, shape=8)
    # An integer-valued copy of the CT (HU stored as int16) is not a label map either.
    nib.save(nib.Nifti1Image(np.round(hu).astype(np.int16), affine), tmp_path / "ct_copy.nii.gz")
    with pytest.raises(ValueError, match="negative values.*CT"):
        load_ct(ct, labels=tmp_path / "ct_copy.nii.gz", shape=8)
    many = (np.arange(hu.size).reshape(hu.shape) % 3000).astype(np.int16)
    nib.save(nib.Nifti1Image(many, affine), tmp_path / "image.nii.gz")
    with pytest.raises(ValueError, match="distinct values"):
        load_ct(ct, labels=tmp_path / "image.nii.gz", shape=8)


# ---------------------------------------------------------------- messages name the real cause


def test_a_fifo_is_named_a_fifo_not_a_missing_file(tmp_path):
    fifo = tmp_path / "ct.nii.gz"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="FIFO"):
        load_ct(fifo)


def test_tiny_voxels_are_named_and_metre_units_are_converted(tmp_path):
    hu, _ = _ct()
    nib.save(nib.Nifti1Image(hu, np.diag([3e-4, 3e-4, 3e-4, 1.0])), tmp_path / "tiny.nii.gz")
    with pytest.raises(ValueError, match=r"voxel sizes 0.0003 x 0.0003 x 0.0003 mm.*metres"):
        load_ct(tmp_path / "tiny.nii.gz", shape=8)
    # The same grid with the header saying metres is 0.3 mm voxels.
    metres = nib.Nifti1Image(hu, np.diag([3e-4, 3e-4, 3e-4, 1.0]))
    metres.header.set_xyzt_units("meter")
    nib.save(metres, tmp_path / "metres.nii.gz")
    nib.save(nib.Nifti1Image(hu, np.diag([0.3, 0.3, 0.3, 1.0])), tmp_path / "mm.nii.gz")
    a = load_ct(tmp_path / "metres.nii.gz", shape=8)
    b = load_ct(tmp_path / "mm.nii.gz", shape=8)
    assert a.spacing == pytest.approx(b.spacing)
    torch.testing.assert_close(a.values, b.values)


def test_a_single_slice_ct_is_named_as_such(tmp_path):
    hu = np.full((30, 30, 1), 100.0, np.float32)
    nib.save(nib.Nifti1Image(hu, np.eye(4)), tmp_path / "one.nii.gz")
    with pytest.raises(ValueError, match="1 slice.*at least 2"):
        load_ct(tmp_path / "one.nii.gz", shape=8)


# ---------------------------------------------------------------- sizes estimated before allocating


def test_huge_shapes_are_refused_before_allocating(ct_and_labels):
    ct, _, _, _ = ct_and_labels
    with pytest.raises(ValueError, match="shape=100000.*max_bytes"):
        load_ct(ct, shape=100000)
    with pytest.raises(ValueError, match="max_bytes"):
        load_ct(ct, shape=64, max_bytes=1e6)
    assert load_ct(ct, shape=64, max_bytes=1e9).shape == (64, 64, 64)  # the caller can raise the limit


def test_a_file_too_large_for_the_limit_is_refused_from_its_header(tmp_path):
    hu = np.zeros((200, 200, 200), np.int16)  # 8M voxels, compressed to almost nothing
    nib.save(nib.Nifti1Image(hu, np.eye(4)), tmp_path / "big.nii.gz")
    with pytest.raises(ValueError, match="8,000,000 voxels.*limit"):
        load_ct(tmp_path / "big.nii.gz", shape=16, max_bytes=50e6)


@needs_ct
def test_memory_estimate_bounds_the_peak_on_the_real_ct():
    # The issue measured 2.2 GB for shape=256 on this 1.4 M-voxel CT; the estimate must bound the
    # peak and stay within a few times of it.
    for shape, kwargs, channels in ((160, {}, 0), (64, {}, 0), (96, dict(labels=SEG, keep=TOTALSEGMENTATOR_PELVIS,
                                                            return_labels=True), 7)):
        tracemalloc.start()
        load_ct(CT, shape=shape, **kwargs)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        estimate = estimate_load_bytes(shape, 122 * 101 * 112, channels, labels="labels" in kwargs)
        assert peak <= estimate <= 4 * peak, (shape, peak / 2**20, estimate / 2**20)
    assert peak < 400 * 2**20


# ---------------------------------------------------------------- HU kept


def test_load_ct_keeps_hu_resampled_like_the_attenuation(ct_and_labels):
    ct, seg, hu, _ = ct_and_labels
    vol = load_ct(ct, shape=20, hu_floor=-500)
    assert vol.hu is not None and vol.hu.shape == vol.values.shape and vol.hu.dtype == torch.float32
    torch.testing.assert_close(vol.values, torch.from_numpy(hu_to_mu(vol.hu.numpy())), atol=1e-7, rtol=1e-5)
    assert float(vol.hu.min()) == pytest.approx(-1000.0)  # air and the hu_floor-ed voxels
    assert float(vol.hu.max()) <= 900.0 + 1e-3
    masked = load_ct(ct, labels=seg, keep="sacrum", shape=20, margin=4.0)
    # Outside the mask the CT is air (-1000 HU), inside it is the 900 HU block.
    assert float(masked.hu.min()) == pytest.approx(-1000.0)
    assert float(masked.hu.max()) == pytest.approx(900.0, abs=1.0)
    assert bool(((masked.hu > -1000.0) == (masked.values > 0)).all())


@needs_ct
def test_real_ct_hu_matches_the_file():
    vol = load_ct(CT, shape=48, antialias=False)
    data, _ = read_image(CT)
    assert float(vol.hu.max()) <= float(data.max()) + 1e-3
    assert float(vol.hu.min()) >= -1000.0
    # Soft tissue is most of the body: the median of the body voxels is that of the file's, to a few HU.
    body_out = vol.hu[vol.hu > -500].median().item()
    body_in = float(np.median(data[data > -500]))
    assert body_out == pytest.approx(body_in, abs=15.0)
