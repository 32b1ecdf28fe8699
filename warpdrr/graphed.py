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

``GraphedLoss`` (``GraphedRenderer.graph_loss``) goes one step further for a loop that needs a loss's
gradient rather than an image: the ray march, the loss, the loss's backward to the image and the pose
adjoint are one graph, so the host does not queue the loss's operations or run autograd's engine.
"""

from __future__ import annotations

import contextlib
import itertools
import warnings
from typing import Callable

import torch

from . import bridge
from .bridge import DEFAULT_CELL
from .geometry import Geometry, Volume, check_render_inputs, check_render_size, check_scene, check_step

__all__ = ["GraphedRenderer", "GraphedLoss"]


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
    milliseconds) over buffers the renderer keeps for its lifetime: pose, pose gradient, and one
    B x H x W float buffer for the image and then the incoming gradient (a call returns a copy of the
    image); at small batches the split forward's segment sums, one float per ray and segment but the
    first (which the image buffer holds); and the pose adjoint's block sums, 12 floats per 256 rays.
    The graphs allocate nothing themselves, so their private memory pools stay empty. Calls replay
    them on torch's current stream: calls from other streams need the usual stream synchronisation,
    and one renderer serves one thread at a time. On the CPU there are no graphs: the same launches run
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
        check_scene(volume, geometry)
        check_step(geometry, volume.shape, volume.spacing)
        check_render_size(batch_size, geometry, what="GraphedRenderer")
        if volume.values.requires_grad:
            raise ValueError(
                "GraphedRenderer differentiates with respect to the pose only, but the volume's values "
                "require grad: use warpdrr.render for volume gradients, or a Volume of detached values"
            )
        bridge.check_march_options(sampler, cell, geometry)
        self.volume, self.geometry, self.batch_size = volume, geometry, batch_size
        self.device = device = volume.device
        values = volume.values.detach().contiguous()
        # The values' tensor and version, as the bridge's caches of what the march reads key them.
        self._values_state = (volume.values, bridge.tensor_version(volume.values))
        skip = bool(skip_empty)
        buffers = bridge.march_buffers(volume.values, cell, skip, sampler)
        image_shape = (batch_size, geometry.height, geometry.width)
        self._pose = torch.zeros((batch_size, 6), dtype=torch.float32, device=device)
        # The forward graph writes the image here and a call returns a copy, so the backward graph
        # reads its incoming gradient from the same buffer: one image of memory fewer.
        self._image = torch.zeros(image_shape, dtype=torch.float32, device=device)
        # The buffers the launches read, held for as long as the graphs may replay them.
        self._held = (values, buffers)
        # Which call's pose the pose buffer holds (see _pose_gradient).
        self._calls = itertools.count(1)
        self._pose_of_call = 0

        def march_on_current_stream():
            return bridge.RayMarch(
                bridge.Launcher(device), values, buffers, volume.spacing, self._pose, geometry, cell, skip, sampler
            )

        def make_scratch(march):
            # Every buffer the launches write is the renderer's, made outside the captures, so the
            # graphs allocate nothing and their private memory pools stay empty: in a pool the
            # allocator would serve even these few KB from a segment of their own (2 MB, or 20 MB for
            # a buffer of 1-10 MB) that no other tensor could share. graph_loss's graphs write the
            # same buffers. A small batch's split forward adds its rays' segments in the first.
            segment_sums = None
            if march.segments > 1:
                segment_sums = torch.empty(march.segment_sums_shape, dtype=torch.float32, device=device)
            partials = torch.empty(march.adjoint_partials_shape, dtype=torch.float32, device=device)
            self._segment_sums, self._adjoint_partials = segment_sums, partials
            self._grad_pose = torch.empty((batch_size, 6), dtype=torch.float32, device=device)

        if device.type != "cuda":
            self._march = march_on_current_stream()
            make_scratch(self._march)
            self._forward_graph = self._backward_graph = self._capture_stream = None
            return
        # Capture on a side stream, after a warm-up there: the first launch of a kernel loads its
        # module and records its launch, neither of which may happen inside a capture. The march's
        # launches go to that stream, so later captures (graph_loss) use it too.
        side = self._capture_stream = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            self._march = march_on_current_stream()
            make_scratch(self._march)
            self.march_image()
            self.march_pose_gradient(self._image)
            self._forward_graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self._forward_graph, stream=side):
                self.march_image()
            self._backward_graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self._backward_graph, stream=side, pool=self._forward_graph.pool()):
                self.march_pose_gradient(self._image)
        torch.cuda.current_stream(device).wait_stream(side)

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, H, W) float32 DRRs at ``pose`` (B, 6) (see the class docstring)."""
        self._check(pose)
        if pose.requires_grad and torch.is_grad_enabled():
            return _GraphedDRR.apply(pose, self)
        return self._render(pose)

    @property
    def segments(self) -> int:
        """How many segments the forward splits each ray into (1: a thread per ray; more only for
        small CUDA batches, whose pixels then equal render()'s to float rounding)."""
        return self._march.segments

    @property
    def buffers(self) -> dict[str, torch.Tensor]:
        """The buffers the renderer's launches write, by name ("pose", "image", "segment_sums" when
        rays split, "adjoint_partials", "grad_pose"): what it holds besides the volume's buffers."""
        named = {
            "pose": self._pose,
            "image": self._image,
            "segment_sums": self._segment_sums,
            "adjoint_partials": self._adjoint_partials,
            "grad_pose": self._grad_pose,
        }
        return {name: buffer for name, buffer in named.items() if buffer is not None}

    @property
    def graph_pool(self) -> tuple | None:
        """The memory pool id of the renderer's CUDA graphs (None on the CPU, where there are none)."""
        return None if self._forward_graph is None else tuple(self._forward_graph.pool())

    # The renderer's buffers and launches, for a caller that queues them inside a larger step of its
    # own (GraphedLoss; the registration's device loop, warpdrr.register.device) instead of calling
    # the renderer: write the pose buffer, queue march_image and march_pose_gradient on
    # capture_stream, read the results from the returned buffers before the next launch overwrites
    # them. No checks run here: these are what __call__ and the graphs replay.

    @property
    def pose_buffer(self) -> torch.Tensor:
        """The (B, 6) float32 pose buffer the launches read (deg, mm)."""
        return self._pose

    @property
    def capture_stream(self) -> torch.cuda.Stream | None:
        """The side stream the renderer's graphs were captured on and its launches warmed up on;
        a larger capture queues them there too (None on the CPU)."""
        return self._capture_stream

    def graph_loss(self, loss: Callable[[torch.Tensor], torch.Tensor]) -> "GraphedLoss":
        """``loss(image)`` and its gradient with respect to the pose, as one CUDA graph replay per
        call: see :class:`GraphedLoss`."""
        return GraphedLoss(self, loss)

    def march_image(self) -> torch.Tensor:
        """Queue the march at the pose buffer into the (B, H, W) float32 image buffer, and return that
        buffer. A small batch's rays split into segments: the second launch is free in a graph."""
        self._march.image(self._image, split=True, segment_sums=self._segment_sums)
        return self._image

    def march_pose_gradient(self, grad_image: torch.Tensor) -> torch.Tensor:
        """Queue dL/dpose for ``grad_image`` (B, H, W) float32 contiguous at the pose buffer into the
        (B, 6) float32 pose-gradient buffer, and return that buffer."""
        return self._march.pose_gradient(grad_image, partials=self._adjoint_partials, grad_pose=self._grad_pose)

    def _check(self, pose: torch.Tensor) -> None:
        check_render_inputs(self.volume, pose, self.geometry, finite=False)  # the kernels test the values
        if pose.shape[0] != self.batch_size:
            raise ValueError(f"this GraphedRenderer renders batches of {self.batch_size} poses, got {pose.shape[0]}")
        values, version = self._values_state
        current = self.volume.values
        if current is not values or bridge.tensor_version(current) != version:
            raise ValueError(
                "the volume's values changed since this GraphedRenderer was built (its graphs read the "
                "old ones): build a new renderer"
            )

    def _load(self, pose: torch.Tensor):
        """Copy ``pose`` into the pose buffer and queue its finite test; returns the test, whose
        answer the caller reads once its work is queued."""
        self._pose.copy_(pose.detach())
        self._pose_of_call = next(self._calls)
        finite_test = bridge.finite_test(self.device)
        launcher = bridge.Launcher(self.device) if self.device.type == "cuda" else self._march.launcher
        finite_test.queue(launcher, self.batch_size, self._march.poses)
        return finite_test

    def _render(self, pose: torch.Tensor) -> torch.Tensor:
        finite_test = self._load(pose)
        if self._forward_graph is not None:
            self._forward_graph.replay()
            image = self._image.clone()
        else:
            self.march_image()
            image = self._image.clone()
        finite_test.raise_unless_finite(pose)
        return image

    def _pose_gradient(self, pose: torch.Tensor, call: int, grad_image: torch.Tensor) -> torch.Tensor:
        """dL/dpose (B, 6) float32 of call number ``call`` at ``pose`` for dL/dimage ``grad_image``."""
        if self._pose_of_call != call:  # a later call overwrote the pose buffer
            self._pose.copy_(pose.detach())
            self._pose_of_call = call
        self._image.copy_(grad_image)
        if self._backward_graph is None:
            self.march_pose_gradient(self._image)
        else:
            self._backward_graph.replay()
        return self._grad_pose.clone()

    def __repr__(self) -> str:
        graphs = "CUDA graphs" if self._forward_graph is not None else "no graphs (CPU)"
        return f"GraphedRenderer(batch_size={self.batch_size}, {self.geometry}, {self.volume}, {graphs})"


class GraphedLoss:
    """``loss(render(pose))`` and its gradient with respect to the pose, from one CUDA graph replay.

    Made by :meth:`GraphedRenderer.graph_loss`. A registration or benchmark step (render, compare
    with the target, backward) is a few dozen small GPU operations at batch 1, and queueing them
    (torch's autograd engine included) takes the host longer than the GPU takes to run them. This
    captures the whole step, the ray march, ``loss``'s torch operations, their backward (to the
    image) and the pose adjoint, into one graph, so a call costs the host one pose copy, the finite
    test and one replay. It is torch's "whole network capture" recipe applied to the renderer.

    Args:
        renderer: the :class:`GraphedRenderer` whose volume, geometry, batch size and buffers the
            step uses (its calls and this step's may alternate).
        loss: a function of the (B, H, W) float32 image returning a floating-point tensor of any
            shape, on the renderer's device, differentiable in the image; the gradient is that of
            its sum, so per-pose losses (B,) give each pose its own gradient. It is run twice on the
            renderer's capture stream at construction (warm-up), then captured. On CUDA it must be
            capturable: no host synchronisation (``.item()``, printing values, data-dependent shapes
            or branches). The second warm-up runs with torch's sync debug mode set to "error", so
            such a loss raises ValueError before any capture begins; one that fails in the capture
            itself raises ValueError too, and the device's random generator is left usable. Tensors
            it closes over are read at their addresses at every replay, so an in-place update
            (``target.copy_(new)``) is seen; rebinding a name, or any Python value, is fixed at
            capture.

    Calling it with a (B, 6) pose (rx, ry, rz degrees; tx, ty, tz mm; float32 or float64) returns
    ``(value, grad)``: ``loss``'s value (new tensor, detached) and d sum(value) / d pose (B, 6) in the
    pose's dtype. These are plain tensors, not an autograd graph: the pose's ``.grad`` is not set.
    A pose that is not finite raises ValueError naming its rows, as :func:`warpdrr.render` does. On
    the CPU there is no graph: the same computation runs eagerly.

    Memory: the ray march's buffers are the renderer's. The loss's temporaries (its intermediate
    images and their gradients) stay reserved in the graph's own memory pool for as long as this
    object lives, rounded up as torch's allocator rounds its segments: 2 MB while they are small,
    20 MB for temporaries of 1-10 MB.
    """

    def __init__(self, renderer: GraphedRenderer, loss: Callable[[torch.Tensor], torch.Tensor]):
        if not isinstance(renderer, GraphedRenderer):
            raise TypeError(f"renderer must be a warpdrr.GraphedRenderer, got {type(renderer).__name__}")
        if not callable(loss):
            raise TypeError(f"loss must be a function of the image, got {type(loss).__name__}")
        self.renderer, self.loss = renderer, loss
        self._graph = None
        device = renderer.device
        if device.type != "cuda":
            self._step()  # checks what loss returns now rather than at the first call
            return
        side = renderer.capture_stream
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            # Two warm-ups before capture, as torch asks of autograd and of lazily initialised
            # operations. The first lets the loss's own errors surface as they are; the second makes a
            # host synchronisation an error, so the usual uncapturable loss is refused before a capture
            # begins (a failed capture leaves state behind: see _recover_generator).
            self._step()
            graph = torch.cuda.CUDAGraph()
            try:
                with synchronisation_raises():
                    self._step()
                with torch.cuda.graph(graph, stream=side):
                    self._value, self._grad_pose = self._step()
            except RuntimeError as error:
                _recover_generator(device)
                first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                raise ValueError(
                    f"the loss could not be captured in a CUDA graph ({first_line}): it must run on the GPU "
                    "without host synchronisation (no .item(), no data-dependent shapes or branches)"
                ) from error
        torch.cuda.current_stream(device).wait_stream(side)
        self._graph = graph

    def _step(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Queue the march at the pose buffer, the loss, its backward and the pose adjoint."""
        renderer = self.renderer
        image = renderer.march_image().detach().requires_grad_(True)
        with torch.enable_grad():
            value = self.loss(image)
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            raise TypeError(f"loss must return a floating-point tensor, got {_describe(value)}")
        if value.device != renderer.device:
            raise ValueError(f"loss returned a tensor on {value.device}, the renderer is on {renderer.device}")
        if not value.requires_grad:
            raise ValueError("loss's value does not depend on the image (no gradient flows back to it)")
        (grad_image,) = torch.autograd.grad(value.sum(), image)
        grad_pose = renderer.march_pose_gradient(grad_image.to(torch.float32).contiguous())
        return value.detach(), grad_pose

    def __call__(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss value, d sum(value) / d pose) at ``pose`` (B, 6) (see the class docstring)."""
        renderer = self.renderer
        renderer._check(pose)
        finite_test = renderer._load(pose)
        if self._graph is not None:
            self._graph.replay()
            value, grad_pose = self._value, self._grad_pose
        else:
            value, grad_pose = self._step()
        # Copies: the graph's output buffer, the renderer's pose-gradient buffer, and on the CPU maybe
        # a view of the image buffer.
        value, grad_pose = value.clone(), grad_pose.clone()
        finite_test.raise_unless_finite(pose)
        return value, grad_pose.to(pose.dtype)

    @property
    def graph_pool(self) -> tuple | None:
        """The memory pool id of the step's CUDA graph, which holds the loss's temporaries (None on
        the CPU, where the step runs eagerly)."""
        return None if self._graph is None else tuple(self._graph.pool())

    def __repr__(self) -> str:
        return f"GraphedLoss({getattr(self.loss, '__name__', type(self.loss).__name__)}, {self.renderer})"


@contextlib.contextmanager
def synchronisation_raises():
    """torch's CUDA operations that synchronise with the host raise RuntimeError inside this block."""
    previous = torch.cuda.get_sync_debug_mode()
    with warnings.catch_warnings():
        # torch warns that the mode is a prototype that misses some synchronisations; the capture
        # after this block still refuses those, so the warning would only worry the user.
        warnings.filterwarnings("ignore", message="Synchronization debug mode is a prototype")
        torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        torch.cuda.set_sync_debug_mode(previous)


def _recover_generator(device: torch.device) -> None:
    """Make the device's default random generator usable again after a failed capture.

    In the torch releases whose generator state has a single "capturing" flag (2.x up to at least
    2.11), a capture that fails leaves the flag set, and from then on every random operation on the
    device raises "Offset increment outside graph capture encountered unexpectedly". This gives such
    a generator a fresh copy of its own state (the same seed and offset, flag clear). A generator that
    still works is left as it is (other graphs may hold its state), and its offset is restored after
    the probe either way, so the user's random sequence continues where it was.
    """
    index = device.index if device.index is not None else torch.cuda.current_device()
    generator = torch.cuda.default_generators[index]
    state = generator.get_state()
    try:
        torch.empty(1, device=device).uniform_(generator=generator)
    except RuntimeError:
        generator.graphsafe_set_state(generator.clone_state())
    generator.set_state(state)


def _describe(value) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {value.dtype} tensor"
    return type(value).__name__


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
