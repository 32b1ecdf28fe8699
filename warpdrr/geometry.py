"""C-arm geometry, CT volumes and pose conventions: plain documented types and their checks, no
rendering.

Frames (all lengths in mm, all angles in degrees):

* **Camera frame**: origin at the isocentre, +z from the X-ray source towards the detector (the beam),
  +x along increasing detector column, +y along increasing detector row. The source sits at
  (0, 0, -sid); the detector plane is z = sdd - sid, and the z axis meets it at the principal point,
  from which the detector's centre is offset by (x0, y0) (0 by default; see :class:`Geometry`).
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
from dataclasses import KW_ONLY, dataclass, replace

import numpy as np
import torch

__all__ = [
    "Geometry",
    "Volume",
    "GEOMETRY_PRESETS",
    "euler_to_matrix",
    "matrix_to_euler",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_to_rt",
    "check_pose",
    "POSE_RANGES",
    "sample_poses",
    "perturb_poses",
]


@dataclass(frozen=True)
class Geometry:
    """A pinhole C-arm: point source, flat detector perpendicular to the beam axis.

    Attributes:
        sdd: source-to-detector distance, mm.
        sid: source-to-isocentre distance, mm (the isocentre is the camera frame's origin).
        height: detector rows, pixels. Any positive size, not only multiples of 32.
        width: detector columns, pixels.
        pixel_size: column pitch, mm: the distance between neighbouring columns, along camera +x.
        step: distance between ray samples, mm. Samples sit at the same distances
            ``(k + 0.5) * step`` from the source on every ray, and each contributes ``mu * step``.
        pixel_size_y: row pitch, mm: the distance between neighbouring rows, along camera +y.
            ``None`` (the default) means square pixels; it is stored as ``pixel_size`` then, so the
            attribute is always a float after construction.
        x0, y0: offset, mm, of the detector's centre from the principal point (the foot of the
            perpendicular from the source on the detector plane, which is on the camera's z axis),
            along camera +x and +y. 0 (the default) centres the detector on the beam axis.

    Pixel (row i, column j) is centred at detector point
    ``x = x0 + (j - (width - 1) / 2) * pixel_size``, ``y = y0 + (i - (height - 1) / 2) * pixel_size_y``,
    ``z = sdd - sid``. ``pixel_size_y``, ``x0`` and ``y0`` are keyword-only.
    """

    sdd: float = 1020.0
    sid: float = 800.0
    height: int = 128
    width: int = 128
    pixel_size: float = 2.176
    step: float = 1.0
    _: KW_ONLY
    pixel_size_y: float | None = None
    x0: float = 0.0
    y0: float = 0.0

    def __post_init__(self) -> None:
        if self.pixel_size_y is None:
            object.__setattr__(self, "pixel_size_y", self.pixel_size)
        # Distances: Python, numpy or 0-d tensor numbers, stored as float; sizes stored as int.
        for name in ("sdd", "sid", "pixel_size", "pixel_size_y", "step", "x0", "y0"):
            object.__setattr__(self, name, _distance(f"Geometry.{name}", getattr(self, name), positive=name[0] not in "xy"))
        for name in ("height", "width"):
            object.__setattr__(self, name, _pixel_count(f"Geometry.{name}", getattr(self, name)))
        if self.sid >= self.sdd:
            raise ValueError(
                f"Geometry.sid ({self.sid} mm) must be smaller than sdd ({self.sdd} mm): "
                "the isocentre lies between source and detector"
            )
        # The kernels compute in float32: the detector's extent must be within reach there too.
        for name, size, pitch, offset in (
            ("width", self.width, self.pixel_size, self.x0),
            ("height", self.height, self.pixel_size_y, self.y0),
        ):
            extent = abs(offset) + size * pitch
            if extent > _MAX_DISTANCE:
                raise ValueError(
                    f"Geometry's detector reaches {extent:.3g} mm from the principal point along its {name}, "
                    f"beyond what the float32 kernels can compute with ({_MAX_DISTANCE:.0e} mm)"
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
        """The same C-arm with a detector of ``height x width`` pixels (``width`` defaults to
        ``height``) covering the same field of view: each axis's pitch is scaled by its own ratio
        (``pixel_size * self.width / width`` and ``pixel_size_y * self.height / height``), and the
        detector's centre, hence ``x0`` and ``y0``, stays where it is."""
        height = _pixel_count("with_detector: height", height)
        width = height if width is None else _pixel_count("with_detector: width", width)
        pixel = self.pixel_size * (self.width / width)
        pixel_y = self.pixel_size_y * (self.height / height)
        return replace(self, height=height, width=width, pixel_size=pixel, pixel_size_y=pixel_y)

    @property
    def magnification(self) -> float:
        """sdd / sid: how much an object at the isocentre is enlarged on the detector."""
        return self.sdd / self.sid

    def to_dict(self) -> dict:
        """The fields as a plain dict (JSON-ready), every field included."""
        return {name: getattr(self, name) for name in _GEOMETRY_FIELDS}

    @classmethod
    def from_dict(cls, d: dict) -> "Geometry":
        """The Geometry of a :meth:`to_dict` dict. A dict without ``pixel_size_y``, ``x0`` or ``y0``
        (saved before they existed) gets their defaults: square pixels, a centred detector."""
        missing = [name for name in _GEOMETRY_FIELDS[:6] if name not in d]
        if missing:
            raise ValueError(f"a geometry dict needs {', '.join(missing)} (got keys {sorted(d)})")
        return cls(**{name: d[name] for name in _GEOMETRY_FIELDS if name in d})


# The named C-arm presets the command lines offer (--geometry NAME): name -> Geometry constructor
# taking the ray step in mm.
GEOMETRY_PRESETS = {"paper": Geometry.paper, "prost-code": Geometry.prost_code}

_FLOAT32_MAX = float(np.finfo(np.float32).max)
_FLOAT32_TINY = float(np.finfo(np.float32).tiny)
# The largest distance, mm, the kernels can square (ray lengths) in float32 without overflow.
_MAX_DISTANCE = 1e18


def _number(name: str, value) -> float:
    """``value`` as a Python float: a Python, numpy or 0-d tensor real number (not a bool)."""
    if isinstance(value, torch.Tensor):
        if value.ndim != 0 or value.dtype == torch.bool or value.is_complex():
            raise TypeError(f"{name} must be a number, got a tensor of shape {tuple(value.shape)} and {value.dtype}")
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    return float(value)


def _distance(name: str, value, positive: bool) -> float:
    """``value`` (mm) as a float, or TypeError / ValueError naming ``name``: finite in float32 (what
    the kernels compute in), and positive (not rounding to zero in float32) if ``positive``."""
    number = _number(name, value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number of mm, got {value!r}")
    if positive and number <= 0:
        raise ValueError(f"{name} must be a positive finite number of mm, got {value!r}")
    if abs(number) > _MAX_DISTANCE:
        raise ValueError(
            f"{name} = {number:.3g} mm is beyond what the float32 kernels can compute with "
            f"(|distance| <= {_MAX_DISTANCE:.0e} mm, whose square is within float32's range)"
        )
    if positive and number < _FLOAT32_TINY:
        raise ValueError(f"{name} = {number:.3g} mm rounds to zero in float32, which the kernels compute in")
    return number


def _pixel_count(name: str, value) -> int:
    """``value`` as a positive int (Python, numpy or 0-d integer tensor), or ValueError naming ``name``."""
    if isinstance(value, torch.Tensor) and value.ndim == 0 and not value.is_floating_point() and value.dtype != torch.bool:
        value = value.item()
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value <= 0:
        raise ValueError(f"{name} must be a positive integer number of pixels, got {value!r}")
    return int(value)


# Geometry's fields in order; the first six are required in a dict, the last three optional.
_GEOMETRY_FIELDS = ("sdd", "sid", "height", "width", "pixel_size", "step", "pixel_size_y", "x0", "y0")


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
        values = _float32_tensor(values, "Volume values")
        if values.ndim != 3:
            raise ValueError(f"Volume values must have shape (D, H, W), got {tuple(values.shape)}")
        if values.numel() == 0:
            raise ValueError(f"Volume is empty: shape {tuple(values.shape)}")
        if not bool(torch.isfinite(values.detach()).all()):
            raise ValueError("Volume values contain NaN or infinity")
        spacing = check_spacing(spacing, "Volume spacing")
        if hu is not None:
            hu = _check_hu(hu, values)
        self.values = values
        self.spacing = spacing
        self.hu = hu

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

    def __repr__(self) -> str:
        hu = ", with HU" if self.hu is not None else ""
        return f"Volume(shape={self.shape}, spacing={self.spacing} mm, device={self.device}{hu})"


def check_spacing(spacing, name: str = "spacing") -> tuple[float, float, float]:
    """``spacing`` (voxel size in mm along axes 0, 1, 2) as three floats, or TypeError / ValueError
    naming ``name`` unless it is three positive finite numbers."""
    try:
        values = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be three positive mm values, got {spacing!r}") from None
    if len(values) != 3 or not all(math.isfinite(s) and s > 0 for s in values):
        raise ValueError(f"{name} must be three positive finite mm values, got {spacing!r}")
    return values


def _float32_tensor(x, name: str) -> torch.Tensor:
    """``x``, a float32 torch tensor or numpy array, as a tensor (sharing a numpy array's memory where
    it is contiguous), or TypeError naming ``name``: no silent casts."""
    if isinstance(x, np.ndarray):
        if x.dtype != np.float32:
            raise TypeError(f"{name} must be float32, got numpy {x.dtype}; cast explicitly")
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor or numpy array, got {type(x).__name__}")
    if x.dtype != torch.float32:
        raise TypeError(f"{name} must be float32, got {x.dtype}; cast explicitly")
    return x


def _check_hu(hu, values: torch.Tensor) -> torch.Tensor:
    """``hu`` as a float32 tensor on ``values``' device and grid, or TypeError / ValueError."""
    hu = _float32_tensor(hu, "Volume hu")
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


def check_scene(volume: "Volume", geometry: Geometry) -> None:
    """TypeError unless ``volume`` is a :class:`Volume` and ``geometry`` a :class:`Geometry`."""
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")


def check_render_inputs(
    volume: "Volume", pose: torch.Tensor, geometry: Geometry, finite: bool = True, value_bytes: int = 4
) -> None:
    """What every renderer checks of its inputs: :func:`check_scene`, the pose on the volume's
    device, :func:`check_pose`, :func:`check_step` and :func:`check_render_size` (images of
    ``value_bytes`` per pixel), and last, if ``finite``, that the pose is finite (which reads it)."""
    check_scene(volume, geometry)
    if isinstance(pose, torch.Tensor) and pose.device != volume.device:
        raise ValueError(
            f"pose is on {pose.device} but the volume is on {volume.device}: move one with .to(device)"
        )
    check_pose(pose, finite=False)
    check_step(geometry, volume.shape, volume.spacing)
    check_render_size(pose.shape[0], geometry, value_bytes=value_bytes)
    if finite:
        check_pose(pose)


# The finest ray step, as a fraction of the smallest voxel side. The interpolant is linear between
# voxel centres, so a hundred samples per voxel already sum it as a four times finer step does, to
# 5e-7 relative (tests/test_render.py's blob, float64); a finer step (a typo such as 1e-6 mm) would
# only run for hours.
MIN_STEP_PER_VOXEL = 0.01


def check_step(geometry: Geometry, shape: tuple, spacing: tuple) -> None:
    """ValueError unless ``geometry.step`` samples a volume of ``shape`` voxels and ``spacing`` mm:
    every ray through the volume's centre gets at least two samples (it crosses the support, the
    voxel box grown by one voxel, over at least its smallest side), the step is at least
    :data:`MIN_STEP_PER_VOXEL` of the smallest voxel side, and no ray gets more than 2**31 samples
    (the kernels count them in int32)."""
    sides = [(n + 1) * d for n, d in zip(shape, spacing)]
    if geometry.step > min(sides) / 2:
        raise ValueError(
            f"Geometry.step = {geometry.step:g} mm is too large for this volume: rays through it may get "
            f"no or one sample (its support is {' x '.join(f'{side:g}' for side in sides)} mm); "
            f"use a step of at most {min(sides) / 2:g} mm, e.g. the voxel size"
        )
    finest = MIN_STEP_PER_VOXEL * min(spacing)
    if geometry.step < finest * (1 - 1e-9):  # the bound itself passes, whatever the float rounding
        raise ValueError(
            f"Geometry.step = {geometry.step:g} mm is too small for this volume: under "
            f"{MIN_STEP_PER_VOXEL:g} of its smallest voxel ({min(spacing):g} mm) a finer step adds no accuracy "
            f"and only work; use at least {finest:g} mm, e.g. the voxel size"
        )
    longest = math.sqrt(sum(side * side for side in sides))
    if longest / geometry.step >= 2**31 - 2:
        raise ValueError(
            f"Geometry.step = {geometry.step:g} mm is too small for this volume: its longest ray would get "
            f"{longest / geometry.step:.3g} samples, more than the kernels' 2**31"
        )


# The largest image, in bytes, a renderer allocates; larger requests raise ValueError before any
# allocation. Raise it (``warpdrr.geometry.max_render_bytes = ...``) to render larger images.
max_render_bytes = 16 * 2**30


def check_render_size(batch: int, geometry: Geometry, channels: int = 1, value_bytes: int = 4, what: str = "render") -> None:
    """ValueError, before anything is allocated, if ``batch`` images of ``channels`` channels on
    ``geometry``'s detector, at ``value_bytes`` per pixel, exceed ``max_render_bytes``."""
    size = batch * channels * geometry.height * geometry.width * value_bytes
    if size > max_render_bytes:
        shape = (batch, channels, geometry.height, geometry.width) if channels != 1 else (batch, geometry.height, geometry.width)
        raise ValueError(
            f"{what} would allocate {size / 2**30:.1f} GiB for images of shape {shape}, above "
            f"warpdrr.geometry.max_render_bytes ({max_render_bytes / 2**30:.1f} GiB): use a smaller detector "
            "or batch, or raise that limit"
        )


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
    return _uniform_offsets((n, 6), rot, trans, generator, dtype)


def perturb_poses(
    poses: torch.Tensor, rot_deg: float, trans_mm: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(B, 6) ``poses`` plus offsets drawn uniformly and independently per parameter, within
    +-``rot_deg`` for each rotation (deg) and +-``trans_mm`` for each translation (mm): starts near
    a known pose, where an initializer leaves a case. The offsets are drawn on the CPU in the poses'
    dtype (pass a seeded CPU ``generator`` for reproducible draws) and moved to their device.
    """
    check_pose(poses, "poses")
    for name, value in (("rot_deg", rot_deg), ("trans_mm", trans_mm)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    offsets = _uniform_offsets(poses.shape, rot_deg, trans_mm, generator, poses.dtype)
    return poses + offsets.to(poses.device)


def _uniform_offsets(shape, rot_deg: float, trans_mm: float, generator, dtype) -> torch.Tensor:
    """(n, 6) CPU draws, uniform and independent per parameter, within +-``rot_deg`` (the three
    rotations, deg) and +-``trans_mm`` (the three translations, mm)."""
    half = torch.tensor([float(rot_deg)] * 3 + [float(trans_mm)] * 3, dtype=dtype)
    return (2 * torch.rand(shape, generator=generator, dtype=dtype) - 1) * half
