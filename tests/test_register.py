"""Registration: convergence from a nearby start, the stopping rule, batching, extensibility, errors."""

import math

import pytest
import torch

import warpdrr
from warpdrr import Geometry, Volume, render
from warpdrr.metrics import bone_points, pose_errors
from warpdrr.register import (
    METHODS,
    Method,
    Parameterisation,
    RegistrationOptions,
    Schedule,
    Stage,
    register,
    register_method,
)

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
