"""Pose estimators as small objects: a method turns (volume, target, geometry, options) into stages.

A :class:`Stage` is one optimisation phase: how to make the moving image from a pose (``render``),
how to compare it with the target (``similarity``, a per-case loss), and its schedule (optimiser,
learning rates, iteration cap, convergence rule). The loop in :mod:`warpdrr.register.optimize` runs
the stages of a method in order, each case moving to the next stage when it stops in the current one.

Adding an estimator (the learned MICCAI / TMI similarities, for instance) is a subclass of
:class:`Method` with a ``name`` and a ``stages`` method, registered with :func:`register_method`;
nothing in the loop changes. Its stages may render something other than a DRR (a projected feature
volume) and compare embeddings instead of images, as long as ``similarity(moving, target)`` returns a
(b,) loss that is differentiable with respect to the poses that produced ``moving``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch

from ..geometry import Geometry, Volume
from ..render import render
from ..similarity import get_similarity

__all__ = [
    "Stage",
    "Method",
    "RegistrationOptions",
    "IntensityMethod",
    "METHODS",
    "register_method",
    "get_method",
    "DEFAULT_LEARNING_RATES",
]

OPTIMIZERS = ("sgd", "adam")

# Default (lr_rot, lr_trans) per optimiser for the "increment" rotation parameterisation (radians, mm)
# and the authors' grad_ncc, chosen with bench/lr_sweep.py on training phantoms (table, command and
# reading in bench/results/learning_rates.md). The authors' SGD lr 0.002 on (angle-axis rad,
# t / 149.25 mm) is lr_rot = 0.002, lr_trans = 0.002 * 149.25**2 = 44.6 in these units. 4x their
# rotation rate and 2x their translation rate gave, from the identity start, the highest success rate
# (83 % vs 75 %), the lowest translation RMSE and the fewest iterations of the SGD settings tried, and
# near-best errors from near starts: out-of-plane rotation and depth barely move grad_ncc and stall
# at the authors' rates. Adam did worse than SGD from the identity start; its default is the best
# Adam setting tried. The three rotation parameterisations agreed within noise in this range.
DEFAULT_LEARNING_RATES = {
    "sgd": (0.008, 89.1),
    "adam": (0.005, 0.5),
}


@dataclass(frozen=True)
class Stage:
    """One optimisation phase of a method.

    Attributes:
        name: shown in traces and progress bars.
        render: (b, 6) poses (deg, mm) -> (b, ...) moving images (differentiable w.r.t. the poses).
        similarity: (moving (b, ...), target (b, ...)) -> (b,) loss to minimise; per case.
        target: (B, ...) what ``similarity`` compares against, one row per case.
        optimizer: "sgd" (momentum, as the authors' torch.optim.SGD) or "adam".
        lr_rot: learning rate of the three rotation parameters (radians; see ``rotation`` in
            :func:`warpdrr.register`).
        lr_trans: learning rate of the three translation parameters (mm).
        momentum: SGD momentum; Adam uses it as beta1 (beta2 = 0.999).
        max_iters: iteration cap for this stage.
        tol, window, min_iters: a case stops once it has done at least ``min_iters`` iterations and
            the population standard deviation of its last ``window`` losses is below ``tol``.
    """

    name: str
    render: Callable[[torch.Tensor], torch.Tensor]
    similarity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    target: torch.Tensor
    optimizer: str = "sgd"
    lr_rot: float = DEFAULT_LEARNING_RATES["sgd"][0]
    lr_trans: float = DEFAULT_LEARNING_RATES["sgd"][1]
    momentum: float = 0.9
    max_iters: int = 300
    tol: float = 1e-4
    window: int = 10
    min_iters: int = 10

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"stage {self.name!r}: unknown optimizer {self.optimizer!r}: choose one of {OPTIMIZERS}")
        for key in ("lr_rot", "lr_trans", "tol"):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not value > 0 or value == float("inf"):
                raise ValueError(f"stage {self.name!r}: {key} must be a positive finite number, got {value!r}")
        if not isinstance(self.momentum, (int, float)) or not 0 <= self.momentum < 1:
            raise ValueError(f"stage {self.name!r}: momentum must be in [0, 1), got {self.momentum!r}")
        for key in ("max_iters", "window", "min_iters"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"stage {self.name!r}: {key} must be a positive integer, got {value!r}")
        if self.window < 2:
            raise ValueError(f"stage {self.name!r}: window must be at least 2 losses, got {self.window}")


@dataclass(frozen=True)
class RegistrationOptions:
    """The user's generic options from :func:`warpdrr.register`, passed to :meth:`Method.stages`.

    ``lr_rot`` / ``lr_trans`` are None when the user left them to the method's defaults. ``extra``
    holds method-specific keyword arguments; a method must reject keys it does not know.
    """

    similarity: object = "grad_ncc"
    optimizer: str = "sgd"
    lr_rot: float | None = None
    lr_trans: float | None = None
    momentum: float = 0.9
    max_iters: int = 300
    tol: float = 1e-4
    window: int = 10
    backend: str = "warp"
    extra: dict = field(default_factory=dict)


class Method:
    """Base class of pose estimators. Subclasses set ``name`` and implement :meth:`stages`."""

    name: str = ""

    def stages(
        self, volume: Volume, target: torch.Tensor, geometry: Geometry, options: RegistrationOptions
    ) -> list[Stage]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class IntensityMethod(Method):
    """The paper's "Intensity" estimator: differentiable DRR + an image similarity, one stage.

    Default similarity: the authors' :func:`warpdrr.similarity.grad_ncc`. Default optimiser: SGD with
    momentum 0.9 (the authors'), with learning rates from :data:`DEFAULT_LEARNING_RATES`.
    """

    name = "intensity"

    def stages(self, volume, target, geometry, options):
        if options.extra:
            raise TypeError(f"method 'intensity' got unknown options {sorted(options.extra)}")
        if options.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {options.optimizer!r}: choose one of {OPTIMIZERS}")
        lr_rot, lr_trans = DEFAULT_LEARNING_RATES[options.optimizer]
        similarity = get_similarity(options.similarity)
        backend = options.backend

        def render_drr(pose: torch.Tensor) -> torch.Tensor:
            return render(volume, pose, geometry, backend=backend)

        return [
            Stage(
                name=getattr(similarity, "__name__", "similarity"),
                render=render_drr,
                similarity=similarity,
                target=target,
                optimizer=options.optimizer,
                lr_rot=options.lr_rot if options.lr_rot is not None else lr_rot,
                lr_trans=options.lr_trans if options.lr_trans is not None else lr_trans,
                momentum=options.momentum,
                max_iters=options.max_iters,
                tol=options.tol,
                window=options.window,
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
