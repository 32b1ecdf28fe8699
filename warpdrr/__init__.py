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
    perturb_poses,
    pose_to_rt,
    sample_poses,
)
from .reference import ray_directions, render_reference
from .render import render, render_channels
from .graphed import GraphedLoss, GraphedRenderer
from .io import load_ct
from .io.xray import read_xray
from .labels import LabelMap, label_mask, project_labels
from .phantom import TEST_SUBJECTS, TRAIN_SUBJECTS, pelvis_phantom
from . import geometry, interchange, metrics, similarity, simulate
from .simulate import simulate_xray
from .register import register, register_best_of

__version__ = "0.1.0"

__all__ = [
    "load_ct",
    "read_xray",
    "LabelMap",
    "project_labels",
    "label_mask",
    "pelvis_phantom",
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    *geometry.__all__,
    "render",
    "render_channels",
    "simulate_xray",
    "simulate",
    "GraphedLoss",
    "GraphedRenderer",
    "render_reference",
    "ray_directions",
    "register",
    "register_best_of",
    "similarity",
    "metrics",
    "interchange",
]
