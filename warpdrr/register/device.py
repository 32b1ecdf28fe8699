"""The device loop's iteration: one registration step over the whole batch, as one CUDA graph.

:class:`DeviceStep` queues, for every case of a stage that renders DRRs of volumes, the parameters'
pose (:class:`warpdrr.register.optimize.Parameterisation`), the ray march of each volume into the
buffers of a :class:`warpdrr.GraphedRenderer`, the stage's loss and its backward to the images, the
pose adjoint, the parameterisation's chain rule, and :meth:`CaseState.advance` (optimiser update,
stopping rule). On CUDA it captures that into one ``torch.cuda.CUDAGraph``, so an iteration costs the
host one replay; on the CPU the same step runs eagerly (what the tests compare with the host loop).

A step renders the cases ``rows`` of the batch (all of them, or those still running when the loop
last gathered them: :func:`warpdrr.register.optimize.run_device_stage` captures a smaller step when
at most half its cases still run). Cases of ``rows`` that take no part in an iteration (stopped, or
with a non-finite pose) are rendered at a pose that puts the volume beside the field of view
(:func:`park_pose`): no ray meets its box, so the march does no sampling for them, and
:meth:`CaseState.advance` ignores their values. The graph reads every tensor at a fixed address: the
state's buffers, the stage's target and mask (a stage hook may refresh them in place between
replays) and the renderers' buffers.

Capture follows ``GraphedLoss``: a warm-up on the renderer's capture stream, a second one in which
torch's synchronising operations raise (an uncapturable similarity is refused here, before any
capture begins: :class:`UncapturableStep`, and the loop takes the host path), then the capture. The
warm-ups advance the state, which is restored afterwards, so the first replay is iteration 0.
"""

from __future__ import annotations

import contextlib
import math

import torch

from ..graphed import GraphedRenderer, synchronisation_raises
from .credibility import detector_bounds
from .state import CaseState

__all__ = ["DeviceStep", "UncapturableStep", "park_pose"]


class UncapturableStep(Exception):
    """The stage's step cannot be captured in a CUDA graph (its loss synchronises with the host)."""


def park_pose(volumes, geometry) -> list[float]:
    """A pose (deg, mm) at which no ray of ``geometry`` meets the box of any of ``volumes``: the
    volume's centre moved sideways (camera +x) far enough that every ray, which stays within
    ``slope * depth`` of the beam axis, passes beside a ball holding the box."""
    radius = max(0.5 * math.sqrt(sum(e * e for e in v.extent)) + 2 * max(v.spacing) for v in volumes)
    x_min, x_max, y_min, y_max = detector_bounds(geometry)
    slope = max(abs(x_min), abs(x_max), abs(y_min), abs(y_max)) / geometry.sdd
    reach = slope * (geometry.sid + radius) + radius
    return [0.0, 0.0, 0.0, 2.0 * reach + 100.0, 0.0, 0.0]


@contextlib.contextmanager
def _joined(stream):
    """Launches inside go to ``stream`` (a renderer's capture stream): make it wait for the current
    stream's work first and the current stream wait for it after (a fork and join, also inside a
    capture)."""
    if stream is None:
        yield
        return
    current = torch.cuda.current_stream(stream.device)
    if current.cuda_stream == stream.cuda_stream:
        yield
        return
    stream.wait_stream(current)
    yield
    current.wait_stream(stream)


class DeviceStep:
    """One iteration of ``stage`` over every case of ``state``, replayable (see the module docstring).

    Args:
        stage: a :class:`warpdrr.register.Stage` with ``volume`` and ``geometry`` (backend "warp").
        param: the registration's :class:`~warpdrr.register.optimize.Parameterisation`.
        state: the stage's :class:`CaseState` (its buffers are what the step reads and writes).
        rows: (b,) int64 indices (on the state's device) of the cases to render, every case still
            running among them; None for the whole batch. The others take no part.

    Raises:
        UncapturableStep: on CUDA, when the step synchronises with the host (state left as it was).
    """

    def __init__(self, stage, param, state: CaseState, rows: torch.Tensor | None = None):
        if not stage.volumes or stage.backend != "warp":
            raise ValueError(f"stage {stage.name!r} does not render volumes with the warp backend")
        self.stage, self.param, self.state, self.rows = stage, param, state, rows
        self.batch = state.x.shape[0] if rows is None else int(rows.numel())  # the cases it renders
        if self.batch < 1:
            raise ValueError("a device step needs at least one case to render")
        # One renderer per volume, used for its buffers and launches only (its own calls and graphs
        # are not): the step queues them itself, inside its one graph.
        self.renderers = [GraphedRenderer(volume, stage.geometry, self.batch) for volume in stage.volumes]
        self.stacked = isinstance(stage.volume, tuple)
        self.park = torch.tensor(park_pose(stage.volumes, stage.geometry), dtype=torch.float32, device=state.x.device)
        self.graph = None
        if state.x.device.type == "cuda":
            self._capture()

    def _step(self) -> None:
        state, stage, rows = self.state, self.stage, self.rows
        xs = (state.x if rows is None else state.x[rows]).detach().requires_grad_(True)
        with torch.enable_grad():
            pose = self.param.pose(xs, rows)
        pose32 = pose.detach().to(torch.float32)
        pose_ok = torch.isfinite(pose32).all(-1)
        ran = (state.active if rows is None else state.active[rows]) & pose_ok
        shown = torch.where(ran[:, None], pose32, self.park)
        images = []
        for renderer in self.renderers:
            renderer.pose_buffer.copy_(shown)
            with _joined(renderer.capture_stream):
                images.append(renderer.march_image())
        moving = (torch.stack(images, 1) if self.stacked else images[0]).detach().requires_grad_(True)
        with torch.enable_grad():
            loss = stage.loss(moving, rows)
            (grad_image,) = torch.autograd.grad(loss.sum(), moving)
        grad_image = grad_image.to(torch.float32)
        grad_pose = None
        for c, renderer in enumerate(self.renderers):
            part = (grad_image[:, c] if self.stacked else grad_image).contiguous()
            with _joined(renderer.capture_stream):
                part = renderer.march_pose_gradient(part)
            grad_pose = part if grad_pose is None else grad_pose + part
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(pose, xs, grad_pose.to(pose.dtype))
        state.advance(loss.detach(), grad.detach(), ran, pose_ok, rows)

    def over(self, rows: torch.Tensor) -> "DeviceStep":
        """A step of the same stage over the cases ``rows`` alone (captured anew on CUDA)."""
        return DeviceStep(self.stage, self.param, self.state, rows)

    def _capture(self) -> None:
        state = self.state
        device = state.x.device
        side = self.renderers[0].capture_stream
        saved = state.snapshot()
        side.wait_stream(torch.cuda.current_stream(device))
        try:
            with torch.cuda.stream(side):
                self._step()  # lazy initialisation (kernel modules, handles) outside the capture
                try:
                    with synchronisation_raises():
                        self._step()
                except RuntimeError as error:
                    text = str(error).strip()
                    raise UncapturableStep(text.splitlines()[0] if text else type(error).__name__) from error
                graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(graph, stream=side):
                    self._step()
        finally:
            torch.cuda.current_stream(device).wait_stream(side)
            state.restore(saved)
        self.graph = graph

    def run(self, iterations: int) -> None:
        """Queue ``iterations`` iterations (graph replays on torch's current stream on CUDA)."""
        for _ in range(iterations):
            if self.graph is not None:
                self.graph.replay()
            else:
                self._step()
