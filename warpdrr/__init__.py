"""warpdrr: differentiable DRRs in NVIDIA Warp and 2D/3D pelvis registration.

Conventions (mm, degrees, frames) are documented in :mod:`warpdrr.geometry` and the README.
"""

from .geometry import (
    POSE_RANGES,
    Geometry,
    Volume,
    axis_angle_to_matrix,
    check_pose,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler,
    pose_to_rt,
    sample_poses,
)
from .render import ray_directions, render, render_reference
from .graphed import GraphedLoss, GraphedRenderer
from .io import load_ct
from .phantom import TEST_SUBJECTS, TRAIN_SUBJECTS, pelvis_phantom
from . import metrics, similarity, simulate
from .simulate import simulate_xray
from .register import register

__version__ = "0.1.0"

__all__ = [
    "load_ct",
    "pelvis_phantom",
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    "Geometry",
    "Volume",
    "render",
    "simulate_xray",
    "simulate",
    "GraphedLoss",
    "GraphedRenderer",
    "render_reference",
    "ray_directions",
    "euler_to_matrix",
    "matrix_to_euler",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_to_rt",
    "check_pose",
    "POSE_RANGES",
    "sample_poses",
    "register",
    "similarity",
    "metrics",
]
