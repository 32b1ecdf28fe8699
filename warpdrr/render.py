"""The public renderers: ``render(volume, pose, geometry)`` and ``render_channels``.

Two backends compute ``render``'s function (same rays, same sample lattice, same trilinear
interpolant):

* ``"warp"`` (default): the Warp kernels of ``warpdrr.kernels``, launched and bridged to torch
  autograd by ``warpdrr.bridge``. Fast, first derivatives only (Warp has no double backward).
* ``"torch"``: :func:`warpdrr.render_reference` (``warpdrr.reference``), plain torch ops,
  differentiable to any order; the tests use it to cross-check the kernels, and learned similarities
  that need a second derivative of the image with respect to the pose use it for that path. Much
  slower and memory-hungry.

The two agree to float32 rounding (about 1e-5 relative on pelvis DRRs; see tests/test_render.py).
"""

from __future__ import annotations

import torch

from . import bridge
from .bridge import DEFAULT_CELL
from .geometry import Geometry, Volume, check_pose, check_render_inputs, check_spacing
from .reference import render_reference

__all__ = ["render", "render_channels"]


def render(
    volume: Volume,
    pose: torch.Tensor,
    geometry: Geometry,
    *,
    backend: str = "warp",
    skip_empty: bool = True,
    cell: int = DEFAULT_CELL,
    sampler: str = "exact",
) -> torch.Tensor:
    """Render DRRs of ``volume`` at ``pose`` under ``geometry``.

    Args:
        volume: attenuation per mm on a voxel grid (see :class:`warpdrr.Volume` for its frame).
        pose: (B, 6) tensor (rx, ry, rz in degrees; tx, ty, tz in mm) mapping volume coordinates into
            the camera frame, ``p_cam = R p_vol + t``, ``R = Rx(rx) Ry(ry) Rz(rz)``. The device of
            ``pose`` picks the device ("cpu" or "cuda"); the volume must already be there.
        geometry: the C-arm (see :class:`warpdrr.Geometry`).
        backend: ``"warp"`` (fast kernels) or ``"torch"`` (reference, twice differentiable).
        skip_empty: skip cells whose voxels are all zero (exact; warp backend only, and
            only when the volume's values do not require grad).
        cell: empty-space cell size in voxels.
        sampler: ``"exact"`` (trilinear from 8 loads, the function the gradients differentiate) or
            ``"texture"`` (forward reads a wp.Texture3D: hardware filtering on CUDA, faster, images
            within ~1e-3 relative of exact because the hardware keeps 8 fractional weight bits;
            gradients stay those of the exact interpolant). Warp backend only.

    Returns:
        (B, H, W) float32 line integrals sum(mu * step) (dimensionless), row 0 at the detector's
        -y edge. Differentiable with respect to ``pose`` and to ``volume.values`` if it requires grad.
        Poses in a batch are independent: each image depends only on its own pose.

    Raises:
        TypeError / ValueError naming the problem for a wrong type, shape, dtype, device or option,
        and for a NaN or infinite pose (also one beyond float32's range, which the kernels compute
        in). A kernel runs that last test ahead of the ray march; on CUDA its answer is read after
        the kernels are queued (so the host need not wait for earlier GPU work), and the call still
        raises before returning.
    """
    if backend == "torch":
        return render_reference(volume, pose, geometry)  # which checks its inputs itself
    if backend != "warp":
        raise ValueError(f"unknown backend {backend!r}: choose 'warp' or 'torch'")
    check_render_inputs(volume, pose, geometry, finite=False)  # the kernels test the values
    bridge.check_march_options(sampler, cell)
    test = bridge.finite_test(pose.device)
    image = bridge.march(volume, pose, geometry, skip_empty=skip_empty, cell=cell, sampler=sampler, finite_test=test)
    # The kernels may already have run on a bad pose: a non-finite ray has no samples, and the image
    # is dropped here.
    test.raise_unless_finite(pose)
    return image


def render_channels(
    channels: torch.Tensor,
    spacing,
    pose: torch.Tensor,
    geometry: Geometry,
    *,
    skip_empty: bool = True,
    cell: int = DEFAULT_CELL,
) -> torch.Tensor:
    """Line integrals of several volumes on one grid at once: ``(B, C, H, W)`` from ``(C, D, H, W)``.

    Channel c of the result is, to float rounding, ``render(Volume(channels[c], spacing), pose,
    geometry)``: the same rays, sample lattice and trilinear interpolant. The ray march carries four
    channels per sample (one march per ray for each group of up to four channels), so C channels cost
    about ceil(C / 4) renders rather than C. For material densities (a radiograph simulator) and
    label maps (one channel per structure).

    Not differentiable: forward only, the result does not require grad. Use :func:`render` per
    channel for gradients.

    What the march reads of each group of four channels (a zero-padded copy and the empty-space map
    of their union) is cached with the ``channels`` tensor until it changes, so repeated calls with
    the same tensor (batches of poses) build it once.

    Args:
        channels: (C, D, H, W) float32 tensor on the pose's device, finite; each channel is a volume
            in :class:`warpdrr.Volume`'s frame and storage convention (e.g. attenuation per mm).
        spacing: voxel size in mm along axes (0, 1, 2) of each channel (three positive numbers).
        pose: (B, 6) tensor (rx, ry, rz in degrees; tx, ty, tz in mm), as for :func:`render`.
        geometry: the C-arm (see :class:`warpdrr.Geometry`).
        skip_empty: skip cells where every channel of a group of four is zero (exact).
        cell: empty-space cell size in voxels.

    Returns:
        (B, C, H, W) float32 line integrals sum(value * step), row 0 at the detector's -y edge.

    Raises:
        TypeError / ValueError naming the problem for a wrong type, shape, dtype, device or option,
        non-finite values, or a NaN or infinite pose (as :func:`render`).
    """
    bridge.check_channels(channels, pose)
    spacing = check_spacing(spacing)
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    check_pose(pose, finite=False)  # the kernels test the values
    bridge.check_march_options("exact", cell)
    test = bridge.finite_test(pose.device)
    image = bridge.march_channels(
        channels, spacing, pose, geometry, skip_empty=bool(skip_empty), cell=cell, finite_test=test
    )
    test.raise_unless_finite(pose)
    return image
