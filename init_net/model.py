"""The regression initializer: a ResNet-18 that maps a DRR to a coarse pose theta0 (deg, mm).

Architecture (paper, Sec. "Regression and Registration"): torchvision's ResNet-18 with a new first
convolution for the variant's channel count (:mod:`init_net.encoding`), global average pooling and a
Linear(512, 6) head. The head's six outputs are multiplied by the pose range's half-widths (deg for
rx, ry, rz; mm for tx, ty, tz) so that a unit output spans the range; the network's output, and the
loss it is trained with, are the raw pose in degrees and mm (MSE, as the paper).

The pose is ``theta = (rx, ry, rz, tx, ty, tz)`` of :mod:`warpdrr.geometry`: the pose at which
:func:`warpdrr.render` renders the volume to the target image.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import torch
import torchvision
from torch import nn

from warpdrr import POSE_RANGES, Geometry, Volume, render

from warpdrr import checkpoint as ckpt
from warpdrr.bridge import as_device, tensor_version
from .encoding import (
    PE_CHANNELS,
    VARIANTS,
    absolute_coordinates,
    channel_count,
    check_variant,
    normalize_drr,
    positional_encoding,
)

__all__ = ["Initializer", "load_imagenet_state"]

_IMAGENET_SKIP = ("conv1.weight", "fc.weight", "fc.bias")


def load_imagenet_state(path) -> dict[str, torch.Tensor]:
    """A torchvision ResNet-18 state dict from a local file (``torch.save`` of ``resnet18().state_dict()``
    loaded with ``weights_only=True``, or a ``.safetensors`` file). Never downloads."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"ImageNet weights file {path} does not exist (init_net never downloads weights: save a torchvision "
            "resnet18 state dict there, or train from scratch without --imagenet)"
        )
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ValueError(f"cannot read ImageNet weights from {path}: {exc}") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a plain state dict of tensors (a torchvision resnet18 state_dict())")
    reference = torchvision.models.resnet18(weights=None).state_dict()
    missing = sorted(set(reference) - set(state))
    unexpected = sorted(set(state) - set(reference))
    if missing or unexpected:
        raise ValueError(
            f"{path} is not a torchvision resnet18 state dict: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    for k, v in reference.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"{path}: {k} has shape {tuple(state[k].shape)}, resnet18 expects {tuple(v.shape)}")
    return state


class Initializer(nn.Module):
    """ResNet-18 pose initializer for one input variant at one C-arm geometry.

    Args:
        variant: ``"1"`` (target image only), ``"2pe"`` (target + moving image + 10 PE channels) or
            ``"2peac"`` (plus 2 absolute-coordinate channels); see :mod:`init_net.encoding`.
        geometry: the :class:`warpdrr.Geometry` of the DRRs it takes (default ``Geometry.paper()``).
        pose_range: ``"gao"`` or ``"extended"``, the range it is trained on (scales the head).
        imagenet: optional path to a local torchvision ResNet-18 state dict. Its weights are copied in;
            the new first conv gets, for each image channel (target, moving), the sum over the RGB
            filters (what a grey image fed as three equal RGB channels meets, as in the authors'
            code), and zeros for the PE / AC channels (as the authors). The head is new. Without it
            the network starts from torchvision's random initialisation; ``metadata["imagenet"]``
            says which.
        eight_bit: apply the authors' 8-bit round trip in :func:`init_net.encoding.normalize_drr`.
    """

    def __init__(
        self,
        variant: str = "1",
        geometry: Geometry | None = None,
        pose_range: str = "gao",
        imagenet=None,
        eight_bit: bool = False,
    ) -> None:
        super().__init__()
        check_variant(variant)
        geometry = Geometry.paper() if geometry is None else geometry
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
        if pose_range not in POSE_RANGES:
            raise ValueError(f"unknown pose range {pose_range!r}: choose one of {sorted(POSE_RANGES)}")
        self.variant = variant
        self.geometry = geometry
        self.pose_range = pose_range
        self.eight_bit = bool(eight_bit)
        self.n_images, n_pe, n_ac = VARIANTS[variant]

        net = torchvision.models.resnet18(weights=None)
        net.conv1 = nn.Conv2d(channel_count(variant), 64, kernel_size=7, stride=2, padding=3, bias=False)
        net.fc = nn.Linear(net.fc.in_features, 6)
        self.net = net

        rot, trans = POSE_RANGES[pose_range]
        self.register_buffer("pose_scale", torch.tensor([rot] * 3 + [trans] * 3), persistent=False)
        extra = []
        if n_pe:
            extra.append(positional_encoding(geometry.height, geometry.width, PE_CHANNELS))
        if n_ac:
            extra.append(absolute_coordinates(geometry.height, geometry.width))
        h, w = geometry.height, geometry.width
        self.register_buffer("extra_channels", torch.cat(extra) if extra else torch.zeros((0, h, w)), persistent=False)

        imagenet_info = None
        if imagenet is not None:
            imagenet_info = self._load_imagenet(Path(imagenet))
        self.metadata: dict = {
            "format": ckpt.FORMAT_TAG,
            "variant": variant,
            "input_channels": channel_count(variant),
            "pose_range": pose_range,
            "pose_range_half_widths": {"rotation_deg": rot, "translation_mm": trans},
            "geometry": geometry.to_dict(),
            "normalization": {
                "scheme": "per-image min-max to [0,1], optional 8-bit round trip, then (x - 0.449) / 0.226",
                "eight_bit": self.eight_bit,
            },
            "imagenet": imagenet_info,
            "train_subjects": None,
            "val_subjects": None,
            "samples": None,
            "epochs": None,
            "val_loss": None,
            "git_commit": None,
            "storage": None,
        }

    def _load_imagenet(self, path: Path) -> dict:
        state = load_imagenet_state(path)
        own = self.net.state_dict()
        for k, v in state.items():
            if k not in _IMAGENET_SKIP:
                own[k] = v.to(own[k].dtype)
        rgb = state["conv1.weight"].to(torch.float32)  # (64, 3, 7, 7)
        conv1 = torch.zeros_like(own["conv1.weight"])
        conv1[:, : self.n_images] = rgb.sum(1, keepdim=True)
        own["conv1.weight"] = conv1
        self.net.load_state_dict(own)
        return {"file": path.name, "sha256": ckpt.sha256_file(path)}

    # ----------------------------------------------------------------------------------------- inputs
    def check_images(self, images: torch.Tensor, name: str) -> torch.Tensor:
        """Validate raw DRRs of this checkpoint's geometry: a float (B, H, W) tensor, finite."""
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"{name} must be a torch tensor (B, H, W) from warpdrr.render, got {type(images).__name__}")
        if not images.is_floating_point():
            raise TypeError(f"{name} must be floating point raw DRRs, got {images.dtype}")
        h, w = self.geometry.height, self.geometry.width
        if images.ndim != 3 or tuple(images.shape[1:]) != (h, w) or images.shape[0] == 0:
            raise ValueError(
                f"{name} must have shape (B, {h}, {w}) (this initializer's geometry: {h} x {w} detector, "
                f"{self.geometry.pixel_size:.4g} mm pixels), got {tuple(images.shape)}; render it with "
                "warpdrr.render at initializer.geometry"
            )
        return images

    def encode(self, target: torch.Tensor, moving: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised target (B, H, W) [+ normalised moving (B or 1, H, W)] -> network input (B, C, H, W)
        in the channel order of :mod:`init_net.encoding`."""
        b = target.shape[0]
        parts = [target[:, None]]
        if self.n_images == 2:
            if moving is None:
                raise ValueError(f"variant {self.variant!r} needs the moving image")
            parts.append(moving[:, None].expand(b, -1, -1, -1))
        if self.extra_channels.shape[0]:
            parts.append(self.extra_channels[None].expand(b, -1, -1, -1).to(target.dtype))
        return torch.cat(parts, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) encoded input -> (B, 6) pose (rx, ry, rz deg; tx, ty, tz mm)."""
        return self.net(x) * self.pose_scale.to(x.dtype if x.is_floating_point() else torch.float32)

    # ------------------------------------------------------------------------------------- its CT
    def check_volume(self, volume: Volume) -> bool:
        """For a patient-specific checkpoint (``metadata["ct"]``, see :mod:`init_net.patient`): True
        when ``volume`` is the CT it was trained for (same content hash), else a UserWarning naming
        both and False. A cohort checkpoint has no CT: True. The hash is cached per volume tensor."""
        record = self.metadata.get("ct") if isinstance(self.metadata, dict) else None
        if not record:
            return True
        from .patient import volume_fingerprint

        key = (id(volume.values), tensor_version(volume.values),
               None if volume.hu is None else (id(volume.hu), tensor_version(volume.hu)))
        cache = self.__dict__.setdefault("_fingerprints", {})
        if key not in cache:
            cache.clear()
            cache[key] = volume_fingerprint(volume)
        if cache[key] == record.get("volume_sha256"):
            return True
        warnings.warn(
            f"this initializer was trained for the CT {record.get('file') or '(made in Python)'} "
            f"(shape {record.get('shape')}, volume hash {str(record.get('volume_sha256'))[:12]}); the volume given "
            f"is another one (shape {list(volume.shape)}, hash {cache[key][:12]}): its poses are not meant for it",
            UserWarning,
            stacklevel=3,
        )
        return False

    # -------------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_normalized(
        self, target: torch.Tensor, moving: torch.Tensor | None = None, batch_size: int = 256
    ) -> torch.Tensor:
        """Eval-mode float32 predictions (B, 6) from already normalised images, in chunks of
        ``batch_size``. ``moving`` is (B, H, W) or (1, H, W) for the "2" variants."""
        was_training = self.training
        self.eval()
        try:
            out = []
            for start in range(0, target.shape[0], batch_size):
                sl = slice(start, start + batch_size)
                m = None
                if moving is not None:
                    m = moving if moving.shape[0] == 1 else moving[sl]
                out.append(self(self.encode(target[sl].float(), None if m is None else m.float())).float())
            return torch.cat(out)
        finally:
            self.train(was_training)

    @torch.no_grad()
    def predict(
        self, target: torch.Tensor, moving: torch.Tensor | None = None, volume: Volume | None = None
    ) -> torch.Tensor:
        """Coarse poses theta0 (B, 6) = (rx, ry, rz deg; tx, ty, tz mm) on ``target``'s device.

        Args:
            target: (B, H, W) raw DRRs exactly as :func:`warpdrr.render` returns them at
                ``self.geometry`` (line integrals; any scale). Normalised internally by
                :func:`init_net.encoding.normalize_drr` with this checkpoint's settings.
            moving: "2" variants only: the raw zero-pose DRR of the same CT, (1, H, W) shared by the
                batch or (B, H, W). Variant "1" takes none and raises if given one.
            volume: "2" variants: if ``moving`` is None it is rendered as
                ``warpdrr.render(volume, zeros(1, 6), self.geometry)`` on the target's device.
                Any variant: a patient-specific checkpoint warns when ``volume`` is not the CT it was
                trained for (:meth:`check_volume`); so pass it whenever you have it.

        Runs in eval mode and float32 without gradients; the module must be on ``target.device``.
        """
        target = self.check_images(target, "target")
        if volume is not None:
            if not isinstance(volume, Volume):
                raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
            self.check_volume(volume)
        device = target.device
        param = next(self.parameters())
        if param.device != device:
            raise ValueError(
                f"the initializer is on {param.device} but target is on {device}: call initializer.to({str(device)!r})"
            )
        if self.n_images == 1:
            if moving is not None:
                raise ValueError("variant '1' looks at the target image only: do not pass a moving image")
            return self._finite(self.predict_normalized(normalize_drr(target, self.eight_bit, "target")))
        if moving is None:
            if volume is None:
                raise ValueError(
                    f"variant {self.variant!r} needs the moving image: pass moving= (the zero-pose DRR) or volume="
                )
            if not isinstance(volume, Volume):
                raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
            if volume.device != device:
                raise ValueError(f"volume is on {volume.device} but target is on {device}: use volume.to(device)")
            moving = render(volume, torch.zeros((1, 6), device=device), self.geometry)
        moving = self.check_images(moving, "moving")
        if moving.device != device:
            raise ValueError(f"moving is on {moving.device} but target is on {device}")
        if moving.shape[0] not in (1, target.shape[0]):
            raise ValueError(
                f"moving must have batch 1 or the target's batch {target.shape[0]}, got {moving.shape[0]}"
            )
        return self._finite(self.predict_normalized(
            normalize_drr(target, self.eight_bit, "target"), normalize_drr(moving, self.eight_bit, "moving")
        ))

    # ------------------------------------------------------------------------------------ checkpoints
    @staticmethod
    def _finite(theta: torch.Tensor) -> torch.Tensor:
        # A finite image and finite weights can still overflow to NaN in a damaged network (the
        # shipped files carry no header digest, so a copy without its .json is checked by value only).
        bad = (~torch.isfinite(theta)).any(-1).nonzero().flatten().tolist()
        if bad:
            raise ValueError(f"the initializer predicted non-finite poses for cases {bad[:10]}: its weights are "
                             "damaged (reload it from an intact checkpoint)")
        return theta

    def save(self, path, storage: str = "int8", *, overwrite: bool = False) -> Path:
        """Write a checkpoint (safetensors + JSON metadata in its header) and a ``.json`` copy of the
        metadata beside it, with weights stored as ``storage`` ("int8", "fp16" or "fp32"; see
        :mod:`warpdrr.checkpoint`). Records the format in ``metadata["storage"]``, keeping a
        measurement already there only if it is of this format.

        Both files are checked first (:func:`warpdrr.outputs.check_output`: an existing file is a
        ValueError unless ``overwrite``; never inside the installed package) and written atomically
        with mode 0644 (:func:`warpdrr.checkpoint.write_checkpoint`)."""
        from warpdrr.outputs import check_output

        path = check_output(path, suffixes=(".safetensors",), overwrite=overwrite, what="checkpoint")
        check_output(path.with_suffix(".json"), overwrite=overwrite, what="checkpoint metadata")
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        tensors = ckpt.quantize_state(state, storage)
        info = dict(self.metadata.get("storage") or {})
        if info.get("format") != storage:
            info = {}
        info.update({"format": storage, "bytes": ckpt.stored_bytes(tensors)})
        self.metadata["storage"] = info
        return ckpt.write_checkpoint(path, tensors, self.metadata, overwrite=overwrite)

    @classmethod
    def load(cls, path, device="cpu") -> "Initializer":
        """Read a checkpoint written by :meth:`save` (no code executes: safetensors + JSON); weights
        are dequantised to float32 and the module is returned in eval mode on ``device``."""
        device = as_device(device)
        tensors, meta = ckpt.read_checkpoint(path)
        # Every field that changes predictions is checked, and the ones that must agree do.
        fields = ckpt.MetadataFields(meta, path)
        variant = fields.get("variant", str, choices=sorted(VARIANTS))
        pose_range = fields.get("pose_range", str, choices=sorted(POSE_RANGES))
        fields.get("input_channels", int, choices=[channel_count(variant)])
        rot, trans = POSE_RANGES[pose_range]
        fields.get("pose_range_half_widths", dict, choices=[{"rotation_deg": rot, "translation_mm": trans}])
        model = cls(
            variant=variant,
            geometry=fields.geometry("geometry"),
            pose_range=pose_range,
            eight_bit=fields.get("normalization.eight_bit", bool),
        )
        state = ckpt.dequantize_state(tensors)
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"{path}: weights do not fit a variant-{meta['variant']!r} ResNet-18: {exc}") from exc
        model.metadata = meta
        return model.to(device).eval()

    def extra_repr(self) -> str:
        g = self.geometry
        return f"variant={self.variant!r}, pose_range={self.pose_range!r}, detector={g.height}x{g.width}"
