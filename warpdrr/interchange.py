"""Pose interchange: warpdrr poses <-> 4x4 matrices <-> world frames <-> DiffDRR's convention.

All lengths are mm, angles degrees, matrices float64 and homogeneous (4x4 act on (x, y, z, 1)).

**warpdrr** (:mod:`warpdrr.geometry`): a pose ``theta = (rx, ry, rz, tx, ty, tz)`` maps the volume
frame into the camera frame, ``p_cam = R p_vol + t`` with ``R = Rx(rx) Ry(ry) Rz(rz)``. The camera
frame has its origin at the isocentre, the source at (0, 0, -sid), +z along the beam, +x along the
detector's columns and +y along its rows; pixel (i, j) lies at ``(x0 + (j - (W-1)/2) * pixel_size,
y0 + (i - (H-1)/2) * pixel_size_y, sdd - sid)``. The volume frame has its origin at the voxel grid's
centre, x along volume axis 2, y along axis 1, z along axis 0.

Frames and the matrices between them (names read right to left: ``camera_from_volume`` takes volume
points to camera points):

* ``camera_from_volume`` = :func:`pose_to_matrix` (theta), and back with :func:`matrix_to_pose`.
* ``world_from_volume``: the volume in its CT file's world (``load_ct(..., return_affine=True)``
  gives it, RAS mm for NIfTI and DICOM alike). ``camera_from_world = camera_from_volume @
  inverse(world_from_volume)``: :func:`camera_from_world` and :func:`pose_from_camera_from_world`.
* ``source_from_camera`` (:func:`source_from_camera`): the pinhole camera of computer vision, origin
  at the X-ray source (a shift of sid along z), with :func:`intrinsic_matrix` K in pixels: pixel
  (column u, row v) = (K @ p_source) / z, pixel centres at integer (u, v) = (j, i).

**DiffDRR 0.6.1** (``diffdrr.drr.DRR``): its pose is a ``RigidTransform`` that maps its camera to
its world, ``p_world' = P @ reorient @ p_cam'``. Its camera has the source at the origin and the
detector plane at z = sdd; with ``reverse_x_axis=True`` (its default, the radiological view) pixel
(i, j) lies at ``(-(j - (W-1)/2) * delx + x0', -(i - (H-1)/2) * dely + y0', sdd)``, where x0', y0'
are the DRR's ``x0``, ``y0`` arguments: a half turn about the beam axis from warpdrr's camera, so
``x0 = -x0'``, ``y0 = -y0'``. ``reorient`` is fixed by ``orientation`` ("AP": a quarter turn about
x; None: identity). Its world is the CT's RAS world moved so that ``center`` (with
``diffdrr.data.read(..., center_volume=True)``, its default: the world position of the voxel grid's
centre, ``torchio.Image.get_center()``, :func:`diffdrr_center`) is the origin. Then

    camera_from_world = F @ inverse(reorient) @ inverse(P) @ translate(-center)

with ``F = [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, -sid], [0, 0, 0, 1]]`` taking DiffDRR's camera
to warpdrr's. :func:`pose_to_diffdrr` / :func:`pose_from_diffdrr` convert poses,
:func:`geometry_to_diffdrr` / :func:`geometry_from_diffdrr` the detector (DiffDRR has no isocentre,
so going that way needs ``sid``).

>>> import torch, warpdrr.interchange as ic
>>> M = ic.pose_to_matrix(torch.tensor([[10.0, -5.0, 3.0, 4.0, -2.0, 30.0]]))
>>> ic.matrix_to_pose(M).round(decimals=4)
tensor([[10., -5.,  3.,  4., -2., 30.]], dtype=torch.float64)
"""

from __future__ import annotations

import numpy as np
import torch

from .geometry import Geometry, euler_to_matrix, matrix_to_euler

__all__ = [
    "pose_to_matrix",
    "matrix_to_pose",
    "camera_from_world",
    "pose_from_camera_from_world",
    "source_from_camera",
    "intrinsic_matrix",
    "pose_to_diffdrr",
    "pose_from_diffdrr",
    "geometry_to_diffdrr",
    "geometry_from_diffdrr",
    "diffdrr_center",
    "DIFFDRR_REORIENT",
]

# DiffDRR's frame-of-reference change per `orientation` (diffdrr.data.read): camera -> its world axes.
DIFFDRR_REORIENT = {
    "AP": np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]),
    None: np.eye(4),
}

# How close to rigid a matrix must be (orthonormality of R, last row) to be read as a pose.
RIGID_TOLERANCE = 1e-4


def _as_matrices(matrix, name: str) -> torch.Tensor:
    m = torch.as_tensor(np.asarray(matrix) if not isinstance(matrix, torch.Tensor) else matrix)
    m = m.detach().to(torch.float64)
    if m.ndim == 2:
        m = m[None]
    if m.ndim != 3 or tuple(m.shape[1:]) != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix or a (B, 4, 4) batch, got shape {tuple(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{name} contains NaN or infinity")
    return m


def _check_rigid(m: torch.Tensor, name: str) -> None:
    R = m[:, :3, :3]
    eye = torch.eye(3, dtype=m.dtype)
    off = (R.transpose(1, 2) @ R - eye).abs().amax().item()
    bottom = (m[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=m.dtype)).abs().amax().item()
    if off > RIGID_TOLERANCE or bottom > RIGID_TOLERANCE:
        raise ValueError(
            f"{name} is not a rigid transform (|R^T R - I| up to {off:.2g}, last row off by {bottom:.2g}): "
            "scaling or shear in it?"
        )
    if (torch.linalg.det(R) < 0).any():
        raise ValueError(f"{name} is a reflection (det R < 0), not a pose: mirrored image axes or volume frame?")


def _as_poses(pose) -> torch.Tensor:
    p = torch.as_tensor(np.asarray(pose) if not isinstance(pose, torch.Tensor) else pose).detach().to(torch.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 6:
        raise ValueError(f"pose must have shape (B, 6) or (6,): rx ry rz (deg) tx ty tz (mm), got {tuple(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError("pose contains NaN or infinity")
    return p


def _world_from_volume(world_from_volume) -> torch.Tensor:
    w = _as_matrices(world_from_volume, "world_from_volume")
    if w.shape[0] != 1:
        raise ValueError("world_from_volume must be one 4x4 matrix")
    _check_rigid(w, "world_from_volume")
    return w[0]


def pose_to_matrix(pose) -> torch.Tensor:
    """(B, 6) warpdrr poses -> (B, 4, 4) float64 ``camera_from_volume`` matrices ``[R t; 0 1]``."""
    p = _as_poses(pose)
    out = torch.zeros((p.shape[0], 4, 4), dtype=torch.float64)
    out[:, :3, :3] = euler_to_matrix(p[:, :3])
    out[:, :3, 3] = p[:, 3:]
    out[:, 3, 3] = 1.0
    return out


def matrix_to_pose(camera_from_volume) -> torch.Tensor:
    """(B, 4, 4) (or 4x4) rigid ``camera_from_volume`` -> (B, 6) float64 warpdrr poses.

    Raises ValueError for a matrix that is not rigid (scale, shear, a reflection). Angles follow
    :func:`warpdrr.matrix_to_euler` (ry in [-90, 90]).
    """
    m = _as_matrices(camera_from_volume, "camera_from_volume")
    _check_rigid(m, "camera_from_volume")
    return torch.cat([matrix_to_euler(m[:, :3, :3]), m[:, :3, 3]], 1)


def camera_from_world(pose, world_from_volume) -> torch.Tensor:
    """(B, 4, 4) ``camera_from_world``: world points (e.g. RAS mm of the CT file) into warpdrr's camera
    frame, for the (B, 6) ``pose`` of a volume placed in that world by ``world_from_volume``."""
    return pose_to_matrix(pose) @ torch.linalg.inv(_world_from_volume(world_from_volume))


def pose_from_camera_from_world(camera_from_world_matrix, world_from_volume) -> torch.Tensor:
    """Inverse of :func:`camera_from_world`: (B, 6) warpdrr poses."""
    m = _as_matrices(camera_from_world_matrix, "camera_from_world")
    return matrix_to_pose(m @ _world_from_volume(world_from_volume))


def source_from_camera(geometry: Geometry) -> torch.Tensor:
    """4x4: warpdrr's camera frame (origin at the isocentre) -> the pinhole frame with its origin at
    the X-ray source (same axes)."""
    _check_geometry(geometry)
    out = torch.eye(4, dtype=torch.float64)
    out[2, 3] = geometry.sid
    return out


def intrinsic_matrix(geometry: Geometry) -> torch.Tensor:
    """3x3 pinhole intrinsics in pixels for points in :func:`source_from_camera`'s frame: column
    ``u = fx X / Z + cx``, row ``v = fy Y / Z + cy``, pixel centres at integers (u, v) = (j, i):
    ``fx = sdd / pixel_size``, ``fy = sdd / pixel_size_y``, ``cx = (W - 1) / 2 - x0 / pixel_size``,
    ``cy = (H - 1) / 2 - y0 / pixel_size_y``."""
    _check_geometry(geometry)
    g = geometry
    return torch.tensor(
        [
            [g.sdd / g.pixel_size, 0.0, (g.width - 1) / 2 - g.x0 / g.pixel_size],
            [0.0, g.sdd / g.pixel_size_y, (g.height - 1) / 2 - g.y0 / g.pixel_size_y],
            [0.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )


def _check_geometry(geometry) -> None:
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")


def _diffdrr_frames(geometry: Geometry, orientation, center):
    _check_geometry(geometry)
    if orientation not in DIFFDRR_REORIENT:
        raise ValueError(
            f"orientation must be 'AP' or None (DiffDRR's 'PA' reorientation mirrors the image), got {orientation!r}"
        )
    reorient = torch.from_numpy(DIFFDRR_REORIENT[orientation])
    flip = torch.tensor([[-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 1.0, -geometry.sid], [0, 0, 0, 1.0]],
                        dtype=torch.float64)
    shift = torch.eye(4, dtype=torch.float64)
    if center is not None:
        c = torch.as_tensor(np.asarray(center, dtype=np.float64).reshape(-1))
        if c.shape != (3,) or not bool(torch.isfinite(c).all()):
            raise ValueError(f"center must be three finite world coordinates (mm), got {center!r}")
        shift[:3, 3] = -c
    return reorient, flip, shift


def pose_from_diffdrr(diffdrr_pose, geometry: Geometry, world_from_volume, *, center=None,
                      orientation="AP") -> torch.Tensor:
    """DiffDRR pose matrices -> (B, 6) warpdrr poses of the same view.

    Args:
        diffdrr_pose: (B, 4, 4) or 4x4, DiffDRR's ``RigidTransform.matrix`` (its camera to its world).
        geometry: the warpdrr C-arm of the same detector (:func:`geometry_from_diffdrr`); only its
            ``sid`` enters (warpdrr's camera origin is the isocentre, DiffDRR's the source).
        world_from_volume: the warpdrr volume in the CT file's RAS world (``load_ct(...,
            return_affine=True)``).
        center: the RAS point DiffDRR moved to its world origin (:func:`diffdrr_center`;
            None when the subject was read with ``center_volume=False``).
        orientation: the ``orientation`` DiffDRR read the subject with ("AP" or None).
    """
    reorient, flip, shift = _diffdrr_frames(geometry, orientation, center)
    P = _as_matrices(diffdrr_pose, "diffdrr_pose")
    _check_rigid(P, "diffdrr_pose")
    cam_from_world = flip @ torch.linalg.inv(reorient) @ torch.linalg.inv(P) @ shift
    return pose_from_camera_from_world(cam_from_world, world_from_volume)


def pose_to_diffdrr(pose, geometry: Geometry, world_from_volume, *, center=None, orientation="AP") -> torch.Tensor:
    """(B, 6) warpdrr poses -> (B, 4, 4) DiffDRR pose matrices (wrap in ``diffdrr.pose.RigidTransform``
    and pass to ``DRR.forward``); arguments as :func:`pose_from_diffdrr`."""
    reorient, flip, shift = _diffdrr_frames(geometry, orientation, center)
    # camera_from_world = flip @ inv(reorient) @ inv(P) @ shift, solved for P.
    return shift @ torch.linalg.inv(camera_from_world(pose, world_from_volume)) @ flip @ torch.linalg.inv(reorient)


def geometry_to_diffdrr(geometry: Geometry) -> dict:
    """Keyword arguments of ``diffdrr.drr.DRR(subject, **kwargs)`` for the same detector: sdd,
    height, width, delx, dely, x0, y0 (its principal-point arguments, the negatives of warpdrr's) and
    ``reverse_x_axis=True``. warpdrr's ``sid`` and ``step`` have no DiffDRR counterpart (its pose
    carries the distance; its renderers sample their own way)."""
    _check_geometry(geometry)
    g = geometry
    return dict(sdd=g.sdd, height=g.height, width=g.width, delx=g.pixel_size, dely=g.pixel_size_y,
                x0=-g.x0, y0=-g.y0, reverse_x_axis=True)


def geometry_from_diffdrr(sdd: float, height: int, delx: float, width: int | None = None, dely: float | None = None,
                          x0: float = 0.0, y0: float = 0.0, *, sid: float, step: float = 1.0,
                          reverse_x_axis: bool = True) -> Geometry:
    """The warpdrr :class:`Geometry` of a DiffDRR detector (``DRR``'s arguments); ``sid`` (mm, source
    to isocentre) is warpdrr's choice of camera origin, any value below ``sdd``."""
    if not reverse_x_axis:
        raise ValueError("reverse_x_axis=False mirrors DiffDRR's image (a reflection): warpdrr has no such geometry")
    return Geometry(sdd=sdd, sid=sid, height=height, width=height if width is None else width, pixel_size=delx,
                    step=step, pixel_size_y=delx if dely is None else dely, x0=-x0, y0=-y0)


def diffdrr_center(shape, affine) -> torch.Tensor:
    """The RAS point (mm) DiffDRR's ``read(..., center_volume=True)`` moves to its world origin: the
    world position of the voxel grid's centre, index ``(shape - 1) / 2`` through the file's
    ``affine`` (as ``torchio.Image.get_center``)."""
    affine = np.asarray(affine, dtype=np.float64)
    index = (np.asarray(shape[:3], dtype=np.float64) - 1) / 2
    return torch.from_numpy(affine[:3, :3] @ index + affine[:3, 3])
