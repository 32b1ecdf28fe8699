"""The warpdrr command: render, register, demo; its JSON result and its one-line errors (exit 2)."""

from __future__ import annotations

import argparse
import json
import stat
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import warpdrr
from warpdrr.cli import EXIT_BAD_ARGUMENT, EXIT_NOT_CREDIBLE, build_parser, format_table, main
from warpdrr.register import DEFAULT_METHOD, masks
from warpdrr.register.masks import cut_faces

from dicom_files import write_xray

SMALL = ["--phantom", "21", "--shape", "32", "--step", "2"]
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"
CT = DATA / "example_ct.nii.gz"
SEG = DATA / "example_seg_fast_force_split.nii.gz"
needs_ct = pytest.mark.skipif(not CT.exists(), reason=f"real CT not found at {DATA}")


def _png_target(tmp_path, pose=("3", "0", "0", "4", "0", "0")):
    png = tmp_path / "t.png"
    assert main(["render", *SMALL, "--detector", "24", "--pose", *pose, "--out", str(png)]) == 0
    return png


def test_render_npy_and_png_written_whole_and_never_over_an_existing_file(tmp_path, capsys):
    npy, png = tmp_path / "a.npy", tmp_path / "a.png"
    assert main(["render", *SMALL, "--detector", "24", "--pose", "5", "0", "0", "0", "0", "10", "--out", str(npy)]) == 0
    image = np.load(npy)
    assert image.shape == (24, 24) and image.dtype == np.float32 and image.max() > 0
    assert main(["render", *SMALL, "--detector", "24", "--pose", "5", "0", "0", "0", "0", "10", "--out", str(png)]) == 0
    with Image.open(png) as im:
        assert im.size == (24, 24) and im.mode == "L"
    assert stat.S_IMODE(png.stat().st_mode) == 0o644
    assert "wrote" in capsys.readouterr().out
    before = npy.read_bytes()
    assert main(["render", *SMALL, "--detector", "24", "--pose", *["0"] * 6, "--out", str(npy)]) == EXIT_BAD_ARGUMENT
    assert "already exists" in capsys.readouterr().err and npy.read_bytes() == before
    assert main(["render", *SMALL, "--detector", "24", "--pose", *["0"] * 6, "--out", str(npy), "--overwrite"]) == 0
    assert npy.read_bytes() != before


@pytest.mark.parametrize("name", sorted(warpdrr.geometry.GEOMETRY_PRESETS))
def test_render_uses_the_named_c_arm_preset(name, tmp_path):
    npy = tmp_path / "a.npy"
    assert main(["render", *SMALL, "--detector", "24", "--geometry", name, "--pose", *["0"] * 6, "--out", str(npy)]) == 0
    geometry = warpdrr.geometry.GEOMETRY_PRESETS[name](step=2.0).with_detector(24)
    expected = warpdrr.render(warpdrr.pelvis_phantom(21, shape=32), torch.zeros(1, 6), geometry)[0]
    torch.testing.assert_close(torch.from_numpy(np.load(npy)), expected)


@pytest.mark.parametrize("command", [("warpdrr", "render"), ("warpdrr", "register"), ("warpdrr", "demo"),
                                     ("init-net", "train"), ("warpdrr-learn", "train")])
def test_every_command_line_offers_the_same_c_arm_presets(command, capsys):
    from init_net.cli import build_parser as init_net_parser
    from warpdrr.learned.cli import build_parser as learn_parser

    parser = {"warpdrr": build_parser, "init-net": init_net_parser, "warpdrr-learn": learn_parser}[command[0]]()
    with pytest.raises(SystemExit):
        parser.parse_args([command[1], "--help"])
    names = ",".join(sorted(warpdrr.geometry.GEOMETRY_PRESETS))
    assert f"--geometry {{{names}}}" in capsys.readouterr().out


def test_register_prints_the_result_and_writes_json(tmp_path, capsys):
    png = _png_target(tmp_path)
    rrd, out = tmp_path / "run.rrd", tmp_path / "result.json"
    code = main(["register", *SMALL, "--target", str(png), "--init", "0", "0", "0", "0", "0", "0",
                 "--truth", "3", "0", "0", "4", "0", "0", "--trace", str(rrd), "--max-iters", "15", "--json", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "final pose" in text and "iterations:" in text and "check: credible" in text and "mTRE" in text
    assert rrd.exists() and f"rerun {rrd}" in text
    result = json.loads(out.read_text())
    assert len(result["pose"]) == 6 and result["iterations"] == 15 and result["credible"] is True
    assert result["method"] == DEFAULT_METHOD  # the CLI's default is the package's
    assert result["final_similarity"] < result["initial_similarity"]
    assert np.array(result["camera_from_world"]).shape == (4, 4)
    # For a phantom the "world" is its volume frame: camera_from_world is the pose's matrix.
    np.testing.assert_allclose(result["camera_from_world"], warpdrr.interchange.pose_to_matrix(
        torch.tensor(result["pose"]))[0].numpy(), atol=1e-6)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    # --xray is the option's name, --target its alias.
    assert main(["register", *SMALL, "--xray", str(png), "--max-iters", "3"]) == 0


def test_register_warns_of_a_view_mostly_beyond_the_ct(tmp_path, capsys, monkeypatch):
    png = _png_target(tmp_path)
    out = tmp_path / "r.json"
    assert main(["register", *SMALL, "--xray", str(png), "--max-iters", "3", "--json", str(out)]) == 0
    clear = json.loads(out.read_text())["clear_fraction"]
    assert "often registered wrongly" not in capsys.readouterr().out
    monkeypatch.setattr(masks, "LOW_CLEAR_FRACTION", clear + 0.01)
    assert main(["register", *SMALL, "--xray", str(png), "--max-iters", "3"]) == 0
    assert f"(under {clear + 0.01:.0%}: such views are often registered wrongly" in capsys.readouterr().out


def test_a_diverging_registration_is_not_credible_and_exits_3(tmp_path, capsys):
    png = _png_target(tmp_path)
    out = tmp_path / "r.json"
    code = main(["register", *SMALL, "--xray", str(png), "--lr-trans", "1e4", "--max-iters", "30", "--json", str(out)])
    assert code == EXIT_NOT_CREDIBLE
    captured = capsys.readouterr()
    assert "NOT credible" in captured.out and "no credible registration" in captured.err
    assert json.loads(out.read_text())["credible"] is False


@needs_ct
def test_a_dicom_dx_simulated_from_the_real_ct_registers_through_the_cli(tmp_path, capsys):
    # A raw ("for processing") DX simulated from the real CT at a known pose (warpdrr.simulate_xray:
    # soft tissue, 1e5 quanta per pixel, 0.5 mm blur), written with pydicom; the CLI reads its
    # geometry from the header and registers from a start 3 deg / 5 mm off.
    volume, world = warpdrr.load_ct(CT, shape=48, return_affine=True)
    geometry = warpdrr.Geometry(sdd=1100.0, sid=750.0, height=40, width=40, pixel_size=3.5, step=2.0)
    truth = torch.tensor([[4.0, -3.0, 6.0, 5.0, -4.0, 10.0]])
    xray = warpdrr.simulate_xray(volume, truth, geometry, energy_kev=70.0, photons=1e5, blur_mm=0.5, seed=0)
    signal = np.round(40000 * np.exp(-xray[0].double().numpy()))
    dx = write_xray(tmp_path / "pelvis.dcm", np.clip(signal, 0, 65535).astype(np.uint16), sdd=1100.0, sid=750.0,
                    pixel=(3.5, 3.5), relationship="LIN", sign=1)
    out = tmp_path / "result.json"
    start = [f"{v:g}" for v in (truth[0] + torch.tensor([3.0, -2.0, 2.0, 5.0, 4.0, -5.0])).tolist()]
    code = main(["register", "--ct", str(CT), "--shape", "48", "--step", "2", "--xray", str(dx), "--init", *start,
                 "--json", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    text = captured.out
    result = json.loads(out.read_text())
    assert result["geometry"]["sdd"] == 1100.0 and result["geometry"]["sid"] == 750.0
    # The CLI registers X-ray files with the package's default estimator, as warpdrr.register does.
    assert result["method"] == DEFAULT_METHOD == "xray"
    assert result["status"] in ("converged", "max_iters") and result["credible"] is True and result["iterations"] > 0
    assert result["final_similarity"] < result["initial_similarity"]
    errors = warpdrr.metrics.pose_errors(torch.tensor([result["pose"]]), truth)
    assert float(errors["rot_rmse"][0]) < 2.0 and float(errors["trans_rmse"][0]) < 3.0, result["pose"]
    # The share of the detector clear of the anatomy beyond the CT's cut faces, at the final pose.
    geometry = warpdrr.Geometry.from_dict(result["geometry"])
    clear = cut_faces(volume).clear_fraction(torch.tensor([result["pose"]]), geometry)
    assert result["clear_fraction"] == pytest.approx(float(clear[0]), abs=0.02) and "clear_note" in result
    assert f"view: {result['clear_fraction']:.0%} of the detector clear" in text and "often registered wrongly" not in text
    # camera_from_world is in the CT file's world: a world point maps as the pose maps its volume point.
    p_vol = np.array([20.0, -10.0, 5.0, 1.0])
    cam = np.array(result["camera_from_world"]) @ (world @ p_vol)
    np.testing.assert_allclose(cam, np.array(result["camera_from_volume"]) @ p_vol, atol=1e-6)


def test_register_from_the_shipped_initializer(tmp_path, capsys):
    npy = tmp_path / "t.npy"
    assert main(["render", "--phantom", "21", "--shape", "32", "--step", "4", "--pose", "5", "-3", "2", "6", "-4", "8",
                 "--out", str(npy)]) == 0  # the paper's 128 x 128 detector, the initializer's
    out = tmp_path / "r.json"
    code = main(["register", "--phantom", "21", "--shape", "32", "--step", "4", "--xray", str(npy),
                 "--initializer", "cohort", "--max-iters", "3", "--json", str(out)])
    assert code in (0, EXIT_NOT_CREDIBLE), capsys.readouterr().err
    result = json.loads(out.read_text())
    assert result["start"] == "initializer" and result["init_pose"] != [0.0] * 6
    # An X-ray of another C-arm cannot use it.
    assert main(["register", "--phantom", "21", "--shape", "32", "--xray", str(npy), "--sdd", "1500",
                 "--initializer", "cohort"]) == EXIT_BAD_ARGUMENT
    assert "trained for sdd 1020" in capsys.readouterr().err


def test_demo_writes_a_trace_and_says_how_to_open_it(tmp_path, capsys):
    rrd = tmp_path / "demo.rrd"
    code = main(["demo", "--shape", "32", "--detector", "24", "--step", "2", "--max-iters", "15", "--seed", "3",
                 "--trace", str(rrd)])
    out = capsys.readouterr().out
    assert code == 0
    assert "true pose" in out and "zero" in out and "mTRE" in out
    assert rrd.exists() and f"rerun {rrd}" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"warpdrr {warpdrr.__version__}"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["render", "--phantom", "1", "--pose", "1", "2", "3", "--out", "x.png"], "expected 6 arguments"),
        (["render", "--pose", *["0"] * 6, "--out", "x.png"], "one of the arguments --ct --phantom is required"),
        (["render", "--phantom", "30", "--pose", *["0"] * 6, "--out", "OUT.npy"], "--phantom: must be an integer in 0..24, got '30'"),
        (["render", "--phantom", "-1", "--pose", *["0"] * 6, "--out", "OUT.npy"], "--phantom: must be an integer in 0..24, got '-1'"),
        (["render", "--phantom", "1", "--pose", "400", "0", "0", "0", "0", "0", "--out", "OUT.npy"], "--pose 400 0 0 0 0 0"),
        (["render", "--phantom", "1", "--pose", "0", "0", "0", "0", "0", "-900", "--out", "OUT.npy"], "tz must lie between"),
        (["render", "--phantom", "1", "--pose", "0", "0", "nan", "0", "0", "0", "--out", "OUT.npy"], "--pose: must be a finite number, got 'nan'"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.jpg"], "must end in .png or .npy"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "/no/such/dir/x.npy"], "does not exist"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--device", "tpu"], "--device 'tpu' is not a device"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--device", "meta"], "--device 'meta': warpdrr runs on cpu or cuda"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--shape", "100000"], "--shape: must be an integer in 8..1024, got '100000'"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--detector", "200000"], "--detector: must be an integer in 3..4096, got '200000'"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--step", "-1"], "--step: must be a positive number, got '-1'"),
        (["render", "--ct", "/no/such.nii.gz", "--pose", *["0"] * 6, "--out", "OUT.npy"], "--ct /no/such.nii.gz: no such"),
        (["render", "--phantom", "1", "--labels", "L.nii.gz", "--pose", *["0"] * 6, "--out", "OUT.npy"], "need --ct"),
        (["register", "--phantom", "1", "--target", "/no/such.png"], "--xray /no/such.png: no such"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--json", "OUT.txt"], "--json"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--trace", "OUT.txt"], "must end in .rrd"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--crop", "1,2"], "--crop"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--init", "0", "0", "0", "0", "0", "2000"], "--init"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--initializer", "/no/such.safetensors"], "--initializer"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--max-iters", "0"], "--max-iters: must be an integer in 1..100000, got '0'"),
        (["register", "--ct", "CT", "--labels", "CT", "--keep", "25x", "--xray", "XRAY"], "--keep 25x"),
        (["register", "--ct", "CT", "--keep", "25", "--xray", "XRAY"], "give --labels too"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--method", "magic"], "invalid choice"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--pixel-size-y", "2"], "--pixel-size-y needs --pixel-size"),
        (["register", "--phantom", "1", "--xray", "TINY"], "a 2 x 2 image; registration needs at least 3 x 3 pixels"),
        (["register", "--phantom", "1", "--xray", "XRAY", "--i0", "5"], "i0 is the unattenuated intensity of a linear"),
        (["render", "--phantom", "1", "--pose", "0", "0", "0", "900", "0", "0", "--out", "OUT.npy"],
         "nothing of the volume projects onto the detector at this pose"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "OUT.npy", "--step", "1e-6"],
         "step = 1e-06 mm is too small for this volume: under 0.01 of its smallest voxel"),
        (["demo", "--subject", "3"], "--subject: must be an integer in 20..24, got '3'"),
        (["demo", "--trace", "demo.txt"], "must end in .rrd"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_values_are_one_line_naming_the_option_with_exit_2(argv, message, tmp_path, capsys):
    xray = tmp_path / "x.npy"
    np.save(xray, np.ones((16, 16), np.float32))
    tiny = tmp_path / "tiny.npy"
    np.save(tiny, np.arange(4, dtype=np.float32).reshape(2, 2))
    ct = tmp_path / "ct.nii.gz"
    ct.write_bytes(b"")
    subs = {"OUT.npy": tmp_path / "o.npy", "OUT.jpg": tmp_path / "o.jpg", "OUT.txt": tmp_path / "o.txt",
            "XRAY": xray, "TINY": tiny, "CT": ct, "L.nii.gz": tmp_path / "l.nii.gz"}
    argv = [str(subs.get(a, a)) for a in argv]
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    assert code == EXIT_BAD_ARGUMENT
    err = capsys.readouterr().err.strip()
    assert message in err, err
    assert len(err.splitlines()) == 1, err


def test_tracebacks_only_with_debug(tmp_path, capsys):
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not an array")
    assert main(["register", *SMALL, "--xray", str(bad)]) == EXIT_BAD_ARGUMENT
    assert "Traceback" not in capsys.readouterr().err
    with pytest.raises(Exception, match="cannot read"):
        main(["register", *SMALL, "--xray", str(bad), "--debug"])


def test_every_option_is_documented_in_help():
    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and action.help != argparse.SUPPRESS, (name, action.option_strings)


def test_format_table_has_one_row_per_start():
    rows = [("zero", dict(iterations=12, converged=True, final_loss=0.01, rot_rmse=1.0, trans_rmse=2.0, geodesic_deg=1.5, mtre=3.0, start_mtre=30.0)),
            ("learned", dict(iterations=5, converged=False, final_loss=0.02))]
    table = format_table(rows).splitlines()
    assert len(table) == 4 and table[2].startswith("zero") and table[3].startswith("learned")
    assert "start mTRE" in table[0] and table[2].rstrip().endswith("30.00")
