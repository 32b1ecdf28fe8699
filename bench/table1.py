"""The paper's experiment end to end: Table 1 and Figures 2-3 (naive vs learned registration starts).

For each pose range ("gao": +-20 deg / +-30 mm; "extended": +-45 deg / +-50 mm, uniform per parameter)
the test cases are DRRs of the held-out phantoms ``warpdrr.phantom.TEST_SUBJECTS`` (20-24; case i
belongs to subject ``TEST_SUBJECTS[i % 5]``) at poses from :func:`warpdrr.sample_poses`, seeded by
``--seed`` and the range, and, reported separately, DRRs of the real CT in ``../shared/data/pelvis-ct/``
(TotalSegmentator pelvis labels: sacrum, S1, L5, both femurs, both hips). Every start of a range sees
the same targets, so per-case differences between starts are paired.

Starts (theta0):

* ``original``: the zero pose (the paper's naive "(Original)" start);
* ``proposed1`` / ``proposed2pe`` / ``proposed2peac``: :meth:`init_net.Initializer.predict` of the
  checkpoint ``initializer-<variant>-<range>.safetensors`` in ``--checkpoints`` (the shipped ones by
  default), trained on the same range. A start whose checkpoint is missing, or was made for another
  detector, is skipped with a note in the results.

Estimators: names in ``warpdrr.register.METHODS`` (``intensity``, ``miccai``, ``tmi``); an unknown name is
skipped with a note. Registration: :func:`warpdrr.register` with ``method=<estimator>,
similarity="grad_ncc"`` (the paper's Intensity, and the learned methods' refinement) and the default
schedule (the report states it), ``--batch`` cases of one CT per call.

Outputs in ``--out`` (at most 5 files): ``table1.md`` (tables beside the paper's numbers, paired
one-tailed t-tests, a generated "Read it"), ``table1_cases.csv.gz`` (every case; rewritten at the end and,
while runs finish, at most every ``CSV_EVERY_S`` seconds), ``table1_run.json`` (the settings and every invocation that contributed),
``table1_fig2.png`` (box plots of per-case RMSE differences Original - Proposed), ``table1_fig3.png``
(target, start, result and difference maps for two cases).

Resuming: ``--resume`` takes the runs already in ``--out``'s CSV (from an earlier invocation with the
same settings, e.g. one stopped by a time limit) instead of registering them again, after checking
that their targets and starts are the ones this invocation makes; the report covers all runs. With
``--time-budget`` an invocation starts no run it expects to end past the budget and ends cleanly, so
a command limited to 10 minutes runs as ``timeout 590 python -m bench.table1 ... --resume
--time-budget 470``, repeated until it prints no "runs left"; a kill loses only the runs finished
since the CSV's last rewrite.

Several GPUs: launch it with ``torchrun`` (one process per GPU; any number). Every process makes the
same cases and registers its share of each run (:func:`warpdrr.distributed.shard` of each CT's
cases), rank 0 gathers the results, takes the starts and every decision, and alone writes.

    python -m bench.table1 --device cuda                                   # full run, ~minutes on an H100
    python -m bench.table1 --cases 2200 --real-ct-cases 500 --estimators intensity miccai tmi   # the paper's count
    torchrun --standalone --nproc-per-node 8 -m bench.table1 --cases 2200 --real-ct-cases 500 \
        --estimators intensity miccai tmi                                   # the same on 8 GPUs
    python -m bench.table1 --device cpu --cases 4 --real-ct-cases 2 --detector 32 --shape 48 \\
        --max-iters 30 --out /tmp/table1                                    # CPU smoke run
    timeout 590 python -m bench.table1 --out /tmp/t1 --resume --time-budget 470 ...   # continue where it stopped
"""

from __future__ import annotations

import argparse
import csv
import datetime
import gzip
import json
import os
import math
import shlex
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import init_net
import warpdrr
import warpdrr.learned
from warpdrr import distributed
from bench.environment import machine_description, versions
from warpdrr.bridge import synchronize
from warpdrr.io import TOTALSEGMENTATOR_PELVIS
from warpdrr.metrics import SUCCESS_THRESHOLD_MM, bone_points, pose_errors, summarize
from warpdrr.register import DEFAULT_LEARNING_RATES, METHODS, Schedule

from .table1_paper import PAPER

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CT = ROOT.parent / "shared" / "data" / "pelvis-ct" / "example_ct.nii.gz"
DEFAULT_CT_LABELS = ROOT.parent / "shared" / "data" / "pelvis-ct" / "example_seg_fast_force_split.nii.gz"

RANGES = ("gao", "extended")
# start name -> initializer variant (None: the zero pose)
STARTS = {"original": None, "proposed1": "1", "proposed2pe": "2pe", "proposed2peac": "2peac"}
LABELS = {"original": "Original", "proposed1": "Proposed,1", "proposed2pe": "Proposed,2,PE",
          "proposed2peac": "Proposed,2,PE,AC"}
ESTIMATOR_LABELS = {"initializer": "Initializer", "intensity": "Intensity", "miccai": "MICCAI", "tmi": "TMI"}
RANGE_TITLES = {"gao": "Gao et al. pose range (+-20 deg, +-30 mm)", "extended": "Extended pose range (+-45 deg, +-50 mm)"}
SOURCES = {"phantom": "test phantoms (subjects 20-24)", "real_ct": "real CT (TotalSegmentator example)"}
# Seed offsets so that every (source, range) has its own stream of poses, independent of the others.
_SEED_OFFSET = {("phantom", "gao"): 0, ("phantom", "extended"): 1, ("real_ct", "gao"): 2, ("real_ct", "extended"): 3}
SIGNIFICANCE = 1e-4  # the paper's Figure 2 mark: * for p < 0.0001
# The paper's similarity, named rather than left to register's default (whose default method may be
# another estimator): "intensity" with it is the paper's Intensity, and the learned methods refine with it.
SIMILARITY = "grad_ncc"
# The authors' SGD learning rate 0.002 on (angle-axis rad, t / 149.25 mm), as (rad, mm) for t in mm.
AUTHORS_LR = (0.002, 0.002 * 149.25**2)

# (key in the summary, header, format); the first six are the paper's columns.
COLUMNS = [
    ("iterations", "Mean Iters", "{:.1f}"),
    ("rot_rmse", "Rot. RMSE (deg)", "{:.2f}"),
    ("trans_rmse", "Trans. RMSE (mm)", "{:.2f}"),
    ("rot_mae", "Rot. MAE (deg)", "{:.2f}"),
    ("xy_mae", "xy-Trans. MAE (mm)", "{:.2f}"),
    ("z_mae", "z-Trans. MAE (mm)", "{:.2f}"),
    ("authors_rot_mae_sum", "authors' rot. sum (deg)", "{:.2f}"),
    ("authors_trans_mae_sum", "authors' trans. sum (mm)", "{:.2f}"),
    ("geodesic_deg", "geodesic rot. (deg)", "{:.2f}"),
    ("geodesic_mm", "trans. dist. (mm)", "{:.2f}"),
    ("mtre", "mTRE mean (mm)", "{:.2f}"),
    ("mtre_median", "mTRE median (mm)", "{:.2f}"),
    ("success_rate", "success (mTRE<10 mm)", "{:.1%}"),
    ("wall_ms", "wall / case (ms)", "{:.1f}"),
]
N_PAPER_COLUMNS = 6
ERROR_KEYS = ("rot_rmse", "trans_rmse", "rot_mae", "xy_mae", "z_mae", "authors_rot_mae_sum",
              "authors_trans_mae_sum", "geodesic_deg", "geodesic_mm", "mtre")


# ----------------------------------------------------------------------------------------- cases
@dataclass
class CaseSet:
    """The test cases of one (source, range): same targets for every start and estimator.

    ``truth`` (N, 6) CPU (deg, mm); ``targets`` (N, H, W) on the device; ``groups`` maps a volume
    key ("phantom-20", "real-ct") to the case indices rendered from it; ``volumes`` and ``points``
    (bone points for mTRE, volume-frame mm) by the same key.
    """

    source: str
    pose_range: str
    truth: torch.Tensor
    targets: torch.Tensor
    case_volume: list
    groups: dict
    volumes: dict
    points: dict

    def __len__(self) -> int:
        return self.truth.shape[0]


def make_cases(source: str, pose_range: str, n: int, seed: int, volumes: dict, geometry, device) -> CaseSet:
    """``n`` cases of ``source`` ("phantom": TEST_SUBJECTS in turn; "real_ct": ``volumes["real-ct"]``)."""
    gen = torch.Generator().manual_seed(seed * 10 + _SEED_OFFSET[(source, pose_range)])
    truth = warpdrr.sample_poses(n, pose_range, generator=gen)
    if source == "phantom":
        subjects = list(warpdrr.phantom.TEST_SUBJECTS)
        keys = [f"phantom-{subjects[i % len(subjects)]}" for i in range(n)]
    else:
        keys = ["real-ct"] * n
    groups: dict[str, list[int]] = {}
    for i, key in enumerate(keys):
        groups.setdefault(key, []).append(i)
    targets = None
    with torch.no_grad():
        for key, index in groups.items():
            image = warpdrr.render(volumes[key], truth[index].to(device), geometry)
            if targets is None:
                targets = torch.empty((n, *image.shape[1:]), dtype=image.dtype, device=device)
            targets[torch.tensor(index, device=device)] = image
    points = {key: bone_points(volumes[key]) for key in groups}
    return CaseSet(source, pose_range, truth, targets, keys, groups, {k: volumes[k] for k in groups}, points)


# ---------------------------------------------------------------------------------------- starts
def load_initializers(starts, ranges, directory: Path, geometry, device) -> tuple[dict, dict]:
    """({(range, start): Initializer}, {(range, start): note why it is skipped})."""
    models, notes = {}, {}
    for pose_range in ranges:
        for start in starts:
            variant = STARTS[start]
            if variant is None:
                continue
            path = directory / init_net.checkpoint_path(variant, pose_range).name
            if not path.is_file():
                notes[(pose_range, start)] = (
                    f"no checkpoint `{path.name}` in `{directory}` (train it with `init-net train --variant {variant} "
                    f"--range {pose_range}`)")
                continue
            model = init_net.Initializer.load(path, device=device)  # a corrupt file raises, naming it
            if model.geometry.to_dict() != geometry.to_dict():
                g = model.geometry
                notes[(pose_range, start)] = (
                    f"`{path.name}` was trained for a {g.height}x{g.width} detector of {g.pixel_size:.4g} mm pixels "
                    f"(step {g.step} mm), this run uses {geometry.height}x{geometry.width} of "
                    f"{geometry.pixel_size:.4g} mm (step {geometry.step} mm)")
                continue
            if model.pose_range != pose_range:
                notes[(pose_range, start)] = f"`{path.name}` says it was trained on range {model.pose_range!r}"
                continue
            model.metadata["_path"] = str(path)
            models[(pose_range, start)] = model
    return models, notes


def predict_starts(cases: CaseSet, model, batch: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """theta0 (N, 6) CPU from ``model`` (None: zero pose) and the predict time per case (N,) seconds.

    The "2" variants' moving image (the zero-pose DRR of the case's CT) is rendered once per CT
    outside the timed part, as a deployed pipeline would cache it.
    """
    n = len(cases)
    init = torch.zeros((n, 6))
    seconds = torch.zeros(n, dtype=torch.float64)
    if model is None:
        return init, seconds
    for key, index in cases.groups.items():
        moving = None
        if model.n_images == 2:
            with torch.no_grad():
                moving = warpdrr.render(cases.volumes[key], torch.zeros((1, 6), device=device), model.geometry)
        for lo in range(0, len(index), batch):
            idx = index[lo: lo + batch]
            target = cases.targets[torch.tensor(idx, device=device)]
            synchronize(device)
            t0 = time.perf_counter()
            pred = model.predict(target, moving=moving)
            synchronize(device)
            dt = time.perf_counter() - t0
            init[idx] = pred.float().cpu()
            seconds[idx] = dt / len(idx)
    if not bool(torch.isfinite(init).all()):
        raise ValueError(f"initializer {model.metadata.get('_path')} predicted non-finite poses")
    return init, seconds


# ---------------------------------------------------------------------------------- registration
@dataclass
class Run:
    """Per-case outcome of one (source, range, estimator, start); estimator "initializer" = theta0 only."""

    source: str
    pose_range: str
    estimator: str
    start: str
    init: torch.Tensor
    pose: torch.Tensor
    errors: dict
    iterations: torch.Tensor | None
    status: list
    wall_s: torch.Tensor
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        s = summarize(self.errors)
        s["iterations"] = float(self.iterations.double().mean()) if self.iterations is not None else None
        s["wall_ms"] = float(self.wall_s.mean()) * 1e3
        return s


def _errors(pose: torch.Tensor, cases: CaseSet) -> dict:
    """pose_errors of ``pose`` (N, 6) against the truth, mTRE over each case's own CT's bone points."""
    parts = {}
    for key, index in cases.groups.items():
        parts[key] = (index, pose_errors(pose[index].double(), cases.truth[index].double(), cases.points[key]))
    n = len(cases)
    out = {}
    for name in next(iter(parts.values()))[1]:
        sample = next(iter(parts.values()))[1][name]
        full = torch.empty((n, *sample.shape[1:]), dtype=torch.float64)
        for index, errs in parts.values():
            full[index] = errs[name].double().cpu()
        out[name] = full
    return out


def register_cases(cases: CaseSet, estimator: str, init: torch.Tensor, batch: int, device, geometry,
                   max_iters: int, bar=None, context: distributed.Context | None = None):
    """Register every case from ``init``; (pose (N, 6) CPU, iterations (N,), status, wall s per case (N,))
    on rank 0 of ``context``, None on the other ranks.

    Each rank registers its :func:`warpdrr.distributed.shard` of each CT's cases, ``batch`` per call,
    and rank 0 gathers them. Wall time per case is a call's wall time divided by its number of cases
    (batched cases share the device; a call lasts until its slowest case stops).
    """
    context = context or distributed.Context(0, 1, 0, torch.device(device))
    mine: list[int] = []
    for key, index in cases.groups.items():
        share = [index[i] for i in distributed.shard(len(index), context)]
        for lo in range(0, len(share), batch):
            idx = share[lo: lo + batch]
            idx_d = torch.tensor(idx, device=device)
            result = warpdrr.register(cases.volumes[key], cases.targets[idx_d], geometry, init[idx].to(device),
                                      method=estimator, similarity=SIMILARITY, schedule=Schedule(max_iters=max_iters))
            mine.append((idx, result.pose.float().cpu(), result.iterations.cpu(), list(result.status),
                         result.wall_time / len(idx)))
            if bar is not None:
                bar.update(len(idx) * context.world_size)
    parts = distributed.gather(mine, context)
    if parts is None:
        return None
    n = len(cases)
    pose = torch.zeros((n, 6))
    iterations = torch.zeros(n, dtype=torch.int64)
    status = [""] * n
    wall = torch.zeros(n, dtype=torch.float64)
    for idx, p, it, st, w in (call for part in parts for call in part):
        pose[idx], iterations[idx], wall[idx] = p, it, w
        for j, value in zip(idx, st):
            status[j] = value
    return pose, iterations, status, wall


def warm_up(volume, geometry, estimators, models, device) -> dict[str, str]:
    """Compile / load kernels and initialise cuDNN before anything is timed, so the first timed
    start (Original) does not pay for them. Returns {estimator: why} for estimators that cannot run
    here because their trained weights are missing (learned similarities); the others ran."""
    pose = torch.zeros((2, 6), device=device)
    with torch.no_grad():
        target = warpdrr.render(volume, pose + torch.tensor([3.0, 0, 0, 5.0, 0, 0], device=device), geometry)
    missing = {}
    for estimator in estimators:
        try:
            warpdrr.register(volume, target, geometry, pose, method=estimator, similarity=SIMILARITY,
                             schedule=Schedule(max_iters=12))
        except FileNotFoundError as exc:
            missing[estimator] = str(exc).splitlines()[0]
    for model in models.values():
        model.predict(target, volume=volume)
    synchronize(device)
    return missing


# ---------------------------------------------------------------------------------- statistics
def paired_test(original: torch.Tensor, proposed: torch.Tensor) -> dict:
    """One-tailed paired t-test of H1: mean(original - proposed) > 0 (scipy.stats.ttest_rel)."""
    from scipy import stats

    d = (original - proposed).double().numpy()
    out = {"n": int(d.size), "mean_diff": float(d.mean()) if d.size else math.nan,
           "median_diff": float(np.median(d)) if d.size else math.nan, "t": math.nan, "p": math.nan}
    if d.size >= 2 and float(np.std(d)) > 0:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = stats.ttest_rel(original.double().numpy(), proposed.double().numpy(), alternative="greater")
        out["t"], out["p"] = float(res.statistic), float(res.pvalue)
    return out


def tests_for(runs: dict) -> list[dict]:
    """Paired tests Original - Proposed for every (source, range, estimator incl. initializer, start)."""
    rows = []
    for (source, pose_range, estimator, start), run in runs.items():
        if start == "original":
            continue
        base = runs.get((source, pose_range, estimator, "original"))
        if base is None:
            continue
        row = {"source": source, "range": pose_range, "estimator": estimator, "start": start}
        for key in ("rot_rmse", "trans_rmse", "mtre"):
            row[key] = paired_test(base.errors[key], run.errors[key])
        if run.iterations is not None:
            row["iterations"] = paired_test(base.iterations.double(), run.iterations.double())
        rows.append(row)
    return rows


# -------------------------------------------------------------------------------------- output
def _fmt(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "n/a"
    return fmt.format(value)


def _p(p: float) -> str:
    if not math.isfinite(p):
        return "n/a"
    return f"{p:.1e}" + (" *" if p < SIGNIFICANCE else "")


def similarity_lines(estimators) -> list[str]:
    """Header lines naming the shipped learned-similarity checkpoint each learned estimator used, from
    its metadata (the results depend on which training run it was)."""
    lines = []
    for estimator in estimators:
        if estimator not in ("miccai", "tmi"):
            continue
        path = warpdrr.learned.default_checkpoint(estimator)
        _, m = warpdrr.learned.load_model(path, method=estimator)
        val = m.get("val") or {}
        lines.append(
            f"- {ESTIMATOR_LABELS[estimator]} similarity: `{path.name}`, {m.get('steps', 'unknown')} training steps "
            f"({m.get('samples_seen', 'unknown')} cases) in {m.get('train_seconds', 'unknown')} s on "
            f"{m.get('device', 'unknown')}; validation direction loss "
            f"{(m.get('untrained_val') or {}).get('loss', float('nan')):.3f} untrained -> {val.get('loss', float('nan')):.3f}"
        )
    return lines


def table_rows(runs: dict, source: str, pose_range: str, estimators, starts, notes: dict,
               pending: frozenset = frozenset()) -> list[str]:
    head = "| Method (Init. Method) | cases | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|---" * (len(COLUMNS) + 2) + "|"]
    for estimator in ["initializer", *estimators]:
        for start in starts:
            label = f"{ESTIMATOR_LABELS.get(estimator, estimator)} ({LABELS[start]})"
            paper = PAPER.get(pose_range, {}).get(estimator, {}).get(start)
            run = runs.get((source, pose_range, estimator, start))
            if run is None:
                why = notes.get((pose_range, start), "not run")
                if (source, pose_range, estimator, start) in pending:
                    short = "not run: time budget"
                else:
                    short = "no checkpoint" if why.startswith("no checkpoint") else "unusable checkpoint"
                paper_cells = [f"({_fmt(v, f)})" for v, (_, _, f) in zip(paper, COLUMNS)] if paper else []
                cells = [f"skipped ({short}, see notes)"] + paper_cells + [""] * (len(COLUMNS) - len(paper_cells))
                lines.append(f"| {label} | " + " | ".join(cells) + " |")
                continue
            s = run.summary()
            cells = [str(s["cases"])]
            for i, (key, _, f) in enumerate(COLUMNS):
                ours = _fmt(s.get(key), f)
                if paper is not None and i < N_PAPER_COLUMNS:
                    ours += f" ({_fmt(paper[i], f)})"
                cells.append(ours)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def test_table(tests: list[dict]) -> list[str]:
    lines = ["| cases | range | estimator | start | n | rot. RMSE diff mean / median (deg) | p rot. | "
             "trans. RMSE diff mean / median (mm) | p trans. | mTRE diff mean (mm) | p mTRE | iters diff mean | p iters |",
             "|---" * 13 + "|"]
    for t in tests:
        it = t.get("iterations")
        lines.append(
            f"| {t['source']} | {t['range']} | {ESTIMATOR_LABELS.get(t['estimator'], t['estimator'])} | "
            f"{LABELS[t['start']]} | {t['rot_rmse']['n']} | "
            f"{t['rot_rmse']['mean_diff']:.2f} / {t['rot_rmse']['median_diff']:.2f} | {_p(t['rot_rmse']['p'])} | "
            f"{t['trans_rmse']['mean_diff']:.2f} / {t['trans_rmse']['median_diff']:.2f} | {_p(t['trans_rmse']['p'])} | "
            f"{t['mtre']['mean_diff']:.2f} | {_p(t['mtre']['p'])} | "
            + (f"{it['mean_diff']:.1f} | {_p(it['p'])} |" if it else "- | - |"))
    return lines


def _pose_columns(prefix: str) -> list[str]:
    return [f"{prefix}_{a}" for a in ("rx", "ry", "rz", "tx", "ty", "tz")]


CSV_NAME = "table1_cases.csv.gz"
RUN_RECORD_NAME = "table1_run.json"


# Seconds between rewrites of the CSV while runs finish (the whole file each time: ~90,000 rows at the
# paper's count); a run stopped by a time limit loses at most the runs of this last stretch.
CSV_EVERY_S = 60.0
# --time-budget's guess for an estimator with no timed run yet, times the slowest timed one's per case.
UNTIMED_FACTOR = 3.0


def _csv_rows(key: tuple, run: Run, cases: CaseSet) -> list:
    """The CSV rows of one run, formatted once (a finished run never changes) and kept in ``run.extra``."""
    rows = run.extra.get("csv_rows")
    if rows is not None:
        return rows
    source, pose_range, estimator, start = key
    g = lambda v: f"{v:.4g}"  # noqa: E731
    exact = lambda v: f"{v:.7g}"  # noqa: E731
    e = {name: value.double().tolist() for name, value in run.errors.items()}
    truth, init, pose = cases.truth.double().tolist(), run.init.double().tolist(), run.pose.double().tolist()
    iterations = None if run.iterations is None else run.iterations.tolist()
    wall_ms = (run.wall_s.double() * 1e3).tolist()
    rows = []
    for i in range(len(cases)):
        row = [source, pose_range, estimator, start, i, cases.case_volume[i], run.status[i],
               "" if iterations is None else int(iterations[i]), g(wall_ms[i])]
        row += [exact(v) for v in truth[i]] + [exact(v) for v in init[i]] + [exact(v) for v in pose[i]]
        row += [g(v) for v in e["rot_abs"][i]] + [g(v) for v in e["trans_abs"][i]]
        row += [g(e[k][i]) for k in ERROR_KEYS] + [int(e["mtre"][i] < SUCCESS_THRESHOLD_MM)]
        rows.append(row)
    run.extra["csv_rows"] = rows
    return rows


def write_csv(path: Path, runs: dict, cases_by: dict) -> None:
    """One row per (source, range, estimator, start, case); estimator "initializer" rows score theta0.

    Gzipped (the paper's count is ~90,000 rows, ~10 MB) and replaced atomically, so that a run stopped
    mid-write leaves the previous complete file. Poses keep 7 significant digits (float32), so that
    ``--resume`` recomputes the same errors from them; errors keep 4. Each run's rows are formatted
    once (:func:`_csv_rows`), so a rewrite costs the compression only.
    """
    header = (["source", "range", "estimator", "start", "case", "volume", "status", "iterations", "wall_ms"]
              + _pose_columns("truth") + _pose_columns("start") + _pose_columns("estimate")
              + [f"rot_abs_{a}" for a in "xyz"] + [f"trans_abs_{a}" for a in "xyz"] + list(ERROR_KEYS) + ["success"])
    partial = path.with_name(path.name + ".partial")
    with gzip.open(partial, "wt", newline="", compresslevel=6) as f:
        w = csv.writer(f)
        w.writerow(header)
        for key, run in runs.items():
            w.writerows(_csv_rows(key, run, cases_by[key[:2]]))
    os.replace(partial, path)


def read_csv(path: Path) -> dict:
    """Rows of a :func:`write_csv` file grouped by (source, range, estimator, start), in case order."""
    try:
        with gzip.open(path, "rt", newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, EOFError, csv.Error) as exc:
        raise ValueError(f"cannot resume from {path}: {exc}") from None
    grouped: dict = {}
    for row in rows:
        key = (row["source"], row["range"], row["estimator"], row["start"])
        grouped.setdefault(key, []).append(row)
    for key, group in grouped.items():
        if [int(r["case"]) for r in group] != list(range(len(group))):
            raise ValueError(f"cannot resume from {path}: the rows of {key} are not cases 0..{len(group) - 1} in order")
    return grouped


def resumed_run(rows: list, key: tuple, cases: CaseSet, init: torch.Tensor, path: Path) -> Run:
    """The :class:`Run` of ``key`` from its CSV rows, after checking that they hold this invocation's
    cases (same true poses) and starts (same theta0): otherwise the settings or a checkpoint changed."""
    source, pose_range, estimator, start = key
    if len(rows) != len(cases):
        raise ValueError(f"cannot resume {key} from {path}: it has {len(rows)} cases, this run makes {len(cases)}")
    table = lambda prefix: torch.tensor([[float(r[c]) for c in _pose_columns(prefix)] for r in rows])  # noqa: E731
    for name, theirs, ours in (("true poses", table("truth"), cases.truth), ("starts", table("start"), init)):
        if not torch.allclose(theirs, ours.float(), rtol=1e-5, atol=1e-4):
            worst = float((theirs - ours.float()).abs().max())
            raise ValueError(
                f"cannot resume {key} from {path}: its {name} differ from this run's by up to {worst:.3g} "
                f"(other settings, seed or checkpoint): rerun without --resume")
    pose = table("estimate")
    iterations = torch.tensor([int(r["iterations"]) for r in rows], dtype=torch.int64)
    wall = torch.tensor([float(r["wall_ms"]) for r in rows], dtype=torch.float64) / 1e3
    status = [r["status"] for r in rows]
    return Run(source, pose_range, estimator, start, init, pose, _errors(pose, cases), iterations, status, wall,
               extra={"resumed": True})


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--ranges", nargs="+", default=list(RANGES), choices=RANGES)
    p.add_argument("--starts", nargs="+", default=list(STARTS), choices=list(STARTS))
    p.add_argument("--estimators", nargs="+", default=["intensity"],
                   help="names in warpdrr.register.METHODS; unknown ones are skipped with a note")
    p.add_argument("--cases", type=int, default=200, help="phantom test cases per range (paper: 2,200), over subjects 20-24")
    p.add_argument("--real-ct-cases", type=int, default=100, help="real-CT test cases per range (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--detector", type=int, default=128, help="detector pixels per side; same field of view as Geometry.paper()")
    p.add_argument("--shape", type=int, default=128, help="voxels per side of the phantoms and of the resampled real CT")
    p.add_argument("--step", type=float, default=1.0, help="ray sampling step, mm")
    p.add_argument("--max-iters", type=int, default=300, help="registration iteration cap (paper: 300)")
    p.add_argument("--batch", type=int, default=512, help="cases of one CT registered together in one register call")
    p.add_argument("--out", default=str(ROOT / "bench" / "results"), help="output folder")
    p.add_argument("--checkpoints", default=str(init_net.CHECKPOINT_DIR), help="folder of initializer checkpoints")
    p.add_argument("--ct", default=None, help=f"real CT (default {DEFAULT_CT}; if absent there, real-CT rows are skipped)")
    p.add_argument("--ct-labels", default=None,
                   help=f"its TotalSegmentator label map; pelvis ids {list(TOTALSEGMENTATOR_PELVIS)} are kept (default "
                        f"{DEFAULT_CT_LABELS} with the default --ct; none with --ct: the whole CT)")
    p.add_argument("--note", default="", help="a line under the title (e.g. 'CPU smoke run')")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="start no registration run that would end after this many seconds from the start (estimated "
                        "per case from the same estimator's last run, resumed ones included); the report lists the "
                        "runs left, and --resume finishes them")
    p.add_argument("--resume", action="store_true",
                   help=f"reuse the finished runs in --out's {CSV_NAME} (same settings) instead of redoing them")
    a = p.parse_args(argv)
    for name in ("cases", "batch", "max_iters", "detector", "shape"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(a, name)}")
    if a.real_ct_cases < 0:
        p.error(f"--real-ct-cases must be >= 0, got {a.real_ct_cases}")
    if a.time_budget is not None and not (math.isfinite(a.time_budget) and a.time_budget > 0):
        p.error(f"--time-budget must be a positive number of seconds, got {a.time_budget}")
    if not (math.isfinite(a.step) and a.step > 0):
        p.error(f"--step must be a positive number of mm, got {a.step}")
    if not Path(a.checkpoints).is_dir():
        p.error(f"--checkpoints {a.checkpoints} is not a folder")
    a.starts = list(dict.fromkeys(a.starts))
    if "original" not in a.starts:
        p.error("--starts must include 'original': every comparison and test is against it")
    for path in (a.ct, a.ct_labels):
        if path is not None and not Path(path).is_file():
            p.error(f"{path} does not exist")
    return a


# Settings that change what a run computes; --resume requires them equal (estimators, starts, batch,
# progress and output options do not change any case's result).
RESULT_SETTINGS = ("cases", "real_ct_cases", "seed", "detector", "shape", "step", "max_iters", "ct", "ct_labels")


def run_record(a, out: Path, command: str, device, processes: int = 1) -> dict:
    """The settings and invocations of the run in ``out``: a fresh record, or with ``--resume`` the
    earlier one (settings checked) with this invocation appended (its ``processes``: one per GPU)."""
    settings = {k: getattr(a, k) for k in RESULT_SETTINGS}
    path = out / RUN_RECORD_NAME
    record = {"settings": settings, "invocations": []}
    if a.resume and path.is_file():
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SystemExit(f"table1: cannot resume: {path} is unreadable ({exc})") from None
        differ = {k: (record.get("settings", {}).get(k), v) for k, v in settings.items()
                  if record.get("settings", {}).get(k) != v}
        if differ:
            raise SystemExit(
                "table1: cannot resume: settings differ from the earlier run in "
                + ", ".join(f"{k} ({old!r} then, {new!r} now)" for k, (old, new) in differ.items()))
    record["invocations"].append({
        "command": command, "machine": machine_description(device),
        "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "seconds": None,
        "processes": processes})
    return record


def registration_rate(runs: dict) -> tuple[int, float, dict]:
    """(DRR forward+backward renders, device-seconds of registration, {(estimator, source): (renders,
    device-seconds)}) over the registration runs: a case's iterations are its renders; its time is its
    wall time (the batched call's wall time / its cases, on whichever device ran it) less its start's
    predict time."""
    parts: dict = {}
    for (source, pose_range, estimator, start), run in runs.items():
        if estimator == "initializer":
            continue
        predict = runs[(source, pose_range, "initializer", start)].wall_s
        renders, seconds = parts.get((estimator, source), (0, 0.0))
        parts[(estimator, source)] = (renders + int(run.iterations.sum()),
                                      seconds + float((run.wall_s - predict).sum()))
    return sum(r for r, _ in parts.values()), sum(t for _, t in parts.values()), parts


def rate_lines(runs: dict, sources, context_size: int) -> list[str]:
    """The header's registration-rate lines: in all, then per estimator and source (renders, device-
    seconds, renders per second per device)."""
    renders, seconds, parts = registration_rate(runs)
    per = lambda n, t: f"{n / t:,.0f} per second" if t > 0 else "no time recorded"  # noqa: E731
    lines = [f"- registration rate: {renders:,} DRR forward+backward renders in {seconds:,.0f} device-seconds of "
             f"registration over all invocations, {per(renders, seconds)} per device"
             + (f" ({context_size} devices side by side)" if context_size > 1 else "")]
    for (estimator, source), (n, t) in sorted(parts.items(), key=lambda kv: (kv[0][0], sources.index(kv[0][1]))):
        lines.append(f"  - {ESTIMATOR_LABELS.get(estimator, estimator)} on the {SOURCES[source]}: {n:,} renders in "
                     f"{t:,.1f} device-seconds, {per(n, t)}")
    return lines


def save_record(record: dict, out: Path) -> None:
    partial = out / (RUN_RECORD_NAME + ".partial")
    partial.write_text(json.dumps(record, indent=1))
    os.replace(partial, out / RUN_RECORD_NAME)


def main(argv=None) -> int:
    a = parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    t_start = time.perf_counter()
    # Under torchrun, one process per GPU: every process makes the same cases, registers its share of
    # each run and sends it to rank 0, which alone reads earlier runs, decides and writes.
    context = distributed.setup(a.device)
    root = context.is_root
    device = context.device
    geometry = warpdrr.Geometry.paper(step=a.step).with_detector(a.detector)
    out = Path(a.out)
    show = not a.no_progress and root
    notes: list[str] = []
    command = ("python -m bench.table1 " + shlex.join(argv_list)).strip()
    if context.world_size > 1:
        command = f"torchrun --nproc-per-node {context.world_size} -m bench.table1 {shlex.join(argv_list)}".strip()
    csv_path = out / CSV_NAME
    record, earlier = None, {}
    if root:
        out.mkdir(parents=True, exist_ok=True)
        record = run_record(a, out, command, device, context.world_size)
        earlier = read_csv(csv_path) if a.resume and csv_path.is_file() else {}
        save_record(record, out)
    resumed_keys = distributed.broadcast(set(earlier), context)

    estimators = []
    for name in dict.fromkeys(a.estimators):
        if name in METHODS:
            estimators.append(name)
        else:
            notes.append(f"estimator `{name}` skipped: not in warpdrr.register.METHODS (registered: {sorted(METHODS)})")
    models, start_notes = load_initializers(a.starts, a.ranges, Path(a.checkpoints), geometry, device)
    for (pose_range, start), why in start_notes.items():
        notes.append(f"{LABELS[start]} start skipped in the {pose_range} range: {why}")

    volumes = {f"phantom-{s}": warpdrr.pelvis_phantom(s, shape=a.shape).to(device) for s in warpdrr.phantom.TEST_SUBJECTS}
    sources = ["phantom"]
    ct_path = Path(a.ct) if a.ct else DEFAULT_CT
    labels_path = Path(a.ct_labels) if a.ct_labels else (DEFAULT_CT_LABELS if a.ct is None else None)
    if a.real_ct_cases > 0:
        if ct_path.is_file() and (labels_path is None or labels_path.is_file()):
            keep = TOTALSEGMENTATOR_PELVIS if labels_path is not None else None
            volumes["real-ct"] = warpdrr.load_ct(ct_path, labels=labels_path, keep=keep, shape=a.shape).to(device)
            sources.append("real_ct")
        else:
            notes.append(f"real-CT rows skipped: {ct_path} or {labels_path} not found")

    if estimators:
        missing = warm_up(volumes[f"phantom-{warpdrr.phantom.TEST_SUBJECTS[0]}"], geometry, estimators, models, device)
        for name, why in missing.items():
            notes.append(f"estimator `{name}` skipped: {why}")
        estimators = [name for name in estimators if name not in missing]

    cases_by: dict = {}
    runs: dict = {}
    plan = [(src, r) for src in sources for r in a.ranges]
    n_of = {"phantom": a.cases, "real_ct": a.real_ct_cases}
    total = sum(n_of[src] * len(estimators) * len([s for s in a.starts if s == "original" or (r, s) in models])
                for src, r in plan)
    bar = tqdm(total=total, desc="register", unit="case", disable=not show)
    # estimator -> seconds per case of its latest run (resumed ones included), for --time-budget
    per_case: dict[str, float] = {}
    pending: list[tuple] = []
    last_write = time.perf_counter()
    for source, pose_range in plan:
        cases = make_cases(source, pose_range, n_of[source], a.seed, volumes, geometry, device)
        cases_by[(source, pose_range)] = cases
        for start in a.starts:
            if start != "original" and (pose_range, start) not in models:
                continue
            starts = predict_starts(cases, models.get((pose_range, start)), a.batch, device) if root else None
            init, init_s = distributed.broadcast(starts, context)  # every rank registers from rank 0's starts
            runs[(source, pose_range, "initializer", start)] = Run(
                source, pose_range, "initializer", start, init, init, _errors(init, cases), None,
                ["theta0"] * len(cases), init_s)
            for estimator in estimators:
                key = (source, pose_range, estimator, start)
                if key in resumed_keys:
                    if root:
                        runs[key] = resumed_run(earlier[key], key, cases, init, csv_path)
                        # its recorded call time per case (one device's), as the guess for this estimator's next run
                        seconds = float((runs[key].wall_s - init_s).sum()) / len(cases) / context.world_size
                        per_case[estimator] = max(seconds, 0.0)
                    bar.update(len(cases))
                    continue
                if a.time_budget is not None:
                    known = distributed.broadcast(per_case, context)
                    # an estimator not timed yet: thrice the slowest one that was (a learned similarity
                    # costs more per iteration than the Intensity's)
                    guess = len(cases) * known.get(estimator, UNTIMED_FACTOR * max(known.values(), default=0.0))
                    late = distributed.broadcast(time.perf_counter() - t_start + guess > a.time_budget, context)
                    if late:
                        pending.append(key)
                        bar.update(len(cases))
                        continue
                bar.set_postfix_str(f"{source} {pose_range} {estimator} {LABELS[start]}")
                t_run = time.perf_counter()
                gathered = register_cases(cases, estimator, init, a.batch, device, geometry, a.max_iters, bar, context)
                per_case[estimator] = (time.perf_counter() - t_run) / len(cases)
                if root:
                    pose, iters, status, wall = gathered
                    runs[key] = Run(source, pose_range, estimator, start, init, pose, _errors(pose, cases), iters,
                                    status, wall + init_s)
                    if time.perf_counter() - last_write >= CSV_EVERY_S:
                        write_csv(csv_path, runs, cases_by)
                        last_write = time.perf_counter()
    bar.close()
    if not root:
        distributed.teardown(context)
        return 0
    # Order runs: source, range, estimator (initializer first), start, for the CSV.
    order = {k: i for i, k in enumerate(["initializer", *estimators])}
    runs = dict(sorted(runs.items(), key=lambda kv: (sources.index(kv[0][0]), a.ranges.index(kv[0][1]),
                                                       order[kv[0][2]], a.starts.index(kv[0][3]))))
    tests = tests_for(runs)

    from . import table1_figures as figs
    from .table1_report import read_it

    written = []
    write_csv(csv_path, runs, cases_by)
    written.append(csv_path)
    fig2 = figs.figure2(runs, tests, sources, a.ranges, estimators, out / "table1_fig2.png")
    fig3 = None
    if estimators:
        fig3 = figs.figure3(runs, cases_by, geometry, estimators[0], a.ranges, device, out / "table1_fig3.png")
    for f in (fig2, fig3):
        if f is not None:
            written.append(f["path"])
    elapsed = time.perf_counter() - t_start

    record["invocations"][-1]["seconds"] = round(elapsed, 1)
    save_record(record, out)
    reg_runs = [r for k, r in runs.items() if k[2] != "initializer"]
    n_resumed = sum(1 for r in reg_runs if r.extra.get("resumed"))
    lr = DEFAULT_LEARNING_RATES["sgd"]
    invocations = record["invocations"]
    if len(invocations) == 1:
        made_by = [f"- command: `{command}`"]
    else:
        made_by = [f"- made by {len(invocations)} invocations with the same settings, each continuing the last "
                   f"(`--resume`; {n_resumed} of {len(reg_runs)} registration runs came from earlier ones):"]
        made_by += [f"  - `{inv['command']}`, {inv['started']}, "
                    + (f"{inv['seconds']:.0f} s" if inv.get("seconds") is not None else "stopped before it finished")
                    + f" on {inv.get('processes', 1)} process(es)"
                    for inv in invocations]
    lines = [
        "# Table 1 reproduction: naive vs learned registration starts",
        "",
        *([a.note, ""] if a.note else []),
        *made_by,
        f"- machine: {machine_description(device)}; device `{device}`",
        f"- versions: {versions('numpy', 'scipy', 'matplotlib')}",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}; this invocation {elapsed:.0f} s "
        f"on {context.world_size} process(es), one per device",
        *rate_lines(runs, sources, context.world_size),
        f"- test cases: {a.cases} per range of the test phantoms `warpdrr.pelvis_phantom(s, shape={a.shape})`, "
        f"s = 20..24 in turn"
        + (f"; {a.real_ct_cases} per range of the real CT `{ct_path.name}` ("
           + (f"TotalSegmentator labels {list(TOTALSEGMENTATOR_PELVIS)} of `{labels_path.name}`" if labels_path
              else "no label map: the whole CT, soft tissue included")
           + f", resampled to {a.shape}^3)" if "real_ct" in sources else "")
        + f"; poses uniform in the range, seed {a.seed}; the same targets for every start and estimator",
        f"- geometry: Geometry.paper() (sdd 1020 mm, sid 800 mm, 128 px of 2.176 mm) at a {a.detector}x{a.detector} "
        f"detector over the same field of view ({geometry.pixel_size:.4g} mm pixels), ray step {a.step} mm",
        f"- registration: `warpdrr.register(method=<estimator>, similarity='{SIMILARITY}')` with the default "
        f"schedule: SGD momentum 0.9, lr_rot {lr[0]} rad, "
        f"lr_trans {lr[1]} mm (the authors' {AUTHORS_LR[0]} rad and {AUTHORS_LR[1]:.1f} mm), 'increment' rotation "
        f"parameterisation, stop when std of the last 10 losses < 1e-4 from iteration 10, at most {a.max_iters} "
        f"iterations; {a.batch} cases of one CT per call",
        "- starts: Original = zero pose; Proposed = `Initializer.predict` of the checkpoint trained on the same range:",
    ]
    for (pose_range, start), model in sorted(models.items(), key=lambda kv: (kv[0][0], a.starts.index(kv[0][1]))):
        m = model.metadata
        unknown = lambda key: "unknown" if m.get(key) is None else m[key]  # noqa: E731
        lines.append(f"  - {pose_range} {LABELS[start]}: `{Path(m['_path']).name}`, {unknown('epochs')} epochs of "
                     f"{unknown('samples')} DRRs, ImageNet start: {'yes' if m.get('imagenet') else 'no'}, "
                     f"validation MSE {unknown('val_loss')}, trained "
                     f"on {unknown('device')}")
    lines += similarity_lines(estimators)
    if pending:
        notes.append(
            f"**incomplete**: {len(pending)} registration runs were not started within --time-budget "
            f"{a.time_budget:g} s: " + ", ".join(f"{src} {r} {ESTIMATOR_LABELS.get(e, e)} ({LABELS[st]})"
                                                  for src, r, e, st in pending)
            + "; the same command with --resume runs only those")
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    lines += [
        "",
        "Cells: ours (paper's Table 1) for the paper's six columns. Errors are per-axis Euler errors in degrees "
        "and mm (`warpdrr.metrics.pose_errors`): RMSE = mean over cases of each case's sqrt(mean of its 3 squared "
        "errors); MAE = mean absolute error per parameter (rot. over rx, ry, rz; xy over tx, ty; z = tz, the beam "
        "axis). \"authors' sum\" columns are what the authors' code prints as MAE: the *sum* of the three absolute "
        "components (rotation: of the difference of angle-axis vectors, degrees). geodesic rot. = angle of "
        "R_est^T R_true; trans. dist. = ||t_est - t_true||; mTRE over up to 4,096 bone voxels of the case's CT; "
        f"success = mTRE < {SUCCESS_THRESHOLD_MM:g} mm. Initializer rows score theta0 itself (no registration); "
        "their wall time is the initializer's predict time. Registration wall time per case = the batched call's "
        "wall time / its cases, plus the start's predict time.",
    ]
    for source in sources:
        for pose_range in a.ranges:
            lines += ["", f"## {RANGE_TITLES[pose_range]}: {SOURCES[source]}", ""]
            lines += table_rows(runs, source, pose_range, estimators, a.starts, start_notes, frozenset(pending))
    lines += ["", "## Paired one-tailed t-tests (Original minus Proposed > 0)", "",
              "Per-case differences on the same targets, `scipy.stats.ttest_rel(original, proposed, "
              f"alternative='greater')`; * marks p < {SIGNIFICANCE:g} (the paper's Figure 2 mark). "
              "Positive differences mean the learned start helped.", ""]
    lines += test_table(tests) if tests else ["(no Proposed start ran: nothing to test)"]
    lines += ["", "## Figures", ""]
    if fig2 is not None:
        lines += [f"![Figure 2]({fig2['path'].name})", "", fig2["caption"], ""]
    if fig3 is not None:
        lines += [f"![Figure 3]({fig3['path'].name})", "", fig3["caption"], ""]
    if fig2 is None and fig3 is None:
        lines += ["(none: no Proposed start or no estimator ran)", ""]
    lines += ["## Read it", "", read_it(runs, tests, sources, a.ranges, estimators, a.starts, models, a), ""]
    md = out / "table1.md"
    md.write_text("\n".join(lines))
    written.insert(0, md)
    for path in written:
        size = path.stat().st_size
        print(f"wrote {path} ({size / 1e6:.2f} MB)")
        if size >= 16e6:  # the GPU machine returns files under 16 MB only
            print(f"warning: {path.name} is {size / 1e6:.1f} MB, over 16 MB: rerun with fewer --cases", file=sys.stderr)
    print(f"total {elapsed:.0f} s" + (f"; {len(pending)} runs left for --resume" if pending else ""))
    distributed.teardown(context)
    return 0


if __name__ == "__main__":
    sys.exit(main())
