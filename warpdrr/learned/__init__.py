"""Learned-similarity pose estimators: MICCAI (Gao et al. 2020, ProST embedding) and TMI (Gao et al. 2023).

* :mod:`~warpdrr.learned.models`: the networks (:class:`MiccaiSimilarity`, :class:`TmiSimilarity`) and
  :func:`project` (multi-channel projection through :func:`warpdrr.render`).
* :mod:`~warpdrr.learned.geodesic`: the training target, :func:`geodesic_direction` and
  :func:`direction_loss`, in the coordinates :func:`warpdrr.register` optimises.
* :mod:`~warpdrr.learned.train`: :class:`LearnConfig` and :func:`train` (``warpdrr-learn train``).
* :mod:`~warpdrr.learned.checkpoint`: :func:`save_model` / :func:`load_model` (safetensors + JSON,
  the initializer's format; no code runs on load) and :func:`default_checkpoint`.

Registration with them: ``warpdrr.register(volume, target, geometry, init, method="miccai")`` (or
``"tmi"``), see :mod:`warpdrr.register.learned_methods`; what differs from the original methods is in
docs/learned_similarity.md.
"""

from .checkpoint import CHECKPOINT_DIR, KIND, default_checkpoint, load_model, save_model
from .geodesic import direction_loss, geodesic_direction
from .models import MODELS, LearnedSimilarity, MiccaiSimilarity, TmiSimilarity, build_model, project
from .train import LearnConfig, evaluate, pose_gradient, projection_geometry, train

__all__ = [
    "CHECKPOINT_DIR",
    "KIND",
    "default_checkpoint",
    "load_model",
    "save_model",
    "direction_loss",
    "geodesic_direction",
    "MODELS",
    "LearnedSimilarity",
    "MiccaiSimilarity",
    "TmiSimilarity",
    "build_model",
    "project",
    "LearnConfig",
    "train",
    "evaluate",
    "pose_gradient",
    "projection_geometry",
]
