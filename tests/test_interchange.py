"""warpdrr.interchange: poses <-> matrices <-> world frames <-> DiffDRR, against renders.

The DiffDRR test needs ``diffdrr`` (0.6.1). It is not in the test extra: its dependencies
(pyvista[all] -> vtk, SimpleITK, the Jupyter server stack) install 143 packages, about 1.3 GB, for
one test; it runs where diffdrr is installed and skips elsewhere.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import warpdrr
import warpdrr.interchange as ic
from warpdrr import Geometry, Volume

POSES = torch.tensor([[12.0, -8.0, 25.0, 6.0, -4.0, 20.0], [-30.0, 15.0, -5.0, -10.0, 12.0, -15.0]])


def _rigid(seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = q, rng.normal(size=3) * 50
    return out


def test_pose_matrix_round_trip():
    m = ic.pose_to_matrix(POSES)
    assert m.shape == (2, 4, 4) and m.dtype == torch.float64
    torch.testing.assert_close(ic.matrix_to_pose(m), POSES.double(), atol=1e-9, rtol=0)
    R, t = warpdrr.pose_to_rt(POSES.double())
    torch.testing.assert_close(m[:, :3, :3], R)
    torch.testing.assert_close(m[:, :3, 3], t)


def test_camera_from_world_round_trip_and_meaning():
    world_from_volume = _rigid(1)
    cfw = ic.camera_from_world(POSES, world_from_volume)
    torch.testing.assert_close(ic.pose_from_camera_from_world(cfw, world_from_volume), POSES.double(), atol=1e-9, rtol=0)
    # A volume point, placed in the world, lands where the pose puts it in the camera.
    p_vol = torch.tensor([10.0, -20.0, 5.0, 1.0], dtype=torch.float64)
    p_world = torch.from_numpy(world_from_volume) @ p_vol
    torch.testing.assert_close(cfw @ p_world, ic.pose_to_matrix(POSES) @ p_vol)


def test_non_rigid_matrices_are_refused():
    m = ic.pose_to_matrix(POSES[:1])
    with pytest.raises(ValueError, match="not a rigid"):
        ic.matrix_to_pose(m * torch.tensor([1.1, 1.0, 1.0, 1.0], dtype=torch.float64)[:, None])
    mirror = m.clone()
    mirror[:, :3, 0] *= -1
    with pytest.raises(ValueError, match="reflection"):
        ic.matrix_to_pose(mirror)
    with pytest.raises(ValueError, match="shape"):
        ic.matrix_to_pose(torch.eye(3))


def test_diffdrr_conversion_round_trip():
    geometry = Geometry(sdd=1000.0, sid=650.0, height=20, width=24, pixel_size=1.5, pixel_size_y=1.25, x0=3.0, y0=-2.0)
    w = _rigid(2)
    centre = torch.tensor([5.0, -3.0, 40.0])
    P = ic.pose_to_diffdrr(POSES, geometry, w, center=centre)
    torch.testing.assert_close(ic.pose_from_diffdrr(P, geometry, w, center=centre), POSES.double(), atol=1e-9, rtol=0)
    kwargs = ic.geometry_to_diffdrr(geometry)
    assert kwargs == dict(sdd=1000.0, height=20, width=24, delx=1.5, dely=1.25, x0=-3.0, y0=2.0, reverse_x_axis=True)
    back = {k: v for k, v in kwargs.items() if k != "reverse_x_axis"}
    assert ic.geometry_from_diffdrr(**back, sid=650.0) == geometry
    with pytest.raises(ValueError, match="orientation"):
        ic.pose_to_diffdrr(POSES, geometry, w, orientation="PA")


def test_intrinsics_project_a_point_where_the_renderer_draws_it():
    # A small bright cube off the axis; the centroid of its DRR is its projection through K.
    geometry = Geometry(sdd=1000.0, sid=600.0, height=40, width=44, pixel_size=2.0, pixel_size_y=1.6,
                        x0=7.0, y0=-5.0, step=0.5)
    values = torch.zeros(32, 32, 32)
    values[20:23, 9:12, 14:17] = 1.0  # centre at voxel (21, 10, 15)
    volume = Volume(values, (2.0, 2.0, 2.0))
    pose = torch.tensor([[10.0, -6.0, 20.0, 8.0, -5.0, 15.0]])
    image = warpdrr.render(volume, pose, geometry)[0].double()
    rows, cols = torch.meshgrid(torch.arange(40.0, dtype=torch.float64), torch.arange(44.0, dtype=torch.float64),
                                indexing="ij")
    centroid = torch.stack([(image * cols).sum(), (image * rows).sum()]) / image.sum()
    p_vol = torch.tensor([(15 - 15.5) * 2.0, (10 - 15.5) * 2.0, (21 - 15.5) * 2.0, 1.0], dtype=torch.float64)
    p_src = ic.source_from_camera(geometry) @ ic.pose_to_matrix(pose)[0] @ p_vol
    uvw = ic.intrinsic_matrix(geometry) @ p_src[:3]
    torch.testing.assert_close(centroid, uvw[:2] / uvw[2], atol=0.15, rtol=0)


def _blobs(shape, spacing):
    """HU: air with soft-tissue blobs of different sizes (no symmetry), all in DiffDRR's soft range."""
    grid = np.stack(np.meshgrid(*[np.arange(n) * s for n, s in zip(shape, spacing)], indexing="ij"), -1)
    extent = np.array(shape) * np.array(spacing)
    hu = np.full(shape, -1000.0)
    for centre, radius, value in (((0.3, 0.4, 0.5), 0.16, 300.0), ((0.7, 0.55, 0.35), 0.12, 200.0),
                                  ((0.5, 0.25, 0.7), 0.09, 250.0)):
        d = np.linalg.norm((grid - np.array(centre) * extent) / (radius * extent.min()), axis=-1)
        hu = np.maximum(hu, np.where(d < 1, value * np.cos(np.minimum(d, 1) * np.pi / 2) ** 2 - 700.0 * (d > 0.9), -1000))
    return hu.astype(np.float32)


def test_against_diffdrrs_renderer_at_a_non_trivial_pose_with_a_principal_point_offset():
    diffdrr_drr = pytest.importorskip("diffdrr.drr", reason="diffdrr (0.6.1) is not installed: see this file's docstring")
    from diffdrr.data import read
    from diffdrr.pose import RigidTransform
    from torchio import ScalarImage

    # A CT on an oblique, anisotropic grid: RAS affine with a rotation and an offset.
    shape, spacing = (40, 36, 32), np.array([2.0, 2.2, 2.5])
    angle = np.deg2rad(20.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag(spacing)
    affine[:3, 3] = (-30.0, 20.0, 100.0)
    hu = _blobs(shape, spacing)
    subject = read(ScalarImage(tensor=torch.from_numpy(hu)[None], affine=affine), orientation="AP")
    density = subject.density.data[0].to(torch.float32)  # DiffDRR's own attenuation, (i, j, k)

    # The same grid as a warpdrr Volume: array axes (k, j, i) = (D, H, W), voxel (k, j, i) at volume
    # point ((i - (W-1)/2) s_i, (j - (H-1)/2) s_j, (k - (D-1)/2) s_k); the file affine places index (i, j, k).
    volume = Volume(density.permute(2, 1, 0).contiguous(), tuple(spacing[::-1]))
    index_from_volume = np.eye(4)
    index_from_volume[:3, :3] = np.diag(1 / spacing)
    index_from_volume[:3, 3] = (np.array(shape) - 1) / 2
    world_from_volume = affine @ index_from_volume
    centre = ic.diffdrr_center(shape, affine)
    moved = np.eye(4)
    moved[:3, 3] = -centre.numpy()
    np.testing.assert_allclose(subject.volume.affine, moved @ affine, atol=1e-9)  # DiffDRR's centred world

    geometry = Geometry(sdd=1020.0, sid=800.0, height=48, width=40, pixel_size=2.4, pixel_size_y=2.0,
                        x0=9.0, y0=-6.0, step=0.25)
    pose = torch.tensor([[14.0, -9.0, 23.0, 11.0, -7.0, 25.0]])
    ours = warpdrr.render(volume, pose, geometry)[0].double()

    drr = diffdrr_drr.DRR(subject, renderer="trilinear", **ic.geometry_to_diffdrr(geometry))
    P = ic.pose_to_diffdrr(pose, geometry, world_from_volume, center=centre).to(torch.float32)
    with torch.no_grad():
        theirs = drr(RigidTransform(P), n_points=2000)[0, 0].double()
    assert float(ours.max()) > 1.0  # the blobs are on the detector
    ncc = torch.corrcoef(torch.stack([ours.ravel(), theirs.ravel()]))[0, 1]
    assert ncc > 0.99999, ncc  # 0.99999999 measured; a principal point of the wrong sign gives < 0.99
    torch.testing.assert_close(theirs, ours, atol=2e-3 * float(ours.max()), rtol=0)
    # And back: DiffDRR's pose gives ours.
    torch.testing.assert_close(ic.pose_from_diffdrr(P.double(), geometry, world_from_volume, center=centre),
                               pose.double(), atol=1e-4, rtol=0)
