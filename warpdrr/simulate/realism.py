"""Named realism levels and randomised realism for training.

:data:`REALISM_LEVELS` maps a name to keyword options of :func:`warpdrr.simulate_xray`;
:func:`sample_realism` draws per-case options from a torch.Generator (ranges :data:`REALISM_RANGES`).
"""

from __future__ import annotations

import math

import torch

from .xray import HEEL_SIDES

__all__ = ["REALISM_LEVELS", "REALISM_RANGES", "sample_realism"]

# Each level adds to the one before it:
# * "clean": DRR-like. Bone-class voxels and metal only (the soft tissue dropped, as a bone-segmented
#   CT), a monoenergetic 70 keV beam (where water's attenuation is the 0.0192 /mm that
#   warpdrr.load_ct assumes), no noise, blur, scatter or tone curve: the line integral of mu(70 keV).
# * "noisy": the whole CT (soft tissue, table, the scan's cut-off field of view), Poisson noise of
#   10^4 quanta per open-beam pixel, and a 2 mm (about one paper pixel) Gaussian detector blur.
# * "full": a polychromatic 80 kV beam through 2.5 mm Al (beam hardening), scatter at a
#   scatter-to-primary ratio of 0.5 with a 50 mm wide low-pass, 50 mm of anatomy beyond the CT's
#   superior and inferior faces, and a logistic tone curve: display values in (0, 1), not line
#   integrals.
REALISM_LEVELS = {
    "clean": {"energy_kev": 70.0, "soft_tissue": False},
    "noisy": {"energy_kev": 70.0, "soft_tissue": True, "photons": 1e4, "blur_mm": 2.0},
    "full": {
        "kvp": 80.0,
        "al_mm": 2.5,
        "soft_tissue": True,
        "photons": 1e4,
        "blur_mm": 2.0,
        "spr": 0.5,
        "scatter_mm": 50.0,
        "extend_mm": 50.0,
        "tone": (1.5, 0.0),
    },
}

# What sample_realism draws, per case unless noted (uniform in [low, high] unless noted):
REALISM_RANGES = {
    "kvp": (60.0, 120.0),  # kV
    "al_mm": (2.5, 4.0),  # mm added aluminium
    "cu_mm": (0.1, 0.3),  # mm copper, in a fraction "cu_probability" of cases (else none)
    "cu_probability": 0.5,
    "soft_tissue_probability": 0.8,  # whole CT; else bone and metal only
    "photons": (1e3, 1e5),  # quanta per open-beam pixel, log-uniform
    "blur_mm": (0.0, 3.0),  # detector PSF sigma, mm
    "spr": (0.0, 1.5),  # scatter-to-primary ratio
    "scatter_mm": (30.0, 80.0),  # scatter low-pass sigma, mm
    "collimation": (0.0, 0.15),  # blocked fraction per side, on each side with "collimation_probability"
    "collimation_probability": 0.5,
    "tone_slope": (0.5, 3.0),  # logistic tone curve on the standardised image
    "tone_shift": (-1.0, 1.0),
    "invert_probability": 0.5,
    "heel": (None,) + HEEL_SIDES,  # one for the batch, uniformly
    "extend_mm": (-30.0, 80.0),  # one (superior, inferior) pair for the batch; negative crops the CT
}


def sample_realism(batch: int, generator: torch.Generator | None = None, ranges: dict | None = None) -> dict:
    """Randomised keyword options of :func:`warpdrr.simulate_xray` for a batch of ``batch`` cases.

    Per case (as (B,) or (B, k) CPU tensors, which ``simulate_xray`` moves to its device): ``kvp``,
    ``al_mm``, ``cu_mm``, ``soft_tissue``, ``photons``, ``blur_mm``, ``spr``, ``scatter_mm``,
    ``collimation`` (B, 4), ``tone`` (B, 2), ``invert``. For the batch: ``heel`` and ``extend_mm``
    (they change the rendered volume or the rays' weights by image side). Distributions:
    :data:`REALISM_RANGES`, updated by ``ranges`` (same keys). Draws come from ``generator`` (a
    CPU torch.Generator; None: torch's default), in a fixed order, so a seeded generator gives the
    same options every time. The open pixels for registration are
    ``collimation_mask(options["collimation"], geometry, batch=batch)``.
    """
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    r = dict(REALISM_RANGES)
    if ranges is not None:
        unknown = sorted(set(ranges) - set(r))
        if unknown:
            raise ValueError(f"unknown realism ranges {unknown}: choose from {sorted(r)}")
        r.update(ranges)

    def uniform(key, n=batch):
        low, high = r[key]
        return low + (high - low) * torch.rand(n, generator=generator, dtype=torch.float64)

    def chance(key, n=batch):
        return torch.rand(n, generator=generator, dtype=torch.float64) < r[key]

    options = {
        "kvp": uniform("kvp"),
        "al_mm": uniform("al_mm"),
        "cu_mm": uniform("cu_mm") * chance("cu_probability"),
        "soft_tissue": chance("soft_tissue_probability"),
    }
    low, high = r["photons"]
    options["photons"] = torch.exp(math.log(low) + (math.log(high) - math.log(low)) * torch.rand(
        batch, generator=generator, dtype=torch.float64
    ))
    options["blur_mm"] = uniform("blur_mm")
    options["spr"] = uniform("spr")
    options["scatter_mm"] = uniform("scatter_mm")
    sides = uniform("collimation", batch * 4).reshape(batch, 4)
    options["collimation"] = sides * chance("collimation_probability", batch * 4).reshape(batch, 4)
    options["tone"] = torch.stack([uniform("tone_slope"), uniform("tone_shift")], 1)
    options["invert"] = chance("invert_probability")
    heels = r["heel"]
    options["heel"] = heels[int(torch.randint(len(heels), (1,), generator=generator))]
    options["extend_mm"] = tuple(float(v) for v in uniform("extend_mm", 2))
    return options
