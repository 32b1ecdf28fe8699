"""register_best_of: several runs from the same starts, the judge's choice per case (CPU, small)."""

from pathlib import Path

import pytest
import torch

import warpdrr
from warpdrr.geometry import Geometry
from warpdrr.io import TOTALSEGMENTATOR_PELVIS, whole_ct_on_grid
from warpdrr.metrics import bone_points, pose_errors
from warpdrr.register import Schedule, register_best_of
from warpdrr.register.masks import cut_faces

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"
CT, SEG = DATA / "example_ct.nii.gz", DATA / "example_seg_fast_force_split.nii.gz"


@pytest.fixture(scope="module")
def phantom_case():
    volume = warpdrr.pelvis_phantom(20, shape=32)
    geometry = Geometry.paper(step=4.0).with_detector(32)
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0],
                          [2.0, 1.0, -1.0, -4.0, 3.0, 2.0]])
    return volume, geometry, warpdrr.render(volume, truth, geometry), torch.zeros(3, 6)


def test_each_case_keeps_the_run_the_judge_rates_best(phantom_case):
    volume, geometry, target, init = phantom_case
    candidates = ({"schedule": Schedule(max_iters=2)}, {"schedule": Schedule(max_iters=40)})
    best = register_best_of(volume, target, geometry, init, candidates=candidates, levels=(2, 1))
    assert len(best.results) == 2 and best.judged.shape == (3, 2)
    cuts = cut_faces(volume)
    for k, result in enumerate(best.results):
        expected = warpdrr.similarity.local_ncc(warpdrr.render(volume, result.pose, geometry), target,
                                                mask=cuts.mask(result.pose, geometry))
        torch.testing.assert_close(best.judged[:, k], expected.to(torch.float64), rtol=0, atol=0)
    assert torch.equal(best.choice, best.judged.argmin(1))
    for b, k in enumerate(best.choice.tolist()):
        assert torch.equal(best.pose[b], best.results[k].pose[b]) and best.status[b] == best.results[k].status[b]
        assert bool(best.credible[b]) == bool(best.results[k].credible[b])
    # The longer run lowers the judge's loss from the zero start in every case here.
    assert best.choice.tolist() == [1, 1, 1]


def test_a_run_that_is_not_credible_is_never_kept(phantom_case):
    volume, geometry, target, init = phantom_case
    overflowing = {"schedule": Schedule(lr_trans=1e39, max_iters=5)}
    with pytest.warns(RuntimeWarning, match="non-finite"):
        best = register_best_of(volume, target, geometry, init, candidates=(overflowing, {}), levels=(1,))
    assert not bool(best.results[0].credible.any())
    assert torch.isinf(best.judged[:, 0]).all() and best.choice.tolist() == [1, 1, 1]


@pytest.mark.parametrize("candidates, error, message", [
    ((), ValueError, "non-empty sequence of dicts"),
    ({"levels": (1,)}, ValueError, "non-empty sequence of dicts"),
    (({}, "refine"), TypeError, "candidate 1 must be a dict"),
])
def test_bad_candidates_are_named(phantom_case, candidates, error, message):
    volume, geometry, target, init = phantom_case
    with pytest.raises(error, match=message):
        register_best_of(volume, target, geometry, init, candidates=candidates)


@pytest.mark.parametrize("bad, error, message", [
    ("image", TypeError, "target must be a torch tensor"),
    (torch.ones(5), ValueError, r"target must have shape \(B, H, W\)"),
    (torch.ones(2, 7, 7), ValueError, "the geometry's detector"),
])
def test_bad_targets_are_named_before_any_run(phantom_case, bad, error, message):
    volume, geometry, target, init = phantom_case
    with pytest.raises(error, match=message):
        register_best_of(volume, bad, geometry, init)
    with pytest.raises(TypeError, match="geometry must be a warpdrr.Geometry"):
        register_best_of(volume, target, "geometry", init)


def test_an_unknown_judge_is_named(phantom_case):
    volume, geometry, target, init = phantom_case
    with pytest.raises(ValueError, match="unknown similarity"):
        register_best_of(volume, target, geometry, init, judge="mutual_information")
    with pytest.raises(TypeError, match="takes no mask keyword"):
        register_best_of(volume, target, geometry, init, judge=lambda moving, target: moving.mean((1, 2)))


def test_on_oblique_radiographs_it_keeps_the_better_judged_run_and_recovers_what_the_default_does():
    """Extended-range "full" radiographs of the real CT from near starts: per case the kept pose is
    the run the judge rates better, and it recovers at least as many cases as the default pyramid
    alone (on this CPU the default recovered 1 of these 8 cases, REFINE_LEVELS another 1, the kept
    poses 1: in one case the judge prefers REFINE_LEVELS' wrong pose, as docs/estimator.md says a
    local NCC minimum away from the truth can)."""
    if not (CT.is_file() and SEG.is_file()):
        pytest.skip(f"the real CT is not in {DATA}")
    bone, world = warpdrr.load_ct(CT, labels=SEG, keep=TOTALSEGMENTATOR_PELVIS, shape=48, return_affine=True)
    whole = whole_ct_on_grid(CT, bone, world)
    geometry = Geometry.paper(step=3.0).with_detector(32)
    generator = torch.Generator().manual_seed(5)
    truth = warpdrr.sample_poses(8, "extended", generator=generator)
    start = warpdrr.perturb_poses(truth, 10.0, 15.0, generator)
    target = warpdrr.simulate_xray(whole, truth, geometry, seed=0, **warpdrr.simulate.REALISM_LEVELS["full"])
    best = register_best_of(whole, target, geometry, start)
    points = bone_points(bone, generator=torch.Generator().manual_seed(0))
    ok = [pose_errors(p, truth, points)["mtre"] < 10 for p in (best.results[0].pose, best.results[1].pose, best.pose)]
    assert int(ok[2].sum()) >= int(ok[0].sum()) >= 1, [o.tolist() for o in ok]
    judged = best.judged.clone()
    judged[~torch.isfinite(judged)] = torch.inf
    chosen = judged.argmin(1)
    for b in range(8):
        if torch.isfinite(judged[b]).any():
            torch.testing.assert_close(best.pose[b], best.results[int(chosen[b])].pose[b].to(best.pose))
    assert best.results[1].stage_names == [f"local_ncc@{s}x{s}" for s in (16, 32)]


def test_the_judge_sees_the_pixels_the_shared_mask_options_ask_for():
    """cut_mask and faces given to every run also decide the judge's pixels."""
    n = 16
    k, i, j = torch.meshgrid(*(torch.arange(n, dtype=torch.float32) - (n - 1) / 2,) * 3, indexing="ij")
    values = torch.full((n, n, n), 0.0192)  # water cut at every face, with a bone ball to register by
    values += 0.05 * (((k - 2.0) ** 2 + (i + 3.0) ** 2 + (j - 1.0) ** 2) <= 9).float()
    volume = warpdrr.Volume(values, (4.0,) * 3)
    geometry = Geometry(sdd=1020.0, sid=800.0, height=16, width=16, pixel_size=4.0, step=2.0)
    truth = torch.tensor([[30.0, 0.0, 0.0, 0.0, 0.0, 0.0], [-25.0, 10.0, 0.0, 0.0, 0.0, 0.0]])
    target, init = warpdrr.render(volume, truth, geometry), truth + torch.tensor([3.0, 0, 0, 4.0, 0, 0])
    candidates = ({"schedule": Schedule(max_iters=1)}, {"schedule": Schedule(max_iters=3)})
    judged = {}
    for label, options, cuts in (("default", {}, cut_faces(volume)),
                                 ("superior", {"faces": "superior"}, cut_faces(volume, ("superior",))),
                                 ("no cut mask", {"cut_mask": False}, None)):
        best = register_best_of(volume, target, geometry, init, candidates=candidates, levels=(1,), **options)
        for k, result in enumerate(best.results):
            seen = None if cuts is None else cuts.mask(result.pose, geometry)
            expected = warpdrr.similarity.local_ncc(warpdrr.render(volume, result.pose, geometry), target, mask=seen)
            torch.testing.assert_close(best.judged[:, k], expected.to(torch.float64), rtol=0, atol=0, msg=label)
        judged[label] = best.judged
    # The three settings mask different pixels here, so a judge that ignored them would fail above.
    assert not torch.equal(judged["default"], judged["superior"])
    assert not torch.equal(judged["default"], judged["no cut mask"])
    assert not torch.equal(judged["superior"], judged["no cut mask"])


def test_restarts_keep_per_case_the_offset_start_the_judge_prefers():
    volume = warpdrr.pelvis_phantom(20, shape=32)
    geometry = Geometry.paper(step=4.0).with_detector(32)
    truth = torch.tensor([[30.0, 0, 0, 0, 0, 0], [0, -30.0, 0, 5.0, 0, 0], [2.0, 3.0, 0, 0, 0, 0]])
    target, init = warpdrr.render(volume, truth, geometry), torch.zeros(3, 6)
    offsets = torch.tensor([[25.0, 0, 0, 0, 0, 0], [0, -25.0, 0, 0, 0, 0]])
    # 15 iterations cannot cover 30 deg (Adam moves about 0.6 deg per iteration), 5 deg they can.
    short = ({"schedule": Schedule(max_iters=15)},)
    best = register_best_of(volume, target, geometry, init, candidates=short, offsets=offsets, truth=truth, levels=(1,))
    assert len(best.results) == 3 and best.judged.shape == (3, 3)
    for s, result in enumerate(best.results):
        expected_start = init if s == 0 else init + offsets[s - 1]
        assert torch.equal(result.init_pose, expected_start) and len(result) == 3
    mtre = torch.stack([r.errors["mtre"] for r in best.results], 1)
    alone = register_best_of(volume, target, geometry, init, candidates=short, truth=truth, levels=(1,))
    assert torch.equal(alone.results[0].pose, best.results[0].pose)  # start 0 is the run without restarts
    assert (mtre[:2, 0] > 10).all(), "the first two cases should be out of reach from the start itself"
    assert best.choice.tolist() == mtre.argmin(1).tolist() == [1, 2, 0]
    kept = warpdrr.metrics.pose_errors(best.pose, truth, bone_points(volume))["mtre"]
    assert (kept < 10).all(), kept


@pytest.mark.parametrize("offsets, message", [
    (torch.zeros(0, 6), r"\(K, 6\) tensor with K >= 1"),
    (torch.zeros(2, 5), r"\(K, 6\) tensor with K >= 1"),
    ([[10.0, 0, 0, 0, 0, 0]], r"\(K, 6\) tensor with K >= 1"),
    (torch.tensor([[float("nan"), 0, 0, 0, 0, 0]]), "finite floating-point"),
])
def test_bad_offsets_are_named(phantom_case, offsets, message):
    volume, geometry, target, init = phantom_case
    with pytest.raises(ValueError, match=message):
        register_best_of(volume, target, geometry, init, offsets=offsets)


def test_restarts_need_one_start_per_case(phantom_case):
    volume, geometry, target, init = phantom_case
    with pytest.raises(ValueError, match=r"init_pose must be \(6,\), \(1, 6\) or \(3, 6\)"):
        register_best_of(volume, target, geometry, init[:2], offsets=torch.ones(1, 6))
