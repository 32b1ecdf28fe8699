"""The ``"xray"`` estimator: registration against radiographs, coarse to fine, with cut-face masks.

A radiograph is not a DRR of the CT it is registered to: it shows the soft tissue and the anatomy
beyond the CT's cut faces, its noise and blur, its scatter, beam hardening and tone curve. The
``"xray"`` method (:class:`XrayMethod`) runs one :class:`~warpdrr.register.methods.Stage` per
pyramid :class:`Level`, coarse to fine: each renders the moving DRR on a detector ``factor`` times
coarser than the target's (same field of view, :meth:`warpdrr.Geometry.with_detector`) and compares
it with the target's ``factor x factor`` block means under a similarity that ignores the pixels
whose rays see anatomy beyond the CT's cut faces (:mod:`warpdrr.register.masks`, refreshed from
the current pose by a stage hook every ``hook_every`` iterations). Its defaults
(:data:`DEFAULT_LEVELS`) were chosen by measurement: ``docs/estimator.md`` says how and why.

Pass the whole CT (attenuation in 1/mm with its soft tissue, in the :class:`warpdrr.Volume` frame) as
the moving volume when the target is a radiograph, the bone-only volume when the target shows bone
only. Poses are (rx, ry, rz deg; tx, ty, tz mm) as everywhere in warpdrr; the optimiser moves a
rotation increment in radians about the camera axes and the translation in mm
(:mod:`warpdrr.register.optimize`). Masks are (B, H, W) bool on each level's detector, True where a
pixel is compared.

Options (``warpdrr.register(..., method="xray", **options)``):

* ``levels``: a sequence of :class:`Level` or of integer factors (coarse to fine; an integer takes
  :class:`Level`'s other defaults); default :data:`DEFAULT_LEVELS` less the coarse levels that
  would leave fewer than :data:`MIN_DEFAULT_SIDE` pixels a side or do not divide the detector. A
  given factor must divide the detector's height and width and leave at least 3 x 3 pixels.
  :data:`REFINE_LEVELS` is the measured choice for starts near the truth.
* ``cut_mask``: mask the rays beyond the moving volume's cut faces (default True).
* ``faces``: which faces :func:`~warpdrr.register.masks.cut_faces` considers (default superior and
  inferior).
* ``hook_every``: iterations between cut-face mask refreshes (default :data:`DEFAULT_HOOK_EVERY`;
  each refresh renders the extrusion once, and on CUDA ends a run of graph replays).

``similarity=`` (a name or callable) replaces every level's similarity, and a ``schedule=``'s fields
that are not None replace every level's optimiser settings; ``mask=`` (B, H, W) is combined with the
cut-face masks (a coarse pixel is used when all the fine pixels under it are).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import Volume
from ..similarity import get_similarity
from .masks import FACES, CutFaces, cut_faces
from .methods import Method, Schedule, Stage, accepts_mask, check_settings, register_method

__all__ = ["XrayMethod", "Level", "DEFAULT_LEVELS", "REFINE_LEVELS", "DEFAULT_HOOK_EVERY", "MIN_DEFAULT_SIDE",
           "downsample"]


@dataclass(frozen=True)
class Level:
    """One pyramid level of the ``"xray"`` method.

    Attributes:
        factor: detector downsampling factor (1: the target's own detector).
        similarity: a name in :data:`warpdrr.similarity.SIMILARITIES` or a callable
            ``(moving (b, h, w), target (b, h, w), mask=None | (b, h, w) bool) -> (b,)`` loss.
        optimizer: "adam" or "sgd".
        lr_rot: learning rate of the rotation parameters, radians (Adam: about the step per iteration).
        lr_trans: learning rate of the translation, mm.
        momentum: SGD momentum / Adam's beta1.
        max_iters: iteration cap of the level.
        tol, window: the level stops for a case when the population standard deviation of its last
            ``window`` losses is below ``tol``.
    """

    factor: int = 1
    similarity: object = "multiscale_ncc"
    optimizer: str = "adam"
    lr_rot: float = 0.01
    lr_trans: float = 1.0
    momentum: float = 0.9
    max_iters: int = 100
    tol: float = 1e-4
    window: int = 10

    def __post_init__(self) -> None:
        if not isinstance(self.factor, int) or isinstance(self.factor, bool) or self.factor < 1:
            raise ValueError(f"xray level: factor must be a positive integer, got {self.factor!r}")
        if not callable(self.similarity):
            get_similarity(self.similarity)  # ValueError naming the choices
        check_settings("xray level", {k: getattr(self, k) for k in (
            "optimizer", "lr_rot", "lr_trans", "momentum", "max_iters", "tol", "window")})


# The measured default (docs/estimator.md): multiscale NCC on a detector 4 times, then 2 times coarser,
# then the target's own, Adam.
DEFAULT_LEVELS = (Level(factor=4, max_iters=60), Level(factor=2, max_iters=60), Level(factor=1, max_iters=100))

# For starts already near the truth (an initializer's, within about 10 deg / 15 mm): 5 x 5 local NCC on a
# detector 2 times coarser, then on the target's own. Global NCC and the coarser levels widen the capture
# range but, where scatter and the tone curve change the contrast across the image (oblique views), pull
# cases away from the truth; docs/estimator.md has the measurements, from far starts it captures less.
REFINE_LEVELS = (Level(factor=2, similarity="local_ncc", max_iters=60),
                 Level(factor=1, similarity="local_ncc", max_iters=100))

# The default pyramid keeps a coarse level only where its detector has at least this many pixels a side
# (multiscale_ncc's 9-pixel windows need room).
MIN_DEFAULT_SIDE = 16

# Iterations between cut-face mask refreshes: the pose moves little in 10 iterations, and a refresh
# costs about one forward DRR of the (larger) extrusion volume.
DEFAULT_HOOK_EVERY = 10

_OPTIONS = ("levels", "cut_mask", "faces", "hook_every")


def downsample(images: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, H, W) -> (B, H // factor, W // factor) block means (the same field of view)."""
    if factor == 1:
        return images
    return torch.nn.functional.avg_pool2d(images[:, None], factor)[:, 0]


def _downsample_mask(mask: torch.Tensor, factor: int) -> torch.Tensor:
    """A coarse pixel is used only when every fine pixel under it is."""
    if factor == 1:
        return mask
    return -torch.nn.functional.max_pool2d(-mask[:, None].float(), factor)[:, 0] > 0.5


def _levels(value) -> tuple:
    if isinstance(value, (Level, int)) and not isinstance(value, bool):
        value = (value,)
    if not isinstance(value, (tuple, list)) or not value:
        raise ValueError(f"method 'xray': levels must be a non-empty sequence of Level or integer factors, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, Level):
            out.append(item)
        elif isinstance(item, int) and not isinstance(item, bool):
            out.append(Level(factor=item))
        else:
            raise ValueError(f"method 'xray': a level must be a Level or an integer factor, got {item!r}")
    return tuple(out)


def cut_faces_from_options(volume: Volume, options: dict) -> CutFaces | None:
    """The :class:`~warpdrr.register.masks.CutFaces` of ``volume`` that ``options`` (``cut_mask``,
    ``faces``, as :func:`warpdrr.register` takes them for method 'xray') ask for; None when they turn
    the mask off or no requested face of the volume is cut.

    Raises:
        ValueError naming the option for a ``cut_mask`` that is not a bool or unknown ``faces``.
    """
    use_mask = options.get("cut_mask", True)
    if not isinstance(use_mask, bool):
        raise ValueError(f"method 'xray': cut_mask must be True or False, got {use_mask!r}")
    faces = options.get("faces", ("superior", "inferior"))
    faces = (faces,) if isinstance(faces, str) else faces
    if not isinstance(faces, (tuple, list)) or not faces or any(f not in FACES for f in faces):
        raise ValueError(f"method 'xray': faces must be names from {sorted(FACES)}, got {faces!r}")
    if not use_mask:
        return None
    cuts = cut_faces(volume, tuple(faces))
    return None if cuts.extrusion is None else cuts


class XrayMethod(Method):
    """Coarse-to-fine masked-similarity registration for radiograph targets (module docstring)."""

    name = "xray"
    default_schedule = Schedule(optimizer="adam", rotation="increment")

    def stages(self, volume, target, geometry, options):
        extra = dict(options.extra)
        unknown = sorted(set(extra) - set(_OPTIONS))
        if unknown:
            raise TypeError(f"method 'xray' got unknown options {unknown}: it takes {list(_OPTIONS)}")
        if "levels" in extra:
            levels = _levels(extra["levels"])
        else:  # the default pyramid without the levels that would leave under MIN_DEFAULT_SIDE pixels
            side = min(geometry.height, geometry.width)
            levels = tuple(lv for lv in DEFAULT_LEVELS if lv.factor == 1 or (
                side // lv.factor >= MIN_DEFAULT_SIDE and geometry.height % lv.factor == 0
                and geometry.width % lv.factor == 0))
        hook_every = extra.get("hook_every", DEFAULT_HOOK_EVERY)
        if not isinstance(hook_every, int) or isinstance(hook_every, bool) or hook_every < 1:
            raise ValueError(f"method 'xray': hook_every must be a positive integer, got {hook_every!r}")
        for level in levels:
            f = level.factor
            if geometry.height % f or geometry.width % f or min(geometry.height, geometry.width) // f < 3:
                raise ValueError(f"method 'xray': levels: factor {f} does not divide the "
                                 f"{geometry.height} x {geometry.width} detector into images of at least 3 x 3")
        user = options.schedule
        cuts = cut_faces_from_options(volume, extra)
        B = target.shape[0]
        stages = []
        for level in levels:
            f = level.factor
            g = geometry.with_detector(geometry.height // f, geometry.width // f)
            sim = get_similarity(level.similarity if options.similarity is None else options.similarity)
            label = getattr(sim, "__name__", "similarity")
            base = None if options.mask is None else _downsample_mask(options.mask, f)
            mask, hook = None, None
            if base is not None or cuts is not None:
                if not accepts_mask(sim):
                    raise TypeError(f"method 'xray': similarity {label!r} takes no mask keyword; pass one that "
                                    "does, or cut_mask=False and no mask")
                mask = torch.ones((B, g.height, g.width), dtype=torch.bool, device=target.device)
                if base is not None:
                    mask &= base
            if cuts is not None:

                def hook(pose, active, mask=mask, base=base, g=g):
                    fresh = cuts.mask(pose, g)
                    if base is not None:
                        fresh &= base
                    mask.copy_(fresh)

            settings = {k: getattr(level, k) for k in ("optimizer", "lr_rot", "lr_trans", "momentum", "max_iters",
                                                       "tol", "window")}
            for k in settings:
                if getattr(user, k, None) is not None:
                    settings[k] = getattr(user, k)
            stages.append(Stage(name=f"{label}@{g.height}x{g.width}", render=None, volume=volume, geometry=g,
                                backend=options.backend, similarity=sim, target=downsample(target, f), mask=mask,
                                hook=hook, hook_every=hook_every, **settings))
        return stages


register_method(XrayMethod())
