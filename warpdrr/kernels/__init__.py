"""The Warp ray-march kernels (forward, pose adjoint, volume adjoint). Nothing else lives here."""

from .raymarch import (
    POSE_ADJOINT_SIZE,
    VOLUME_PAD,
    drr_volume_adjoint,
    forward_kernel,
    pose_adjoint_kernel,
    vec12,
)

__all__ = [
    "POSE_ADJOINT_SIZE",
    "VOLUME_PAD",
    "drr_volume_adjoint",
    "forward_kernel",
    "pose_adjoint_kernel",
    "vec12",
]
