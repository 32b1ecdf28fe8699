"""init_net: input encoding, model variants, checkpoints (int8 storage), ImageNet file path, training.

Small on purpose (one CPU core, < 90 s): synthetic 32^3 volumes, a 32 x 32 detector, a few epochs.
"""

import hashlib
import json
import math

import pytest
import torch
import torchvision

import init_net
from init_net import Initializer, channel_count, normalize_drr, positional_encoding, absolute_coordinates
from warpdrr import checkpoint as ckpt
from init_net.cli import main as cli_main
from init_net.data import render_set
from warpdrr.phantom import parse_subjects
from init_net.encoding import IMAGE_MEAN, IMAGE_STD
from init_net.train import TrainConfig, train
from warpdrr import Geometry, Volume, render, sample_poses

GEO = Geometry.paper(step=4.0).with_detector(32)


def synthetic_volume(seed: int, n: int = 32) -> Volume:
    """An asymmetric 'pelvis-like' object (shell + off-centre ball + rod) whose ball moves with seed."""
    g = torch.Generator().manual_seed(seed)
    z, y, x = torch.meshgrid(*[torch.linspace(-1, 1, n)] * 3, indexing="ij")
    r = torch.sqrt((x / 0.7) ** 2 + (y / 0.5) ** 2 + (z / 0.4) ** 2)
    v = ((r > 0.7) & (r < 0.9)).float() * 0.02
    c = (torch.rand(3, generator=g) - 0.5) * 0.4
    v += (((x - 0.4 - c[0]) ** 2 + (y + 0.3 - c[1]) ** 2 + (z - c[2]) ** 2) < 0.04).float() * 0.03
    v += ((x.abs() < 0.08) & (y > 0) & (z.abs() < 0.1)).float() * 0.03
    return Volume(v.contiguous(), (7.0, 7.0, 7.0))


@pytest.fixture(scope="module")
def volumes():
    return {s: synthetic_volume(s) for s in range(3)}


@pytest.fixture(scope="module")
def trained(volumes, tmp_path_factory):
    """One tiny 2pe training run (4 epochs, the last one int8-aware), shared by several tests."""
    out = tmp_path_factory.mktemp("train")
    cfg = TrainConfig(
        variant="2pe", pose_range="gao", train_subjects=[0, 1], val_subjects=[2], geometry=GEO.to_dict(),
        samples=32, val_samples=8, epochs=4, batch_size=16, lr=1e-3, device="cpu", out_dir=str(out),
        qat_fraction=0.25, progress=False, save_every=1, git_commit="test-commit",
    )
    torch.manual_seed(0)
    model = train(cfg, volumes=volumes)
    return cfg, model


# ------------------------------------------------------------------------------------------ encoding
def test_channel_counts():
    assert [channel_count(v) for v in ("1", "2pe", "2peac")] == [1, 12, 14]
    for v, c in (("1", 1), ("2pe", 12), ("2peac", 14)):
        net = Initializer(v, GEO)
        assert net.net.conv1.in_channels == c
        assert net.net.fc.out_features == 6
    with pytest.raises(ValueError, match="unknown initializer variant"):
        Initializer("3", GEO)
    with pytest.raises(ValueError, match="unknown pose range"):
        Initializer("1", GEO, pose_range="huge")


def test_positional_encoding_matches_definition():
    h, w = 5, 7
    pe = positional_encoding(h, w)
    assert pe.shape == (10, h, w)
    for c in range(10):
        div = 10000.0 ** (-2 * (c // 2) / 10)
        for y in range(h):
            for x in range(w):
                want = math.sin(y * div) if c % 2 == 0 else math.cos(x * div)
                assert pe[c, y, x].item() == pytest.approx(want, abs=1e-6)
    # Even channels vary along rows only, odd ones along columns only.
    assert torch.equal(pe[0::2], pe[0::2, :, :1].expand(-1, -1, w))
    assert torch.equal(pe[1::2], pe[1::2, :1, :].expand(-1, h, -1))
    ac = absolute_coordinates(h, w)
    assert ac.shape == (2, h, w)
    assert torch.equal(ac[0], torch.arange(w).float()[None].expand(h, w))  # x = column 0..W-1
    assert torch.equal(ac[1], torch.arange(h).float()[:, None].expand(h, w))  # y = row 0..H-1


def test_encode_channel_order():
    net = Initializer("2peac", GEO)
    t, m = torch.randn(3, 32, 32), torch.randn(1, 32, 32)
    x = net.encode(t, m)
    assert x.shape == (3, 14, 32, 32)
    assert torch.equal(x[:, 0], t)
    assert torch.equal(x[:, 1], m.expand(3, -1, -1))
    assert torch.equal(x[0, 2:12], positional_encoding(32, 32))
    assert torch.equal(x[0, 12:14], absolute_coordinates(32, 32))
    x1 = Initializer("1", GEO).encode(t)
    assert x1.shape == (3, 1, 32, 32) and torch.equal(x1[:, 0], t)


def test_normalize_drr():
    img = torch.rand(2, 8, 8) * 50 + 3
    n = normalize_drr(img)
    for b in range(2):
        assert n[b].min().item() == pytest.approx((0 - IMAGE_MEAN) / IMAGE_STD, abs=1e-5)
        assert n[b].max().item() == pytest.approx((1 - IMAGE_MEAN) / IMAGE_STD, abs=1e-5)
    # Scale-free: the same picture at another intensity scale normalises identically.
    assert torch.allclose(normalize_drr(img * 7.0), n, atol=1e-5)
    eight = normalize_drr(img, eight_bit=True) * IMAGE_STD + IMAGE_MEAN
    assert torch.allclose(eight * 255, torch.round(eight * 255), atol=1e-3)
    assert (eight - (n * IMAGE_STD + IMAGE_MEAN)).abs().max() <= 0.5 / 255 + 1e-6
    with pytest.raises(ValueError, match=r"rows \[1\] are constant"):
        normalize_drr(torch.stack([img[0], torch.full((8, 8), 2.0)]))
    bad = img.clone()
    bad[0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        normalize_drr(bad)


def test_parse_subjects():
    assert parse_subjects("0-3,7") == [0, 1, 2, 3, 7]
    with pytest.raises(ValueError, match="bad subject"):
        parse_subjects("3-1")


# ------------------------------------------------------------------------------------------ predict
def test_predict_shapes_devices_and_moving(device, volumes):
    vol = volumes[0].to(device)
    poses = sample_poses(3, "gao", torch.Generator().manual_seed(1)).to(device)
    target = render(vol, poses, GEO)
    net1 = Initializer("1", GEO).to(device)
    out = net1.predict(target, volume=vol)  # volume is accepted (ignored) by variant 1
    assert out.shape == (3, 6) and out.dtype == torch.float32 and out.device == target.device
    assert net1.training  # predict restores the mode it found
    with pytest.raises(ValueError, match="target image only"):
        net1.predict(target, moving=target[:1])

    net2 = Initializer("2pe", GEO).to(device)
    moving = render(vol, torch.zeros(1, 6, device=device), GEO)
    by_volume = net2.predict(target, volume=vol)
    assert torch.allclose(by_volume, net2.predict(target, moving=moving), atol=1e-5)
    assert torch.allclose(by_volume, net2.predict(target, moving=moving.expand(3, -1, -1)), atol=1e-5)
    with pytest.raises(ValueError, match="needs the moving image"):
        net2.predict(target)
    with pytest.raises(ValueError, match="batch 1 or the target's batch"):
        net2.predict(target, moving=moving.expand(2, -1, -1))


def test_predict_rejects_wrong_geometry_and_bad_images(volumes):
    net = Initializer("1", GEO)
    other = GEO.with_detector(24)
    with pytest.raises(ValueError, match=r"shape \(B, 32, 32\)"):
        net.predict(render(volumes[0], torch.zeros(1, 6), other))
    with pytest.raises(ValueError, match=r"shape \(B, 32, 32\)"):
        net.predict(torch.rand(32, 32))
    with pytest.raises(TypeError, match="floating point"):
        net.predict(torch.ones(1, 32, 32, dtype=torch.int32))
    with pytest.raises(ValueError, match="constant"):
        net.predict(torch.zeros(1, 32, 32))


def test_an_unknown_device_is_named():
    with pytest.raises(ValueError, match="device 'tpu' is not a device"):
        init_net.pretrained("1", "gao", device="tpu")


def test_predict_refuses_non_finite_poses_of_damaged_weights(volumes):
    net = Initializer("1", GEO)
    image = render(volumes[0], torch.zeros(2, 6), GEO)
    assert torch.isfinite(net.predict(image)).all()
    with torch.no_grad():
        next(p for name, p in net.named_parameters() if name.endswith("fc.bias"))[2] = float("inf")
    with pytest.raises(ValueError, match=r"non-finite poses for cases \[0, 1\]: its weights are damaged"):
        net.predict(image)


# --------------------------------------------------------------------------------------- checkpoints
def test_int8_quantisation_is_per_channel_and_bounded():
    w = torch.randn(8, 4, 3, 3) * torch.logspace(-3, 1, 8)[:, None, None, None]
    w[3] = 0
    q, scale = ckpt.quantize_int8(w)
    assert q.dtype == torch.int8 and scale.shape == (8,)
    back = q.float() * scale[:, None, None, None]
    assert torch.all((back - w).abs() <= scale[:, None, None, None] / 2 + 1e-12)
    assert torch.equal(back[3], torch.zeros_like(back[3]))
    assert torch.equal(q.flatten(1).abs().amax(1)[[0, 1, 2, 4, 5, 6, 7]], torch.full((7,), 127, dtype=torch.int8))


def test_save_load_roundtrip_fp32_exact_and_int8_measured(tmp_path, volumes):
    torch.manual_seed(0)
    net = Initializer("2peac", GEO, pose_range="extended")
    net.eval()
    target = render(volumes[1], sample_poses(4, "extended", torch.Generator().manual_seed(2)), GEO)
    ref = net.predict(target, volume=volumes[1])
    path = net.save(tmp_path / "a.safetensors", storage="fp32")
    back = Initializer.load(path)
    assert torch.equal(back.predict(target, volume=volumes[1]), ref)
    assert back.metadata["variant"] == "2peac" and back.metadata["pose_range"] == "extended"
    assert back.metadata["geometry"] == GEO.to_dict() and back.metadata["storage"]["format"] == "fp32"

    # int8 file: about a quarter of fp32; dequantised weights within half a step of the originals.
    p8 = net.save(tmp_path / "b.safetensors", storage="int8")
    assert p8.stat().st_size < 0.27 * path.stat().st_size
    back8 = Initializer.load(p8)
    quantised = set(ckpt.quantisable_layers(net.state_dict()))
    for (k, w), (_, w8) in zip(net.state_dict().items(), back8.state_dict().items()):
        if k in quantised:
            step = w.flatten(1).abs().amax(1) / 127
            assert torch.all((w - w8).abs().flatten(1) <= step[:, None] / 2 + 1e-7), k
        else:
            assert torch.equal(w, w8), k

    def evaluate(m):
        return m.predict(target, volume=volumes[1])

    # The measurement is real: rounding float weights moves predictions; fp32 storage does not.
    assert ckpt.measure_storage(net, evaluate, "fp32")["max_delta_deg"] == 0.0
    m8 = ckpt.measure_storage(net, evaluate, "int8")
    assert m8["max_delta_deg"] > 0 and m8["max_delta_mm"] > 0 and m8["n_images"] == 4
    # Weights already on the int8 grid (what quantisation-aware training leaves) store exactly.
    with ckpt.int8_weights(net):
        on_grid = ckpt.measure_storage(net, evaluate, "int8")
    assert on_grid["max_delta_deg"] < 1e-4 and on_grid["max_delta_mm"] < 1e-4 and on_grid["bound_met"]


def test_load_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="no init_net checkpoint"):
        Initializer.load(tmp_path / "missing.safetensors")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00\x01 definitely not safetensors" * 10)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        Initializer.load(corrupt)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(ValueError, match="not an init_net checkpoint"):
        Initializer.load(foreign)
    # A truncated real checkpoint.
    good = Initializer("1", GEO).save(tmp_path / "good.safetensors")
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        Initializer.load(cut)
    # Missing shipped checkpoint: the message names the command that makes it.
    monkeypatch.setattr(init_net, "CHECKPOINT_DIR", tmp_path / "none")
    with pytest.raises(FileNotFoundError, match="init-net train --variant 2pe --range extended"):
        init_net.pretrained("2pe", "extended")
    with pytest.raises(ValueError, match="unknown pose range"):
        init_net.pretrained("1", "wide")


def test_imagenet_weights_from_local_file(tmp_path):
    torch.manual_seed(3)
    ref = torchvision.models.resnet18(weights=None)
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(torch.randn_like(p))
    state = ref.state_dict()
    path = tmp_path / "resnet18_imagenet.pth"
    torch.save(state, path)
    net = Initializer("2peac", GEO, imagenet=path)
    conv1 = net.net.conv1.weight.detach()
    rgb_sum = state["conv1.weight"].sum(1)
    assert torch.allclose(conv1[:, 0], rgb_sum) and torch.allclose(conv1[:, 1], rgb_sum)
    assert torch.equal(conv1[:, 2:], torch.zeros_like(conv1[:, 2:]))  # PE and AC channels start at zero
    assert torch.equal(net.net.layer3[1].conv2.weight.detach(), state["layer3.1.conv2.weight"])
    assert torch.equal(net.net.bn1.running_var, state["bn1.running_var"])
    assert net.net.fc.weight.shape == (6, 512)
    assert net.metadata["imagenet"]["file"] == path.name and len(net.metadata["imagenet"]["sha256"]) == 64
    assert Initializer("1", GEO).metadata["imagenet"] is None

    from safetensors.torch import save_file

    st = tmp_path / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(st))
    assert torch.allclose(Initializer("1", GEO, imagenet=st).net.conv1.weight.detach()[:, 0], rgb_sum)

    with pytest.raises(FileNotFoundError, match="never downloads"):
        Initializer("1", GEO, imagenet=tmp_path / "nope.pth")
    partial = dict(state)
    partial.pop("layer4.1.bn2.bias")
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match="not a torchvision resnet18 state dict"):
        Initializer("1", GEO, imagenet=tmp_path / "partial.pth")
    torch.save({"model": state}, tmp_path / "wrapped.pth")
    with pytest.raises(ValueError, match="plain state dict"):
        Initializer("1", GEO, imagenet=tmp_path / "wrapped.pth")


# ------------------------------------------------------------------------------------------ training
def test_render_set_split_and_poses(volumes):
    s = render_set({0: volumes[0], 1: volumes[1]}, 6, "gao", GEO, torch.Generator().manual_seed(0))
    assert s.targets.shape == (6, 32, 32) and s.moving.shape == (2, 32, 32)
    assert s.subject_index.tolist() == [0, 1, 0, 1, 0, 1]
    assert torch.equal(s.poses, sample_poses(6, "gao", torch.Generator().manual_seed(0)))
    raw = render(volumes[1], s.poses[1:2], GEO)
    assert torch.allclose(s.targets[1], normalize_drr(raw)[0], atol=1e-5)


def test_tiny_training_run(trained, volumes):
    cfg, model = trained
    hist = model.metadata["history"]
    assert [h[0] for h in hist] == [1, 2, 3, 4]
    assert hist[-1][1] < hist[0][1]  # training loss decreases
    m = model.metadata
    assert m["variant"] == "2pe" and m["pose_range"] == "gao" and m["geometry"] == GEO.to_dict()
    assert m["train_subjects"] == [0, 1] and m["val_subjects"] == [2]
    assert m["samples"] == 32 and m["epochs"] == 4 and m["imagenet"] is None and m["git_commit"] == "test-commit"
    assert math.isfinite(m["val_loss"]) and m["val_loss"] > 0
    s = m["storage"]
    assert s["format"] == "int8" and s["quantization_aware_epochs"] == 1 and s["bound_met"]
    assert "post_training_int8_of_float_weights" in s

    # The file predicts what the trained model predicts (int8-aware weights store exactly).
    loaded = Initializer.load(model.saved_path)
    target = render(volumes[2], sample_poses(5, "gao", torch.Generator().manual_seed(9)), GEO)
    diff = (loaded.predict(target, volume=volumes[2]) - model.predict(target, volume=volumes[2])).abs()
    assert diff[:, :3].max() < 0.1 and diff[:, 3:].max() < 0.1
    sidecar = json.loads(model.saved_path.with_suffix(".json").read_text())
    assert sidecar.pop("sha256") == hashlib.sha256(model.saved_path.read_bytes()).hexdigest()
    assert loaded.metadata == sidecar


def test_resume_continues_and_checks_settings(trained, volumes, capsys):
    cfg, model = trained
    more = TrainConfig(**{**cfg.__dict__, "epochs": 5, "resume": True, "overwrite": True})
    resumed = train(more, volumes=volumes)
    assert [h[0] for h in resumed.metadata["history"]] == [1, 2, 3, 4, 5]
    assert resumed.metadata["history"][:4] == model.metadata["history"]
    with pytest.raises(ValueError, match="resume: .* samples=32"):
        train(TrainConfig(**{**cfg.__dict__, "samples": 48, "resume": True, "overwrite": True}), volumes=volumes)

    assert cli_main(["info", str(resumed.saved_path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["epochs"] == 5 and "history" not in info


@pytest.mark.cuda
def test_cuda_training_bf16_channels_last(volumes, tmp_path):
    cfg = TrainConfig(
        variant="2peac", train_subjects=[0, 1], val_subjects=[2], geometry=GEO.to_dict(), samples=64,
        val_samples=16, epochs=3, batch_size=32, lr=1e-3, device="cuda", out_dir=str(tmp_path), progress=False,
        qat_fraction=0.34,
    )
    model = train(cfg, volumes=volumes)
    assert model.metadata["amp_bf16"] and model.metadata["storage"]["bound_met"]
    loaded = Initializer.load(model.saved_path, device="cuda")
    vol = volumes[2].to("cuda")
    target = render(vol, sample_poses(4, "gao").cuda(), GEO)
    out = loaded.predict(target, volume=vol)
    assert out.device.type == "cuda" and out.shape == (4, 6)
    assert (out - model.predict(target, volume=vol)).abs().max() < 0.1


def test_time_budget_stops_cleanly(volumes, tmp_path, monkeypatch):
    import init_net.train as train_module

    # A fake clock one second further on at every reading: the run must stop by the budget, not by
    # --epochs, and record it; the int8-aware phase starts at 80 % of the budget.
    ticks = iter(range(10**6))
    monkeypatch.setattr(train_module.time, "perf_counter", lambda: float(next(ticks)))
    cfg = TrainConfig(
        variant="1", train_subjects=[0], val_subjects=[2], geometry=GEO.to_dict(), samples=8, val_samples=4,
        epochs=50, batch_size=8, device="cpu", out_dir=str(tmp_path), progress=False, time_budget=40.0,
    )
    m = train(cfg, volumes=volumes).metadata
    assert m["stopped_by_time_budget"] and 1 <= m["epochs"] < 50 and m["epochs_requested"] == 50
    assert m["storage"]["quantization_aware_epochs"] >= 1 and m["storage"]["bound_met"]
    with pytest.raises(RuntimeError, match="no training step ran"):
        train(TrainConfig(**{**cfg.__dict__, "time_budget": 0.5, "out_dir": str(tmp_path / "again")}), volumes=volumes)
