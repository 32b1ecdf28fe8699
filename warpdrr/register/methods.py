"""Pose estimators as small objects: a method turns (volume, target, geometry, options) into stages.

A :class:`Stage` is one optimisation phase: how to make the moving image from a pose, how to compare
it with the target (``similarity``, a per-case loss), and its settings (optimiser, learning rates,
iteration cap, convergence rule). The loop in :mod:`warpdrr.register.optimize` runs the stages of a
method in order, each case moving to the next stage when it stops in the current one.

A stage that renders DRRs of a volume says so (``volume`` and ``geometry`` instead of a ``render``
function): then on CUDA the loop runs each of its iterations as one CUDA graph replay (ray march,
similarity, backward, pose adjoint, parameterisation's chain rule, optimiser update and stopping
rule), whenever its similarity can be captured.

Adding an estimator is a subclass of :class:`Method` with a ``name`` and a ``stages`` method,
registered with :func:`register_method`; nothing in the loop changes. Its stages may render
something other than one DRR (a stack of projected feature volumes: ``volume`` a tuple) and compare
embeddings instead of images, as long as ``similarity(moving, target)`` returns a (b,) loss that is
differentiable with respect to the poses that produced ``moving``.

The user's optimiser settings come as a :class:`Schedule` (``register(..., schedule=...)``); fields
left None take the method's defaults (:attr:`Method.default_schedule`, then the paper's Intensity
settings).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field, fields
from typing import Callable

import torch

from ..geometry import Geometry, Volume
from ..render import render
from ..similarity import get_similarity

__all__ = [
    "Schedule",
    "Stage",
    "stage_settings",
    "Method",
    "RegistrationOptions",
    "IntensityMethod",
    "METHODS",
    "register_method",
    "get_method",
    "DEFAULT_LEARNING_RATES",
    "OPTIMIZERS",
    "ROTATIONS",
    "accepts_mask",
]

OPTIMIZERS = ("sgd", "adam")
# What the optimiser moves for the rotation; see warpdrr.register.optimize.
ROTATIONS = ("increment", "axis_angle", "euler")

# Default (lr_rot, lr_trans) per optimiser for the "increment" rotation parameterisation (radians, mm)
# and the authors' grad_ncc, chosen with bench/lr_sweep.py on training phantoms. The authors' SGD lr
# 0.002 on (angle-axis rad, t / 149.25 mm) is lr_rot = 0.002, lr_trans = 0.002 * 149.25**2 = 44.6 in
# these units. 4x their rotation rate and 2x their translation rate gave, from the identity start, the
# highest success rate, the lowest translation RMSE and the fewest iterations of the SGD settings
# tried, and near-best errors from near starts: out-of-plane rotation and depth barely move grad_ncc
# and stall at the authors' rates. Adam did worse than SGD from the identity start; its default is
# the best Adam setting tried. The three rotation parameterisations agreed within noise in this range.
DEFAULT_LEARNING_RATES = {
    "sgd": (0.008, 89.1),
    "adam": (0.005, 0.5),
}


def check_settings(owner: str, values: dict) -> None:
    """ValueError naming ``owner`` and the setting for an optimiser setting out of its range; None
    values are not checked (a :class:`Schedule` leaves them to the method)."""
    for key, value in values.items():
        if value is None:
            continue
        if key == "optimizer" and value not in OPTIMIZERS:
            raise ValueError(f"{owner}: unknown optimizer {value!r}: choose one of {OPTIMIZERS}")
        if key == "rotation" and value not in ROTATIONS:
            raise ValueError(f"{owner}: unknown rotation parameterisation {value!r}: choose one of {ROTATIONS}")
        if key in ("lr_rot", "lr_trans", "tol"):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or value == math.inf:
                raise ValueError(f"{owner}: {key} must be a positive finite number, got {value!r}")
        if key == "momentum":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
                raise ValueError(f"{owner}: momentum must be in [0, 1), got {value!r}")
        if key in ("max_iters", "window", "min_iters", "hook_every"):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{owner}: {key} must be a positive integer, got {value!r}")
        if key == "window" and value < 2:
            raise ValueError(f"{owner}: window must be at least 2 losses, got {value}")


@dataclass(frozen=True)
class Schedule:
    """The optimiser settings of a registration (``warpdrr.register(..., schedule=...)``).

    Every field may be left None: the method's default (:attr:`Method.default_schedule`), then the
    paper's Intensity setting shown in brackets.

    Attributes:
        optimizer: "sgd" (momentum, as the authors' torch.optim.SGD) or "adam" ["sgd"].
        lr_rot: learning rate of the three rotation parameters, radians
            [:data:`DEFAULT_LEARNING_RATES` of the optimiser: 0.008 for SGD].
        lr_trans: learning rate of the three translation parameters, mm [89.1 for SGD].
        momentum: SGD momentum; Adam's beta1 (beta2 = 0.999) [0.9].
        max_iters: iteration cap of each stage [300].
        tol, window: a case stops (from iteration 10 on) when the population standard deviation of
            its last ``window`` losses is below ``tol`` [1e-4, 10].
        rotation: what the optimiser moves for the rotation: "increment", "axis_angle" (the
            authors') or "euler" (see :mod:`warpdrr.register.optimize`) ["increment"].

    Learned methods apply it to their refinement stage; see :mod:`warpdrr.register.learned_methods`.
    """

    optimizer: str | None = None
    lr_rot: float | None = None
    lr_trans: float | None = None
    momentum: float | None = None
    max_iters: int | None = None
    tol: float | None = None
    window: int | None = None
    rotation: str | None = None

    def __post_init__(self) -> None:
        check_settings("schedule", {f.name: getattr(self, f.name) for f in fields(self)})

    def resolved(self, defaults: "Schedule | None" = None) -> "Schedule":
        """This schedule with every None field filled: from ``defaults``, then the paper's Intensity
        settings; learning rates left None are those of :data:`DEFAULT_LEARNING_RATES` for the
        optimiser."""
        merged = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and defaults is not None:
                value = getattr(defaults, f.name)
            if value is None:
                value = getattr(_INTENSITY_SCHEDULE, f.name)
            merged[f.name] = value
        lr_rot, lr_trans = DEFAULT_LEARNING_RATES[merged["optimizer"]]
        merged["lr_rot"] = lr_rot if merged["lr_rot"] is None else merged["lr_rot"]
        merged["lr_trans"] = lr_trans if merged["lr_trans"] is None else merged["lr_trans"]
        return Schedule(**merged)


# The authors' ProST settings with this package's learning rates (which follow from the optimiser).
_INTENSITY_SCHEDULE = Schedule(optimizer="sgd", momentum=0.9, max_iters=300, tol=1e-4, window=10, rotation="increment")


def stage_settings(schedule: Schedule) -> dict:
    """The :class:`Stage` keyword arguments of a resolved ``schedule`` (all but ``rotation``, which
    belongs to the whole registration)."""
    return {key: getattr(schedule, key) for key in ("optimizer", "lr_rot", "lr_trans", "momentum", "max_iters", "tol", "window")}


@dataclass(frozen=True)
class Stage:
    """One optimisation phase of a method.

    Attributes:
        name: shown in traces and progress bars.
        render: (b, 6) poses (deg, mm) -> (b, ...) moving images (differentiable w.r.t. the poses);
            None when ``volume`` and ``geometry`` say what the stage renders.
        similarity: (moving (b, ...), target (b, ...)) -> (b,) loss to minimise; per case. With a
            ``mask`` it is called as ``similarity(moving, target, mask=mask)``.
        target: (B, ...) what ``similarity`` compares against, one row per case.
        optimizer: "sgd" (momentum, as the authors' torch.optim.SGD) or "adam".
        lr_rot: learning rate of the three rotation parameters (radians; see ``rotation`` in
            :class:`Schedule`).
        lr_trans: learning rate of the three translation parameters (mm).
        momentum: SGD momentum; Adam uses it as beta1 (beta2 = 0.999).
        max_iters: iteration cap for this stage.
        tol, window, min_iters: a case stops once it has done at least ``min_iters`` iterations and
            the population standard deviation of its last ``window`` losses is below ``tol``.
        mask: optional (B, H, W) bool, the target pixels ``similarity`` should use, one row per case.
        volume, geometry: what the stage renders, instead of ``render``: DRRs (b, H, W) of one
            :class:`warpdrr.Volume` under ``geometry``, or for a tuple of C volumes their DRRs
            stacked as (b, C, H, W) channels, all by :func:`warpdrr.render` with ``backend``. Such a
            stage runs as CUDA graphs on CUDA (backend "warp").
        backend: renderer backend of ``volume``'s DRRs, "warp" or "torch".
        hook: optional ``hook(pose (B, 6) deg/mm, active (B,) bool)``, called on the host before
            iterations 0, ``hook_every``, 2 ``hook_every``, ... of the stage (and before the loss at
            the start and final poses is evaluated, with every case active) to refresh, in place,
            tensors that ``similarity`` reads (e.g. masks of rays that leave the CT through its cut
            faces). It must not replace those tensors: the CUDA graphs read them at their addresses.
        hook_every: iterations between ``hook`` calls.
    """

    name: str
    render: Callable[[torch.Tensor], torch.Tensor] | None
    similarity: Callable[..., torch.Tensor]
    target: torch.Tensor
    optimizer: str = "sgd"
    lr_rot: float = DEFAULT_LEARNING_RATES["sgd"][0]
    lr_trans: float = DEFAULT_LEARNING_RATES["sgd"][1]
    momentum: float = 0.9
    max_iters: int = 300
    tol: float = 1e-4
    window: int = 10
    min_iters: int = 10
    mask: torch.Tensor | None = None
    volume: Volume | tuple | None = None
    geometry: Geometry | None = None
    backend: str = "warp"
    hook: Callable[[torch.Tensor, torch.Tensor], None] | None = None
    hook_every: int = 1

    def __post_init__(self) -> None:
        owner = f"stage {self.name!r}"
        check_settings(owner, {key: getattr(self, key) for key in (
            "optimizer", "lr_rot", "lr_trans", "momentum", "max_iters", "tol", "window", "min_iters", "hook_every")})
        if (self.render is None) == (self.volume is None):
            raise ValueError(f"{owner}: give either render or volume and geometry, not both or neither")
        if self.volume is not None:
            volumes = self.volume if isinstance(self.volume, tuple) else (self.volume,)
            if not volumes or not all(isinstance(v, Volume) for v in volumes):
                raise TypeError(f"{owner}: volume must be a warpdrr.Volume or a non-empty tuple of them")
            if not isinstance(self.geometry, Geometry):
                raise TypeError(f"{owner}: a stage with a volume needs its geometry (a warpdrr.Geometry)")
        if self.backend not in ("warp", "torch"):
            raise ValueError(f"{owner}: unknown backend {self.backend!r}: choose 'warp' or 'torch'")
        if self.hook is not None and not callable(self.hook):
            raise TypeError(f"{owner}: hook must be callable, got {type(self.hook).__name__}")
        if self.mask is not None:
            if not isinstance(self.mask, torch.Tensor) or self.mask.dtype != torch.bool:
                raise TypeError(f"{owner}: mask must be a bool tensor")
            if self.mask.shape[0] != self.target.shape[0]:
                raise ValueError(f"{owner}: mask has {self.mask.shape[0]} rows, target {self.target.shape[0]}")

    @property
    def volumes(self) -> tuple:
        """The volumes the stage renders (empty when it has its own ``render``)."""
        if self.volume is None:
            return ()
        return self.volume if isinstance(self.volume, tuple) else (self.volume,)

    def moving(self, pose: torch.Tensor) -> torch.Tensor:
        """The moving images at ``pose`` (b, 6): ``render(pose)``, or the DRRs of ``volume``."""
        if self.render is not None:
            return self.render(pose)
        images = [render(v, pose, self.geometry, backend=self.backend) for v in self.volumes]
        return images[0] if not isinstance(self.volume, tuple) else torch.stack(images, 1)

    def loss(self, moving: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``similarity`` of ``moving`` against the target (and mask) rows ``rows`` (all when None)."""
        target = self.target if rows is None else self.target[rows]
        if self.mask is None:
            value = self.similarity(moving, target)
        else:
            value = self.similarity(moving, target, mask=self.mask if rows is None else self.mask[rows])
        if not isinstance(value, torch.Tensor) or value.shape != (moving.shape[0],):
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"stage {self.name!r}: similarity returned {shape}, expected shape ({moving.shape[0]},)")
        return value


@dataclass(frozen=True)
class RegistrationOptions:
    """The user's generic options from :func:`warpdrr.register`, passed to :meth:`Method.stages`.

    Attributes:
        similarity: the user's similarity (a name in :data:`warpdrr.similarity.SIMILARITIES` or a
            callable), or None for the method's default.
        schedule: the user's :class:`Schedule` (None fields: the method's defaults; see
            :meth:`Schedule.resolved`).
        mask: None or (B, H, W) bool on the volume's device: the target pixels to use.
        backend: renderer backend, "warp" or "torch".
        extra: method-specific keyword arguments; a method must reject keys it does not know.
    """

    similarity: object = None
    schedule: Schedule = field(default_factory=Schedule)
    mask: torch.Tensor | None = None
    backend: str = "warp"
    extra: dict = field(default_factory=dict)


class Method:
    """Base class of pose estimators. Subclasses set ``name`` and implement :meth:`stages`;
    ``default_schedule`` holds their defaults for the fields of a :class:`Schedule` a user leaves
    None (its own None fields: the paper's Intensity settings)."""

    name: str = ""
    default_schedule: Schedule = Schedule()

    def stages(
        self, volume: Volume, target: torch.Tensor, geometry: Geometry, options: RegistrationOptions
    ) -> list[Stage]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


def accepts_mask(similarity: Callable) -> bool:
    """Whether ``similarity`` takes a ``mask`` keyword argument."""
    try:
        parameters = inspect.signature(similarity).parameters
    except (TypeError, ValueError):
        return False
    return "mask" in parameters or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())


class IntensityMethod(Method):
    """The paper's "Intensity" estimator: differentiable DRR + an image similarity, one stage.

    Default similarity: the authors' :func:`warpdrr.similarity.grad_ncc`. Default schedule: SGD
    with momentum 0.9 (the authors'), learning rates from :data:`DEFAULT_LEARNING_RATES`. A ``mask``
    is handed to the similarity, which must take a ``mask`` keyword.
    """

    name = "intensity"
    default_similarity = "grad_ncc"

    def stages(self, volume, target, geometry, options):
        if options.extra:
            raise TypeError(f"method 'intensity' got unknown options {sorted(options.extra)}")
        chosen = self.default_similarity if options.similarity is None else options.similarity
        similarity = get_similarity(chosen)
        label = getattr(similarity, "__name__", "similarity")
        if options.mask is not None and not accepts_mask(similarity):
            raise TypeError(f"similarity {label!r} takes no mask keyword: pass a similarity that does, or no mask")
        schedule = options.schedule.resolved(self.default_schedule)
        return [
            Stage(
                name=label,
                render=None,
                similarity=similarity,
                target=target,
                mask=options.mask,
                volume=volume,
                geometry=geometry,
                backend=options.backend,
                **stage_settings(schedule),
            )
        ]


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Make ``method`` available as ``warpdrr.register(..., method=method.name)``; returns it."""
    if not isinstance(method, Method) or not isinstance(method.name, str) or not method.name:
        raise TypeError(f"register_method needs a Method instance with a non-empty name, got {method!r}")
    METHODS[method.name] = method
    return method


def get_method(method) -> Method:
    """A registered method by name, or a :class:`Method` instance passed through."""
    if isinstance(method, Method):
        return method
    if method not in METHODS:
        raise ValueError(f"unknown registration method {method!r}: choose one of {sorted(METHODS)}")
    return METHODS[method]


register_method(IntensityMethod())

from . import xray_method  # noqa: E402,F401  registers "xray" (it builds on the names above)

# The estimator warpdrr.register uses when none is named (chosen by bench.estimator_choice; docs/estimator.md).
DEFAULT_METHOD = "xray"
