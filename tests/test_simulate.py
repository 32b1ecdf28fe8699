"""The radiograph simulator: physics against line integrals, detector effects, determinism, errors.

Small volumes and detectors (CPU, seconds). The real CT is read from ../shared/data/pelvis-ct/
relative to the project root when present (see its README). Tests with a `device` argument also run
on CUDA (`pytest -m cuda` on the GPU machine).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import warpdrr
from warpdrr.phantom.pelvis import hu_from_mu
from warpdrr.simulate import (
    CHANNELS,
    REALISM_LEVELS,
    collimation_mask,
    density_from_hu,
    expose,
    invert_image,
    material_channels,
    project_materials,
    sample_realism,
    simulate_xray,
    tables,
)
from warpdrr.simulate.materials import BONE_CLASS_HU, CHANNEL_MATERIALS, METAL_DENSITY, METAL_HU, extend_channels

ROOT = Path(__file__).resolve().parents[1]
CT = ROOT.parent / "shared" / "data" / "pelvis-ct" / "example_ct.nii.gz"

GEOMETRY = warpdrr.Geometry(sdd=1020.0, sid=800.0, height=24, width=20, pixel_size=8.0, step=2.0)
FLAT = warpdrr.Geometry(sdd=1020.0, sid=800.0, height=64, width=64, pixel_size=4.352)


def hu_volume(device="cpu") -> warpdrr.Volume:
    """A (20, 24, 22) grid of 4 mm voxels in air: a soft-tissue block cut by the superior and inferior
    faces (as a CT's scan range cuts the body) with a bone core, a fatty layer, a metal rod, and ramps
    of HU across every material threshold."""
    g = torch.Generator().manual_seed(3)
    hu = torch.full((20, 24, 22), -1000.0)
    hu[3:17, :, 3:19] = 40.0 + 20.0 * torch.randn((14, 24, 16), generator=g)
    hu[3:17, :, 3:6] = -90.0
    hu[6:14, 6:18, 8:14] = torch.linspace(60.0, 1600.0, 6)  # across the bone class and mineral ramps
    hu[9:11, 8:16, 15:17] = torch.linspace(2000.0, 3100.0, 8)[None, :, None]  # into metal
    values = torch.from_numpy(warpdrr.io.hu_to_mu(hu.numpy()))
    return warpdrr.Volume(values, (4.0, 4.0, 4.0), hu=hu).to(device)


def table_mu(energy_kev: float) -> dict:
    """Mass attenuation (cm^2/g) per material straight from the shipped file, at a bin centre."""
    with np.load(tables.TABLE_PATH) as data:
        index = int(np.argmin(np.abs(data["energies_kev"] - energy_kev)))
        assert data["energies_kev"][index] == energy_kev
        return {str(m): float(v) for m, v in zip(data["materials"], data["mu_rho"][:, index])}


def mu_volume(volume: warpdrr.Volume, energy_kev: float, channels=range(4)) -> warpdrr.Volume:
    """Linear attenuation (1/mm) at ``energy_kev`` of the simulator's materials, as a plain Volume:
    read from the file at a bin centre, else interpolated by the tables module."""
    if energy_kev % 1 == 0.5:
        mu = table_mu(energy_kev)
    else:
        names = ("soft_tissue", "cortical_bone", "titanium")
        rows = tables.mass_attenuation(names, "cpu", torch.tensor([energy_kev], dtype=torch.float64))
        mu = {name: float(row[0]) for name, row in zip(names, rows)}
    parts = material_channels(volume.hu)
    values = sum(parts[c] * mu[CHANNEL_MATERIALS[c]] / 10.0 for c in channels)
    return warpdrr.Volume(values.contiguous(), volume.spacing)


POSES = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [12.0, -8.0, 25.0, 6.0, -4.0, 10.0]])


# ---------------------------------------------------------------- materials


def test_channels_add_up_to_the_density_and_vary_continuously():
    hu = torch.linspace(-1100.0, 3200.0, 43001).reshape(1, 1, -1)
    parts = material_channels(hu)
    metal = ((hu - METAL_HU[0]) / (METAL_HU[1] - METAL_HU[0])).clamp(0, 1)
    torch.testing.assert_close(parts[:3].sum(0), density_from_hu(hu) * (1 - metal), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts[3], metal * METAL_DENSITY)
    assert float(parts.min()) >= 0
    # 0.1 HU apart: no channel jumps (the steepest ramp, the bone class over 40 HU, moves ~3 mg/cm^3).
    assert float((parts[..., 1:] - parts[..., :-1]).abs().max()) < 5e-3
    # Soft tissue below the bone class, none of it above; air is empty.
    assert float(parts[0, 0, 0, hu[0, 0] < BONE_CLASS_HU[0]].min()) >= 0
    assert float(parts[0, 0, 0, hu[0, 0] > BONE_CLASS_HU[1]].abs().max()) == 0
    assert float(parts[:, 0, 0, hu[0, 0] <= -1000].abs().max()) == 0


def test_density_follows_schneider_at_its_knots():
    hu = torch.tensor([-1000.0, -98.0, 14.0, 100.0, 1600.0, 3000.0])
    expected = torch.tensor([0.0, 0.93, 1.03, 1.1199, 1.9642, 2.8])
    torch.testing.assert_close(density_from_hu(hu), expected)


def test_table_records_its_sources_and_densities():
    meta = tables.meta()
    for key in ("spekpy", "xraydb", "numpy", "date", "compositions_percent_by_mass"):
        assert meta[key]
    assert meta["densities_g_cm3"]["titanium"] == METAL_DENSITY
    # Water at 70 keV: the 0.0192 /mm that load_ct assumes, to 1 %.
    water = tables.mass_attenuation(("water",), "cpu", torch.tensor([70.0], dtype=torch.float64))
    assert float(water[0, 0]) / 10 == pytest.approx(warpdrr.io.MU_WATER, rel=0.01)


def test_runtime_filtration_matches_spekpy():
    """Unfiltered spekpy table x Elam filter attenuation against spekpy's own filtered spectrum."""
    setting = tables.meta()["check_setting"]
    with np.load(tables.TABLE_PATH) as data:
        reference = data["check_spectrum"].astype(np.float64)
        energies = data["energies_kev"].astype(np.float64)
    t = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    weights = tables.spectrum_weights(t(setting["kvp"]), t(setting["al_mm"]), t(setting["cu_mm"]))[0].numpy()
    padded = np.zeros_like(energies)
    padded[: len(reference)] = reference
    expected = padded * energies / (padded * energies).sum()
    mean = lambda w: (w * energies).sum()  # noqa: E731
    assert mean(weights) == pytest.approx(mean(expected), abs=0.3)  # keV
    assert np.abs(weights - expected).sum() < 0.02


# ---------------------------------------------------------------- physics


def test_monoenergetic_image_is_the_line_integral_of_mu():
    volume = hu_volume()
    image = simulate_xray(volume, POSES, GEOMETRY, energy_kev=60.5)
    expected = warpdrr.render(mu_volume(volume, 60.5), POSES, GEOMETRY)
    assert float(expected.max()) > 3  # the rays cross bone and metal
    torch.testing.assert_close(image, expected, rtol=1e-4, atol=1e-5)


def test_bone_only_keeps_bone_class_and_metal():
    volume = hu_volume()
    image = simulate_xray(volume, POSES, GEOMETRY, energy_kev=60.5, soft_tissue=False)
    expected = warpdrr.render(mu_volume(volume, 60.5, channels=(1, 2, 3)), POSES, GEOMETRY)
    torch.testing.assert_close(image, expected, rtol=1e-4, atol=1e-5)
    whole = simulate_xray(volume, POSES, GEOMETRY, energy_kev=60.5)
    assert float((whole - image).min()) > -1e-5 and float((whole - image).max()) > 1.0


def test_monoenergetic_between_table_bins_interpolates():
    energies = torch.tensor([60.0], dtype=torch.float64)
    mu = tables.mass_attenuation(("soft_tissue", "cortical_bone"), "cpu", energies)[:, 0]
    low, high = table_mu(59.5), table_mu(60.5)
    for value, name in zip(mu.tolist(), ("soft_tissue", "cortical_bone")):
        assert high[name] < value < low[name]


def test_polychromatic_beam_hardens():
    """The effective attenuation per g/cm^2 of bone falls with thickness (the beam hardens); not so
    for a monoenergetic beam."""
    thickness = torch.zeros((2, 4, FLAT.height, FLAT.width))
    thickness[0, 2], thickness[1, 2] = 0.5, 10.0
    per_gram = lambda image: image.mean((1, 2)) / torch.tensor([0.5, 10.0])  # noqa: E731
    poly = per_gram(expose(thickness, FLAT, kvp=80.0))
    assert float(poly[1]) < 0.85 * float(poly[0])
    mono = per_gram(expose(thickness, FLAT, energy_kev=60.5))
    torch.testing.assert_close(mono[0], mono[1], rtol=1e-4, atol=0)
    assert float(mono[0]) == pytest.approx(table_mu(60.5)["cortical_bone"], rel=1e-4)
    # More filtration or a higher kVp: a harder beam, less attenuation per gram.
    harder = per_gram(expose(thickness, FLAT, kvp=80.0, al_mm=2.5, cu_mm=0.3))
    assert float(harder[0]) < float(poly[0])


def test_noise_variance_scales_as_one_over_photons():
    thickness = torch.zeros((4, 4, FLAT.height, FLAT.width))
    thickness[:, 0] = 5.0  # 5 g/cm^2 of soft tissue: transmission ~0.36 at 60.5 keV
    transmission = float(torch.exp(torch.tensor(-5.0 * table_mu(60.5)["soft_tissue"])))
    variances = {}
    for photons in (1e3, 1e4):
        image = expose(thickness, FLAT, energy_kev=60.5, photons=photons, seed=0)
        variances[photons] = float(image.var())
        # Poisson: var(-log(n / N)) ~ 1 / (N T).
        assert variances[photons] * photons * transmission == pytest.approx(1.0, rel=0.1)
    assert variances[1e3] / variances[1e4] == pytest.approx(10.0, rel=0.15)


def test_blur_correlates_noise_and_keeps_the_mean():
    thickness = torch.zeros((2, 4, FLAT.height, FLAT.width))
    thickness[:, 0] = 5.0
    sharp = expose(thickness, FLAT, energy_kev=60.5, photons=1e4, seed=1)
    blurred = expose(thickness, FLAT, energy_kev=60.5, photons=1e4, seed=1, blur_mm=2 * FLAT.pixel_size)
    assert float(blurred.var()) < 0.2 * float(sharp.var())
    assert float(blurred.mean()) == pytest.approx(float(sharp.mean()), abs=2e-3)


def _high_frequency_fraction(image: torch.Tensor, cutoff: float = 0.1) -> float:
    """Share of a Hann-windowed image's power above ``cutoff`` cycles per pixel."""
    h, w = image.shape[-2:]
    window = torch.hann_window(h, periodic=False)[:, None] * torch.hann_window(w, periodic=False)[None]
    centred = (image - image.mean()) * window
    power = torch.fft.fft2(centred).abs() ** 2
    fy = torch.fft.fftfreq(h)[:, None]
    fx = torch.fft.fftfreq(w)[None]
    high = (fy**2 + fx**2).sqrt() > cutoff
    return float(power[..., high].sum() / power.sum())


def test_scatter_adds_low_frequencies_only():
    g = torch.Generator().manual_seed(0)
    thickness = torch.zeros((1, 4, FLAT.height, FLAT.width))
    thickness[0, 0] = 2.0 + 8.0 * (torch.rand((FLAT.height, FLAT.width), generator=g) > 0.5)
    thickness[0, 2, 20:40, 10:50] = 1.5
    plain = expose(thickness, FLAT, energy_kev=60.5)
    spr = 0.8
    scattered = expose(thickness, FLAT, energy_kev=60.5, spr=spr, scatter_mm=40.0)
    # In transmitted signal: scatter = (total - primary), the image being relative to an open beam
    # that carries the same ratio of scatter.
    primary = torch.exp(-plain[0])
    scatter = torch.exp(-scattered[0]) * (1 + spr) - primary
    assert float(scatter.min()) > 0
    assert _high_frequency_fraction(primary) > 0.1
    assert _high_frequency_fraction(scatter) < 1e-5
    # Air stays near zero; contrast falls.
    air = expose(torch.zeros((1, 4, FLAT.height, FLAT.width)), FLAT, energy_kev=60.5, spr=spr)
    assert float(air.abs().max()) < 0.05
    assert float(scattered.std()) < float(plain.std())


def test_heel_effect_darkens_the_anode_side():
    air = torch.zeros((1, 4, FLAT.height, FLAT.width))
    image = expose(air, FLAT, kvp=80.0, heel="top")[0]
    profile = image.mean(1)
    assert float(profile[0]) > float(profile[-1]) + 0.05  # fewer photons at the anode side
    assert float(image.std(1).max()) < 1e-6  # constant across the anode-cathode axis
    assert float(image[FLAT.height // 2].abs().max()) < 0.02  # ~no heel on the central axis
    left = expose(air, FLAT, kvp=80.0, heel="left")[0]
    torch.testing.assert_close(left, image.T, rtol=1e-4, atol=1e-5)  # square detector
    with pytest.raises(ValueError, match="heel needs a tube spectrum"):
        expose(air, FLAT, energy_kev=60.5, heel="top")


def test_collimated_border_is_bright_and_masked():
    air = torch.zeros((2, 4, FLAT.height, FLAT.width))
    sides = torch.tensor([[0.25, 0.0, 0.0, 0.0], [0.0, 0.1, 0.2, 0.3]])
    image = expose(air, FLAT, kvp=80.0, collimation=sides)
    mask = collimation_mask(sides, FLAT, batch=2)
    assert mask.shape == (2, FLAT.height, FLAT.width)
    assert int((~mask[0]).sum()) == 16 * FLAT.width
    # Pixel centres inside the open rectangle: rows 0-57 (6.4 rows blocked at the bottom), columns 13-44.
    assert bool(mask[1, :58, 13:45].all()) and not bool(mask[1, 58:].any())
    assert not bool(mask[1, :, :13].any()) and not bool(mask[1, :, 45:].any())
    assert bool(torch.isfinite(image).all())
    assert float(image[~mask].min()) > 3.0 and float(image[mask].abs().max()) < 1e-5
    noisy = expose(air, FLAT, kvp=80.0, collimation=sides, photons=1e3, seed=0)
    assert bool(torch.isfinite(noisy).all()) and float(noisy[~mask].mean()) > 3.0


def test_tone_curve_gives_display_values_and_inversion_round_trips():
    volume = hu_volume()
    plain = simulate_xray(volume, POSES, GEOMETRY, photons=1e4, seed=5)
    inverted = simulate_xray(volume, POSES, GEOMETRY, photons=1e4, seed=5, invert=True)
    torch.testing.assert_close(invert_image(inverted, toned=False), plain)
    toned = simulate_xray(volume, POSES, GEOMETRY, photons=1e4, seed=5, tone=(2.0, 0.0))
    assert float(toned.min()) > 0 and float(toned.max()) < 1
    toned_inv = simulate_xray(volume, POSES, GEOMETRY, photons=1e4, seed=5, tone=(2.0, 0.0), invert=True)
    torch.testing.assert_close(invert_image(toned_inv, toned=True), toned)
    torch.testing.assert_close(invert_image(invert_image(toned, True), True), toned)
    # The curve is monotone in the line integral: it keeps the order of the pixels.
    order = plain[0].flatten().argsort()
    assert bool((toned[0].flatten()[order].diff() >= 0).all())
    # Per case: only the second image inverted.
    mixed = simulate_xray(volume, POSES, GEOMETRY, photons=1e4, seed=5, invert=torch.tensor([False, True]))
    torch.testing.assert_close(mixed[0], plain[0])
    torch.testing.assert_close(mixed[1], inverted[1])


def test_extension_shows_anatomy_beyond_the_cut_faces():
    volume = hu_volume()
    pose = POSES[:1]
    base = project_materials(volume, pose, GEOMETRY)
    extended = project_materials(volume, pose, GEOMETRY, extend_mm=(40.0, 0.0))
    # The central rays never reach the extension: unchanged, so the anatomy stayed in place.
    torch.testing.assert_close(extended[..., 8:16, :], base[..., 8:16, :], rtol=1e-4, atol=1e-5)
    # Beyond the superior face's shadow the extension adds tissue.
    assert float(base[0, 0, :2].sum()) == 0 and float(extended[0, 0, :2].sum()) > 1
    torch.testing.assert_close(extended[..., -4:, :], base[..., -4:, :], rtol=1e-4, atol=1e-5)
    cropped = project_materials(volume, pose, GEOMETRY, extend_mm=-12.0)
    assert float(cropped.sum()) < float(base.sum())
    channels, shift = extend_channels(material_channels(volume.hu), volume.spacing, (8.0, -4.0))
    assert channels.shape == (4, 20, 26, 22) and shift == -4.0
    torch.testing.assert_close(channels[:, :, 0], channels[:, :, 2])
    with pytest.raises(ValueError, match="nothing would be left"):
        project_materials(volume, pose, GEOMETRY, extend_mm=-50.0)
    with pytest.raises(ValueError, match="extend_mm must be"):
        project_materials(volume, pose, GEOMETRY, extend_mm="far")


# ---------------------------------------------------------------- determinism, realism levels


def test_same_seed_same_image_other_seed_other_noise():
    volume = hu_volume()
    options = dict(photons=3e3, blur_mm=4.0, spr=0.3)
    first = simulate_xray(volume, POSES, GEOMETRY, seed=7, **options)
    again = simulate_xray(volume, POSES, GEOMETRY, seed=7, **options)
    other = simulate_xray(volume, POSES, GEOMETRY, seed=8, **options)
    assert torch.equal(first, again)
    assert not torch.equal(first, other)
    assert float((first - other).abs().mean()) < 0.2  # only the noise differs
    generator = torch.Generator().manual_seed(7)
    assert torch.equal(simulate_xray(volume, POSES, GEOMETRY, generator=generator, **options), first)


def test_realism_levels_run_and_differ():
    volume = hu_volume()
    images = {name: simulate_xray(volume, POSES, GEOMETRY, seed=0, **opts) for name, opts in REALISM_LEVELS.items()}
    assert set(images) >= {"clean", "noisy", "full"}
    clean = warpdrr.render(mu_volume(volume, 70.0, channels=(1, 2, 3)), POSES, GEOMETRY)
    torch.testing.assert_close(images["clean"], clean, rtol=1e-4, atol=1e-5)
    assert float(images["noisy"].mean()) > float(images["clean"].mean())  # soft tissue added
    assert 0 < float(images["full"].min()) and float(images["full"].max()) < 1  # tone curve
    for image in images.values():
        assert image.shape == (2, GEOMETRY.height, GEOMETRY.width) and bool(torch.isfinite(image).all())


def test_sample_realism_is_seeded_and_simulates_a_batch():
    first = sample_realism(3, torch.Generator().manual_seed(4))
    again = sample_realism(3, torch.Generator().manual_seed(4))
    for key, value in first.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, again[key]), key
        else:
            assert value == again[key], key
    assert first["collimation"].shape == (3, 4) and first["tone"].shape == (3, 2)
    low, high = warpdrr.simulate.REALISM_RANGES["kvp"]
    assert bool(((first["kvp"] >= low) & (first["kvp"] <= high)).all())
    volume = hu_volume()
    poses = torch.zeros((3, 6))
    images = simulate_xray(volume, poses, GEOMETRY, seed=0, **first)
    assert images.shape == (3, GEOMETRY.height, GEOMETRY.width) and bool(torch.isfinite(images).all())
    fixed = sample_realism(2, torch.Generator().manual_seed(0), ranges={"invert_probability": 1.0})
    assert bool(fixed["invert"].all())
    with pytest.raises(ValueError, match="unknown realism ranges"):
        sample_realism(2, ranges={"photon": (1.0, 2.0)})


def test_expose_is_deterministic_per_device(device):
    g = torch.Generator().manual_seed(2)
    thickness = (torch.rand((2, 4, FLAT.height, FLAT.width), generator=g) * 3).to(device)
    options = sample_realism(2, torch.Generator().manual_seed(9))
    first = expose(thickness, FLAT, seed=11, **{k: v for k, v in options.items() if k != "extend_mm"})
    again = expose(thickness, FLAT, seed=11, **{k: v for k, v in options.items() if k != "extend_mm"})
    assert first.device.type == device and torch.equal(first, again)


@pytest.mark.cuda
def test_cuda_matches_cpu_without_noise():
    volume = hu_volume()
    options = dict(kvp=90.0, blur_mm=3.0, spr=0.4, collimation=0.1, tone=(1.0, 0.2))
    cpu = simulate_xray(volume, POSES, GEOMETRY, **options)
    cuda = simulate_xray(volume.to("cuda"), POSES.cuda(), GEOMETRY, **options)
    torch.testing.assert_close(cuda.cpu(), cpu, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- phantoms and the real CT


@pytest.mark.parametrize("soft_tissue", [False, True])
def test_phantom_carries_hu_of_its_attenuation(soft_tissue):
    volume = warpdrr.pelvis_phantom(0, shape=32, soft_tissue=soft_tissue)
    assert volume.hu is not None and volume.hu.shape == volume.shape
    air = volume.values == 0
    assert bool(air.any()) and bool((volume.hu[air] == -1000).all())
    np.testing.assert_allclose(warpdrr.io.hu_to_mu(volume.hu.numpy()), volume.values.numpy(), rtol=1e-5, atol=1e-7)
    image = simulate_xray(volume, POSES[:1], GEOMETRY, energy_kev=70.0)
    drr = warpdrr.render(volume, POSES[:1], GEOMETRY)
    # At 70 keV the materials' attenuation (Schneider densities and compositions) is the phantom's own
    # (hand-set per tissue) to within 10 %.
    assert float((image - drr).abs().max()) < 0.1 * float(drr.max())


@pytest.mark.skipif(not CT.exists(), reason=f"real CT not found at {CT.parent}")
def test_real_ct_simulates_at_every_level():
    whole = warpdrr.load_ct(CT, shape=40)
    # Until load_ct keeps HU (the io branch), invert its HU -> mu map (exact above -1000 HU).
    volume = warpdrr.Volume(whole.values, whole.spacing, hu=torch.from_numpy(hu_from_mu(whole.values.numpy())))
    geometry = warpdrr.Geometry().with_detector(32)
    pose = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    drr = warpdrr.render(volume, pose, geometry)
    images = {name: simulate_xray(volume, pose, geometry, seed=0, **opts) for name, opts in REALISM_LEVELS.items()}
    for image in images.values():
        assert bool(torch.isfinite(image).all())
    # The whole CT at 70 keV: near the DRR of the same CT (its mu is load_ct's 70 keV water scale).
    mono = simulate_xray(volume, pose, geometry, energy_kev=70.0)
    assert float((mono - drr).abs().mean()) < 0.05 * float(drr.mean())
    # Bone only: a part of the whole CT's line integral, at the same energy.
    assert float((images["clean"] - mono).max()) <= 1e-5
    assert float(images["clean"].mean()) < 0.5 * float(mono.mean())


# ---------------------------------------------------------------- bad input


def test_bad_input_gets_one_line_errors():
    volume = hu_volume()
    pose = POSES[:1]
    thickness = torch.zeros((1, 4, FLAT.height, FLAT.width))
    no_hu = warpdrr.Volume(volume.values, volume.spacing)
    cases = [
        (lambda: simulate_xray(no_hu, pose, GEOMETRY), ValueError, "volume.hu is None"),
        (lambda: expose(thickness, FLAT, photons=0.0), ValueError, "photons must be > 0"),
        (lambda: expose(thickness, FLAT, photons=-5.0), ValueError, "photons must be > 0"),
        (lambda: expose(thickness, FLAT, photons=torch.tensor([1e3, 1e4])), ValueError, "photons must be a number or a"),
        (lambda: expose(thickness, FLAT, kvp=200.0), ValueError, "kvp must be <= 150"),
        (lambda: expose(thickness, FLAT, kvp=20.0), ValueError, "kvp must be >= 40"),
        (lambda: expose(thickness, FLAT, kvp="W80"), TypeError, "kvp must be a number"),
        (lambda: expose(thickness, FLAT, energy_kev=500.0), ValueError, "outside the attenuation table"),
        (lambda: expose(thickness, FLAT, energy_kev=60.0, kvp=80.0), ValueError, "not both"),
        (lambda: expose(thickness, FLAT, heel="up"), ValueError, "unknown heel side"),
        (lambda: expose(thickness, FLAT, tone=(0.0, 1.0)), ValueError, "slope > 0"),
        (lambda: expose(thickness, FLAT, collimation=0.6), ValueError, r"\[0, 0.5\)"),
        (lambda: expose(thickness, FLAT, blur_mm=-1.0), ValueError, "blur_mm must be >= 0"),
        (lambda: expose(thickness, FLAT, soft_tissue=1), TypeError, "soft_tissue must be a bool"),
        (lambda: expose(thickness, FLAT, seed=1, generator=torch.Generator()), ValueError, "not both"),
        (lambda: expose(thickness[:, :3], FLAT), ValueError, "thickness must be a"),
        (lambda: expose(thickness, GEOMETRY), ValueError, "thickness must be a"),
        (lambda: simulate_xray(volume, torch.zeros(1, 5), GEOMETRY), ValueError, "shape"),
        (lambda: simulate_xray(volume.values, pose, GEOMETRY), TypeError, "warpdrr.Volume"),
    ]
    for call, error, message in cases:
        with pytest.raises(error, match=message) as info:
            call()
        assert "\n" not in str(info.value), message
