"""Several registrations of the same cases, keeping per case the pose a judge prefers.

Level sets trade capture range against accuracy: the default pyramid (global and local NCC from a
detector 4 times coarser) captures far starts, :data:`~warpdrr.register.xray_method.REFINE_LEVELS`
(local NCC only) holds the truth on oblique views where scatter changes the contrast across the
image. :func:`register_best_of` runs each set of options with :func:`warpdrr.register`, renders the
volume at every run's final pose on the target's detector and keeps, per case, the pose whose image
the ``judge`` similarity (default :func:`warpdrr.similarity.local_ncc`, over the pixels whose rays
see no anatomy beyond the CT's cut faces, and the caller's ``mask``) rates best. ``docs/estimator.md``
has the measurements. It costs the runs together plus one DRR per run. With ``offsets`` each
candidate also runs from restarts about the starts, in the same batch, and the judge chooses among
every candidate and start.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import Geometry, Volume
from ..render import render
from ..similarity import get_similarity
from .methods import accepts_mask
from .xray_method import REFINE_LEVELS, cut_faces_from_options

__all__ = ["BestOf", "register_best_of", "DEFAULT_CANDIDATES", "RESTART_OFFSETS"]

# The default pyramid for its capture range, REFINE_LEVELS for its accuracy near the truth.
DEFAULT_CANDIDATES = ({}, {"levels": REFINE_LEVELS})

# Restarts 10 deg either way about x and y, the axes a C-arm view turns about (cranio-caudal tilt,
# LAO / RAO), by about a near start's error; docs/estimator.md measures them.
RESTART_OFFSETS = torch.tensor([[10.0, 0, 0, 0, 0, 0], [-10.0, 0, 0, 0, 0, 0],
                                [0, 10.0, 0, 0, 0, 0], [0, -10.0, 0, 0, 0, 0]])


def _restarts(init_pose: torch.Tensor, offsets, cases: int) -> torch.Tensor:
    """(cases * (K + 1), 6): the starts, then each offset added to them (K = 0 without offsets)."""
    starts = init_pose[None] if init_pose.ndim == 1 else init_pose
    if offsets is None:
        return starts
    if not isinstance(offsets, torch.Tensor) or offsets.ndim != 2 or offsets.shape[1] != 6 or not offsets.shape[0]:
        shape = tuple(offsets.shape) if isinstance(offsets, torch.Tensor) else type(offsets).__name__
        raise ValueError(f"register_best_of: offsets must be a (K, 6) tensor with K >= 1, got {shape}")
    if not offsets.is_floating_point() or not bool(torch.isfinite(offsets).all()):
        raise ValueError("register_best_of: offsets must be finite floating-point poses (deg, mm)")
    if starts.ndim == 2 and starts.shape[0] == 1:
        starts = starts.expand(cases, starts.shape[1])
    if starts.ndim != 2 or tuple(starts.shape) != (cases, 6):
        raise ValueError(f"register_best_of: init_pose must be (6,), (1, 6) or ({cases}, 6) for {cases} target "
                         f"images, got {tuple(init_pose.shape)}")
    shifted = starts[None] + offsets.to(device=starts.device, dtype=starts.dtype)[:, None]
    return torch.cat([starts, shifted.reshape(-1, 6)])


def _once_per_start(value, case_ndim: int, starts: int):
    """A per-case tensor of ``case_ndim`` dims repeated for the batch of every start; anything else
    (None, a mask for every case, a bad argument for register to name) as it is."""
    if starts == 1 or not isinstance(value, torch.Tensor) or value.ndim != case_ndim:
        return value
    return value.repeat(starts, *([1] * (case_ndim - 1)))


@dataclass
class BestOf:
    """The outcome of :func:`register_best_of`.

    Attributes:
        pose: (B, 6) the kept poses (rx, ry, rz deg; tx, ty, tz mm).
        choice: (B,) int64, the index in ``results`` of the run each case's pose comes from.
        judged: (B, len(results)) float64, the judge's loss of each run's final pose (inf for a run
            whose case is not credible or whose loss is not finite).
        results: the :class:`~warpdrr.register.RegistrationResult` of every run, one per candidate and
            start, candidate-major (with K offsets, candidate c from start s is ``results[c * (K + 1) +
            s]``; start 0 is ``init_pose`` itself).
    """

    pose: torch.Tensor
    choice: torch.Tensor
    judged: torch.Tensor
    results: list

    @property
    def status(self) -> list:
        """Per case the status of the run it was taken from."""
        return [self.results[k].status[b] for b, k in enumerate(self.choice.tolist())]

    @property
    def credible(self) -> torch.Tensor:
        """(B,) bool, whether the kept run of each case is credible."""
        flags = torch.stack([r.credible.to(self.choice.device) for r in self.results], 1)
        return flags.gather(1, self.choice[:, None])[:, 0]


def register_best_of(
    volume: Volume,
    target: torch.Tensor,
    geometry: Geometry,
    init_pose: torch.Tensor,
    candidates=DEFAULT_CANDIDATES,
    judge="local_ncc",
    mask: torch.Tensor | None = None,
    offsets: torch.Tensor | None = None,
    **options,
) -> BestOf:
    """Register with each of ``candidates`` and keep per case the pose ``judge`` rates best.

    Args:
        volume, target, geometry, init_pose, mask: as for :func:`warpdrr.register`.
        candidates: a non-empty sequence of dicts of :func:`warpdrr.register` keyword arguments, one
            run each (default: the default pyramid, then ``levels=REFINE_LEVELS``).
        judge: a similarity name in :data:`warpdrr.similarity.SIMILARITIES` or a callable taking
            ``mask=``; it compares each run's DRR at the target's detector with the target, over
            the pixels of ``mask`` and of the cut-face mask that ``options``' ``cut_mask`` and
            ``faces`` ask for (defaults as for method 'xray'), the same pixels for every run. On a
            tie the earlier candidate is kept.
        offsets: optional (K, 6) pose offsets (rx, ry, rz deg; tx, ty, tz mm), e.g.
            :data:`RESTART_OFFSETS`: every candidate also runs from ``init_pose`` plus each offset,
            in the same batch as the start itself (restarts: a larger batch costs little more on a
            GPU, proportionally more on a CPU).
        **options: passed to every run (a candidate's own keys take precedence).

    Raises:
        ValueError / TypeError naming the problem for bad ``candidates`` or ``judge``, and whatever
        :func:`warpdrr.register` raises for the runs' arguments.
    """
    from . import as_target_batch, register  # the package defines them before it imports this module

    if isinstance(candidates, dict) or not isinstance(candidates, (list, tuple)) or not candidates:
        raise ValueError(f"register_best_of: candidates must be a non-empty sequence of dicts, got {candidates!r}")
    for i, candidate in enumerate(candidates):
        if not isinstance(candidate, dict):
            raise TypeError(f"register_best_of: candidate {i} must be a dict of register keyword arguments, "
                            f"got {type(candidate).__name__}")
    loss_of = get_similarity(judge)
    if not accepts_mask(loss_of):
        raise TypeError(f"register_best_of: judge {getattr(loss_of, '__name__', judge)!r} takes no mask keyword")
    if not isinstance(init_pose, torch.Tensor):
        raise TypeError(f"register_best_of: init_pose must be a torch tensor, got {type(init_pose).__name__}")
    images = as_target_batch(target, geometry)
    cuts = cut_faces_from_options(volume, options)
    device = volume.device
    B = images.shape[0]
    starts = _restarts(init_pose, offsets, B)
    S = 1 if offsets is None else starts.shape[0] // B
    truth = options.pop("truth", None)
    if isinstance(truth, torch.Tensor) and truth.ndim == 1:
        truth = truth[None]
    runs = [register(volume, _once_per_start(images, 3, S), geometry, starts, mask=_once_per_start(mask, 3, S),
                     truth=_once_per_start(truth, 2, S), **{**options, **candidate}) for candidate in candidates]
    # One result per candidate and start, candidate-major: start s of the batch holds rows s*B .. s*B+B-1.
    results = [run.select(range(s * B, (s + 1) * B)) if S > 1 else run for run in runs for s in range(S)]
    images = images.to(device)
    shared = None if mask is None else mask.to(device=device, dtype=torch.bool)
    judged = []
    with torch.no_grad():
        for result in results:
            pose = result.pose.to(device)
            seen = shared
            if cuts is not None:
                clear = cuts.mask(pose, geometry)
                seen = clear if seen is None else clear & seen
            moving = render(volume, pose, geometry)
            loss = loss_of(moving, images.to(moving.dtype), mask=seen).to(torch.float64)
            usable = result.credible.to(device) & torch.isfinite(loss)
            judged.append(torch.where(usable, loss, torch.full_like(loss, float("inf"))))
    judged = torch.stack(judged, 1)
    choice = judged.argmin(1)  # the first of equal minima
    poses = torch.stack([r.pose.to(device) for r in results], 1)
    pose = poses.gather(1, choice[:, None, None].expand(-1, 1, poses.shape[-1]))[:, 0]
    return BestOf(pose=pose, choice=choice, judged=judged, results=results)
