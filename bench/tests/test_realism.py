"""bench.realism: a tiny run writes its report section, CSV and figure."""

import csv
import math
import warnings

import pytest
import torch

from bench import realism
from bench.xray_cases import DEFAULT_CT, DEFAULT_LABELS


def test_a_tiny_run_writes_the_report_csv_and_figure(tmp_path):
    if not (DEFAULT_CT.is_file() and DEFAULT_LABELS.is_file()):
        pytest.skip("the real CT is not in ../shared/data/pelvis-ct/")
    out = tmp_path / "realism.md"
    argv = ["--device", "cpu", "--cases", "2", "--detector", "16", "--shape", "24", "--step", "6", "--levels",
            "noisy", "--ranges", "gao", "--starts", "near", "patient", "--batch", "2", "--out", str(out)]
    assert realism.main(argv) == 0
    text = out.read_text()
    assert text.startswith(f"# {realism.TITLE}\n") and "patient start, gao range: rows left out" in text
    with open(tmp_path / "realism_gao_near_patient_noisy.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {(r["start"], r["estimator"]) for r in rows} == {
        (s, e) for s in ("near",) for e in ("start only", "paper", "default")}
    assert all(r["cases"] == "2" and 0 <= float(r["success"]) <= 1 for r in rows)
    assert all(0 <= int(r["covered_cases"]) <= 2 for r in rows) and "views under 20 % clear" in text
    assert (tmp_path / "realism_gao_near_patient_noisy.png").stat().st_size > 1000


def test_the_refine_and_best_of_estimators_run_only_when_named(tmp_path):
    if not (DEFAULT_CT.is_file() and DEFAULT_LABELS.is_file()):
        pytest.skip("the real CT is not in ../shared/data/pelvis-ct/")
    assert not {"refine", "best-of"} & set(realism.parse_args([]).estimators)
    out = tmp_path / "realism.md"
    argv = ["--device", "cpu", "--cases", "2", "--detector", "16", "--shape", "24", "--step", "6", "--levels",
            "full", "--ranges", "gao", "--starts", "near", "--estimators", "refine", "best-of", "--batch", "2", "--out", str(out)]
    assert realism.main(argv) == 0
    with open(tmp_path / "realism_gao_near_full.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["estimator"] for r in rows} == {"start only", "refine", "best-of"}


def test_success_is_split_by_how_much_of_the_view_the_ct_covers():
    mtre = torch.tensor([1.0, 30.0, 2.0, 3.0, 40.0])
    covered = torch.tensor([True, True, False, False, False])
    assert realism.split_by_view(mtre, covered) == {"covered_cases": 2, "success_covered": 0.5,
                                                    "success_other": pytest.approx(2 / 3)}
    none = realism.split_by_view(mtre, torch.zeros(5, dtype=torch.bool))
    assert none["covered_cases"] == 0 and math.isnan(none["success_covered"]) and none["success_other"] == pytest.approx(0.6)
    assert realism.percent(float("nan")) == "-" and realism.percent(0.5) == "50.0 %"


def test_a_bad_patient_checkpoint_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        realism.parse_args(["--patient-checkpoint", f"sideways={tmp_path / 'x.safetensors'}"])
    assert "unknown pose range 'sideways'" in capsys.readouterr().err


def test_estimator_choice_takes_ablations_ranges_and_truth_starts():
    from bench import estimator_choice

    a = estimator_choice.parse_args(["--range", "extended", "--levels", "full", "full-no-scatter", "--starts", "truth"])
    assert a.range == "extended" and a.starts == ["truth"]
    ablated = estimator_choice.level_options("full-no-scatter")
    full = estimator_choice.level_options("full")
    assert "spr" not in ablated and full["spr"] > 0 and {k: v for k, v in full.items() if k not in ("spr", "scatter_mm")} == ablated
    with pytest.raises(SystemExit):
        estimator_choice.parse_args(["--levels", "full-no-everything"])


def _tiny_patient_checkpoint(folder, *extra):
    from bench import patient_initializer

    assert patient_initializer.main([
        "--ct", str(DEFAULT_CT), *extra, "--ranges", "gao", "--inits", "cohort", "--shape", "24", "--detector", "16",
        "--step", "6", "--time-budget", "2", "--batch-size", "4", "--val-samples", "4", "--val-every", "2",
        "--level-samples", "2", "--device", "cpu", "--checkpoint-dir", str(folder),
        "--out", str(folder.parent / f"{folder.name}.md")]) == 0
    return next(folder.glob("initializer-1-gao-ct*.safetensors"))


def test_patient_rows_come_from_the_checkpoint_and_say_how_it_was_trained(tmp_path, capsys):
    if not (DEFAULT_CT.is_file() and DEFAULT_LABELS.is_file()):
        pytest.skip("the real CT is not in ../shared/data/pelvis-ct/")
    checkpoint = _tiny_patient_checkpoint(tmp_path / "patient", "--ct-labels", str(DEFAULT_LABELS))
    assert "on the 24^3 grid of its pelvis labels" in (tmp_path / "patient.md").read_text()
    out = tmp_path / "realism.md"
    argv = ["--device", "cpu", "--cases", "2", "--detector", "16", "--shape", "24", "--step", "6", "--levels",
            "full", "--ranges", "gao", "--starts", "patient", "--estimators", "default", "--batch", "2",
            "--patient-checkpoint", f"gao={checkpoint}", "--out", str(out)]
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the checkpoint is the bench volume's: no mismatch warning
        assert realism.main(argv) == 0
    text = out.read_text()
    assert f"patient start, gao range: `{checkpoint.name}` (`init_net.fit`, variant 1, from cohort)" in text
    with open(tmp_path / "realism_gao_patient_full.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {(r["start"], r["estimator"]) for r in rows} == {("patient", "start only"), ("patient", "default")}

    # Trained on the CT's own grid, its poses are in another frame: refused before any registration.
    other = _tiny_patient_checkpoint(tmp_path / "own-grid")
    argv[argv.index(f"gao={checkpoint}")] = f"gao={other}"
    with pytest.raises(SystemExit, match="was not trained for this bench's volume"):
        realism.main(argv)
