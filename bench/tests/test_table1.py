"""bench.table1: a CPU smoke run of the paper's experiment at a tiny detector, plus its pieces
(paired tests, case picking, option errors, the transcription of the paper's Table 1)."""

import csv
import gzip
import math
import re
from pathlib import Path

import pytest
import torch

import init_net
import warpdrr
import warpdrr.learned
from warpdrr.metrics import pose_errors
from warpdrr.register import STATUSES
from bench import table1
from bench.table1_figures import pick_cases
from bench.table1_paper import PAPER

DETECTOR, SHAPE, MAX_ITERS, CASES = 16, 32, 15, 5
MICCAI_SHIPPED = (Path(warpdrr.__file__).parent / "learned" / "checkpoints" / "miccai.safetensors").is_file()
PAPER_TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "regression-init-pelvis-registration.tex"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One small run: gao + extended, Original + Proposed,1 + Proposed,2,PE + Proposed,2,PE,AC, with
    untrained checkpoints made here (the test checks the plumbing, not the initializer's accuracy)."""
    ck = tmp_path_factory.mktemp("checkpoints")
    geometry = warpdrr.Geometry.paper().with_detector(DETECTOR)
    for variant in ("1", "2pe"):
        torch.manual_seed(0)
        init_net.Initializer(variant, geometry=geometry, pose_range="gao").save(
            ck / init_net.checkpoint_path(variant, "gao").name)
    # A checkpoint for another detector: must be skipped with a note, not used, not an error.
    init_net.Initializer("1", geometry=geometry.with_detector(24), pose_range="extended").save(
        ck / init_net.checkpoint_path("1", "extended").name)
    out = tmp_path_factory.mktemp("out")
    real_ct = 1 if table1.DEFAULT_CT.is_file() and table1.DEFAULT_CT_LABELS.is_file() else 0
    argv = ["--device", "cpu", "--cases", str(CASES), "--real-ct-cases", str(real_ct), "--detector", str(DETECTOR),
            "--shape", str(SHAPE), "--max-iters", str(MAX_ITERS), "--batch", "4", "--checkpoints", str(ck),
            "--out", str(out), "--estimators", "intensity", "no_such_estimator", "miccai", "--no-progress",
            "--note", "test smoke run"]
    assert table1.main(argv) == 0
    with gzip.open(out / "table1_cases.csv.gz", "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    return {"out": out, "rows": rows, "md": (out / "table1.md").read_text(), "real_ct": real_ct, "argv": argv}


def test_outputs_exist_and_are_few(smoke):
    files = sorted(p.name for p in smoke["out"].iterdir())
    assert files == ["table1.md", "table1_cases.csv.gz", "table1_fig2.png", "table1_fig3.png", "table1_run.json"]
    for name in files:
        size = (smoke["out"] / name).stat().st_size
        assert 0 < size < 16e6
    for name in ("table1_fig2.png", "table1_fig3.png"):
        assert (smoke["out"] / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_csv_columns_and_rows(smoke):
    rows = smoke["rows"]
    for col in ("source", "range", "estimator", "start", "case", "iterations", "wall_ms", "truth_tz", "start_rx",
                "estimate_ty", "rot_rmse", "trans_rmse", "rot_mae", "xy_mae", "z_mae", "authors_rot_mae_sum",
                "authors_trans_mae_sum", "geodesic_deg", "mtre", "success"):
        assert col in rows[0], col
    combos = {(r["source"], r["range"], r["estimator"], r["start"]) for r in rows}
    # gao: 3 starts (2peac has no checkpoint); extended: Original only (detector mismatch, no others);
    # each for the initializer rows and the one available estimator.
    estimators = ("initializer", "intensity") + (("miccai",) if MICCAI_SHIPPED else ())
    expected = {("phantom", "gao", e, s) for e in estimators for s in ("original", "proposed1", "proposed2pe")}
    expected |= {("phantom", "extended", e, "original") for e in estimators}
    if smoke["real_ct"]:
        expected |= {("real_ct", r, e, s) for r, e, s in
                     [(x[1], x[2], x[3]) for x in expected if x[0] == "phantom"]}
    assert combos == expected
    per = {}
    for r in rows:
        per.setdefault((r["source"], r["range"], r["estimator"], r["start"]), []).append(r)
    for key, group in per.items():
        assert len(group) == (CASES if key[0] == "phantom" else smoke["real_ct"]), key


def test_numbers_finite_and_plausible(smoke):
    for r in smoke["rows"]:
        for key in ("rot_rmse", "trans_rmse", "rot_mae", "xy_mae", "z_mae", "geodesic_deg", "mtre", "wall_ms"):
            v = float(r[key])
            assert math.isfinite(v) and v >= 0, (key, r)
        assert float(r["geodesic_deg"]) <= 180.0
        assert r["success"] == str(int(float(r["mtre"]) < 10.0))
        if r["estimator"] == "initializer":
            assert r["iterations"] == "" and r["status"] == "theta0"
            assert all(r[f"start_{a}"] == r[f"estimate_{a}"] for a in ("rx", "ry", "rz", "tx", "ty", "tz"))
        else:
            # A learned estimator runs two stages (learned similarity, then refinement), each capped.
            stages = 2 if r["estimator"] in ("miccai", "tmi") else 1
            assert 1 <= int(r["iterations"]) <= stages * MAX_ITERS
            assert r["status"] in STATUSES
        if r["start"] == "original":
            assert all(float(r[f"start_{a}"]) == 0.0 for a in ("rx", "ry", "rz", "tx", "ty", "tz"))
        rng = warpdrr.POSE_RANGES[r["range"]]
        assert all(abs(float(r[f"truth_{a}"])) <= rng[0] for a in ("rx", "ry", "rz"))
        assert all(abs(float(r[f"truth_{a}"])) <= rng[1] for a in ("tx", "ty", "tz"))
    # The zero start's z error is |tz| of the truth.
    for r in smoke["rows"]:
        if r["estimator"] == "initializer" and r["start"] == "original":
            assert float(r["z_mae"]) == pytest.approx(abs(float(r["truth_tz"])), rel=1e-3, abs=1e-3)


def test_paired_targets(smoke):
    """Every start and estimator of a (source, range) sees the same truth for the same case index."""
    truth = {}
    for r in smoke["rows"]:
        key = (r["source"], r["range"], r["case"])
        t = tuple(r[f"truth_{a}"] for a in ("rx", "ry", "rz", "tx", "ty", "tz"))
        assert truth.setdefault(key, t) == t
    # Registration actually moved the pose away from the start in most cases.
    moved = [r for r in smoke["rows"] if r["estimator"] == "intensity"
             and any(r[f"start_{a}"] != r[f"estimate_{a}"] for a in ("rx", "tx"))]
    assert len(moved) >= len([r for r in smoke["rows"] if r["estimator"] == "intensity"]) // 2


def test_markdown_records_run_and_notes(smoke):
    md = smoke["md"]
    for needle in ("- command: `python -m bench.table1 --device cpu", "- machine: CPU ",
                   "- versions: python", "- date: ", "test smoke run", "## Read it", "## Paired one-tailed t-tests",
                   "![Figure 2](table1_fig2.png)", "![Figure 3](table1_fig3.png)"):
        assert needle in md, needle
    assert "estimator `no_such_estimator` skipped: not in warpdrr.register.METHODS" in md
    if not MICCAI_SHIPPED:
        # A learned estimator without trained weights is skipped with the reason, not an error.
        assert "estimator `miccai` skipped:" in md
    else:
        # The header names the similarity's training run, since the MICCAI rows depend on it.
        meta = warpdrr.learned.load_model(warpdrr.learned.default_checkpoint("miccai"))[1]
        line = next(l for l in md.splitlines() if l.startswith("- MICCAI similarity: `miccai.safetensors`"))
        assert f"{meta['steps']} training steps" in line and f"{meta['val']['loss']:.3f}" in line
    assert "no checkpoint `initializer-2peac-gao.safetensors`" in md
    assert "`initializer-1-extended.safetensors` was trained for a 24x24 detector" in md
    # Ours beside the paper's: Intensity (Original), Gao range, paper rot. RMSE 9.41 and 211.04 iterations.
    line = next(l for l in md.splitlines() if l.startswith("| Intensity (Original)"))
    assert "(9.41)" in line and "(211.0)" in line
    read = md.split("## Read it", 1)[1]
    assert re.search(r"holds|does not hold", read)
    assert "None" not in read and "nan" not in read.lower()


def test_paired_test_direction_and_degenerate_cases():
    g = torch.Generator().manual_seed(0)
    orig = torch.rand(50, generator=g) * 10 + 5
    better = orig - 3 + 0.1 * torch.randn(50, generator=g)
    t = table1.paired_test(orig, better)
    assert t["n"] == 50 and t["mean_diff"] == pytest.approx(3, abs=0.1) and t["p"] < 1e-10
    worse = table1.paired_test(orig, orig + 3 + 0.1 * torch.randn(50, generator=g))
    assert worse["p"] > 0.99
    assert math.isnan(table1.paired_test(orig[:1], better[:1])["p"])  # n = 1: no test
    assert math.isnan(table1.paired_test(orig, orig)["p"])  # all differences zero: no test


def test_pick_cases():
    orig = torch.tensor([30.0, 40.0, 5.0, 20.0, 12.0])
    prop = torch.tensor([8.0, 35.0, 4.0, 2.0, 11.0])
    picks = pick_cases(orig, prop)
    assert picks[0][0] == 0 and "Original fails" in picks[0][1]  # 30 -> 8 (22) beats 20 -> 2 (18); 40 -> 35 not a success
    assert picks[1][0] != picks[0][0] and len(picks) == 2
    assert len(pick_cases(orig[:1], prop[:1])) == 1


def test_cases_are_seeded_and_device_independent():
    g = warpdrr.Geometry.paper().with_detector(8)
    vols = {f"phantom-{s}": warpdrr.Volume(torch.rand(8, 8, 8) * 0.02, (32.0, 32.0, 32.0))
            for s in warpdrr.phantom.TEST_SUBJECTS}
    a = table1.make_cases("phantom", "gao", 7, 3, vols, g, torch.device("cpu"))
    b = table1.make_cases("phantom", "gao", 7, 3, vols, g, torch.device("cpu"))
    c = table1.make_cases("phantom", "extended", 7, 3, vols, g, torch.device("cpu"))
    assert torch.equal(a.truth, b.truth) and torch.equal(a.targets, b.targets)
    assert not torch.equal(a.truth, c.truth)  # each range has its own stream of poses
    assert a.case_volume[:6] == ["phantom-20", "phantom-21", "phantom-22", "phantom-23", "phantom-24", "phantom-20"]


def _rewrite_csv(path, edit):
    with gzip.open(path, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    edit(rows)
    with gzip.open(path, "wt", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_resume_reuses_finished_runs_and_checks_them(smoke, tmp_path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(smoke["out"], out)
    argv = list(smoke["argv"])
    argv[argv.index("--out") + 1] = str(out)
    # Drop one registration run, as a time limit would have: only it is registered again.
    dropped = ("phantom", "gao", "intensity", "proposed2pe")
    _rewrite_csv(out / "table1_cases.csv.gz",
                 lambda rows: rows.__setitem__(slice(None), [r for r in rows if (r["source"], r["range"], r["estimator"], r["start"]) != dropped]))
    # A time budget too small for any new run: the report names the dropped run as left to do.
    assert table1.main(argv + ["--resume", "--time-budget", "1e-3"]) == 0
    md = (out / "table1.md").read_text()
    assert "**incomplete**: 1 registration runs were not started" in md and "not run: time budget" in md
    assert table1.main(argv + ["--resume"]) == 0
    with gzip.open(out / "table1_cases.csv.gz", "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    key = lambda r: (r["source"], r["range"], r["estimator"], r["start"], r["case"])  # noqa: E731
    before = {key(r): r for r in smoke["rows"]}
    assert set(before) == {key(r) for r in rows}
    for r in rows:
        if (r["estimator"] != "initializer" and (r["source"], r["range"], r["estimator"], r["start"]) != dropped):
            assert r["estimate_rx"] == before[key(r)]["estimate_rx"] and r["wall_ms"] == before[key(r)]["wall_ms"]
            assert r["mtre"] == before[key(r)]["mtre"]
    # Registration is deterministic: the dropped run comes back the same (up to float32 printing).
    redone = [r for r in rows if (r["source"], r["range"], r["estimator"], r["start"]) == dropped]
    assert redone and all(math.isclose(float(r["estimate_tz"]), float(before[key(r)]["estimate_tz"]), abs_tol=1e-3)
                          for r in redone)
    md = (out / "table1.md").read_text()
    assert "made by 3 invocations" in md and "incomplete" not in md
    assert re.search(r"- registration rate: [\d,]+ DRR forward\+backward renders in [\d,]+ device-seconds", md)
    assert re.search(r"  - Intensity on the test phantoms \(subjects 20-24\): [\d,]+ renders in [\d.,]+ "
                     r"device-seconds, [\d,]+ per second", md)
    assert len(re.findall(r"`python -m bench.table1 .*`, .*, \d+ s on 1 process", md)) == 3
    record = __import__("json").loads((out / "table1_run.json").read_text())
    assert len(record["invocations"]) == 3 and all(inv["seconds"] is not None for inv in record["invocations"])


def test_resume_refuses_other_settings_or_other_cases(smoke, tmp_path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(smoke["out"], out)
    argv = list(smoke["argv"])
    argv[argv.index("--out") + 1] = str(out)
    i = argv.index("--max-iters")
    other = argv[:i + 1] + [str(int(argv[i + 1]) + 1)] + argv[i + 2:]
    with pytest.raises(SystemExit, match="max_iters"):
        table1.main(other + ["--resume"])

    def shift_truth(rows):
        for r in rows:
            if r["range"] == "gao" and r["case"] == "0":
                r["truth_tx"] = str(float(r["truth_tx"]) + 1.0)
    _rewrite_csv(out / "table1_cases.csv.gz", shift_truth)
    with pytest.raises(ValueError, match="true poses differ"):
        table1.main(argv + ["--resume"])


@pytest.mark.parametrize("argv, message", [
    (["--cases", "0"], "--cases must be at least 1"),
    (["--starts", "proposed1"], "must include 'original'"),
    (["--ranges", "huge"], "invalid choice"),
    (["--checkpoints", "/no/such/folder"], "is not a folder"),
    (["--ct", "/no/such/ct.nii.gz"], "does not exist"),
    (["--step", "nan"], "--step must be a positive number"),
])
def test_bad_options(argv, message, capsys):
    with pytest.raises(SystemExit):
        table1.parse_args(argv)
    assert message in capsys.readouterr().err


@pytest.mark.skipif(not PAPER_TEX.is_file(), reason="the paper's LaTeX is not next to the repository")
def test_paper_numbers_match_the_latex():
    text = PAPER_TEX.read_text()
    body = text[text.index(r"\label{tab:average}"): text.index(r"\end{tabular}")]
    gao, extended = body.split("Extended Pose Parameter Range")
    starts = {"Original": "original", "Proposed,1": "proposed1", "Proposed,2,PE": "proposed2pe",
              "Proposed,2,PE,AC": "proposed2peac"}
    seen = 0
    for pose_range, part in (("gao", gao), ("extended", extended)):
        for line in part.splitlines():
            m = re.match(r"\s*(Initializer|Intensity|MICCAI|TMI)\b.*?\((Original|Proposed[^)]*)\)\s*&(.*)\\\\", line)
            if not m:
                continue
            cells = [re.sub(r"\\textbf\{([^}]*)\}", r"\1", c).strip() for c in m.group(3).split("&")]
            values = tuple(None if c == "-" else float(c) for c in cells)
            assert PAPER[pose_range][m.group(1).lower()][starts[m.group(2)]] == values, line
            seen += 1
    assert seen == 32


def _synthetic_runs(better: bool, n: int = 40):
    """Runs whose Proposed,1 registration ends 4x closer (better=True) or 2x farther than Original."""
    g = torch.Generator().manual_seed(1)
    truth = warpdrr.sample_poses(n, "gao", generator=g)
    points = torch.randn(64, 3, generator=g) * 40
    noise = lambda scale: torch.randn(n, 6, generator=g) * scale  # noqa: E731
    scale_orig, scale_prop = (8.0, 2.0) if better else (4.0, 8.0)
    # z (tz) errors are made the largest translation errors in every row.
    axis = torch.tensor([1.0, 1, 1, 1, 1, 3])
    poses = {"original": truth + noise(scale_orig) * axis, "proposed1": truth + noise(scale_prop) * axis}
    iters = {"original": torch.full((n,), 200), "proposed1": torch.full((n,), 100 if better else 250)}
    iters["proposed1"] = iters["proposed1"] + torch.randint(-5, 6, (n,), generator=g)
    runs = {}
    for start in ("original", "proposed1"):
        init = torch.zeros(n, 6) if start == "original" else truth + noise(scale_prop * 1.5)
        runs[("phantom", "gao", "initializer", start)] = table1.Run(
            "phantom", "gao", "initializer", start, init, init, pose_errors(init, truth, points), None,
            ["theta0"] * n, torch.zeros(n, dtype=torch.float64))
        runs[("phantom", "gao", "intensity", start)] = table1.Run(
            "phantom", "gao", "intensity", start, init, poses[start], pose_errors(poses[start], truth, points),
            iters[start], ["converged"] * n, torch.full((n,), 0.01, dtype=torch.float64))
    return runs


@pytest.mark.parametrize("better", [True, False])
def test_read_it_follows_the_numbers(better):
    from argparse import Namespace

    from bench.table1_report import claim_counts, read_it

    runs = _synthetic_runs(better)
    tests = table1.tests_for(runs)
    counts = claim_counts(runs, tests, "phantom")
    assert counts["errors"][:2] == ((1, 1) if better else (0, 1))
    assert counts["iterations"][:2] == ((1, 1) if better else (0, 1))
    assert counts["significant"][:2] == ((1, 1) if better else (0, 1))
    assert counts["z_hardest"][:2] == (2, 2)
    args = Namespace(cases=40, detector=128, shape=128, max_iters=300)
    text = read_it(runs, tests, ["phantom"], ["gao"], ["intensity"], ["original", "proposed1"], {}, args)
    if better:
        assert "reduces both rotation and translation RMSE holds (1 of 1)" in text
    else:
        assert "reduces both rotation and translation RMSE does not hold (0 of 1)" in text
    assert "z-MAE above xy-MAE, holds (2 of 2)" in text


def test_two_processes_under_torchrun_give_one_processs_table(tmp_path):
    """bench.table1 launched by torchrun on two CPU processes (gloo): the cases are split, rank 0
    gathers them and alone writes; every estimate equals a one-process run's."""
    import os
    import subprocess
    import sys

    small = ["--device", "cpu", "--cases", "6", "--real-ct-cases", "0", "--detector", "16", "--shape", "24",
             "--max-iters", "12", "--starts", "original", "--ranges", "gao", "--no-progress", "--batch", "2"]
    # The checkout's root (this file is bench/tests/...), first on the path: the processes must import
    # this tree's bench and warpdrr, not an installed (editable) copy of another checkout.
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          "-m", "bench.table1", *small, "--out", str(tmp_path / "two")],
                         cwd=root, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert table1.main([*small, "--out", str(tmp_path / "one")]) == 0
    assert str(root) in table1.__file__

    def rows(folder):
        with gzip.open(folder / "table1_cases.csv.gz", "rt", newline="") as f:
            return [{k: v for k, v in r.items() if k != "wall_ms"} for r in csv.DictReader(f)]

    assert rows(tmp_path / "two") == rows(tmp_path / "one")
    md = (tmp_path / "two" / "table1.md").read_text()
    assert "- command: `torchrun --nproc-per-node 2 -m bench.table1 --device cpu" in md
    assert "on 2 process(es), one per device" in md and "per second per device (2 devices side by side)" in md
    assert "  - Intensity on the test phantoms (subjects 20-24): " in md
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())
