"""Patient-specific initializers on the real CT: fine-tuning the cohort checkpoint against training
from scratch, per pose range, with the initializer-only errors they reach in a time budget.

For every ``--ranges`` x ``--inits`` pair, :func:`init_net.fit` trains variant ``--variant`` for
``--time-budget`` seconds on X-ray-like images of the CT (``warpdrr.load_ct(--ct, shape=--shape)``,
loaded whole: soft tissue, table and the scan's cut faces, as a radiograph shows them; with
``--ct-labels``, the whole CT on the grid of its pelvis labels, ``bench.xray_cases.load_real_ct``,
the volume ``bench.realism`` registers, which takes only checkpoints trained for it) through the
radiograph simulator with randomised realism, and writes its checkpoint into ``--checkpoint-dir``
(``initializer-<variant>-<range>-ct<hash>.safetensors``; the one trained from scratch goes into a
``scratch/`` folder beside, one trained on from a given checkpoint into ``continued/``, so each
range's fine-tuned checkpoint keeps the plain name that ``bench/realism.py --patient-checkpoint
RANGE=PATH`` takes). The rows are the checkpoints' own records:
training steps, simulated images, seconds and machine, the validation error (held-out poses with
their own realism draws) at the start and at the best step, and the initializer-only errors on
``--level-samples`` further held-out poses at each named realism level
(:data:`warpdrr.simulate.REALISM_LEVELS`). Errors are paper style: RMSE over the three rotation /
translation axes per case, averaged over cases (:func:`warpdrr.metrics.summarize`). The zero pose is
scored on the same validation poses for scale.

    python -m bench.patient_initializer --ct ../shared/data/pelvis-ct/example_ct.nii.gz \\
        --time-budget 200 --checkpoint-dir runs/patient          # GPU: 4 runs, ~4 min each
    python -m bench.patient_initializer --ct CT --ranges gao --shape 32 --detector 32 --step 4 \\
        --time-budget 20 --batch-size 16 --val-samples 16 --level-samples 8 --checkpoint-dir /tmp/p --out /tmp/p.md

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

import init_net
from bench import report
from bench.xray_cases import load_real_ct
from init_net.patient import INITS
from warpdrr import Geometry, load_ct, sample_poses
from warpdrr.metrics import pose_errors, summarize
from warpdrr.simulate import REALISM_LEVELS
from warpdrr.training import output_folder, seeded_generator

TITLE = "Patient-specific initializer: cohort fine-tune against scratch on the real CT"
HOW_MEASURED = __doc__.split("\n\n")[1].strip()


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ct", required=True, help="the CT (NIfTI or DICOM folder)")
    ap.add_argument("--ct-labels", default=None,
                    help="its TotalSegmentator label map: train on the whole CT on the pelvis labels' grid, as "
                         "bench.realism registers it (default: the CT's own grid)")
    ap.add_argument("--ranges", nargs="+", choices=["gao", "extended"], default=["gao", "extended"])
    ap.add_argument("--inits", nargs="+", default=list(INITS), metavar="cohort|scratch|CKPT",
                    help="starting weights per run: the shipped cohort checkpoint, scratch, or an initializer "
                         "checkpoint of the same range to train on from (default: cohort scratch)")
    ap.add_argument("--variant", choices=["1", "2pe", "2peac"], default="1")
    ap.add_argument("--time-budget", type=float, default=200.0, help="seconds per training run (default 200)")
    ap.add_argument("--shape", type=int, default=128, help="CT voxels per side (default 128)")
    ap.add_argument("--detector", type=int, default=None, help="square detector of N pixels (default the paper's 128)")
    ap.add_argument("--step", type=float, default=1.0, help="ray step, mm (default 1)")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--val-samples", type=int, default=256)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--level-samples", type=int, default=128)
    ap.add_argument("--storage", choices=["int8", "fp16", "fp32"], default="int8",
                    help="checkpoint weights (default int8: 11 MB, quantisation-aware last 20 %%)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--checkpoint-dir", required=True, help="folder the checkpoints go to")
    ap.add_argument("--overwrite", action="store_true", help="replace checkpoints already in --checkpoint-dir")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "patient_initializer.md"),
                    help="results file to write the run's section into")
    a = ap.parse_args(argv)
    for init in a.inits:
        if init not in INITS and not Path(init).is_file():
            ap.error(f"--inits: {init!r} is neither cohort, scratch nor an existing checkpoint file")
    if sum(init not in INITS for init in a.inits) > 1:
        ap.error("--inits: give at most one checkpoint file (their runs would write the same continued/ checkpoint)")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    out = report.check_output(a.out, TITLE)
    folders = {"cohort": output_folder(a.checkpoint_dir, "patient", [], what="--checkpoint-dir")}
    folders["scratch"] = output_folder(Path(a.checkpoint_dir) / "scratch", "patient", [], what="--checkpoint-dir")
    for init in set(a.inits) - set(INITS):
        folders[init] = output_folder(Path(a.checkpoint_dir) / "continued", "patient", [], what="--checkpoint-dir")
    started = time.perf_counter()
    load = os.getloadavg()[0] if a.device == "cpu" else None
    geometry = Geometry.paper(step=a.step)
    if a.detector is not None:
        geometry = geometry.with_detector(a.detector)
    if a.ct_labels is None:
        volume, how_loaded = load_ct(a.ct, shape=a.shape), f"loaded whole at {a.shape}^3"
        record = init_net.ct_record(volume, a.ct, load_options={"shape": a.shape})
    else:
        volume = load_real_ct(a.shape, a.ct, a.ct_labels)[1]
        how_loaded = f"whole, on the {a.shape}^3 grid of its pelvis labels `{Path(a.ct_labels).name}` as bench.realism loads it"
        record = init_net.ct_record(volume, a.ct, load_options={"shape": a.shape, "grid_labels": Path(a.ct_labels).name})
    rows, records = [], []
    # Each run's resumable training state lives only as long as this run (two runs never share one).
    scratch = tempfile.TemporaryDirectory(prefix="patient-state-")
    for pose_range in a.ranges:
        # The zero pose on poses drawn as fit draws its validation poses (seed 0, salt 2).
        poses = sample_poses(a.val_samples, pose_range, seeded_generator(0, 2))
        zero = summarize(pose_errors(torch.zeros_like(poses), poses))
        rows.append([pose_range, "zero pose", "-", "-", "-", f"{zero['rot_rmse']:.2f} / {zero['trans_rmse']:.2f}",
                     "-", *["-"] * len(REALISM_LEVELS)])
        for init in a.inits:
            net = init_net.fit(
                volume, ct=record, variant=a.variant, pose_range=pose_range, geometry=geometry.to_dict(), init=init,
                time_budget=a.time_budget, batch_size=a.batch_size, val_samples=a.val_samples, val_every=a.val_every,
                level_samples=a.level_samples, storage=a.storage, device=a.device, out_dir=str(folders[init]),
                state_path=str(Path(scratch.name) / f"{pose_range}-{Path(init).name}.state.pt"), overwrite=a.overwrite,
                command=report.command("bench.patient_initializer", argv),
            )
            m = net.metadata
            u = m["untrained_val"]
            levels = m["errors_by_level"] or {}
            rows.append([
                pose_range, init if init in INITS else f"from `{Path(init).name}`",
                m["steps"], m["samples_seen"], m["train_seconds"],
                f"{u['rot_rmse']:.2f} / {u['trans_rmse']:.2f}",
                f"{m['val_rot_rmse_deg']:.2f} / {m['val_trans_rmse_mm']:.2f}",
                *[f"{levels[k]['rot_rmse']:.2f} / {levels[k]['trans_rmse']:.2f}" if k in levels else "-"
                  for k in REALISM_LEVELS],
            ])
            start = init if init in INITS else f"trained on from `{init}`"
            records.append(f"- `{Path(net.saved_path).relative_to(a.checkpoint_dir)}` ({pose_range}, {start}): "
                           f"{m['steps']} steps in {m['train_seconds']} s on {m['device']}, best at step "
                           f"{m['best_step']}; storage {m['storage']['format']} "
                           f"({'bound met' if m['storage']['bound_met'] else 'bound NOT met'}).")
            print(f"{pose_range}/{init}: {rows[-1]}", flush=True)
    scratch.cleanup()
    lines = report.run_header(a.device, report.command("bench.patient_initializer", argv),
                              seconds=time.perf_counter() - started, load_at_start=load)
    lines += [
        f"- CT: `{record['file']}` (SHA-256 {record['sha256'][:12]}...), {how_loaded} "
        f"({record['spacing_mm'][0]:.2f} mm voxels); detector {geometry.height} x {geometry.width}, "
        f"{geometry.pixel_size:.3f} mm pixels, ray step {a.step} mm.",
        f"- Training: variant {a.variant}, {a.time_budget:g} s budget per run (validation set included), batch "
        f"{a.batch_size}, Adam 1e-4, {a.storage} storage; validation {a.val_samples} poses, per level "
        f"{a.level_samples} poses.",
        "", *report.table(
            ["range", "start", "steps", "images", "seconds", "val at step 0 (deg / mm)", "val best (deg / mm)",
             *[f"{k} (deg / mm)" for k in REALISM_LEVELS]], rows),
        "", "Checkpoints:", "", *records,
    ]
    device = torch.device(a.device)
    heading = (f"{'GPU' if device.type == 'cuda' else 'CPU'}, {'/'.join(a.ranges)}, {a.shape}^3 CT"
               f"{' on its labels grid' if a.ct_labels else ''}, detector {geometry.height}, {a.time_budget:g} s per run"
               f"{'' if set(a.inits) <= set(INITS) else ', trained on from a checkpoint'}")
    report.write_section(out, TITLE, HOW_MEASURED, heading,
                         report.configuration("patient_initializer", a, ignore=("out", "checkpoint_dir", "overwrite")),
                         lines)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
