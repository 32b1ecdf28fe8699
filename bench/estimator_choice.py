"""Which registration settings work on X-ray-like targets: the measurement behind ``DEFAULT_METHOD``.

Every configuration registers the same cases: simulated radiographs (``warpdrr.simulate_xray`` at
``warpdrr.simulate.REALISM_LEVELS``) of the real CT in ``../shared/data/pelvis-ct/`` (or of a training
phantom, ``--volume phantom-N``) at poses uniform in ``--range`` (default Gao's), from near starts
(truth + up to 10 deg / 15 mm per axis), from the zero pose, and / or from the truth itself (which
tells a biased objective from a narrow capture range: a case that leaves the truth met, at some
pyramid level, an objective whose minimum is elsewhere). Besides the named realism levels,
``--levels`` takes the ablations of ``ABLATIONS`` ("full" less one effect). A configuration names
the moving volume (the bone-only segmentation, the paper's, or the whole CT), the method and its
options; see ``CONFIGS``.
Success: mTRE < 10 mm over bone points of the bone-only volume (``warpdrr.metrics``).

    python -m bench.estimator_choice --device cpu --cases 20 --detector 32 --shape 64 --step 2.5 \\
        --levels full --starts near --configs paper xray-msncc-whole --out /tmp/choice.md

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``);
``--csv`` also writes the per-configuration summary rows.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
import time

import torch

import warpdrr
from bench import report
from bench.xray_cases import (initializer_errors, load_real_ct, near_starts, points_of, run_estimator, summary,
                              targets)
from warpdrr.register.best_of import DEFAULT_CANDIDATES, RESTART_OFFSETS
from warpdrr.register.xray_method import REFINE_LEVELS, Level

TITLE = "Choosing the default estimator for X-ray-like targets"
HOW_MEASURED = """\
Made by `python -m bench.estimator_choice` (its module docstring says what is measured); one section
per configuration, the newest run of it. Targets: `warpdrr.simulate_xray` of the whole CT at the
named realism level (or an ablation of "full"), poses uniform in the named range; near starts: truth
+ uniform +-10 deg / +-15 mm per axis; zero: the zero pose; truth: the truth pose. Success: mTRE < 10
mm on bone points. RMSE: mean of per-case RMSE.
"""


def _xray(moving, levels=(2, 1), similarity="multiscale_ncc", lr=(0.01, 1.0), cut_mask=True, optimizer="adam"):
    lv = tuple(Level(factor=f, similarity=similarity, optimizer=optimizer, lr_rot=lr[0], lr_trans=lr[1],
                     max_iters=100 if f == 1 else 60) for f in levels)
    return moving, dict(method="xray", levels=lv, cut_mask=cut_mask)


# label -> (moving volume "bone" | "whole", register keyword arguments)
CONFIGS = {
    "paper": ("bone", dict(method="intensity", similarity="grad_ncc")),
    "intensity-msncc-whole": ("whole", dict(method="intensity", similarity="multiscale_ncc")),
    "intensity-msncc-bone": ("bone", dict(method="intensity", similarity="multiscale_ncc")),
    "xray-msncc-whole": _xray("whole"),
    "xray-msncc-bone": _xray("bone"),
    "xray-msncc-whole-nomask": _xray("whole", cut_mask=False),
    "xray-msncc-whole-single": _xray("whole", levels=(1,)),
    "xray-msncc-whole-421": _xray("whole", levels=(4, 2, 1)),
    "xray-ncc-whole": _xray("whole", similarity="ncc"),
    "xray-gradncc-whole": _xray("whole", similarity="grad_ncc"),
    "xray-gradstd-whole": _xray("whole", similarity="grad_ncc_standard"),
    "xray-gradstd-bone": _xray("bone", similarity="grad_ncc_standard"),
    "xray-gradncc-bone": _xray("bone", similarity="grad_ncc"),
    "xray-msncc-whole-lr2": _xray("whole", lr=(0.02, 2.0)),
    "xray-msncc-whole-lr05": _xray("whole", lr=(0.005, 0.5)),
    "xray-default-whole": ("whole", dict(method="xray")),
    "xray-local5-whole": ("whole", dict(method="xray", similarity="local_ncc")),
    "xray-local9-5-whole": ("whole", dict(method="xray", similarity=functools.partial(
        warpdrr.similarity.multiscale_ncc, patch_sizes=(9, 5), weights=(1.0, 1.0)))),
    "xray-default-bone": ("bone", dict(method="xray")),
    # REFINE_LEVELS: 5 x 5 local NCC at 2x and 1x; the same with 9 x 9 windows.
    "xray-refine-whole": ("whole", dict(method="xray", levels=REFINE_LEVELS)),
    "xray-local9-21-whole": _xray("whole", similarity=functools.partial(warpdrr.similarity.local_ncc, patch=9)),
    # register_best_of: both the default pyramid and REFINE_LEVELS, the lower full-resolution local NCC kept.
    "xray-best-of-whole": ("whole", dict(candidates=DEFAULT_CANDIDATES)),
    # The same from the start and from 4 restarts about it (RESTART_OFFSETS), five times the work.
    "xray-best-of-restarts-whole": ("whole", dict(candidates=DEFAULT_CANDIDATES, offsets=RESTART_OFFSETS)),
}


_FULL = warpdrr.simulate.REALISM_LEVELS["full"]
# "full" less one effect: which of them defeats an estimator.
ABLATIONS = {
    "full-no-scatter": {k: v for k, v in _FULL.items() if k not in ("spr", "scatter_mm")},
    "full-no-tone": {k: v for k, v in _FULL.items() if k != "tone"},
    "full-mono": {**{k: v for k, v in _FULL.items() if k not in ("kvp", "al_mm")}, "energy_kev": 70.0},
}


def level_options(name: str) -> dict:
    """``simulate_xray`` options of a realism level or of an ablation."""
    return dict(warpdrr.simulate.REALISM_LEVELS[name] if name in warpdrr.simulate.REALISM_LEVELS else ABLATIONS[name])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--cases", type=int, default=20, help="cases per level and start")
    p.add_argument("--detector", type=int, default=32, help="detector pixels per side (paper field of view)")
    p.add_argument("--shape", type=int, default=64, help="CT voxels per side")
    p.add_argument("--step", type=float, default=2.5, help="ray-march step, mm")
    p.add_argument("--volume", default="real-ct", help="real-ct or phantom-N (a training phantom)")
    p.add_argument("--levels", nargs="+", default=list(warpdrr.simulate.REALISM_LEVELS))
    p.add_argument("--range", default="gao", choices=sorted(warpdrr.geometry.POSE_RANGES), help="pose range")
    p.add_argument("--starts", nargs="+", default=["near", "zero"], choices=["near", "zero", "truth"])
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(report.ROOT / "bench" / "results" / "estimator_choice.md"))
    p.add_argument("--csv", default=None, help="also write the summary rows to this CSV")
    a = p.parse_args(argv)
    known = [*warpdrr.simulate.REALISM_LEVELS, *ABLATIONS]
    unknown = sorted(set(a.levels) - set(known))
    if unknown:
        p.error(f"--levels: unknown realism levels {unknown}: choose from {known}")
    return a


def _volumes(name: str, shape: int):
    if name == "real-ct":
        return load_real_ct(shape)
    if name.startswith("phantom-"):
        subject = int(name.split("-", 1)[1])
        if subject in warpdrr.phantom.TEST_SUBJECTS:
            raise SystemExit(f"--volume {name}: choose a training phantom, not a test subject")
        return warpdrr.pelvis_phantom(subject, shape=shape), warpdrr.pelvis_phantom(subject, shape=shape,
                                                                                   soft_tissue=True)
    raise SystemExit(f"--volume: expected real-ct or phantom-N, got {name!r}")


def main(argv=None) -> int:
    a = parse_args(argv)
    out = report.check_output(a.out, TITLE)
    device = torch.device(a.device)
    t_start = time.perf_counter()
    bone, whole = _volumes(a.volume, a.shape)
    volumes = {"bone": bone.to(device), "whole": whole.to(device)}
    points = points_of(bone)
    geometry = warpdrr.Geometry.paper(step=a.step).with_detector(a.detector)
    gen = torch.Generator().manual_seed(a.seed)
    truth = warpdrr.sample_poses(a.cases, a.range, generator=gen)
    starts = {"near": near_starts(truth, gen), "zero": torch.zeros_like(truth), "truth": truth.clone()}
    rows = []
    for level in a.levels:
        target = targets(whole.to(device), truth.to(device), geometry, level_options(level), a.seed)
        for start in a.starts:
            base = initializer_errors(starts[start], truth, points)
            rows.append([level, start, "start only", summary(base)])
            for label in a.configs:
                moving, kwargs = CONFIGS[label]
                errors = run_estimator(volumes[moving], target, geometry, starts[start], truth, points, a.batch,
                                       **kwargs)
                rows.append([level, start, label, summary(errors)])
                s = rows[-1][3]
                print(f"{level:6s} {start:5s} {label:28s} success {s['success']:.2f} median mTRE "
                      f"{s['mtre_median']:.1f} iters {s['iters_median']:.0f} {s['seconds_per_case']:.2f} s/case",
                      flush=True)
    elapsed = time.perf_counter() - t_start
    columns = ["level", "start", "configuration", "cases", "success", "median mTRE (mm)", "rot RMSE (deg)",
               "trans RMSE (mm)", "median iters", "s / case"]
    cells = [[lv, st, lab, s["cases"], f"{100 * s['success']:.0f} %", f"{s['mtre_median']:.1f}",
              f"{s['rot_rmse']:.2f}", f"{s['trans_rmse']:.1f}", f"{s['iters_median']:.0f}",
              f"{s['seconds_per_case']:.2f}"] for lv, st, lab, s in rows]
    lines = report.run_header(device, report.command("bench.estimator_choice", argv), seconds=elapsed)
    lines += ["", f"Volume {a.volume}, {a.range} range, {a.shape}^3 voxels; detector {a.detector} x {a.detector} "
              f"(paper field of view), step {a.step} mm; {a.cases} cases per level and start, seed {a.seed}.", "",
              *report.table(columns, cells)]
    seed = f", seed {a.seed}" if a.seed else ""
    heading = (f"{device.type.upper()}, {a.volume}, {a.range}, {a.detector} x {a.detector}, {a.cases} cases{seed}, "
               f"{'/'.join(a.levels)}: {', '.join(a.configs)}")
    report.write_section(out, TITLE, HOW_MEASURED, heading,
                         report.configuration("estimator_choice", a, ignore=("out", "csv", "batch", "device")), lines)
    if a.csv:
        from warpdrr.outputs import atomic_write_text

        import io
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(columns)
        writer.writerows(cells)
        atomic_write_text(a.csv, buffer.getvalue(), overwrite=True)
    print(f"wrote {out} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
