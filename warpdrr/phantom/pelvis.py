"""A procedural pelvis cohort: ``pelvis_phantom(subject)`` -> :class:`warpdrr.Volume`.

Each subject is a deterministic draw of anatomical parameters (:func:`pelvis_parameters`) turned into
signed-distance bones (:mod:`warpdrr.phantom.sdf`) and then into attenuation per mm: a cortical shell
of dense bone over trabecular bone with a smooth random texture, optionally inside a soft-tissue body.

Modelling frame (mm): ``x`` towards the patient's left, ``y`` inferior, ``z`` posterior, origin midway
between the two hip (femoral head) centres. The grid is a cube of side :data:`FIELD_MM` whose centre
sits at :data:`GRID_CENTRE` of that frame, stored as :class:`warpdrr.Volume` documents (axis 0 = z,
axis 1 = y, axis 2 = x), so the identity pose renders an AP radiograph with the head at row 0 and the
patient's right on the image's left. Per-side structures are modelled on the lateral coordinate
``u = |x|`` with their own (slightly different) parameters, which gives the left-right asymmetry.

The mean subject's bone pelvis is about 210 mm across the iliac crests (a small adult scaled so that it
fills the paper's 218 mm field of view at the isocentre, 128 x 2.176 mm / magnification 1.275).
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import torch

from ..geometry import Volume
from ..interpolate import piecewise_linear
from ..io.ct import MU_WATER
from . import sdf

__all__ = [
    "pelvis_phantom",
    "pelvis_parameters",
    "PARAMETER_RANGES",
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    "FIELD_MM",
    "GRID_CENTRE",
    "hu_from_mu",
]

TRAIN_SUBJECTS = range(0, 20)  # the paper's 20 training CTs
TEST_SUBJECTS = range(20, 25)  # its 5 held-out CTs

FIELD_MM = 256.0  # side of the cubic grid, mm: spacing is FIELD_MM / shape
GRID_CENTRE = (0.0, -18.0, 12.0)  # (x, y, z) of the grid centre in the modelling frame, mm

# Attenuation per mm at ~70 keV for the mean subject (HU in brackets via mu = 0.0192 (1 + HU/1000)).
MU_CORTICAL = 0.050  # ~1600 HU
MU_TRABECULAR = 0.025  # ~300 HU, marrow included
MU_MARROW = 0.021  # femoral medullary canal, ~100 HU (fatty-red marrow mixture in a bone mask)
MU_MUSCLE = 0.0200  # ~40 HU
MU_FAT = 0.0175  # ~-90 HU

# Uniform ranges of the subject parameters: (low, high). "asym_*" are per-side deviations (left gets
# +value, right -value), drawn independently of the shared parameters.
PARAMETER_RANGES = {
    "size": (0.94, 1.06),  # overall scale factor (all lengths)
    "width": (0.95, 1.05),  # extra scale of left-right lengths (pelvic width)
    "height": (0.95, 1.05),  # extra scale of superior-inferior lengths (pelvic height)
    "flare": (-0.06, 0.06),  # iliac flare: fractional change of the wings' half-width at the crest
    "sacral_tilt": (-8.0, 8.0),  # deg about the left-right axis through S1, + tips the top posteriorly
    "head_dx": (-4.0, 4.0),  # mm, femoral heads (hip centres) moved laterally (+) or medially
    "head_dy": (-4.0, 4.0),  # mm, hip centres moved inferiorly (+) or superiorly
    "head_radius": (0.92, 1.08),  # femoral head radius factor (mean 19 mm)
    "neck_shaft": (122.0, 138.0),  # femoral neck-shaft angle, deg
    "anteversion": (5.0, 20.0),  # femoral neck anteversion, deg
    "abduction": (-3.0, 6.0),  # deg, both femora swung laterally (+) about the hip centre
    "flexion": (-5.0, 5.0),  # deg, both femora swung anteriorly (+) about the hip centre
    "density": (0.85, 1.15),  # bone attenuation factor (cortical and trabecular)
    "asym_width": (-0.02, 0.02),  # per-side fraction of half-width
    "asym_flare": (-0.03, 0.03),  # per-side flare
    "asym_head_dy": (-2.0, 2.0),  # mm, per-side hip centre height
    "asym_abduction": (-2.5, 2.5),  # deg, per-side femoral abduction
}

# The mean subject's geometry, mm, in the modelling frame (u = |x| lateral, y inferior, z posterior).
HIP_U = 70.0  # hip centre distance from the midline
HEAD_R = 19.0
# Iliac wing: a bowl whose horizontal section at height y is an ellipse of half-axes A(y) (lateral),
# B(y) (antero-posterior) around (u, z) = (0, WING_Z).
WING_Y = [-90.0, -78.0, -62.0, -45.0, -30.0, -15.0, -2.0]
WING_A = [90.0, 95.0, 100.0, 98.0, 92.0, 82.0, 73.0]
WING_B = [72.0, 71.0, 68.0, 62.0, 55.0, 47.0, 42.0]
WING_Z = 6.0
# Crest height (y) against the bowl's parametric angle t (deg, 0 = lateral, + posterior).
CREST_T = [-40.0, -32.0, -20.0, 0.0, 25.0, 45.0, 70.0]
CREST_Y = [-30.0, -50.0, -66.0, -78.0, -80.0, -74.0, -62.0]
# Posterior border angle against height: PSIS above, greater sciatic notch below.
POST_Y = [-90.0, -55.0, -40.0, -25.0, -10.0, 0.0]
POST_T = [68.0, 68.0, 62.0, 44.0, 30.0, 26.0]
ANT_T = -40.0  # anterior border (ASIS - AIIS line), deg
# Sacrum: S1 endplate centre (x, y, z), the angle of its centre line behind the inferior vertical at S1
# (deg; the S1 endplate's slope to the horizontal is 90 minus it), radius of curvature and length, mm.
S1_CENTRE = (0.0, -50.0, 36.0)
SACRUM_SLOPE = 50.0
SACRUM_R = 128.0
SACRUM_LEN = 78.0
L5_TILT = 35.0  # deg, L5's axis off the vertical (its top leans anteriorly)

_CACHE: "OrderedDict[tuple, np.ndarray]" = OrderedDict()
_CACHE_SIZE = 32


def pelvis_parameters(subject: int) -> dict:
    """The anatomical parameters of ``subject`` (deterministic), drawn uniformly from
    :data:`PARAMETER_RANGES`. Keys and units are those of :data:`PARAMETER_RANGES`."""
    subject = _check_subject(subject)
    # SeedSequence of (subject, constant): a stable, independent stream per subject on every platform.
    rng = np.random.default_rng(np.random.SeedSequence([subject, 0x9E1715]))
    return {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in PARAMETER_RANGES.items()}


def _check_subject(subject) -> int:
    if isinstance(subject, bool) or not isinstance(subject, (int, np.integer)) or subject < 0:
        raise ValueError(
            f"subject must be a non-negative integer id (0-19 train, 20-24 test), got {subject!r}"
        )
    return int(subject)


def pelvis_phantom(subject: int, shape: int = 128, *, soft_tissue: bool = False) -> Volume:
    """The procedural pelvis of ``subject`` as a (shape, shape, shape) :class:`warpdrr.Volume`.

    Args:
        subject: non-negative integer id; the same id always gives the same volume. By convention
            :data:`TRAIN_SUBJECTS` (0-19) train and :data:`TEST_SUBJECTS` (20-24) test, as the paper's
            20 + 5 CTs; any larger id is a further subject.
        shape: voxels per side; the cube is always :data:`FIELD_MM` = 256 mm wide, so the spacing is
            256 / shape mm (2 mm at 128).
        soft_tissue: False (default) gives bone only, in air (-1000 HU), like the paper's
            bone-segmented volumes (CT * (seg > 0)); True wraps the bones in a soft-tissue body (muscle 0.020 /mm under a
            15 mm fat layer 0.0175 /mm, an elliptic cylinder 244 x 184 mm, cut by the grid at top and
            bottom as a cropped CT would be).

    Anatomy: L5 (body, arch, transverse and spinous processes); sacrum with alae, sacral tilt and
    four pairs of foramina; iliac wings (flared bowl with a thick crest, ASIS and sciatic notch);
    acetabula; superior and inferior pubic rami, pubic symphysis, ischia, obturator foramina; femoral
    heads, necks, greater and lesser trochanters and shafts with a medullary canal. Bone attenuation:
    cortical shell 0.050 /mm (1.5 mm thick on the pelvis, up to 5 mm on the femoral shafts) over
    trabecular bone 0.025 /mm with a +-10 % smooth texture; both times the subject's ``density``.

    Variation across subjects (uniform; see :data:`PARAMETER_RANGES` and :func:`pelvis_parameters`):
    overall size x0.94-1.06; pelvic width and height x0.95-1.05; iliac flare +-6 % of the crest's
    half-width; sacral tilt +-8 deg; hip centres +-4 mm laterally and vertically; femoral head radius
    x0.92-1.08 (mean 19 mm); neck-shaft angle 122-138 deg; anteversion 5-20 deg; femoral abduction
    -3..6 deg and flexion +-5 deg; bone density x0.85-1.15. Left and right differ by up to 2 % in
    half-width, 3 % in flare, 2 mm in hip height and 2.5 deg in femoral abduction, plus an independent
    trabecular texture: realistic, yet no subject is mirror-symmetric.

    ``Volume.hu`` holds the CT numbers of the same attenuation (:func:`hu_from_mu`), so the
    radiograph simulator (:func:`warpdrr.simulate_xray`) can split the phantom into materials.

    Generation takes about a second at 128^3 on one CPU core; the last 32 volumes are cached in
    memory (each call returns a fresh copy, so editing a volume never changes the cache).
    """
    subject = _check_subject(subject)
    if isinstance(shape, bool) or not isinstance(shape, (int, np.integer)) or shape < 8:
        raise ValueError(f"shape must be an integer number of voxels per side >= 8, got {shape!r}")
    key = (subject, int(shape), bool(soft_tissue))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        values = _CACHE[key]
    else:
        values = _build(subject, int(shape), bool(soft_tissue))
        _CACHE[key] = values
        if len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    spacing = FIELD_MM / shape
    return Volume(torch.from_numpy(values.copy()), (spacing, spacing, spacing), hu=torch.from_numpy(hu_from_mu(values)))


def clear_cache() -> None:
    """Forget the phantoms built so far: the next :func:`pelvis_phantom` call builds its volume anew."""
    _CACHE.clear()


def hu_from_mu(values: np.ndarray) -> np.ndarray:
    """CT numbers (float32 HU) of the phantom's attenuation (1/mm): the inverse of
    :func:`warpdrr.io.hu_to_mu`, ``HU = 1000 (mu / MU_WATER - 1)``, so air (0 /mm) is -1000 HU, muscle
    0.020 /mm about 40 HU and cortical bone 0.050 /mm about 1600 HU."""
    return ((values / np.float32(MU_WATER) - np.float32(1.0)) * np.float32(1000.0)).astype(np.float32)


def _rotate_about(x, y, z, centre, axis: str, deg: float):
    """Points rotated by -deg about an axis (x: left-right, z: antero-posterior) through ``centre``,
    i.e. evaluating a shape at the returned points rotates the shape by +deg."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    x0, y0, z0 = x - centre[0], y - centre[1], z - centre[2]
    if axis == "x":  # rotation in the (y, z) plane
        return x, centre[1] + c * y0 + s * z0, centre[2] - s * y0 + c * z0
    if axis == "z":  # rotation in the (x, y) plane
        return centre[0] + c * x0 + s * y0, centre[1] - s * x0 + c * y0, z
    raise ValueError(axis)


def _texture(shape: int, generator: torch.Generator, features_mm: float) -> torch.Tensor:
    """Smooth zero-mean, unit-std random field on the grid with features of about ``features_mm``."""
    coarse = max(2, int(round(FIELD_MM / features_mm)))
    noise = torch.randn((1, 1, coarse, coarse, coarse), generator=generator)
    field = torch.nn.functional.interpolate(noise, size=(shape,) * 3, mode="trilinear", align_corners=True)[0, 0]
    return (field - field.mean()) / field.std().clamp_min(1e-6)


def _hip_bone(u, y, z, side: dict) -> torch.Tensor:
    """Signed distance of one hip bone (ilium, acetabulum, pubis, ischium), canonical mm."""
    flare = side["flare"]
    # Iliac wing: a thin bowl wall, thick at the crest, bounded by crest, anterior and posterior borders.
    top_gain = 1.0 + flare * piecewise_linear(y, [-80.0, -5.0], [1.0, 0.0])
    A = piecewise_linear(y, WING_Y, WING_A) * top_gain
    B = piecewise_linear(y, WING_Y, WING_B)
    zr = z - WING_Z
    t = torch.rad2deg(torch.atan2(zr / B, u / A))
    k0 = torch.sqrt((u / A) ** 2 + (zr / B) ** 2)
    k1 = torch.sqrt((u / A**2) ** 2 + (zr / B**2) ** 2).clamp_min(1e-6)
    wall = k0 * (k0 - 1.0) / k1
    crest_y = piecewise_linear(t, CREST_T, CREST_Y)
    thickness = 3.0 + 7.0 * torch.exp(-(((y - crest_y) / 9.0) ** 2)) + 6.0 * piecewise_linear(y, [-30.0, -5.0], [0.0, 1.0])
    plate = wall.abs() - thickness / 2
    radius = A  # converts the angle bounds (deg) into approximate mm
    bounds = sdf.intersect(
        crest_y - y,
        (ANT_T - t) * radius * (math.pi / 180),
        (t - piecewise_linear(y, POST_Y, POST_T)) * radius * (math.pi / 180),
        y - 4.0,
    )
    wing = sdf.intersect(plate, bounds)
    # Acetabular body around the hip centre, with the socket of the femoral head hollowed out.
    hip = (side["hip_u"], side["hip_y"], 0.0)
    body = sdf.ellipsoid(u, y, z, (hip[0] - 11.0, hip[1] - 6.0, 3.0), (24.0, 28.0, 26.0))
    pelvis = sdf.smooth_union(wing, body, 10.0)
    # Pubis: superior ramus to the symphysis body, inferior ramus; ischium with tuberosity and spine.
    sup_ramus = sdf.capsule(u, y, z, (hip[0] - 18.0, hip[1] + 6.0, -20.0), (14.0, 14.0, -42.0), 8.5, 7.0)
    pubic_body = sdf.capsule(u, y, z, (10.0, 12.0, -43.0), (10.0, 38.0, -41.0), 8.0, 7.5)
    inf_ramus = sdf.capsule(u, y, z, (11.0, 40.0, -40.0), (40.0, 62.0, -6.0), 6.5, 6.0)
    isch_ramus = sdf.capsule(u, y, z, (40.0, 62.0, -6.0), (53.0, 62.0, 12.0), 6.0, 9.0)
    ischium = sdf.capsule(u, y, z, (hip[0] - 8.0, hip[1] + 20.0, 12.0), (55.0, 58.0, 14.0), 11.0, 13.0)
    spine = sdf.capsule(u, y, z, (hip[0] - 14.0, 10.0, 24.0), (44.0, 16.0, 34.0), 5.0, 2.5)
    rami = sdf.smooth_union(sdf.smooth_union(sup_ramus, pubic_body, 5.0), inf_ramus, 5.0)
    rami = sdf.smooth_union(sdf.smooth_union(rami, isch_ramus, 5.0), ischium, 6.0)
    pelvis = sdf.smooth_union(sdf.smooth_union(pelvis, rami, 7.0), spine, 4.0)
    # Pelvic brim (arcuate and pectineal lines): a ridge from the sacroiliac joint to the pubic tubercle.
    brim_points = [(46.0, -42.0, 42.0), (52.0, -24.0, 28.0), (50.0, -8.0, 12.0), (42.0, 4.0, -8.0), (28.0, 10.0, -30.0)]
    for a, b in zip(brim_points[:-1], brim_points[1:]):
        pelvis = sdf.smooth_union(pelvis, sdf.capsule(u, y, z, a, b, 4.0), 5.0)
    socket = sdf.sphere(u, y, z, hip, side["head_r"] + 2.5)
    return sdf.subtract(pelvis, socket)


def _femur(u, y, z, side: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance of one proximal femur and of its medullary canal, canonical mm."""
    hip = (side["hip_u"], side["hip_y"], 0.0)
    # Swing the whole femur about the hip centre: abduction (coronal plane), flexion (sagittal).
    uu, yy, zz = _rotate_about(u, y, z, hip, "z", -side["abduction"])
    uu, yy, zz = _rotate_about(uu, yy, zz, hip, "x", side["flexion"])
    # With a vertical shaft, the neck (base -> head) is 180 - neck_shaft deg off the upward vertical.
    from_vertical = math.radians(180.0 - side["neck_shaft"])
    lateral, down = math.sin(from_vertical), math.cos(from_vertical)
    av = math.radians(side["anteversion"])
    # From the head centre to the neck base: lateral, inferior and (anteversion) posterior.
    direction = np.array([lateral * math.cos(av), down, lateral * math.sin(av)])
    direction /= np.linalg.norm(direction)
    base = np.array(hip) + 34.0 * direction
    head = sdf.sphere(uu, yy, zz, hip, side["head_r"])
    neck = sdf.capsule(uu, yy, zz, hip, tuple(base), 12.5, 14.5)
    greater = sdf.ellipsoid(uu, yy, zz, tuple(base + [9.0, -9.0, 6.0]), (11.0, 17.0, 14.0))
    inter = sdf.ellipsoid(uu, yy, zz, tuple(base + [3.0, 8.0, 2.0]), (16.0, 17.0, 15.0))
    lesser = sdf.ellipsoid(uu, yy, zz, tuple(base + [-10.0, 30.0, 9.0]), (7.0, 9.0, 7.0))
    shaft_top = tuple(base + [4.0, 6.0, 0.0])
    shaft_end = tuple(base + [-8.0, 220.0, 6.0])
    shaft = sdf.capsule(uu, yy, zz, shaft_top, shaft_end, 14.5, 12.0)
    femur = sdf.smooth_union(head, neck, 6.0)
    femur = sdf.smooth_union(femur, sdf.smooth_union(greater, inter, 6.0), 8.0)
    femur = sdf.smooth_union(sdf.smooth_union(femur, lesser, 5.0), shaft, 8.0)
    canal = sdf.capsule(uu, yy, zz, tuple(base + [0.0, 45.0, 2.0]), shaft_end, 6.5, 6.0)
    return femur, canal


def _sacrum_l5(x, y, z, tilt: float) -> torch.Tensor:
    """Signed distance of the sacrum and L5, canonical mm, tilted by ``tilt`` deg about S1."""
    x, y, z = _rotate_about(x, y, z, S1_CENTRE, "x", tilt)
    u = x.abs()
    # Sacrum: a plate bent on a circle of radius SACRUM_R (concave anteriorly) from the S1 endplate
    # (arc length 0, tangent SACRUM_SLOPE deg behind the inferior vertical) to the tip (SACRUM_LEN).
    slope = math.radians(SACRUM_SLOPE)
    cy = S1_CENTRE[1] + SACRUM_R * math.sin(slope)
    cz = S1_CENTRE[2] - SACRUM_R * math.cos(slope)
    r = torch.sqrt((y - cy) ** 2 + (z - cz) ** 2)
    psi0 = math.atan2(S1_CENTRE[2] - cz, S1_CENTRE[1] - cy)
    arc = (psi0 - torch.atan2(z - cz, y - cy)) * SACRUM_R  # mm along the centre line, 0 at S1
    half_w = piecewise_linear(arc, [0.0, 12.0, 30.0, 50.0, 65.0, SACRUM_LEN], [46.0, 49.0, 44.0, 28.0, 16.0, 7.0])
    thick = piecewise_linear(arc, [0.0, 25.0, 55.0, SACRUM_LEN], [30.0, 26.0, 16.0, 8.0])
    thick = thick * (1.0 - 0.35 * (u / half_w).clamp(0, 1) ** 2)
    top = 10.0 * ((u - 18.0) / 30.0).clamp(0.0, 1.0) ** 2  # the alae slope down from the S1 body
    sacrum = sdf.intersect((r - SACRUM_R).abs() - thick / 2, u - half_w, top - arc, arc - SACRUM_LEN)
    # Four pairs of foramina, anterior and posterior ones offset, so each is lucent but not a clean hole.
    foramen = None
    for fa, fr in ((14.0, 4.0), (30.0, 3.5), (45.0, 3.0), (58.0, 2.5)):
        front = sdf.intersect(torch.sqrt((u - 15.0) ** 2 + (arc - fa) ** 2) - fr, r - SACRUM_R)
        back = sdf.intersect(torch.sqrt((u - 12.0) ** 2 + (arc - fa - 3.0) ** 2) - fr * 0.8, SACRUM_R - r)
        hole = torch.minimum(front, back)
        foramen = hole if foramen is None else torch.minimum(foramen, hole)
    sacrum = sdf.subtract(sacrum, foramen)
    # L5 above an 8 mm disc, its axis L5_TILT deg off the vertical (lumbar lordosis): modelled upright
    # around its body centre at the origin, then rotated into place.
    lean = math.radians(L5_TILT)
    centre = (0.0, S1_CENTRE[1] - 21.0 * math.cos(lean), S1_CENTRE[2] - 21.0 * math.sin(lean))
    _, yl, zl = _rotate_about(x, y, z, centre, "x", -L5_TILT)
    yl, zl = yl - centre[1], zl - centre[2]
    k0 = torch.sqrt((x / 25.0) ** 2 + (zl / 18.0) ** 2)
    k1 = torch.sqrt((x / 625.0) ** 2 + (zl / 324.0) ** 2).clamp_min(1e-6)
    body = sdf.intersect(k0 * (k0 - 1.0) / k1, yl.abs() - 12.0)
    pedicle = sdf.capsule(u, yl, zl, (12.0, -3.0, 14.0), (13.0, -3.0, 26.0), 5.0)
    transverse = sdf.capsule(u, yl, zl, (14.0, -2.0, 20.0), (46.0, -5.0, 22.0), 5.5, 4.0)
    lamina = sdf.capsule(u, yl, zl, (13.0, 0.0, 27.0), (0.0, 3.0, 36.0), 5.0)
    facet = sdf.capsule(u, yl, zl, (16.0, 6.0, 28.0), (17.0, 18.0, 28.0), 5.0)
    spinous = sdf.capsule(x, yl, zl, (0.0, 0.0, 34.0), (0.0, 10.0, 56.0), 5.5, 4.5)
    arch = sdf.union(pedicle, transverse, lamina, facet, spinous)
    return sdf.union(sacrum, sdf.smooth_union(body, arch, 4.0))


def _side_parameters(p: dict, sign: float) -> dict:
    return {
        "width": p["width"] * (1.0 + sign * p["asym_width"]),
        "flare": p["flare"] + sign * p["asym_flare"],
        "hip_u": HIP_U + p["head_dx"],
        "hip_y": p["head_dy"] + sign * p["asym_head_dy"],
        "head_r": HEAD_R * p["head_radius"],
        "neck_shaft": p["neck_shaft"],
        "anteversion": p["anteversion"],
        "abduction": p["abduction"] + sign * p["asym_abduction"],
        "flexion": p["flexion"],
    }


def _shell(d, cortex, voxel, mu_cortical, mu_inner):
    """Attenuation of a bone with signed distance d: a cortex of thickness ``cortex`` mm at mu_cortical
    over mu_inner (tensors allowed), both partial-volume weighted at the voxel scale."""
    outer = sdf.occupancy(d, voxel)
    inner = sdf.occupancy(d + cortex, voxel)
    return mu_cortical * (outer - inner) + mu_inner * inner, outer


def _build(subject: int, shape: int, soft_tissue: bool) -> np.ndarray:
    p = pelvis_parameters(subject)
    voxel = FIELD_MM / shape
    gen = torch.Generator().manual_seed(1_000_003 * subject + 17)
    with torch.no_grad():
        ticks = (torch.arange(shape, dtype=torch.float32) - (shape - 1) / 2) * voxel
        # World (modelling-frame) coordinates of the voxel centres, broadcast as (z, y, x) = (D, H, W).
        zw = (ticks + GRID_CENTRE[2]).reshape(-1, 1, 1)
        yw = (ticks + GRID_CENTRE[1]).reshape(1, -1, 1)
        xw = (ticks + GRID_CENTRE[0]).reshape(1, 1, -1)
        size = p["size"]
        density = p["density"]
        texture = 1.0 + 0.10 * (0.7 * _texture(shape, gen, 9.0) + 0.3 * _texture(shape, gen, 4.0)).clamp(-3, 3)
        # Canonical (mean-subject) coordinates: undo the subject's scales; distances scale back by size.
        yc = yw / (size * p["height"])
        zc = zw / size
        xc = xw / (size * p["width"])
        # Sacrum and L5 straddle the midline: one evaluation on the whole grid.
        d = _sacrum_l5(xc, yc, zc, p["sacral_tilt"]) * size
        mu, occ = _shell(d, 1.5, voxel, MU_CORTICAL * density, MU_TRABECULAR * density * texture)
        mu_bone, bone_occ = mu, occ
        # Each side on its half of the grid (x >= 0 is the patient's left), with its own parameters.
        for sign in (1.0, -1.0):
            cols = (ticks + GRID_CENTRE[0] >= 0) if sign > 0 else (ticks + GRID_CENTRE[0] < 0)
            half = xw[..., cols]
            side = _side_parameters(p, sign)
            u = half.abs() / (size * side["width"])
            tex = texture[..., cols]
            d_hip = _hip_bone(u, yc, zc, side) * size
            mu_h, occ_h = _shell(d_hip, 1.5, voxel, MU_CORTICAL * density, MU_TRABECULAR * density * tex)
            d_fem, d_canal = _femur(u, yc, zc, side)
            d_fem, d_canal = d_fem * size, d_canal * size
            # Cortex 1.5 mm on the head and neck thickening to 5 mm along the shaft.
            cortex = 1.5 + 3.5 * ((yw - (side["hip_y"] + 45.0) * size) / (40.0 * size)).clamp(0.0, 1.0)
            canal = sdf.occupancy(d_canal, voxel)
            inner = (MU_TRABECULAR * tex * (1.0 - canal) + MU_MARROW * canal) * density
            mu_f, occ_f = _shell(d_fem, cortex, voxel, MU_CORTICAL * density, inner)
            # Where bones touch (sacroiliac joints, trochanters against the ischium in abduction) the
            # tissue is bone once: the maximum, not the sum, so no voxel exceeds cortical density.
            mu_bone[..., cols] = torch.maximum(mu_bone[..., cols], torch.maximum(mu_h, mu_f))
            bone_occ[..., cols] = torch.maximum(bone_occ[..., cols], torch.maximum(occ_h, occ_f))
        values = mu_bone
        if soft_tissue:
            r = torch.sqrt((xw / (122.0 * size * p["width"])) ** 2 + ((zw - 8.0) / (92.0 * size)) ** 2)
            body = sdf.occupancy((r - 1.0) * 92.0 * size, voxel)
            lean = sdf.occupancy((r - 1.0) * 92.0 * size + 15.0, voxel)
            tissue = MU_FAT * (body - lean) + MU_MUSCLE * lean
            values = tissue.expand(shape, shape, shape) * (1.0 - bone_occ) + mu_bone
        return np.ascontiguousarray(values.numpy().astype(np.float32))
