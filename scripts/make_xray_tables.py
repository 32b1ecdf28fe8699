"""Write ``warpdrr/simulate/xray_tables.npz``: the physics tables the radiograph simulator reads.

Run once, with spekpy and xraydb installed (they are needed here only; the package reads the table):

    pip install spekpy xraydb
    python scripts/make_xray_tables.py [--out warpdrr/simulate/xray_tables.npz] [--overwrite]

What it tabulates, all on one energy grid of 1 keV bins centred at 1.5, 2.5, ..., 149.5 keV:

* ``spectra``: tungsten-anode tube spectra from spekpy (Poludniowski et al. 2021, Phys Med Biol
  66:035003; its default "casim" physics model), photons per cm^2 per mAs per keV at 1 m on the central
  axis, anode angle 12 deg, no added filtration (the simulator applies filtration itself with the
  ``aluminium`` / ``copper`` attenuation below), one row per kVp from 40 to 150 kV in 1 kV steps.
* ``heel``: the heel effect, spekpy's energy fluence (photons times keV) at off-axis angles along the
  anode-cathode axis (negative: towards the anode) at the same 1 m from the focal spot, divided by
  the central axis's, behind 2.5 mm Al (spekpy's oblique path through the filter included), kVp 40 to
  150 in 10 kV steps.
* ``mu_rho``: mass attenuation coefficients, cm^2/g, total with coherent scattering, from xraydb's
  Elam tables (Elam, Ravel and Sieber 2002, Radiat Phys Chem 63:121), of the materials in
  :data:`COMPOSITIONS` (mass fractions; compounds as the mass-weighted sum of their elements).
* ``check_*``: spekpy's own filtered spectrum for one setting, which ``tests/test_simulate.py`` compares
  with the simulator's filtration (the unfiltered table times Elam attenuation of the filter).

The file records spekpy's, xraydb's and numpy's versions, the date and the settings in ``meta`` (JSON).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from warpdrr.outputs import atomic_write  # noqa: E402

ENERGY_STEP_KEV = 1.0
KVP = np.arange(40, 151, 1, dtype=np.float64)
HEEL_KVP = np.arange(40, 151, 10, dtype=np.float64)
HEEL_ANGLES_DEG = np.arange(-11.0, 15.01, 0.5)
HEEL_FILTER_AL_MM = 2.5
ANODE_ANGLE_DEG = 12.0
CHECK_SETTING = {"kvp": 80.0, "al_mm": 3.0, "cu_mm": 0.1}

# Mass fractions in percent. "soft_tissue" and "cortical_bone" are the end members of Schneider et al.
# 2000 (Phys Med Biol 45:459, table of tissue compositions, as GATE ships it in
# Schneider2000MaterialsTable.txt): "SoftTissus" (the 19-120 HU bin's soft tissue) and "Marrow_Bone15"
# (1500 HU and above; ICRU Report 44 cortical bone). Metals and filters are the pure elements.
COMPOSITIONS = {
    "soft_tissue": {"H": 10.3, "C": 13.4, "N": 3.0, "O": 72.3, "Na": 0.2, "P": 0.2, "S": 0.2, "Cl": 0.2, "K": 0.2},
    "cortical_bone": {"H": 3.4, "C": 15.5, "N": 4.2, "O": 43.5, "Na": 0.1, "Mg": 0.2, "P": 10.3, "S": 0.3, "Ca": 22.5},
    "titanium": {"Ti": 100.0},
    "aluminium": {"Al": 100.0},
    "copper": {"Cu": 100.0},
    "lead": {"Pb": 100.0},
    "water": {"H": 11.19, "O": 88.81},
}
# Densities of the pure elements, g/cm^3, from xraydb.atomic_density (CRC Handbook values).
ELEMENT_DENSITIES = {"titanium": "Ti", "aluminium": "Al", "copper": "Cu", "lead": "Pb"}


def mass_attenuation(composition: dict, energies_kev: np.ndarray) -> np.ndarray:
    import xraydb

    total = sum(composition.values())
    mu = np.zeros_like(energies_kev)
    for element, percent in composition.items():
        mu += percent / total * xraydb.mu_elam(element, energies_kev * 1000.0, kind="total")
    return mu


def spectrum(kvp: float, x_cm: float = 0.0, z_cm: float = 100.0, al_mm: float = 0.0, cu_mm: float = 0.0):
    import spekpy

    spek = spekpy.Spek(kvp=float(kvp), th=ANODE_ANGLE_DEG, dk=ENERGY_STEP_KEV, x=x_cm, y=0.0, z=z_cm)
    if al_mm > 0:
        spek.filter("Al", al_mm)
    if cu_mm > 0:
        spek.filter("Cu", cu_mm)
    energies, fluence = spek.get_spectrum()
    return np.asarray(energies, dtype=np.float64), np.asarray(fluence, dtype=np.float64)


def build() -> dict:
    import spekpy
    import xraydb

    energies, _ = spectrum(KVP[-1])
    spectra = np.zeros((len(KVP), len(energies)))
    for row, kvp in enumerate(KVP):
        e, f = spectrum(kvp)
        if not np.allclose(e, energies[: len(e)]):
            raise RuntimeError(f"spekpy's energy bins at {kvp} kV are not a prefix of the 150 kV grid")
        spectra[row, : len(e)] = f
    heel = np.zeros((len(HEEL_KVP), len(HEEL_ANGLES_DEG)))
    for row, kvp in enumerate(HEEL_KVP):
        e, centre = spectrum(kvp, al_mm=HEEL_FILTER_AL_MM)
        central = (centre * e).sum()
        for col, angle in enumerate(np.radians(HEEL_ANGLES_DEG)):
            # spekpy's x is along the anode-cathode axis, negative towards the anode; same 1 m range.
            e, f = spectrum(kvp, x_cm=100.0 * np.sin(angle), z_cm=100.0 * np.cos(angle), al_mm=HEEL_FILTER_AL_MM)
            heel[row, col] = (f * e).sum() / central
    names = list(COMPOSITIONS)
    mu_rho = np.stack([mass_attenuation(COMPOSITIONS[n], energies) for n in names])
    densities = {n: float(xraydb.atomic_density(s)) for n, s in ELEMENT_DENSITIES.items()}
    _, check = spectrum(CHECK_SETTING["kvp"], al_mm=CHECK_SETTING["al_mm"], cu_mm=CHECK_SETTING["cu_mm"])
    meta = {
        "spekpy": spekpy.__version__ if hasattr(spekpy, "__version__") else _version("spekpy"),
        "xraydb": xraydb.__version__,
        "xraydb_data": str(xraydb.get_xraydb().get_version()).split(",")[0],
        "numpy": np.__version__,
        "date": datetime.date.today().isoformat(),
        "command": "python scripts/make_xray_tables.py",
        "anode_angle_deg": ANODE_ANGLE_DEG,
        "target": "W",
        "spectra_units": "photons / (cm^2 mAs keV) at 100 cm, no added filtration",
        "heel_filter_al_mm": HEEL_FILTER_AL_MM,
        "mu_rho_units": "cm^2/g, total (with coherent), Elam et al. 2002 via xraydb.mu_elam",
        "compositions_percent_by_mass": COMPOSITIONS,
        "densities_g_cm3": densities,
        "check_setting": CHECK_SETTING,
    }
    return {
        "energies_kev": energies.astype(np.float32),
        "kvp": KVP.astype(np.float32),
        "spectra": spectra.astype(np.float32),
        "heel_kvp": HEEL_KVP.astype(np.float32),
        "heel_angles_deg": HEEL_ANGLES_DEG.astype(np.float32),
        "heel": heel.astype(np.float32),
        "materials": np.array(names),
        "mu_rho": mu_rho.astype(np.float32),
        "check_spectrum": check.astype(np.float32),
        "meta": np.array(json.dumps(meta, sort_keys=True)),
    }


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "warpdrr" / "simulate" / "xray_tables.npz"))
    parser.add_argument("--overwrite", action="store_true", help="replace an existing table")
    args = parser.parse_args(argv)
    # The shipped table lives inside the package, which check_output refuses by design (it guards
    # user outputs); this script is the one writer of that file, so it checks the suffix itself.
    out = Path(args.out)
    if out.suffix != ".npz":
        raise SystemExit(f"--out {str(out)!r} must end in .npz")
    if out.exists() and not args.overwrite:
        raise SystemExit(f"--out {str(out)!r} exists: pass --overwrite to replace it")
    tables = build()
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: given a name, numpy would append ".npz" to it
            np.savez_compressed(f, **tables)

    atomic_write(out, write, overwrite=True)
    size = out.stat().st_size
    print(f"wrote {out} ({size / 1024:.1f} KiB): {len(tables['kvp'])} spectra x {len(tables['energies_kev'])} "
          f"energies, {len(tables['materials'])} materials, heel {tables['heel'].shape}")


if __name__ == "__main__":
    main()
