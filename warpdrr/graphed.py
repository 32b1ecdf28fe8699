"""``GraphedRenderer``: :func:`warpdrr.render` for one volume, geometry and batch size, replayed from
CUDA graphs.

A registration loop renders the same volume, geometry and batch size at every iteration. At small
batches what bounds it is the host's work per call (input checks, cache look-ups, wrapping tensors for
Warp, setting kernel arguments, launching), not the GPU's. This renderer does that work once: it
wraps fixed pose, image and gradient buffers, captures the ray march and the pose adjoint into two
CUDA graphs (``torch.cuda.CUDAGraph``; the Warp kernels are launched on the capturing stream), and a
call copies the pose in, replays, and returns a copy of the image. A graph's second launch costs
the host nothing, so a small batch's forward graph also marches each ray in segments, a thread per
(ray, segment), which fills the GPU (kernels.raymarch, "Segments"). Pose gradients are render()'s
bit for bit (the same launches); images too, except where the forward splits rays, whose pixels add
the same samples in another order: equal to float rounding (tests/test_graphed.py).
"""

from __future__ import annotations

import itertools

import torch

from .geometry import Geometry, Volume
from .render import (
    DEFAULT_CELL,
    _check_inputs,
    _check_march_options,
    _check_scene,
    _finite_test,
    _Launcher,
    _RayMarch,
    _volume_buffers,
)

__all__ = ["GraphedRenderer"]


class GraphedRenderer:
    """``render(volume, pose, geometry, ...)`` at a fixed batch size, replayed from CUDA graphs.

    Args:
        volume: the CT volume (see :class:`warpdrr.Volume`), on the device the renderer runs on. Its
            values must not require grad (this renderer differentiates with respect to the pose
            only; :func:`warpdrr.render` also gives the volume gradient) and must not change after
            construction: a call raises if they did (build a new renderer).
        geometry: the C-arm (see :class:`warpdrr.Geometry`).
        batch_size: poses per call, B.
        skip_empty, cell, sampler: as for :func:`warpdrr.render`.

    Calling it with a (B, 6) pose (rx, ry, rz degrees; tx, ty, tz mm; float32 or float64, on the
    volume's device) returns the (B, H, W) float32 image, a new tensor, differentiable with respect
    to the pose (gradients in the pose's dtype). Poses that are not finite raise ValueError, as
    render does, before the call returns.

    On CUDA the ray march and the pose adjoint are CUDA graphs captured at construction (a few
    milliseconds) over buffers the renderer keeps for its lifetime (pose, image, incoming gradient and
    pose gradient: about 2 x B x H x W floats; the graphs' scratch, segment and block sums, in their
    private memory pool: 12 floats per 256 rays, and the segment sums of a split forward, one float
    per ray and segment). Calls replay them on
    torch's current stream: calls from other streams need the usual stream synchronisation, and
    one renderer serves one thread at a time. On the CPU there are no graphs: the same launches run
    from the same buffers.

    A backward after a later call re-copies its own pose into the buffer first, so it never takes
    another call's pose; repeated backward (``retain_graph=True``) is supported.
    """

    def __init__(
        self,
        volume: Volume,
        geometry: Geometry,
        batch_size: int,
        *,
        skip_empty: bool = True,
        cell: int = DEFAULT_CELL,
        sampler: str = "exact",
    ):
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive number of poses, got {batch_size!r}")
        _check_scene(volume, geometry)
        if volume.values.requires_grad:
            raise ValueError(
                "GraphedRenderer differentiates with respect to the pose only, but the volume's values "
                "require grad: use warpdrr.render for volume gradients, or a Volume of detached values"
            )
        _check_march_options(sampler, cell)
        self.volume, self.geometry, self.batch_size = volume, geometry, batch_size
        self.device = device = volume.device
        values = volume.values.detach().contiguous()
        # The values' tensor, version counter and address, as Volume's own caches key them.
        self._values_state = (volume.values, volume.values._version, volume.values.data_ptr())
        skip = bool(skip_empty)
        occupancy, padded = _volume_buffers(volume, cell, skip)
        image_shape = (batch_size, geometry.height, geometry.width)
        self._pose = torch.zeros((batch_size, 6), dtype=torch.float32, device=device)
        self._image = torch.zeros(image_shape, dtype=torch.float32, device=device)
        self._grad_image = torch.zeros(image_shape, dtype=torch.float32, device=device)
        # The buffers the launches read, held for as long as the graphs may replay them.
        self._held = (values, padded, occupancy)
        # Which call's pose the pose buffer holds (see _pose_gradient).
        self._calls = itertools.count(1)
        self._pose_of_call = 0

        def march_on_current_stream():
            return _RayMarch(_Launcher(device), values, padded, occupancy, volume.spacing, self._pose, geometry,
                             cell, skip, sampler)

        if device.type != "cuda":
            self._march = march_on_current_stream()
            self._forward_graph = self._backward_graph = None
            return
        # Capture on a side stream, after a warm-up there: the first launch of a kernel loads its
        # module and records its launch, neither of which may happen inside a capture.
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            self._march = march_on_current_stream()
            self._march.image(self._image, split=True)
            self._march.pose_gradient(self._grad_image)
            self._forward_graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self._forward_graph, stream=side):
                # A small batch's rays split into segments: the second launch is free in a graph.
                self._march.image(self._image, split=True)
            self._backward_graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self._backward_graph, stream=side, pool=self._forward_graph.pool()):
                self._grad_pose = self._march.pose_gradient(self._grad_image)
        torch.cuda.current_stream(device).wait_stream(side)

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, H, W) float32 DRRs at ``pose`` (B, 6) (see the class docstring)."""
        _check_inputs(self.volume, pose, self.geometry, finite=False)  # the kernels test the values
        if pose.shape[0] != self.batch_size:
            raise ValueError(f"this GraphedRenderer renders batches of {self.batch_size} poses, got {pose.shape[0]}")
        values, version, address = self._values_state
        current = self.volume.values
        if current is not values or current._version != version or current.data_ptr() != address:
            raise ValueError(
                "the volume's values changed since this GraphedRenderer was built (its graphs read the "
                "old ones): build a new renderer"
            )
        if pose.requires_grad and torch.is_grad_enabled():
            return _GraphedDRR.apply(pose, self)
        return self._render(pose)

    def _render(self, pose: torch.Tensor) -> torch.Tensor:
        self._pose.copy_(pose.detach())
        self._pose_of_call = next(self._calls)
        finite_test = _finite_test(self.device)
        launcher = _Launcher(self.device) if self.device.type == "cuda" else self._march.launcher
        finite_test.queue(launcher, self.batch_size, self._march.poses)
        if self._forward_graph is not None:
            self._forward_graph.replay()
            image = self._image.clone()
        else:
            image = torch.empty_like(self._image)
            self._march.image(image, split=True)
        finite_test.raise_unless_finite(pose)
        return image

    def _pose_gradient(self, pose: torch.Tensor, call: int, grad_image: torch.Tensor) -> torch.Tensor:
        """dL/dpose (B, 6) float32 of call number ``call`` at ``pose`` for dL/dimage ``grad_image``."""
        if self._pose_of_call != call:  # a later call overwrote the pose buffer
            self._pose.copy_(pose.detach())
            self._pose_of_call = call
        self._grad_image.copy_(grad_image)
        if self._backward_graph is None:
            return self._march.pose_gradient(self._grad_image)
        self._backward_graph.replay()
        return self._grad_pose.clone()

    def __repr__(self) -> str:
        graphs = "CUDA graphs" if self._forward_graph is not None else "no graphs (CPU)"
        return f"GraphedRenderer(batch_size={self.batch_size}, {self.geometry}, {self.volume}, {graphs})"


class _GraphedDRR(torch.autograd.Function):
    """Autograd for :class:`GraphedRenderer`: the image from the forward graph, dL/dpose from the
    backward graph."""

    @staticmethod
    def forward(ctx, pose, renderer):
        image = renderer._render(pose)
        ctx.renderer, ctx.call = renderer, renderer._pose_of_call
        ctx.save_for_backward(pose)
        return image

    @staticmethod
    def backward(ctx, grad_image):
        (pose,) = ctx.saved_tensors
        grad_pose = ctx.renderer._pose_gradient(pose, ctx.call, grad_image)
        return grad_pose.to(pose.dtype), None
