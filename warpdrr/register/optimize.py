"""The batched optimisation loop shared by every method: parameterisation, optimisers, stopping rule.

Parameterisation (what the optimiser moves; ``rotation=`` in :func:`warpdrr.register`):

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

Optimisers are written out here rather than taken from ``torch.optim`` so that each case has its own
state and a case that stops is simply not updated any more: SGD is torch's (``v = m v + g``,
``x -= lr v``), Adam is torch's with a per-case step count for the bias correction.

Stopping rule (the authors' ProST scripts): after each update a case that has done ``k >= min_iters``
iterations stops when the population standard deviation of its last ``window`` losses is below
``tol``; its iteration count is ``k`` and its pose the one after the k-th update. (Their loop tests
the same condition at the top of iteration ``k`` with ``k > 10``, i.e. from 11 on; we start at 10 as
the paper's text says.) Otherwise it stops at ``max_iters``. A case whose loss or gradient is not
finite stops at once with status ``"non_finite"`` and keeps its last finite pose.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ..geometry import axis_angle_to_matrix, euler_to_matrix, matrix_to_axis_angle, matrix_to_euler
from .methods import Stage

__all__ = ["ROTATIONS", "Parameterisation", "run_stages", "RegistrationResult"]

ROTATIONS = ("increment", "axis_angle", "euler")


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

    def pose(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """(b, 6) parameters of cases ``index`` -> (b, 6) poses (deg, mm), differentiable."""
        if self.kind == "euler":
            angles = torch.rad2deg(x[:, :3])
        else:
            R = axis_angle_to_matrix(x[:, :3])
            if self.kind == "increment":
                R = R @ self.R0[index]
            angles = matrix_to_euler(R)
        return torch.cat([angles, x[:, 3:]], -1)


class _Optimizer:
    """Per-case SGD-with-momentum or Adam over x (B, 6); only rows in ``index`` are updated."""

    def __init__(self, stage: Stage, like: torch.Tensor):
        self.kind = stage.optimizer
        self.momentum = stage.momentum
        lr = [stage.lr_rot] * 3 + [stage.lr_trans] * 3
        self.lr = torch.tensor(lr, dtype=like.dtype, device=like.device)
        self.v = torch.zeros_like(like)
        self.s = torch.zeros_like(like)
        self.steps = torch.zeros(like.shape[0], dtype=like.dtype, device=like.device)

    def step(self, x: torch.Tensor, grad: torch.Tensor, index: torch.Tensor) -> None:
        if self.kind == "sgd":
            v = self.momentum * self.v[index] + grad
            self.v[index] = v
            x[index] = x[index] - self.lr * v
            return
        beta1, beta2, eps = self.momentum, 0.999, 1e-8
        t = self.steps[index] + 1
        self.steps[index] = t
        m = beta1 * self.v[index] + (1 - beta1) * grad
        s = beta2 * self.s[index] + (1 - beta2) * grad * grad
        self.v[index], self.s[index] = m, s
        m_hat = m / (1 - beta1 ** t)[:, None]
        s_hat = s / (1 - beta2 ** t)[:, None]
        x[index] = x[index] - self.lr * m_hat / (s_hat.sqrt() + eps)


@dataclass
class RegistrationResult:
    """What :func:`warpdrr.register` returns. Poses are (rx, ry, rz deg, tx, ty, tz mm).

    Attributes:
        pose: (B, 6) final poses.
        init_pose: (B, 6) starting poses.
        iterations: (B,) int64, iterations summed over stages (the paper's "Iters").
        converged: (B,) bool, True when every stage of the case met the stopping rule.
        status: per case "converged" (every stage met the stopping rule), "max_iters" (some stage hit
            its cap) or "non_finite" (stopped on a NaN/inf loss or gradient; later stages skipped).
        losses: per case a 1-D tensor of the loss at each iteration (all stages, in order).
        final_loss: (B,) loss of the last stage's similarity at the final pose.
        stage_names: names of the method's stages.
        stage_iterations: (B, n_stages) int64 iterations per stage.
        wall_time: seconds for the whole call (all cases together).
        method: the method's name.
        errors: :func:`warpdrr.metrics.pose_errors` of ``pose`` against ``truth`` when truth was given.
        trace_path: the .rrd written, when tracing to a file succeeded.
    """

    pose: torch.Tensor
    init_pose: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    status: list
    losses: list
    final_loss: torch.Tensor
    stage_names: list
    stage_iterations: torch.Tensor
    wall_time: float
    method: str
    errors: dict | None = None
    trace_path: str | None = None
    extras: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.pose.shape[0]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_stages(stages: list[Stage], param: Parameterisation, tracer=None, progress: bool = False):
    """Run ``stages`` in order over all cases; returns (pose, iterations, converged, status, losses,
    final_loss, stage_iterations, wall_time). See the module docstring for the rules."""
    start = param.start
    device, B = start.device, start.shape[0]
    _sync(device)
    t0 = time.perf_counter()
    x = param.initial()
    history = [[] for _ in range(B)]
    stage_iters = torch.zeros((B, len(stages)), dtype=torch.int64)
    converged = torch.ones(B, dtype=torch.bool)
    status = ["converged"] * B
    offset = [0] * B  # iterations already done by each case in earlier stages (trace timeline)
    total = sum(stage.max_iters for stage in stages)
    bar = tqdm(total=total, disable=not progress, desc="register", unit="it", leave=False)
    for s, stage in enumerate(stages):
        opt = _Optimizer(stage, x)
        active = torch.tensor([st != "non_finite" for st in status], dtype=torch.bool)
        losses = torch.full((B, stage.max_iters), float("nan"), dtype=torch.float64)
        target_all = stage.target
        if tracer is not None:
            tracer.stage(s, stage.name, offset)
        for k in range(stage.max_iters):
            index_cpu = active.nonzero().flatten()
            if index_cpu.numel() == 0:
                break
            index = index_cpu.to(device)
            xs = x[index].detach().requires_grad_(True)
            pose = param.pose(xs, index)
            moving = stage.render(pose)
            loss = stage.similarity(moving, target_all[index])
            if loss.shape != (index.numel(),):
                raise ValueError(
                    f"stage {stage.name!r}: similarity returned shape {tuple(loss.shape)}, expected ({index.numel()},)"
                )
            (grad,) = torch.autograd.grad(loss.sum(), xs)
            loss_cpu = loss.detach().double().cpu()
            finite = (torch.isfinite(loss_cpu) & torch.isfinite(grad.detach()).all(-1).cpu())
            if tracer is not None:
                tracer.log_iteration(
                    index_cpu.tolist(), [offset[b] + k for b in index_cpu.tolist()], pose.detach(), loss_cpu, moving.detach()
                )
            losses[index_cpu, k] = loss_cpu
            good = finite.nonzero().flatten()
            if good.numel() < index_cpu.numel():
                bad = index_cpu[~finite].tolist()
                warnings.warn(f"registration: non-finite loss or gradient at iteration {k} in cases {bad}; stopping them")
                for b in bad:
                    active[b] = False
                    converged[b] = False
                    status[b] = "non_finite"
                    stage_iters[b, s] = k
            if good.numel():
                opt.step(x, grad.detach()[good], index[good.to(device)])
            done = k + 1
            if done >= max(stage.min_iters, stage.window):
                recent = losses[index_cpu[good], done - stage.window : done]
                stop = recent.std(dim=1, unbiased=False) < stage.tol
                for b in index_cpu[good][stop].tolist():
                    active[b] = False
                    stage_iters[b, s] = done
            bar.update(1)
            if progress:
                bar.set_postfix(stage=stage.name, active=int(active.sum()), loss=f"{float(loss_cpu.mean()):.4f}", refresh=False)
        for b in active.nonzero().flatten().tolist():
            stage_iters[b, s] = stage.max_iters
            converged[b] = False
            status[b] = "max_iters"
        for b in range(B):
            n = int(stage_iters[b, s])
            history[b].append(losses[b, :n].float())
            offset[b] += n
    bar.close()
    with torch.no_grad():
        all_index = torch.arange(B, device=device)
        pose = param.pose(x, all_index).detach()
        last = stages[-1]
        final_loss = last.similarity(last.render(pose), last.target).detach()
    if tracer is not None:
        tracer.final(pose, final_loss.double().cpu(), offset)
    _sync(device)
    wall = time.perf_counter() - t0
    losses_out = [torch.cat(h) for h in history]
    return pose, stage_iters.sum(1), converged, status, losses_out, final_loss, stage_iters, wall
