"""Input encoding of the initializer: DRR normalisation and the extra PE / AC channels.

Everything here is a fixed function of the image and of the detector size, shared by training and
inference so that :meth:`init_net.Initializer.predict` sees exactly what training saw.

Normalisation (:func:`normalize_drr`), per image:

1. min-max to [0, 1]: ``x = (I - min I) / (max I - min I)``, as the authors did before saving PNGs;
   the raw line integrals of :func:`warpdrr.render` are dimensionless and their scale depends on the
   CT, so only the image's own range is kept;
2. optionally (``eight_bit=True``) the authors' 8-bit round trip ``x = round(255 x) / 255``;
3. a fixed standardisation ``(x - 0.449) / 0.226``: the mean of ImageNet's RGB channel means and
   standard deviations, the statistics the ImageNet filters were trained on.

A constant image (no object in the field of view, or an empty render) has no range and raises.

Channel layout of the network input, (B, C, H, W), per variant (see :data:`VARIANTS`):

* ``"1"``: [target] -> 1 channel;
* ``"2pe"``: [target, moving, PE_0 .. PE_9] -> 12 channels;
* ``"2peac"``: [target, moving, PE_0 .. PE_9, AC_x, AC_y] -> 14 channels.

``moving`` is the normalised zero-pose DRR of the same CT (NOTES, "Variants").
"""

from __future__ import annotations

import torch

__all__ = [
    "VARIANTS",
    "PE_CHANNELS",
    "IMAGE_MEAN",
    "IMAGE_STD",
    "normalize_drr",
    "positional_encoding",
    "absolute_coordinates",
    "channel_count",
]

# variant -> (image channels, positional-encoding channels, absolute-coordinate channels)
VARIANTS: dict[str, tuple[int, int, int]] = {
    "1": (1, 0, 0),
    "2pe": (2, 10, 0),
    "2peac": (2, 10, 2),
}
PE_CHANNELS = 10
IMAGE_MEAN = 0.449
IMAGE_STD = 0.226


def check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"unknown initializer variant {variant!r}: choose one of {sorted(VARIANTS)}")
    return variant


def channel_count(variant: str) -> int:
    """Input channels of ``variant``: 1 for "1", 12 for "2pe", 14 for "2peac"."""
    return sum(VARIANTS[check_variant(variant)])


def normalize_drr(images: torch.Tensor, eight_bit: bool = False, name: str = "image") -> torch.Tensor:
    """(B, H, W) raw DRRs (line integrals as :func:`warpdrr.render` returns them) -> (B, H, W) float32
    network inputs: per-image min-max to [0, 1], optional 8-bit round trip, then
    ``(x - IMAGE_MEAN) / IMAGE_STD``.

    Raises ValueError for NaN / infinity or for a constant image (it has no range to normalise),
    naming the batch rows.
    """
    if images.ndim != 3:
        raise ValueError(f"{name} must have shape (B, H, W), got {tuple(images.shape)}")
    x = images.detach().to(torch.float32)
    finite = torch.isfinite(x).flatten(1).all(1)
    if not bool(finite.all()):
        raise ValueError(f"{name} contains NaN or infinity (batch rows {(~finite).nonzero().flatten().tolist()})")
    flat = x.flatten(1)
    lo = flat.amin(1)[:, None, None]
    hi = flat.amax(1)[:, None, None]
    span = hi - lo
    # A span below float32 resolution of the image's own magnitude is a constant image.
    constant = (span <= 1e-6 * torch.maximum(hi.abs(), lo.abs())).flatten() | (span.flatten() == 0)
    if bool(constant.any()):
        raise ValueError(
            f"{name} rows {constant.nonzero().flatten().tolist()} are constant (no object in the field of "
            "view?): min-max normalisation needs an image with contrast"
        )
    x = (x - lo) / span
    if eight_bit:
        x = torch.round(x * 255.0) / 255.0
    return (x - IMAGE_MEAN) / IMAGE_STD


def positional_encoding(height: int, width: int, channels: int = PE_CHANNELS, device=None) -> torch.Tensor:
    """(channels, H, W) fixed sinusoidal encoding of pixel position, the authors' definition.

    With y the row index (0 .. H-1), x the column index (0 .. W-1) and m = c // 2:
    channel c = sin(y * div_m) for even c, cos(x * div_m) for odd c, div_m = 10000^(-2m / channels).
    (So channels 0 and 1 share div_0 = 1, channels 8 and 9 share div_4 = 10000^(-0.8).)
    """
    if channels % 2:
        raise ValueError(f"positional encoding needs an even channel count, got {channels}")
    y = torch.arange(height, dtype=torch.float32, device=device)[:, None].expand(height, width)
    x = torch.arange(width, dtype=torch.float32, device=device)[None, :].expand(height, width)
    m = torch.arange(channels // 2, dtype=torch.float32, device=device)
    div = torch.pow(torch.tensor(10000.0, device=device), -2.0 * m / channels)
    pe = torch.empty((channels, height, width), dtype=torch.float32, device=device)
    pe[0::2] = torch.sin(y[None] * div[:, None, None])
    pe[1::2] = torch.cos(x[None] * div[:, None, None])
    return pe


def absolute_coordinates(height: int, width: int, device=None) -> torch.Tensor:
    """(2, H, W) raw pixel coordinates: channel 0 the column index x (0 .. W-1), channel 1 the row
    index y (0 .. H-1), unnormalised, as the authors fed them."""
    y = torch.arange(height, dtype=torch.float32, device=device)[:, None].expand(height, width)
    x = torch.arange(width, dtype=torch.float32, device=device)[None, :].expand(height, width)
    return torch.stack([x, y])
