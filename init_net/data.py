"""Training data: DRRs of the built-in pelvis cohort rendered with :func:`warpdrr.render` on the fly.

A data set is ``n`` (target, pose, subject) triples: poses drawn uniformly in the pose range by
:func:`warpdrr.sample_poses`, spread evenly over the subjects, rendered in batches on the volumes'
device and kept there, already normalised (:func:`init_net.encoding.normalize_drr`). The moving
images of the "2" variants are the zero-pose DRRs of each subject, one per subject.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from warpdrr import Geometry, Volume, render, sample_poses

from .encoding import normalize_drr

__all__ = ["DrrSet", "render_set"]


@dataclass
class DrrSet:
    """Normalised DRRs on one device.

    Attributes:
        targets: (N, H, W) float32 normalised target images.
        poses: (N, 6) float32 poses (rx, ry, rz deg; tx, ty, tz mm) they were rendered at.
        subject_index: (N,) int64 index into ``subjects`` / ``moving``.
        moving: (S, H, W) float32 normalised zero-pose DRR of each subject.
        subjects: the subject ids, in ``moving``'s order.
    """

    targets: torch.Tensor
    poses: torch.Tensor
    subject_index: torch.Tensor
    moving: torch.Tensor
    subjects: list[int]

    def __len__(self) -> int:
        return self.targets.shape[0]

    def moving_for(self, index: torch.Tensor) -> torch.Tensor:
        return self.moving[self.subject_index[index]]


def render_set(
    volumes: dict[int, Volume],
    n: int,
    pose_range: str,
    geometry: Geometry,
    generator: torch.Generator,
    eight_bit: bool = False,
    batch_size: int = 512,
) -> DrrSet:
    """Render ``n`` normalised DRRs spread evenly over ``volumes`` (subject id -> Volume, all on one
    device) at poses uniform in ``pose_range``; ``generator`` (CPU) makes it reproducible."""
    if not volumes:
        raise ValueError("render_set needs at least one volume")
    subjects = sorted(volumes)
    devices = {volumes[s].device for s in subjects}
    if len(devices) != 1:
        raise ValueError(f"all volumes must be on one device, got {sorted(map(str, devices))}")
    device = devices.pop()
    if n < len(subjects):
        raise ValueError(f"{n} samples cannot cover {len(subjects)} subjects: ask for at least one per subject")
    poses = sample_poses(n, pose_range, generator)
    # Subject k gets samples k, k + S, k + 2S, ...: as even a split as n allows.
    subject_index = torch.arange(n) % len(subjects)
    targets = torch.empty((n, geometry.height, geometry.width), dtype=torch.float32, device=device)
    with torch.no_grad():
        for k, s in enumerate(subjects):
            rows = (subject_index == k).nonzero().flatten()
            for start in range(0, rows.numel(), batch_size):
                sel = rows[start : start + batch_size]
                raw = render(volumes[s], poses[sel].to(device), geometry)
                targets[sel.to(device)] = normalize_drr(raw, eight_bit, f"DRR of subject {s}")
        zero = torch.zeros((1, 6), device=device)
        moving = torch.cat(
            [normalize_drr(render(volumes[s], zero, geometry), eight_bit, f"zero-pose DRR of subject {s}") for s in subjects]
        )
    return DrrSet(targets, poses.to(device), subject_index.to(device), moving, subjects)
