"""Checkpoints (warpdrr.checkpoint, init_net.Initializer.load, warpdrr.learned.load_model): edited,
corrupt or non-finite files never load silently; shipped files carry their SHA-256; writes are
checked and atomic and never go into the package."""

import json
import os
import shutil
import warnings

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import init_net
import warpdrr.checkpoint as ckpt
from init_net import Initializer
from warpdrr import Geometry
from warpdrr.learned import CHECKPOINT_DIR as LEARNED_DIR
from warpdrr.learned import build_model, load_model, save_model

SHIPPED = sorted(init_net.CHECKPOINT_DIR.glob("*.safetensors")) + sorted(LEARNED_DIR.glob("*.safetensors"))
INIT = init_net.CHECKPOINT_DIR / "initializer-1-gao.safetensors"
MICCAI = LEARNED_DIR / "miccai.safetensors"
TMI = LEARNED_DIR / "tmi.safetensors"


def _rewrite(src, dst, edit=None, edit_tensors=None, keep_digest=False):
    """Copy a checkpoint with its header metadata (and tensors) edited, as a user with a script would.

    ``keep_digest``: leave the writer's digest in the header (a careless edit); otherwise the copy
    has none, like a file from before digests (so only the value checks can catch the edit).
    """
    with safe_open(str(src), framework="pt") as f:
        header = f.metadata()
    meta = json.loads(header[ckpt.METADATA_KEY])
    tensors = load_file(str(src))
    if edit is not None:
        edit(meta)
    if edit_tensors is not None:
        edit_tensors(tensors)
    new = {ckpt.METADATA_KEY: json.dumps(meta, sort_keys=True)}
    if keep_digest and ckpt.DIGEST_KEY in header:
        new[ckpt.DIGEST_KEY] = header[ckpt.DIGEST_KEY]
    save_file(tensors, str(dst), metadata=new)
    return dst


def _quiet_load(load, path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return load(path)


@pytest.fixture
def shipped_dir(tmp_path, monkeypatch):
    """A folder that counts as inside the installed package (where shipped checkpoints live)."""
    folder = tmp_path / "package"
    folder.mkdir()
    monkeypatch.setattr(ckpt, "package_folders", lambda: [folder])
    return folder


# ----------------------------------------------------------------------------------- SHA-256
def test_every_shipped_checkpoint_records_its_sha256_and_loads_cleanly():
    assert len(SHIPPED) == 4
    for path in SHIPPED:
        recorded = json.loads(ckpt.sidecar_path(path).read_text())["sha256"]
        assert recorded == ckpt.sha256_file(path), path
        assert ckpt.is_shipped(path)
    _quiet_load(Initializer.load, INIT)
    for path in (MICCAI, TMI):
        _quiet_load(load_model, path)


def test_an_edited_shipped_checkpoint_is_refused(shipped_dir):
    copy = shipped_dir / INIT.name
    shutil.copy(INIT, copy)
    shutil.copy(ckpt.sidecar_path(INIT), ckpt.sidecar_path(copy))
    _quiet_load(Initializer.load, copy)  # the untouched copy is fine
    # Geometry 128 -> 64 px changes every prediction and nothing else in the file says so.
    edited = _rewrite(INIT, shipped_dir / "edited.safetensors",
                      edit=lambda m: m["geometry"].update(height=64, width=64))
    shutil.copy(ckpt.sidecar_path(INIT), ckpt.sidecar_path(edited))
    with pytest.raises(ValueError, match=r"shipped checkpoint .*SHA-256 .* differs"):
        Initializer.load(edited)
    # A shipped file whose .json was lost (or never had a SHA-256) is refused too.
    ckpt.sidecar_path(edited).unlink()
    with pytest.raises(ValueError, match="no SHA-256 recorded"):
        Initializer.load(edited)
    ckpt.sidecar_path(edited).write_text(json.dumps({"format": ckpt.FORMAT_TAG}))
    with pytest.raises(ValueError, match="no SHA-256 recorded"):
        Initializer.load(edited)
    # The learned similarities are checked the same way.
    tmi = _rewrite(TMI, shipped_dir / "tmi.safetensors", edit=lambda m: m.update(note="edited"))
    shutil.copy(ckpt.sidecar_path(TMI), ckpt.sidecar_path(tmi))
    with pytest.raises(ValueError, match="SHA-256"):
        load_model(tmi)


def test_an_edited_or_corrupt_user_checkpoint_is_refused(tmp_path):
    # With the .json copy beside it: the file's SHA-256 no longer matches.
    user = _rewrite(INIT, tmp_path / "mine.safetensors", edit=lambda m: m["geometry"].update(height=64, width=64))
    shutil.copy(ckpt.sidecar_path(INIT), ckpt.sidecar_path(user))
    with pytest.raises(ValueError, match="SHA-256 .* differs.*corrupt or was edited"):
        Initializer.load(user)
    # Alone, without its .json: the digest the writer put in the header catches the edit.
    geo = Geometry.paper(step=4.0).with_detector(32)
    own = Initializer("1", geo).save(tmp_path / "own.safetensors", storage="fp16")
    _quiet_load(Initializer.load, own)
    alone = _rewrite(own, tmp_path / "alone.safetensors", keep_digest=True,
                     edit=lambda m: m["geometry"].update(height=16, width=16))
    with pytest.raises(ValueError, match="changed after it was written"):
        Initializer.load(alone)
    flipped = _rewrite(own, tmp_path / "flipped.safetensors", keep_digest=True,
                       edit_tensors=lambda t: t["net.fc.bias"].add_(1e-3))
    with pytest.raises(ValueError, match="changed after it was written"):
        Initializer.load(flipped)


# ----------------------------------------------------------------------------- metadata values
@pytest.mark.parametrize(
    "edit, message",
    [
        # "gao" -> "extended" rescales the head by 45/20 deg and 50/30 mm: it must agree with the half-widths.
        (lambda m: m.update(pose_range="extended"), "pose_range_half_widths"),
        (lambda m: m.update(pose_range="wide"), r"'pose_range' must be one of"),
        (lambda m: m["normalization"].update(eight_bit="false"), r"'normalization.eight_bit' must be true or false"),
        (lambda m: m["normalization"].update(eight_bit=0), "true or false"),
        (lambda m: m.pop("normalization"), "'normalization.eight_bit' is missing"),
        (lambda m: m.update(variant="3"), r"'variant' must be one of"),
        (lambda m: m.update(variant=1), "'variant' must be a string"),
        (lambda m: m.update(input_channels=3), "'input_channels' must be one of"),
        (lambda m: m["geometry"].update(height=0), "'geometry' is not a valid C-arm geometry"),
        (lambda m: m["geometry"].update(pixel_size=-2.176), "'geometry' is not a valid C-arm geometry"),
        (lambda m: m["geometry"].update(height="128"), "'geometry' is not a valid C-arm geometry"),
        (lambda m: m["geometry"].pop("sdd"), "'geometry' is not a valid C-arm geometry"),
        (lambda m: m.update(geometry=None), "'geometry' is null"),
        (lambda m: m["storage"].update(format="int4"), r"'storage.format' must be one of"),
        (lambda m: m["storage"].update(format="fp32"), "metadata says 'fp32' storage but the tensors are stored as int8"),
    ],
)
def test_edited_initializer_metadata_is_refused(tmp_path, edit, message):
    path = _rewrite(INIT, tmp_path / "edited.safetensors", edit=edit)  # a user's file, no .json, no digest
    with pytest.raises(ValueError, match=message):
        Initializer.load(path)


@pytest.mark.parametrize(
    "source, edit, message",
    [
        (MICCAI, lambda m: m["projection_geometry"].update(height=32, width=32), "does not show the field of view"),
        (MICCAI, lambda m: m["target_geometry"].update(pixel_size=1.0), "does not show the field of view"),
        (MICCAI, lambda m: m["projection_geometry"].update(sid=2000.0), "not a valid C-arm geometry"),
        (MICCAI, lambda m: m["gradient_scale"].update(rot_per_rad=-0.3), "'gradient_scale.rot_per_rad' must be positive"),
        (MICCAI, lambda m: m["gradient_scale"].update(trans_per_mm="0.01"), "must be a finite number"),
        (MICCAI, lambda m: m.update(pose_range="huge"), r"'pose_range' must be one of"),
        (MICCAI, lambda m: m.update(method="prost"), "holds a 'prost' similarity|'method' must be one of"),
        (MICCAI, lambda m: m.update(model_config=[3]), "'model_config' must be an object"),
        (TMI, lambda m: m["model_config"].update(image_size=[32, 32]), "image_size' is \\[32, 32\\] but the projection is 64 x 64"),
    ],
)
def test_edited_learned_metadata_is_refused(tmp_path, source, edit, message):
    path = _rewrite(source, tmp_path / "edited.safetensors", edit=edit)
    with pytest.raises(ValueError, match=message):
        load_model(path)


# ------------------------------------------------------------------------------------- tensors
def _poison_weight(t):
    name = next(k for k, v in t.items() if v.is_floating_point() and not k.endswith(":scale"))
    t[name].view(-1)[0] = float("nan")


def _poison_scale(t):
    name = next(k for k in t if k.endswith(":scale"))
    t[name][0] = float("nan")


def _zero_scale(t):
    name = next(k for k in t if k.endswith(":scale"))
    t[name][0] = 0.0


@pytest.mark.parametrize(
    "source, poison, message",
    [
        (INIT, _poison_weight, "NaN or infinite"),
        (INIT, _poison_scale, r":scale' holds 1 NaN or infinite"),
        (INIT, _zero_scale, "int8 scales .* must be positive"),
        (MICCAI, _poison_weight, "NaN or infinite"),
        (TMI, lambda t: t["pos"].view(-1)[5:7].fill_(float("inf")), "'pos' holds 2 NaN or infinite"),
    ],
)
def test_non_finite_tensors_are_refused(tmp_path, source, poison, message):
    path = _rewrite(source, tmp_path / "poisoned.safetensors", edit_tensors=poison)
    load = Initializer.load if source == INIT else load_model
    with pytest.raises(ValueError, match=message):
        load(path)


# -------------------------------------------------------------------------------------- writing
def test_writes_are_checked_atomic_0644_and_never_into_the_package(tmp_path):
    model = build_model("miccai", {"channels": 2, "width3d": 2, "width2d": 4, "embed_channels": 4})
    meta = {"projection_geometry": Geometry.paper().with_detector(16).to_dict()}
    old_umask = os.umask(0o077)  # a restrictive umask must not leave the file private
    try:
        path = save_model(model, tmp_path / "m.safetensors", meta, storage="fp16")
    finally:
        os.umask(old_umask)
    assert (path.stat().st_mode & 0o777) == 0o644 and (ckpt.sidecar_path(path).stat().st_mode & 0o777) == 0o644
    sidecar = json.loads(ckpt.sidecar_path(path).read_text())
    assert sidecar["sha256"] == ckpt.sha256_file(path) and sidecar["method"] == "miccai"
    with safe_open(str(path), framework="pt") as f:
        assert ckpt.DIGEST_KEY in f.metadata()
    _quiet_load(load_model, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]  # no temporary left
    # An existing file is kept unless overwrite=True.
    before = path.read_bytes()
    with pytest.raises(ValueError, match="already exists"):
        save_model(model, path, meta)
    assert path.read_bytes() == before
    save_model(model, path, meta, storage="fp32", overwrite=True)
    assert _quiet_load(load_model, path)[1]["storage"]["format"] == "fp32"
    # Never into the package: not over a shipped file, not beside one.
    for target in (MICCAI, LEARNED_DIR / "never-written.safetensors", init_net.CHECKPOINT_DIR / "x.safetensors"):
        existed = target.exists()
        try:
            with pytest.raises(ValueError, match="inside the installed package"):
                save_model(model, target, meta, overwrite=True)
            with pytest.raises(ValueError, match="inside the installed package"):
                Initializer("1", Geometry.paper().with_detector(16)).save(target)
        finally:
            if not existed:  # had the check failed, take the stray file out of the package again
                target.unlink(missing_ok=True)
                ckpt.sidecar_path(target).unlink(missing_ok=True)
    assert ckpt.sha256_file(MICCAI) == json.loads(ckpt.sidecar_path(MICCAI).read_text())["sha256"]
    # Bad content is refused before anything is written.
    with pytest.raises(ValueError, match=r"must end in \.safetensors"):
        ckpt.write_checkpoint(tmp_path / "m.pt", {"w": torch.zeros(2)}, {"format": ckpt.FORMAT_TAG})
    with pytest.raises(ValueError, match="not written: tensor 'w' holds 1 NaN"):
        ckpt.write_checkpoint(tmp_path / "nan.safetensors", {"w": torch.tensor([0.0, float("nan")])}, {})
    assert not (tmp_path / "nan.safetensors").exists() and not (tmp_path / "nan.json").exists()
