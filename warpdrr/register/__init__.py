"""2D/3D registration: find the pose of a CT that reproduces a target X-ray (or DRR).

``warpdrr.register(volume, target, geometry, init_pose)`` optimises B independent cases together.
Estimators are :class:`Method` objects (see :mod:`warpdrr.register.methods`); ``"intensity"`` (the
paper's Intensity: DRR + the authors' gradient NCC, SGD with momentum) is built in, learned ones are
added with :func:`register_method`. The loop, the pose parameterisation and the stopping rule are
documented in :mod:`warpdrr.register.optimize`.
"""

from __future__ import annotations

import torch

from ..geometry import Geometry, Volume, check_pose
from .methods import (
    DEFAULT_LEARNING_RATES,
    METHODS,
    IntensityMethod,
    Method,
    RegistrationOptions,
    Stage,
    get_method,
    register_method,
)
from .optimize import ROTATIONS, Parameterisation, RegistrationResult, run_stages
from . import learned_methods  # noqa: F401,E402  registers "miccai" and "tmi" (weights load lazily)

__all__ = [
    "register",
    "RegistrationResult",
    "Method",
    "Stage",
    "RegistrationOptions",
    "IntensityMethod",
    "METHODS",
    "register_method",
    "get_method",
    "DEFAULT_LEARNING_RATES",
    "ROTATIONS",
]


def _as_batch(target: torch.Tensor, geometry: Geometry) -> torch.Tensor:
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


def register(
    volume: Volume,
    target: torch.Tensor,
    geometry: Geometry,
    init_pose: torch.Tensor,
    method="intensity",
    similarity="grad_ncc",
    optimizer: str = "sgd",
    lr_rot: float | None = None,
    lr_trans: float | None = None,
    momentum: float = 0.9,
    max_iters: int = 300,
    tol: float = 1e-4,
    window: int = 10,
    rotation: str = "increment",
    truth: torch.Tensor | None = None,
    trace=None,
    trace_every: int = 1,
    trace_cases=None,
    progress: bool = False,
    backend: str = "warp",
    **method_options,
) -> RegistrationResult:
    """Estimate the pose of ``volume`` in each target image by optimisation from ``init_pose``.

    Args:
        volume: the CT (attenuation per mm, see :class:`warpdrr.Volume`). Computation runs on its
            device; ``target``, ``init_pose`` and ``truth`` are moved there.
        target: (B, H, W) target images (X-rays or DRRs, any intensity scale for the NCC-type
            similarities), (H, W) for one case. H, W must match ``geometry``.
        geometry: the C-arm that took the targets.
        init_pose: (B, 6) or (6,)/(1, 6) (broadcast to every case) start poses: (rx, ry, rz deg,
            tx, ty, tz mm), the convention of :mod:`warpdrr.geometry`.
        method: a name in :data:`METHODS` ("intensity") or a :class:`Method` instance.
        similarity: loss name in :data:`warpdrr.similarity.SIMILARITIES` or a callable
            (moving, target) -> (B,); default the authors' "grad_ncc".
        optimizer: "sgd" (with ``momentum``, the authors') or "adam".
        lr_rot, lr_trans: learning rates of the rotation parameters (radians) and translation (mm);
            None takes :data:`DEFAULT_LEARNING_RATES` for the optimiser (measured, see
            bench/results/learning_rates.md).
        max_iters, tol, window: stopping rule: from iteration 10 on a case stops when the standard
            deviation of its last ``window`` losses is below ``tol``; otherwise after ``max_iters``.
        rotation: what the optimiser moves for the rotation: "increment" (default), "axis_angle"
            (the authors') or "euler"; see :mod:`warpdrr.register.optimize`.
        truth: optional (B, 6) true poses: the result then carries :func:`warpdrr.metrics.pose_errors`
            (with mTRE over bone points of the volume), and the trace logs the pose error.
        trace: None (no tracing, no cost), a path for an .rrd file, or an open ``rerun.RecordingStream``.
            Tracing failures are warned about and never stop the registration.
        trace_every: log images every this many iterations (scalars every iteration).
        trace_cases: case indices to trace (default: the first 8).
        progress: show a tqdm progress bar.
        backend: renderer backend for the DRR ("warp" or "torch").
        **method_options: passed to the method (learned methods take e.g. their checkpoint).

    Returns:
        :class:`RegistrationResult`. Cases are independent: a case's result does not depend on which
        other cases share the call.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    estimator = get_method(method)
    if rotation not in ROTATIONS:
        raise ValueError(f"unknown rotation parameterisation {rotation!r}: choose one of {ROTATIONS}")
    device = volume.device
    target = _as_batch(target, geometry).to(device)
    B = target.shape[0]
    if isinstance(init_pose, torch.Tensor) and init_pose.ndim == 1:
        init_pose = init_pose[None]
    check_pose(init_pose, "init_pose")
    if init_pose.shape[0] == 1 and B > 1:
        init_pose = init_pose.expand(B, 6)
    if init_pose.shape[0] != B:
        raise ValueError(f"init_pose has {init_pose.shape[0]} rows but there are {B} target images")
    init_pose = init_pose.detach().to(device).clone()
    if truth is not None:
        if isinstance(truth, torch.Tensor) and truth.ndim == 1:
            truth = truth[None]
        check_pose(truth, "truth")
        if truth.shape[0] != B:
            raise ValueError(f"truth has {truth.shape[0]} rows but there are {B} target images")
        truth = truth.detach().to(device=device, dtype=init_pose.dtype)
    if not isinstance(trace_every, int) or trace_every < 1:
        raise ValueError(f"trace_every must be a positive integer, got {trace_every!r}")

    options = RegistrationOptions(
        similarity=similarity,
        optimizer=optimizer,
        lr_rot=lr_rot,
        lr_trans=lr_trans,
        momentum=momentum,
        max_iters=max_iters,
        tol=tol,
        window=window,
        backend=backend,
        extra=dict(method_options),
    )
    stages = estimator.stages(volume, target, geometry, options)
    if not stages:
        raise ValueError(f"method {estimator.name!r} returned no stages")

    points = None
    if truth is not None:
        from ..metrics import bone_points

        points = bone_points(volume)

    tracer = None
    if trace is not None:
        from ..trace import RegistrationTracer

        cases = list(range(min(B, 8))) if trace_cases is None else [int(c) for c in trace_cases]
        bad = [c for c in cases if not 0 <= c < B]
        if bad:
            raise ValueError(f"trace_cases {bad} are outside the batch of {B} cases")
        tracer = RegistrationTracer.open(
            trace, volume=volume, geometry=geometry, target=target, truth=truth, cases=cases, every=trace_every,
            stage_names=[st.name for st in stages], method=estimator.name,
        )

    param = Parameterisation(rotation, init_pose)
    pose, iterations, converged, status, losses, final_loss, stage_iters, wall = run_stages(
        stages, param, tracer=tracer, progress=progress
    )
    trace_path = None
    if tracer is not None:
        trace_path = tracer.close()

    errors = None
    if truth is not None:
        from ..metrics import pose_errors

        errors = pose_errors(pose, truth, points)
    return RegistrationResult(
        pose=pose,
        init_pose=init_pose,
        iterations=iterations,
        converged=converged,
        status=status,
        losses=losses,
        final_loss=final_loss,
        stage_names=[st.name for st in stages],
        stage_iterations=stage_iters,
        wall_time=wall,
        method=estimator.name,
        errors=errors,
        trace_path=trace_path,
    )
