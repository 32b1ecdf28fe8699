"""Command lines: every bad value is one line naming the option and the value, exit 2, in
``warpdrr``, ``init-net`` and ``warpdrr-learn`` alike, and the message names the real cause (not a
traceback, exit 1, a hang allocating, or another cause).
"""

from __future__ import annotations

import gzip
import os

import nibabel as nib
import numpy as np
import pytest

from warpdrr.cli import EXIT_BAD_ARGUMENT
from warpdrr.cli import main as warpdrr_main


def _ct(tmp_path, hu=None, affine=None, name="ct.nii.gz"):
    if hu is None:
        hu = np.full((16, 18, 20), -1000.0, np.float32)
        hu[3:13, 3:15, 3:17] = 40.0
        hu[5:9, 6:10, 8:14] = 900.0
    path = tmp_path / name
    nib.save(nib.Nifti1Image(hu, np.diag([2.0, 2.0, 2.0, 1.0]) if affine is None else affine), path)
    return path


def _run(main, argv, capsys):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err.strip()
    return code, err


def _one_line(code, err, *fragments):
    assert code == EXIT_BAD_ARGUMENT, (code, err)
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err, err


# ---------------------------------------------------------------- sizes, before allocating


@pytest.mark.parametrize("argv, fragments", [
    (["train", "--detector", "200000"], ["--detector", "200000", "3..4096"]),
    (["train", "--phantom-shape", "100000"], ["--phantom-shape", "100000", "8..1024"]),
    (["train", "--ct", "CT", "--shape", "100000"], ["--shape", "100000"]),
    (["train", "--detector", "0"], ["--detector", "'0'"]),
])
def test_init_net_refuses_huge_sizes_while_parsing(argv, fragments, tmp_path, capsys):
    from init_net.cli import main

    argv = [_ct(tmp_path) if a == "CT" else a for a in argv]
    _one_line(*_run(main, argv, capsys), *fragments)


@pytest.mark.parametrize("argv, fragments", [
    (["train", "--method", "miccai", "--detector", "200000"], ["--detector", "200000", "3..4096"]),
    (["train", "--method", "miccai", "--target-detector", "200000"], ["--target-detector", "200000"]),
    (["train", "--method", "tmi", "--phantom-shape", "100000"], ["--phantom-shape", "100000"]),
])
def test_warpdrr_learn_refuses_huge_sizes_while_parsing(argv, fragments, capsys):
    from warpdrr.learned.cli import main

    _one_line(*_run(main, argv, capsys), *fragments)


# ---------------------------------------------------------------- the real cause


def test_a_fifo_is_named_a_fifo_by_every_cli(tmp_path, capsys):
    from init_net.cli import main as init_net_main
    from warpdrr.learned.cli import main as learn_main

    fifo = tmp_path / "ct.nii.gz"
    os.mkfifo(fifo)
    _one_line(*_run(init_net_main, ["train", "--ct", fifo], capsys), "--ct", "FIFO")
    _one_line(*_run(init_net_main, ["info", fifo], capsys), "FIFO")
    _one_line(*_run(learn_main, ["info", fifo], capsys), "FIFO")
    _one_line(*_run(warpdrr_main, ["render", "--ct", fifo, "--pose", *"000000", "--out", tmp_path / "o.npy"], capsys),
              "--ct", "FIFO")
    _one_line(*_run(warpdrr_main, ["register", "--phantom", "1", "--xray", fifo], capsys), "--xray", "FIFO")


def test_a_folder_is_not_called_a_missing_file(tmp_path, capsys):
    from init_net.cli import main

    _one_line(*_run(main, ["info", tmp_path], capsys), "is a folder")


@pytest.mark.parametrize("make, fragments", [
    (lambda p: _ct(p, affine=np.diag([3e-4, 3e-4, 3e-4, 1.0])), ["--ct", "0.0003 x 0.0003 x 0.0003 mm", "metres"]),
    (lambda p: _ct(p, hu=np.full((30, 30, 1), 100.0, np.float32)), ["--ct", "1 slice", "at least 2"]),
])
def test_warpdrr_names_tiny_voxels_and_single_slices(make, fragments, tmp_path, capsys):
    ct = make(tmp_path)
    out = tmp_path / "o.npy"
    _one_line(*_run(warpdrr_main, ["render", "--ct", ct, "--shape", "16", "--pose", *"000000", "--out", out], capsys),
              *fragments)
    assert not out.exists()


def test_a_corrupt_gzip_ct_writes_nothing_and_exits_2(tmp_path, capsys):
    plain = _ct(tmp_path, name="ct.nii")
    data = bytearray(gzip.compress(plain.read_bytes(), compresslevel=0, mtime=0))
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    bad = tmp_path / "flipped.nii.gz"
    bad.write_bytes(bytes(data))
    out = tmp_path / "o.npy"
    _one_line(*_run(warpdrr_main, ["render", "--ct", bad, "--shape", "16", "--pose", *"000000", "--out", out], capsys),
              "--ct", "corrupt", "integrity")
    assert not out.exists()


def test_a_step_no_ray_can_sample_names_step(tmp_path, capsys):
    out = tmp_path / "o.npy"
    _one_line(*_run(warpdrr_main, ["render", "--phantom", "1", "--shape", "16", "--step", "1e6", "--pose", *"000000",
                                   "--out", out], capsys), "--step 1e+06", "too large")
    assert not out.exists()


def test_an_xray_with_no_structure_names_xray(tmp_path, capsys):
    flat = tmp_path / "flat.npy"
    np.save(flat, np.full((16, 16), 0.5, np.float32))
    _one_line(*_run(warpdrr_main, ["register", "--phantom", "1", "--shape", "16", "--xray", flat], capsys),
              f"--xray {flat}", "every pixel is 0.5")
    nan = tmp_path / "nan.npy"
    image = np.random.default_rng(0).random((16, 16)).astype(np.float32)
    image[3, 4] = np.nan
    np.save(nan, image)
    _one_line(*_run(warpdrr_main, ["register", "--phantom", "1", "--shape", "16", "--xray", nan], capsys),
              "--xray", "NaN")


@pytest.mark.parametrize("keep", ["true", "2.5", "25x"])
def test_keep_takes_ids_or_names_only_on_the_command_line(keep, tmp_path, capsys):
    ct = _ct(tmp_path)
    labels = np.zeros((16, 18, 20), np.uint8)
    labels[5:9, 6:10, 8:14] = 25
    nib.save(nib.Nifti1Image(labels, np.diag([2.0, 2.0, 2.0, 1.0])), tmp_path / "seg.nii.gz")
    _one_line(*_run(warpdrr_main, ["render", "--ct", ct, "--labels", tmp_path / "seg.nii.gz", "--keep", keep,
                                   "--shape", "16", "--pose", *"000000", "--out", tmp_path / "o.npy"], capsys),
              f"--keep {keep}")


def test_every_option_of_the_training_clis_is_documented_in_help():
    import argparse

    from init_net.cli import build_parser as init_net_parser
    from warpdrr.learned.cli import build_parser as learn_parser

    for parser in (init_net_parser(), learn_parser()):
        subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        for name, sub in subparsers.choices.items():
            for action in sub._actions:
                if not isinstance(action, argparse._HelpAction):
                    assert action.help and action.help != argparse.SUPPRESS, (parser.prog, name, action.option_strings)


# ---------------------------------------------------------------- warpdrr-learn: model and steps, before any work


def _no_phantoms(*args, **kwargs):
    raise RuntimeError("the training data was being made before the options were checked")


LEARN_SMALL = ["train", "--subjects", "0", "--val-subjects", "18", "--phantom-shape", "32", "--target-detector", "32",
               "--detector", "16", "--device", "cpu", "--no-progress"]


@pytest.mark.parametrize("method, extra, fragments", [
    ("miccai", ["--model", '{"channels": -3}'], ["--model", "channels", "-3", "positive integer"]),
    ("miccai", ["--model", '{"channels": 0}'], ["--model", "channels", "got 0"]),
    ("miccai", ["--model", '{"width3d": "8"}'], ["--model", "width3d", "'8'"]),
    ("miccai", ["--model", '{"embed_channels": 2.5}'], ["--model", "embed_channels", "2.5"]),
    ("miccai", ["--model", '{"channels": true}'], ["--model", "channels", "True"]),
    ("miccai", ["--model", '{"colour": 1}'], ["--model", "unknown key 'colour'", "channels"]),
    ("miccai", ["--model", '{"feature_spacing": -1}'], ["--model", "feature_spacing", "-1"]),
    ("tmi", ["--model", '{"depth": 0}'], ["--model", "depth", "got 0"]),
    ("tmi", ["--model", '{"heads": 5}'], ["--model", "heads 5", "dim 64"]),
    ("tmi", ["--model", '{"patch": 7}'], ["--model", "patch size 7", "[16, 16]"]),
    ("tmi", ["--model", '{"image_size": "ab"}'], ["--model", "image_size 'ab'"]),
    ("miccai", ["--step", "1e6"], ["--step 1e+06", "too large"]),
    ("tmi", ["--step", "1e-9"], ["--step 1e-09", "too small"]),
    ("miccai", ["--projection-step", "1e6"], ["--projection-step 1e+06", "too large"]),
])
def test_warpdrr_learn_refuses_bad_models_and_steps_before_any_work(method, extra, fragments, tmp_path, monkeypatch,
                                                                     capsys):
    """`--model '{"channels": -3}'` and `--step 1e6` are refused in one line naming the option, before
    any phantom or validation DRR is made (minutes of work)."""
    import importlib

    from warpdrr.learned.cli import main

    monkeypatch.setattr(importlib.import_module("warpdrr.learned.train"), "cohort", _no_phantoms)
    out = tmp_path / "run"
    code, err = _run(main, [*LEARN_SMALL, "--method", method, "--out", out, *extra], capsys)
    _one_line(code, err, *fragments)
    assert err.startswith("warpdrr-learn train: error: ") and not out.exists()


def test_the_model_constructors_and_the_up_front_check_apply_one_rule():
    """The check the CLI and LearnConfig.check run is the one the constructors run."""
    from warpdrr.learned import MiccaiSimilarity, TmiSimilarity, build_model
    from warpdrr.learned.models import check_model_config
    from warpdrr.learned.train import LearnConfig

    with pytest.raises(ValueError, match="channels must be a positive integer, got -3"):
        MiccaiSimilarity(channels=-3)
    with pytest.raises(ValueError, match="channels must be a positive integer, got -3"):
        check_model_config("miccai", {"channels": -3})
    with pytest.raises(ValueError, match="channels must be a positive integer, got -3"):
        build_model("miccai", {"channels": -3})
    with pytest.raises(ValueError, match="channels must be a positive integer, got -3"):
        LearnConfig(model_config={"channels": -3}).check()
    with pytest.raises(ValueError, match="mlp must be a positive integer, got 0"):
        TmiSimilarity(mlp=0)
    with pytest.raises(ValueError, match=r"image_size \[10, 10\] must be two multiples of the patch size 4"):
        LearnConfig(method="tmi", detector=10, model_config={"patch": 4}).check()
    assert check_model_config("tmi", {"dim": 32})["dim"] == 32
    assert check_model_config("miccai", {})["channels"] == 3
