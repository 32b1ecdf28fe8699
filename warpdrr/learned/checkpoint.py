"""Checkpoints of the learned similarities: the initializer's format (safetensors + JSON metadata in
the header, :mod:`warpdrr.checkpoint`), so loading runs no code and int8 / fp16 / fp32 storage works
the same way. What marks a learned-similarity file is ``metadata["kind"] == KIND``; the metadata also
holds the model config, the geometry it was trained for and how it was trained.

Default files: ``warpdrr/learned/checkpoints/<method>.safetensors`` (with a ``.json`` copy of the
metadata beside it), made by ``warpdrr-learn train --method <method>``.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .. import checkpoint as ckpt

from ..geometry import Geometry
from .models import LearnedSimilarity, build_model

__all__ = ["KIND", "CHECKPOINT_DIR", "default_checkpoint", "save_model", "load_model", "train_command"]

KIND = "warpdrr-learned-similarity/1"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def default_checkpoint(method: str) -> Path:
    """Where the shipped checkpoint of ``method`` lives: ``CHECKPOINT_DIR / "<method>.safetensors"``."""
    return CHECKPOINT_DIR / f"{method}.safetensors"


def train_command(method: str) -> str:
    """The command that makes the default checkpoint (quoted in error messages)."""
    return f"warpdrr-learn train --method {method} --device cuda --time-budget 240 --out {CHECKPOINT_DIR}"


def save_model(model: LearnedSimilarity, path, metadata: dict, storage: str = "fp16") -> Path:
    """Write ``model`` and ``metadata`` (which must hold ``projection_geometry``) to ``path``.

    ``storage``: "fp32", "fp16" or "int8" (see :mod:`warpdrr.checkpoint`). A ``.json`` copy of the
    metadata is written beside the file and the full metadata is left in ``model.metadata``. Returns the path.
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
    path = ckpt.write_checkpoint(path, tensors, meta)
    model.metadata = meta
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return path


def load_model(path, device="cpu", method: str | None = None) -> tuple[LearnedSimilarity, dict]:
    """(model in eval mode on ``device`` with weights dequantised to float32, metadata).

    Raises FileNotFoundError (with the command that makes it) for a missing file and ValueError for a
    file that is corrupt, not a learned-similarity checkpoint, or (with ``method``) of another method.
    """
    path = Path(path)
    if not path.is_file():
        name = method or "<method>"
        raise FileNotFoundError(
            f"no learned-similarity checkpoint at {path}; make one with\n  {train_command(name)}\n"
            "or pass checkpoint=<path> to warpdrr.register"
        )
    tensors, meta = ckpt.read_checkpoint(path)
    if meta.get("kind") != KIND:
        raise ValueError(f"{path} is an init_net checkpoint of kind {meta.get('kind', 'initializer')!r}, not {KIND!r}")
    if method is not None and meta.get("method") != method:
        raise ValueError(f"{path} holds a {meta.get('method')!r} similarity, not {method!r}")
    try:
        model = build_model(meta["method"], meta["model_config"])
        Geometry.from_dict(meta["projection_geometry"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: checkpoint metadata lacks a field the model needs: {exc}") from exc
    try:
        model.load_state_dict(ckpt.dequantize_state(tensors), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit the {meta['method']} model {meta['model_config']}: {exc}") from exc
    model.metadata = meta
    return model.to(torch.device(device)).eval(), meta
