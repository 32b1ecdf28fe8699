"""The Warp ray-march kernels (forward, pose adjoint, volume adjoint). Nothing else lives here."""

from .raymarch import POSE_ADJOINT_SIZE, drr_forward, drr_pose_adjoint, drr_volume_adjoint, vec12

__all__ = ["POSE_ADJOINT_SIZE", "drr_forward", "drr_pose_adjoint", "drr_volume_adjoint", "vec12"]
