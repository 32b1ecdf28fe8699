"""``init-net``: train initializer checkpoints and inspect them.

    init-net train --variant 1 --range gao --out init_net/checkpoints       # paper settings
    init-net info init_net/checkpoints/initializer-1-gao.safetensors

Multi-GPU: ``torchrun --nproc-per-node 4 -m init_net.cli train ...`` (torch's DDP).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from warpdrr import Geometry

from warpdrr.phantom import parse_subjects
from .encoding import VARIANTS
from .train import TrainConfig, train

__all__ = ["main"]

GEOMETRIES = {"paper": Geometry.paper, "prost-code": Geometry.prost_code}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="init-net", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train one initializer on DRRs of the built-in cohort")
    t.add_argument("--variant", choices=sorted(VARIANTS), default="1", help="input variant (default 1)")
    t.add_argument("--range", dest="pose_range", choices=["gao", "extended"], default="gao", help="pose range")
    t.add_argument("--subjects", default="0-17", help="training subjects of warpdrr.pelvis_phantom (default 0-17)")
    t.add_argument("--val-subjects", default="18-19", help="held-out validation subjects (default 18-19)")
    t.add_argument("--phantom-shape", type=int, default=128, help="phantom volume size in voxels per side (128)")
    t.add_argument("--geometry", choices=sorted(GEOMETRIES), default="paper", help="C-arm preset (paper)")
    t.add_argument("--detector", type=int, default=None, help="square detector of N pixels, same field of view")
    t.add_argument("--step", type=float, default=None, help="ray sample spacing in mm (preset's default)")
    t.add_argument("--samples", type=int, default=8800, help="training DRRs (paper: 8,800)")
    t.add_argument("--val-samples", type=int, default=800, help="validation DRRs (default 800)")
    t.add_argument("--epochs", type=int, default=1000, help="epochs (paper: 1000); see --time-budget")
    t.add_argument("--batch-size", type=int, default=256, help="batch size per process (default 256)")
    t.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper: 1e-4)")
    t.add_argument("--fresh-every", type=int, default=0, help="re-render the training set every N epochs (0: never)")
    t.add_argument("--eight-bit", action="store_true", help="the authors' 8-bit round trip of every image")
    t.add_argument("--imagenet", default=None, metavar="PATH", help="local torchvision resnet18 state dict file")
    t.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="start no epoch after this many seconds (data rendering included)")
    t.add_argument("--out", default=".", help="folder for initializer-<variant>-<range>.safetensors and .json")
    t.add_argument("--state", default=None, help="resumable training state file (default: beside the output)")
    t.add_argument("--resume", action="store_true", help="continue from --state")
    t.add_argument("--save-every", type=int, default=10, help="write the training state every N epochs")
    t.add_argument("--storage", choices=["int8", "fp16", "fp32"], default="int8", help="weight storage (int8)")
    t.add_argument("--qat-fraction", type=float, default=0.2,
                   help="int8: last fraction of epochs / time budget trained with int8-rounded weights (0.2)")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    t.add_argument("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")

    i = sub.add_parser("info", help="print a checkpoint's metadata (JSON)")
    i.add_argument("path")
    i.add_argument("--history", action="store_true", help="include the per-epoch loss history")
    return p


def _config(a: argparse.Namespace) -> TrainConfig:
    geometry = GEOMETRIES[a.geometry]() if a.step is None else GEOMETRIES[a.geometry](step=a.step)
    if a.detector is not None:
        geometry = geometry.with_detector(a.detector)
    kwargs = dict(
        variant=a.variant,
        pose_range=a.pose_range,
        train_subjects=parse_subjects(a.subjects),
        val_subjects=parse_subjects(a.val_subjects),
        phantom_shape=a.phantom_shape,
        geometry=geometry.to_dict(),
        samples=a.samples,
        val_samples=a.val_samples,
        epochs=a.epochs,
        batch_size=a.batch_size,
        lr=a.lr,
        fresh_every=a.fresh_every,
        eight_bit=a.eight_bit,
        imagenet=a.imagenet,
        amp=not a.no_amp,
        seed=a.seed,
        time_budget=a.time_budget,
        out_dir=a.out,
        state_path=a.state,
        resume=a.resume,
        save_every=a.save_every,
        storage=a.storage,
        qat_fraction=a.qat_fraction,
        git_commit=a.git_commit,
        command="init-net " + " ".join(shlex.quote(x) for x in sys.argv[1:]),
        progress=not a.no_progress,
    )
    if a.device is not None:
        kwargs["device"] = a.device
    return TrainConfig(**kwargs)


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    if a.command == "train":
        cfg = _config(a)
        model = train(cfg)
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 wrote the file
            return 0
        m = model.metadata
        s = m["storage"]
        print(
            f"wrote {cfg.out_path} ({s['bytes'] / 1e6:.2f} MB {s['format']}, "
            f"{s['quantization_aware_epochs']} int8-aware epochs): "
            f"{m['epochs']} epochs in {m['train_seconds']} s, best val MSE {m['val_loss']:.3f} at epoch {m['best_epoch']}; "
            f"stored vs fp32 max change {s['max_delta_deg']:.4f} deg / {s['max_delta_mm']:.4f} mm "
            f"on {s['n_images']} validation images ({'within' if s['bound_met'] else 'NOT within'} "
            f"{s['bound_deg']} deg / {s['bound_mm']} mm)"
        )
        return 0
    if a.command == "info":
        from warpdrr.checkpoint import describe_checkpoint

        print(describe_checkpoint(a.path, history=a.history))
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
