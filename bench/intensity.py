"""Intensity registration (DRR + the authors' gradient NCC) on the built-in pelvis phantoms.

Targets are DRRs of a phantom at poses drawn uniformly from a pose range (the paper's Gao range by
default: rotations in [-20, 20] deg, translations in [-30, 30] mm per parameter). Two starts:

* ``identity``: the zero pose, the paper's "(Original)" initialisation;
* ``near``: the truth plus an independent uniform offset per parameter within +-5 deg / +-10 mm.

Reported per start: mean iterations, rotation / translation RMSE and MAE (per-axis Euler errors, as
the paper), the authors' summed-component "MAE", geodesic rotation error, mTRE over bone voxels of
the phantom and the success rate (mTRE < 10 mm). All cases of a subject run as one batch.

    python -m bench.intensity --device cuda --cases 40                      # 200 cases per start
    python -m bench.intensity --device cpu --cases 2 --detector 48 --shape 64 --out /tmp/intensity.md

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``).
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

import warpdrr
from bench import report
from warpdrr.metrics import bone_points, pose_errors, summarize
from warpdrr.register import Schedule

TITLE = "Intensity registration on the test phantoms"
HOW_MEASURED = """\
Made by `python -m bench.intensity` (its module docstring says what is measured); one section per
configuration, the newest run of it. Targets are DRRs of the test phantoms at poses drawn uniformly
in the range; starts: the zero pose ("identity", the paper's Original) and the truth plus a uniform
offset within +-5 deg / +-10 mm per parameter ("near"). Registration: `warpdrr.register` defaults
(the authors' `grad_ncc`, SGD with momentum 0.9, the stopping rule std(last 10) < 1e-4 from iteration
10). Errors are per-axis Euler errors (as the paper), RMSE averaged per case; mTRE over the
phantom's bone voxels; success: mTRE < 10 mm.
"""

STARTS = ("identity", "near")
NEAR_ROT_DEG, NEAR_TRANS_MM = 5.0, 10.0


def make_cases(subjects, per_subject: int, start: str, seed: int, pose_range: str = "gao"):
    """{subject: (truth (n, 6), init (n, 6))}, reproducible from ``seed``; independent of the device."""
    if start not in STARTS:
        raise ValueError(f"unknown start {start!r}: choose one of {STARTS}")
    cases = {}
    for subject in subjects:
        g = torch.Generator().manual_seed(seed * 1000 + int(subject))
        truth = warpdrr.sample_poses(per_subject, pose_range, generator=g)
        if start == "identity":
            init = torch.zeros_like(truth)
        else:
            init = warpdrr.perturb_poses(truth, NEAR_ROT_DEG, NEAR_TRANS_MM, g)
        cases[int(subject)] = (truth, init)
    return cases


def run_cases(cases, geometry, device, shape: int, **register_kwargs):
    """Register every case; returns (errors dict concatenated over subjects, iterations, wall seconds).
    ``register_kwargs`` are :class:`warpdrr.register.Schedule` fields."""
    all_errors, iterations, wall = [], [], 0.0
    for subject, (truth, init) in cases.items():
        volume = warpdrr.pelvis_phantom(subject, shape=shape).to(device)
        truth_d, init_d = truth.to(device), init.to(device)
        with torch.no_grad():
            target = warpdrr.render(volume, truth_d, geometry)
        t0 = time.perf_counter()
        result = warpdrr.register(volume, target, geometry, init_d, schedule=Schedule(**register_kwargs))
        wall += time.perf_counter() - t0
        points = bone_points(volume)
        all_errors.append(pose_errors(result.pose, truth_d, points))
        iterations.append(result.iterations.double())
    errors = {k: torch.cat([e[k].cpu() for e in all_errors]) for k in all_errors[0]}
    return errors, torch.cat(iterations), wall


def row(errors, iterations) -> dict:
    s = summarize(errors)
    s["iterations"] = float(iterations.mean())
    return s


COLUMNS = [
    ("cases", "cases", "{:d}"),
    ("iterations", "mean iters", "{:.1f}"),
    ("rot_rmse", "rot RMSE (deg)", "{:.2f}"),
    ("trans_rmse", "trans RMSE (mm)", "{:.2f}"),
    ("rot_mae", "rot MAE (deg)", "{:.2f}"),
    ("xy_mae", "xy MAE (mm)", "{:.2f}"),
    ("z_mae", "z MAE (mm)", "{:.2f}"),
    ("authors_rot_mae_sum", "authors' rot sum (deg)", "{:.2f}"),
    ("authors_trans_mae_sum", "authors' trans sum (mm)", "{:.2f}"),
    ("geodesic_deg", "geodesic (deg)", "{:.2f}"),
    ("mtre_median", "median mTRE (mm)", "{:.2f}"),
    ("success_rate", "success (mTRE<10 mm)", "{:.0%}"),
]


def markdown_table(rows: list[tuple[str, dict]], first: str) -> list[str]:
    """The errors table: one row per (label, :func:`row` result), ``first`` naming the label column."""
    return report.table([first] + [c[1] for c in COLUMNS],
                        ([name] + [fmt.format(r[key]) for key, _, fmt in COLUMNS] for name, r in rows))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--cases", type=int, default=40, help="cases per test subject and start")
    p.add_argument("--detector", type=int, default=128, help="detector pixels per side (same field of view)")
    p.add_argument("--shape", type=int, default=128, help="phantom voxels per side")
    p.add_argument("--step", type=float, default=1.0, help="ray sampling step, mm")
    p.add_argument("--subjects", type=int, nargs="+", default=list(warpdrr.phantom.TEST_SUBJECTS))
    p.add_argument("--starts", nargs="+", default=list(STARTS), choices=STARTS)
    p.add_argument("--range", default="gao", choices=sorted(warpdrr.POSE_RANGES))
    p.add_argument("--max-iters", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench/results/intensity.md", help="results file to write the run's section into")
    p.add_argument("--note", default="", help="a line under the section's header (e.g. 'CPU-sized run')")
    return p.parse_args(argv)


def heading(args, device: torch.device) -> str:
    """A section's heading: the device and the problem's size."""
    return (f"{'GPU' if device.type == 'cuda' else 'CPU'}, {args.range} range, detector {args.detector}^2, "
            f"phantom {args.shape}^3, step {args.step:g} mm")


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.cases < 1:
        sys.exit("error: --cases must be at least 1")
    out = report.check_output(args.out, TITLE)
    device = torch.device(args.device)
    geometry = warpdrr.Geometry.paper(step=args.step).with_detector(args.detector)
    started = time.perf_counter()
    rows = []
    for start in args.starts:
        cases = make_cases(args.subjects, args.cases, start, args.seed, args.range)
        errors, iterations, wall = run_cases(cases, geometry, device, args.shape, max_iters=args.max_iters)
        r = row(errors, iterations)
        r["wall"] = wall
        rows.append((start, r))
        print(f"{start}: {r['cases']} cases, {r['iterations']:.1f} iters, success {r['success_rate']:.0%}, "
              f"{wall:.1f} s", flush=True)
    lines = report.run_header(device, report.command("bench.intensity", argv), seconds=time.perf_counter() - started)
    lines += [
        f"- Cases: subjects {args.subjects}, pose range {args.range!r}, {args.cases} per subject and start, "
        f"detector {args.detector}^2 (field of view of Geometry.paper()), phantom {args.shape}^3, step {args.step} mm, "
        f"at most {args.max_iters} iterations.",
        *(["", args.note] if args.note else []),
        "",
        *markdown_table(rows, "start"),
        "",
        "Registration wall time (all subjects, batched per subject): "
        + ", ".join(f"{name} {r['wall']:.1f} s" for name, r in rows),
    ]
    report.write_section(out, TITLE, HOW_MEASURED, heading(args, device),
                         report.configuration("intensity", args, ignore=("out", "note")), lines)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
