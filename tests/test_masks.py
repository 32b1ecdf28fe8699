"""Masks for registration against radiographs: cut faces of a CT, detector borders."""

import math

import pytest
import torch

import warpdrr
from warpdrr.register import masks
from warpdrr.register.masks import FACES, border_mask, cut_faces
from warpdrr.register.xray_method import Level

SPACING = 4.0


def _cylinder(n=24, cut=True):
    """A water cylinder along volume axis 1 (superior-inferior) in air, mm grid of SPACING.

    ``cut=True``: it runs through the whole grid (a CT's field of view cuts it at both ends);
    ``False``: it stops 3 voxels short of each end with rounded (ball) caps, a natural boundary.
    """
    k, i, j = torch.meshgrid(*(torch.arange(n, dtype=torch.float32) - (n - 1) / 2,) * 3, indexing="ij")
    radius = n / 4
    inside = (k**2 + j**2) <= radius**2
    if not cut:
        half = n / 2 - 3 - radius  # straight part, then a ball cap of the cylinder's radius
        beyond = (i.abs() - half).clamp_min(0)
        inside = (k**2 + j**2 + beyond**2) <= radius**2
    return warpdrr.Volume(inside.to(torch.float32) * 0.0192, (SPACING,) * 3)


def test_cut_faces_found_where_the_grid_cuts_the_tissue():
    assert cut_faces(_cylinder(cut=True)).faces == ("superior", "inferior")
    assert cut_faces(_cylinder(cut=False)).faces == ()
    assert cut_faces(_cylinder(cut=False), min_ratio=0.0).faces == ("superior", "inferior")
    # Faces asked for by name, without the ratio test, count wherever they hold tissue.
    assert cut_faces(_cylinder(cut=True), faces=tuple(FACES), min_ratio=0.0).faces == tuple(FACES)


def test_one_sided_cut():
    volume = _cylinder(cut=True)
    values = volume.values.clone()
    values[:, :8] = 0  # the grid's top rows are air: the superior end is now the flat top of the tissue
    values[:, 8] *= 0.5
    assert cut_faces(warpdrr.Volume(values, volume.spacing)).faces == ("superior", "inferior")
    capped = _cylinder(cut=False).values.clone()
    capped[:, 12:] = _cylinder(cut=True).values[:, 12:]  # a ball cap on top, cut at the bottom
    assert cut_faces(warpdrr.Volume(capped, volume.spacing)).faces == ("inferior",)


def _ap_geometry():
    return warpdrr.Geometry(sdd=1020.0, sid=800.0, height=32, width=32, pixel_size=6.0, step=1.0)


def test_mask_covers_rays_beyond_the_cut_faces_and_only_those():
    volume = _cylinder(cut=True)
    cuts = cut_faces(volume)
    geometry = _ap_geometry()
    pose = torch.zeros(1, 6)
    mask = cuts.mask(pose, geometry)[0]
    assert mask.shape == (32, 32) and mask.dtype == torch.bool
    # AP view: the cylinder is a vertical band of columns; rows beyond the grid's top and bottom
    # (the extruded cylinder) are masked inside that band, every row is kept outside it.
    drr = warpdrr.render(volume, pose, geometry)[0]
    band = drr[16] > 0.3 * drr[16].max()  # columns whose rays cross the cylinder well inside
    half_rows = volume.extent[1] / 2 * geometry.magnification / geometry.pixel_size
    rows = (torch.arange(32) - 15.5).abs()
    beyond = rows > half_rows + 1
    within = rows < half_rows - 1
    assert not mask[beyond][:, band].any()
    assert mask[within][:, band].all()
    near_band = torch.nn.functional.max_pool1d(band[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
    assert mask[:, ~near_band].all()


def test_mask_follows_the_pose():
    volume = _cylinder(cut=True)
    cuts = cut_faces(volume)
    geometry = _ap_geometry()
    still = cuts.mask(torch.zeros(1, 6), geometry)
    moved = cuts.mask(torch.tensor([[0.0, 0.0, 0.0, 0.0, 30.0, 0.0]]), geometry)  # 30 mm inferior
    # Moving the volume down (+y, towards the image's last rows) moves the masked regions with it:
    # more masked rows above the centre, fewer below.
    rows_still = (~still[0]).any(1)
    rows_moved = (~moved[0]).any(1)
    assert rows_moved[:16].sum() > rows_still[:16].sum()
    assert rows_moved[16:].sum() < rows_still[16:].sum()
    # The masks of a batch are those of each pose alone.
    both = cuts.mask(torch.cat([torch.zeros(1, 6), torch.tensor([[0.0, 0.0, 0.0, 0.0, 30.0, 0.0]])]), geometry)
    assert torch.equal(both[:1], still) and torch.equal(both[1:], moved)


def test_mask_of_a_tilted_view_masks_rays_entering_through_a_face():
    # Tilted 60 deg about x, rays cross the top face into the cylinder: the pixels over the face
    # are masked even though their rays hold tissue of the CT.
    volume = _cylinder(cut=True)
    cuts = cut_faces(volume)
    geometry = _ap_geometry()
    pose = torch.tensor([[60.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    drr = warpdrr.render(volume, pose, geometry)[0]
    mask = cuts.mask(pose, geometry)[0]
    assert (~mask & (drr > 0)).any()
    assert (mask & (drr > 0)).any()


def _slab(n=24):
    """Water filling the whole grid (cut at every face), with three bone-dense balls to register by."""
    k, i, j = torch.meshgrid(*(torch.arange(n, dtype=torch.float32) - (n - 1) / 2,) * 3, indexing="ij")
    values = torch.full((n, n, n), 0.0192)
    for centre in ((3.0, -4.0, 2.0), (-4.0, 3.0, -3.0), (2.0, 5.0, 5.0)):
        values += 0.05 * (((k - centre[0]) ** 2 + (i - centre[1]) ** 2 + (j - centre[2]) ** 2) <= 9).float()
    return warpdrr.Volume(values, (SPACING,) * 3)


def _oblique():
    """A small detector looking 75 deg down the slab's superior-inferior axis: every ray crosses a cut face."""
    return warpdrr.Geometry(sdd=1020.0, sid=800.0, height=16, width=16, pixel_size=2.0, step=1.0)


def test_mask_keeps_the_least_affected_pixels_where_no_ray_is_clear():
    volume, geometry = _slab(), _oblique()
    pose = torch.tensor([[75.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    assert not cut_faces(volume, min_fraction=0.0).mask(pose, geometry).any()
    cuts = cut_faces(volume, min_fraction=0.25)
    mask, path = cuts.mask(pose, geometry), cuts.path_length(pose, geometry)
    assert int(mask.sum()) >= math.ceil(0.25 * 16 * 16)
    assert (~mask).any() and float(path[mask].max()) <= float(path[~mask].min())
    assert cut_faces(volume).min_fraction == masks.DEFAULT_MIN_FRACTION > 0


def test_mask_floor_changes_nothing_where_enough_rays_are_clear():
    volume, geometry = _cylinder(cut=True), _ap_geometry()
    poses = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 30.0, 0.0]])
    clear = cut_faces(volume, min_fraction=0.0).mask(poses, geometry)
    assert clear.float().mean((1, 2)).min() > 0.25
    assert torch.equal(cut_faces(volume, min_fraction=0.25).mask(poses, geometry), clear)


def test_registration_moves_from_a_view_where_no_ray_is_clear(monkeypatch):
    # Without the floor the mask is empty, the similarity reads nothing and the case stalls at its
    # start; with it the registration has pixels to follow.
    volume, geometry = _slab(), _oblique()
    truth = torch.tensor([[75.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    start = truth + torch.tensor([[2.0, 0.0, 0.0, 4.0, -4.0, 0.0]])
    target = warpdrr.render(volume, truth, geometry)
    options = dict(method="xray", levels=(Level(1, "local_ncc", max_iters=60),))
    moved = warpdrr.register(volume, target, geometry, start, **options)
    error = lambda pose: float((pose - truth)[:, 3:].norm())
    assert error(moved.pose) < 0.5 * error(start)
    monkeypatch.setattr(masks, "DEFAULT_MIN_FRACTION", 0.0)
    stalled = warpdrr.register(volume, target, geometry, start, **options)
    assert stalled.status == ["diverged"] and torch.allclose(stalled.pose, start)


def test_no_cut_faces_masks_nothing():
    cuts = cut_faces(_cylinder(cut=False))
    assert cuts.extrusion is None
    assert cuts.mask(torch.zeros(2, 6), _ap_geometry()).all()
    assert cuts.clear_fraction(torch.zeros(2, 6), _ap_geometry()).tolist() == [1.0, 1.0]


def test_clear_fraction_is_the_share_of_rays_clear_of_the_cut_faces_without_the_floor():
    volume, geometry = _slab(), _oblique()
    poses = torch.tensor([[75.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    cuts = cut_faces(volume)  # the default floor keeps pixels in the 75 deg view; the fraction ignores it
    fraction = cuts.clear_fraction(poses, geometry)
    assert fraction.shape == (2,) and float(fraction[0]) == 0.0 and bool(cuts.mask(poses[:1], geometry).any())
    clear = cut_faces(volume, min_fraction=0.0).mask(poses, geometry).float().mean((1, 2))
    assert torch.equal(fraction, clear) and 0.0 < float(fraction[1]) <= 1.0


def test_cut_faces_bad_input():
    volume = _cylinder()
    with pytest.raises(ValueError, match="unknown faces"):
        cut_faces(volume, faces=("top",))
    with pytest.raises(TypeError, match="warpdrr.Volume"):
        cut_faces(volume.values)
    with pytest.raises(ValueError, match="tissue threshold"):
        cut_faces(warpdrr.Volume(torch.zeros(4, 4, 4), (1.0,) * 3))
    with pytest.raises(ValueError, match="extend_mm"):
        cut_faces(volume, extend_mm=-1.0)
    with pytest.raises(ValueError, match="depth"):
        cut_faces(volume, depth=0)
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="min_fraction"):
            cut_faces(volume, min_fraction=bad)


def test_border_mask():
    geometry = _ap_geometry()
    mask = border_mask(geometry, 3, batch=2)
    assert mask.shape == (2, 32, 32)
    assert int(mask[0].sum()) == 26 * 26
    assert not mask[:, :3].any() and not mask[:, :, -3:].any()
    assert border_mask(geometry, 0).all()
    with pytest.raises(ValueError, match="leaves nothing"):
        border_mask(geometry, 16)
