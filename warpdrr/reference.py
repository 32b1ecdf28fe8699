"""The torch reference renderer: the kernels' ray model in plain torch ops.

:func:`render_reference` computes the same function as the Warp kernels (same rays, same sample
lattice, same trilinear interpolant with zero padding), differentiable to any order: the tests use it
to cross-check the kernels, and :func:`warpdrr.render` runs it for ``backend="torch"`` (learned
similarities that need a second derivative of the image with respect to the pose). Much slower and
memory-hungry than the kernels; the two agree to float32 rounding (about 1e-5 relative on pelvis
DRRs; tests/test_render.py). Nothing here imports Warp.
"""

from __future__ import annotations

import torch

from .geometry import Geometry, Volume, check_render_inputs, check_render_size, pose_to_rt

__all__ = ["ray_directions", "render_reference", "trilinear_reference"]


def ray_directions(geometry: Geometry, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H, W, 3) unit vectors in the camera frame from the source to each pixel centre (see
    :class:`warpdrr.Geometry` for where the centres are)."""
    j = torch.arange(geometry.width, dtype=dtype, device=device)
    i = torch.arange(geometry.height, dtype=dtype, device=device)
    x = (j - (geometry.width - 1) / 2) * geometry.pixel_size + geometry.x0
    y = (i - (geometry.height - 1) / 2) * geometry.pixel_size_y + geometry.y0
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    d = torch.stack([xx, yy, torch.full_like(xx, geometry.sdd)], -1)
    return d / d.norm(dim=-1, keepdim=True)


def trilinear_reference(values: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation with zero padding at continuous indices u (..., 3) = (x, y, z)."""
    D, H, W = values.shape
    base = torch.floor(u.detach())
    frac = u - base
    base = base.long()
    flat = values.reshape(-1)
    total = 0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ix, iy, iz = base[..., 0] + dx, base[..., 1] + dy, base[..., 2] + dz
                inside = (ix >= 0) & (iy >= 0) & (iz >= 0) & (ix < W) & (iy < H) & (iz < D)
                index = (iz.clamp(0, D - 1) * H + iy.clamp(0, H - 1)) * W + ix.clamp(0, W - 1)
                v = flat[index] * inside
                wx = frac[..., 0] if dx else 1 - frac[..., 0]
                wy = frac[..., 1] if dy else 1 - frac[..., 1]
                wz = frac[..., 2] if dz else 1 - frac[..., 2]
                total = total + v * wx * wy * wz
    return total


def render_reference(volume: Volume, pose: torch.Tensor, geometry: Geometry, max_samples: int = 2**24) -> torch.Tensor:
    """Pure-torch DRR with exactly the kernels' ray model; differentiable to any order.

    Computes in ``pose.dtype`` (float64 poses give a float64 image from the float32 volume values cast
    up). ``max_samples`` bounds the samples evaluated at once (memory), by splitting the batch.
    """
    check_render_inputs(volume, pose, geometry)
    check_render_size(pose.shape[0], geometry, value_bytes=pose.element_size(), what="render_reference")
    dtype = pose.dtype
    values = volume.values.to(dtype)
    D, H, W = volume.shape
    spacing_xyz = torch.tensor(volume.spacing[::-1], dtype=dtype, device=pose.device)
    grid = torch.tensor([W, H, D], dtype=dtype, device=pose.device)
    centre = (grid - 1) / 2
    directions = ray_directions(geometry, dtype, pose.device)  # (h, w, 3)
    source = torch.tensor([0.0, 0.0, -geometry.sid], dtype=dtype, device=pose.device)
    rotations, translations = pose_to_rt(pose)
    images = []
    rays = geometry.height * geometry.width
    for b in range(pose.shape[0]):
        R, t = rotations[b], translations[b]
        u0 = (R.T @ (source - t)) / spacing_xyz + centre  # (3,)
        du = (directions @ R) / spacing_xyz  # (h, w, 3): R^T d per ray
        with torch.no_grad():
            safe = torch.where(du.abs() > 1e-12, du, torch.full_like(du, 1e-12))
            s0, s1 = (-1 - u0) / safe, (grid - u0) / safe
            # Only the segment from the source (s = 0) to the pixel (sdd / d_z away) is in the beam.
            near = torch.minimum(s0, s1).amax(-1).clamp_min(0)
            far = torch.minimum(torch.maximum(s0, s1).amin(-1), geometry.sdd / directions[..., 2])
            k_first = torch.ceil(near / geometry.step - 0.5)
            k_last = torch.floor(far / geometry.step - 0.5)
            count = (k_last - k_first + 1).clamp_min(0)
            n = int(count.max().item()) if rays else 0
        if n == 0:
            images.append(torch.zeros((geometry.height, geometry.width), dtype=dtype, device=pose.device))
            continue
        chunk = max(1, max_samples // n)
        flat_du = du.reshape(-1, 3)
        flat_k, flat_count = k_first.reshape(-1), count.reshape(-1)
        pieces = []
        for start in range(0, rays, chunk):
            sl = slice(start, start + chunk)
            offsets = torch.arange(n, dtype=dtype, device=pose.device)
            s = (flat_k[sl, None] + offsets + 0.5) * geometry.step  # (r, n)
            valid = offsets < flat_count[sl, None]
            u = u0 + s[..., None] * flat_du[sl, None, :]
            mu = trilinear_reference(values, u) * valid
            pieces.append(mu.sum(-1) * geometry.step)
        images.append(torch.cat(pieces).reshape(geometry.height, geometry.width))
    return torch.stack(images)
