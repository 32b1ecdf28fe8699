"""Registration of the real CT against simulated radiographs: the paper's Intensity against the default.

Cases: ``--cases`` poses uniform in each ``--ranges`` range (``warpdrr.sample_poses``, seeded per
range), the real CT in ``../shared/data/pelvis-ct/`` (``bench.xray_cases.load_real_ct``: the bone-only
segmentation and the whole CT on one grid). Targets: ``warpdrr.simulate_xray`` of the whole CT at each
realism level of ``warpdrr.simulate.REALISM_LEVELS`` ("clean": bone-only DRR-like; "noisy": whole CT,
quantum noise, blur; "full": plus scatter, beam hardening, 50 mm beyond the cut faces, tone curve).
Starts:

* ``zero``: the zero pose;
* ``cohort``: ``init_net.pretrained("1", range)`` on the target simulated at the checkpoint's geometry;
* ``near``: truth + uniform +-10 deg / +-15 mm per axis;
* ``patient``: a patient-specific initializer (``init_net.fit``) given by ``--patient-checkpoint
  RANGE=PATH``, trained for this bench's whole-CT volume (``python -m bench.patient_initializer
  --ct CT --ct-labels LABELS --shape N``; another volume's is refused: its poses are in that
  volume's frame); its rows are left out (and said so) when none is given.

Estimators: ``paper`` (``method="intensity", similarity="grad_ncc"`` on the bone-only volume, the
paper's Intensity), ``default`` (``warpdrr.register``'s ``DEFAULT_METHOD`` with its defaults on
the whole CT, see docs/estimator.md) and, at the "clean" level only (bone-only targets),
``default-bone``: the default on the bone-only volume; ``refine`` (only when named) the default with
``levels=REFINE_LEVELS`` on the whole CT, ``best-of`` (only when named) ``register_best_of`` with
its default candidates, and ``best-of-restarts`` the same from ``RESTART_OFFSETS`` too. Each start
also gets an initializer-only row. Reported per range, level, start and estimator: success (mTRE <
10 mm on bone points, ``warpdrr.metrics``), rotation and translation RMSE (mean of per-case RMSE),
median mTRE, median iterations, registration seconds per case (batches of ``--batch`` cases
together, so a case's share of the batch's wall time).

    python -m bench.realism --device cuda                               # bench/results/realism.md, .csv, .png
    python -m bench.realism --device cpu --cases 8 --detector 32 --shape 48 --step 3 --levels full \\
        --ranges gao --out /tmp/realism/realism.md

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``); the
CSV (one row per range, level, start, estimator) and the figure are written beside it, named after
``--out``, the ranges and (when not all of them) the starts and the levels, e.g. ``realism_gao.csv``,
``realism_extended_full.csv``.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from pathlib import Path

import torch

import warpdrr
from bench import report
from bench.xray_cases import DEFAULT_CT, DEFAULT_LABELS, initializer_errors, load_real_ct, near_starts, points_of, run_estimator, summary, targets
from warpdrr.outputs import atomic_write, atomic_write_text, check_output
from warpdrr.register.best_of import DEFAULT_CANDIDATES, RESTART_OFFSETS
from warpdrr.register.masks import LOW_CLEAR_FRACTION, cut_faces
from warpdrr.register.xray_method import REFINE_LEVELS

TITLE = "Registration against simulated radiographs of the real CT"
LOW_CLEAR = f"{100 * LOW_CLEAR_FRACTION:.0f} %"
HOW_MEASURED = f"""\
Made by `python -m bench.realism` (its module docstring says what is measured); one section per
configuration, the newest run of it. Targets: `warpdrr.simulate_xray` of the whole real CT at the
realism levels of `warpdrr.simulate.REALISM_LEVELS`. "paper": `method="intensity",
similarity="grad_ncc"` on the bone-only volume; "default": `warpdrr.register.DEFAULT_METHOD` on the
whole CT (docs/estimator.md); "default-bone" (clean level only): the same on the bone-only volume.
"start only" rows score the start itself; "patient" starts come from an initializer trained for
this volume (`bench.patient_initializer --ct-labels`). Success: mTRE < 10 mm on bone points; RMSE:
mean over cases of the per-case RMSE of three axes (degrees, mm). Where a section has them, the last
two columns split the success by view: cases whose true pose leaves under {LOW_CLEAR} of the detector
clear of the anatomy beyond the CT's cut faces (`CutFaces.clear_fraction`), and the others.
"""

STARTS = ("zero", "cohort", "near", "patient")
# name -> (moving volume, register keyword arguments, the levels it runs at: None for all). The
# "clean" level's targets show bone only (a bone-segmented CT), so the default there also runs on the
# bone-only volume, the one that matches what the target shows (docs/estimator.md).
ESTIMATORS = {
    "paper": ("bone", dict(method="intensity", similarity="grad_ncc"), None),
    "default": ("whole", dict(), None),
    "default-bone": ("bone", dict(), ("clean",)),
    # Not run unless named: the levels offered for starts near the truth, and register_best_of.
    "refine": ("whole", dict(levels=REFINE_LEVELS), None),
    "best-of": ("whole", dict(candidates=DEFAULT_CANDIDATES), None),
    "best-of-restarts": ("whole", dict(candidates=DEFAULT_CANDIDATES, offsets=RESTART_OFFSETS), None),
}
DEFAULT_ESTIMATORS = ["paper", "default", "default-bone"]
_RANGE_SEED = {"gao": 2124, "extended": 2125}


def _patient(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected RANGE=PATH, got {text!r}")
    name, path = text.split("=", 1)
    if name not in warpdrr.POSE_RANGES:
        raise argparse.ArgumentTypeError(f"unknown pose range {name!r}: choose from {sorted(warpdrr.POSE_RANGES)}")
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"no checkpoint file {path!r}")
    return name, path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--cases", type=int, default=512, help="cases per range (default 512)")
    p.add_argument("--ranges", nargs="+", default=list(warpdrr.POSE_RANGES), choices=list(warpdrr.POSE_RANGES))
    p.add_argument("--levels", nargs="+", default=list(warpdrr.simulate.REALISM_LEVELS),
                   choices=list(warpdrr.simulate.REALISM_LEVELS))
    p.add_argument("--starts", nargs="+", default=list(STARTS), choices=list(STARTS))
    p.add_argument("--estimators", nargs="+", default=DEFAULT_ESTIMATORS, choices=list(ESTIMATORS),
                   help=f"default {' '.join(DEFAULT_ESTIMATORS)}; refine: levels=REFINE_LEVELS; "
                        "best-of: register_best_of; best-of-restarts: also from RESTART_OFFSETS")
    p.add_argument("--patient-checkpoint", type=_patient, action="append", default=[], metavar="RANGE=PATH",
                   help="a patient-specific initializer (init_net.fit) for RANGE; repeat for each range")
    p.add_argument("--detector", type=int, default=128, help="detector pixels per side (paper field of view)")
    p.add_argument("--shape", type=int, default=128, help="CT voxels per side")
    p.add_argument("--step", type=float, default=1.0, help="ray-march step, mm")
    p.add_argument("--batch", type=int, default=512, help="cases registered together")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ct", default=str(DEFAULT_CT), help="the CT (NIfTI); default ../shared/data/pelvis-ct/")
    p.add_argument("--ct-labels", default=str(DEFAULT_LABELS), help="its TotalSegmentator label map")
    p.add_argument("--out", default=str(report.ROOT / "bench" / "results" / "realism.md"))
    a = p.parse_args(argv)
    if a.cases < 1 or a.batch < 1:
        p.error("--cases and --batch must be positive")
    for name in ("ct", "ct_labels"):
        if not Path(getattr(a, name)).is_file():
            p.error(f"--{name.replace('_', '-')}: no file {getattr(a, name)!r}")
    return a


def _initializer(start: str, pose_range: str, patients: dict, device, whole):
    """(Initializer or None, why not); SystemExit naming the file for a patient checkpoint trained for
    a volume other than ``whole`` (the volume later passed to ``predict``, so its hash is computed once)."""
    import warnings

    import init_net

    if start == "cohort":
        try:
            return init_net.pretrained("1", pose_range, device=device), None
        except FileNotFoundError as error:
            return None, str(error).splitlines()[0]
    if pose_range not in patients:
        return None, f"no --patient-checkpoint {pose_range}=PATH given"
    net = init_net.Initializer.load(patients[pose_range], device=device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the refusal below says it in one line
        fits = net.check_volume(whole)
    if not fits or not net.metadata.get("ct"):
        raise SystemExit(f"bench.realism: --patient-checkpoint {pose_range}={patients[pose_range]} was not trained for "
                         "this bench's volume (its poses are in that volume's frame): train it with python -m "
                         "bench.patient_initializer --ct CT --ct-labels LABELS --shape N, as this run loads them")
    return net, None


def _patient_note(pose_range: str, path: str, metadata: dict) -> str:
    """The line saying how a patient-specific checkpoint was trained (its own record)."""
    m = metadata
    start, steps = f"from {m.get('init')}", "steps"
    if m.get("init") == "file":
        start = f"trained on from `{m.get('init_file')}`, SHA-256 {str(m.get('init_sha256'))[:12]}..."
        steps = "further steps"
    return (f"patient start, {pose_range} range: `{Path(path).name}` (`init_net.fit`, variant {m.get('variant')}, "
            f"{start}), {m.get('steps')} {steps} on {m.get('samples_seen')} simulated radiographs in "
            f"{m.get('train_seconds')} s on {m.get('device')}; validation RMSE {m.get('val_rot_rmse_deg', float('nan')):.2f} "
            f"deg / {m.get('val_trans_rmse_mm', float('nan')):.2f} mm.")


def _predict(net, whole, truth, level, seed, batch) -> torch.Tensor:
    """The initializer's poses on the targets simulated at its own geometry."""
    out = []
    for i in range(0, truth.shape[0], batch):
        images = targets(whole, truth[i:i + batch], net.geometry, level, seed + i)
        with torch.no_grad():
            out.append(net.predict(images, volume=whole).cpu())
    return torch.cat(out)


def split_by_view(mtre: torch.Tensor, covered: torch.Tensor, threshold_mm: float = 10.0) -> dict:
    """Success (mTRE < threshold) among the cases whose view the cut faces cover (``covered``, (B,)
    bool) and among the others; NaN for a group without a case."""
    ok = mtre < threshold_mm
    share = lambda group: float(ok[group].float().mean()) if bool(group.any()) else float("nan")
    return {"covered_cases": int(covered.sum()), "success_covered": share(covered), "success_other": share(~covered)}


def percent(value: float) -> str:
    return "-" if value != value else f"{100 * value:.1f} %"


def _figure(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ranges = list(dict.fromkeys(r["range"] for r in rows))
    fig, axes = plt.subplots(1, len(ranges), figsize=(6.5 * len(ranges), 4.2), squeeze=False)
    for ax, pose_range in zip(axes[0], ranges):
        mine = [r for r in rows if r["range"] == pose_range and r["estimator"] != "start only"]
        groups = list(dict.fromkeys((r["level"], r["start"]) for r in mine))
        names = list(dict.fromkeys(r["estimator"] for r in mine))
        width = 0.8 / max(len(names), 1)
        for n, name in enumerate(names):
            values = [next((100 * r["success"] for r in mine if (r["level"], r["start"]) == g and r["estimator"] == name),
                           0.0) for g in groups]
            ax.bar([g + n * width for g in range(len(groups))], values, width, label=name)
        ax.set_xticks([g + 0.4 - width / 2 for g in range(len(groups))])
        ax.set_xticklabels([f"{lv}\n{st}" for lv, st in groups], fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success (mTRE < 10 mm), %")
        ax.set_title(f"real CT, {pose_range} range")
        ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"), overwrite=True)
    plt.close(fig)


def main(argv=None) -> int:
    a = parse_args(argv)
    out = report.check_output(a.out, TITLE)
    # What the run leaves out or adds: named in the files' names (starts, levels) and in the heading.
    narrowed = {name: chosen for name, chosen, default in (
        ("starts", a.starts, STARTS), ("levels", a.levels, warpdrr.simulate.REALISM_LEVELS),
        ("estimators", a.estimators, DEFAULT_ESTIMATORS)) if list(chosen) != list(default)}
    tag = "_".join([*a.ranges, *narrowed.get("starts", []), *narrowed.get("levels", [])])
    csv_path = check_output(out.with_name(f"{out.stem}_{tag}.csv"), suffixes=(".csv",), overwrite=True, what="CSV")
    png_path = check_output(out.with_name(f"{out.stem}_{tag}.png"), suffixes=(".png",), overwrite=True, what="figure")
    device = torch.device(a.device)
    t_start = time.perf_counter()
    bone, whole = load_real_ct(a.shape, a.ct, a.ct_labels)
    points = points_of(bone)
    volumes = {"bone": bone.to(device), "whole": whole.to(device)}
    whole_dev = volumes["whole"]
    geometry = warpdrr.Geometry.paper(step=a.step).with_detector(a.detector)
    patients = dict(a.patient_checkpoint)
    cuts = cut_faces(whole_dev)  # one extrusion of the whole CT for every range
    notes, rows = [], []
    # Every initializer before any registration, so that a checkpoint for another volume stops the run at once.
    initializers = {(start, r): _initializer(start, r, patients, device, whole_dev)
                    for r in a.ranges for start in a.starts if start in ("cohort", "patient")}
    for pose_range in a.ranges:
        gen = torch.Generator().manual_seed(_RANGE_SEED[pose_range] + a.seed)
        truth = warpdrr.sample_poses(a.cases, pose_range, generator=gen)
        near = near_starts(truth, gen)
        # Views whose rays mostly cross the CT's cut faces: the true pose leaves under
        # LOW_CLEAR_FRACTION of the detector clear of the anatomy beyond them.
        covered = (cuts.clear_fraction(truth.to(device), geometry) < LOW_CLEAR_FRACTION).cpu()
        nets = {}
        for start in a.starts:
            if start in ("cohort", "patient"):
                net, why = initializers[start, pose_range]
                if net is None:
                    notes.append(f"{start} start, {pose_range} range: rows left out ({why}).")
                else:
                    nets[start] = net
                    if start == "patient":
                        notes.append(_patient_note(pose_range, patients[pose_range], net.metadata))
        for level in a.levels:
            seed = a.seed + 1000 * list(warpdrr.simulate.REALISM_LEVELS).index(level)
            target = targets(whole_dev, truth.to(device), geometry, level, seed, a.batch)
            for start in a.starts:
                if start == "zero":
                    init = torch.zeros_like(truth)
                elif start == "near":
                    init = near
                elif start in nets:
                    init = _predict(nets[start], whole_dev, truth.to(device), level, seed, a.batch).to(truth.dtype)
                else:
                    continue
                results = {"start only": initializer_errors(init, truth, points)}
                for name in a.estimators:
                    moving, kwargs, levels = ESTIMATORS[name]
                    if levels is not None and level not in levels:
                        continue
                    results[name] = run_estimator(volumes[moving], target, geometry, init, truth, points, a.batch,
                                                  **kwargs)
                for name, errors in results.items():
                    s = summary(errors)
                    s.update(split_by_view(errors["mtre"], covered))
                    rows.append({"range": pose_range, "level": level, "start": start, "estimator": name, **s})
                    print(f"{pose_range:8s} {level:6s} {start:7s} {name:10s} success {s['success']:.3f} "
                          f"median mTRE {s['mtre_median']:.1f} mm, {s['seconds_per_case']:.3f} s/case", flush=True)
    elapsed = time.perf_counter() - t_start

    columns = ["range", "level", "start", "estimator", "cases", "success", "rot RMSE (deg)", "trans RMSE (mm)",
               "median mTRE (mm)", "median iters", "s / case", f"success, views under {LOW_CLEAR} clear (cases)",
               "success, other views"]
    cells = [[r["range"], r["level"], r["start"], r["estimator"], r["cases"], f"{100 * r['success']:.1f} %",
              f"{r['rot_rmse']:.2f}", f"{r['trans_rmse']:.2f}", f"{r['mtre_median']:.2f}",
              f"{r['iters_median']:.0f}" if r["estimator"] != "start only" else "-",
              f"{r['seconds_per_case']:.3f}" if r["estimator"] != "start only" else "-",
              f"{percent(r['success_covered'])} ({r['covered_cases']})", percent(r["success_other"])] for r in rows]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["range"])
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(csv_path, buffer.getvalue(), overwrite=True)
    if rows:
        _figure(rows, png_path)
    lines = report.run_header(device, report.command("bench.realism", argv), seconds=elapsed)
    lines += ["", f"Real CT at {a.shape}^3 voxels; detector {a.detector} x {a.detector} over the paper's field of view "
              f"(Geometry.paper), step {a.step} mm; {a.cases} cases per range, batches of {a.batch}; seed {a.seed}. "
              f"Per-row CSV: `{csv_path.name}`; figure: `{png_path.name}`.", ""]
    lines += [f"- {note}" for note in notes] + ([""] if notes else [])
    lines += report.table(columns, cells)
    heading = f"{device.type.upper()}, {', '.join(a.ranges)}, {a.detector} x {a.detector}, {a.cases} cases"
    for name in ("levels", "starts", "estimators"):  # so that no two sections read the same
        if name in narrowed:
            heading += f", {name} {'/'.join(narrowed[name])}"
    if a.patient_checkpoint:
        heading += ", patient checkpoint"
    report.write_section(out, TITLE, HOW_MEASURED, heading,
                         report.configuration("realism", a, ignore=("out", "batch", "device", "ct", "ct_labels")), lines)
    print(f"wrote {out}, {csv_path.name}, {png_path.name} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
