"""The Warp kernels: the ray march (forward, four-channel forward, pose adjoint, volume adjoint), the
pose conversion (a function every ray-march thread calls) with its chain rule, and the poses' NaN
test. Nothing else lives here."""

from .pose import POSE_ADJOINT_SIZE, clear_if_not_finite, pose_gradient, pose_rt, vec12
from .raymarch import (
    ADJOINT_BLOCK,
    CHANNELS_PER_MARCH,
    SEGMENT,
    VOLUME_PAD,
    drr_volume_adjoint,
    forward_channels_kernel,
    forward_kernel,
    forward_segments_kernel,
    pixel_threads,
    pose_adjoint_kernel,
    segments_per_ray,
    sum_segments,
)

__all__ = [
    "ADJOINT_BLOCK",
    "CHANNELS_PER_MARCH",
    "POSE_ADJOINT_SIZE",
    "SEGMENT",
    "VOLUME_PAD",
    "clear_if_not_finite",
    "drr_volume_adjoint",
    "forward_channels_kernel",
    "forward_kernel",
    "forward_segments_kernel",
    "pixel_threads",
    "pose_adjoint_kernel",
    "pose_gradient",
    "pose_rt",
    "segments_per_ray",
    "sum_segments",
    "vec12",
]
