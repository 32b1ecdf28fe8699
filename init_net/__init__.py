"""init_net: the paper's regression initializer, a ResNet-18 that predicts a coarse pose from a DRR.

    >>> import init_net, warpdrr
    >>> net = init_net.pretrained("1", "gao")                     # shipped checkpoint, CPU, eval mode
    >>> theta0 = net.predict(warpdrr.render(volume, pose, net.geometry))   # (B, 6) deg, mm

A patient-specific one, trained in minutes on the patient's own CT through the radiograph
simulator (:mod:`init_net.patient`), for X-ray-like images of that patient:

    >>> net = init_net.fit(volume, pose_range="gao", time_budget=300, out_dir="runs/patient")
    >>> theta0 = net.predict(xray, volume=volume)

Variants: ``"1"`` (target only), ``"2pe"`` (target + zero-pose DRR + positional encoding),
``"2peac"`` (plus absolute pixel coordinates); see :mod:`init_net.encoding`. Training:
``init-net train`` (cohort: :mod:`init_net.train`; ``--ct``: :mod:`init_net.patient`), both through
:class:`warpdrr.training.TrainingLoop`. Checkpoint format: :mod:`warpdrr.checkpoint`.
"""

from __future__ import annotations

from pathlib import Path

from warpdrr import POSE_RANGES

from .encoding import VARIANTS, absolute_coordinates, channel_count, normalize_drr, positional_encoding
from .model import Initializer
from .patient import PatientConfig, ct_record, fit, fit_or_load, volume_fingerprint

__all__ = [
    "Initializer",
    "pretrained",
    "fit",
    "fit_or_load",
    "PatientConfig",
    "ct_record",
    "volume_fingerprint",
    "checkpoint_path",
    "VARIANTS",
    "channel_count",
    "normalize_drr",
    "positional_encoding",
    "absolute_coordinates",
    "CHECKPOINT_DIR",
]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def checkpoint_path(variant: str = "1", pose_range: str = "gao") -> Path:
    """Where the shipped checkpoint of ``variant`` / ``pose_range`` lives (it may not exist)."""
    from .train import checkpoint_name

    if variant not in VARIANTS:
        raise ValueError(f"unknown initializer variant {variant!r}: choose one of {sorted(VARIANTS)}")
    if pose_range not in POSE_RANGES:
        raise ValueError(f"unknown pose range {pose_range!r}: choose one of {sorted(POSE_RANGES)}")
    return CHECKPOINT_DIR / checkpoint_name(variant, pose_range)


def pretrained(variant: str = "1", pose_range: str = "gao", device="cpu") -> Initializer:
    """Load the shipped checkpoint of ``variant`` trained on ``pose_range`` ("gao" or "extended").

    Raises FileNotFoundError naming the command that trains it when it is not shipped.
    """
    path = checkpoint_path(variant, pose_range)
    if not path.is_file():
        raise FileNotFoundError(
            f"no shipped initializer checkpoint {path.name} in {CHECKPOINT_DIR} (weights that do not fit the "
            f"repository's size budget are not shipped). Make it on a GPU with:\n"
            f"  init-net train --variant {variant} --range {pose_range} --time-budget 170 --out runs/{variant}-{pose_range}\n"
            f"(paper settings by default: 8,800 DRRs of subjects 0-17, Adam 1e-4, up to 1000 epochs; "
            f"--time-budget stops it cleanly after that many seconds)\n"
            f"then load it with init_net.Initializer.load(path) (training never writes into the package: a "
            f"maintainer copies a checkpoint into {CHECKPOINT_DIR} to ship it)"
        )
    return Initializer.load(path, device=device)
