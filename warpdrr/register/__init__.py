"""2D/3D registration: find the pose of a CT that reproduces a target X-ray (or DRR).

``warpdrr.register(volume, target, geometry, init_pose)`` optimises B independent cases together.
Estimators are :class:`Method` objects (see :mod:`warpdrr.register.methods`); ``"intensity"`` (the
paper's Intensity: DRR + the authors' gradient NCC, SGD with momentum) is built in, learned ones are
added with :func:`register_method`. The loop, the pose parameterisation and the stopping rule are
documented in :mod:`warpdrr.register.optimize`, what makes a result credible in
:mod:`warpdrr.register.credibility`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import torch

from ..geometry import Geometry, Volume, check_pose, nonfinite_rows
from ..trace import RegistrationTracer, TraceOptions
from .credibility import credible as assess_credibility
from . import methods
from .methods import (
    DEFAULT_LEARNING_RATES,
    DEFAULT_METHOD,
    METHODS,
    OPTIMIZERS,
    ROTATIONS,
    IntensityMethod,
    Method,
    RegistrationOptions,
    Schedule,
    Stage,
    accepts_mask,
    get_method,
    register_method,
    stage_settings,
)
from .optimize import LOOPS, LoopResult, Parameterisation, run_stages
from . import learned_methods  # noqa: F401,E402  registers "miccai" and "tmi" (weights load lazily)

# The estimators' names are what warpdrr.register.methods exports.
__all__ = ["register", "RegistrationResult", "STATUSES", "DEFAULT_METHOD", *methods.__all__,
           "LOOPS", "LoopResult", "Parameterisation", "run_stages", "BestOf", "register_best_of", "as_target_batch"]

# A case's status: the stopping rule fired in every stage / some stage hit its cap / not credible
# (see warpdrr.register.credibility) / stopped on a NaN or infinity.
STATUSES = ("converged", "max_iters", "diverged", "non_finite")


@dataclass
class RegistrationResult:
    """What :func:`warpdrr.register` returns. Poses are (rx, ry, rz deg, tx, ty, tz mm).

    Attributes:
        pose: (B, 6) final poses.
        init_pose: (B, 6) starting poses.
        iterations: (B,) int64, iterations summed over stages (the paper's "Iters").
        status: per case one of :data:`STATUSES`: "non_finite" (stopped on a NaN or infinite loss,
            gradient or pose; later stages skipped), else "diverged" when not ``credible``, else
            "converged" (every stage met the stopping rule) or "max_iters" (some stage hit its cap).
        converged: (B,) bool, every stage of the case met the stopping rule (whether credible or not).
        credible: (B,) bool, finite and not diverged: the volume's projection still overlaps the
            detector, its centre lies between source and detector, and the final loss is below the
            initial one (or within the stopping tolerance of 0); see :mod:`warpdrr.register.credibility`.
        initial_loss: (B,) the last stage's loss at the start pose.
        final_loss: (B,) the last stage's loss at the final pose.
        losses: per case a 1-D tensor of the loss at each iteration (all stages, in order).
        stage_names: names of the method's stages.
        stage_iterations: (B, n_stages) int64 iterations per stage.
        stage_loops: per stage "device" (each iteration one CUDA graph replay, or its eager twin on
            the CPU) or "host" (see :mod:`warpdrr.register.optimize`).
        wall_time: seconds for the whole call (all cases together).
        method: the method's name.
        errors: :func:`warpdrr.metrics.pose_errors` of ``pose`` against ``truth`` when truth was given.
        trace_path: the .rrd written, when tracing to a file succeeded.
    """

    pose: torch.Tensor
    init_pose: torch.Tensor
    iterations: torch.Tensor
    status: list
    converged: torch.Tensor
    credible: torch.Tensor
    initial_loss: torch.Tensor
    final_loss: torch.Tensor
    losses: list
    stage_names: list
    stage_iterations: torch.Tensor
    stage_loops: list
    wall_time: float
    method: str
    errors: dict | None = None
    trace_path: str | None = None

    def __len__(self) -> int:
        return self.pose.shape[0]

    def select(self, rows) -> "RegistrationResult":
        """The result of the cases ``rows`` (a sequence of indices, in that order), as if they had been
        registered alone; ``wall_time`` stays the whole call's. :meth:`concatenate` undoes it."""
        rows = [int(r) for r in rows]
        if not rows or any(not 0 <= r < len(self) for r in rows):
            raise ValueError(f"select: rows must be a non-empty sequence of indices below {len(self)}, got {rows}")

        def take(tensor):
            return tensor[torch.tensor(rows, device=tensor.device)]

        return dataclasses.replace(
            self, pose=take(self.pose), init_pose=take(self.init_pose), iterations=take(self.iterations),
            status=[self.status[r] for r in rows], converged=take(self.converged), credible=take(self.credible),
            initial_loss=take(self.initial_loss), final_loss=take(self.final_loss),
            losses=[self.losses[r] for r in rows], stage_iterations=take(self.stage_iterations),
            errors=None if self.errors is None else {key: take(value) for key, value in self.errors.items()},
            trace_path=None,
        )

    @classmethod
    def concatenate(cls, parts: list["RegistrationResult"]) -> "RegistrationResult":
        """One result of the cases of ``parts`` in order (calls of the same method on one volume, e.g.
        by several processes: :func:`warpdrr.distributed.register`). ``wall_time`` is the longest
        part's (they ran side by side); a stage's loop is "device" only where every part's was."""
        if not parts:
            raise ValueError("concatenate needs at least one result")
        first = parts[0]
        if any(p.method != first.method or p.stage_names != first.stage_names for p in parts):
            raise ValueError("concatenate joins results of the same method and stages only")
        cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
        errors = None
        if all(p.errors is not None for p in parts):
            errors = {key: torch.cat([p.errors[key] for p in parts]) for key in first.errors}
        loops = ["device" if all(p.stage_loops[s] == "device" for p in parts) else "host"
                 for s in range(len(first.stage_loops))]
        return cls(
            pose=cat("pose"), init_pose=cat("init_pose"), iterations=cat("iterations"),
            status=[s for p in parts for s in p.status], converged=cat("converged"), credible=cat("credible"),
            initial_loss=cat("initial_loss"), final_loss=cat("final_loss"), losses=[x for p in parts for x in p.losses],
            stage_names=list(first.stage_names), stage_iterations=cat("stage_iterations"), stage_loops=loops,
            wall_time=max(p.wall_time for p in parts), method=first.method, errors=errors, trace_path=None,
        )


def as_target_batch(target: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """``target`` as (B, H, W): an (H, W) image becomes one case, a (B, 1, H, W) batch loses its channel.

    Raises:
        TypeError / ValueError naming the problem for a non-tensor, a shape other than those, a size
        other than ``geometry``'s detector, an integer dtype, or a NaN or infinity.
    """
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    if not isinstance(target, torch.Tensor):
        raise TypeError(f"target must be a torch tensor of shape (B, H, W), got {type(target).__name__}")
    if target.ndim == 2:
        target = target[None]
    if target.ndim == 4 and target.shape[1] == 1:
        target = target[:, 0]
    if target.ndim != 3 or target.shape[0] == 0:
        raise ValueError(f"target must have shape (B, H, W) (or (H, W) for one case), got {tuple(target.shape)}")
    if tuple(target.shape[-2:]) != (geometry.height, geometry.width):
        raise ValueError(
            f"target images are {tuple(target.shape[-2:])} pixels but the geometry's detector is "
            f"({geometry.height}, {geometry.width}); use geometry.with_detector(...) or resample the target"
        )
    if not target.is_floating_point():
        raise TypeError(f"target must be floating point, got {target.dtype}")
    if not bool(torch.isfinite(target).all()):
        raise ValueError("target contains NaN or infinity")
    return target


def _as_mask(mask, target: torch.Tensor) -> torch.Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise TypeError(f"mask must be a bool tensor of shape (B, H, W), got {getattr(mask, 'dtype', type(mask).__name__)}")
    B, H, W = target.shape
    if mask.ndim == 2 and tuple(mask.shape) == (H, W):
        mask = mask[None].expand(B, H, W)
    if tuple(mask.shape) != (B, H, W):
        raise ValueError(f"mask must have the targets' shape {(B, H, W)} (or {(H, W)}), got {tuple(mask.shape)}")
    mask = mask.to(target.device).contiguous()
    empty = (~mask.any(dim=(-2, -1))).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"mask selects no pixel of target case(s) {empty}")
    return mask


def _check_structure(volume: Volume, target: torch.Tensor, mask: torch.Tensor | None) -> None:
    """ValueError before any work for what no registration can use: a volume without a non-zero voxel,
    or a target case whose (masked) pixels all have one value."""
    if not bool((volume.values.detach() != 0).any()):
        raise ValueError("the volume has nothing in it (every voxel is 0): nothing to register")
    if mask is None:
        flat = target.reshape(target.shape[0], -1)
        low, high = flat.amin(-1), flat.amax(-1)
    else:
        low = torch.where(mask, target, torch.inf).reshape(target.shape[0], -1).amin(-1)
        high = torch.where(mask, target, -torch.inf).reshape(target.shape[0], -1).amax(-1)
    constant = (low == high).nonzero().flatten().tolist()
    if constant:
        raise ValueError(f"target case(s) {constant} are constant images (no structure to register against)")


_SCHEDULE_KEYS = {f.name for f in fields(Schedule)}


def register(
    volume: Volume,
    target: torch.Tensor,
    geometry: Geometry,
    init_pose: torch.Tensor,
    method=DEFAULT_METHOD,
    *,
    similarity=None,
    schedule: Schedule | None = None,
    mask: torch.Tensor | None = None,
    truth: torch.Tensor | None = None,
    trace=None,
    progress: bool = False,
    backend: str = "warp",
    loop: str = "auto",
    **method_options,
) -> RegistrationResult:
    """Estimate the pose of ``volume`` in each target image by optimisation from ``init_pose``.

    Args:
        volume: the CT (attenuation per mm, see :class:`warpdrr.Volume`). Computation runs on its
            device; ``target``, ``init_pose``, ``mask`` and ``truth`` are moved there. It must hold a
            non-zero voxel.
        target: (B, H, W) target images (X-rays or DRRs, any intensity scale for the NCC-type
            similarities), (H, W) for one case. H, W must match ``geometry``; no case may be a
            constant image.
        geometry: the C-arm that took the targets.
        init_pose: (B, 6) or (6,)/(1, 6) (broadcast to every case) start poses: (rx, ry, rz deg,
            tx, ty, tz mm), the convention of :mod:`warpdrr.geometry`.
        method: a name in :data:`METHODS` or a :class:`Method` instance; default
            :data:`DEFAULT_METHOD`. ``method="intensity", similarity="grad_ncc"`` is the paper's
            Intensity estimator.
        similarity: loss name in :data:`warpdrr.similarity.SIMILARITIES` or a callable
            (moving, target) -> (B,); None takes the method's default (``"grad_ncc"`` for
            ``"intensity"``).
        schedule: a :class:`Schedule` of optimiser settings (optimizer, lr_rot, lr_trans, momentum,
            max_iters, tol, window, rotation); None, or fields left None, take the method's defaults.
        mask: optional (B, H, W) (or (H, W) for all cases) bool, the target pixels the similarity
            uses (False: ignore, e.g. a collimated border); the similarity must take a ``mask``.
        truth: optional (B, 6) true poses: the result then carries :func:`warpdrr.metrics.pose_errors`
            (with mTRE over bone points of the volume), and the trace logs the pose error.
        trace: None (no tracing, no cost), a path for an .rrd file, an open
            ``rerun.RecordingStream``, or a ``warpdrr.trace.TraceOptions`` (where, every how many
            iterations images are logged, which cases, their names). Tracing failures are warned
            about and never stop the registration; a traced call runs the host loop.
        progress: show a tqdm progress bar.
        backend: renderer backend for the DRR ("warp" or "torch").
        loop: "auto" (the device loop, CUDA graphs, for every capturable stage on CUDA; the host
            loop otherwise), "host" or "device"; see :mod:`warpdrr.register.optimize`. The loops give
            the same result (to float rounding on CUDA).
        **method_options: passed to the method (learned methods take e.g. their checkpoint).

    Returns:
        :class:`RegistrationResult`. Cases are independent: a case's result does not depend on which
        other cases share the call. A case that meets a NaN or infinity stops with status
        "non_finite" while the others go on.

    Raises:
        TypeError / ValueError naming the problem, before any iteration, for bad arguments, a volume
        with nothing in it or a constant target.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    misplaced = sorted(set(method_options) & _SCHEDULE_KEYS)
    if misplaced:
        raise TypeError(f"register: {', '.join(misplaced)} belong in schedule=warpdrr.register.Schedule(...)")
    if {"trace_every", "trace_cases"} & set(method_options):
        raise TypeError("register: trace_every / trace_cases belong in trace=warpdrr.trace.TraceOptions(...)")
    if schedule is None:
        schedule = Schedule()
    if not isinstance(schedule, Schedule):
        raise TypeError(f"schedule must be a warpdrr.register.Schedule or None, got {type(schedule).__name__}")
    if loop not in LOOPS:
        raise ValueError(f"unknown loop {loop!r}: choose one of {LOOPS}")
    estimator = get_method(method)
    device = volume.device
    target = as_target_batch(target, geometry).to(device)
    B = target.shape[0]
    if isinstance(init_pose, torch.Tensor) and init_pose.ndim == 1:
        init_pose = init_pose[None]
    check_pose(init_pose, "init_pose")
    if init_pose.shape[0] == 1 and B > 1:
        init_pose = init_pose.expand(B, 6)
    if init_pose.shape[0] != B:
        raise ValueError(f"init_pose has {init_pose.shape[0]} rows but there are {B} target images")
    init_pose = init_pose.detach().to(device).clone()
    beyond = nonfinite_rows(init_pose.to(torch.float32))
    if beyond:
        raise ValueError(f"init_pose rows {beyond} are beyond float32's range, which the renderer computes in")
    if truth is not None:
        if isinstance(truth, torch.Tensor) and truth.ndim == 1:
            truth = truth[None]
        check_pose(truth, "truth")
        if truth.shape[0] != B:
            raise ValueError(f"truth has {truth.shape[0]} rows but there are {B} target images")
        truth = truth.detach().to(device=device, dtype=init_pose.dtype)
    mask = _as_mask(mask, target)
    trace = TraceOptions.of(trace)  # a bad trace target is an error before any work
    if trace is not None:
        trace.traced_cases(B)
    _check_structure(volume, target, mask)

    options = RegistrationOptions(
        similarity=similarity, schedule=schedule, mask=mask, backend=backend, extra=dict(method_options)
    )
    rotation = schedule.resolved(estimator.default_schedule).rotation
    stages = estimator.stages(volume, target, geometry, options)
    if not stages:
        raise ValueError(f"method {estimator.name!r} returned no stages")

    points = None
    if truth is not None:
        from ..metrics import bone_points

        points = bone_points(volume)

    tracer = None
    if trace is not None:
        tracer = RegistrationTracer.open(
            trace, volume=volume, geometry=geometry, target=target, truth=truth,
            stage_names=[st.name for st in stages], method=estimator.name,
        )

    param = Parameterisation(rotation, init_pose)
    try:
        outcome = run_stages(stages, param, tracer=tracer, progress=progress, loop=loop)
    except BaseException as exc:  # Ctrl-C or an error: the trace keeps its .incomplete.rrd name, unlocked
        if tracer is not None:
            tracer.abort(type(exc).__name__)
        raise
    trace_path = tracer.close() if tracer is not None else None

    checks = assess_credibility(volume, geometry, outcome.pose, outcome.initial_loss, outcome.final_loss,
                                stages[-1].tol, outcome.non_finite)
    status = []
    for b in range(B):
        if bool(outcome.non_finite[b]):
            status.append("non_finite")
        elif not bool(checks["credible"][b]):
            status.append("diverged")
        else:
            status.append("converged" if bool(outcome.converged[b]) else "max_iters")

    errors = None
    if truth is not None:
        from ..metrics import pose_errors

        errors = pose_errors(outcome.pose, truth, points)
    return RegistrationResult(
        pose=outcome.pose,
        init_pose=init_pose,
        iterations=outcome.iterations,
        status=status,
        converged=outcome.converged,
        credible=checks["credible"],
        initial_loss=outcome.initial_loss,
        final_loss=outcome.final_loss,
        losses=outcome.losses,
        stage_names=[st.name for st in stages],
        stage_iterations=outcome.stage_iterations,
        stage_loops=outcome.stage_loops,
        wall_time=outcome.wall_time,
        method=estimator.name,
        errors=errors,
        trace_path=trace_path,
    )


from .best_of import BestOf, register_best_of  # noqa: E402  (it calls register, defined above)
