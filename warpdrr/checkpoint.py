"""Model checkpoint files, shared by init_net (the initializer) and warpdrr.learned (learned
similarities): safetensors tensors + JSON metadata in the safetensors header; no code runs on load.

Both kinds of checkpoint carry the metadata key and format tag "init_net"; the shipped files of
both kinds are written under it.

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

What loading checks (:func:`read_checkpoint`), so that a corrupt or edited file never loads silently:

* Integrity. :func:`write_checkpoint` stores a SHA-256 of the metadata and tensors in the header
  (key ``"init_net_sha256"``) and writes a ``.json`` copy of the metadata beside the file holding the
  file's own SHA-256 (key ``"sha256"``). A shipped checkpoint (one inside the installed package)
  must match the SHA-256 in its ``.json``: a mismatch, or a missing ``.json``, is an error. A user's
  file must match whichever of the two it has (a missing ``.json`` is fine): a mismatch means the
  file is corrupt or was changed after it was written, and it is refused. A copy of a shipped file
  without its ``.json`` has neither (the shipped files carry no header digest), so for it only the
  value checks below remain.
* Values. Every tensor is finite (NaN or infinite weights, scales or statistics are an error), the
  storage format is a known one and matches the tensors, and the loaders check their own fields
  through :class:`MetadataFields` (types, known values, geometry positive, fields that must agree).

Writing goes through :mod:`warpdrr.outputs`: checked first, atomic, mode 0644, never into the
installed package, never over an existing file unless asked.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import subprocess
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .outputs import atomic_write, atomic_write_text, check_output, package_folders

__all__ = [
    "STORAGE_FORMATS",
    "METADATA_KEY",
    "DIGEST_KEY",
    "FORMAT_TAG",
    "MetadataFields",
    "sidecar_path",
    "sha256_file",
    "is_shipped",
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
DIGEST_KEY = "init_net_sha256"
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


def sidecar_path(path) -> Path:
    """The ``.json`` copy of a checkpoint's metadata beside it (``x.safetensors`` -> ``x.json``)."""
    return Path(path).with_suffix(".json")


def sha256_file(path) -> str:
    """SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def is_shipped(path) -> bool:
    """Whether ``path`` lies inside the installed warpdrr or init_net package (a shipped file)."""
    resolved = Path(path).resolve()
    return any(folder in resolved.parents for folder in package_folders())


def _content_digest(metadata_json: str, tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the metadata string as stored and every tensor's name, dtype, shape and bytes."""
    h = hashlib.sha256(metadata_json.encode("utf-8"))
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode("utf-8"))
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _check_finite(tensors: dict[str, torch.Tensor], where: str) -> None:
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise ValueError(f"{where}: tensor {name!r} holds {bad} NaN or infinite values")


def write_checkpoint(path, tensors: dict[str, torch.Tensor], metadata: dict, *, overwrite: bool = False) -> Path:
    """Write ``tensors`` and ``metadata`` to ``path`` (``.safetensors``) and the metadata's ``.json``
    copy beside it (with the file's SHA-256); returns ``path``.

    The metadata is JSON in the safetensors header (key ``"init_net"``) with a digest of metadata and
    tensors (key ``"init_net_sha256"``). Both files go through :func:`warpdrr.outputs.check_output`
    and :func:`~warpdrr.outputs.atomic_write`: ValueError, before anything is written, for a place
    inside the installed package, a missing folder, or an existing file (unless ``overwrite``), and
    for non-finite tensors (a diverged training run is not saved as a model).
    """
    path = check_output(path, suffixes=(".safetensors",), overwrite=overwrite, what="checkpoint")
    sidecar = check_output(sidecar_path(path), suffixes=(".json",), overwrite=overwrite, what="checkpoint metadata")
    if "sha256" in metadata:
        raise ValueError("checkpoint metadata must not hold the key 'sha256' (the .json copy records the file's there)")
    _check_finite(tensors, f"checkpoint {str(path)!r} not written")
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    text = json.dumps(metadata, sort_keys=True)
    header = {METADATA_KEY: text, DIGEST_KEY: _content_digest(text, tensors)}

    def write(tmp: Path) -> None:
        save_file(tensors, str(tmp), metadata=header)
        # The .json lands first and the checkpoint last, so whoever finds the checkpoint finds both.
        copy_ = {**metadata, "sha256": sha256_file(tmp)}
        atomic_write_text(sidecar, json.dumps(copy_, indent=1, sort_keys=True) + "\n", overwrite=overwrite)

    return atomic_write(path, write, overwrite=overwrite)


def _integrity_problem(path: Path, shipped: bool, message: str) -> None:
    if shipped:
        raise ValueError(f"shipped checkpoint {path}: {message}; reinstall the package")
    raise ValueError(f"checkpoint {path}: {message}; it is corrupt or was edited, so it is not loaded")


def _verify_integrity(path: Path, header: dict, tensors: dict[str, torch.Tensor]) -> None:
    """The SHA-256 checks of the module docstring."""
    shipped = is_shipped(path)
    sidecar = sidecar_path(path)
    recorded = None
    if sidecar.is_file():
        try:
            recorded = json.loads(sidecar.read_text(encoding="utf-8")).get("sha256")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as exc:
            _integrity_problem(path, shipped, f"its metadata copy {sidecar.name} is unreadable ({exc})")
            recorded = None
        if recorded is not None and not (isinstance(recorded, str) and len(recorded) == 64):
            _integrity_problem(path, shipped, f"{sidecar.name} holds no valid SHA-256 (got {recorded!r})")
            recorded = None
    if recorded is None and shipped:
        raise ValueError(f"shipped checkpoint {path} has no SHA-256 recorded in {sidecar.name}; reinstall the package")
    if recorded is not None:
        actual = sha256_file(path)
        if actual != recorded.lower():
            _integrity_problem(
                path, shipped,
                f"SHA-256 {actual[:16]}... differs from the {recorded[:16]}... recorded in {sidecar.name} "
                "(the file changed after it was written)",
            )
    digest = header.get(DIGEST_KEY)
    if digest is not None and digest != _content_digest(header[METADATA_KEY], tensors):
        _integrity_problem(path, shipped, "its metadata or tensors changed after it was written (header digest differs)")


def _check_storage(path: Path, metadata: dict, tensors: dict[str, torch.Tensor]) -> None:
    storage = metadata.get("storage")
    fmt = storage.get("format") if isinstance(storage, dict) else None
    if fmt not in STORAGE_FORMATS:
        raise ValueError(f"{path}: metadata field 'storage.format' must be one of {STORAGE_FORMATS}, got {fmt!r}")
    has_int8 = any(name.endswith(_INT8) for name in tensors)
    has_fp16 = any(t.dtype == torch.float16 for t in tensors.values())
    if has_int8 != (fmt == "int8") or (has_fp16 and fmt != "fp16"):
        found = "int8" if has_int8 else "fp16" if has_fp16 else "fp32"
        raise ValueError(f"{path}: metadata says {fmt!r} storage but the tensors are stored as {found}")
    for name, t in tensors.items():
        if name.endswith(_SCALE) and bool((t <= 0).any()):
            raise ValueError(f"{path}: int8 scales {name!r} must be positive")


def read_checkpoint(path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) from an init_net checkpoint after the checks of the module docstring.

    Raises FileNotFoundError for a missing file and ValueError naming the file and the problem for
    a corrupt, truncated, foreign, edited or non-finite one.
    """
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
    _verify_integrity(path, header, tensors)
    _check_finite(tensors, str(path))
    _check_storage(path, metadata, tensors)
    return tensors, metadata


_MISSING = object()


class MetadataFields:
    """Checked reads of a checkpoint's metadata: each names the file and the field when it fails.

    ``fields.get("normalization.eight_bit", bool)`` returns the value of a (dotted) field after
    checking its type; ``int`` refuses booleans and ``float`` accepts integers and refuses
    non-finite numbers; ``choices`` limits the values; ``optional`` lets a missing or null field
    return None. All failures are ValueError.
    """

    _NAMES = {bool: "true or false", str: "a string", int: "an integer", float: "a finite number",
              dict: "an object", list: "a list"}

    def __init__(self, metadata: dict, path) -> None:
        self.metadata = metadata
        self.path = path

    def fail(self, key: str, message: str):
        raise ValueError(f"{self.path}: metadata field {key!r} {message}")

    def get(self, key: str, kind, *, choices=None, optional: bool = False):
        value = self.metadata
        for part in key.split("."):
            value = value.get(part, _MISSING) if isinstance(value, dict) else _MISSING
        if value is _MISSING or value is None:
            if optional:
                return None
            self.fail(key, "is missing" if value is _MISSING else "is null")
        if kind is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            self.fail(key, f"must be {self._NAMES.get(kind, kind.__name__)}, got {value!r} ({type(value).__name__})")
        if choices is not None and value not in choices:
            self.fail(key, f"must be one of {list(choices)}, got {value!r}")
        return value

    def positive(self, key: str, *, optional: bool = False):
        value = self.get(key, float, optional=optional)
        if value is not None and value <= 0:
            self.fail(key, f"must be positive, got {value!r}")
        return value

    def geometry(self, key: str, *, optional: bool = False):
        """A :class:`warpdrr.Geometry` from a ``Geometry.to_dict()`` field (positive sizes, sid < sdd)."""
        from .geometry import Geometry

        d = self.get(key, dict, optional=optional)
        if d is None:
            return None
        try:
            return Geometry.from_dict(d)
        except (KeyError, TypeError, ValueError) as exc:
            self.fail(key, f"is not a valid C-arm geometry: {exc}")


def describe_checkpoint(path, history: bool = False, load=None) -> str:
    """A checkpoint's metadata as indented JSON (the ``info`` commands), without the per-epoch
    history unless ``history``.

    The file is loaded first with ``load(path)`` (default: the loader of its kind,
    :func:`warpdrr.learned.load_model` for a learned similarity, ``init_net.Initializer.load``
    for an initializer, cohort or patient), so that ``info`` describes only a file that would
    load: edited metadata (e.g. ``eight_bit`` as the string "false", an unknown pose range, a
    0-pixel geometry) is the same ValueError here as at use.
    """
    _, meta = read_checkpoint(path)
    (_loader(meta) if load is None else load)(path)
    if not history:
        meta.pop("history", None)
    return json.dumps(meta, indent=1, sort_keys=True)


def _loader(metadata: dict):
    """The loader of a checkpoint's kind (see :func:`describe_checkpoint`)."""
    from .learned.checkpoint import KIND, load_model

    if metadata.get("kind") == KIND:
        return load_model
    try:  # the initializer's format lives in init_net, above warpdrr; only the info commands get here
        from init_net import Initializer
    except ImportError:
        return read_checkpoint
    return Initializer.load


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
