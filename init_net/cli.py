"""``init-net``: train initializer checkpoints and inspect them.

    init-net train --ct ct.nii.gz --range gao --time-budget 200 --storage int8 --out runs/patient
    init-net train --ct ct.nii.gz --labels seg.nii.gz --keep 25-27,75-78 --range gao --time-budget 300 --out runs/patient
    init-net train --variant 1 --range gao --out runs/cohort             # the built-in cohort, paper settings
    init-net info runs/patient/initializer-1-gao-ct0123456789ab.safetensors

With ``--ct`` it trains a patient-specific initializer on X-ray-like images of that one CT
(:mod:`init_net.patient`; ``--labels`` / ``--keep`` mask the CT first, so give them only when the
X-rays it will see show that masked anatomy alone: a radiograph shows the whole body); without, on
DRRs of the built-in phantom cohort (:mod:`init_net.train`).
Outputs go to ``--out`` (a folder; default a new run folder under ``runs/``), never into the package;
an existing checkpoint there is an error unless ``--overwrite``. Every bad value is one line naming
the option, exit status 2; ``--debug`` shows tracebacks.

Multi-GPU: ``torchrun --nproc-per-node 4 -m init_net.cli train ...`` (torch's DDP).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from warpdrr.geometry import GEOMETRY_PRESETS, Geometry
from warpdrr.cli_support import (
    Parser,
    UsageError,
    check_device,
    detector_pixels,
    existing_file,
    existing_path,
    fraction,
    nonnegative_int,
    positive_float,
    positive_int,
    run_command,
    volume_voxels,
)
from warpdrr.phantom import parse_subjects

from .encoding import VARIANTS

__all__ = ["main"]

# Options of one kind of run only: (dest, flag, default). Their defaults are filled in after parsing
# so that giving one to the other kind of run is an error, not silently ignored.
COHORT_ONLY = {
    "subjects": ("--subjects", "0-17"), "val_subjects": ("--val-subjects", "18-19"),
    "phantom_shape": ("--phantom-shape", 128), "samples": ("--samples", 8800), "epochs": ("--epochs", 1000),
    "fresh_every": ("--fresh-every", 0), "eight_bit": ("--eight-bit", False), "imagenet": ("--imagenet", None),
    "save_every": ("--save-every", 10),
}
PATIENT_ONLY = {
    "labels": ("--labels", None), "keep": ("--keep", None), "shape": ("--shape", 128), "init": ("--init", "cohort"),
    "realism": ("--realism", "random"), "steps": ("--steps", 1_000_000), "val_every": ("--val-every", 100),
    "level_samples": ("--level-samples", 128), "group": ("--group", 16), "crop_probability": ("--crop-probability", 0.3),
}
# Shared options whose default depends on the kind of run: (cohort, patient).
KIND_DEFAULTS = {"batch_size": (256, 128), "val_samples": (800, 256), "storage": ("int8", "fp16"),
                 "time_budget": (None, 300.0)}


def _keep(text: str) -> list:
    """``--keep``: comma-separated label ids, id ranges ("75-78") or label names."""
    out: list = []
    for piece in (p.strip() for p in text.split(",")):
        if not piece:
            continue
        if piece.isdigit():
            out.append(int(piece))
        elif "-" in piece and all(x.strip().isdigit() for x in piece.split("-", 1)):
            lo, hi = (int(x) for x in piece.split("-", 1))
            if hi < lo:
                raise UsageError(f"--keep: the range {piece!r} runs backwards")
            out.extend(range(lo, hi + 1))
        else:
            out.append(piece)  # a label name (load_ct resolves names)
    if not out:
        raise UsageError(f"--keep {text!r} selects no label")
    return out


def build_parser() -> Parser:
    p = Parser(prog="init-net", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", dest="debug_all", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    t = sub.add_parser("train", help="train one initializer (on a patient's CT with --ct, else on the built-in cohort)")
    t.add_argument("--debug", action="store_true", help="show tracebacks")
    g = t.add_argument_group("what to train")
    g.add_argument("--variant", choices=sorted(VARIANTS), default="1", help="input variant (default 1)")
    g.add_argument("--range", dest="pose_range", choices=["gao", "extended"], default="gao", help="pose range (gao)")
    g.add_argument("--geometry", choices=sorted(GEOMETRY_PRESETS), default="paper", help="C-arm preset (paper)")
    g.add_argument("--detector", type=detector_pixels, default=None, help="square detector of N pixels, same field of view")
    g.add_argument("--step", type=positive_float, default=None, help="ray sample spacing in mm (preset's default)")

    pt = t.add_argument_group("patient-specific (--ct)")
    pt.add_argument("--ct", type=existing_path, default=None, help="the patient's CT: a NIfTI file or a DICOM folder")
    pt.add_argument("--labels", type=existing_file, default=None, help="label map on the CT's grid (e.g. TotalSegmentator)")
    pt.add_argument("--keep", type=_keep_type, default=None, help="label ids / ranges / names to keep, e.g. 25-27,75-78")
    pt.add_argument("--shape", type=volume_voxels, default=None, help="volume voxels per side when loading the CT (128)")
    pt.add_argument("--init", default=None, help="starting weights: cohort (default), scratch or a checkpoint file")
    pt.add_argument("--realism", default=None, help="random (default) or one level of warpdrr.simulate.REALISM_LEVELS")
    pt.add_argument("--steps", type=positive_int, default=None, help="step cap (the time budget usually ends it first)")
    pt.add_argument("--val-every", type=positive_int, default=None, help="validate every N steps (100)")
    pt.add_argument("--level-samples", type=nonnegative_int, default=None,
                    help="held-out images per realism level scored at the end (128; 0: none)")
    pt.add_argument("--group", type=positive_int, default=None, help="images per simulator call sharing one realism draw (16)")
    pt.add_argument("--crop-probability", type=fraction, default=None,
                    help="chance that a group's CT is cut off along the body axis (0.3)")

    c = t.add_argument_group("cohort (without --ct)")
    c.add_argument("--subjects", default=None, help="training subjects of warpdrr.pelvis_phantom (0-17)")
    c.add_argument("--val-subjects", default=None, help="held-out validation subjects (18-19)")
    c.add_argument("--phantom-shape", type=volume_voxels, default=None, help="phantom volume size in voxels per side (128)")
    c.add_argument("--samples", type=positive_int, default=None, help="training DRRs (paper: 8,800)")
    c.add_argument("--epochs", type=positive_int, default=None, help="epochs (paper: 1000); see --time-budget")
    c.add_argument("--fresh-every", type=nonnegative_int, default=None, help="re-render the training set every N epochs (0: never)")
    c.add_argument("--eight-bit", action="store_true", default=None, help="the authors' 8-bit round trip of every image")
    c.add_argument("--imagenet", type=existing_file, default=None, metavar="PATH", help="local torchvision resnet18 state dict file")
    c.add_argument("--save-every", type=positive_int, default=None, help="write the training state every N epochs (10)")

    r = t.add_argument_group("run")
    r.add_argument("--val-samples", type=positive_int, default=None, help="validation images (cohort 800, patient 256)")
    r.add_argument("--batch-size", type=positive_int, default=None, help="batch size per process (cohort 256, patient 128)")
    r.add_argument("--lr", type=positive_float, default=1e-4, help="Adam learning rate (1e-4, the paper's)")
    r.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    r.add_argument("--seed", type=int, default=0, help="seed of poses, realism draws and weights (0)")
    r.add_argument("--time-budget", type=positive_float, default=None, metavar="SECONDS",
                   help="wall-time budget, data included (patient default 300; cohort: none)")
    r.add_argument("--out", default=None, help="folder for the checkpoint and its .json (default: a new folder under runs/)")
    r.add_argument("--overwrite", action="store_true", help="replace a checkpoint of the same name in --out and its training state (.state.pt)")
    r.add_argument("--state", default=None, help="resumable training state file (default: beside the checkpoint)")
    r.add_argument("--resume", action="store_true", help="continue from --state")
    r.add_argument("--storage", choices=["int8", "fp16", "fp32"], default=None, help="weight storage (cohort int8, patient fp16)")
    r.add_argument("--qat-fraction", type=fraction, default=0.2,
                   help="int8: last fraction of the steps / time budget trained with int8-rounded weights (0.2)")
    r.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if available)")
    r.add_argument("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    i = sub.add_parser("info", help="print a checkpoint's metadata (JSON)")
    i.add_argument("--debug", action="store_true", help="show tracebacks")
    i.add_argument("path", type=existing_file, help="an initializer checkpoint (.safetensors)")
    i.add_argument("--history", action="store_true", help="include the per-step loss history")
    return p


def _keep_type(text: str) -> list:
    try:
        return _keep(text)
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--keep: ")) from None


def _fill_defaults(a) -> None:
    """Refuse options of the other kind of run; fill in the defaults of this one."""
    patient = a.ct is not None
    wrong = COHORT_ONLY if patient else PATIENT_ONLY
    for dest, (flag, _) in wrong.items():
        if getattr(a, dest) is not None:
            kind = "cohort training (without --ct)" if patient else "patient-specific training (--ct)"
            raise UsageError(f"{flag} applies to {kind} only")
    for dest, (_, default) in (PATIENT_ONLY if patient else COHORT_ONLY).items():
        if getattr(a, dest) is None:
            setattr(a, dest, default)
    for dest, (cohort, patient_default) in KIND_DEFAULTS.items():
        if getattr(a, dest) is None:
            setattr(a, dest, patient_default if patient else cohort)
    if patient and a.keep is not None and a.labels is None:
        raise UsageError("--keep selects label ids of a label map: give --labels too")
    if a.resume and a.state is None and a.out is None:
        raise UsageError("--resume needs --state or the --out folder of the run to continue")


def _geometry(a) -> Geometry:
    geometry = GEOMETRY_PRESETS[a.geometry]() if a.step is None else GEOMETRY_PRESETS[a.geometry](step=a.step)
    return geometry if a.detector is None else geometry.with_detector(a.detector)


def _command(argv: list[str]) -> str:
    return "init-net " + " ".join(shlex.quote(x) for x in argv)


def _train_cohort(a, argv) -> int:
    from .train import TrainConfig, train

    try:
        subjects = parse_subjects(a.subjects)
    except ValueError as exc:
        raise UsageError(f"--subjects: {exc}") from None
    try:
        val_subjects = parse_subjects(a.val_subjects)
    except ValueError as exc:
        raise UsageError(f"--val-subjects: {exc}") from None
    overlap = sorted(set(subjects) & set(val_subjects))
    if overlap:
        raise UsageError(f"--subjects {a.subjects!r} and --val-subjects {a.val_subjects!r} share subjects {overlap}")
    kwargs = dict(
        variant=a.variant, pose_range=a.pose_range, train_subjects=subjects, val_subjects=val_subjects,
        phantom_shape=a.phantom_shape, geometry=_geometry(a).to_dict(), samples=a.samples, val_samples=a.val_samples,
        epochs=a.epochs, batch_size=a.batch_size, lr=a.lr, fresh_every=a.fresh_every, eight_bit=a.eight_bit,
        imagenet=a.imagenet, amp=not a.no_amp, seed=a.seed, time_budget=a.time_budget, out_dir=a.out,
        state_path=a.state, resume=a.resume, overwrite=a.overwrite, save_every=a.save_every, storage=a.storage,
        qat_fraction=a.qat_fraction, git_commit=a.git_commit, command=_command(argv), progress=not a.no_progress,
    )
    if a.device is not None:
        kwargs["device"] = a.device
    cfg = TrainConfig(**kwargs)
    model = train(cfg)
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 wrote the file
        return 0
    m = model.metadata
    s = m["storage"]
    print(
        f"wrote {model.saved_path} ({s['bytes'] / 1e6:.2f} MB {s['format']}, "
        f"{s['quantization_aware_epochs']} int8-aware epochs): "
        f"{m['epochs']} epochs in {m['train_seconds']} s, best val MSE {m['val_loss']:.3f} at epoch {m['best_epoch']} "
        f"({m['val_rot_rmse_deg']:.2f} deg / {m['val_trans_rmse_mm']:.2f} mm RMSE); "
        f"stored vs fp32 max change {s['max_delta_deg']:.4f} deg / {s['max_delta_mm']:.4f} mm "
        f"on {s['n_images']} validation images ({'within' if s['bound_met'] else 'NOT within'} "
        f"{s['bound_deg']} deg / {s['bound_mm']} mm)"
    )
    return 0


def _train_patient(a, argv) -> int:
    from warpdrr import load_ct

    from .patient import PatientConfig, ct_record, fit

    init = a.init
    if init not in ("cohort", "scratch"):
        try:
            init = existing_file(init)
        except Exception:  # noqa: BLE001 - argparse's type error, reworded for this option
            raise UsageError(f"--init must be cohort, scratch or an initializer checkpoint file, got {a.init!r}") from None
    kwargs = dict(
        variant=a.variant, pose_range=a.pose_range, geometry=_geometry(a).to_dict(), init=init,
        time_budget=a.time_budget, steps=a.steps, batch_size=a.batch_size, group=a.group, lr=a.lr, realism=a.realism,
        crop_probability=a.crop_probability, val_samples=a.val_samples, val_every=a.val_every,
        level_samples=a.level_samples, seed=a.seed, amp=not a.no_amp, storage=a.storage,
        qat_fraction=a.qat_fraction, out_dir=a.out,
        state_path=a.state, resume=a.resume, overwrite=a.overwrite, git_commit=a.git_commit,
        command=_command(argv), progress=not a.no_progress,
    )
    if a.device is not None:
        kwargs["device"] = a.device
    cfg = PatientConfig(**kwargs)
    cfg.check()  # bad settings are reported before the CT is read
    try:
        volume = load_ct(a.ct, labels=a.labels, keep=a.keep, shape=a.shape)
    except (ValueError, TypeError, OSError) as exc:
        culprit = "--labels/--keep" if a.labels is not None and "label" in str(exc).lower() else "--ct"
        raise UsageError(f"{culprit} {a.ct if culprit == '--ct' else a.labels!r}: {str(exc).splitlines()[0]}") from None
    record = ct_record(volume, a.ct, a.labels, a.keep, {"shape": a.shape})
    model = fit(volume, cfg, ct=record)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    m = model.metadata
    u = m.get("untrained_val") or {}
    line = (
        f"wrote {model.saved_path} ({m['storage']['bytes'] / 1e6:.1f} MB {m['storage']['format']}): {m['steps']} steps "
        f"({m['samples_seen']} simulated X-rays) in {m['train_seconds']} s on {m['device']}; validation RMSE "
        f"{m['val_rot_rmse_deg']:.2f} deg / {m['val_trans_rmse_mm']:.2f} mm"
    )
    if u:
        line += f" (at the start: {u['rot_rmse']:.2f} deg / {u['trans_rmse']:.2f} mm)"
    print(line)
    for level, e in (m.get("errors_by_level") or {}).items():
        print(f"  realism {level!r}: {e['rot_rmse']:.2f} deg / {e['trans_rmse']:.2f} mm RMSE on {e['cases']} held-out images")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = build_parser().parse_args(argv)
    debug = bool(a.debug or a.debug_all)

    def handler() -> int:
        if a.command == "info":
            from warpdrr.checkpoint import describe_checkpoint

            print(describe_checkpoint(a.path, history=a.history))
            return 0
        check_device(a.device)
        _fill_defaults(a)
        return _train_patient(a, argv) if a.ct is not None else _train_cohort(a, argv)

    return run_command(f"init-net {a.command}", handler, debug)


if __name__ == "__main__":
    sys.exit(main())
