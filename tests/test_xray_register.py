"""The default estimator ("xray") on radiograph-like targets, its options, and the paper's estimator
kept as it was (CPU, small: a 32 x 32 detector and a coarse CT)."""

from pathlib import Path

import pytest
import torch

import warpdrr
from warpdrr.io import TOTALSEGMENTATOR_PELVIS, whole_ct_on_grid
from warpdrr.metrics import bone_points, pose_errors
from warpdrr.register import DEFAULT_METHOD, RegistrationOptions, Schedule, get_method
from warpdrr.register.xray_method import DEFAULT_LEVELS, REFINE_LEVELS, Level, XrayMethod, downsample

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"
CT, SEG = DATA / "example_ct.nii.gz", DATA / "example_seg_fast_force_split.nii.gz"


def _real_ct(shape):
    """(bone-only volume, whole CT with HU) of the real CT on one grid."""
    bone, world = warpdrr.load_ct(CT, labels=SEG, keep=TOTALSEGMENTATOR_PELVIS, shape=shape, return_affine=True)
    return bone, whole_ct_on_grid(CT, bone, world)


@pytest.fixture(scope="module")
def real_ct():
    if not (CT.is_file() and SEG.is_file()):
        pytest.skip(f"the real CT is not in {DATA}")
    return _real_ct(48)


@pytest.fixture(scope="module")
def geometry():
    return warpdrr.Geometry.paper(step=3.0).with_detector(32)


def test_default_method_is_xray():
    import inspect

    assert DEFAULT_METHOD == "xray"
    assert inspect.signature(warpdrr.register).parameters["method"].default == "xray"


def test_default_recovers_radiograph_cases_the_paper_settings_miss(real_ct, geometry):
    """Simulated radiographs at the hardest realism level ("full": whole CT, noise, blur, scatter, beam
    hardening, anatomy beyond the cut faces, tone curve), Gao-range poses, from the zero pose. In
    bench.estimator_choice (docs/estimator.md) the default recovered 15 of 16 such cases, the paper's
    settings 4 of 16."""
    bone, whole = real_ct
    truth = warpdrr.sample_poses(6, "gao", generator=torch.Generator().manual_seed(3))
    start = torch.zeros(6, 6)
    target = warpdrr.simulate_xray(whole, truth, geometry, seed=0, **warpdrr.simulate.REALISM_LEVELS["full"])
    points = bone_points(bone, generator=torch.Generator().manual_seed(0))
    paper = warpdrr.register(bone, target, geometry, start, method="intensity", similarity="grad_ncc")
    default = warpdrr.register(whole, target, geometry, start)
    paper_ok = int((pose_errors(paper.pose, truth, points)["mtre"] < 10).sum())
    default_ok = int((pose_errors(default.pose, truth, points)["mtre"] < 10).sum())
    assert default_ok >= 5 and default_ok >= paper_ok + 3, (default_ok, paper_ok)
    assert default.stage_names == ["multiscale_ncc@16x16", "multiscale_ncc@32x32"]


def test_refine_levels_recover_near_starts_the_paper_settings_miss(real_ct, geometry):
    """The same "full" radiographs from near starts (the truth + up to 10 deg / 15 mm per axis, where an
    initializer leaves a case), with levels=REFINE_LEVELS. On this CPU it recovered 8 of these 8 cases,
    the paper's settings 6."""
    bone, whole = real_ct
    generator = torch.Generator().manual_seed(3)
    truth = warpdrr.sample_poses(8, "gao", generator=generator)
    start = warpdrr.perturb_poses(truth, 10.0, 15.0, generator)
    target = warpdrr.simulate_xray(whole, truth, geometry, seed=0, **warpdrr.simulate.REALISM_LEVELS["full"])
    points = bone_points(bone, generator=torch.Generator().manual_seed(0))
    paper = warpdrr.register(bone, target, geometry, start, method="intensity", similarity="grad_ncc")
    refined = warpdrr.register(whole, target, geometry, start, levels=REFINE_LEVELS)
    paper_ok = int((pose_errors(paper.pose, truth, points)["mtre"] < 10).sum())
    refined_ok = int((pose_errors(refined.pose, truth, points)["mtre"] < 10).sum())
    assert refined_ok >= 7 and refined_ok > paper_ok, (refined_ok, paper_ok)
    assert refined.stage_names == ["local_ncc@16x16", "local_ncc@32x32"]


def test_paper_estimator_is_unchanged_by_the_default(real_ct, geometry):
    """method="intensity", similarity="grad_ncc" is one SGD stage of grad_ncc at the authors' settings."""
    bone, _ = real_ct
    stages = get_method("intensity").stages(
        bone, torch.rand(1, 32, 32), geometry, RegistrationOptions(similarity="grad_ncc"))
    (stage,) = stages
    assert stage.similarity is warpdrr.similarity.grad_ncc and stage.mask is None and stage.hook is None
    assert (stage.optimizer, stage.lr_rot, stage.lr_trans, stage.momentum, stage.max_iters, stage.tol, stage.window) \
        == ("sgd", 0.008, 89.1, 0.9, 300, 1e-4, 10)


def test_pyramid_levels_masks_and_overrides(real_ct, geometry):
    _, whole = real_ct
    options = RegistrationOptions
    target = torch.rand(2, 32, 32)
    stages = XrayMethod().stages(whole, target, geometry, options())
    # 32 x 32: the 8 x 8 level of DEFAULT_LEVELS is left out (under MIN_DEFAULT_SIDE pixels a side).
    assert [s.geometry.height for s in stages] == [16, 32] and [lv.factor for lv in DEFAULT_LEVELS] == [4, 2, 1]
    assert torch.equal(stages[0].target, downsample(target, 2))
    assert all(s.mask is not None and s.hook is not None and s.optimizer == "adam" for s in stages)
    # The hook refreshes the mask in place from the pose: rays beyond the cut faces are masked out.
    stages[1].hook(torch.zeros(2, 6), torch.ones(2, dtype=torch.bool))
    assert 0 < int(stages[1].mask.sum()) < 2 * 32 * 32
    # A user mask is combined with the cut-face mask, a coarse pixel used where all its fine pixels are.
    user = torch.ones(2, 32, 32, dtype=torch.bool)
    user[:, :, :2] = False
    stages = XrayMethod().stages(whole, target, geometry, options(mask=user, schedule=Schedule(lr_rot=0.05)))
    stages[0].hook(torch.zeros(2, 6), torch.ones(2, dtype=torch.bool))
    assert not bool(stages[0].mask[:, :, 0].any()) and all(s.lr_rot == 0.05 for s in stages)
    stages = XrayMethod().stages(whole, target, geometry, options(similarity="ncc", extra={"cut_mask": False,
                                                                                          "levels": (1,)}))
    assert len(stages) == 1 and stages[0].mask is None and stages[0].similarity is warpdrr.similarity.ncc


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"levels": ()}, "levels must be a non-empty sequence"),
        ({"levels": (3,)}, "factor 3 does not divide"),
        ({"levels": ("fine",)}, "a level must be a Level or an integer factor"),
        ({"cut_mask": "yes"}, "cut_mask must be True or False"),
        ({"faces": ("top",)}, "faces must be names from"),
        ({"hook_every": 0}, "hook_every must be a positive integer"),
    ],
)
def test_bad_options_are_one_line_errors_naming_the_option(real_ct, geometry, extra, message):
    _, whole = real_ct
    with pytest.raises(ValueError, match=message):
        warpdrr.register(whole, torch.rand(1, 32, 32), geometry, torch.zeros(6), **extra)


def test_unknown_options_and_bad_levels():
    with pytest.raises(ValueError, match="xray level: factor must be a positive integer"):
        Level(factor=0)
    with pytest.raises(ValueError, match="unknown similarity"):
        Level(similarity="mutual_information")
    with pytest.raises(ValueError, match="lr_rot must be a positive finite number"):
        Level(lr_rot=-1.0)
    volume = warpdrr.Volume(torch.ones(8, 8, 8) * 0.02, (4.0,) * 3)
    geometry = warpdrr.Geometry.paper(step=4.0).with_detector(16)
    with pytest.raises(TypeError, match=r"method 'xray' got unknown options \['pyramid'\]"):
        warpdrr.register(volume, torch.rand(1, 16, 16), geometry, torch.zeros(6), pyramid=(2, 1))
