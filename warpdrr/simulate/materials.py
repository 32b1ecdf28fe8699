"""CT numbers -> material densities: the four channels the radiograph simulator integrates per ray.

Each voxel's HU gives a mass density (Schneider et al. 2000) and a split of that mass into materials
whose energy-dependent attenuation is tabulated (:mod:`warpdrr.simulate.tables`):

========  ================  ===========================================================
channel   composition       what it holds
========  ================  ===========================================================
0         soft tissue       voxels of the soft-tissue class (air, lung, fat, muscle, organs)
1         soft tissue       the marrow and organic part of bone-class voxels
2         cortical bone     the mineralised part of bone-class voxels
3         titanium          metal implants
========  ================  ===========================================================

"Bone only" (``soft_tissue=False`` in :func:`warpdrr.simulate_xray`) drops channel 0, so what is left
is the bone-class voxels whole (their marrow included) and metal, as a bone-segmented CT would be.
Every fraction and the density are continuous, piecewise-linear functions of HU (no hard threshold),
so voxels of nearly equal HU get nearly equal channels and the trilinear samples along a ray vary
smoothly.

Air (-1000 HU) has zero density here, not 1.2 mg/cm^3: 500 mm of air attenuates about 1 % at 70 keV,
which a flat-field-calibrated detector does not see, and zero keeps the air voxels empty for the ray
march's empty-space skipping.
"""

from __future__ import annotations

import math
import weakref

import torch

from ..bridge import tensor_version
from ..geometry import euler_to_matrix
from ..interpolate import piecewise_linear

__all__ = [
    "CHANNELS",
    "CHANNEL_MATERIALS",
    "DENSITY_KNOTS",
    "BONE_CLASS_HU",
    "MINERAL_KNOTS",
    "METAL_HU",
    "METAL_DENSITY",
    "density_from_hu",
    "material_channels",
    "extend_channels",
    "cut_faces",
    "cached_channels",
    "shift_pose",
]

CHANNELS = ("soft_tissue", "marrow", "bone_mineral", "metal")
# The tabulated material (warpdrr.simulate.tables.MATERIALS) whose mass attenuation each channel has.
CHANNEL_MATERIALS = ("soft_tissue", "soft_tissue", "cortical_bone", "titanium")

# HU -> mass density, g/cm^3: the piecewise-linear calibration of Schneider et al. 2000 (Phys Med Biol
# 45:459), as GATE tabulates it (Schneider2000DensitiesTable.txt), with two changes: air is 0 (see
# the module docstring) and the table's step from 1.120 g/cm^3 at 100 HU down to 1.076 at 101 HU (two
# fits meeting) is replaced by one straight line from 100 to 1600 HU, so that density is continuous
# in HU. Beyond 3000 HU it stays at 2.8 (there the metal fraction takes over).
DENSITY_KNOTS = (
    (-1000.0, 0.0),
    (-98.0, 0.93),
    (-97.0, 0.930486),
    (14.0, 1.03),
    (23.0, 1.031),
    (100.0, 1.1199),
    (1600.0, 1.9642),
    (3000.0, 2.8),
)

# Bone-class fraction ramps linearly from 0 to 1 over this HU range: Schneider et al.'s tissue table
# ends its soft tissues with connective tissue at 80 HU and starts its bone-marrow mixtures at 120 HU.
BONE_CLASS_HU = (80.0, 120.0)

# Mass fraction of cortical bone (ICRU 44 composition) in a bone-class voxel against HU: the calcium
# mass fraction of Schneider et al.'s bone-marrow mixtures (4.5 % at 120 HU ... 22.5 % at 1500 HU)
# divided by cortical bone's 22.5 %, constant outside the knots. Calcium (with phosphorus, which
# tracks it) is what makes bone's attenuation differ from soft tissue's at diagnostic energies.
MINERAL_KNOTS = (
    (120.0, 4.5 / 22.5),
    (200.0, 6.4 / 22.5),
    (300.0, 8.3 / 22.5),
    (400.0, 10.1 / 22.5),
    (500.0, 11.7 / 22.5),
    (600.0, 13.2 / 22.5),
    (700.0, 14.6 / 22.5),
    (800.0, 15.9 / 22.5),
    (900.0, 17.0 / 22.5),
    (1000.0, 18.1 / 22.5),
    (1100.0, 19.2 / 22.5),
    (1200.0, 20.1 / 22.5),
    (1300.0, 21.0 / 22.5),
    (1400.0, 21.9 / 22.5),
    (1500.0, 1.0),
)

# Metal fraction ramps linearly from 0 to 1 over this HU range (Schneider et al. / GATE: metal
# implants from 2300 HU; CT numbers saturate near 3071 on most scanners, so they cannot give the
# metal's density). Metal is titanium (the common implant alloy Ti-6Al-4V is ~90 % Ti) at its bulk
# density, 4.506 g/cm^3 (CRC Handbook, as xraydb.atomic_density gives it).
METAL_HU = (2300.0, 3000.0)
METAL_DENSITY = 4.506


def _ramp(x: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    return ((x - bounds[0]) / (bounds[1] - bounds[0])).clamp(0.0, 1.0)


def density_from_hu(hu: torch.Tensor) -> torch.Tensor:
    """Mass density, g/cm^3, of CT numbers ``hu`` (HU, any shape): :data:`DENSITY_KNOTS`, 0 at and
    below -1000 HU.

    >>> density_from_hu(torch.tensor([-1000.0, 0.0, 1600.0]))
    tensor([0.0000, 1.0211, 1.9642])
    """
    return piecewise_linear(hu, *zip(*DENSITY_KNOTS))


def material_channels(hu: torch.Tensor) -> torch.Tensor:
    """(4, D, H, W) float32 partial densities, g/cm^3, of :data:`CHANNELS` for a (D, H, W) HU grid.

    They add up to the voxel's density (:func:`density_from_hu`) outside metal; a metal voxel's share
    ``m`` (ramping over :data:`METAL_HU`) is titanium at :data:`METAL_DENSITY` and ``1 - m`` tissue.
    """
    if not isinstance(hu, torch.Tensor) or hu.ndim != 3 or hu.dtype != torch.float32:
        raise ValueError(f"hu must be a (D, H, W) float32 tensor, got {getattr(hu, 'shape', type(hu).__name__)}")
    with torch.no_grad():
        metal = _ramp(hu, METAL_HU)
        tissue = density_from_hu(hu) * (1.0 - metal)
        bone = _ramp(hu, BONE_CLASS_HU)
        mineral = piecewise_linear(hu, *zip(*MINERAL_KNOTS))
        out = torch.empty((4, *hu.shape), dtype=torch.float32, device=hu.device)
        out[0] = tissue * (1.0 - bone)
        out[1] = tissue * bone * (1.0 - mineral)
        out[2] = tissue * bone * mineral
        out[3] = metal * METAL_DENSITY
    return out


# One entry: (weak reference to the hu tensor, its version and address, extension key) -> channels.
_cache: dict = {}


def cached_channels(hu: torch.Tensor, spacing: tuple, extend_mm: tuple[float, float]):
    """:func:`material_channels` of ``hu`` extended by :func:`extend_channels`, cached while ``hu``
    is alive and unchanged (training renders the same CT again and again).

    Returns ``(channels, centre_shift_mm)``; both are read-only for the caller.
    """
    key = (*tensor_version(hu), tuple(spacing), extend_mm)
    entry = _cache.get("last")
    if entry is not None and entry[0]() is hu and entry[1] == key:
        return entry[2], entry[3]
    channels, shift = extend_channels(material_channels(hu), spacing, extend_mm)
    _cache["last"] = (weakref.ref(hu), key, channels, shift)
    return channels, shift


def cut_faces(channels: torch.Tensor) -> tuple[int, int]:
    """Rows (volume axis 1) of the CT's superior and inferior cut faces in (C, D, H, W) ``channels``:
    the outermost rows holding at least half the median mass of the rows that hold any. A CT resampled
    into a cube (:func:`warpdrr.load_ct`) has empty rows beyond its scanned range, and its last
    scanned row may be partly air from the resampling; a phantom's body fills every row."""
    mass = channels.sum((0, 1, 3))
    filled = mass > 0
    if not bool(filled.any()):
        raise ValueError("the volume holds no material (all air): nothing to extend")
    solid = (mass >= 0.5 * mass[filled].median()).nonzero().flatten()
    return int(solid[0]), int(solid[-1])


def extend_channels(channels: torch.Tensor, spacing: tuple, extend_mm) -> tuple[torch.Tensor, float]:
    """Let the X-ray see past the CT's superior and inferior cut faces, or less of the CT.

    ``extend_mm`` is one number for both faces or a pair (superior, inferior), mm, along volume axis 1
    (row 0 is superior, see :class:`warpdrr.Volume`); rounded to whole voxels. A positive value
    replicates the face's slice (:func:`cut_faces`) over that many mm beyond it, into the grid's empty
    rows and, where they do not reach, into rows added to the grid: a real radiograph shows the
    patient beyond the scanned range, so a target is not cut off where the CT, and a DRR of it, ends.
    A negative value crops: the rows within that many mm inside the face, and all beyond it, become
    empty.

    Returns the (C, D, H', W) channels and the shift, mm along volume +y, of the new grid's centre from
    the old one's (non-zero when rows were added unevenly); a pose of the old volume becomes one of
    the new grid by :func:`shift_pose`.
    """
    superior, inferior = _pair(extend_mm)
    s1 = float(spacing[1])
    n_sup, n_inf = int(round(superior / s1)), int(round(inferior / s1))
    if n_sup == 0 and n_inf == 0:
        return channels, 0.0
    rows = channels.shape[2]
    first, last = cut_faces(channels)
    if (first - min(n_sup, 0)) > (last + min(n_inf, 0)):
        raise ValueError(
            f"extend_mm={extend_mm!r} crops the {(last - first + 1) * s1:.1f} mm between the CT's cut faces: "
            "nothing would be left"
        )
    pad_sup, pad_inf = max(n_sup - first, 0), max(n_inf - (rows - 1 - last), 0)
    out = torch.nn.functional.pad(channels, (0, 0, pad_sup, pad_inf))
    first, last = first + pad_sup, last + pad_sup
    if n_sup > 0:
        out[:, :, first - n_sup:first] = out[:, :, first:first + 1]
    elif n_sup < 0:
        out[:, :, :first - n_sup] = 0.0
    if n_inf > 0:
        out[:, :, last + 1:last + 1 + n_inf] = out[:, :, last:last + 1]
    elif n_inf < 0:
        out[:, :, last + 1 + n_inf:] = 0.0
    return out.contiguous(), (pad_inf - pad_sup) / 2 * s1


def _pair(extend_mm) -> tuple[float, float]:
    if isinstance(extend_mm, (int, float)):
        values = (extend_mm, extend_mm)
    elif isinstance(extend_mm, (tuple, list)):
        values = tuple(extend_mm)
    else:
        values = ()
    if isinstance(extend_mm, bool) or len(values) != 2 or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise ValueError(f"extend_mm must be a finite number of mm or a (superior, inferior) pair, got {extend_mm!r}")
    return float(values[0]), float(values[1])


def shift_pose(pose: torch.Tensor, shift_mm: float) -> torch.Tensor:
    """The pose of a grid whose centre sits ``shift_mm`` along volume +y from the posed one's: the
    same rotation, translation ``t + R @ (0, shift_mm, 0)`` (so every voxel lands where it did)."""
    if shift_mm == 0.0:
        return pose
    rotation = euler_to_matrix(pose[:, :3])
    return torch.cat([pose[:, :3], pose[:, 3:] + rotation[:, :, 1] * shift_mm], dim=1)
