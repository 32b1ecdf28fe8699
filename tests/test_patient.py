"""init_net.patient: the patient-specific initializer (``init_net.fit``, ``init-net train --ct``).

Small on purpose (CPU, about a minute): a 32^3 CT written as NIfTI from the soft-tissue phantom of a
test subject, a 32 x 32 detector with 4 mm ray steps, a few steps of 16 simulated X-rays.
"""

import hashlib
import warnings
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch

import init_net
import init_net.patient as patient
from init_net import Initializer
from init_net.cli import main as cli_main
from warpdrr import Geometry, load_ct, pelvis_phantom, sample_poses, simulate_xray
from warpdrr.simulate import REALISM_LEVELS

GEO = Geometry.paper(step=4.0).with_detector(32)
SMALL = ["--shape", "32", "--detector", "32", "--step", "4", "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def ct_files(tmp_path_factory):
    """A small CT (int16 HU, 8 mm voxels) and a label map on its grid: 1 bone, 2 soft tissue."""
    folder = tmp_path_factory.mktemp("ct")
    hu = pelvis_phantom(20, shape=32, soft_tissue=True).hu.numpy()
    affine = np.diag([8.0, 8.0, 8.0, 1.0])
    nib.save(nib.Nifti1Image(np.round(hu).astype(np.int16), affine), folder / "ct.nii.gz")
    labels = np.where(hu > 150, 1, np.where(hu > -500, 2, 0)).astype(np.uint8)
    nib.save(nib.Nifti1Image(labels, affine), folder / "seg.nii.gz")
    return folder / "ct.nii.gz", folder / "seg.nii.gz"


@pytest.fixture(scope="module")
def volume(ct_files):
    return load_ct(ct_files[0], shape=32)


@pytest.fixture(scope="module")
def trained(ct_files, volume, tmp_path_factory):
    """12 steps fine-tuning the shipped cohort checkpoint (the default start), validated every 6."""
    out = tmp_path_factory.mktemp("patient")
    record = init_net.ct_record(volume, ct_files[0], load_options={"shape": 32})
    torch.manual_seed(0)
    net = init_net.fit(
        volume, ct=record, variant="1", pose_range="gao", geometry=GEO.to_dict(), time_budget=None, steps=12,
        batch_size=16, val_samples=24, val_every=6, level_samples=4, lr=1e-4, device="cpu", out_dir=str(out),
        progress=False, git_commit="test-commit",
    )
    return net


def test_training_lowers_the_validation_error(trained):
    m = trained.metadata
    assert m["kind"] == "patient" and m["init"] == "cohort" and m["init_file"] == "initializer-1-gao.safetensors"
    assert [h[0] for h in m["history"]] == [0, 6, 12] and m["steps"] == 12 and m["samples_seen"] == 192
    untrained, best = m["untrained_val"]["loss"], m["val_loss"]
    # The weights kept are the best validated ones, and they must be clearly better than the start:
    # a run whose steps change nothing (or make it worse) keeps step 0 and fails here.
    assert m["best_step"] > 0 and best < 0.8 * untrained, (untrained, best, m["history"])
    assert sorted(m["errors_by_level"]) == sorted(REALISM_LEVELS)
    assert m["storage"]["format"] == "fp16" and m["storage"]["bound_met"]
    assert trained.saved_path.name == patient.patient_checkpoint_name("1", "gao", m["ct"]["volume_sha256"])


def test_checkpoint_records_the_ct_and_predict_warns_for_another(trained, ct_files, volume):
    ct = Initializer.load(trained.saved_path).metadata["ct"]
    assert ct["sha256"] == hashlib.sha256(ct_files[0].read_bytes()).hexdigest() and ct["file"] == "ct.nii.gz"
    assert ct["shape"] == [32, 32, 32] and ct["labels"] is None and ct["load_options"] == {"shape": 32}
    assert ct["volume_sha256"] == init_net.volume_fingerprint(volume)

    net = Initializer.load(trained.saved_path)
    xray = simulate_xray(volume, sample_poses(2, "gao", torch.Generator().manual_seed(1)), GEO,
                         **REALISM_LEVELS["full"], seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert net.predict(xray, volume=volume).shape == (2, 6)  # its own CT: no warning
    other = load_ct(ct_files[0], shape=30)  # the same file loaded otherwise is another volume
    with pytest.warns(UserWarning, match="trained for the CT ct.nii.gz"):
        net.predict(xray, volume=other)


def test_training_on_from_a_checkpoint_draws_new_images_for_the_same_validation(trained, volume, tmp_path, monkeypatch):
    drawn = {}

    def record(init):
        def simulate(vol, poses, *args, **kwargs):
            drawn.setdefault(init, []).append(poses.clone())
            return real(vol, poses, *args, **kwargs)
        return simulate

    real = patient.simulate_examples
    for init in ("cohort", str(trained.saved_path)):
        monkeypatch.setattr(patient, "simulate_examples", record(init))
        init_net.fit(volume, variant="1", pose_range="gao", geometry=GEO.to_dict(), init=init, time_budget=None,
                     steps=1, batch_size=4, val_samples=4, val_every=1, level_samples=0, device="cpu",
                     out_dir=str(tmp_path / Path(init).stem), progress=False)
    (val_cohort, train_cohort, *_), (val_file, train_file, *_) = drawn["cohort"], drawn[str(trained.saved_path)]
    assert torch.equal(val_cohort, val_file)  # both runs are scored on the same held-out poses
    assert not torch.allclose(train_cohort, train_file)  # but the run from the file sees new images


@pytest.mark.parametrize("variant, init, storage", [("2pe", "cohort", "int8"), ("2peac", "scratch", "fp16")])
def test_every_variant_trains_from_the_cli(variant, init, storage, ct_files, tmp_path, capsys):
    ct, seg = ct_files
    code = cli_main(["train", "--ct", str(ct), "--labels", str(seg), "--keep", "1", "--variant", variant,
                     "--range", "extended", "--init", init, "--time-budget", "120", "--steps", "2", "--storage", storage,
                     "--batch-size", "4", "--val-samples", "4", "--level-samples", "0", "--out", str(tmp_path), *SMALL])
    assert code == 0
    printed = capsys.readouterr().out
    assert "validation RMSE" in printed and "(at the start:" in printed
    (path,) = tmp_path.glob("initializer-*.safetensors")
    m = Initializer.load(path).metadata
    assert m["variant"] == variant and m["pose_range"] == "extended" and m["init"] == init and m["steps"] == 2
    # int8: the last step trained with int8-rounded weights, so the stored file predicts what it did.
    assert m["storage"]["format"] == storage and m["storage"]["bound_met"]
    assert m["storage"]["quantization_aware_steps"] == (1 if storage == "int8" else 0)
    assert m["ct"]["labels"]["keep"] == [1] and m["ct"]["labels"]["sha256"] == hashlib.sha256(seg.read_bytes()).hexdigest()


def run_cli(args) -> int:
    """init-net's exit status, also where argparse exits (a bad value of a typed option)."""
    try:
        return cli_main(args)
    except SystemExit as exc:
        return exc.code


@pytest.fixture
def no_training(monkeypatch):
    """Any simulated image (the validation set comes first) fails the test: bad input must be
    refused before any image is simulated."""
    def refuse(*args, **kwargs):
        raise AssertionError("training started")

    monkeypatch.setattr(patient, "simulate_examples", refuse)


def test_bad_cli_input_is_one_line_and_status_2_before_training(ct_files, tmp_path, capsys, no_training):
    ct, seg = ct_files
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(b"not a CT")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    out = ["--out", str(tmp_path / "out")]
    cases = {
        "--ct": ["--ct", str(junk), "--time-budget", "5", *out],
        "--labels/--keep": ["--ct", str(ct), "--labels", str(seg), "--keep", "7", "--time-budget", "5", *out],
        "--time-budget": ["--ct", str(ct), "--time-budget", "0", *out],
        "is a file": ["--ct", str(ct), "--time-budget", "5", "--out", str(a_file)],
    }
    for needle, args in cases.items():
        assert run_cli(["train", *args, *SMALL]) == 2, needle
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("init-net train: error:") and needle in err, err
    assert run_cli(["train", "--ct", str(ct), "--time-budget", "-1", *out]) == 2
    assert "--time-budget" in capsys.readouterr().err


def test_bad_python_input_is_refused_before_training(volume, tmp_path, no_training):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    small = dict(geometry=GEO.to_dict(), device="cpu", progress=False)
    with pytest.raises(ValueError, match="time_budget must be a positive number"):
        init_net.fit(volume, time_budget=0, out_dir=str(tmp_path), **small)
    with pytest.raises(ValueError, match="is a file, not a folder"):
        init_net.fit(volume, time_budget=5, out_dir=str(a_file), **small)
    with pytest.raises(ValueError, match="no HU grid"):
        init_net.fit(type(volume)(volume.values, volume.spacing), time_budget=5, out_dir=str(tmp_path), **small)
    with pytest.raises(ValueError, match="does not describe this volume"):
        init_net.fit(volume, ct={"volume_sha256": "0" * 64}, time_budget=5, out_dir=str(tmp_path), **small)
    with pytest.raises(ValueError, match="device 'tpu' is not a device"):
        init_net.fit(volume, time_budget=5, out_dir=str(tmp_path), **{**small, "device": "tpu"})
    with pytest.raises(TypeError, match="geometry must be a warpdrr.Geometry or its to_dict"):
        init_net.fit(volume, time_budget=5, out_dir=str(tmp_path), **{**small, "geometry": "paper"})
    # A Geometry itself is taken as its fields.
    assert init_net.patient.PatientConfig(geometry=GEO).geometry == GEO.to_dict()


def test_demo_patient_trains_then_registers_an_xray_like_image(tmp_path, capsys):
    from warpdrr.cli import main as warpdrr_main

    args = ["demo", "--patient", "--shape", "32", "--detector", "32", "--step", "4", "--train-budget", "4",
            "--seed", "3", "--max-iters", "3", "--trace", "none", "--device", "cpu"]
    assert warpdrr_main([*args, "--patient-out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "target: realism 'full'" in out and "trained " in out and "patient start ->" in out and "zero start ->" in out
    assert len(list(tmp_path.glob("initializer-1-gao-ct*.safetensors"))) == 1
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert warpdrr_main([*args, "--patient-out", str(a_file)]) == 2
    assert "--patient-out" in capsys.readouterr().err
