"""C-arm geometry, CT volumes and pose conventions: plain documented types, no rendering.

Frames (all lengths in mm, all angles in degrees):

* **Camera frame**: origin at the isocentre, +z from the X-ray source towards the detector (the beam),
  +x along increasing detector column, +y along increasing detector row. The source sits at
  (0, 0, -sid); the detector plane is z = sdd - sid and its centre is on the z axis.
* **Volume frame**: origin at the centre of the volume's voxel grid. Volume axis 2 (columns) is +x,
  axis 1 (rows) is +y, axis 0 (slices) is +z, so at the identity pose axis 0 runs along the beam and
  ``values.sum(0) * spacing[0]`` is the parallel-beam version of the identity-pose image.
* **Pose** ``theta = (rx, ry, rz, tx, ty, tz)``: maps a volume point into the camera frame,
  ``p_cam = R @ p_vol + t`` with ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` (right-handed rotations about the
  camera axes, degrees) and ``t = (tx, ty, tz)`` in mm. tx, ty are in-plane; tz is depth, and +tz
  moves the object towards the detector, which *shrinks* it in the image (magnification is
  sdd / (sid + z)). The identity pose is an AP view when the volume is stored as documented in
  :class:`Volume` (the loaders and phantoms do so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

__all__ = [
    "Geometry",
    "Volume",
    "euler_to_matrix",
    "matrix_to_euler",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_to_rt",
    "check_pose",
    "POSE_RANGES",
    "sample_poses",
]


@dataclass(frozen=True)
class Geometry:
    """A pinhole C-arm: point source, flat detector centred on the beam axis.

    Attributes:
        sdd: source-to-detector distance, mm.
        sid: source-to-isocentre distance, mm (the isocentre is the camera frame's origin).
        height: detector rows, pixels. Any positive size, not only multiples of 32.
        width: detector columns, pixels.
        pixel_size: detector pixel pitch, mm (square pixels).
        step: distance between ray samples, mm. Samples sit at the same distances
            ``(k + 0.5) * step`` from the source on every ray, and each contributes ``mu * step``.

    Pixel (row i, column j) is centred at detector point
    ``x = (j - (width - 1) / 2) * pixel_size``, ``y = (i - (height - 1) / 2) * pixel_size``.
    """

    sdd: float = 1020.0
    sid: float = 800.0
    height: int = 128
    width: int = 128
    pixel_size: float = 2.176
    step: float = 1.0

    def __post_init__(self) -> None:
        for name in ("sdd", "sid", "pixel_size", "step"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"Geometry.{name} must be a positive finite number of mm, got {value!r}")
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"Geometry.{name} must be a positive integer number of pixels, got {value!r}")
        if self.sid >= self.sdd:
            raise ValueError(
                f"Geometry.sid ({self.sid} mm) must be smaller than sdd ({self.sdd} mm): "
                "the isocentre lies between source and detector"
            )

    @classmethod
    def paper(cls, step: float = 1.0) -> "Geometry":
        """The paper's text: sdd 1020 mm, sid 800 mm, 128 x 128 pixels of 2.176 mm."""
        return cls(sdd=1020.0, sid=800.0, height=128, width=128, pixel_size=2.176, step=step)

    @classmethod
    def prost_code(cls, step: float = 1.75) -> "Geometry":
        """The authors' ProST code: sdd 1020 mm, sid 620 mm, 128 x 128 pixels of 2.92 mm, 1.75 mm steps."""
        return cls(sdd=1020.0, sid=620.0, height=128, width=128, pixel_size=2.92, step=step)

    def with_detector(self, height: int, width: int | None = None) -> "Geometry":
        """The same C-arm with a detector of ``height x width`` pixels covering the same field of view."""
        width = height if width is None else width
        pixel = self.pixel_size * min(self.height / height, self.width / width)
        return replace(self, height=height, width=width, pixel_size=pixel)

    @property
    def magnification(self) -> float:
        """sdd / sid: how much an object at the isocentre is enlarged on the detector."""
        return self.sdd / self.sid

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("sdd", "sid", "height", "width", "pixel_size", "step")}

    @classmethod
    def from_dict(cls, d: dict) -> "Geometry":
        return cls(**{k: d[k] for k in ("sdd", "sid", "height", "width", "pixel_size", "step")})


class Volume:
    """A CT volume of linear attenuation coefficients (1/mm) on a regular grid.

    Args:
        values: (D, H, W) float32 torch tensor or numpy array of attenuation per mm. It may require
            grad; then :func:`warpdrr.render` is differentiable with respect to it.
        spacing: voxel size in mm along axes (0, 1, 2), the same order as ``values``' shape.
        hu: optional (D, H, W) float32 CT numbers (Hounsfield units) on the same grid, for what
            needs the tissue rather than one attenuation value per voxel (the radiograph simulator
            :func:`warpdrr.simulate_xray` splits it into materials). :func:`warpdrr.load_ct` and
            :func:`warpdrr.pelvis_phantom` fill it; air is -1000 HU. It is data only: the renderer
            reads ``values``.

    Storage convention (what loaders and phantoms produce): axis 0 runs anterior -> posterior (the AP
    beam), axis 1 superior -> inferior (head at row 0), axis 2 from the patient's right to the
    patient's left, so the identity pose shows the patient's right on the image's left
    (radiological convention). The grid's centre sits at the volume frame's origin; voxel (k, i, j)
    is centred at ``((j - (W-1)/2) * s2, (i - (H-1)/2) * s1, (k - (D-1)/2) * s0)`` in volume (x, y, z).
    Values are interpolated trilinearly between voxel centres and fall to zero one voxel beyond
    the outermost centres.
    """

    def __init__(self, values, spacing, hu=None) -> None:
        if isinstance(values, np.ndarray):
            if values.dtype != np.float32:
                raise TypeError(f"Volume values must be float32, got numpy {values.dtype}; cast explicitly")
            values = torch.from_numpy(np.ascontiguousarray(values))
        if not isinstance(values, torch.Tensor):
            raise TypeError(f"Volume values must be a torch tensor or numpy array, got {type(values).__name__}")
        if values.dtype != torch.float32:
            raise TypeError(f"Volume values must be float32, got {values.dtype}; cast explicitly")
        if values.ndim != 3:
            raise ValueError(f"Volume values must have shape (D, H, W), got {tuple(values.shape)}")
        if values.numel() == 0:
            raise ValueError(f"Volume is empty: shape {tuple(values.shape)}")
        if not bool(torch.isfinite(values.detach()).all()):
            raise ValueError("Volume values contain NaN or infinity")
        spacing = tuple(float(s) for s in spacing)
        if len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
            raise ValueError(f"Volume spacing must be three positive finite mm values, got {spacing}")
        if hu is not None:
            hu = _check_hu(hu, values)
        self.values = values
        self.spacing = spacing
        self.hu = hu
        self._occupancy_cache: dict = {}
        self._padded_cache: tuple | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)

    @property
    def device(self) -> torch.device:
        return self.values.device

    @property
    def extent(self) -> tuple[float, float, float]:
        """Size of the voxel grid in mm along axes (0, 1, 2): shape times spacing."""
        return tuple(n * s for n, s in zip(self.shape, self.spacing))

    def to(self, device) -> "Volume":
        """A copy on ``device`` (gradients flow through the copy as through ``Tensor.to``)."""
        hu = None if self.hu is None else self.hu.to(device)
        return Volume(self.values.to(device), self.spacing, hu=hu)

    def occupancy(self, cell: int) -> torch.Tensor:
        """Empty-space map for the renderer: uint8 (nz, ny, nx), 1 where a cell of ``cell`` voxels
        holds a sample whose 8 trilinear neighbours are not all zero.

        Cell c along an axis covers continuous voxel indices [c*cell - 1, (c+1)*cell - 1); its samples
        read voxels c*cell - 1 ... (c+1)*cell - 1, so the map is a max-pool of the non-zero mask with
        a kernel of cell + 1 voxels and stride cell. Cached per cell size until ``values`` changes.
        """
        key = (cell, self.values._version, self.values.data_ptr())
        cached = self._occupancy_cache.get(key)
        if cached is not None:
            return cached
        with torch.no_grad():
            nonzero = (self.values.detach() != 0).to(torch.float32)[None, None]
            cells = [(n + 1 + cell - 1) // cell for n in self.shape]
            pads = []
            for n, c in zip(reversed(self.shape), reversed(cells)):
                pads += [1, c * cell + 1 - (n + 1)]
            padded = torch.nn.functional.pad(nonzero, pads)
            occ = torch.nn.functional.max_pool3d(padded, kernel_size=cell + 1, stride=cell)[0, 0]
            occ = occ.to(torch.uint8).contiguous()
        self._occupancy_cache = {key: occ}  # drops the maps of older values
        return occ

    def empty_space(self, cell: int) -> torch.Tensor:
        """What empty-space skipping reads: uint8 (nz, ny, nx) over the cells of :meth:`occupancy`,
        0 for an occupied cell, else the Chebyshev distance in cells to the nearest occupied one
        (255 at most). A value d > 0 says every cell within d - 1 cells of this one, on every axis, is
        empty too, so a ray can leap to the exit of that (2d - 1)-cell cube with one probe instead of
        probing each cell of it. Cached with the occupancy until ``values`` changes.
        """
        key = ("empty_space", cell, self.values._version, self.values.data_ptr())
        cached = self._occupancy_cache.get(key)
        if cached is not None:
            return cached
        occupied = self.occupancy(cell).bool()
        with torch.no_grad():
            distance = torch.full(occupied.shape, 255, dtype=torch.uint8, device=occupied.device)
            distance = distance.masked_fill(occupied, 0)
            # After d dilations by a 3 x 3 x 3 max-pool, reached holds the cells within d of an
            # occupied one; those first reached at step d are at distance d. No early exit: testing
            # for one would synchronise with the host (the map is made once per cell size).
            reached = occupied.to(torch.float32)[None, None]
            for d in range(1, min(max(occupied.shape), 255)):
                reached = torch.nn.functional.max_pool3d(reached, kernel_size=3, stride=1, padding=1)
                distance = distance.masked_fill((reached[0, 0] > 0) & (distance == 255), d)
            distance = distance.contiguous()
        self._occupancy_cache[key] = distance
        return distance

    def _padded_values(self, margin: int) -> torch.Tensor:
        """The values with ``margin`` zero voxels on every side, float32 contiguous, detached: what
        the renderer's samplers read, so their 8 corner loads need no bounds checks.

        Cached until ``values`` change: the key holds the tensor itself (so its memory cannot be
        reused by another tensor with the same address), its version counter (bumped by every
        in-place write) and its data pointer (changed by ``.data`` or ``set_`` swaps).
        """
        values = self.values
        key = (margin, values._version, values.data_ptr())
        cached = self._padded_cache
        if cached is not None and cached[0] is values and cached[1] == key:
            return cached[2]
        with torch.no_grad():
            padded = torch.nn.functional.pad(values.detach(), (margin,) * 6).contiguous()
        self._padded_cache = (values, key, padded)
        return padded

    def __repr__(self) -> str:
        hu = ", with HU" if self.hu is not None else ""
        return f"Volume(shape={self.shape}, spacing={self.spacing} mm, device={self.device}{hu})"


def _check_hu(hu, values: torch.Tensor) -> torch.Tensor:
    """``hu`` as a float32 tensor on ``values``' device and grid, or TypeError / ValueError."""
    if isinstance(hu, np.ndarray):
        if hu.dtype != np.float32:
            raise TypeError(f"Volume hu must be float32, got numpy {hu.dtype}; cast explicitly")
        hu = torch.from_numpy(np.ascontiguousarray(hu))
    if not isinstance(hu, torch.Tensor):
        raise TypeError(f"Volume hu must be a torch tensor or numpy array, got {type(hu).__name__}")
    if hu.dtype != torch.float32:
        raise TypeError(f"Volume hu must be float32, got {hu.dtype}; cast explicitly")
    if tuple(hu.shape) != tuple(values.shape):
        raise ValueError(f"Volume hu has shape {tuple(hu.shape)} but values have {tuple(values.shape)}")
    if hu.device != values.device:
        raise ValueError(f"Volume hu is on {hu.device} but values are on {values.device}")
    if not bool(torch.isfinite(hu).all()):
        raise ValueError("Volume hu contains NaN or infinity")
    return hu


def _rotation_x(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*a.shape, 3, 3)


def _rotation_y(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*a.shape, 3, 3)


def _rotation_z(a: torch.Tensor) -> torch.Tensor:
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*a.shape, 3, 3)


def euler_to_matrix(angles_deg: torch.Tensor) -> torch.Tensor:
    """(..., 3) Euler angles (rx, ry, rz) in degrees -> (..., 3, 3) R = Rx(rx) @ Ry(ry) @ Rz(rz).

    >>> euler_to_matrix(torch.tensor([0.0, 0.0, 90.0])).round()
    tensor([[ 0., -1.,  0.],
            [ 1.,  0.,  0.],
            [ 0.,  0.,  1.]])
    """
    a = torch.deg2rad(angles_deg)
    return _rotation_x(a[..., 0]) @ _rotation_y(a[..., 1]) @ _rotation_z(a[..., 2])


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) angles (rx, ry, rz) in degrees with R = Rx Ry Rz.

    ry is returned in [-90, 90]; at ry = +-90 (gimbal lock) rz is set to 0.
    """
    # R = Rx Ry Rz has R[0,2] = sin(ry), R[1,2] = -sin(rx) cos(ry), R[2,2] = cos(rx) cos(ry),
    # R[0,1] = -cos(ry) sin(rz), R[0,0] = cos(ry) cos(rz).
    sy = R[..., 0, 2].clamp(-1.0, 1.0)
    ry = torch.asin(sy)
    rx = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    rz = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    # No branch on the values (a host synchronisation, which a CUDA graph cannot capture): the
    # locked formula is always evaluated, on inputs replaced by (0, 1) where it is not used, so that
    # its gradient there is 0, not 0 * NaN at atan2(0, 0).
    locked = sy.abs() > 1 - 1e-7
    rx_locked = torch.atan2(torch.where(locked, R[..., 2, 1], 0.0), torch.where(locked, R[..., 1, 1], 1.0))
    rx = torch.where(locked, rx_locked, rx)
    rz = torch.where(locked, torch.zeros_like(rz), rz)
    return torch.rad2deg(torch.stack([rx, ry, rz], -1))


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vector (axis times angle, radians) -> (..., 3, 3) rotation (Rodrigues).

    Smooth at zero (a Taylor branch), so it is safe to optimise from the identity.
    """
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta2.clamp_min(1e-30))
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-30))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) rotation vector (radians), angle in [0, pi]."""
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((trace - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(angle)
    small = sin.abs() < 1e-6
    scale = torch.where(small, 0.5 + angle**2 / 12, angle / (2 * sin.where(~small, torch.ones_like(sin))))
    v = w * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
    near_pi = small & (cos < 0)
    if bool(near_pi.any()):
        S = (R + R.transpose(-1, -2)) / 2 - cos[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
        col = S.diagonal(dim1=-2, dim2=-1).argmax(-1)
        axis = torch.gather(S, -1, col[..., None, None].expand(*S.shape[:-1], 1))[..., 0]
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.where((axis * w).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
        v = torch.where(near_pi[..., None], axis * angle[..., None] * sign, v)
    return v


def nonfinite_rows(pose: torch.Tensor) -> list[int]:
    """Batch rows of a (B, 6) pose that hold a NaN or an infinity (in the pose's own dtype)."""
    return (~torch.isfinite(pose.detach())).any(-1).nonzero().flatten().tolist()


def check_pose(pose: torch.Tensor, name: str = "pose", finite: bool = True) -> torch.Tensor:
    """Validate a (B, 6) pose tensor (rx, ry, rz deg; tx, ty, tz mm) and return it.

    Raises TypeError / ValueError naming the problem: not a tensor, wrong shape, not floating point,
    NaN or infinity. No value is clipped. ``finite=False`` leaves out the NaN / infinity test, which
    reads the values (a host sync on CUDA), for a caller that runs it another way.
    """
    if not isinstance(pose, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor of shape (B, 6), got {type(pose).__name__}")
    if pose.ndim != 2 or pose.shape[-1] != 6:
        raise ValueError(f"{name} must have shape (B, 6) = (rx, ry, rz deg, tx, ty, tz mm), got {tuple(pose.shape)}")
    if pose.shape[0] == 0:
        raise ValueError(f"{name} has an empty batch (shape {tuple(pose.shape)})")
    if not pose.is_floating_point():
        raise TypeError(f"{name} must be floating point, got {pose.dtype}")
    if finite and not bool(torch.isfinite(pose.detach()).all()):
        raise ValueError(f"{name} contains NaN or infinity (batch rows {nonfinite_rows(pose)})")
    return pose


def pose_to_rt(pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 6) pose -> rotation (B, 3, 3) and translation (B, 3) mm, differentiable."""
    return euler_to_matrix(pose[:, :3]), pose[:, 3:]


# Half-widths of the uniform pose ranges (degrees for rotations, mm for translations); see NOTES:
# "gao" is Gao et al.'s range, "extended" the paper's harder one.
POSE_RANGES = {
    "gao": (20.0, 30.0),
    "extended": (45.0, 50.0),
}


def sample_poses(
    n: int, pose_range: str = "gao", generator: torch.Generator | None = None, dtype=torch.float32
) -> torch.Tensor:
    """(n, 6) poses drawn uniformly and independently per parameter from a named range.

    ``"gao"``: rotations in [-20, 20] deg, translations in [-30, 30] mm; ``"extended"``: [-45, 45] deg
    and [-50, 50] mm. This is the paper's text (uniform); the authors' generator drew integer
    magnitudes instead (see NOTES). Pass a seeded ``generator`` for reproducible draws (CPU tensor).
    """
    if pose_range not in POSE_RANGES:
        raise ValueError(f"unknown pose range {pose_range!r}: choose one of {sorted(POSE_RANGES)}")
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    rot, trans = POSE_RANGES[pose_range]
    half = torch.tensor([rot] * 3 + [trans] * 3, dtype=dtype)
    return (torch.rand((n, 6), generator=generator, dtype=dtype) * 2 - 1) * half
