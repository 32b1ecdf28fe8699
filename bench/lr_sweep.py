"""Learning-rate / parameterisation sweep for the Intensity estimator on the TRAINING phantoms.

Each configuration registers the same cases (DRR targets at Gao-range poses of training subjects,
from the identity start and/or near starts, see bench/intensity.py) and reports iterations, errors
and success rate. The defaults of ``warpdrr.register`` (DEFAULT_LEARNING_RATES, rotation
"increment") are chosen from this table; test subjects are never used here.

    python -m bench.lr_sweep --device cuda --cases 10                  # 20 subjects x 10 cases
    python -m bench.lr_sweep --device cpu --subjects 0 5 10 15 --cases 2 --detector 64 --shape 64 --step 2

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``).
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

import warpdrr
from bench import report
from bench.intensity import STARTS, make_cases, markdown_table, row, run_cases

TITLE = "Learning rates and pose parameterisation (training phantoms)"
HOW_MEASURED = """\
Made by `python -m bench.lr_sweep`; one section per configuration, the newest run of it. Each setting
(optimizer, rotation parameterisation, learning rates) registers the same cases: DRR targets of the
TRAINING phantoms at Gao-range poses, from the zero start and/or near starts (as `bench.intensity`).
The stopping rule is the authors' (std(last 10) < 1e-4 from iteration 10) with the authors' `grad_ncc`.
Learning-rate units: rotation parameters in radians, translation in mm (the authors' SGD lr 0.002
on t / 149.25 mm equals lr_trans 44.6 here). Success: mTRE < 10 mm.
"""

# (label, register kwargs). The authors' SGD lr 0.002 on (angle-axis rad, t / 149.25 mm) is
# lr_rot 0.002, lr_trans 0.002 * 149.25**2 = 44.6 in our (rad, mm) units.
CONFIGS = [
    ("sgd increment 0.001 / 22.3", dict(optimizer="sgd", rotation="increment", lr_rot=0.001, lr_trans=22.3)),
    ("sgd increment 0.002 / 44.6 (authors')", dict(optimizer="sgd", rotation="increment", lr_rot=0.002, lr_trans=44.6)),
    ("sgd increment 0.004 / 89.1", dict(optimizer="sgd", rotation="increment", lr_rot=0.004, lr_trans=89.1)),
    ("sgd increment 0.008 / 178", dict(optimizer="sgd", rotation="increment", lr_rot=0.008, lr_trans=178.0)),
    ("sgd increment 0.002 / 178", dict(optimizer="sgd", rotation="increment", lr_rot=0.002, lr_trans=178.0)),
    ("sgd increment 0.008 / 44.6", dict(optimizer="sgd", rotation="increment", lr_rot=0.008, lr_trans=44.6)),
    ("sgd increment 0.016 / 44.6", dict(optimizer="sgd", rotation="increment", lr_rot=0.016, lr_trans=44.6)),
    ("sgd increment 0.008 / 89.1", dict(optimizer="sgd", rotation="increment", lr_rot=0.008, lr_trans=89.1)),
    ("sgd axis_angle 0.002 / 44.6", dict(optimizer="sgd", rotation="axis_angle", lr_rot=0.002, lr_trans=44.6)),
    ("sgd euler 0.002 / 44.6", dict(optimizer="sgd", rotation="euler", lr_rot=0.002, lr_trans=44.6)),
    ("sgd axis_angle 0.008 / 44.6", dict(optimizer="sgd", rotation="axis_angle", lr_rot=0.008, lr_trans=44.6)),
    ("sgd euler 0.008 / 44.6", dict(optimizer="sgd", rotation="euler", lr_rot=0.008, lr_trans=44.6)),
    ("adam increment 0.005 / 0.5", dict(optimizer="adam", rotation="increment", lr_rot=0.005, lr_trans=0.5)),
    ("adam increment 0.01 / 1.0", dict(optimizer="adam", rotation="increment", lr_rot=0.01, lr_trans=1.0)),
    ("adam increment 0.02 / 2.0", dict(optimizer="adam", rotation="increment", lr_rot=0.02, lr_trans=2.0)),
]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--cases", type=int, default=10, help="cases per training subject and start")
    p.add_argument("--subjects", type=int, nargs="+", default=list(warpdrr.phantom.TRAIN_SUBJECTS))
    p.add_argument("--detector", type=int, default=128)
    p.add_argument("--shape", type=int, default=128)
    p.add_argument("--step", type=float, default=1.0)
    p.add_argument("--starts", nargs="+", default=["identity"], choices=STARTS)
    p.add_argument("--configs", nargs="+", type=int, default=None, help="indices into CONFIGS (default all)")
    p.add_argument("--max-iters", type=int, default=300)
    p.add_argument("--seed", type=int, default=1, help="differs from bench.intensity's seed 0")
    p.add_argument("--out", default="bench/results/learning_rates.md", help="results file to write the run's section into")
    p.add_argument("--note", default="", help="a line under the section's header")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    test = set(warpdrr.phantom.TEST_SUBJECTS).intersection(args.subjects)
    if test:
        sys.exit(f"error: subjects {sorted(test)} are test subjects; tune on training subjects only")
    if args.cases < 1:
        sys.exit("error: --cases must be at least 1")
    out = report.check_output(args.out, TITLE)
    configs = CONFIGS if args.configs is None else [CONFIGS[i] for i in args.configs]
    device = torch.device(args.device)
    geometry = warpdrr.Geometry.paper(step=args.step).with_detector(args.detector)
    started = time.perf_counter()
    tables = []
    for start in args.starts:
        cases = make_cases(args.subjects, args.cases, start, args.seed)
        rows = []
        for label, kwargs in configs:
            errors, iterations, wall = run_cases(cases, geometry, device, args.shape, max_iters=args.max_iters, **kwargs)
            r = row(errors, iterations)
            rows.append((label, r))
            print(f"[{start}] {label}: iters {r['iterations']:.0f}, rot RMSE {r['rot_rmse']:.2f}, "
                  f"trans RMSE {r['trans_rmse']:.2f}, success {r['success_rate']:.0%} ({wall:.0f} s)", flush=True)
        tables += ["", f"### start: {start}", "",
                   *markdown_table(rows, "optimizer, rotation, lr_rot (rad) / lr_trans (mm)")]
    lines = report.run_header(device, report.command("bench.lr_sweep", argv), seconds=time.perf_counter() - started)
    lines += [
        f"- Cases: training subjects {args.subjects}, {args.cases} each, Gao range, detector {args.detector}^2 "
        f"(Geometry.paper() field of view), phantom {args.shape}^3, step {args.step} mm, at most {args.max_iters} "
        "iterations.",
        *(["", args.note] if args.note else []),
        *tables,
    ]
    heading = (f"{'GPU' if device.type == 'cuda' else 'CPU'}, detector {args.detector}^2, phantom {args.shape}^3, "
               f"step {args.step:g} mm, {args.cases} cases per subject and start")
    report.write_section(out, TITLE, HOW_MEASURED, heading,
                         report.configuration("lr_sweep", args, ignore=("out", "note")), lines)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
