"""Learned similarities (MICCAI, TMI): the geodesic target, second derivatives through the projector,
training, checkpoints, registration with them, errors.

Small on purpose (one CPU core, < 90 s): 32^3 phantoms at 8 mm, a 32 x 32 target detector, 16 x 16
projections, tiny networks, a few training steps.
"""

import json
import math

import pytest
import torch

import init_net
import warpdrr
from warpdrr import Geometry, Volume, axis_angle_to_matrix, euler_to_matrix, matrix_to_euler, render
from warpdrr.learned import (
    build_model,
    direction_loss,
    evaluate,
    geodesic_direction,
    load_model,
    pose_gradient,
    project,
    projection_geometry,
    save_model,
)
from warpdrr.learned import checkpoint as lckpt
from warpdrr.learned.cli import main as cli_main
from warpdrr.learned.train import LearnConfig, make_cases, training_loss
from warpdrr.training import seeded_generator
from warpdrr.register import METHODS, Parameterisation, Schedule, register
from warpdrr.register.learned_methods import clear_cache

GEOM = Geometry.paper(step=8.0).with_detector(32)
PROJ = projection_geometry(GEOM, 16, 16.0)
MICCAI_TINY = {"width2d": 8, "embed_channels": 16, "width3d": 4, "feature_spacing": 16.0}
TMI_TINY = {"image_size": [16, 16], "patch": 4, "dim": 16, "depth": 1, "heads": 2, "mlp": 32, "embed": 16,
            "feature_spacing": 16.0}
TINY = {"miccai": MICCAI_TINY, "tmi": TMI_TINY}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # Tiny double-backward graphs are dominated by per-op overhead: several torch threads on a shared
    # 2-core machine made them ten times slower. Restored afterwards.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def volume():
    return warpdrr.pelvis_phantom(0, shape=32)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Tiny checkpoints of both methods made by the CLI (3 steps each): {method: path}."""
    out = tmp_path_factory.mktemp("learned")
    paths = {}
    for method in ("miccai", "tmi"):
        model = {k: v for k, v in TINY[method].items() if k not in ("feature_spacing", "image_size")}
        rc = cli_main([
            "train", "--method", method, "--range", "gao", "--subjects", "0-1", "--val-subjects", "18",
            "--phantom-shape", "32", "--target-detector", "32", "--step", "8", "--detector", "16",
            "--projection-step", "16", "--feature-spacing", "16", "--model", json.dumps(model),
            "--batch-size", "4", "--steps", "3", "--val-samples", "4", "--val-every", "2", "--storage", "fp32",
            "--device", "cpu", "--out", str(out), "--no-progress",
        ])
        assert rc == 0
        paths[method] = out / f"{method}.safetensors"
    return paths


# ------------------------------------------------------------------------------ geodesic target
def test_geodesic_direction_on_known_poses():
    # From the identity: the rotation vector of the truth's rotation and the translation difference.
    d = geodesic_direction(torch.zeros(1, 6, dtype=torch.float64),
                           torch.tensor([[10.0, 0, 0, 5, -3, 0]], dtype=torch.float64))
    torch.testing.assert_close(d, torch.tensor([[math.radians(10), 0, 0, 5, -3, 0]], dtype=torch.float64))
    # From a rotated start: truth = Exp(a) R_c, so the rotation part must be a (camera-frame, left).
    current = torch.tensor([[20.0, -10, 30, 4, 5, -6], [-35.0, 15, 5, 0, 0, 0]], dtype=torch.float64)
    a = torch.tensor([[0.1, -0.2, 0.05], [-0.3, 0.1, 0.2]], dtype=torch.float64)
    R_truth = axis_angle_to_matrix(a) @ euler_to_matrix(current[:, :3])
    truth = torch.cat([matrix_to_euler(R_truth), current[:, 3:] + torch.tensor([[1.0, 2, 3], [-4, 0, 7]])], -1)
    d = geodesic_direction(current, truth)
    torch.testing.assert_close(d[:, :3], a)
    torch.testing.assert_close(d[:, 3:], torch.tensor([[1.0, 2, 3], [-4, 0, 7]], dtype=torch.float64))
    # It is a step in register's own coordinates: the full step lands on the truth, half a step halfway.
    param = Parameterisation("increment", current)
    index, x0 = torch.arange(2), param.initial()  # x0 = (0, t_current)
    torch.testing.assert_close(param.pose(x0 + d, index), truth)
    half = param.pose(x0 + d / 2, index)
    rel = euler_to_matrix(truth[:, :3]) @ euler_to_matrix(half[:, :3]).transpose(-1, -2)
    angle = torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    torch.testing.assert_close(angle, a.norm(dim=-1) / 2)


def test_direction_loss_values():
    d = torch.tensor([[0.1, -0.2, 0.3, 5.0, 0.0, -2.0]])
    rot, trans = direction_loss(-3.0 * d, d)  # descent points straight at the truth
    assert float(rot) < 1e-10 and float(trans) < 1e-10
    rot, trans = direction_loss(d, d)  # ... straight away from it
    assert float(rot) == pytest.approx(4.0) and float(trans) == pytest.approx(4.0)
    ortho = torch.tensor([[0.2, 0.1, 0.0, 0.0, 1.0, 0.0]])
    rot, trans = direction_loss(ortho, d)
    assert float(rot) == pytest.approx(2.0) and float(trans) == pytest.approx(2.0)
    rot, trans = direction_loss(torch.zeros(1, 6), d)  # a flat similarity scores 1, smoothly
    assert float(rot) == pytest.approx(1.0) and float(trans) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        direction_loss(torch.zeros(2, 6), torch.zeros(1, 6))


# ------------------------------------------------------------------- second derivative
def test_second_derivative_through_projector_matches_finite_differences():
    g = torch.Generator().manual_seed(0)
    values = (torch.rand((6, 7, 8), generator=g) * 0.05).contiguous()
    geometry = Geometry.paper(step=6.0).with_detector(6)
    weights = torch.rand((1, 6, 6), generator=g, dtype=torch.float64)
    pose0 = torch.tensor([[7.0, -4.0, 11.0, 3.0, -2.0, 5.0]], dtype=torch.float64)

    def first(pose, vals):
        pose = pose.detach().requires_grad_(True) if not pose.requires_grad else pose
        image = render(Volume(vals, (9.0, 8.0, 7.0)), pose, geometry, backend="torch")
        (grad,) = torch.autograd.grad((image * weights).sum(), pose, create_graph=True)
        return grad

    # d/dpose of u . dI/dpose (a Hessian-vector product) against a central difference of dI/dpose.
    u = torch.tensor([[0.3, -0.5, 0.2, 0.4, 0.1, -0.7]], dtype=torch.float64)
    v = torch.tensor([[0.2, 0.6, -0.3, -0.5, 0.8, 0.1]], dtype=torch.float64)
    pose = pose0.clone().requires_grad_(True)
    grad = first(pose, values)
    (hvp,) = torch.autograd.grad((grad * u).sum(), pose)
    h = 1e-5
    fd = (first(pose0 + h * v, values) - first(pose0 - h * v, values)) / (2 * h)
    assert torch.isfinite(hvp).all()
    torch.testing.assert_close((hvp * v).sum(), (fd * u).sum().detach(), rtol=1e-5, atol=1e-9)

    # d/dvalues of u . dI/dpose (what training differentiates for the learned feature volume). The
    # image is linear in the values, so the central difference is exact up to rounding.
    vals = values.clone().requires_grad_(True)
    grad = first(pose0, vals)
    (gv,) = torch.autograd.grad((grad * u).sum(), vals)
    dv = torch.rand(values.shape, generator=g) - 0.5
    hv = 1e-2
    fd = (first(pose0, values + hv * dv) - first(pose0, values - hv * dv)) / (2 * hv)
    assert torch.isfinite(gv).all() and float(gv.abs().max()) > 0
    torch.testing.assert_close((gv.double() * dv.double()).sum(), (fd * u).sum().detach(), rtol=1e-4, atol=1e-9)


def test_learned_gradient_is_the_same_with_both_renderers(volume):
    # Training takes dL/dx through the torch renderer, registration through Warp: they must agree.
    torch.manual_seed(0)
    cases = make_cases({0: volume}, [0], 3, "gao", "gao", GEOM, PROJ, seeded_generator(0, 1))
    for method in ("miccai", "tmi"):
        model = build_model(method, TINY[method]).eval()
        with torch.no_grad():
            channels = [Volume(v.values.detach(), v.spacing) for v in model.channel_volumes(volume)]
            prepared = model.prepare_target(cases.target)
        _, g_torch = pose_gradient(model, channels, cases.start, prepared, PROJ, "torch", create_graph=False)
        _, g_warp = pose_gradient(model, channels, cases.start, prepared, PROJ, "warp", create_graph=False)
        torch.testing.assert_close(g_warp, g_torch, rtol=2e-3, atol=1e-6 * float(g_torch.abs().max()))


def test_projection_has_one_channel_per_feature_volume(volume):
    model = build_model("miccai", MICCAI_TINY)
    channels = model.channel_volumes(volume)
    assert len(channels) == 3 and channels[0].shape == (16, 16, 16) and channels[0].spacing == (16.0,) * 3
    # Channel 0 is the CT itself (resampled, max 1); learned channels vanish outside the bone.
    assert float(channels[0].values.detach().max()) == pytest.approx(1.0)
    air = channels[0].values == 0
    assert float(channels[1].values.detach()[air].abs().max()) == 0.0
    pose = torch.tensor([[3.0, -2.0, 5.0, 4.0, -6.0, 8.0], [0.0] * 6])
    moving = project(channels, pose, PROJ)
    assert moving.shape == (2, 3, 16, 16)
    torch.testing.assert_close(moving[:, 0], render(channels[0], pose, PROJ))


# ------------------------------------------------------------------------------------ training
@pytest.mark.parametrize("method", ["miccai", "tmi"])
def test_training_loss_decreases_on_a_tiny_problem(volume, method):
    torch.manual_seed(0)
    cases = make_cases({0: volume}, [0], 4, "gao", "gao", GEOM, PROJ, seeded_generator(0, 1))
    model = build_model(method, TINY[method])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        opt.zero_grad()
        rot, trans = training_loss(model, volume, cases, PROJ)
        loss = (rot + trans).mean()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-3:]) < 0.6 * losses[0], losses
    # The gradients the loss was trained on are those registration sees (Warp, first order).
    after = evaluate(model.eval(), {0: volume}, cases, PROJ)
    assert after["loss"] < 0.6 * losses[0], (after, losses[0])


def test_training_run_writes_a_checkpoint_with_metadata(checkpoints):
    for method, path in checkpoints.items():
        model, meta = load_model(path, method=method)
        assert meta["kind"] == lckpt.KIND and meta["method"] == method
        assert meta["steps"] == 3 and meta["samples_seen"] == 12 and meta["train_subjects"] == [0, 1]
        assert meta["val_subjects"] == [18]
        assert Geometry.from_dict(meta["projection_geometry"]) == PROJ
        assert meta["target_geometry"] == GEOM.to_dict()
        assert meta["augment"] == (method == "tmi")
        assert meta["gradient_scale"]["rot_per_rad"] > 0 and meta["gradient_scale"]["trans_per_mm"] > 0
        assert [h[0] for h in meta["history"]] == [0, 2, 3]
        assert meta["command"].startswith("warpdrr-learn train --method " + method)
        assert json.loads(path.with_suffix(".json").read_text())["method"] == method


def test_a_run_stopped_by_its_time_budget_scores_its_last_weights(tmp_path):
    """Stopped between validations, the run still validates its last weights, so that a run shorter
    than val_every steps does not keep the untrained network."""
    model = {k: v for k, v in TINY["tmi"].items() if k not in ("feature_spacing", "image_size")}
    rc = cli_main([
        "train", "--method", "tmi", "--range", "gao", "--subjects", "0-1", "--val-subjects", "18",
        "--phantom-shape", "32", "--target-detector", "32", "--step", "8", "--detector", "16",
        "--projection-step", "16", "--feature-spacing", "16", "--model", json.dumps(model),
        "--batch-size", "4", "--steps", "100000", "--val-samples", "4", "--val-every", "100000",
        "--time-budget", "6", "--storage", "fp32", "--device", "cpu", "--out", str(tmp_path), "--no-progress",
    ])
    assert rc == 0
    meta = json.loads((tmp_path / "tmi.json").read_text())
    assert meta["stopped_by_time_budget"] and 0 < meta["steps"] < 100000
    assert [h[0] for h in meta["history"]] == [0, meta["steps"]]


def test_config_errors():
    with pytest.raises(ValueError, match="unknown method"):
        LearnConfig(method="prost").check()
    with pytest.raises(ValueError, match="both the training and the validation"):
        LearnConfig(train_subjects=[0, 1], val_subjects=[1]).check()
    with pytest.raises(ValueError, match="unknown pose_range"):
        LearnConfig(pose_range="wide").check()
    with pytest.raises(ValueError, match="bad tmi model config"):
        build_model("tmi", {"depth": 1, "colour": True})
    with pytest.raises(ValueError, match="multiples of the patch"):
        build_model("tmi", {"image_size": [10, 16], "patch": 4})


# --------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("method", ["miccai", "tmi"])
def test_save_load_round_trip(tmp_path, volume, method):
    torch.manual_seed(1)
    model = build_model(method, TINY[method]).eval()
    meta = {"projection_geometry": PROJ.to_dict(), "note": "round trip"}
    cases = make_cases({0: volume}, [0], 2, "gao", "gao", GEOM, PROJ, seeded_generator(0, 5))

    def outputs(m):
        with torch.no_grad():
            moving = project(m.channel_volumes(volume), cases.start, PROJ)
            return m.similarity(moving, m.prepare_target(cases.target))

    path = save_model(model, tmp_path / "a.safetensors", meta, storage="fp32")
    loaded, got = load_model(path, method=method)
    assert got["note"] == "round trip" and got["model_config"] == json.loads(json.dumps(model.config))
    assert got["storage"]["format"] == "fp32"
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    torch.testing.assert_close(outputs(loaded), outputs(model), rtol=0, atol=0)
    small = save_model(model, tmp_path / "b.safetensors", meta, storage="int8")
    assert small.stat().st_size < path.stat().st_size
    torch.testing.assert_close(outputs(load_model(small)[0]), outputs(model), rtol=0.05, atol=0.02)


def test_checkpoint_errors(tmp_path, checkpoints):
    with pytest.raises(FileNotFoundError, match="warpdrr-learn train --method tmi"):
        load_model(tmp_path / "none.safetensors", method="tmi")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_model(bad)
    with pytest.raises(ValueError, match="not 'warpdrr-learned-similarity/1'"):
        load_model(init_net.checkpoint_path("1", "gao"))
    with pytest.raises(ValueError, match="holds a 'miccai' similarity, not 'tmi'"):
        load_model(checkpoints["miccai"], method="tmi")


def test_cli_info(checkpoints, capsys):
    assert cli_main(["info", str(checkpoints["tmi"])]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["method"] == "tmi" and "history" not in meta


# -------------------------------------------------------------------------------- registration
def test_methods_are_registered():
    assert {"intensity", "miccai", "tmi"} <= set(METHODS)


@pytest.mark.parametrize("method", ["miccai", "tmi"])
def test_methods_run_end_to_end_in_register(checkpoints, method):
    clear_cache()
    volume = warpdrr.pelvis_phantom(20, shape=32)  # a test subject, never trained on
    truth = torch.tensor([[5.0, -3.0, 4.0, 10.0, -5.0, 8.0], [-4.0, 2.0, -6.0, -8.0, 6.0, -5.0]])
    target = render(volume, truth, GEOM)
    init = torch.zeros(2, 6)
    result = register(volume, target, GEOM, init, method=method, checkpoint=checkpoints[method], truth=truth,
                      schedule=Schedule(max_iters=15))
    assert result.method == method
    assert result.stage_names == [f"{method}_similarity", "grad_ncc"]
    assert result.stage_iterations.shape == (2, 2) and bool((result.stage_iterations >= 10).all())
    assert torch.equal(result.iterations, result.stage_iterations.sum(1))
    assert torch.isfinite(result.pose).all() and not torch.equal(result.pose, init)
    assert result.errors is not None and result.errors["mtre"].shape == (2,)
    assert all(len(l) == int(n) for l, n in zip(result.losses, result.iterations))
    # Cases stay independent: case 0 alone follows the same path. (Compared over the first iterations:
    # batched and single convolutions round differently, ~5e-7, and 30 momentum steps of a barely
    # trained similarity amplify that.)
    alone = register(volume, target[:1], GEOM, init[:1], method=method, checkpoint=checkpoints[method], schedule=Schedule(max_iters=15))
    torch.testing.assert_close(alone.losses[0][:5], result.losses[0][:5], rtol=1e-5, atol=1e-5)
    # The learned stage alone, with explicit learning rates.
    only = register(volume, target, GEOM, init, method=method, checkpoint=str(checkpoints[method]), refine=False,
                    learned_lr_rot=1e-3, learned_lr_trans=0.5, learned_max_iters=12)
    assert only.stage_names == [f"{method}_similarity"] and int(only.iterations.max()) <= 12


def test_method_errors(checkpoints, tmp_path, monkeypatch):
    volume = warpdrr.pelvis_phantom(20, shape=32)
    target = render(volume, torch.zeros(1, 6), GEOM)
    init = torch.zeros(1, 6)
    monkeypatch.setattr(lckpt, "CHECKPOINT_DIR", tmp_path)  # no shipped file there
    with pytest.raises(FileNotFoundError, match=r"(?s)miccai\.safetensors.*warpdrr-learn train --method miccai"):
        register(volume, target, GEOM, init, method="miccai")
    with pytest.raises(FileNotFoundError, match="no learned-similarity checkpoint"):
        register(volume, target, GEOM, init, method="tmi", checkpoint=tmp_path / "missing.safetensors")
    with pytest.raises(TypeError, match=r"unknown options \['checkpont'\]"):
        register(volume, target, GEOM, init, method="miccai", checkpont=checkpoints["miccai"])
    with pytest.raises(TypeError, match="refine must be True or False"):
        register(volume, target, GEOM, init, method="tmi", checkpoint=checkpoints["tmi"], refine="no")
    with pytest.raises(ValueError, match="learned_lr_rot must be a positive"):
        register(volume, target, GEOM, init, method="tmi", checkpoint=checkpoints["tmi"], learned_lr_rot=-1.0)
    with pytest.raises(ValueError, match="holds a 'tmi' similarity, not 'miccai'"):
        register(volume, target, GEOM, init, method="miccai", checkpoint=checkpoints["tmi"])
    other = Geometry(sdd=1020.0, sid=620.0, height=32, width=32, pixel_size=GEOM.pixel_size, step=8.0)
    with pytest.raises(ValueError, match="sid differ"):
        register(volume, render(volume, torch.zeros(1, 6), other), other, init, method="miccai",
                 checkpoint=checkpoints["miccai"])
