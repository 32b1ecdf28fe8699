"""The radiograph simulator: ``simulate_xray = expose(project_materials(...))``.

1. :func:`project_materials` (the Warp ray march, :func:`warpdrr.render_channels`): each voxel's HU
   becomes four partial densities (:mod:`warpdrr.simulate.materials`) and one march per ray
   integrates all four, giving mass thicknesses (g/cm^2) per material on the detector. This is the
   only part that depends on the pose and the CT; it is forward only (no gradients).
2. :func:`expose` (torch, batched): the polychromatic beam through those thicknesses and the detector.
   Per pixel and energy bin E, ``A(E) = sum_m (mu/rho)_m(E) * L_m``; the primary signal
   ``P = sum_E w(E) exp(-A(E))`` with ``w`` the spectrum weights (fluence * filter transmission * E,
   normalised; :func:`warpdrr.simulate.tables.spectrum_weights`). Then, in this order, what a
   radiograph has and a DRR lacks: the heel effect (multiplies P), collimation (lead in the beam's
   border), scatter (adds ``spr`` times a wide Gaussian low-pass of P), Poisson quantum noise,
   detector blur (a Gaussian PSF on the detected signal), ``-log`` of the signal relative to the open
   beam, and optionally a tone curve and inversion as stored X-ray files have them.

Options of :func:`simulate_xray` / :func:`expose` that vary per case (a training batch draws each
case's own) accept a number or a (B,) tensor; :func:`warpdrr.simulate.sample_realism` draws them.
"""

from __future__ import annotations

import inspect
import math

import torch

from ..geometry import Geometry, Volume, check_pose
from ..reference import ray_directions
from ..render import render_channels
from . import tables
from .materials import CHANNELS, cached_channels, shift_pose

__all__ = [
    "simulate_xray",
    "project_materials",
    "expose",
    "collimation_mask",
    "invert_image",
    "DEFAULT_KVP",
    "DEFAULT_AL_MM",
    "HEEL_SIDES",
]

# Default tube: 80 kV, 2.5 mm Al total filtration (the IEC 60601-1-3 minimum above 70 kV; a common
# AP pelvis setting is 70-85 kV).
DEFAULT_KVP = 80.0
DEFAULT_AL_MM = 2.5

HEEL_SIDES = ("top", "bottom", "left", "right")

# Transmission below exp(-LOG_FLOOR) of the open beam reads as exp(-LOG_FLOOR) without noise: beyond
# float32's exponent range, and no detector resolves it.
LOG_FLOOR = 80.0
# With noise, a pixel that detects (after blur) less than half a quantum reads as half a quantum:
# -log(0) is infinite.
QUANTUM_FLOOR = 0.5

# Samples (cases x energy bins x pixels) of the attenuation exponent held at once (float32): 128 MB.
_CHUNK = 2**25


def project_materials(volume: Volume, pose: torch.Tensor, geometry: Geometry, *, extend_mm=0.0) -> torch.Tensor:
    """(B, 4, H, W) float32 mass thickness, g/cm^2, of each of :data:`warpdrr.simulate.CHANNELS`
    (soft tissue, marrow, bone mineral, metal) along each pixel's ray.

    Args:
        volume: needs ``volume.hu`` (CT numbers; :func:`warpdrr.load_ct` and
            :func:`warpdrr.pelvis_phantom` fill it); ``volume.values`` are not read.
        pose, geometry: as for :func:`warpdrr.render` (same rays, same samples).
        extend_mm: mm of anatomy beyond the CT's superior / inferior cut faces (one number or a
            (superior, inferior) pair): positive replicates the edge slices, negative crops
            (:func:`warpdrr.simulate.materials.extend_channels`).
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    if volume.hu is None:
        raise ValueError(
            "simulate_xray needs the volume's CT numbers (volume.hu is None): build the Volume with hu=..., "
            "or load it with warpdrr.load_ct / warpdrr.pelvis_phantom, which fill it"
        )
    check_pose(pose)
    if pose.device != volume.device:
        raise ValueError(f"pose is on {pose.device} but the volume is on {volume.device}: move one with .to(device)")
    channels, shift = cached_channels(volume.hu, volume.spacing, _extension(extend_mm))
    with torch.no_grad():
        lengths = render_channels(channels, volume.spacing, shift_pose(pose.detach(), shift), geometry)
    return lengths / 10.0  # g/cm^3 * mm -> g/cm^2


def _extension(extend_mm):
    """``extend_mm`` as a hashable value (the channel cache's key); extend_channels checks it."""
    return tuple(extend_mm) if isinstance(extend_mm, (list, tuple)) else extend_mm


def simulate_xray(
    volume: Volume,
    pose: torch.Tensor,
    geometry: Geometry,
    *,
    extend_mm=0.0,
    **exposure,
) -> torch.Tensor:
    """Simulated radiographs of ``volume`` at ``pose``: (B, H, W) float32 on the pose's device.

    Without ``tone`` the images are in :func:`warpdrr.render`'s convention: ``-log`` of the detected
    signal relative to the unattenuated beam (bone bright, air ~0); with a monoenergetic beam and no
    noise, blur, scatter, heel or collimation, exactly the line integral of the attenuation at that
    energy. With ``tone`` they are display values in (0, 1), not line integrals.

    Args:
        volume: a :class:`warpdrr.Volume` with ``hu`` (CT numbers, HU); see :func:`project_materials`.
        pose: (B, 6) poses (deg, mm) as for :func:`warpdrr.render`; its device runs the simulation.
        geometry: the C-arm.
        kvp: tube potential, kV, 40-150 (default :data:`DEFAULT_KVP` = 80); number or (B,) tensor.
        al_mm: added aluminium filtration, mm (default 2.5); number or (B,).
        cu_mm: added copper filtration, mm (default 0); number or (B,).
        energy_kev: a monoenergetic beam at this energy (keV, 1.5-149.5) instead of a tube spectrum;
            then ``kvp``, ``al_mm``, ``cu_mm`` and ``heel`` must not be given.
        soft_tissue: False keeps bone-class voxels (marrow included) and metal only, as a
            bone-segmented CT; bool or (B,) bool tensor.
        photons: detected X-ray quanta at the image's median pixel: the tube output is set per image
            so that the median open-field pixel (scatter included) detects this many on average, as
            automatic exposure control sets the dose behind the patient (about 10^3 per 2 mm pixel in
            fluoroscopy, 10^5 in radiography). Where most of the image is open beam (air) that is the
            open beam's count. Each pixel's count is Poisson; the energy-integrating detector's extra
            (Swank) variance is left out. None: no noise. Number > 0 or (B,).
        blur_mm: detector blur, the standard deviation of a Gaussian PSF on the detector, mm (0: none;
            applied after the quantum noise, as light spreads in a scintillator); number or (B,).
        spr: scatter-to-primary ratio: scatter adds ``spr`` times a Gaussian low-pass (standard
            deviation ``scatter_mm`` on the detector, mm) of the primary signal; the image is taken
            relative to an open beam with the same ratio, so air stays near 0 and scatter lowers
            contrast. Numbers or (B,).
        heel: None or the image side the anode points to ("top", "bottom", "left", "right"): the
            primary falls towards it by spekpy's heel effect (12 deg anode) and the image is not
            flat-field corrected (it brightens towards that side). Needs a tube spectrum.
        collimation: fraction of the detector's height / width blocked on each side, in [0, 0.5):
            one number for all four, or (top, bottom, left, right), or a (B, 4) tensor. Blocked pixels
            see the beam through ``collimator_mm`` of lead (so they are bright, finite without noise,
            and get scatter from the open field); :func:`collimation_mask` gives the open pixels.
        tone: None, or ``(slope, shift)`` (or a (B, 2) tensor) of a logistic tone curve, like film's
            characteristic curve and the look-up tables of processed radiographs: the -log image is
            standardised over each image's open field (mean 0, std 1) and mapped to
            ``sigmoid(slope * z + shift)``, slope > 0.
        invert: MONOCHROME1 storage, bone dark: ``1 - image`` with a tone curve, ``-image`` without
            (:func:`invert_image`); bool or (B,) bool tensor.
        extend_mm: anatomy beyond the CT's superior / inferior faces, mm (see
            :func:`project_materials`); one number or a pair, the same for the whole batch.
        seed / generator: the noise's random stream: an int seed (a fresh generator on the pose's
            device), or a torch.Generator on that device; neither: torch's default generator. The
            same seed gives the same image on the CPU, and on one CUDA device.

    Raises:
        ValueError / TypeError with one line naming the problem: a volume without ``hu``, photons
        <= 0, a kVp or energy outside the tables, an unknown heel side, option tensors of the wrong
        shape, a pose on another device than the volume.
    """
    # The exposure options are expose's keywords (the signature below lists them): an unknown one is
    # refused before the ray march.
    unknown = sorted(set(exposure) - set(_EXPOSURE_OPTIONS))
    if unknown:
        raise TypeError(f"simulate_xray() got an unexpected keyword argument {unknown[0]!r}")
    thickness = project_materials(volume, pose, geometry, extend_mm=extend_mm)
    return expose(thickness, geometry, **exposure)


def expose(
    thickness: torch.Tensor,
    geometry: Geometry,
    *,
    kvp=None,
    al_mm=None,
    cu_mm=None,
    energy_kev: float | None = None,
    soft_tissue=True,
    photons=None,
    blur_mm=0.0,
    spr=0.0,
    scatter_mm=50.0,
    heel: str | None = None,
    collimation=0.0,
    collimator_mm: float = 2.0,
    tone=None,
    invert=False,
    seed: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Radiographs (B, H, W) float32 from mass thicknesses ``thickness`` (B, 4, H, W), g/cm^2, of
    :func:`project_materials`. Options as :func:`simulate_xray`'s (all but ``extend_mm``).

    Rendering the thicknesses once and exposing them under many options (training's randomised
    realism) is cheaper than simulating each anew: this part is a few batched torch operations.
    """
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    shape = (len(CHANNELS), geometry.height, geometry.width)
    if not isinstance(thickness, torch.Tensor) or thickness.ndim != 4 or tuple(thickness.shape[1:]) != shape:
        got = tuple(thickness.shape) if isinstance(thickness, torch.Tensor) else type(thickness).__name__
        raise ValueError(f"thickness must be a (B, {shape[0]}, {shape[1]}, {shape[2]}) tensor for this geometry, got {got}")
    if not thickness.is_floating_point() or not bool(torch.isfinite(thickness).all()):
        raise ValueError("thickness must be finite floating point g/cm^2")
    batch, device = thickness.shape[0], thickness.device
    rng = _generator(seed, generator, device)
    with torch.no_grad():
        energies, weights, heel_kvp = _beam(kvp, al_mm, cu_mm, energy_kev, heel, batch, device)
        soft = _flags(soft_tissue, "soft_tissue", batch, device)
        open_field = collimation_mask(collimation, geometry, batch=batch, device=device)
        lead = _number(collimator_mm, "collimator_mm", low=0.0)
        spr_t = _cases(spr, "spr", batch, device, low=0.0)
        scatter_t = _cases(scatter_mm, "scatter_mm", batch, device, low=0.0, open_low=True)
        blur_t = _cases(blur_mm, "blur_mm", batch, device, low=0.0)
        quanta = None if photons is None else _cases(photons, "photons", batch, device, low=0.0, open_low=True)
        slope_shift = _tone(tone, batch, device)
        inverted = _flags(invert, "invert", batch, device)

        mu = tables.mass_attenuation(("soft_tissue", "cortical_bone", "titanium", "lead"), device, energies)
        t = thickness.to(torch.float32)
        lead_g_cm2 = (~open_field).to(torch.float32) * (tables.density("lead") * lead / 10)
        paths = torch.stack([t[:, 0] * soft[:, None, None] + t[:, 1], t[:, 2], t[:, 3], lead_g_cm2], 1)
        primary = torch.exp(_log_transmission(paths, mu.to(torch.float32), weights).clamp_min(-LOG_FLOOR))
        if heel is not None:
            primary = primary * _heel(heel, heel_kvp, geometry, device)
        rows_mm, cols_mm = geometry.pixel_size_y, geometry.pixel_size
        ratio = spr_t.to(torch.float32)[:, None, None]
        signal = primary
        if bool((spr_t > 0).any()):
            signal = primary + ratio * _gaussian_filter(primary, scatter_t, rows_mm, cols_mm)
        reference = 1.0 + ratio  # the open beam's signal, scatter included
        floor = math.exp(-LOG_FLOOR)
        if quanta is not None:
            median = torch.nanmedian(signal.masked_fill(~open_field, float("nan")).flatten(1), dim=1).values
            n = (quanta.to(torch.float32) / median)[:, None, None]  # quanta per unit signal
            signal = torch.poisson(signal * n, generator=rng)  # detected quanta
            reference = reference * n
            floor = QUANTUM_FLOOR
        if bool((blur_t > 0).any()):
            signal = _gaussian_filter(signal, blur_t, rows_mm, cols_mm)
        image = -torch.log(signal.clamp_min(floor) / reference)
        if slope_shift is not None:
            image = _apply_tone(image, open_field, slope_shift)
        image = torch.where(inverted[:, None, None], invert_image(image, toned=slope_shift is not None), image)
    return image.to(torch.float32).contiguous()


def _simulate_xray_signature() -> inspect.Signature:
    """simulate_xray's signature as callers see it: its own arguments and every keyword of expose
    (``extend_mm`` where it stood among them, before ``seed``)."""
    own = inspect.signature(simulate_xray).parameters
    keywords = [p for p in inspect.signature(expose).parameters.values() if p.kind is p.KEYWORD_ONLY]
    at = [p.name for p in keywords].index("seed")
    keywords.insert(at, own["extend_mm"])
    fixed = [own["volume"], own["pose"], own["geometry"]]
    return inspect.signature(simulate_xray).replace(parameters=fixed + keywords)


# expose's options, which simulate_xray passes on; help() and inspect show simulate_xray's full list.
_EXPOSURE_OPTIONS = tuple(p for p in inspect.signature(expose).parameters if p not in ("thickness", "geometry"))
simulate_xray.__signature__ = _simulate_xray_signature()


def invert_image(image: torch.Tensor, toned: bool) -> torch.Tensor:
    """MONOCHROME1 <-> MONOCHROME2 (bone dark <-> bright): ``1 - image`` for tone-mapped display values
    in (0, 1), ``-image`` for line integrals. Its own inverse."""
    return 1.0 - image if toned else -image


def collimation_mask(collimation, geometry: Geometry, *, batch: int = 1, device="cpu") -> torch.Tensor:
    """(B, H, W) bool, True where the collimator leaves the beam open (the pixels to register on).

    ``collimation``: blocked fraction of the detector's height / width at (top, bottom, left, right),
    each in [0, 0.5): one number for all four sides, a 4-sequence, or a (4,) or (B, 4) tensor. A pixel
    is open when its centre lies inside the open rectangle.
    """
    sides = _collimation(collimation, batch, device)
    rows = (torch.arange(geometry.height, dtype=torch.float64, device=device) + 0.5) / geometry.height
    cols = (torch.arange(geometry.width, dtype=torch.float64, device=device) + 0.5) / geometry.width
    top, bottom, left, right = (sides[:, k, None] for k in range(4))
    open_rows = (rows >= top) & (rows <= 1 - bottom)  # (B, H)
    open_cols = (cols >= left) & (cols <= 1 - right)  # (B, W)
    return open_rows[:, :, None] & open_cols[:, None, :]


def _log_transmission(paths: torch.Tensor, mu: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """log sum_E w(E) exp(-sum_m mu_m(E) L_m): (B, H, W) from paths (B, M, H, W) g/cm^2, mu (M, E)
    cm^2/g, weights (B, E). A log-sum-exp over energy chunks: no exp underflows however thick."""
    batch, _, height, width = paths.shape
    log_w = weights.to(torch.float32).log()
    step = max(1, _CHUNK // (batch * height * width))
    total = None
    for start in range(0, mu.shape[1], step):
        stop = min(start + step, mu.shape[1])
        exponent = torch.einsum("bmhw,me->behw", paths, mu[:, start:stop])
        part = torch.logsumexp(log_w[:, start:stop, None, None] - exponent, dim=1)
        total = part if total is None else torch.logaddexp(total, part)
    return total


def _beam(kvp, al_mm, cu_mm, energy_kev, heel, batch, device):
    """Energies (E,) keV, weights (B, E) and the kVp the heel table reads (None if monoenergetic)."""
    if energy_kev is not None:
        if kvp is not None or al_mm is not None or cu_mm is not None:
            raise ValueError("give energy_kev (a monoenergetic beam) or kvp / al_mm / cu_mm (a tube spectrum), not both")
        if heel is not None:
            raise ValueError("heel needs a tube spectrum (kvp), not a monoenergetic beam (energy_kev)")
        energies = tables.monoenergetic(energy_kev, device)
        return energies, torch.ones((batch, 1), dtype=torch.float64, device=device), None
    low, high = tables.KVP_RANGE
    kvp_t = _cases(DEFAULT_KVP if kvp is None else kvp, "kvp", batch, device, low=low, high=high)
    al_t = _cases(DEFAULT_AL_MM if al_mm is None else al_mm, "al_mm", batch, device, low=0.0)
    cu_t = _cases(0.0 if cu_mm is None else cu_mm, "cu_mm", batch, device, low=0.0)
    weights = tables.spectrum_weights(kvp_t, al_t, cu_t)
    # Bins that no case's spectrum reaches (above its kVp, or filtered to below 1e-12 of the signal)
    # add nothing; dropping them saves their exponentials.
    keep = weights.amax(0) > 1e-12
    energies = torch.as_tensor(tables.energies_kev(), dtype=torch.float64, device=device)
    return energies[keep], weights[:, keep] / weights[:, keep].sum(1, keepdim=True), kvp_t


def _heel(side: str, kvp: torch.Tensor, geometry: Geometry, device) -> torch.Tensor:
    """(B, H, W) heel-effect factor for the anode on ``side`` of the image."""
    if side not in HEEL_SIDES:
        raise ValueError(f"unknown heel side {side!r}: choose one of {HEEL_SIDES} (the anode's side) or None")
    directions = ray_directions(geometry, torch.float64, device)
    along = directions[..., 1] if side in ("top", "bottom") else directions[..., 0]
    # Negative angles point to the anode: the top rows (camera -y) for "top", the left columns for "left".
    angles = torch.rad2deg(torch.atan(along / directions[..., 2]))
    if side in ("bottom", "right"):
        angles = -angles
    factor = tables.heel_factor(kvp, angles.reshape(-1))
    return factor.reshape(-1, geometry.height, geometry.width).to(torch.float32)


def _gaussian_matrix(n: int, sigma_px: torch.Tensor) -> torch.Tensor:
    """(B, n, n) float32 Gaussian smoothing matrices, each row normalised to 1 (so a flat signal stays
    flat up to the edges); sigma 0 gives the identity."""
    index = torch.arange(n, dtype=torch.float64, device=sigma_px.device)
    distance = index[:, None] - index[None, :]
    sigma = sigma_px.clamp_min(1e-3)[:, None, None]
    weights = torch.exp(-0.5 * (distance / sigma) ** 2)
    return (weights / weights.sum(-1, keepdim=True)).to(torch.float32)


def _gaussian_filter(image: torch.Tensor, sigma_mm: torch.Tensor, rows_mm: float, cols_mm: float) -> torch.Tensor:
    """Separable Gaussian low-pass of (B, H, W) images, per-case sigma (B,) in detector mm: two batched
    matrix products (deterministic, no FFT padding)."""
    _, height, width = image.shape
    along_rows = _gaussian_matrix(height, sigma_mm / rows_mm)
    along_cols = _gaussian_matrix(width, sigma_mm / cols_mm)
    return along_rows @ image @ along_cols.transpose(1, 2)


def _apply_tone(image: torch.Tensor, open_field: torch.Tensor, slope_shift: torch.Tensor) -> torch.Tensor:
    weight = open_field.to(image.dtype)
    count = weight.sum((1, 2)).clamp_min(1.0)
    mean = (image * weight).sum((1, 2)) / count
    var = (((image - mean[:, None, None]) ** 2) * weight).sum((1, 2)) / count
    z = (image - mean[:, None, None]) / var.sqrt().clamp_min(1e-6)[:, None, None]
    slope, shift = slope_shift[:, 0, None, None], slope_shift[:, 1, None, None]
    return torch.sigmoid(slope * z + shift)


def _generator(seed, generator, device: torch.device):
    if seed is not None and generator is not None:
        raise ValueError("give seed or generator, not both")
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        if generator.device.type != device.type:
            raise ValueError(f"generator is on {generator.device} but the simulation runs on {device}")
        return generator
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
    return torch.Generator(device=device).manual_seed(seed)


def _number(value, name: str, *, low: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise ValueError(f"{name} must be a finite number >= {low}, got {value!r}")
    return float(value)


def _cases(value, name: str, batch: int, device, *, low=None, high=None, open_low=False) -> torch.Tensor:
    """A per-case option as a (B,) float64 tensor on ``device``: a number, a 0-d tensor or a (B,)
    tensor; ValueError naming the option if it is not finite or out of [low, high] (low excluded with
    ``open_low``)."""
    if isinstance(value, torch.Tensor):
        if value.ndim not in (0, 1) or (value.ndim == 1 and value.shape[0] != batch):
            raise ValueError(f"{name} must be a number or a ({batch},) tensor, got shape {tuple(value.shape)}")
        values = value.detach().to(device=device, dtype=torch.float64).expand(batch)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        values = torch.full((batch,), float(value), dtype=torch.float64, device=device)
    else:
        raise TypeError(f"{name} must be a number or a ({batch},) tensor, got {type(value).__name__}")
    lowest, highest = float(values.min()), float(values.max())
    if not (math.isfinite(lowest) and math.isfinite(highest)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and (lowest < low or (open_low and lowest <= low)):
        relation = ">" if open_low else ">="
        raise ValueError(f"{name} must be {relation} {low:g}, got {lowest:g}")
    if high is not None and highest > high:
        raise ValueError(f"{name} must be <= {high:g}, got {highest:g}")
    return values


def _flags(value, name: str, batch: int, device) -> torch.Tensor:
    """A per-case switch as a (B,) bool tensor: a bool or a (B,) bool tensor."""
    if isinstance(value, bool):
        return torch.full((batch,), value, dtype=torch.bool, device=device)
    if isinstance(value, torch.Tensor) and value.dtype == torch.bool and value.shape in ((), (batch,)):
        return value.to(device).expand(batch)
    raise TypeError(f"{name} must be a bool or a ({batch},) bool tensor, got {value!r}")


def _collimation(collimation, batch: int, device) -> torch.Tensor:
    """(B, 4) float64 blocked fractions (top, bottom, left, right), each checked to lie in [0, 0.5)."""
    if isinstance(collimation, torch.Tensor):
        sides = collimation.detach().to(device=device, dtype=torch.float64)
    elif isinstance(collimation, (int, float)) and not isinstance(collimation, bool):
        sides = torch.full((4,), float(collimation), dtype=torch.float64, device=device)
    elif isinstance(collimation, (tuple, list)) and len(collimation) == 4:
        sides = torch.tensor([float(c) for c in collimation], dtype=torch.float64, device=device)
    else:
        raise ValueError(
            f"collimation must be a fraction, (top, bottom, left, right) fractions or a (B, 4) tensor, got {collimation!r}"
        )
    if sides.shape == (4,):
        sides = sides.expand(batch, 4)
    if sides.shape != (batch, 4):
        raise ValueError(f"collimation must have shape (4,) or ({batch}, 4), got {tuple(sides.shape)}")
    if not bool(torch.isfinite(sides).all()) or float(sides.min()) < 0 or float(sides.max()) >= 0.5:
        raise ValueError(f"collimation fractions must lie in [0, 0.5) of the detector, got {collimation!r}")
    return sides


def _tone(tone, batch: int, device) -> torch.Tensor | None:
    """(B, 2) float32 (slope, shift) of the tone curve, or None."""
    if tone is None:
        return None
    if isinstance(tone, torch.Tensor):
        values = tone.detach().to(device=device, dtype=torch.float32)
    elif isinstance(tone, (tuple, list)) and len(tone) == 2:
        values = torch.tensor([float(v) for v in tone], dtype=torch.float32, device=device)
    else:
        raise ValueError(f"tone must be None, (slope, shift) or a (B, 2) tensor, got {tone!r}")
    if values.shape == (2,):
        values = values.expand(batch, 2)
    if values.shape != (batch, 2):
        raise ValueError(f"tone must have shape (2,) or ({batch}, 2), got {tuple(values.shape)}")
    if not bool(torch.isfinite(values).all()) or float(values[:, 0].min()) <= 0:
        raise ValueError(f"tone must be finite with slope > 0, got {tone!r}")
    return values
