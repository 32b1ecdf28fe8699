"""Model checkpoint files, shared by init_net (the initializer) and warpdrr.learned (learned
similarities): safetensors tensors + JSON metadata in the safetensors header; no code runs on load.

The metadata key and format tag say "init_net" because the first shipped files were written under
that name; they stay so that those files keep loading.

Weight storage formats (``metadata["storage"]["format"]``):

* ``"fp32"``: every tensor as trained.
* ``"fp16"``: conv / linear weights (tensors of 2 or more dimensions) in float16, the rest float32.
* ``"int8"``: conv / linear weights quantised symmetrically per output channel,
  ``w ~= q * scale[c]`` with ``q = round(w / scale[c])`` in int8 [-127, 127] and
  ``scale[c] = max |w[c]| / 127`` (float32), stored as ``"<name>:int8"`` and ``"<name>:scale"``;
  biases, batch-norm parameters and statistics in float32. About 1 byte per parameter: 11.2 MB for
  ResNet-18. Rounding a float-trained ResNet-18 this way moves its pose predictions by tenths of a
  degree / mm, so :mod:`init_net.train` ends int8 runs with quantisation-aware epochs
  (:func:`int8_weights`): the weights it saves already lie on the int8 grid and storing them is
  exact up to float rounding.

Loading dequantises everything to float32.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

__all__ = [
    "STORAGE_FORMATS",
    "METADATA_KEY",
    "FORMAT_TAG",
    "quantize_state",
    "dequantize_state",
    "write_checkpoint",
    "read_checkpoint",
    "int8_weights",
    "measure_storage",
    "stored_bytes",
    "describe_checkpoint",
    "git_commit",
]

STORAGE_FORMATS = ("int8", "fp16", "fp32")
METADATA_KEY = "init_net"
FORMAT_TAG = "init_net-checkpoint/1"
_INT8 = ":int8"
_SCALE = ":scale"


def _quantisable(name: str, tensor: torch.Tensor) -> bool:
    return name.endswith(".weight") and tensor.ndim >= 2 and tensor.is_floating_point()


def quantisable_layers(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the conv / linear weights that int8 / fp16 storage compresses."""
    return [k for k, v in state.items() if _quantisable(k, v)]


def quantize_int8(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric per-output-channel int8: returns (q int8 like w, scale float32 (out_channels,))."""
    w = w.detach().to(torch.float32)
    peak = w.flatten(1).abs().amax(1)
    # An all-zero channel (e.g. a zero-initialised PE filter) gets scale 1 and q = 0: exact.
    scale = torch.where(peak > 0, peak / 127.0, torch.ones_like(peak))
    q = torch.round(w / scale.view(-1, *[1] * (w.ndim - 1))).clamp(-127, 127).to(torch.int8)
    return q.contiguous(), scale.contiguous()


def quantize_state(state: dict[str, torch.Tensor], storage: str = "int8") -> dict[str, torch.Tensor]:
    """state dict -> the tensors written to the file under ``storage`` (see the module docstring)."""
    if storage not in STORAGE_FORMATS:
        raise ValueError(f"unknown weight storage {storage!r}: choose one of {STORAGE_FORMATS}")
    out: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        t = t.detach().cpu()
        if storage != "fp32" and _quantisable(name, t):
            if storage == "fp16":
                out[name] = t.to(torch.float16).contiguous()
            else:
                q, scale = quantize_int8(t)
                out[name + _INT8] = q
                out[name + _SCALE] = scale
        else:
            out[name] = t.to(torch.float32).contiguous() if t.is_floating_point() else t.contiguous()
    return out


def dequantize_state(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """File tensors -> float32 state dict (inverse of :func:`quantize_state` up to its rounding)."""
    state: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        if name.endswith(_SCALE):
            if name[: -len(_SCALE)] + _INT8 not in tensors:
                raise ValueError(f"checkpoint has {name!r} without its int8 weights")
            continue
        if name.endswith(_INT8):
            base = name[: -len(_INT8)]
            scale = tensors.get(base + _SCALE)
            if scale is None:
                raise ValueError(f"checkpoint has int8 weights {name!r} without their scales")
            if t.dtype != torch.int8 or scale.ndim != 1 or scale.shape[0] != t.shape[0]:
                raise ValueError(f"checkpoint tensor {name!r}: bad int8 layout {t.dtype} {tuple(t.shape)}")
            state[base] = t.to(torch.float32) * scale.to(torch.float32).view(-1, *[1] * (t.ndim - 1))
        else:
            state[name] = t.to(torch.float32) if t.is_floating_point() else t
    return state


def stored_bytes(tensors: dict[str, torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors.values())


def write_checkpoint(path, tensors: dict[str, torch.Tensor], metadata: dict) -> Path:
    """Write ``tensors`` and ``metadata`` (JSON in the safetensors header, key ``"init_net"``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {METADATA_KEY: json.dumps(metadata, sort_keys=True)}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=header)
    tmp.replace(path)  # atomic: a crash mid-write never leaves a truncated checkpoint behind
    return path


def read_checkpoint(path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) from an init_net checkpoint; FileNotFoundError / ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no init_net checkpoint at {path}")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file (corrupt or truncated?): {exc}") from exc
    if METADATA_KEY not in header:
        raise ValueError(f"{path} is a safetensors file but not an init_net checkpoint (no '{METADATA_KEY}' metadata)")
    try:
        metadata = json.loads(header[METADATA_KEY])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: the init_net metadata is not valid JSON: {exc}") from exc
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT_TAG:
        raise ValueError(f"{path}: unsupported checkpoint format {metadata.get('format') if isinstance(metadata, dict) else metadata!r}, expected {FORMAT_TAG!r}")
    return tensors, metadata


def describe_checkpoint(path, history: bool = False) -> str:
    """A checkpoint's metadata as indented JSON (the ``info`` commands), without the per-epoch
    history unless ``history``."""
    _, meta = read_checkpoint(path)
    if not history:
        meta.pop("history", None)
    return json.dumps(meta, indent=1, sort_keys=True)


@contextmanager
def _exact_fp32():
    """Disable TF32 so the fp32-vs-stored comparison measures storage, not TF32 rounding."""
    saved = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


@contextmanager
def int8_weights(model):
    """Temporarily replace every conv / linear weight of ``model`` by its int8 storage value
    ``q * scale`` (in place, same tensors); the original values come back on exit.

    Quantisation-aware training runs forward and backward inside this context and the optimizer
    step outside it: the gradient is taken at the stored weights and applied to the float weights
    (the straight-through estimator), so the network is trained as it will be stored.
    """
    saved = {}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if _quantisable(name, p):
                saved[name] = p.detach().clone()
                # The same values as quantize_int8's q * scale, computed in place in float32 (fewer
                # kernels per step than building the int8 tensor).
                peak = p.abs().amax(dim=tuple(range(1, p.ndim)), keepdim=True)
                scale = torch.where(peak > 0, peak / 127.0, torch.ones_like(peak))
                p.div_(scale).round_().clamp_(-127, 127).mul_(scale)
    try:
        yield model
    finally:
        with torch.no_grad():
            params = dict(model.named_parameters())
            for name, value in saved.items():
                params[name].copy_(value)


def _max_delta(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    d = (a - b).abs()
    return float(d[:, :3].max()), float(d[:, 3:].max())


def measure_storage(model, evaluate, storage: str = "int8", bound: tuple[float, float] = (0.1, 0.1)) -> dict:
    """How much storing ``model``'s weights as ``storage`` changes its predictions.

    Args:
        model: the trained :class:`init_net.Initializer` (not modified).
        evaluate: ``evaluate(m) -> (N, 6)`` predictions (deg, mm) of a model ``m`` on validation images.
        storage: "int8", "fp16" or "fp32".
        bound: (deg, mm) limits on the max abs change.

    Returns:
        dict with ``format``, ``max_delta_deg``, ``max_delta_mm`` (max abs over the N images and the
        three rotations / translations, TF32 off), ``bound_deg``, ``bound_mm``, ``bound_met``,
        ``bytes`` (tensor payload), ``n_images``.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tensors = quantize_state(state, storage)
    probe = copy.deepcopy(model)
    probe.load_state_dict(dequantize_state(tensors))
    with _exact_fp32():
        reference = evaluate(model)
        delta = _max_delta(evaluate(probe), reference)
    met = all(math.isfinite(d) for d in delta) and delta[0] < bound[0] and delta[1] < bound[1]
    return {
        "format": storage,
        "max_delta_deg": delta[0],
        "max_delta_mm": delta[1],
        "bound_deg": bound[0],
        "bound_mm": bound[1],
        "bound_met": bool(met),
        "bytes": stored_bytes(tensors),
        "n_images": int(reference.shape[0]),
    }


def git_commit() -> str | None:
    """HEAD of the repository this package lives in, with "-dirty" if init_net/ or warpdrr/ differ
    (recorded in checkpoints' metadata)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "init_net", "warpdrr"],
            cwd=root, capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None
