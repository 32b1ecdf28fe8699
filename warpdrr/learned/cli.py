"""``warpdrr-learn``: train the learned similarities (MICCAI, TMI) and inspect their checkpoints.

    warpdrr-learn train --method miccai --device cuda --time-budget 240 --out runs/miccai   # -> runs/miccai/miccai.safetensors
    warpdrr-learn train --method tmi --device cuda --time-budget 240                       # -> runs/warpdrr-learn-tmi-<time>/
    warpdrr-learn info warpdrr/learned/checkpoints/miccai.safetensors

Training never writes into the package (the shipped checkpoints are read-only data): ``--out`` is a
folder, by default a new run folder under ``runs/``; an existing checkpoint there is an error unless
``--overwrite``. Every bad value is one line naming the option, exit status 2; ``--debug`` shows
tracebacks. ``python -m warpdrr.learned.cli`` is the same program; under ``torchrun`` the processes
average their gradients.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from ..cli_support import (
    Parser,
    UsageError,
    check_device,
    detector_pixels,
    existing_file,
    nonnegative_int,
    positive_float,
    positive_int,
    run_command,
    volume_voxels,
)
from ..geometry import GEOMETRY_PRESETS, Geometry, check_step
from ..phantom import FIELD_MM, parse_subjects
from .models import check_model_config, feature_grid

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="warpdrr-learn", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", dest="debug_all", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    t = sub.add_parser("train", help="train one learned similarity on DRRs of the built-in cohort",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--debug", action="store_true", help="show tracebacks")
    t.add_argument("--method", choices=["miccai", "tmi"], required=True, help="which learned similarity to train")
    t.add_argument("--range", dest="pose_range", choices=["gao", "extended"], default="extended",
                   help="true poses uniform in this range")
    t.add_argument("--offset-range", choices=["gao", "extended"], default=None,
                   help="start offsets: this range times U(0.05, 1) (default: --range)")
    t.add_argument("--subjects", default="0-17", help="training phantoms")
    t.add_argument("--val-subjects", default="18-19", help="held-out validation phantoms")
    t.add_argument("--phantom-shape", type=volume_voxels, default=128, help="phantom voxels per side (targets are rendered from it)")
    t.add_argument("--geometry", choices=sorted(GEOMETRY_PRESETS), default="paper", help="the targets' C-arm preset")
    t.add_argument("--target-detector", type=detector_pixels, default=128, help="the targets' detector pixels per side")
    t.add_argument("--step", type=positive_float, default=1.0, help="the targets' ray step, mm")
    t.add_argument("--detector", type=detector_pixels, default=64, help="projection detector pixels per side (same field of view)")
    t.add_argument("--projection-step", type=positive_float, default=2.0, help="projection ray step, mm")
    t.add_argument("--feature-spacing", type=positive_float, default=4.0, help="voxel size of the projected volumes, mm")
    t.add_argument("--model", default="{}", help="JSON dict of further model arguments, e.g. '{\"channels\": 3}'")
    t.add_argument("--batch-size", type=positive_int, default=16, help="training cases per step and process")
    t.add_argument("--subjects-per-step", type=positive_int, default=2, help="phantoms the cases of one step come from")
    t.add_argument("--steps", type=positive_int, default=100000, help="step cap; --time-budget usually ends the run first")
    t.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate")
    t.add_argument("--grad-clip", type=positive_float, default=1.0, help="max gradient norm of the weights")
    aug = t.add_mutually_exclusive_group()
    aug.add_argument("--augment", dest="augment", action="store_true", default=None,
                     help="jitter the targets (default for tmi)")
    aug.add_argument("--no-augment", dest="augment", action="store_false", help="no jitter (default for miccai)")
    t.add_argument("--val-samples", type=positive_int, default=64, help="validation cases")
    t.add_argument("--val-every", type=positive_int, default=50, help="validate every N steps")
    t.add_argument("--seed", type=int, default=0, help="seed of poses, offsets and weights")
    t.add_argument("--time-budget", type=positive_float, default=None, metavar="SECONDS",
                   help="start no step after this many seconds (phantoms and validation included)")
    t.add_argument("--out", default=None,
                   help="folder for <method>.safetensors and .json (default: a new folder under runs/)")
    t.add_argument("--overwrite", action="store_true", help="replace a checkpoint of the same name in --out and its training state (.state.pt)")
    t.add_argument("--state", default=None, help="resumable training state file (default: beside the checkpoint)")
    t.add_argument("--resume", action="store_true", help="continue from --state")
    t.add_argument("--save-every", type=nonnegative_int, default=0, help="write the state every N steps (0: at every validation)")
    t.add_argument("--storage", choices=["fp16", "fp32", "int8"], default="fp16", help="weight storage")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    t.add_argument("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="print a checkpoint's metadata (JSON)")
    i.add_argument("--debug", action="store_true", help="show tracebacks")
    i.add_argument("path", type=existing_file, help="a learned-similarity checkpoint (.safetensors)")
    i.add_argument("--history", action="store_true", help="include the validation history")
    return p


def _config(a: argparse.Namespace, argv: list[str]):
    from .train import LearnConfig

    try:
        model = json.loads(a.model)
    except json.JSONDecodeError as exc:
        raise UsageError(f"--model {a.model!r} is not valid JSON: {exc}") from None
    if not isinstance(model, dict):
        raise UsageError(f"--model must be a JSON object, got {a.model!r}")
    model.setdefault("feature_spacing", a.feature_spacing)
    subjects = {}
    for flag, text in (("--subjects", a.subjects), ("--val-subjects", a.val_subjects)):
        try:
            subjects[flag] = parse_subjects(text)
        except ValueError as exc:
            raise UsageError(f"{flag}: {exc}") from None
    overlap = sorted(set(subjects["--subjects"]) & set(subjects["--val-subjects"]))
    if overlap:
        raise UsageError(f"--subjects {a.subjects!r} and --val-subjects {a.val_subjects!r} share subjects {overlap}")
    if a.batch_size < a.subjects_per_step:
        raise UsageError(f"--batch-size {a.batch_size} is smaller than --subjects-per-step {a.subjects_per_step}")
    if a.resume and a.state is None and a.out is None:
        raise UsageError("--resume needs --state or the --out folder of the run to continue")
    geometry = GEOMETRY_PRESETS[a.geometry](step=a.step).with_detector(a.target_detector)
    _check_steps(a, geometry)
    kwargs = dict(
        method=a.method, pose_range=a.pose_range, offset_range=a.offset_range,
        train_subjects=subjects["--subjects"], val_subjects=subjects["--val-subjects"],
        phantom_shape=a.phantom_shape, geometry=geometry.to_dict(), detector=a.detector,
        projection_step=a.projection_step, model_config=model, batch_size=a.batch_size,
        subjects_per_step=a.subjects_per_step, steps=a.steps, lr=a.lr, grad_clip=a.grad_clip, augment=a.augment,
        val_samples=a.val_samples, val_every=a.val_every, seed=a.seed, time_budget=a.time_budget, out=a.out,
        overwrite=a.overwrite, state_path=a.state, resume=a.resume, save_every=a.save_every, storage=a.storage, git_commit=a.git_commit, progress=not a.no_progress,
        command="warpdrr-learn " + shlex.join(argv),
    )
    if a.device is not None:
        kwargs["device"] = a.device
    cfg = LearnConfig(**kwargs)
    try:  # the rules the model's constructor applies, before any phantom is made
        arguments = check_model_config(cfg.method, cfg.model_arguments())
    except ValueError as exc:
        raise UsageError(f"--model {a.model!r}: {exc}") from None
    _check_projection_step(a, geometry, arguments["feature_spacing"])
    return cfg


def _check_steps(a: argparse.Namespace, geometry: Geometry) -> None:
    """--step against the built-in phantoms' grid: every target ray gets samples, none too many."""
    side = FIELD_MM / a.phantom_shape
    try:
        check_step(geometry, (a.phantom_shape,) * 3, (side,) * 3)
    except ValueError as exc:
        raise UsageError(f"--step {a.step:g}: {exc}") from None


def _check_projection_step(a: argparse.Namespace, geometry: Geometry, feature_spacing: float) -> None:
    """--projection-step against the grid the model projects (the phantom resampled to its feature spacing)."""
    from .train import projection_geometry

    shape, spacing = feature_grid((a.phantom_shape,) * 3, (FIELD_MM,) * 3, feature_spacing)
    try:
        check_step(projection_geometry(geometry, a.detector, a.projection_step), shape, spacing)
    except ValueError as exc:
        raise UsageError(f"--projection-step {a.projection_step:g}: {exc}") from None


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = build_parser().parse_args(argv)

    def handler() -> int:
        if a.command == "info":
            from ..checkpoint import describe_checkpoint

            print(describe_checkpoint(a.path, history=a.history))
            return 0
        from .train import train

        check_device(a.device)
        cfg = _config(a, argv)
        model, m = train(cfg)
        if model.saved_path is None:  # under torchrun only rank 0 writes and reports
            return 0
        v, u = m["val"], m["untrained_val"]
        print(
            f"wrote {model.saved_path} ({m['storage']['bytes'] / 1e6:.2f} MB {m['storage']['format']}): {m['steps']} steps "
            f"({m['samples_seen']} cases) in {m['train_seconds']} s, best at step {m['best_step']}; validation "
            f"direction loss {u['loss']:.3f} untrained -> {v['loss']:.3f} (cos rot {v['cos_rot']:.3f}, trans "
            f"{v['cos_trans']:.3f}; descent direction within 90 deg of the truth: rot {v['descent_rot']:.1%}, trans "
            f"{v['descent_trans']:.1%}); stored weights {m['storage']['val_loss_stored']:.3f}"
        )
        return 0

    return run_command(f"warpdrr-learn {a.command}", handler, bool(a.debug or a.debug_all))


if __name__ == "__main__":
    sys.exit(main())
