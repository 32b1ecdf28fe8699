"""The shipped physics tables (``xray_tables.npz``) and what the simulator computes from them.

``scripts/make_xray_tables.py`` writes the file from spekpy and xraydb (neither is needed at run time;
its docstring says what each array holds and cites the sources; ``meta()`` gives their versions):

* tube spectra of a tungsten anode (spekpy, Poludniowski et al. 2021, Phys Med Biol 66:035003), 40 to
  150 kV in 1 kV steps, 12 deg anode, no added filtration, on 1 keV bins centred at 1.5 ... 149.5 keV;
* the heel effect: energy fluence against the angle along the anode-cathode axis (spekpy);
* mass attenuation coefficients, cm^2/g, of :data:`MATERIALS` (xraydb's Elam tables, Elam, Ravel and
  Sieber 2002, Radiat Phys Chem 63:121; compositions of Schneider et al. 2000 for tissue).

Filtration is applied here, as spekpy applies it: the spectrum times ``exp(-mu_Al t_Al - mu_Cu t_Cu)``.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "TABLE_PATH",
    "MATERIALS",
    "density",
    "KVP_RANGE",
    "energies_kev",
    "meta",
    "mass_attenuation",
    "spectrum_weights",
    "monoenergetic",
    "heel_factor",
]

TABLE_PATH = Path(__file__).with_name("xray_tables.npz")

# Materials tabulated, in the table's order.
MATERIALS = ("soft_tissue", "cortical_bone", "titanium", "aluminium", "copper", "lead", "water")

KVP_RANGE = (40.0, 150.0)


@functools.lru_cache(maxsize=1)
def _tables() -> dict:
    """The table's arrays, read once."""
    if not TABLE_PATH.exists():
        raise FileNotFoundError(
            f"the simulator's physics table {TABLE_PATH} is missing: run scripts/make_xray_tables.py"
        )
    with np.load(TABLE_PATH, allow_pickle=False) as data:
        tables = {name: data[name] for name in data.files}
    names = tuple(str(n) for n in tables["materials"])
    if names != MATERIALS:
        raise ValueError(f"{TABLE_PATH} holds materials {names}, the simulator expects {MATERIALS}")
    return tables


@functools.lru_cache(maxsize=16)
def _device_tables(device: torch.device) -> dict:
    """The arrays the simulator computes with, as float64 tensors on ``device`` (small: ~100 KB)."""
    t = _tables()
    return {
        name: torch.as_tensor(t[name], dtype=torch.float64, device=device)
        for name in ("energies_kev", "kvp", "spectra", "heel_kvp", "heel_angles_deg", "heel", "mu_rho")
    }


def energies_kev() -> np.ndarray:
    """(E,) centres of the table's 1 keV energy bins, keV."""
    return _tables()["energies_kev"].astype(np.float64)


def meta() -> dict:
    """How the table was made: source versions, date, settings, compositions (JSON in the file)."""
    return json.loads(str(_tables()["meta"]))


def density(material: str) -> float:
    """Bulk density, g/cm^3, of a metal of the table ("aluminium", "copper", "lead", "titanium"): the
    CRC Handbook value as xraydb.atomic_density gives it, recorded in the table's meta."""
    densities = meta()["densities_g_cm3"]
    if material not in densities:
        raise ValueError(f"no density tabulated for {material!r}: choose one of {sorted(densities)}")
    return float(densities[material])


def mass_attenuation(materials, device, energies: torch.Tensor | None = None) -> torch.Tensor:
    """(M, E) float64 mass attenuation coefficients, cm^2/g, of ``materials`` (names from
    :data:`MATERIALS`) at the table's energies, or at ``energies`` (keV, float64 tensor) by
    log-log interpolation between the 1 keV bins (exact on the bins; within a bin this is accurate to
    a fraction of a percent for these materials above 10 keV, away from absorption edges)."""
    t = _device_tables(torch.device(device))
    rows = t["mu_rho"][[MATERIALS.index(m) for m in materials]]
    if energies is None:
        return rows
    grid = t["energies_kev"]
    index = torch.searchsorted(grid, energies).clamp(1, len(grid) - 1)
    lo, hi = grid[index - 1], grid[index]
    frac = ((energies.log() - lo.log()) / (hi.log() - lo.log())).clamp(0.0, 1.0)
    log_rows = rows.log()
    return (log_rows[:, index - 1] * (1 - frac) + log_rows[:, index] * frac).exp()


def spectrum_weights(kvp: torch.Tensor, al_mm: torch.Tensor, cu_mm: torch.Tensor) -> torch.Tensor:
    """(B, E) float64 detector-signal weights of the table's energy bins, summing to 1 per row.

    ``kvp``, ``al_mm``, ``cu_mm``: (B,) float64 tensors on one device, tube potential in kV (within
    :data:`KVP_RANGE`; linear between the 1 kV rows of the table) and added filtration in mm of
    aluminium and copper. Weight = fluence (spekpy) * filter transmission (Elam) * E: an ideal
    energy-integrating detector, whose signal is the absorbed energy, so each photon counts by its
    energy.
    """
    t = _device_tables(kvp.device)
    position = kvp - t["kvp"][0]  # rows are 1 kV apart
    row = position.floor().long().clamp(0, len(t["kvp"]) - 2)
    frac = (position - row).unsqueeze(1)
    fluence = t["spectra"][row] * (1 - frac) + t["spectra"][row + 1] * frac
    mu = mass_attenuation(("aluminium", "copper"), kvp.device)
    # mm -> cm (cm^2/g * g/cm^3 * cm).
    optical = (mu[0] * density("aluminium")) * (al_mm[:, None] / 10) + (mu[1] * density("copper")) * (
        cu_mm[:, None] / 10
    )
    weights = fluence * torch.exp(-optical) * t["energies_kev"]
    return weights / weights.sum(1, keepdim=True)


def monoenergetic(energy_kev: float, device) -> torch.Tensor:
    """(1,) float64 tensor of ``energy_kev`` after checking it lies within the table's energies."""
    grid = energies_kev()
    if not (isinstance(energy_kev, (int, float)) and not isinstance(energy_kev, bool) and math.isfinite(energy_kev)):
        raise ValueError(f"energy_kev must be a number of keV, got {energy_kev!r}")
    if not grid[0] <= energy_kev <= grid[-1]:
        raise ValueError(f"energy_kev={energy_kev} is outside the attenuation table ({grid[0]}-{grid[-1]} keV)")
    return torch.tensor([float(energy_kev)], dtype=torch.float64, device=device)


def heel_factor(kvp: torch.Tensor, angles_deg: torch.Tensor) -> torch.Tensor:
    """Heel effect: (B, N) float64 energy fluence at ``angles_deg`` (N,) along the anode-cathode axis
    (negative towards the anode) relative to the central axis, for (B,) ``kvp``; bilinear in the table
    (10 kV x 0.5 deg steps, 2.5 mm Al). ValueError for an angle outside the table."""
    t = _device_tables(kvp.device)
    angles, kvps, heel = t["heel_angles_deg"], t["heel_kvp"], t["heel"]
    low, high = float(angles[0]), float(angles[-1])
    if float(angles_deg.min()) < low or float(angles_deg.max()) > high:
        raise ValueError(
            f"the heel effect is tabulated from {low} to {high} deg off the central axis along the anode-cathode "
            f"axis; this detector reaches {float(angles_deg.min()):.1f} to {float(angles_deg.max()):.1f} deg"
        )
    a = ((angles_deg - angles[0]) / (angles[1] - angles[0])).clamp(0, len(angles) - 1)
    a0 = a.floor().long().clamp(0, len(angles) - 2)
    fa = a - a0
    k = ((kvp - kvps[0]) / (kvps[1] - kvps[0])).clamp(0, len(kvps) - 1)
    k0 = k.floor().long().clamp(0, len(kvps) - 2)
    fk = (k - k0)[:, None]
    along = heel[:, a0] * (1 - fa) + heel[:, a0 + 1] * fa  # (K, N)
    return along[k0] * (1 - fk) + along[k0 + 1] * fk
