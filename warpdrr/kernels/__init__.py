"""The Warp kernels: the ray march (forward, pose adjoint, volume adjoint) and the pose conversion
with its chain rule. Nothing else lives here."""

from .pose import pose_gradient, pose_to_rt
from .raymarch import (
    ADJOINT_BLOCK,
    POSE_ADJOINT_SIZE,
    VOLUME_PAD,
    drr_volume_adjoint,
    forward_kernel,
    pixel_threads,
    pose_adjoint_kernel,
    vec12,
)

__all__ = [
    "ADJOINT_BLOCK",
    "POSE_ADJOINT_SIZE",
    "VOLUME_PAD",
    "drr_volume_adjoint",
    "forward_kernel",
    "pixel_threads",
    "pose_adjoint_kernel",
    "pose_gradient",
    "pose_to_rt",
    "vec12",
]
