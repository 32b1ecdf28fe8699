"""``warpdrr-learn``: train the learned similarities (MICCAI, TMI) and inspect their checkpoints.

    warpdrr-learn train --method miccai --device cuda --time-budget 240     # -> warpdrr/learned/checkpoints/miccai.safetensors
    warpdrr-learn train --method tmi --device cuda --time-budget 240
    warpdrr-learn info warpdrr/learned/checkpoints/miccai.safetensors

``python -m warpdrr.learned.cli`` is the same program.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from ..geometry import Geometry
from ..phantom import parse_subjects

__all__ = ["main"]

GEOMETRIES = {"paper": Geometry.paper, "prost-code": Geometry.prost_code}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warpdrr-learn", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train one learned similarity on DRRs of the built-in cohort",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--method", choices=["miccai", "tmi"], required=True)
    t.add_argument("--range", dest="pose_range", choices=["gao", "extended"], default="extended",
                   help="true poses uniform in this range")
    t.add_argument("--offset-range", choices=["gao", "extended"], default=None,
                   help="start offsets: this range times U(0.05, 1) (default: --range)")
    t.add_argument("--subjects", default="0-17", help="training phantoms")
    t.add_argument("--val-subjects", default="18-19", help="held-out validation phantoms")
    t.add_argument("--phantom-shape", type=int, default=128, help="phantom voxels per side (targets are rendered from it)")
    t.add_argument("--geometry", choices=sorted(GEOMETRIES), default="paper", help="the targets' C-arm preset")
    t.add_argument("--target-detector", type=int, default=128, help="the targets' detector pixels per side")
    t.add_argument("--step", type=float, default=1.0, help="the targets' ray step, mm")
    t.add_argument("--detector", type=int, default=64, help="projection detector pixels per side (same field of view)")
    t.add_argument("--projection-step", type=float, default=2.0, help="projection ray step, mm")
    t.add_argument("--feature-spacing", type=float, default=4.0, help="voxel size of the projected volumes, mm")
    t.add_argument("--model", default="{}", help="JSON dict of further model arguments, e.g. '{\"channels\": 3}'")
    t.add_argument("--batch-size", type=int, default=16)
    t.add_argument("--subjects-per-step", type=int, default=2)
    t.add_argument("--steps", type=int, default=100000, help="step cap; --time-budget usually ends the run first")
    t.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate")
    t.add_argument("--grad-clip", type=float, default=1.0, help="max gradient norm of the weights")
    aug = t.add_mutually_exclusive_group()
    aug.add_argument("--augment", dest="augment", action="store_true", default=None,
                     help="jitter the targets (default for tmi)")
    aug.add_argument("--no-augment", dest="augment", action="store_false", help="no jitter (default for miccai)")
    t.add_argument("--val-samples", type=int, default=64)
    t.add_argument("--val-every", type=int, default=50, help="validate every N steps")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="start no step after this many seconds (phantoms and validation included)")
    t.add_argument("--out", default=None, help="folder for <method>.safetensors and .json (default: the shipped folder)")
    t.add_argument("--storage", choices=["fp16", "fp32", "int8"], default="fp16", help="weight storage")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    t.add_argument("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD)")
    t.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("info", help="print a checkpoint's metadata (JSON)")
    i.add_argument("path")
    i.add_argument("--history", action="store_true", help="include the validation history")
    return p


def _config(a: argparse.Namespace, argv: list[str]):
    from .train import LearnConfig

    try:
        model = json.loads(a.model)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"warpdrr-learn: --model is not valid JSON: {exc}") from None
    if not isinstance(model, dict):
        raise SystemExit(f"warpdrr-learn: --model must be a JSON object, got {a.model!r}")
    model.setdefault("feature_spacing", a.feature_spacing)
    geometry = GEOMETRIES[a.geometry](step=a.step).with_detector(a.target_detector)
    kwargs = dict(
        method=a.method, pose_range=a.pose_range, offset_range=a.offset_range,
        train_subjects=parse_subjects(a.subjects), val_subjects=parse_subjects(a.val_subjects),
        phantom_shape=a.phantom_shape, geometry=geometry.to_dict(), detector=a.detector,
        projection_step=a.projection_step, model_config=model, batch_size=a.batch_size,
        subjects_per_step=a.subjects_per_step, steps=a.steps, lr=a.lr, grad_clip=a.grad_clip, augment=a.augment,
        val_samples=a.val_samples, val_every=a.val_every, seed=a.seed, time_budget=a.time_budget, out=a.out,
        storage=a.storage, git_commit=a.git_commit, progress=not a.no_progress,
        command="warpdrr-learn " + shlex.join(argv),
    )
    if a.device is not None:
        kwargs["device"] = a.device
    return LearnConfig(**kwargs)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv)
    if a.command == "train":
        from .train import train

        cfg = _config(a, argv)
        _, m = train(cfg)
        v, u = m["val"], m["untrained_val"]
        print(
            f"wrote {cfg.out_path} ({m['storage']['bytes'] / 1e6:.2f} MB {m['storage']['format']}): {m['steps']} steps "
            f"({m['samples_seen']} cases) in {m['train_seconds']} s, best at step {m['best_step']}; validation "
            f"direction loss {u['loss']:.3f} untrained -> {v['loss']:.3f} (cos rot {v['cos_rot']:.3f}, trans "
            f"{v['cos_trans']:.3f}; descent direction within 90 deg of the truth: rot {v['descent_rot']:.1%}, trans "
            f"{v['descent_trans']:.1%}); stored weights {m['storage']['val_loss_stored']:.3f}"
        )
        return 0
    if a.command == "info":
        from ..checkpoint import describe_checkpoint

        print(describe_checkpoint(a.path, history=a.history))
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
