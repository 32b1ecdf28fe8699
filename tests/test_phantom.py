"""pelvis_phantom: determinism, distinct subjects, densities, symmetry within limits, size, errors."""

from __future__ import annotations

import time

import pytest
import torch

import warpdrr
from warpdrr.phantom import FIELD_MM, GRID_CENTRE, PARAMETER_RANGES, pelvis_parameters, pelvis_phantom
from warpdrr.phantom.pelvis import HIP_U, MU_CORTICAL, MU_TRABECULAR


def test_cohort_split_matches_the_paper():
    assert list(warpdrr.TRAIN_SUBJECTS) == list(range(20))
    assert list(warpdrr.TEST_SUBJECTS) == list(range(20, 25))


def test_deterministic_and_returns_fresh_copies():
    a = pelvis_phantom(3, shape=32)
    a.values += 1.0  # editing a returned volume must not change the cache
    b = pelvis_phantom(3, shape=32)
    warpdrr.phantom.pelvis.clear_cache()
    c = pelvis_phantom(3, shape=32)  # rebuilt from scratch
    assert torch.equal(b.values, c.values)
    assert not torch.equal(a.values, b.values)
    assert b.shape == (32, 32, 32) and b.spacing == (FIELD_MM / 32,) * 3
    assert b.values.dtype == torch.float32 and float(b.values.min()) >= 0


def test_parameters_are_in_their_ranges_and_differ_between_subjects():
    params = [pelvis_parameters(s) for s in range(25)]
    for p in params:
        for name, (lo, hi) in PARAMETER_RANGES.items():
            assert lo <= p[name] <= hi, name
    assert pelvis_parameters(7) == params[7]
    sizes = [p["size"] for p in params]
    assert len(set(sizes)) == 25 and max(sizes) - min(sizes) > 0.08


def test_all_25_subjects_are_distinct_volumes():
    vols = torch.stack([pelvis_phantom(s, shape=16).values for s in range(25)]).reshape(25, -1)
    diff = torch.cdist(vols, vols)
    norm = vols.norm(dim=1)
    off_diagonal = diff[~torch.eye(25, dtype=bool)]
    # Every pair differs by at least 5 % of a volume's norm (subjects vary in size, shape and density).
    assert float(off_diagonal.min()) > 0.05 * float(norm.mean())


def test_cortex_denser_than_trabecular_bone():
    n = 96
    vol = pelvis_phantom(0, shape=n)
    p = pelvis_parameters(0)
    density = p["density"]
    s = vol.spacing[0]
    index = lambda v, axis: int(round((v - GRID_CENTRE[axis]) / s + (n - 1) / 2))
    # The left femoral head's centre is trabecular bone.
    hip = (
        (HIP_U + p["head_dx"]) * p["size"] * p["width"] * (1 + p["asym_width"]),
        (p["head_dy"] + p["asym_head_dy"]) * p["size"] * p["height"],
        0.0,
    )
    k, i, j = index(hip[2], 2), index(hip[1], 1), index(hip[0], 0)
    centre = float(vol.values[k - 1: k + 2, i - 1: i + 2, j - 1: j + 2].mean())
    assert centre == pytest.approx(MU_TRABECULAR * density, rel=0.25)
    # 90 mm below it, a line across the left femoral shaft crosses cortex, medullary canal, cortex.
    row = index(hip[1] + 90.0, 1)
    left = vol.values[:, row, n // 2:]
    k = int(round(float(torch.nonzero(left > 0).float()[:, 0].mean())))  # through the shaft's axis
    line = left[k]
    walls = (line > 0.7 * float(line.max())).nonzero().flatten()
    assert float(line.max()) == pytest.approx(MU_CORTICAL * density, rel=0.2)
    inside = line[int(walls[0]): int(walls[-1]) + 1]
    assert float(inside.min()) < 0.6 * float(line.max()), "no medullary canal between the cortices"
    assert float(vol.values.max()) <= MU_CORTICAL * PARAMETER_RANGES["density"][1] * 1.001


def test_bone_brighter_than_soft_tissue_and_bone_only_default():
    bone = pelvis_phantom(5, shape=48)
    body = pelvis_phantom(5, shape=48, soft_tissue=True)
    bone_voxels = bone.values > 0.5 * float(bone.values.max())
    tissue_voxels = (body.values > 0) & (bone.values == 0)
    assert int(tissue_voxels.sum()) > 10 * int(bone_voxels.sum())
    assert float(body.values[bone_voxels].mean()) > 1.5 * float(body.values[tissue_voxels].mean())
    assert 0.017 < float(body.values[tissue_voxels].mean()) < 0.021  # muscle and fat, 1/mm
    # Bone only by default: everything away from the bones is air, the corners in particular.
    assert float(bone.values[:, :4, :4].abs().sum()) == 0 and float(bone.values[:4].sum()) == 0
    assert float(body.values[:, :2].sum()) > 0  # the soft-tissue body runs off the top of the grid


def test_identity_drr_fills_the_paper_field_and_is_nearly_but_not_exactly_symmetric():
    geometry = warpdrr.Geometry.paper().with_detector(64)
    for subject in (0, 21):
        vol = pelvis_phantom(subject, shape=64)
        image = warpdrr.render(vol, torch.zeros(1, 6), geometry)[0]
        # The pelvis spans most of the 218 mm field at the isocentre (columns with bone in them).
        cols = (image > 0.05 * float(image.max())).any(0).nonzero().flatten()
        assert int(cols[-1] - cols[0] + 1) > 0.75 * 64
        mirrored = torch.flip(image, dims=[1])
        asym = float((image - mirrored).abs().sum() / image.sum())
        # Left and right are alike (realistic) but not identical (the pose stays identifiable).
        assert 0.02 < asym < 0.35, asym
        # Bone width across the iliac wings (rows above the hip centres), mm: about 200-220 mm.
        hip_row = int(round((0.0 - GRID_CENTRE[1]) / vol.spacing[1] + 31.5))
        wings = (vol.values[:, : hip_row - 8] > 0).any(0).any(0).nonzero().flatten()
        assert 180 < float((wings[-1] - wings[0] + 1) * vol.spacing[2]) < 245


def test_head_at_row_zero_and_femurs_below():
    vol = pelvis_phantom(1, shape=48)
    rows = vol.values.sum((0, 2))
    top = rows[:24].nonzero().flatten()
    # Bone reaches the top half only through L5 and the iliac crests, which lie above the hips ...
    assert len(top) > 0
    # ... while the femoral shafts run off the bottom of the grid (cut as a cropped CT would be).
    assert float(vol.values[:, -1, :].sum()) > 0 and float(vol.values[:, 0, :].sum()) == 0


def test_fast_enough():
    warpdrr.phantom.pelvis.clear_cache()
    start = time.perf_counter()
    pelvis_phantom(11, shape=96)
    assert time.perf_counter() - start < 10.0


@pytest.mark.parametrize("subject", [-1, 2.0, "3", True, None])
def test_bad_subject(subject):
    with pytest.raises(ValueError, match="subject"):
        pelvis_phantom(subject)


@pytest.mark.parametrize("shape", [4, 32.0, "64", False])
def test_bad_shape(shape):
    with pytest.raises(ValueError, match="shape"):
        pelvis_phantom(0, shape=shape)
