"""Shared by ``bench.realism`` and ``bench.estimator_choice``: the real CT as a bone-only and a whole
volume on one grid, simulated radiograph targets at a realism level, starts, and one estimator run.

* :func:`load_real_ct`: ``warpdrr.load_ct`` of the CT with its pelvis segmentation (bone only: the
  paper's moving volume), and the whole CT's HU resampled (trilinear, -1000 HU beyond the scan) onto
  the same grid, so a pose means the same in both.
* :func:`targets`: ``warpdrr.simulate_xray`` of the whole CT at the truth poses with
  ``warpdrr.simulate.REALISM_LEVELS[level]`` (seeded).
* :func:`near_starts`: truth + uniform [-10, 10] deg per rotation axis and [-15, 15] mm per translation.
* :func:`run_estimator`: ``warpdrr.register`` in batches; returns per-case pose errors, iterations, time.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

import warpdrr
from warpdrr.io import TOTALSEGMENTATOR_PELVIS, whole_ct_on_grid
from warpdrr.metrics import bone_points, pose_errors

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pelvis-ct"
DEFAULT_CT = DATA / "example_ct.nii.gz"
DEFAULT_LABELS = DATA / "example_seg_fast_force_split.nii.gz"
NEAR_ROT_DEG, NEAR_TRANS_MM = 10.0, 15.0


def load_real_ct(shape: int, ct=DEFAULT_CT, labels=DEFAULT_LABELS) -> tuple[warpdrr.Volume, warpdrr.Volume]:
    """(bone-only volume, whole-CT volume with ``hu``) on one ``shape``^3 grid (CPU)."""
    bone, world = warpdrr.load_ct(ct, labels=labels, keep=TOTALSEGMENTATOR_PELVIS, shape=shape, return_affine=True)
    return bone, whole_ct_on_grid(ct, bone, world)


def targets(whole: warpdrr.Volume, truth: torch.Tensor, geometry: warpdrr.Geometry, level, seed: int,
            batch: int = 256) -> torch.Tensor:
    """(B, H, W) simulated radiographs of ``whole`` at ``truth`` at realism ``level`` (a name in
    ``warpdrr.simulate.REALISM_LEVELS`` or a dict of ``simulate_xray`` options), seeded per batch."""
    options = warpdrr.simulate.REALISM_LEVELS[level] if isinstance(level, str) else level
    out = [warpdrr.simulate_xray(whole, truth[i:i + batch], geometry, seed=seed + i, **options)
           for i in range(0, truth.shape[0], batch)]
    return torch.cat(out)


def near_starts(truth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """truth + uniform offsets within +-10 deg per rotation axis and +-15 mm per translation axis."""
    return warpdrr.perturb_poses(truth, NEAR_ROT_DEG, NEAR_TRANS_MM, generator)


def run_estimator(volume: warpdrr.Volume, target: torch.Tensor, geometry: warpdrr.Geometry, start: torch.Tensor,
                  truth: torch.Tensor, points: torch.Tensor, batch: int, **register_kwargs) -> dict:
    """``warpdrr.register`` over the cases in batches of ``batch`` (``warpdrr.register_best_of`` when
    the keyword arguments name ``candidates``); per-case CPU tensors (``pose_errors`` keys,
    ``iterations``: of every run together for best-of) and ``seconds`` (wall time of all batches)."""
    device = volume.device
    best_of = "candidates" in register_kwargs
    call = warpdrr.register_best_of if best_of else warpdrr.register
    rows, seconds = [], 0.0
    for i in range(0, target.shape[0], batch):
        t0 = time.perf_counter()
        result = call(volume, target[i:i + batch].to(device), geometry, start[i:i + batch].to(device),
                      **register_kwargs)
        seconds += time.perf_counter() - t0
        iterations = sum(r.iterations.cpu() for r in result.results) if best_of else result.iterations.cpu()
        rows.append((result.pose.cpu(), iterations))
    pose = torch.cat([r[0] for r in rows])
    errors = pose_errors(pose.to(truth.dtype), truth.cpu(), points.cpu())
    errors = {k: v.cpu() for k, v in errors.items()}
    errors["iterations"] = torch.cat([r[1] for r in rows])
    errors["seconds"] = seconds
    return errors


def initializer_errors(start: torch.Tensor, truth: torch.Tensor, points: torch.Tensor) -> dict:
    """Per-case pose errors of the starts themselves (the initializer-only rows)."""
    errors = {k: v.cpu() for k, v in pose_errors(start.cpu().to(truth.dtype), truth.cpu(), points.cpu()).items()}
    errors["iterations"] = torch.zeros(truth.shape[0], dtype=torch.int64)
    errors["seconds"] = 0.0
    return errors


def summary(errors: dict, threshold_mm: float = 10.0) -> dict:
    """success (fraction mTRE < threshold), rot / trans RMSE (mean of per-case RMSE), median mTRE,
    median iterations, seconds per case."""
    n = errors["mtre"].numel()
    return {
        "cases": n,
        "success": float((errors["mtre"] < threshold_mm).float().mean()),
        "rot_rmse": float(errors["rot_rmse"].mean()),
        "trans_rmse": float(errors["trans_rmse"].mean()),
        "mtre_median": float(errors["mtre"].median()),
        "iters_median": float(errors["iterations"].float().median()),
        "seconds_per_case": errors["seconds"] / max(n, 1),
    }


def points_of(volume: warpdrr.Volume) -> torch.Tensor:
    """The bone points mTRE is measured on (seeded)."""
    return bone_points(volume, generator=torch.Generator().manual_seed(0))
