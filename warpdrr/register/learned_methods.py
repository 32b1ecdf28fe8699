"""The learned-similarity estimators "miccai" (Gao et al. 2020) and "tmi" (Gao et al. 2023).

``warpdrr.register(volume, target, geometry, init, method="miccai")`` runs two stages per case:

1. ``miccai_similarity`` / ``tmi_similarity``: SGD with momentum on the learned loss of
   :mod:`warpdrr.learned.models`. The moving channels are rendered with the fast renderer
   (``backend`` of :func:`warpdrr.register`) at the checkpoint's projection detector (64 x 64 by
   default: ``geometry`` with that many pixels over the same field of view and the checkpoint's ray
   step), and the target is resampled to it. The authors' stopping rule with their tolerance for this
   stage (std of the last 10 losses < 0.003).
2. ``grad_ncc`` refinement at the full detector: exactly the "intensity" method (its similarity,
   optimiser, learning rates, ``tol``), from where stage 1 stopped. The authors refined MICCAI this
   way; for TMI it is this package's default too (``refine=False`` runs the learned stage alone).

Each stage has its own iteration cap (the schedule's ``max_iters`` unless the options below say
otherwise); the reported iterations are their sum. Both stages render DRRs of volumes (the channel
volumes, then the CT), so on CUDA both run as CUDA graphs where their losses can be captured.

Method options (keyword arguments of :func:`warpdrr.register`):

* ``checkpoint``: path of a ``warpdrr-learn`` checkpoint (default
  ``warpdrr/learned/checkpoints/<method>.safetensors``);
* ``refine`` (default True): run stage 2;
* ``learned_lr_rot`` (rad), ``learned_lr_trans`` (mm): stage 1's SGD learning rates. The default
  divides a first step of :data:`FIRST_STEP` (0.25 deg, 0.5 mm) by the checkpoint's median gradient
  norms on its validation set: the network is trained for its gradient's direction only, so its
  gradient's scale (and the authors' lr 0.01, which belonged to their network) carries no meaning here;
* ``learned_tol`` (default 0.003, the authors'), ``learned_max_iters`` (default: the schedule's
  ``max_iters``).

The ``similarity`` and ``schedule`` of :func:`warpdrr.register` apply to the refinement stage, as they
do to "intensity"; stage 1 takes the schedule's ``momentum``, ``window`` and ``max_iters`` (SGD). The
learned similarities take no ``mask``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import torch

from ..geometry import Geometry, Volume
from .methods import IntensityMethod, Method, Stage, register_method, stage_settings

__all__ = ["LearnedMethod", "FIRST_STEP", "AUTHORS_LEARNED_TOL", "clear_cache"]

# Stage 1's first SGD step at the median gradient (rad, mm); momentum 0.9 lets consistent steps grow
# to about ten times this.
FIRST_STEP = (math.radians(0.25), 0.5)
AUTHORS_LEARNED_TOL = 0.003
OPTIONS = ("checkpoint", "refine", "learned_lr_rot", "learned_lr_trans", "learned_tol", "learned_max_iters")

_cache: dict = {}


def clear_cache() -> None:
    """Forget loaded checkpoints (they are cached by path, modification time and device)."""
    _cache.clear()


def _load(path: Path, method: str, device: torch.device):
    from ..learned.checkpoint import load_model

    try:
        stat = path.stat()
        key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size, str(device))
    except OSError:
        key = None
    if key is not None and key in _cache:
        model, meta = _cache[key]
        if meta.get("method") != method:
            raise ValueError(f"{path} holds a {meta.get('method')!r} similarity, not {method!r}")
        return model, meta
    model, meta = load_model(path, device=device, method=method)
    model.requires_grad_(False)
    if key is not None:
        if len(_cache) > 4:
            _cache.clear()
        _cache[key] = (model, meta)
    return model, meta


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


class LearnedMethod(Method):
    """A learned similarity stage, then (by default) the "intensity" refinement; see the module docstring."""

    def __init__(self, name: str):
        if name not in ("miccai", "tmi"):
            raise ValueError(f"unknown learned method {name!r}: choose 'miccai' or 'tmi'")
        self.name = name

    def stages(self, volume: Volume, target: torch.Tensor, geometry: Geometry, options) -> list[Stage]:
        extra = dict(options.extra)
        unknown = sorted(set(extra) - set(OPTIONS))
        if unknown:
            raise TypeError(f"method {self.name!r} got unknown options {unknown}; it takes {list(OPTIONS)}")
        from ..learned.checkpoint import default_checkpoint
        from ..learned.models import resample_images

        path = Path(extra.get("checkpoint") or default_checkpoint(self.name))
        refine = extra.get("refine", True)
        if not isinstance(refine, bool):
            raise TypeError(f"refine must be True or False, got {refine!r}")
        if options.mask is not None:
            raise ValueError(f"method {self.name!r} takes no mask: its learned similarity compares whole images")
        model, meta = _load(path, self.name, volume.device)
        proj = Geometry.from_dict(meta["projection_geometry"])
        seen = replace(geometry.with_detector(proj.height, proj.width), step=proj.step)
        mismatch = [k for k in ("sdd", "sid", "pixel_size")
                    if not math.isclose(getattr(seen, k), getattr(proj, k), rel_tol=1e-6)]
        if mismatch:
            raise ValueError(
                f"{path} was trained for a C-arm with sdd {proj.sdd} mm, sid {proj.sid} mm and a field of view of "
                f"{proj.height * proj.pixel_size:.2f} mm; this geometry has sdd {geometry.sdd} mm, sid {geometry.sid} mm, "
                f"{geometry.height * geometry.pixel_size:.2f} mm ({', '.join(mismatch)} differ): train one for it"
            )

        scale = meta.get("gradient_scale") or {}
        g_rot, g_trans = scale.get("rot_per_rad"), scale.get("trans_per_mm")
        if "learned_lr_rot" in extra:
            lr_rot = _positive("learned_lr_rot", extra["learned_lr_rot"])
        else:
            lr_rot = FIRST_STEP[0] / _positive(f"{path}: gradient_scale.rot_per_rad", g_rot)
        if "learned_lr_trans" in extra:
            lr_trans = _positive("learned_lr_trans", extra["learned_lr_trans"])
        else:
            lr_trans = FIRST_STEP[1] / _positive(f"{path}: gradient_scale.trans_per_mm", g_trans)
        tol = _positive("learned_tol", extra.get("learned_tol", AUTHORS_LEARNED_TOL))
        schedule = options.schedule.resolved(self.default_schedule)
        max_iters = extra.get("learned_max_iters", schedule.max_iters)

        with torch.no_grad():
            channels = tuple(Volume(v.values.detach().contiguous(), v.spacing) for v in model.channel_volumes(volume))
            prepared = model.prepare_target(resample_images(target, proj.height, proj.width))

        # The learned stage: the authors' SGD at its own rates, cap and tolerance; the schedule's
        # momentum and window.
        settings = dict(stage_settings(schedule), optimizer="sgd", lr_rot=lr_rot, lr_trans=lr_trans,
                        max_iters=max_iters, tol=tol)
        stages = [Stage(name=f"{self.name}_similarity", render=None, similarity=model.similarity, target=prepared,
                        volume=channels, geometry=proj, backend=options.backend, **settings)]
        if refine:
            stages += IntensityMethod().stages(volume, target, geometry, replace(options, extra={}))
        return stages


register_method(LearnedMethod("miccai"))
register_method(LearnedMethod("tmi"))
