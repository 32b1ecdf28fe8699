"""Is a registration's result believable? Tests of the final pose that need no ground truth.

:func:`warpdrr.register` calls a case *credible* when its values stayed finite and none of these
says it diverged:

* the projection of the volume's content (the box around its non-zero voxels) no longer overlaps the
  detector (:func:`on_detector`);
* the volume's centre is no longer between the X-ray source and the detector (:func:`depth_in_range`),
  the pose a C-arm can take;
* the final loss is no better (not lower) than the loss at the start, unless it is within the stopping
  tolerance of 0, a match (every loss in :mod:`warpdrr.similarity` is 0 for matching images), as for
  a case that started at the optimum and stayed there (:func:`improved`).

These catch a divergence, not a wrong answer: a pose that fits the target about as well as the truth
does, or a fit to an image of something else, passes them (docs/estimator.md, "What credible can
tell", gives the measurements behind leaving out a match test).

Frames and units as in :mod:`warpdrr.geometry`: the source at the camera origin's ``z = -sid``, the
detector plane at ``z = sdd - sid``, mm.
"""

from __future__ import annotations

import torch

from ..geometry import Geometry, Volume, pose_to_rt

__all__ = ["detector_bounds", "content_corners", "on_detector", "depth_in_range", "improved", "credible"]


def detector_bounds(geometry: Geometry) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) in mm of the detector's pixel area in its plane, camera x along
    columns and y along rows (the pixels' outer edges)."""
    pitch_y = geometry.pixel_size_y
    x0, y0 = float(geometry.x0), float(geometry.y0)
    half_x, half_y = geometry.width * geometry.pixel_size / 2, geometry.height * pitch_y / 2
    return x0 - half_x, x0 + half_x, y0 - half_y, y0 + half_y


def content_corners(volume: Volume) -> torch.Tensor:
    """(8, 3) corners in the volume frame (x, y, z mm) of the box holding every non-zero voxel, one
    voxel beyond their centres (where the trilinear interpolant reaches zero); (0, 3) for a volume
    without one. On the volume's device, float64."""
    nonzero = volume.values.detach() != 0
    lows, highs = [], []
    for axis in range(3):
        others = tuple(a for a in range(3) if a != axis)
        present = nonzero.any(dim=others).nonzero().flatten()
        if present.numel() == 0:
            return torch.zeros((0, 3), dtype=torch.float64, device=volume.device)
        n, s = volume.shape[axis], volume.spacing[axis]
        centre = (n - 1) / 2
        lows.append((float(present[0]) - 1 - centre) * s)
        highs.append((float(present[-1]) + 1 - centre) * s)
    # Volume axes (0, 1, 2) are the frame's (z, y, x).
    zs, ys, xs = (lows[0], highs[0]), (lows[1], highs[1]), (lows[2], highs[2])
    corners = [[x, y, z] for z in zs for y in ys for x in xs]
    return torch.tensor(corners, dtype=torch.float64, device=volume.device)


def on_detector(corners: torch.Tensor, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """(B,) bool: whether the projection of the box ``corners`` (8, 3 volume-frame mm) at ``pose``
    (B, 6 deg, mm) overlaps the detector. A box with corners on both sides of the source's plane
    counts as overlapping (its projection is unbounded); one wholly behind the source does not."""
    R, t = pose_to_rt(pose.detach().to(torch.float64))
    points = corners.to(R) @ R.transpose(-1, -2) + t[:, None, :]  # (B, 8, 3) camera frame
    depth = points[..., 2] + geometry.sid
    ahead = depth > 0
    safe = torch.where(ahead, depth, torch.ones_like(depth))
    u = points[..., 0] * geometry.sdd / safe
    v = points[..., 1] * geometry.sdd / safe
    inf = torch.full_like(u, float("inf"))
    x_min, x_max, y_min, y_max = detector_bounds(geometry)
    overlaps = (
        (torch.where(ahead, u, inf).amin(-1) <= x_max) & (torch.where(ahead, u, -inf).amax(-1) >= x_min)
        & (torch.where(ahead, v, inf).amin(-1) <= y_max) & (torch.where(ahead, v, -inf).amax(-1) >= y_min)
    )
    straddles = ahead.any(-1) & ~ahead.all(-1)
    return overlaps | straddles


def depth_in_range(pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """(B,) bool: the volume's centre (camera depth ``tz``) lies between the source and the detector."""
    depth = pose.detach()[:, 5].to(torch.float64) + geometry.sid
    return (depth > 0) & (depth < geometry.sdd)


def improved(initial_loss: torch.Tensor, final_loss: torch.Tensor, tol: float) -> torch.Tensor:
    """(B,) bool: the final loss is below the initial one, or within ``tol`` of 0 (a match)."""
    initial, final = initial_loss.detach().to(torch.float64), final_loss.detach().to(torch.float64)
    return (final < initial) | (final.abs() <= tol)


def credible(volume: Volume, geometry: Geometry, pose: torch.Tensor, initial_loss: torch.Tensor,
             final_loss: torch.Tensor, tol: float, non_finite: torch.Tensor) -> dict:
    """Per-case tests of the module docstring: a dict of (B,) bool CPU tensors ``credible``,
    ``finite``, ``on_detector``, ``depth_in_range`` and ``improved``."""
    finite = ~non_finite.cpu() & torch.isfinite(final_loss.detach()).cpu() & torch.isfinite(pose.detach()).all(-1).cpu()
    seen = on_detector(content_corners(volume), pose, geometry).cpu()
    depth = depth_in_range(pose, geometry).cpu()
    better = improved(initial_loss, final_loss, tol).cpu()
    return {"credible": finite & seen & depth & better, "finite": finite, "on_detector": seen,
            "depth_in_range": depth, "improved": better}
