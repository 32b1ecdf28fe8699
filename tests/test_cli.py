"""The warpdrr command: render, register, demo and its one-line errors (small sizes, in-process)."""

import numpy as np
import pytest
from PIL import Image

from warpdrr.cli import format_table, main

SMALL = ["--phantom", "21", "--shape", "32", "--step", "2"]


def test_render_npy_and_png(tmp_path, capsys):
    npy, png = tmp_path / "a.npy", tmp_path / "a.png"
    assert main(["render", *SMALL, "--detector", "24", "--pose", "5", "0", "0", "0", "0", "10", "--out", str(npy)]) == 0
    image = np.load(npy)
    assert image.shape == (24, 24) and image.dtype == np.float32 and image.max() > 0
    assert main(["render", *SMALL, "--detector", "24", "--pose", "5", "0", "0", "0", "0", "10", "--out", str(png)]) == 0
    with Image.open(png) as im:
        assert im.size == (24, 24) and im.mode == "L"
    assert "wrote" in capsys.readouterr().out


def test_register_from_png_prints_pose_and_iterations(tmp_path, capsys):
    png = tmp_path / "t.png"
    assert main(["render", *SMALL, "--detector", "24", "--pose", "3", "0", "0", "4", "0", "0", "--out", str(png)]) == 0
    rrd = tmp_path / "run.rrd"
    code = main(["register", *SMALL, "--target", str(png), "--init", "0", "0", "0", "0", "0", "0",
                 "--truth", "3", "0", "0", "4", "0", "0", "--trace", str(rrd), "--max-iters", "15"])
    out = capsys.readouterr().out
    assert code == 0
    assert "final pose" in out and "iterations:" in out and "final loss" in out and "mTRE" in out
    assert rrd.exists() and f"rerun {rrd}" in out


def test_demo_writes_a_trace_and_says_how_to_open_it(tmp_path, capsys):
    rrd = tmp_path / "demo.rrd"
    code = main(["demo", "--shape", "32", "--detector", "24", "--step", "2", "--max-iters", "15", "--seed", "3",
                 "--trace", str(rrd)])
    out = capsys.readouterr().out
    assert code == 0
    assert "true pose" in out and "zero" in out and "mTRE" in out
    assert rrd.exists() and f"rerun {rrd}" in out


@pytest.mark.parametrize(
    "argv, code, message",
    [
        (["render", "--phantom", "1", "--pose", "1", "2", "3", "--out", "x.png"], 2, "expected 6 arguments"),
        (["render", "--pose", *["0"] * 6, "--out", "x.png"], 2, "one of the arguments --ct --phantom is required"),
        (["render", "--phantom", "1", "--pose", *["0"] * 6, "--out", "x.jpg"], 1, "must end in .png or .npy"),
        (["render", "--ct", "/no/such.nii.gz", "--pose", *["0"] * 6, "--out", "x.npy"], 1, "CT not found"),
        (["register", "--phantom", "1", "--target", "/no/such.png"], 1, "target image not found"),
        (["render", "--phantom", "-1", "--shape", "16", "--pose", *["0"] * 6, "--out", "PLACEHOLDER"], 1, "subject"),
        (["demo", "--subject", "3"], 1, "test phantom"),
        (["demo", "--max-iters", "0"], 1, "--max-iters"),
        (["frobnicate"], 2, "invalid choice"),
    ],
)
def test_bad_arguments_give_one_line_and_nonzero_exit(argv, code, message, tmp_path, capsys):
    argv = [str(tmp_path / "o.npy") if a == "PLACEHOLDER" else a for a in argv]
    if code == 2:
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2
    else:
        assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1, err


def test_register_rejects_a_target_of_the_wrong_size(tmp_path, capsys):
    path = tmp_path / "t.npy"
    np.save(path, np.zeros((10, 12), dtype=np.float32))
    assert main(["register", *SMALL, "--target", str(path), "--detector", "24"]) == 1
    assert "10 x 12 pixels" in capsys.readouterr().err


def test_format_table_has_one_row_per_start():
    rows = [("zero", dict(iterations=12, converged=True, final_loss=0.01, rot_rmse=1.0, trans_rmse=2.0, geodesic_deg=1.5, mtre=3.0, start_mtre=30.0)),
            ("learned", dict(iterations=5, converged=False, final_loss=0.02))]
    table = format_table(rows).splitlines()
    assert len(table) == 4 and table[2].startswith("zero") and table[3].startswith("learned")
    assert "start mTRE" in table[0] and table[2].rstrip().endswith("30.00")
