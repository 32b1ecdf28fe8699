"""The learned similarities: what they see, what they compute, and how their moving image is made.

Both models turn a CT and a pose into a *moving* stack of images with :func:`project` (the renderer,
one call per channel) and compare it with a target X-ray; the result is a per-case loss to minimise,
differentiable with respect to the pose (first order with the Warp renderer, any order with
``backend="torch"``, which training needs).

* :class:`MiccaiSimilarity` (Gao et al. 2020, "ProST" embedding): a 3-D conv encoder makes
  ``channels`` feature volumes from the CT (channel 0 is the normalised CT itself, the others are
  learned and zero outside the bone), they are projected at the pose, a 2-D encoder embeds the
  projected stack and another the target (``embed_channels`` maps at a quarter of the detector's
  resolution: 64 x 16 x 16 for a 64 x 64 projection, the original's size), and the loss is the mean
  squared difference of the two embeddings, each standardised to zero mean and unit variance first
  (so the loss is ``2 - 2 * corr`` in [0, 4] whatever the network's output scale).
* :class:`TmiSimilarity` (Gao et al. 2023): the moving image is the DRR of the CT; one transformer
  with shared weights reads both images as patch tokens (self-attention within each image), and after
  every block each image's class token attends to the other image's patch tokens (CrossViT's
  cross-attention, with the same weights for both directions). The score is the squared difference of
  the two standardised final class-token embeddings, in [0, 4].

Volumes are resampled to ``feature_spacing`` mm (area average, never upsampled) and divided by their
maximum before the encoder; images are standardised per image and channel before the 2-D encoders, so
the raw scale of a DRR or an X-ray does not matter.

Attention is written out (softmax(QK^T / sqrt(d)) V) rather than taken from
``torch.nn.functional.scaled_dot_product_attention`` because the fused CUDA attention kernels have no
double backward, which the training loss needs.
"""

from __future__ import annotations

import inspect
import math
import numbers

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import Geometry, Volume
from ..render import render

__all__ = [
    "LearnedSimilarity",
    "MiccaiSimilarity",
    "TmiSimilarity",
    "MODELS",
    "build_model",
    "check_model_config",
    "feature_grid",
    "project",
    "standardize",
    "resample_images",
]


def standardize(x: torch.Tensor, dims, eps: float = 1e-6) -> torch.Tensor:
    """``(x - mean) / sqrt(var + eps)`` over ``dims`` (population variance), differentiable."""
    mean = x.mean(dim=dims, keepdim=True)
    var = (x - mean).pow(2).mean(dim=dims, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps)


def resample_images(images: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, [C,] H, W) images -> (B, [C,] height, width) over the same field of view.

    Area average when shrinking (exact 2 x 2 block means for a 128 -> 64 detector, whose pixel
    centres :meth:`warpdrr.Geometry.with_detector` lines up), bilinear on pixel centres when enlarging.
    """
    squeeze = images.ndim == 3
    x = images[:, None] if squeeze else images
    if x.ndim != 4:
        raise ValueError(f"images must be (B, H, W) or (B, C, H, W), got {tuple(images.shape)}")
    if tuple(x.shape[-2:]) != (height, width):
        if x.shape[-2] >= height and x.shape[-1] >= width:
            x = F.interpolate(x, size=(height, width), mode="area")
        else:
            x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    return x[:, 0] if squeeze else x


def project(volumes: list[Volume], pose: torch.Tensor, geometry: Geometry, backend: str = "warp") -> torch.Tensor:
    """(B, C, H, W): :func:`warpdrr.render` of each of the C channel volumes at ``pose`` (deg, mm).

    One render per channel; with ``backend="torch"`` the result is differentiable to any order with
    respect to the pose and the channels' values (the learned features), as training needs.
    """
    if not volumes:
        raise ValueError("project needs at least one channel volume")
    return torch.stack([render(v, pose, geometry, backend=backend) for v in volumes], 1)


def feature_grid(shape, extent, feature_spacing: float) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """(voxels, spacing mm) of the grid :meth:`LearnedSimilarity.prepare_volume` resamples a CT of
    ``shape`` voxels over ``extent`` mm to: about ``feature_spacing`` mm, never more voxels than the CT."""
    size = tuple(max(1, min(int(n), round(e / feature_spacing))) for n, e in zip(shape, extent))
    return size, tuple(e / n for e, n in zip(extent, size))


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _positive_mm(name: str, value) -> float:
    if isinstance(value, bool) or not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number of mm, got {value!r}")
    return float(value)


class LearnedSimilarity(nn.Module):
    """Common part: CT preprocessing, channel volumes, the (moving, target) interface.

    Subclasses define ``method`` (its name), ``channels`` (projected channels), :meth:`encode_volume`
    ((1, 1, d, h, w) normalised CT -> (C, d, h, w) channel values), :meth:`prepare_target` and
    :meth:`similarity`. ``config`` holds every constructor argument (stored in checkpoints).
    """

    method = ""

    def __init__(self, feature_spacing: float):
        super().__init__()
        self.feature_spacing = _positive_mm("feature_spacing", feature_spacing)

    @classmethod
    def check_config(cls, config: dict) -> dict:
        """The constructor's full arguments (``config`` over its defaults), or ValueError naming the
        first unknown key or bad value. The constructor applies the same rules to its arguments, so a
        configuration can be checked before anything else is built (``warpdrr-learn train --model``)."""
        if not isinstance(config, dict):
            raise ValueError(f"the model config must be a dict of constructor arguments, got {config!r}")
        params = {k: p.default for k, p in list(inspect.signature(cls.__init__).parameters.items())[1:]}
        unknown = [k for k in config if k not in params]
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r} (known: {', '.join(params)})")
        full = {**params, **config}
        cls._check_arguments(**full)
        return full

    @staticmethod
    def _check_arguments(**arguments) -> None:
        """ValueError naming the first bad constructor argument (subclasses extend it)."""
        _positive_mm("feature_spacing", arguments["feature_spacing"])

    def prepare_volume(self, volume: Volume) -> tuple[torch.Tensor, tuple[float, float, float]]:
        """(1, 1, d, h, w) CT area-averaged to about ``feature_spacing`` mm and divided by its maximum,
        and its spacing (mm, axis order). The grid keeps the CT's extent and centre, so poses mean
        the same for the resampled volume."""
        if not isinstance(volume, Volume):
            raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
        values = volume.values.detach().to(torch.float32)[None, None]
        size, spacing = feature_grid(volume.shape, volume.extent, self.feature_spacing)
        if size != tuple(volume.shape):
            values = F.interpolate(values, size=list(size), mode="area")
        peak = values.max()
        if not bool(peak > 0):
            raise ValueError("the volume has no positive attenuation: nothing to register")
        return values / peak, spacing

    def channel_volumes(self, volume: Volume) -> list[Volume]:
        """The C volumes :func:`project` renders (differentiable with respect to the encoder's weights)."""
        x, spacing = self.prepare_volume(volume)
        channels = self.encode_volume(x)
        return [Volume(channels[c], spacing) for c in range(channels.shape[0])]

    def encode_volume(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def prepare_target(self, target: torch.Tensor) -> torch.Tensor:
        """(B, H, W) target images at the projection detector -> what :meth:`similarity` compares with."""
        raise NotImplementedError

    def similarity(self, moving: torch.Tensor, prepared: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) :func:`project` output and (B, ...) :meth:`prepare_target` output -> (B,) loss."""
        raise NotImplementedError

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.config.items())


class FeatureEncoder3D(nn.Module):
    """(1, 1, d, h, w) normalised CT -> (channels, d, h, w): [CT, learned features * (CT > 0)]."""

    def __init__(self, channels: int = 3, width: int = 8):
        super().__init__()
        if channels < 1:
            raise ValueError(f"channels must be at least 1 (the CT itself), got {channels}")
        self.learned = channels - 1
        self.net = None
        if self.learned:
            self.net = nn.Sequential(
                nn.Conv3d(1, width, 3, padding=1), nn.SiLU(),
                nn.Conv3d(width, width, 3, padding=1), nn.SiLU(),
                nn.Conv3d(width, self.learned, 3, padding=1),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            return x[0]
        # Zero outside the bone: otherwise the convolutions' biases fill the whole grid and its box
        # edges, not the anatomy, dominate the projections.
        features = self.net(x) * (x > 0).to(x.dtype)
        return torch.cat([x, features], 1)[0]


class ImageEncoder2D(nn.Module):
    """(B, C, H, W) -> (B, out, H/4, W/4): four 3 x 3 convolutions, two of stride 2."""

    def __init__(self, in_channels: int, width: int = 32, out_channels: int = 64):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1), nn.SiLU(),
            nn.Conv2d(width, out_channels, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(out_channels, out_channels, 3, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(standardize(x, (-2, -1)))


class MiccaiSimilarity(LearnedSimilarity):
    """Gao et al. 2020's embedding similarity (see the module docstring).

    Args:
        channels: projected channels (the CT + ``channels - 1`` learned ones; the original: 3).
        width3d: hidden channels of the 3-D encoder.
        width2d: first hidden width of the 2-D encoders.
        embed_channels: embedding channels (the original: 64).
        feature_spacing: voxel size of the feature volumes, mm.
    """

    method = "miccai"

    def __init__(self, channels: int = 3, width3d: int = 8, width2d: int = 32, embed_channels: int = 64,
                 feature_spacing: float = 4.0):
        self._check_arguments(channels=channels, width3d=width3d, width2d=width2d, embed_channels=embed_channels,
                              feature_spacing=feature_spacing)
        super().__init__(feature_spacing)
        self.config = dict(channels=channels, width3d=width3d, width2d=width2d, embed_channels=embed_channels,
                           feature_spacing=float(feature_spacing))
        self.channels = channels
        self.encoder3d = FeatureEncoder3D(channels, width3d)
        self.moving_encoder = ImageEncoder2D(channels, width2d, embed_channels)
        self.target_encoder = ImageEncoder2D(1, width2d, embed_channels)

    @staticmethod
    def _check_arguments(**arguments) -> None:
        LearnedSimilarity._check_arguments(**arguments)
        for name in ("channels", "width3d", "width2d", "embed_channels"):
            _positive_int(name, arguments[name])

    def encode_volume(self, x):
        return self.encoder3d(x)

    def prepare_target(self, target):
        if target.ndim != 3:
            raise ValueError(f"target must be (B, H, W), got {tuple(target.shape)}")
        return standardize(self.target_encoder(target[:, None]), (1, 2, 3))

    def similarity(self, moving, prepared):
        if moving.ndim != 4 or moving.shape[1] != self.channels:
            raise ValueError(f"moving must be (B, {self.channels}, H, W), got {tuple(moving.shape)}")
        embedding = standardize(self.moving_encoder(moving), (1, 2, 3))
        if embedding.shape != prepared.shape:
            raise ValueError(
                f"moving embedding {tuple(embedding.shape)} and target embedding {tuple(prepared.shape)} differ: "
                "render and target must use the same detector"
            )
        return (embedding - prepared).pow(2).mean(dim=(1, 2, 3))


class _Attention(nn.Module):
    """Multi-head attention written out (twice differentiable on every device)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        B, n, D = query.shape
        h = self.heads
        q = self.q(query).reshape(B, n, h, D // h).transpose(1, 2)
        k, v = self.kv(context).reshape(B, context.shape[1], 2, h, D // h).permute(2, 0, 3, 1, 4)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(D // h), dim=-1)
        return self.out((weights @ v).transpose(1, 2).reshape(B, n, D))


class _Block(nn.Module):
    """Pre-norm transformer block (self-attention + MLP)."""

    def __init__(self, dim: int, heads: int, mlp: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp), nn.GELU(), nn.Linear(mlp, dim))

    def forward(self, x):
        y = self.norm1(x)
        x = x + self.attn(y, y)
        return x + self.mlp(self.norm2(x))


class TmiSimilarity(LearnedSimilarity):
    """A weight-shared CrossViT-style scorer of a (DRR, target) pair (see the module docstring).

    Args:
        image_size: (H, W) of the projection detector it reads (positional embeddings are per patch).
        patch: patch side, pixels.
        dim, depth, heads, mlp: transformer width, blocks, attention heads, MLP hidden width.
        embed: size of the final class-token embedding compared.
        feature_spacing: voxel size of the resampled CT that is projected, mm.
    """

    method = "tmi"

    def __init__(self, image_size=(64, 64), patch: int = 8, dim: int = 64, depth: int = 3, heads: int = 4,
                 mlp: int = 128, embed: int = 64, feature_spacing: float = 4.0):
        self._check_arguments(image_size=image_size, patch=patch, dim=dim, depth=depth, heads=heads, mlp=mlp,
                              embed=embed, feature_spacing=feature_spacing)
        super().__init__(feature_spacing)
        image_size = tuple(int(s) for s in image_size)
        self.config = dict(image_size=list(image_size), patch=patch, dim=dim, depth=depth, heads=heads, mlp=mlp,
                           embed=embed, feature_spacing=float(feature_spacing))
        self.channels = 1
        self.image_size = image_size
        tokens = (image_size[0] // patch) * (image_size[1] // patch)
        self.patch_embed = nn.Conv2d(1, dim, patch, stride=patch)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, tokens + 1, dim) * 0.02)
        self.blocks = nn.ModuleList(_Block(dim, heads, mlp) for _ in range(depth))
        self.cross_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(depth))
        self.cross = nn.ModuleList(_Attention(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, embed)

    @staticmethod
    def _check_arguments(**arguments) -> None:
        LearnedSimilarity._check_arguments(**arguments)
        for name in ("patch", "dim", "depth", "heads", "mlp", "embed"):
            _positive_int(name, arguments[name])
        image_size, patch = arguments["image_size"], arguments["patch"]
        if (isinstance(image_size, (str, bytes)) or not hasattr(image_size, "__len__") or len(image_size) != 2
                or any(isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 1 for s in image_size)
                or any(s % patch for s in image_size)):
            raise ValueError(f"image_size {image_size!r} must be two multiples of the patch size {patch}")
        if arguments["dim"] % arguments["heads"]:
            raise ValueError(f"dim {arguments['dim']} is not divisible by heads {arguments['heads']}")

    def encode_volume(self, x):
        return x[0]

    def prepare_target(self, target):
        if target.ndim != 3:
            raise ValueError(f"target must be (B, H, W), got {tuple(target.shape)}")
        return standardize(target[:, None], (-2, -1))

    def _tokens(self, image: torch.Tensor) -> torch.Tensor:
        if tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"TMI scorer reads {self.image_size} images, got {tuple(image.shape[-2:])}")
        x = self.patch_embed(image).flatten(2).transpose(1, 2)
        return torch.cat([self.cls.expand(x.shape[0], -1, -1), x], 1) + self.pos

    def similarity(self, moving, prepared):
        if moving.ndim != 4 or moving.shape[1] != 1:
            raise ValueError(f"moving must be (B, 1, H, W), got {tuple(moving.shape)}")
        B = moving.shape[0]
        # Both images through the same weights as one batch of 2B: [moving; target].
        x = self._tokens(torch.cat([standardize(moving, (-2, -1)), prepared], 0))
        for block, norm, cross in zip(self.blocks, self.cross_norm, self.cross):
            x = block(x)
            other = torch.cat([x[B:], x[:B]], 0)  # each image's partner
            cls = x[:, :1] + cross(norm(x[:, :1]), norm(other[:, 1:]))
            x = torch.cat([cls, x[:, 1:]], 1)
        z = standardize(self.head(self.norm(x[:, 0])), (-1,))
        return (z[:B] - z[B:]).pow(2).mean(-1)


MODELS = {"miccai": MiccaiSimilarity, "tmi": TmiSimilarity}


def check_model_config(method: str, config: dict | None = None) -> dict:
    """The full constructor arguments of a ``method`` model from ``config``, or ValueError
    ("bad <method> model config: ...") naming the first unknown key or bad value, by the rules the
    constructor applies; nothing is built."""
    if method not in MODELS:
        raise ValueError(f"unknown learned similarity {method!r}: choose one of {sorted(MODELS)}")
    try:
        return MODELS[method].check_config({} if config is None else config)
    except ValueError as exc:
        raise ValueError(f"bad {method} model config: {exc}") from None


def build_model(method: str, config: dict | None = None) -> LearnedSimilarity:
    """A fresh (untrained) model of ``method`` ("miccai" or "tmi") from a ``config`` dict
    (checked first by :func:`check_model_config`)."""
    check_model_config(method, config)
    return MODELS[method](**dict(config or {}))
