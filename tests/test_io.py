"""load_ct: readers, orientation into the Volume storage frame, HU -> mu, masks, crop, errors.

The real CT is read from ../shared/data/pelvis-ct/ relative to the project root (see its README).
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch

import warpdrr
from warpdrr.io import MU_WATER, TOTALSEGMENTATOR_PELVIS, hu_to_mu, load_ct, read_image

from dicom_files import write_ct_series

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pelvis-ct"
CT = DATA / "example_ct.nii.gz"
SEG = DATA / "example_seg_fast_force_split.nii.gz"
needs_ct = pytest.mark.skipif(not CT.exists(), reason=f"real CT not found at {DATA}")


# ---------------------------------------------------------------- HU -> mu


def test_hu_to_mu_is_the_documented_linear_map():
    hu = np.array([-3024.0, -1200.0, -1000.0, -500.0, 0.0, 1000.0, 2000.0])
    mu = hu_to_mu(hu)
    assert mu.dtype == np.float32
    expected = MU_WATER * np.maximum(1 + hu / 1000, 0)  # below -1000 HU: air, by definition
    np.testing.assert_allclose(mu, expected, rtol=1e-6)
    assert mu[4] == pytest.approx(MU_WATER) and mu[5] == pytest.approx(2 * MU_WATER)


def test_hu_floor_sets_air_below_it():
    mu = hu_to_mu(np.array([-200.0, -131.0, -130.0, 40.0]), hu_floor=-130)
    assert mu[0] == 0 and mu[1] == 0
    assert mu[2] == pytest.approx(MU_WATER * 0.87) and mu[3] == pytest.approx(MU_WATER * 1.04)


@pytest.mark.parametrize("kwargs", [{"mu_water": 0.0}, {"mu_water": float("nan")}, {"hu_floor": float("inf")}])
def test_hu_to_mu_rejects_bad_options(kwargs):
    with pytest.raises(ValueError):
        hu_to_mu(np.zeros(3), **kwargs)


# ---------------------------------------------------------------- orientation (synthetic NIfTI)


def _marker_ct():
    """A 20 x 24 x 28 RAS HU grid (2 x 3 x 4 mm voxels) of water with a bone cube in the patient's
    left (low i: RAS +x is towards the patient's right), anterior (high j), superior (high k) corner
    and a dimmer cube in the right-posterior-inferior corner."""
    hu = np.full((20, 24, 28), -1000.0, dtype=np.float32)
    hu[3:11, 3:21, 3:25] = 0.0
    hu[3:7, 15:20, 18:24] = 1500.0  # left, anterior, superior
    hu[8:11, 4:8, 4:8] = 600.0  # more right, posterior, inferior
    affine = np.diag([2.0, 3.0, 4.0, 1.0])
    affine[:3, 3] = (-20.0, 5.0, 100.0)
    return hu, affine


def _reorder(data, affine, perm, flips):
    """The same image stored with array axes permuted (new axis a = old axis perm[a]) and the listed
    new axes reversed, with the affine that keeps every voxel at its world position."""
    out = np.transpose(data, perm)
    P = np.zeros((4, 4))
    for new, old in enumerate(perm):
        P[old, new] = 1.0
    P[3, 3] = 1.0
    F = np.eye(4)
    for a in flips:
        out = np.flip(out, a)
        F[a, a] = -1.0
        F[a, 3] = out.shape[a] - 1
    return np.ascontiguousarray(out), affine @ P @ F


@pytest.mark.parametrize(
    "perm, flips, codes",
    [
        ((0, 1, 2), (), ("R", "A", "S")),
        ((0, 1, 2), (0, 1), ("L", "P", "S")),
        ((0, 1, 2), (0,), ("L", "A", "S")),
        ((2, 0, 1), (1,), ("S", "L", "A")),
        ((1, 2, 0), (0, 2), ("P", "S", "L")),
    ],
)
def test_any_file_orientation_gives_the_same_volume(tmp_path, perm, flips, codes):
    hu, affine = _marker_ct()
    ref_file = tmp_path / "ras.nii.gz"
    nib.save(nib.Nifti1Image(hu, affine), ref_file)
    data, aff = _reorder(hu, affine, perm, flips)
    assert nib.aff2axcodes(aff) == codes
    file = tmp_path / "other.nii.gz"
    nib.save(nib.Nifti1Image(data, aff), file)
    ref = load_ct(ref_file, shape=24, margin=0.0)
    vol = load_ct(file, shape=24, margin=0.0)
    torch.testing.assert_close(vol.values, ref.values, atol=1e-6, rtol=1e-5)
    assert vol.spacing == pytest.approx(ref.spacing)


def test_storage_frame_puts_left_anterior_superior_where_documented(tmp_path):
    hu, affine = _marker_ct()
    file = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(hu, affine), file)
    full, world_full = load_ct(file, shape=40, margin=0.0, return_affine=True)
    big = full.values > 0.8 * full.values.max()
    kc, ic, jc = (torch.nonzero(big).float().mean(0) / 39).tolist()
    assert kc < 0.5, "anterior marker must be at low axis-0 index (AP beam enters anteriorly)"
    assert ic < 0.5, "superior marker must be at low axis-1 index (head at row 0)"
    assert jc > 0.5, "patient's-left marker must be at high axis-2 index (right -> left)"
    # world_from_volume maps the volume frame (x, y, z) mm to RAS: the bright cube's centre lands on it.
    D = full.shape[0]
    s = full.spacing[0]
    centre_vol = np.array([(jc * 39 - (D - 1) / 2) * s, (ic * 39 - (D - 1) / 2) * s, (kc * 39 - (D - 1) / 2) * s])
    ras = world_full[:3, :3] @ centre_vol + world_full[:3, 3]
    idx = np.array([4.5, 16.5, 20.5])  # cube centre in file voxels (i, j, k)
    np.testing.assert_allclose(ras, affine[:3, :3] @ idx + affine[:3, 3], atol=s)


def test_oblique_affine_is_resampled_not_snapped(tmp_path):
    hu, affine = _marker_ct()
    angle = np.deg2rad(10.0)
    rot = np.eye(4)
    rot[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    tilted = rot @ affine  # the same voxels, rotated 10 deg about the S axis in the world
    nib.save(nib.Nifti1Image(hu, affine), tmp_path / "a.nii.gz")
    nib.save(nib.Nifti1Image(hu, tilted), tmp_path / "b.nii.gz")
    a = load_ct(tmp_path / "a.nii.gz", shape=32, threshold_hu=1000, spacing=2.0)
    b = load_ct(tmp_path / "b.nii.gz", shape=32, threshold_hu=1000, spacing=2.0)
    # Same attenuation mass (resampling preserves it to interpolation accuracy) ...
    assert b.values.sum().item() == pytest.approx(a.values.sum().item(), rel=0.05)
    # ... and the block rotated by 10 deg in the axial (axis 0, axis 2) plane, not the axis-snapped
    # original: b is much closer to a rotated copy of a than to a itself.
    from scipy import ndimage

    snapped = (b.values - a.values).abs().sum().item()
    rotated = min(
        np.abs(b.values.numpy() - ndimage.rotate(a.values.numpy(), sign * 10.0, axes=(0, 2), reshape=False, order=1)).sum()
        for sign in (-1.0, 1.0)
    )
    assert rotated < 0.5 * snapped


# ---------------------------------------------------------------- DICOM


def _write_series(folder: Path, hu: np.ndarray, **kwargs):
    return write_ct_series(folder, hu, **kwargs)


def _dicom_hu():
    rng = np.random.default_rng(1)
    hu = np.full((20, 18, 12), -1000.0, dtype=np.float32)
    hu[4:16, 3:15, 2:10] = 40.0
    hu[4:7, 11:15, 6:10] = 1200.0  # low rows: anterior (LPS +row is posterior); high columns: left
    hu += rng.integers(-3, 4, hu.shape) * 2.0
    return hu


def test_dicom_series_matches_the_same_image_as_nifti(tmp_path):
    hu = _dicom_hu()
    _write_series(tmp_path / "series", hu)
    data, affine = read_image(tmp_path / "series")
    np.testing.assert_allclose(data, hu, atol=1.0)  # slope 2: stored values round to 2 HU steps
    # The equivalent NIfTI: LPS voxel (r, c, k) -> RAS by flipping x and y.
    lps = np.array([[0.0, 0.7, 0.0, -50.0], [0.8, 0.0, 0.0, -40.0], [0.0, 0.0, 2.5, 30.0], [0, 0, 0, 1]])
    nib.save(nib.Nifti1Image(data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps), tmp_path / "same.nii.gz")
    np.testing.assert_allclose(affine, np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps, atol=1e-6)
    a = load_ct(tmp_path / "series", shape=16, threshold_hu=500)
    b = load_ct(tmp_path / "same.nii.gz", shape=16, threshold_hu=500)
    torch.testing.assert_close(a.values, b.values)
    # The bone block is anterior (low rows: LPS +row is posterior), towards the patient's left (high
    # columns: LPS +column is left) and superior (high k): low axis 0, low axis 1, high axis 2.
    whole = load_ct(tmp_path / "series", shape=24)
    big = torch.nonzero(whole.values > 0.8 * whole.values.max()).float().mean(0) / 23
    assert big[0] < 0.45 and big[1] < 0.45 and big[2] > 0.55, big


def test_dicom_rescale_slope_intercept_applied(tmp_path):
    hu = _dicom_hu()
    _write_series(tmp_path / "s1", hu, slope=1.0, intercept=-1024.0)
    _write_series(tmp_path / "s2", hu, slope=0.5, intercept=-2000.0, uid="1.2.3.5")
    a, _ = read_image(tmp_path / "s1")
    b, _ = read_image(tmp_path / "s2")
    np.testing.assert_allclose(a, b, atol=0.5)
    np.testing.assert_allclose(a, np.round(hu), atol=0.5)


def test_dicom_mixed_series_is_an_error_and_series_uid_picks_one(tmp_path):
    hu = _dicom_hu()
    _write_series(tmp_path / "mixed", hu, uid="1.2.3.4", description="bone kernel")
    _write_series(tmp_path / "mixed2", hu[:, :, :6], uid="1.2.3.9", description="soft kernel")
    for f in (tmp_path / "mixed2").iterdir():
        f.rename(tmp_path / "mixed" / ("b_" + f.name))
    (tmp_path / "mixed" / "README.txt").write_text("not dicom")
    with pytest.raises(ValueError, match="mixes 2 DICOM series"):
        load_ct(tmp_path / "mixed", shape=8)
    data, _ = read_image(tmp_path / "mixed", series_uid="1.2.3.9")
    assert data.shape == (20, 18, 6)
    with pytest.raises(ValueError, match="is not in"):
        read_image(tmp_path / "mixed", series_uid="9.9")


def test_dicom_gap_and_empty_folder_are_errors(tmp_path):
    hu = _dicom_hu()
    _write_series(tmp_path / "gap", hu, shuffle=False)
    (tmp_path / "gap" / "im005.dcm").unlink()
    with pytest.raises(ValueError, match="unevenly spaced"):
        read_image(tmp_path / "gap")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="no DICOM image files"):
        load_ct(tmp_path / "empty")


# ---------------------------------------------------------------- errors


def test_missing_corrupt_and_not_3d_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such"):
        load_ct(tmp_path / "nope.nii.gz")
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"\x1f\x8b\x08garbage" * 10)
    with pytest.raises(ValueError, match="truncated|corrupt"):
        load_ct(bad)
    truncated = tmp_path / "truncated.nii.gz"
    hu, affine = _marker_ct()
    nib.save(nib.Nifti1Image(hu, affine), truncated)
    truncated.write_bytes(truncated.read_bytes()[:400])
    with pytest.raises(ValueError, match="truncated"):
        load_ct(truncated)
    flat = tmp_path / "flat.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((5, 6), np.float32), np.eye(4)), flat)
    with pytest.raises(ValueError, match="must be 3-D"):
        load_ct(flat)
    four = tmp_path / "four.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((5, 6, 7, 2), np.float32), np.eye(4)), four)
    with pytest.raises(ValueError, match="must be 3-D"):
        load_ct(four)


def test_mask_errors(tmp_path, capsys):
    hu, affine = _marker_ct()
    nib.save(nib.Nifti1Image(hu, affine), tmp_path / "ct.nii.gz")
    labels = np.zeros(hu.shape, np.uint8)
    labels[3:7, 15:20, 18:24] = 5
    nib.save(nib.Nifti1Image(labels, affine), tmp_path / "seg.nii.gz")
    shifted = affine.copy()
    shifted[0, 3] += 3.0
    nib.save(nib.Nifti1Image(labels, shifted), tmp_path / "seg_shifted.nii.gz")
    nib.save(nib.Nifti1Image(labels[:-1], affine), tmp_path / "seg_small.nii.gz")
    ct = tmp_path / "ct.nii.gz"
    for other, detail in (("seg_shifted.nii.gz", "affines up to 3 mm apart"), ("seg_small.nii.gz", "shape")):
        with pytest.raises(ValueError, match=f"another grid than the CT: {detail}") as info:
            load_ct(ct, labels=tmp_path / other)
        assert len(str(info.value).splitlines()) == 1
    with pytest.raises(ValueError, match="none of the labels"):
        load_ct(ct, labels=tmp_path / "seg.nii.gz", keep=[7, 8])
    # The command line names the option whose file or value is at fault.
    from warpdrr.cli import main
    base = ["render", "--ct", str(ct), "--pose", *["0"] * 6, "--shape", "16", "--out", str(tmp_path / "x.npy")]
    capsys.readouterr()
    assert main([*base, "--labels", str(tmp_path / "seg_small.nii.gz")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error: --labels " in err and "resample it onto the CT grid" in err, err
    assert main([*base, "--labels", str(tmp_path / "seg.nii.gz"), "--keep", "7"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error: --keep 7: none of the labels [7]" in err, err
    with pytest.raises(ValueError, match="keeps nothing"):
        load_ct(ct, threshold_hu=5000)
    with pytest.raises(ValueError, match="needs labels"):
        load_ct(ct, keep=[5])
    with pytest.raises(FileNotFoundError):
        load_ct(ct, labels=tmp_path / "missing.nii.gz")
    with pytest.raises(ValueError, match="does not fit|only"):
        load_ct(ct, spacing=1.0, shape=16)
    with pytest.raises(ValueError, match="shape"):
        load_ct(ct, shape=1)
    # A label map that is a CT (non-integer) is refused rather than thresholded silently.
    nib.save(nib.Nifti1Image(hu * 0.37 + 0.5, affine), tmp_path / "not_labels.nii.gz")
    with pytest.raises(ValueError, match="non-integer"):
        load_ct(ct, labels=tmp_path / "not_labels.nii.gz")


def test_label_mask_keeps_only_the_label_and_crops_to_it(tmp_path):
    hu, affine = _marker_ct()
    nib.save(nib.Nifti1Image(hu, affine), tmp_path / "ct.nii.gz")
    labels = np.zeros(hu.shape, np.uint8)
    labels[3:7, 15:20, 18:24] = 5
    labels[8:11, 4:8, 4:8] = 9
    nib.save(nib.Nifti1Image(labels, affine), tmp_path / "seg.nii.gz")
    vol = load_ct(tmp_path / "ct.nii.gz", labels=tmp_path / "seg.nii.gz", keep=5, shape=16, margin=2.0)
    # Label 5 is a 4 x 5 x 6 voxel block of 8 x 15 x 24 mm: the cube's side is its longest side + margins.
    assert vol.spacing[0] == pytest.approx((24.0 + 4.0) / 16)
    total = vol.values.sum().item() * vol.spacing[0] ** 3
    expected = hu_to_mu(np.array(1500.0)) * 8 * 15 * 24  # attenuation x mm^3 of the kept block
    assert total == pytest.approx(float(expected), rel=0.05)


# ---------------------------------------------------------------- the real CT


@pytest.fixture(scope="module")
def real_pelvis():
    return load_ct(CT, labels=SEG, keep=TOTALSEGMENTATOR_PELVIS, shape=48)


@needs_ct
def test_real_ct_loads_masks_and_renders(real_pelvis):
    vol = real_pelvis
    assert vol.shape == (48, 48, 48) and len(set(vol.spacing)) == 1
    assert bool(torch.isfinite(vol.values).all()) and float(vol.values.min()) >= 0
    # Bone only: the pelvis and femurs, about 300 mm across the hips in this patient.
    width = (vol.values.sum((0, 1)) > 0).sum().item() * vol.spacing[2]
    assert 250 < width < 340
    image = warpdrr.render(vol, torch.zeros(1, 6), warpdrr.Geometry.paper().with_detector(32))
    assert image.shape == (1, 32, 32) and float(image.max()) > 0.5


@needs_ct
def test_real_ct_identity_drr_shows_the_left_hip_implant_on_the_image_right_and_low(real_pelvis):
    # The metal implant sits in the left hip, in the CT's lowest slices. In an AP view with the patient's
    # right on the image's left and the head at row 0, it must appear at high columns, in the lower half.
    # Same mask (hence the same crop and frame as real_pelvis), but only the metal (> 2500 HU) kept.
    metal = load_ct(CT, labels=SEG, keep=TOTALSEGMENTATOR_PELVIS, shape=48, hu_floor=2500)
    assert metal.spacing == pytest.approx(real_pelvis.spacing)
    geometry = warpdrr.Geometry.paper().with_detector(48)
    image = warpdrr.render(metal, torch.zeros(1, 6), geometry)[0]
    rows, cols = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    row = float((image * rows).sum() / image.sum())
    col = float((image * cols).sum() / image.sum())
    assert col > 0.6 * 47, f"implant centroid at column {col:.1f} of 48"
    assert row > 0.5 * 47, f"implant centroid at row {row:.1f} of 48"


@needs_ct
def test_real_ct_implant_voxels_land_left_and_inferior():
    # Whole CT, everything below 2500 HU set to air: only the implant remains.
    vol, world = load_ct(CT, shape=40, return_affine=True, hu_floor=2500)
    hot = torch.nonzero(vol.values > 0.5 * vol.values.max()).float().mean(0)
    s = vol.spacing[0]
    centre_vol = np.array([(hot[2] - 19.5) * s, (hot[1] - 19.5) * s, (hot[0] - 19.5) * s])
    ras = world[:3, :3] @ centre_vol + world[:3, 3]
    data, affine = read_image(CT)
    metal = np.argwhere(data > 2500).mean(0)
    np.testing.assert_allclose(ras, affine[:3, :3] @ metal + affine[:3, 3], atol=2 * s)
    assert hot[2] > 20 and hot[1] > 20  # patient's left (axis 2 high), inferior (axis 1 high)
