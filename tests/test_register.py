"""Registration: convergence from a nearby start, the stopping rule, batching, extensibility, errors."""

import dataclasses
import math
import sys

import pytest
import torch

import warpdrr
from warpdrr import Geometry, Volume, render
from warpdrr.metrics import bone_points, pose_errors
from warpdrr.register import credibility
from warpdrr.register import (
    METHODS,
    IntensityMethod,
    Method,
    Parameterisation,
    RegistrationOptions,
    RegistrationResult,
    Schedule,
    Stage,
    register_method,
)
from warpdrr.register import register as _register


def register(volume, target, geometry, init_pose, method="intensity", **options):
    """warpdrr.register with the paper's Intensity unless a method is named: these tests are about the
    loop, the statuses and the stopping rule (the default "xray" method has tests/test_xray_register.py)."""
    return _register(volume, target, geometry, init_pose, method, **options)


GEOMETRY = Geometry.paper(step=2.0).with_detector(32)


def phantom_like(n: int = 40, spacing: float = 6.0) -> Volume:
    """A small asymmetric bone-like volume: a ring (pelvic brim), two balls (hips) and a rod (spine)."""
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, n) for _ in range(3)), indexing="ij")
    v = torch.zeros(n, n, n)
    ring = ((x / 0.75) ** 2 + (y / 0.5) ** 2 < 1) & ((x / 0.55) ** 2 + (y / 0.32) ** 2 > 1) & (z.abs() < 0.35)
    v[ring] = 0.03
    v[(x - 0.45) ** 2 + (y - 0.35) ** 2 + (z - 0.1) ** 2 < 0.03] = 0.05
    v[(x + 0.4) ** 2 + (y - 0.4) ** 2 + (z + 0.15) ** 2 < 0.02] = 0.045
    v[((x + 0.05) ** 2 + (z - 0.2) ** 2 < 0.01) & (y < -0.2)] = 0.04
    return Volume(v.contiguous(), (spacing,) * 3)


@pytest.fixture(scope="module")
def volume():
    return phantom_like()


def test_converges_from_a_nearby_start():
    # A small built-in pelvis (32^3, 8 mm voxels) seen by a 32 x 32 detector, starts 3-5 deg / 4-5 mm off.
    volume = warpdrr.pelvis_phantom(2, shape=32)
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-5.0, 2.0, -3.0, -8.0, 4.0, -6.0]])
    init = truth + torch.tensor([[3.0, -3.0, 3.0, 4.0, -4.0, 5.0], [-3.0, 3.0, 2.0, -5.0, 4.0, -4.0]])
    target = render(volume, truth, GEOMETRY)
    result = register(volume, target, GEOMETRY, init, truth=truth)
    before = pose_errors(init, truth, bone_points(volume))
    after = result.errors
    assert after is not None
    assert torch.all(result.converged), result.status
    assert torch.all(result.iterations < 300)
    assert torch.all(after["mtre"] < 0.5 * before["mtre"]), (before["mtre"], after["mtre"])
    assert torch.all(after["geodesic_deg"] < 0.4 * before["geodesic_deg"]), (before["geodesic_deg"], after["geodesic_deg"])
    assert torch.all(after["xy_mae"] < 1.5), after["xy_mae"]  # in-plane translation is well determined
    for losses in result.losses:  # the loss went down along the way
        assert float(losses[-1]) < 0.5 * float(losses[0])
    assert result.final_loss.shape == (2,)
    assert result.pose.shape == (2, 6) and result.init_pose.shape == (2, 6)


def test_stopping_rule_matches_the_authors_definition(volume):
    truth = torch.tensor([[2.0, 1.0, -2.0, 3.0, 2.0, -4.0]])
    target = render(volume, truth, GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule=Schedule(tol=1e-4, window=10))
    losses = result.losses[0].double()
    n = int(result.iterations[0])
    assert losses.shape == (n,)
    std = lambda a, b: float(losses[a:b].std(unbiased=False))  # noqa: E731
    if bool(result.converged[0]):
        assert n >= 10
        assert std(n - 10, n) < 1e-4
        assert all(std(k - 10, k) >= 1e-4 for k in range(10, n))
    else:
        assert n == 300


def test_max_iters_when_tolerance_is_never_met(volume):
    truth = torch.tensor([[5.0, 0.0, 0.0, 10.0, 0.0, 0.0]])
    target = render(volume, truth, GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule=Schedule(tol=1e-12, max_iters=12))
    assert result.iterations.tolist() == [12]
    assert result.converged.tolist() == [False]
    assert result.status == ["max_iters"]
    assert result.losses[0].shape == (12,)


def test_a_case_does_not_depend_on_its_batch(volume):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    init = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 2.0, 2.0, 2.0], [-3.0, 0.0, 0.0, 5.0, 5.0, 0.0]])
    target = render(volume, truth, GEOMETRY)
    batched = register(volume, target, GEOMETRY, init, schedule=Schedule(max_iters=60))
    assert len(set(batched.iterations.tolist())) > 1, "cases should stop at different iterations"
    for b in (0, 2):
        alone = register(volume, target[b : b + 1], GEOMETRY, init[b : b + 1], schedule=Schedule(max_iters=60))
        assert alone.iterations.tolist() == batched.iterations[b : b + 1].tolist()
        assert torch.equal(alone.pose[0], batched.pose[b])
        assert torch.equal(alone.losses[0], batched.losses[b])


def test_select_gives_cases_as_registered_alone_and_concatenate_undoes_it(volume):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    init = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 2.0, 2.0, 2.0], [-3.0, 0.0, 0.0, 5.0, 5.0, 0.0]])
    target, schedule = render(volume, truth, GEOMETRY), Schedule(max_iters=30)
    batched = register(volume, target, GEOMETRY, init, truth=truth, schedule=schedule)
    picked, rows = batched.select([2, 0]), [2, 0]
    alone = register(volume, target[rows], GEOMETRY, init[rows], truth=truth[rows], schedule=schedule)
    for name in ("pose", "init_pose", "iterations", "converged", "credible", "initial_loss", "final_loss",
                 "stage_iterations"):
        assert torch.equal(getattr(picked, name), getattr(alone, name)), name
    assert picked.status == alone.status and len(picked) == 2
    assert all(torch.equal(a, b) for a, b in zip(picked.losses, alone.losses))
    assert picked.errors.keys() == alone.errors.keys()
    assert all(torch.equal(picked.errors[k], alone.errors[k]) for k in alone.errors)
    joined = RegistrationResult.concatenate([batched.select([0]), batched.select([1, 2])])
    assert torch.equal(joined.pose, batched.pose) and joined.status == batched.status
    assert torch.equal(joined.errors["mtre"], batched.errors["mtre"])
    for bad in ([], [3], [-1]):
        with pytest.raises(ValueError, match="rows must be a non-empty sequence of indices below 3"):
            batched.select(bad)


@pytest.mark.parametrize("rotation", ["increment", "axis_angle", "euler"])
def test_parameterisations_start_at_the_start_and_are_differentiable(rotation):
    start = torch.tensor([[10.0, -20.0, 30.0, 1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    param = Parameterisation(rotation, start)
    x = param.initial().requires_grad_(True)
    pose = param.pose(x, torch.arange(2))
    torch.testing.assert_close(pose, start, atol=1e-9, rtol=0)
    pose[:, :3].sum().backward()
    assert torch.isfinite(x.grad).all()


def test_increment_rotates_about_camera_axes():
    start = torch.tensor([[0.0, 25.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    param = Parameterisation("increment", start)
    x = param.initial()
    x[0, 1] = math.radians(5.0)  # 5 deg more about the camera's y axis adds to ry (R = Ry(5) Ry(25))
    torch.testing.assert_close(param.pose(x, torch.arange(1))[0, 1], torch.tensor(30.0, dtype=torch.float64))


def test_adam_and_other_similarities_run(volume):
    truth = torch.tensor([[2.0, -2.0, 2.0, 4.0, -3.0, 3.0]])
    target = render(volume, truth, GEOMETRY)
    for similarity, schedule in (("grad_ncc", Schedule(optimizer="adam", max_iters=40)),
                                 ("ncc", Schedule(rotation="axis_angle", max_iters=40)),
                                 (None, Schedule(rotation="euler", max_iters=40))):
        result = register(volume, target, GEOMETRY, truth + 1.0, similarity=similarity, schedule=schedule, truth=truth)
        before = pose_errors(truth + 1.0, truth, bone_points(volume))["mtre"]
        assert float(result.errors["mtre"][0]) < float(before[0]), schedule


def test_init_pose_broadcasts_and_target_may_be_2d(volume):
    target = render(volume, torch.zeros(2, 6), GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(6), schedule=Schedule(max_iters=11))
    assert result.pose.shape == (2, 6)
    single = register(volume, target[0], GEOMETRY, torch.zeros(6), schedule=Schedule(max_iters=11))
    assert single.pose.shape == (1, 6)


class _TwoStage(Method):
    name = "test_two_stage"

    def stages(self, volume, target, geometry, options: RegistrationOptions):
        def drr(pose):
            return render(volume, pose, geometry)

        coarse = Stage("coarse", drr, warpdrr.similarity.ncc, target, optimizer="adam", lr_rot=0.02, lr_trans=2.0, max_iters=15, tol=1e-3)
        schedule = options.schedule.resolved()
        fine = Stage("fine", drr, warpdrr.similarity.grad_ncc, target, max_iters=schedule.max_iters, tol=schedule.tol)
        return [coarse, fine]


def test_methods_are_pluggable(volume):
    register_method(_TwoStage())
    try:
        truth = torch.tensor([[3.0, 0.0, 0.0, 5.0, 0.0, 0.0]])
        target = render(volume, truth, GEOMETRY)
        result = register(volume, target, GEOMETRY, torch.zeros(1, 6), method="test_two_stage", schedule=Schedule(max_iters=20))
        assert result.method == "test_two_stage"
        assert result.stage_names == ["coarse", "fine"]
        assert result.stage_iterations.shape == (1, 2)
        assert int(result.iterations[0]) == int(result.stage_iterations.sum())
        assert result.losses[0].shape == (int(result.iterations[0]),)
    finally:
        METHODS.pop("test_two_stage")


def test_non_finite_loss_stops_only_that_case(volume):
    target = render(volume, torch.zeros(2, 6), GEOMETRY)

    def bad_for_case_one(moving, tgt):
        loss = warpdrr.similarity.grad_ncc(moving, tgt)
        poison = torch.where(tgt.sum(dim=(-2, -1)) < 0, torch.nan, 0.0)  # case 1's target is negated below
        return loss + poison

    target = torch.stack([target[0], -target[1]])
    with pytest.warns(RuntimeWarning, match="non-finite"):
        result = register(volume, target, GEOMETRY, torch.zeros(2, 6), similarity=bad_for_case_one,
                          schedule=Schedule(max_iters=15))
    assert result.status[1] == "non_finite" and not bool(result.converged[1])
    assert int(result.iterations[1]) == 0
    assert torch.equal(result.pose[1], torch.zeros(6))
    assert result.status[0] != "non_finite"


def test_bad_arguments_are_named(volume):
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    with pytest.raises(ValueError, match="unknown registration method 'prost'"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), method="prost")
    with pytest.raises(ValueError, match="unknown similarity"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), similarity="mi")
    with pytest.raises(ValueError, match="unknown optimizer"):
        Schedule(optimizer="lbfgs")
    with pytest.raises(ValueError, match="unknown rotation"):
        Schedule(rotation="quaternion")
    with pytest.raises(ValueError, match="detector"):
        register(volume, target[:, :16], GEOMETRY, torch.zeros(1, 6))
    with pytest.raises(ValueError, match="rows but there are"):
        register(volume, target, GEOMETRY, torch.zeros(3, 6))
    with pytest.raises(ValueError, match="NaN"):
        register(volume, target * torch.nan, GEOMETRY, torch.zeros(1, 6))
    with pytest.raises(ValueError, match="lr_rot"):
        Schedule(lr_rot=-1.0)
    with pytest.raises(ValueError, match="max_iters"):
        Schedule(max_iters=0)
    with pytest.raises(TypeError, match="schedule=warpdrr.register.Schedule"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), max_iters=5)
    with pytest.raises(TypeError, match="schedule must be"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule={"max_iters": 5})
    with pytest.raises(ValueError, match="unknown loop"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), loop="gpu")
    with pytest.raises(TypeError, match="unknown options"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), checkpoint="x.safetensors")
    half = torch.ones(GEOMETRY.height // 2, GEOMETRY.width // 2, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"mask must have the targets' shape \(1, "):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), mask=half)


# ----------------------------------------------------------------------------- honest statuses


def test_a_good_run_is_credible_and_records_its_initial_loss(volume):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    target = render(volume, truth, GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(2, 6), schedule=Schedule(max_iters=60))
    assert result.status == ["converged", "converged"]
    assert result.credible.tolist() == [True, True]
    assert result.initial_loss.shape == (2,)
    for b in range(2):  # one stage: the initial loss is the loss of the first iteration, at the start
        assert float(result.initial_loss[b]) == float(result.losses[b][0])
        assert float(result.final_loss[b]) < float(result.initial_loss[b])


def test_a_start_at_the_truth_stays_credible(volume):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0]])
    result = register(volume, render(volume, truth, GEOMETRY), GEOMETRY, truth, schedule=Schedule(max_iters=60))
    assert result.status == ["converged"] and bool(result.credible[0])


def test_a_pose_driven_off_the_detector_is_diverged_not_converged(volume):
    # The case: lr_trans 1e4 throws tx to about two metres, after which every DRR is empty,
    # the loss is flat and the stopping rule fires.
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    target = render(volume, truth, GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(2, 6), schedule=Schedule(lr_trans=1e4, max_iters=60))
    assert bool((result.pose[:, 3:5].abs().amax(-1) > 500).all()), result.pose
    assert result.status == ["diverged", "diverged"]
    assert result.credible.tolist() == [False, False]
    assert not bool(credibility.on_detector(credibility.content_corners(volume), result.pose, GEOMETRY).any())


def test_a_final_loss_no_better_than_the_start_is_diverged(volume):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0]])
    target = render(volume, truth, GEOMETRY)
    # Two steps of 3 rad per unit gradient: the rotation overshoots, the volume stays in view.
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule=Schedule(lr_rot=3.0, max_iters=2))
    assert float(result.final_loss[0]) > float(result.initial_loss[0])
    assert bool(credibility.on_detector(credibility.content_corners(volume), result.pose, GEOMETRY)[0])
    assert bool(credibility.depth_in_range(result.pose, GEOMETRY)[0])
    assert result.status == ["diverged"] and not bool(result.credible[0])


def test_credibility_checks_of_the_pose():
    volume = phantom_like(16)
    corners = credibility.content_corners(volume)
    assert corners.shape == (8, 3)
    poses = torch.tensor([[0.0, 0, 0, 0, 0, 0], [0, 0, 0, 2000, 0, 0], [0, 0, 0, 0, -2000, 0], [0, 0, 0, 0, 0, -1000],
                          [0, 0, 0, 0, 0, 300], [30, 20, 10, 40, -30, 50]])
    assert credibility.on_detector(corners, poses, GEOMETRY).tolist() == [True, False, False, False, True, True]
    assert credibility.depth_in_range(poses, GEOMETRY).tolist() == [True, True, True, False, False, True]
    empty = Volume(torch.zeros(8, 8, 8), (1.0, 1.0, 1.0))
    assert credibility.content_corners(empty).shape == (0, 3)


def test_a_constant_target_is_an_error_before_the_loop(volume, monkeypatch):
    def no_loop(*args, **kwargs):
        raise AssertionError("the loop ran")

    monkeypatch.setattr(sys.modules["warpdrr.register"], "run_stages", no_loop)
    target = render(volume, torch.zeros(3, 6), GEOMETRY)
    for bad in (torch.zeros_like(target[0]), torch.full_like(target[0], 0.7)):
        images = torch.stack([target[0], bad, target[2]])
        with pytest.raises(ValueError, match=r"target case\(s\) \[1\] are constant"):
            register(volume, images, GEOMETRY, torch.zeros(6))


def test_a_volume_with_nothing_in_it_is_an_error_before_the_loop(volume):
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    empty = Volume(torch.zeros(volume.shape), volume.spacing)
    with pytest.raises(ValueError, match="nothing in it"):
        register(empty, target, GEOMETRY, torch.zeros(6))


def test_a_learning_rate_that_overflows_gives_non_finite_not_an_exception(volume):
    # lr_trans 1e39 is inf in float32: the first update sends the translation to infinity, where the
    # renderer would raise. The cases stop with their start pose instead; nothing raises.
    target = render(volume, torch.tensor([[2.0, 1.0, -2.0, 3.0, 2.0, -4.0], [0.0, 0.0, 0.0, 4.0, 0.0, 0.0]]), GEOMETRY)
    # float64: the parameters stay finite, but the pose is beyond float32, which the kernels compute in.
    for dtype, lr_trans in ((torch.float32, 1e39), (torch.float64, 1e42)):
        with pytest.warns(RuntimeWarning, match="non-finite"):
            result = register(volume, target, GEOMETRY, torch.zeros(2, 6, dtype=dtype),
                              schedule=Schedule(lr_trans=lr_trans, max_iters=20))
        assert result.status == ["non_finite", "non_finite"]
        assert result.iterations.tolist() == [1, 1]
        assert torch.equal(result.pose, torch.zeros(2, 6, dtype=dtype))
        assert result.credible.tolist() == [False, False] and result.converged.tolist() == [False, False]


def _explode_case_one(moving, target):
    """grad_ncc, times 1e30 for the case whose target is negated: a finite gradient whose update
    takes that case's rotation (and so its pose) beyond float32."""
    scale = torch.where(target.sum(dim=(-2, -1)) < 0, 1e30, 1.0)
    return warpdrr.similarity.grad_ncc(moving, target) * scale


@pytest.mark.parametrize("loop", ["host", "device"])
def test_a_non_finite_pose_in_one_case_stops_it_and_the_others_finish(volume, loop):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0], [2.0, 1.0, -2.0, 3.0, 2.0, -4.0]])
    target = render(volume, truth, GEOMETRY)
    target[1] = -target[1]
    with pytest.warns(RuntimeWarning, match=r"cases \[1\]"):
        result = register(volume, target, GEOMETRY, torch.zeros(3, 6), similarity=_explode_case_one,
                          schedule=Schedule(max_iters=60), loop=loop)
    assert result.status[1] == "non_finite" and result.iterations[1] == 1
    assert torch.equal(result.pose[1], torch.zeros(6))  # the last finite pose
    assert result.losses[1].shape == (1,)
    alone = register(volume, target[[0, 2]], GEOMETRY, torch.zeros(2, 6), schedule=Schedule(max_iters=60), loop=loop)
    assert result.status[0] == result.status[2] == "converged"
    assert torch.equal(result.pose[[0, 2]], alone.pose)
    assert result.iterations[[0, 2]].tolist() == alone.iterations.tolist()


# ------------------------------------------------------------------------ the device-resident loop


def _assert_same(a, b):
    assert a.status == b.status
    assert torch.equal(a.iterations, b.iterations) and torch.equal(a.stage_iterations, b.stage_iterations)
    assert torch.equal(a.pose, b.pose)
    assert all(torch.equal(x, y) for x, y in zip(a.losses, b.losses))
    assert torch.equal(a.final_loss, b.final_loss) and torch.equal(a.initial_loss, b.initial_loss)


@pytest.mark.parametrize("schedule", [Schedule(max_iters=40), Schedule(optimizer="adam", max_iters=30),
                                      Schedule(rotation="axis_angle", max_iters=25, tol=1e-3)])
def test_the_device_loop_gives_the_host_loops_result(volume, schedule):
    # On the CPU the device loop's step runs eagerly over the whole batch, stopped cases parked out
    # of view and masked: every number must equal the host loop's, which renders the running cases.
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    init = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 2.0, 2.0, 2.0], [-3.0, 0.0, 0.0, 5.0, 5.0, 0.0]])
    target = render(volume, truth, GEOMETRY)
    host = register(volume, target, GEOMETRY, init, schedule=schedule, loop="host")
    device = register(volume, target, GEOMETRY, init, schedule=schedule, loop="device")
    assert host.stage_loops == ["host"] and device.stage_loops == ["device"]
    assert len(set(host.iterations.tolist())) > 1 or schedule.max_iters == 25  # cases stop at different times
    _assert_same(host, device)


def test_the_device_loop_gathers_the_running_cases_as_others_stop(volume, monkeypatch):
    # Four cases start at their truth and stop at iteration 10; from then on the loop renders only
    # the two still running, and every number still equals the host loop's.
    from warpdrr.register import device as device_module

    rendered = []
    original = device_module.DeviceStep.__init__

    def counting(self, stage, param, state, rows=None):
        original(self, stage, param, state, rows)
        rendered.append(state.x.shape[0] if rows is None else rows.tolist())

    monkeypatch.setattr(device_module.DeviceStep, "__init__", counting)
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [2.0, 1.0, -1.0, -4.0, 3.0, 2.0]] * 3)
    init = truth.clone()
    init[[1, 4]] += torch.tensor([3.0, -2.0, 2.0, 6.0, -5.0, 4.0])
    target = render(volume, truth, GEOMETRY)
    schedule = Schedule(max_iters=30)
    host = register(volume, target, GEOMETRY, init, schedule=schedule, loop="host")
    device = register(volume, target, GEOMETRY, init, schedule=schedule, loop="device")
    assert host.iterations[[0, 2, 3, 5]].tolist() == [10] * 4 and bool((host.iterations[[1, 4]] > 10).all())
    assert rendered == [6, [1, 4]]
    _assert_same(host, device)


@pytest.mark.parametrize("similarity", ["ncc", "multiscale_ncc"])
def test_the_device_loop_gives_the_host_loops_result_for_other_similarities(volume, similarity):
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    target = render(volume, truth, GEOMETRY)
    mask = torch.ones(target.shape, dtype=torch.bool)
    mask[:, :3] = False  # a collimated border: the masked form of the similarity
    runs = {loop: register(volume, target, GEOMETRY, torch.zeros(2, 6), similarity=similarity, mask=mask,
                           schedule=Schedule(optimizer="adam", max_iters=30), loop=loop) for loop in ("host", "device")}
    assert runs["device"].stage_loops == ["device"]
    _assert_same(runs["host"], runs["device"])


def test_the_device_loop_gives_the_host_loops_result_for_the_xray_method():
    # The default estimator: a pyramid of masked multiscale_ncc stages whose cut-face mask a hook
    # renders every hook_every iterations, between the device loop's replays.
    if "xray" not in METHODS:
        pytest.skip("the 'xray' method is not in this tree")
    volume = warpdrr.pelvis_phantom(20, shape=32)
    geometry = Geometry.paper(step=4.0).with_detector(32)
    target = render(volume, torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]]), geometry)
    runs = {loop: register(volume, target, geometry, torch.zeros(2, 6), method="xray", loop=loop)
            for loop in ("host", "device")}
    assert runs["device"].stage_loops == ["device"] * len(runs["device"].stage_names) and len(runs["device"].stage_names) > 1
    _assert_same(runs["host"], runs["device"])


class _ChannelsWithHook(Method):
    """Two stages: a stack of two channel volumes compared by MSE under a mask that a hook refreshes
    every 3 iterations (from the poses it is given), then grad_ncc. Records the hook's calls."""

    name = "test_channels_with_hook"

    def __init__(self):
        self.calls = []

    def stages(self, volume, target, geometry, options):
        half = Volume(volume.values * 0.5, volume.spacing)
        stacked = torch.stack([target, 0.5 * target], 1)
        mask = torch.ones(target.shape, dtype=torch.bool, device=target.device)

        def refresh(pose, active):
            self.calls.append((pose.clone(), active.clone()))
            mask.fill_(True)
            mask[:, :2] = pose[:, 3:4, None] < 100  # depends on the pose, so both loops must agree on it

        def masked_mse(moving, target, mask):
            weight = mask[:, None].to(moving.dtype)
            return ((moving - target) ** 2 * weight).mean(dim=(1, 2, 3))

        coarse = Stage("channels", None, masked_mse, stacked, mask=mask, volume=(volume, half), geometry=geometry,
                       optimizer="adam", lr_rot=0.01, lr_trans=1.0, max_iters=12, tol=1e-3, hook=refresh, hook_every=3)
        fine = IntensityMethod().stages(volume, target, geometry, options)[0]
        return [coarse, fine]


def test_the_device_loop_runs_channel_stacks_and_hooks_as_the_host_loop_does(volume):
    truth = torch.tensor([[3.0, 0.0, 0.0, 5.0, 0.0, 0.0], [0.0, -2.0, 1.0, -3.0, 4.0, 2.0]])
    target = render(volume, truth, GEOMETRY)
    results, calls = {}, {}
    for loop in ("host", "device"):
        method = _ChannelsWithHook()
        results[loop] = register(volume, target, GEOMETRY, torch.zeros(2, 6), method=method,
                                 schedule=Schedule(max_iters=20), loop=loop)
        calls[loop] = method.calls
    assert results["device"].stage_loops == ["device", "device"]
    _assert_same(results["host"], results["device"])
    # Before iterations 0, 3, 6, 9 of the first stage, plus at the start and final poses' evaluation;
    # the device loop may add calls after every case stopped (before its next check), which see no
    # running case and change nothing.
    live = {loop: [c for c in calls[loop] if bool(c[1].any())] for loop in calls}
    assert len(live["host"]) == len(live["device"]) >= 4
    for (pose_a, active_a), (pose_b, active_b) in zip(live["host"], live["device"]):
        assert torch.equal(pose_a, pose_b) and torch.equal(active_a, active_b)


class _CountReads(torch.overrides.TorchFunctionMode):
    """Counts the tensor operations that read a value on the host (a synchronisation on CUDA)."""

    def __init__(self):
        super().__init__()
        self.reads = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if getattr(func, "__name__", "") in _NoHostReads.READS:
            self.reads += 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("hook_every", [1, 4])
def test_the_device_loop_reads_the_device_only_every_check_every_iterations(volume, hook_every):
    # A hook that does not read the device itself (here: torch operations on the pose) must not add
    # host reads: 24 iterations checked every 10 are 2 reads (after 10 and 20), whatever hook_every.
    from warpdrr.register.device import DeviceStep
    from warpdrr.register.optimize import run_device_stage
    from warpdrr.register.state import CaseState

    target = render(volume, torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0]]), GEOMETRY)
    (base,) = IntensityMethod().stages(volume, target, GEOMETRY, RegistrationOptions())
    seen = torch.zeros(1, 6)
    calls = []

    def hook(pose, active):
        calls.append(None)
        seen.copy_(pose)

    stage = Stage("hooked", None, base.similarity, target, volume=volume, geometry=GEOMETRY, max_iters=24,
                  tol=1e-30, hook=hook, hook_every=hook_every)
    param = Parameterisation("increment", torch.zeros(1, 6))
    state = CaseState(param.initial(), torch.zeros(1, dtype=torch.bool), stage)
    step = DeviceStep(stage, param, state)

    class _Bar:
        def update(self, n):
            pass

    with _CountReads() as counter:
        run_device_stage(step, stage, param, state, _Bar(), check_every=10)
    assert counter.reads == 2
    assert int(state.k) == 24 and len(calls) == -(-24 // hook_every)


class _NoHostReads(torch.overrides.TorchFunctionMode):
    """Raises on the tensor operations that read values on the host (a synchronisation on CUDA,
    which a CUDA graph cannot capture)."""

    READS = {"__bool__", "item", "tolist", "nonzero", "__int__", "__float__", "__index__", "numpy", "cpu", "any_"}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if getattr(func, "__name__", "") in self.READS:
            raise AssertionError(f"the step read values on the host ({func.__name__})")
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("rotation", ["increment", "axis_angle", "euler"])
def test_the_device_step_never_reads_values_on_the_host(volume, rotation):
    from warpdrr.register.device import DeviceStep
    from warpdrr.register.state import CaseState

    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    target = render(volume, truth, GEOMETRY)
    schedule = Schedule(rotation=rotation, max_iters=15)
    for optimizer in ("sgd", "adam"):
        options = RegistrationOptions(schedule=Schedule(optimizer=optimizer, max_iters=15))
        (stage,) = IntensityMethod().stages(volume, target, GEOMETRY, options)
        param = Parameterisation(schedule.rotation, torch.zeros(2, 6))
        state = CaseState(param.initial(), torch.zeros(2, dtype=torch.bool), stage)
        step = DeviceStep(stage, param, state)
        with _NoHostReads():
            step.run(12)
        assert int(state.k) == 12 and bool(state.active.any() | (state.iterations > 0).any())


# ------------------------------------------------------------------ CUDA: the graphs (pytest -m cuda)


def _cuda_cases(n: int, size: int = 64, seed: int = 0):
    volume = warpdrr.pelvis_phantom(20, shape=size).to("cuda")
    geometry = Geometry.paper().with_detector(size)
    gen = torch.Generator().manual_seed(seed)
    truth = warpdrr.sample_poses(n, "gao", generator=gen)
    init = warpdrr.perturb_poses(truth, 6.0, 8.0, gen)
    target = render(volume, truth.to("cuda"), geometry)
    return volume, geometry, target, init.to("cuda"), truth.to("cuda")


def _perturbed(target, seed: int):
    """``target`` times (1 + 1e-6 noise): a change of the size of the float32 rounding by which the two
    loops' images differ (they add the same samples in another order)."""
    gen = torch.Generator(device=target.device).manual_seed(seed)
    return target * (1 + 1e-6 * torch.randn(target.shape, generator=gen, device=target.device))


def _rounding_spread(run, target, seeds=(11, 12)):
    """``run(target)``'s results on two rounding-perturbed copies of ``target``."""
    return [run(_perturbed(target, seed)) for seed in seeds]


def _assert_same_iterates(reference, other, atol_pose=1e-4):
    """Over a few iterations, before the loss landscape can amplify rounding, ``other`` follows
    ``reference`` iterate by iterate: the same iteration counts, the same poses and losses to float
    rounding."""
    assert torch.equal(other.stage_iterations, reference.stage_iterations)
    torch.testing.assert_close(other.pose, reference.pose, atol=atol_pose, rtol=0)
    for mine, theirs in zip(other.losses, reference.losses):
        torch.testing.assert_close(mine, theirs, atol=1e-5, rtol=1e-4)


def _assert_within_rounding(reference, other, spread):
    """Over a whole registration ``other`` is as close to ``reference`` as ``reference``'s own loop is
    to itself when its target changes by float rounding (``spread``: its results on perturbed
    targets). A whole run cannot be compared to a fixed tolerance: near the optimum Adam's normalised
    steps and SGD's momentum amplify a 1e-7 change of the images into hundredths of a mm of pose and
    several iterations of stopping time (measured on the CPU, where both loops agree bit for bit:
    up to 0.04 mm and 4 iterations with SGD, 0.4 mm and 11 iterations with Adam and NCC)."""
    def gap(a, b):
        return {
            "pose": float((a.pose - b.pose).abs().amax()),
            "iterations": int((a.stage_iterations - b.stage_iterations).abs().amax()),
            "final_loss": float((a.final_loss - b.final_loss).abs().amax()),
            "status": sum(x != y for x, y in zip(a.status, b.status)),
        }

    seen = gap(other, reference)
    allowed = {key: max(gap(s, reference)[key] for s in spread) for key in seen}
    assert seen["pose"] <= 3 * allowed["pose"] + 1e-3, (seen, allowed)
    assert seen["iterations"] <= 2 * allowed["iterations"] + 2, (seen, allowed)
    assert seen["final_loss"] <= 3 * allowed["final_loss"] + 1e-5, (seen, allowed)
    assert seen["status"] <= 2 * allowed["status"] + max(1, len(reference) // 8), (seen, allowed)


def _compare_loops(volume, geometry, target, init, stage_loops: int = 1, short_atol: float = 1e-4, **options):
    """The device loop (loop="auto" on CUDA) against the host loop: iterate by iterate over 6
    iterations of each stage, then within rounding over the whole registration."""
    def run(loop, target, **override):
        return register(volume, target, geometry, init, loop=loop, **(options | override))

    short = Schedule(**(dataclasses.asdict(options.get("schedule", Schedule())) | {"max_iters": 6}))
    host, device = run("host", target, schedule=short), run("auto", target, schedule=short)
    assert host.stage_loops == ["host"] * stage_loops and device.stage_loops == ["device"] * stage_loops
    _assert_same_iterates(host, device, atol_pose=short_atol)
    host, device = run("host", target), run("auto", target)
    assert device.stage_loops == ["device"] * stage_loops
    _assert_within_rounding(host, device, _rounding_spread(lambda t: run("host", t), target))
    return host, device


@pytest.mark.cuda
@pytest.mark.parametrize("schedule", [Schedule(), Schedule(optimizer="adam", max_iters=120),
                                      Schedule(rotation="euler", max_iters=120)])
def test_cuda_graphs_give_the_host_loops_result(schedule):
    volume, geometry, target, init, _ = _cuda_cases(12)
    _compare_loops(volume, geometry, target, init, schedule=schedule)


@pytest.mark.cuda
@pytest.mark.parametrize("similarity", ["ncc", "multiscale_ncc", "grad_ncc_standard"])
def test_cuda_graphs_capture_the_other_similarities(similarity):
    volume, geometry, target, init, _ = _cuda_cases(8, seed=5)
    _compare_loops(volume, geometry, target, init, similarity=similarity,
                   schedule=Schedule(optimizer="adam", max_iters=80))


_SUBSETS = ([0], [2, 5], [1, 3, 4])


def _register_rows(seed, **options):
    volume, geometry, target, init, _ = _cuda_cases(6, seed=seed)
    return target, lambda rows, target: register(volume, target[rows], geometry, init[rows], **options)


@pytest.mark.cuda
def test_cuda_graphs_keep_the_iterates_of_cases_independent_of_their_batch():
    target, run = _register_rows(1, schedule=Schedule(max_iters=6))
    batched = run(list(range(6)), target)
    assert batched.stage_loops == ["device"]
    for rows in _SUBSETS:
        _assert_same_iterates(batched.select(rows), run(rows, target))


@pytest.mark.cuda
def test_cuda_graphs_keep_the_results_of_cases_independent_of_their_batch():
    target, run = _register_rows(1)
    everything = list(range(6))
    batched = run(everything, target)
    assert batched.stage_loops == ["device"]
    spread = _rounding_spread(lambda t: run(everything, t), target)
    for rows in _SUBSETS:
        _assert_within_rounding(batched.select(rows), run(rows, target), [s.select(rows) for s in spread])


def _hooked_channel_runs(max_iters):
    """register with _ChannelsWithHook in both loops: results and the hook's calls that had running cases."""
    volume, geometry, target, init, _ = _cuda_cases(6, seed=6)
    results, calls = {}, {}
    for loop in ("host", "auto"):
        method = _ChannelsWithHook()
        results[loop] = register(volume, target, geometry, init, method=method,
                                 schedule=Schedule(max_iters=max_iters), loop=loop)
        calls[loop] = [c for c in method.calls if bool(c[1].any())]
    assert results["auto"].stage_loops == ["device", "device"]

    def host_run(target):
        return register(volume, target, geometry, init, method=_ChannelsWithHook(),
                        schedule=Schedule(max_iters=max_iters), loop="host")

    return results, calls, host_run, target


@pytest.mark.cuda
def test_cuda_graphs_run_hooked_channel_stages_iterate_by_iterate_as_the_host_loop():
    results, calls, _, _ = _hooked_channel_runs(6)
    _assert_same_iterates(results["host"], results["auto"])
    # The hook sees the same poses and running cases in both loops.
    assert len(calls["host"]) == len(calls["auto"]) >= 4
    for (pose_a, active_a), (pose_b, active_b) in zip(calls["host"], calls["auto"]):
        assert torch.equal(active_a, active_b)
        torch.testing.assert_close(pose_b, pose_a, atol=1e-4, rtol=0)


@pytest.mark.cuda
def test_cuda_graphs_run_hooked_channel_stages_to_the_host_loops_result():
    results, _, host_run, target = _hooked_channel_runs(60)
    _assert_within_rounding(results["host"], results["auto"], _rounding_spread(host_run, target))


@pytest.mark.cuda
def test_cuda_the_xray_method_runs_every_stage_as_graphs():
    # The default estimator against radiographs: masked similarities at each pyramid level, the mask
    # refreshed by a stage hook between replays (it renders, so it reads the device at each call).
    if "xray" not in METHODS:
        pytest.skip("the 'xray' method is not in this tree")
    volume, geometry, target, init, _ = _cuda_cases(6, seed=7)
    stages = len(register(volume, target, geometry, init, method="xray", schedule=Schedule(max_iters=1)).stage_names)
    _compare_loops(volume, geometry, target, init, stage_loops=stages, short_atol=1e-3, method="xray")


@pytest.mark.cuda
def test_cuda_graphs_stop_non_finite_cases_without_raising():
    volume, geometry, target, init, _ = _cuda_cases(3, seed=2)
    schedule = Schedule(lr_trans=1e39, max_iters=30)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        result = register(volume, target, geometry, init, schedule=schedule)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        host = register(volume, target, geometry, init, schedule=schedule, loop="host")
    assert result.stage_loops == ["device"] and result.status == ["non_finite"] * 3
    # The pose before the update that overflowed: the start, through the parameterisation's
    # Euler -> matrix -> Euler round trip (exact on the CPU, within an ulp or so on CUDA).
    assert torch.equal(result.pose, host.pose) and host.status == result.status
    torch.testing.assert_close(result.pose, init, atol=1e-4, rtol=0)


def _reads_the_host(moving, target):
    """grad_ncc, times a factor read on the host: a synchronisation no CUDA graph can capture."""
    loss = warpdrr.similarity.grad_ncc(moving, target)
    return loss * float(loss.detach().max().item() > -1.0)


@pytest.mark.cuda
def test_cuda_an_uncapturable_similarity_falls_back_to_the_host_loop():
    # The similarity reads a value on the host: the second warm-up refuses it before any capture.
    volume, geometry, target, init, _ = _cuda_cases(2, seed=3)
    with pytest.warns(RuntimeWarning, match="runs on the host loop"):
        result = register(volume, target, geometry, init, similarity=_reads_the_host, schedule=Schedule(max_iters=30))
    assert result.stage_loops == ["host"]
    reference = register(volume, target, geometry, init, schedule=Schedule(max_iters=30), loop="host")
    assert torch.equal(result.pose, reference.pose)  # the factor is 1: the host loop's own result
    torch.rand(4, device="cuda")  # the device's random generator still works
    again = register(volume, target, geometry, init, schedule=Schedule(max_iters=30))
    assert again.stage_loops == ["device"]


@pytest.mark.cuda
@pytest.mark.parametrize("method", ["miccai", "tmi"])
def test_cuda_learned_methods_run_both_stages_as_graphs(method):
    volume, geometry, target, init, _ = _cuda_cases(6, seed=4)
    _compare_loops(volume, geometry, target, init, stage_loops=2, short_atol=1e-3, method=method,
                   similarity="grad_ncc", schedule=Schedule(max_iters=60))


# ------------------------------------------------------------------------------------------ tracing


def test_an_interrupted_traced_registration_releases_its_trace_at_once(volume, tmp_path):
    # register aborts the trace when its loop raises: the partial file is marked and unlocked even
    # while the exception (whose traceback holds the tracer) is still alive.
    from warpdrr.trace import incomplete_path

    target = render(volume, torch.tensor([[3.0, 0.0, 0.0, 4.0, 0.0, 0.0]]), GEOMETRY)
    calls = []

    def interrupting(moving, fixed):
        calls.append(None)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return warpdrr.similarity.ncc(moving, fixed)

    path = tmp_path / "run.rrd"
    with pytest.raises(KeyboardInterrupt) as interrupted:
        register(volume, target, GEOMETRY, torch.zeros(1, 6), similarity=interrupting, trace=path,
                 schedule=Schedule(max_iters=20))
    assert interrupted.value is not None and incomplete_path(path).exists() and not path.exists()
    with pytest.warns(RuntimeWarning, match="incomplete trace"):
        again = register(volume, target, GEOMETRY, torch.zeros(1, 6), similarity="ncc", trace=path,
                         schedule=Schedule(max_iters=11))
    assert again.trace_path == str(path)


class _RenderingHook(Method):
    """grad_ncc under a mask that a hook renders from the poses it is given, as the "xray" method's
    cut-face mask is: render() raises on a pose beyond float32."""

    name = "test_rendering_hook"

    def stages(self, volume, target, geometry, options):
        (stage,) = IntensityMethod().stages(volume, target, geometry, options)
        mask = torch.ones(target.shape, dtype=torch.bool, device=target.device)

        def refresh(pose, active):
            mask.copy_(render(volume, pose, geometry) >= 0)  # every pixel; the render is the point

        def masked(moving, target, mask):
            return warpdrr.similarity.grad_ncc(moving, target, mask=mask)

        return [dataclasses.replace(stage, similarity=masked, mask=mask, hook=refresh, hook_every=1)]


@pytest.mark.parametrize("loop", ["host", "device"])
def test_a_non_finite_pose_reaching_a_rendering_hook_stops_only_that_case(volume, loop):
    # Case 1's first update takes its pose beyond float32 (see _explode_case_one); the hook, called
    # before the next iteration with every case's pose, renders and must not raise on it.
    truth = torch.tensor([[4.0, -3.0, 5.0, 6.0, -5.0, 8.0], [-6.0, 4.0, 2.0, 9.0, 7.0, -9.0]])
    target = render(volume, truth, GEOMETRY)
    target[1] = -target[1]

    class Exploding(_RenderingHook):
        def stages(self, volume, target, geometry, options):
            (stage,) = super().stages(volume, target, geometry, options)
            return [dataclasses.replace(stage, similarity=lambda moving, target, mask: _explode_case_one(moving, target))]

    with pytest.warns(RuntimeWarning, match=r"cases \[1\]"):
        result = register(volume, target, GEOMETRY, torch.zeros(2, 6), method=Exploding(),
                          schedule=Schedule(max_iters=30), loop=loop)
    assert result.status[1] == "non_finite" and int(result.iterations[1]) == 1
    assert torch.equal(result.pose[1], torch.zeros(6))
    assert result.status[0] != "non_finite" and int(result.iterations[0]) > 1
