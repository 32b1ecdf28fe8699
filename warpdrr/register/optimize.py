"""The batched optimisation loop shared by every method: parameterisation, optimisers, stopping rule.

Parameterisation (what the optimiser moves; ``Schedule.rotation``):

* ``"increment"`` (default): a rotation vector ``w`` (radians) composed on the left of the start
  rotation, ``R = Exp(w) R0``, starting at ``w = 0``. ``w`` rotates the volume about its own centre
  around the camera axes (x: detector columns, y: rows, z: beam), so its three components mean the
  same thing at every start and have no singularity near the start.
* ``"axis_angle"``: the authors' choice: the absolute rotation vector of ``R`` (``R = Exp(v)``),
  starting at ``v = log(R0)``.
* ``"euler"``: the Euler angles (rx, ry, rz) themselves, in radians.

Translation is always ``t`` in mm. The authors optimise ``t / 149.25 mm`` instead; for SGD that is the
same trajectory as optimising mm with ``lr_trans = lr * 149.25**2``. The pose handed to the renderer is
always (rx, ry, rz deg, tx, ty, tz mm) via :func:`warpdrr.matrix_to_euler`, exact away from the
ry = +-90 deg gimbal lock (far outside the paper's pose ranges).

Optimisers are written out (:class:`warpdrr.register.state.CaseState`) rather than taken from
``torch.optim`` so that each case has its own state and a case that stops is simply not updated any
more: SGD is torch's (``v = m v + g``, ``x -= lr v``), Adam is torch's with a per-case step count for
the bias correction.

Stopping rule (the authors' ProST scripts): after each update a case that has done ``k >= min_iters``
iterations stops when the population standard deviation of its last ``window`` losses is below
``tol``; its iteration count is ``k`` and its pose the one after the k-th update. (Their loop tests
the same condition at the top of iteration ``k`` with ``k > 10``, i.e. from 11 on; we start at 10 as
the paper's text says.) Otherwise it stops at ``max_iters``. A case whose loss or gradient is not
finite at iteration ``k`` stops at once with status ``"non_finite"``, ``k`` iterations and its pose
at that iteration; one whose update made its pose non-finite (in float32, what the kernels compute
in) stops likewise at the next iteration, with the pose before that update. Either way the other
cases go on, and later stages skip the case.

Two loops apply these rules, with the same result: exactly on the CPU; on CUDA, where the two add
an image's samples in another order, to float rounding iterate by iterate. Over a whole run the
optimiser amplifies rounding near the optimum (Adam's normalised steps most), as it would any 1e-7
change of the target: on the CPU such a change moves final poses by up to ~0.05 mm (SGD) or ~0.4 mm
(Adam, NCC) and stopping times by a few iterations, and the CUDA tests allow the loops that much.

* the **host loop** renders, at each iteration, the cases still running (a batch that shrinks as
  cases stop) through the stage's renderer and autograd; it traces, and it runs any stage;
* the **device loop** keeps every case's state on the device (:class:`CaseState`) and runs each
  iteration over the whole batch without the host: on CUDA one CUDA graph replay of the ray march, the
  similarity, its backward, the pose adjoint, the parameterisation's chain rule, the optimiser
  update and the stopping rule (:mod:`warpdrr.register.device`). The host only checks every
  ``check_every`` iterations how many cases still run. Cases that have stopped are rendered at a pose
  that shows nothing, so their rays cost next to nothing, and their state is masked; once at most
  half of the rendered cases still run, the loop captures a step over those alone.

``loop="auto"`` takes the device loop on CUDA for every stage that renders DRRs of volumes with the
"warp" backend and whose similarity can be captured (it falls back to the host loop, with a
warning, for one that cannot), and the host loop on the CPU and when tracing.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from ..bridge import synchronize
from ..geometry import axis_angle_to_matrix, euler_to_matrix, matrix_to_axis_angle, matrix_to_euler
from .methods import ROTATIONS, Stage
from .state import CaseState

__all__ = ["ROTATIONS", "LOOPS", "Parameterisation", "run_stages", "run_host_stage", "run_device_stage", "LoopResult",
           "evaluate"]

LOOPS = ("auto", "host", "device")


class Parameterisation:
    """Maps optimiser parameters x (B, 6) = (3 rotation params [rad], t [mm]) to poses (deg, mm)."""

    def __init__(self, kind: str, start: torch.Tensor):
        if kind not in ROTATIONS:
            raise ValueError(f"unknown rotation parameterisation {kind!r}: choose one of {ROTATIONS}")
        self.kind = kind
        self.start = start.detach()
        self.R0 = euler_to_matrix(self.start[:, :3])

    def initial(self) -> torch.Tensor:
        if self.kind == "increment":
            rot = torch.zeros_like(self.start[:, :3])
        elif self.kind == "axis_angle":
            rot = matrix_to_axis_angle(self.R0)
        else:
            rot = torch.deg2rad(self.start[:, :3])
        return torch.cat([rot, self.start[:, 3:]], -1).clone()

    def pose(self, x: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """(b, 6) parameters of cases ``index`` (all B when None) -> (b, 6) poses (deg, mm),
        differentiable, without host synchronisation (capturable in a CUDA graph)."""
        if self.kind == "euler":
            angles = torch.rad2deg(x[:, :3])
        else:
            R = axis_angle_to_matrix(x[:, :3])
            if self.kind == "increment":
                R = R @ (self.R0 if index is None else self.R0[index])
            angles = matrix_to_euler(R)
        return torch.cat([angles, x[:, 3:]], -1)


@dataclass
class LoopResult:
    """What :func:`run_stages` returns; poses (deg, mm) and tensors on the cases' device unless said.

    Attributes:
        pose: (B, 6) final poses.
        iterations: (B,) int64 (CPU), iterations summed over stages.
        stage_iterations: (B, n_stages) int64 (CPU) per stage.
        converged: (B,) bool (CPU), every stage of the case met the stopping rule.
        non_finite: (B,) bool (CPU), stopped on a non-finite loss, gradient or pose.
        losses: per case a 1-D float32 CPU tensor of its loss at each iteration, all stages in order.
        initial_loss: (B,) the last stage's loss at the start poses.
        final_loss: (B,) the last stage's loss at the final poses.
        stage_loops: per stage "device" or "host", the loop that ran it.
        wall_time: seconds for the whole run (all cases together).
    """

    pose: torch.Tensor
    iterations: torch.Tensor
    stage_iterations: torch.Tensor
    converged: torch.Tensor
    non_finite: torch.Tensor
    losses: list
    initial_loss: torch.Tensor
    final_loss: torch.Tensor
    stage_loops: list
    wall_time: float


def evaluate(stage: Stage, pose: torch.Tensor) -> torch.Tensor:
    """(B,) ``stage``'s loss at ``pose`` (B, 6) for every case, without gradients (its hook first)."""
    with torch.no_grad():
        if stage.hook is not None:
            stage.hook(pose, torch.ones(pose.shape[0], dtype=torch.bool, device=pose.device))
        return stage.loss(stage.moving(pose)).detach()


def _call_hook(stage: Stage, param: Parameterisation, state: CaseState, k: int) -> None:
    """Call the stage's hook before iteration ``k`` when due, without reading the device. A case whose
    last update took its pose beyond float32 (it stops at this iteration, "non_finite") is handed to
    the hook as inactive at the zero pose, so that a hook that renders (and would raise on such a
    pose) never stops the other cases."""
    if stage.hook is not None and k % stage.hook_every == 0:
        with torch.no_grad():
            pose = param.pose(state.x).detach()
            finite = torch.isfinite(pose.to(torch.float32)).all(-1)
            stage.hook(torch.where(finite[:, None], pose, torch.zeros_like(pose)), state.active & finite)


def run_host_stage(stage: Stage, param: Parameterisation, state: CaseState, tracer, offset: list, bar, progress: bool):
    """Run ``stage`` by rendering, at each iteration, the cases still running (see the module docstring)."""
    for k in range(stage.max_iters):
        _call_hook(stage, param, state, k)
        rows = state.active.nonzero().flatten()
        if rows.numel() == 0:
            break
        xs = state.x[rows].detach().requires_grad_(True)
        pose = param.pose(xs, rows)
        pose_ok = torch.isfinite(pose.detach().to(torch.float32)).all(-1)
        fine = bool(pose_ok.all())
        shown = rows if fine else rows[pose_ok]
        loss = torch.full((rows.numel(),), float("nan"), dtype=pose.dtype, device=xs.device)
        grad = torch.zeros_like(xs)
        if shown.numel():
            moving = stage.moving(pose if fine else pose[pose_ok])
            value = stage.loss(moving, shown)
            (grad_rows,) = torch.autograd.grad(value.sum(), xs)
            loss[pose_ok] = value.detach().to(loss.dtype)
            grad = grad_rows.detach()
            if tracer is not None:
                cases = shown.tolist()
                tracer.log_iteration(cases, [offset[b] + k for b in cases], (pose if fine else pose[pose_ok]).detach(),
                                     value.detach().double().cpu(), moving.detach())
        state.advance(loss, grad, pose_ok, pose_ok, rows)  # every row is active: those with a finite pose ran
        bar.update(1)
        if progress:
            bar.set_postfix(stage=stage.name, active=int(state.active.sum()), refresh=False)


def run_device_stage(step, stage: Stage, param: Parameterisation, state: CaseState, bar, check_every: int) -> None:
    """Run ``stage`` as replays of ``step`` (a :class:`warpdrr.register.device.DeviceStep`). The host
    reads the device (how many cases still run) only every ``check_every`` iterations; when at most
    half of the cases the step renders still run, it captures a step over those alone, so stopped
    cases stop costing similarity and backward work. A hook is called between replays at its own
    interval, with the state's tensors, without a read. (A hook that itself reads the device, as one
    that calls :func:`warpdrr.render` does, synchronises at each call: a hook_every below check_every
    then sets the rate.) A hook call after every case has stopped, which the host loop would not
    make, changes nothing: no case runs."""
    k, check = 0, check_every
    while k < stage.max_iters:
        _call_hook(stage, param, state, k)
        n = min(check, stage.max_iters) - k
        if stage.hook is not None:
            n = min(n, stage.hook_every - k % stage.hook_every)
        step.run(n)
        k += n
        bar.update(n)
        if k == check:
            check += check_every
            running = int(state.active.sum())
            if running == 0:
                break
            if running <= step.batch // 2 and k < stage.max_iters:
                step = step.over(state.active.nonzero().flatten())


def _choose_loop(loop: str, stage: Stage, device: torch.device, tracing: bool) -> str:
    if loop == "host" or tracing or not stage.volumes or stage.backend != "warp":
        return "host"
    if loop == "device":
        return "device"
    return "device" if device.type == "cuda" else "host"


def run_stages(
    stages: list[Stage],
    param: Parameterisation,
    tracer=None,
    progress: bool = False,
    loop: str = "auto",
    check_every: int = 10,
) -> LoopResult:
    """Run ``stages`` in order over all cases from ``param``'s start; see the module docstring.

    Args:
        loop: "auto", "host" or "device" (see the module docstring). "device" runs a stage that
            renders volumes with the device loop on any device (on the CPU the same step runs
            eagerly: what the tests compare with the host loop); stages with their own ``render``,
            the "torch" backend, and tracing always take the host loop.
        check_every: device loop: iterations between the host's checks for running cases.
    """
    if loop not in LOOPS:
        raise ValueError(f"unknown loop {loop!r}: choose one of {LOOPS}")
    if not isinstance(check_every, int) or check_every < 1:
        raise ValueError(f"check_every must be a positive integer, got {check_every!r}")
    start = param.start
    device, B = start.device, start.shape[0]
    synchronize(device)
    t0 = time.perf_counter()
    x = param.initial()
    last = stages[-1]
    initial_loss = evaluate(last, param.pose(x).detach())
    non_finite = torch.zeros(B, dtype=torch.bool, device=device)
    capped_any = torch.zeros(B, dtype=torch.bool, device=device)
    stage_iters = torch.zeros((B, len(stages)), dtype=torch.int64)
    histories = [[] for _ in range(B)]
    offset = [0] * B  # iterations each case did in earlier stages (trace timeline)
    loops = []
    bar = tqdm(total=sum(stage.max_iters for stage in stages), disable=not progress, desc="register", unit="it",
               leave=False)
    for s, stage in enumerate(stages):
        state = CaseState(x, non_finite, stage)
        before = non_finite.clone()
        if tracer is not None:
            tracer.stage(s, stage.name, offset, geometry=stage.geometry, target=stage.target)
        chosen = _choose_loop(loop, stage, device, tracer is not None)
        step = None
        if chosen == "device":
            from .device import DeviceStep, UncapturableStep

            try:
                step = DeviceStep(stage, param, state)
            except UncapturableStep as exc:
                warnings.warn(f"registration: stage {stage.name!r} runs on the host loop: {exc}", RuntimeWarning,
                              stacklevel=3)
                chosen = "host"
        loops.append(chosen)
        if step is not None:
            run_device_stage(step, stage, param, state, bar, check_every)
        else:
            run_host_stage(stage, param, state, tracer, offset, bar, progress)
        capped_any |= state.finish()
        iterations = state.iterations.cpu()
        stage_iters[:, s] = iterations
        history = state.history.cpu()
        for b in range(B):
            n = int(iterations[b])
            histories[b].append(history[b, :n].float())
            offset[b] += n
        newly = (non_finite & ~before).cpu()
        if bool(newly.any()):
            cases = newly.nonzero().flatten().tolist()
            warnings.warn(
                f"registration: non-finite loss, gradient or pose in stage {stage.name!r} in cases {cases} "
                f"(at iterations {iterations[cases].tolist()}); they stop with status 'non_finite'",
                RuntimeWarning, stacklevel=3)
    bar.close()
    pose = param.pose(x).detach()
    final_loss = evaluate(last, pose)
    if tracer is not None:
        tracer.final(pose, final_loss.double().cpu(), offset)
    synchronize(device)
    wall = time.perf_counter() - t0
    non_finite_cpu = non_finite.cpu()
    return LoopResult(
        pose=pose,
        iterations=stage_iters.sum(1),
        stage_iterations=stage_iters,
        converged=~(capped_any.cpu() | non_finite_cpu),
        non_finite=non_finite_cpu,
        losses=[torch.cat(h) for h in histories],
        initial_loss=initial_loss,
        final_loss=final_loss,
        stage_loops=loops,
        wall_time=wall,
    )
