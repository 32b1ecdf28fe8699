"""Label maps and their projections: one channel per structure, path lengths in mm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import warpdrr
from warpdrr import Geometry, LabelMap, Volume, label_mask, load_ct, project_labels

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"
CT = DATA / "example_ct.nii.gz"
SEG = DATA / "example_seg_fast_force_split.nii.gz"
needs_ct = pytest.mark.skipif(not CT.exists(), reason=f"real CT not found at {DATA}")

POSE = torch.tensor([[8.0, -5.0, 12.0, 6.0, -4.0, 15.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])


def _two_boxes():
    labels = np.zeros((24, 24, 24), np.int64)
    labels[8:16, 6:12, 5:15] = 3
    labels[10:14, 14:20, 12:20] = 7
    return labels


def test_each_channel_is_the_render_of_that_structure():
    lm = LabelMap.from_labels(_two_boxes(), (2.0, 2.0, 2.0))
    assert lm.ids == (3, 7) and lm.names == ("label 3", "label 7") and lm.shape == (24, 24, 24)
    geometry = Geometry.paper().with_detector(20)
    paths = project_labels(lm, POSE, geometry)
    assert paths.shape == (2, 2, 20, 20) and paths.dtype == torch.float32
    for c in range(2):
        alone = warpdrr.render(Volume(lm.channels[c].contiguous(), lm.spacing), POSE, geometry)
        torch.testing.assert_close(paths[:, c], alone, atol=1e-5, rtol=1e-5)


def test_path_lengths_are_in_mm():
    # A box 16 mm deep along the beam (axis 0, 8 voxels of 2 mm) seen along the central ray.
    labels = np.zeros((24, 24, 24), np.int64)
    labels[8:16, 8:16, 8:16] = 1
    lm = LabelMap.from_labels(labels, (2.0, 2.0, 2.0))
    geometry = Geometry(sdd=1020.0, sid=800.0, height=3, width=3, pixel_size=1.0, step=0.1)
    paths = project_labels(lm, torch.zeros(1, 6), geometry)
    # Trilinear occupancy of a box of voxels integrates to the box's length along the ray.
    assert float(paths[0, 0, 1, 1]) == pytest.approx(16.0, abs=0.05)


def test_label_mask_selects_structures_by_name_or_id():
    lm = LabelMap.from_labels(_two_boxes(), (2.0, 2.0, 2.0), names=["pelvis", "femur"])
    geometry = Geometry.paper().with_detector(20)
    both = label_mask(lm, POSE, geometry)
    one = label_mask(lm, POSE, geometry, structures="pelvis")
    seven = label_mask(lm, POSE, geometry, structures=[7])
    assert both.dtype == torch.bool and both.shape == (2, 20, 20)
    assert bool((both == (one | seven)).all()) and one.any() and seven.any() and not bool((one == seven).all())
    with pytest.raises(ValueError, match="not in the label map"):
        label_mask(lm, POSE, geometry, structures="skull")
    with pytest.raises(ValueError, match="min_mm"):
        label_mask(lm, POSE, geometry, min_mm=0)


def test_label_map_checks_its_inputs():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        LabelMap(np.full((1, 4, 4, 4), 2.0, np.float32), (1, 1, 1), [1])
    with pytest.raises(ValueError, match="ids"):
        LabelMap(np.zeros((2, 4, 4, 4), np.float32), (1, 1, 1), [1])
    with pytest.raises(TypeError, match="integers"):
        LabelMap.from_labels(np.zeros((4, 4, 4), np.float32), (1, 1, 1))
    with pytest.raises(TypeError, match="LabelMap"):
        project_labels(_two_boxes(), POSE, Geometry.paper())


@needs_ct
def test_real_ct_labels_line_up_with_the_ct():
    volume, labels = load_ct(CT, labels=SEG, keep=["hip_left", "hip_right", "sacrum"], shape=40, return_labels=True)
    assert labels.names == ("hip_left", "hip_right", "sacrum") and labels.ids == (77, 78, 25)
    assert labels.shape == volume.shape and labels.spacing == volume.spacing
    # The mask is the union of the kept structures: occupied voxels are bone voxels of the volume.
    occupied = labels.channels.sum(0) > 0.5
    assert float(volume.values[occupied].min()) > 0
    assert float(volume.values[labels.channels.sum(0) == 0].max()) == 0.0
    geometry = Geometry.paper().with_detector(32)
    paths = project_labels(labels, torch.zeros(1, 6), geometry)[0]
    # hip_left is the patient's left: the image's right half (radiological view).
    cols = torch.arange(32.0)
    centroid = [(p.sum(0) * cols).sum() / p.sum() for p in paths]
    assert centroid[0] > 16 > centroid[1]
    assert 12 < centroid[2] < 20  # the sacrum in the middle
    drr = warpdrr.render(volume, torch.zeros(1, 6), geometry)[0]
    assert bool((drr[paths.sum(0) > 1.0] > 0).all())
