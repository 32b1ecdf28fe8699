"""Checkpoints of the learned similarities: the initializer's format (safetensors + JSON metadata in
the header, :mod:`warpdrr.checkpoint`), so loading runs no code and int8 / fp16 / fp32 storage works
the same way. What marks a learned-similarity file is ``metadata["kind"] == KIND``; the metadata also
holds the model config, the geometry it was trained for and how it was trained.

Shipped files: ``warpdrr/learned/checkpoints/<method>.safetensors`` with a ``.json`` copy of the
metadata beside it that records the file's SHA-256 (checked on every load, see
:mod:`warpdrr.checkpoint`). ``warpdrr-learn train --method <method>`` makes new ones in a folder of
the user's; nothing writes into the package.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from .. import checkpoint as ckpt
from ..geometry import POSE_RANGES
from .models import MODELS, LearnedSimilarity, build_model

__all__ = ["KIND", "CHECKPOINT_DIR", "default_checkpoint", "save_model", "load_model", "check_metadata", "train_command"]

KIND = "warpdrr-learned-similarity/1"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def default_checkpoint(method: str) -> Path:
    """Where the shipped checkpoint of ``method`` lives: ``CHECKPOINT_DIR / "<method>.safetensors"``."""
    return CHECKPOINT_DIR / f"{method}.safetensors"


def train_command(method: str) -> str:
    """The command that trains a checkpoint of ``method`` (quoted in error messages)."""
    return f"warpdrr-learn train --method {method} --device cuda --time-budget 240"


def save_model(model: LearnedSimilarity, path, metadata: dict, storage: str = "fp16", *, overwrite: bool = False) -> Path:
    """Write ``model`` and ``metadata`` (which must hold ``projection_geometry``) to ``path``.

    ``storage``: "fp32", "fp16" or "int8" (see :mod:`warpdrr.checkpoint`). The file and its ``.json``
    copy of the metadata (with the file's SHA-256) are written by
    :func:`warpdrr.checkpoint.write_checkpoint`: atomically, never into the package, never over an
    existing file unless ``overwrite``. The full metadata is left in ``model.metadata``. Returns the path.
    """
    if "projection_geometry" not in metadata:
        raise ValueError("metadata must hold 'projection_geometry' (Geometry.to_dict() of the projection)")
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tensors = ckpt.quantize_state(state, storage)
    meta = dict(metadata)
    meta.update(
        format=ckpt.FORMAT_TAG, kind=KIND, method=model.method, model_config=model.config,
        storage={**dict(meta.get("storage") or {}), "format": storage, "bytes": ckpt.stored_bytes(tensors)},
    )
    path = ckpt.write_checkpoint(path, tensors, meta, overwrite=overwrite)
    model.metadata = meta
    return path


def check_metadata(meta: dict, path) -> None:
    """Validate a learned-similarity checkpoint's metadata (ValueError naming the file and field).

    Checks the method and model config, that ``projection_geometry`` (and ``target_geometry`` when
    present) are valid C-arms showing the same field of view from the same source, that a TMI
    scorer reads images of the projection's size, that the gradient scales the registration derives
    its step sizes from are positive, and that the pose ranges are known names.
    """
    fields = ckpt.MetadataFields(meta, path)
    method = fields.get("method", str, choices=sorted(MODELS))
    config = fields.get("model_config", dict)
    proj = fields.geometry("projection_geometry")
    target = fields.geometry("target_geometry", optional=True)
    if target is not None:
        seen = target.with_detector(proj.height, proj.width)
        differ = [k for k in ("sdd", "sid", "pixel_size") if not math.isclose(getattr(seen, k), getattr(proj, k), rel_tol=1e-6)]
        if differ:
            fields.fail(
                "projection_geometry",
                f"({proj.height} x {proj.width} px of {proj.pixel_size} mm) does not show the field of view of "
                f"target_geometry ({target.height} x {target.width} px of {target.pixel_size} mm): {', '.join(differ)} differ",
            )
    if method == "tmi" and "image_size" in config and list(config["image_size"]) != [proj.height, proj.width]:
        fields.fail("model_config.image_size", f"is {config['image_size']} but the projection is {proj.height} x {proj.width}")
    fields.positive("gradient_scale.rot_per_rad", optional=True)
    fields.positive("gradient_scale.trans_per_mm", optional=True)
    for key in ("pose_range", "offset_range"):
        fields.get(key, str, choices=sorted(POSE_RANGES), optional=True)


def load_model(path, device="cpu", method: str | None = None) -> tuple[LearnedSimilarity, dict]:
    """(model in eval mode on ``device`` with weights dequantised to float32, metadata).

    Raises FileNotFoundError (with the command that makes it) for a missing file and ValueError for a
    file that is corrupt, edited (a shipped one), not a learned-similarity checkpoint, of another
    method (with ``method``), or whose metadata fails :func:`check_metadata` or whose tensors are not
    finite (:func:`warpdrr.checkpoint.read_checkpoint`).
    """
    path = Path(path)
    if not path.is_file():
        name = method or "<method>"
        raise FileNotFoundError(
            f"no learned-similarity checkpoint at {path}; make one with\n  {train_command(name)}\n"
            "and pass checkpoint=<the .safetensors it writes> to warpdrr.register"
        )
    tensors, meta = ckpt.read_checkpoint(path)
    if meta.get("kind") != KIND:
        raise ValueError(f"{path} is an init_net checkpoint of kind {meta.get('kind', 'initializer')!r}, not {KIND!r}")
    if method is not None and meta.get("method") != method:
        raise ValueError(f"{path} holds a {meta.get('method')!r} similarity, not {method!r}")
    check_metadata(meta, path)
    model = build_model(meta["method"], meta["model_config"])
    try:
        model.load_state_dict(ckpt.dequantize_state(tensors), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit the {meta['method']} model {meta['model_config']}: {exc}") from exc
    model.metadata = meta
    return model.to(torch.device(device)).eval(), meta
