"""Image similarity losses for intensity-based 2D/3D registration.

Every function takes a moving and a target image batch of shape (B, H, W) (or (B, 1, H, W)) and
returns a per-case **loss** of shape (B,): 0 when the images match (up to the function's
invariances) and larger otherwise; "similarity" is ``1 - loss``. Cases never mix: each case's loss
depends only on its own pair of images, and it is computed with element-wise operations and
per-case reductions only (no convolution kernels whose algorithm may change with the batch size),
so a case gives the same value alone or inside a batch.

* :func:`grad_ncc` -- the authors' gradient NCC (their ``util.gradncc``): Sobel gradients of both
  images (zero padding, same size), then ``1 - ncc_x/2 - ncc_y/2`` with their ``ncc`` formula
  ``sum(dI dJ) / sum(sqrt(dI^2 dJ^2 + eps))`` of mean-centred gradients. That denominator is the sum of
  per-pixel ``|dI| |dJ|``, not ``sqrt(sum dI^2 * sum dJ^2)``: the coefficient reaches 1 whenever the
  centred gradients agree in sign at every pixel, and it is not the textbook correlation. This is the
  loss the paper's "Intensity" estimator minimises.
* :func:`grad_ncc_standard` -- textbook gradient correlation (Penney et al. 1998): the same Sobel
  gradients, Pearson correlation of each gradient image, averaged.
* :func:`ncc` -- ``1 - `` Pearson correlation of the two images over all pixels.
* :func:`local_ncc` -- ``1 - `` the mean windowed (patch) correlation: invariant to a different
  linear intensity map in every window, so a smoothly varying gain or offset (scatter, a tone curve's
  local slope) moves it much less than global NCC. The similarity of
  :data:`warpdrr.register.xray_method.REFINE_LEVELS`.
* :func:`multiscale_ncc` -- weighted mean of global NCC and local (patch) NCC losses, the way DiffDRR's
  ``MultiscaleNormalizedCrossCorrelation2d`` combines them.

Masks: every function takes ``mask=None`` or a (B, H, W) bool (or float weight in [0, 1]) tensor of
the pixels to use, e.g. :class:`warpdrr.register.masks.CutFaces` for rays that see anatomy the CT
does not hold, or a collimated border. Means, sums and correlations then run over the masked pixels
only, per case, with the same element-wise operations (no indexing by the mask, so nothing waits for
the host and a CUDA graph can capture it); the mask is a constant, not differentiated. A gradient
pixel counts only where its whole 3 x 3 Sobel neighbourhood lies inside the image and the mask, so
with a mask the zero padding's edge along the image border is never read. ``mask=None`` is the
unmasked function exactly. A case whose mask leaves nothing has correlation 0 (loss 1).

All of them are invariant to a positive scaling of either image (``a I``, ``a > 0``), so DRR line
integrals and normalised X-rays can be compared directly. :func:`ncc`, :func:`local_ncc` and
:func:`multiscale_ncc` are also invariant to an offset (``a I + b``). The gradient losses are
offset-invariant only with ``padding="replicate"``: with the authors' zero padding (the default,
``padding="zeros"``) a constant offset turns the image border into an edge. DRRs have a zero background, where the two agree.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

__all__ = ["grad_ncc", "grad_ncc_standard", "ncc", "local_ncc", "multiscale_ncc", "sobel", "SIMILARITIES",
           "get_similarity"]


def _pair(moving: torch.Tensor, target: torch.Tensor, name: str, mask=None):
    """Validate and bring both images (and the mask, as float weights or None) to (B, H, W)."""
    for label, x in (("moving", moving), ("target", target)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}: {label} must be a torch tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{name}: {label} must be floating point, got {x.dtype}")
    if moving.shape != target.shape:
        raise ValueError(
            f"{name}: moving {tuple(moving.shape)} and target {tuple(target.shape)} must have the same shape"
        )
    if moving.ndim == 4:
        if moving.shape[1] != 1:
            raise ValueError(f"{name}: 4-D images must be (B, 1, H, W), got {tuple(moving.shape)}")
        moving, target = moving[:, 0], target[:, 0]
    if moving.ndim != 3:
        raise ValueError(f"{name}: images must be (B, H, W) or (B, 1, H, W), got {tuple(moving.shape)}")
    if moving.shape[-1] < 3 or moving.shape[-2] < 3:
        raise ValueError(f"{name}: images must be at least 3 x 3 pixels, got {tuple(moving.shape[-2:])}")
    if mask is None:
        return moving, target, None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name}: mask must be a torch tensor, got {type(mask).__name__}")
    if mask.ndim == 4 and mask.shape[1] == 1:
        mask = mask[:, 0]
    if mask.ndim == 2:
        mask = mask[None]
    if mask.ndim != 3 or mask.shape[-2:] != moving.shape[-2:] or mask.shape[0] not in (1, moving.shape[0]):
        raise ValueError(
            f"{name}: mask {tuple(mask.shape)} must be (B, H, W) or (H, W) for images {tuple(moving.shape)}"
        )
    if mask.dtype == torch.bool:
        weight = mask.to(moving.dtype)
    elif mask.is_floating_point():
        weight = mask.detach().to(moving.dtype)
    else:
        raise TypeError(f"{name}: mask must be bool or floating point weights, got {mask.dtype}")
    return moving, target, weight.expand(moving.shape[0], -1, -1)


_PADDING = ("zeros", "replicate")


def sobel(image: torch.Tensor, padding: str = "zeros") -> tuple[torch.Tensor, torch.Tensor]:
    """Sobel gradients (gx, gy) of (B, H, W) images, same size.

    ``padding="zeros"`` (the authors') treats pixels outside the image as 0; ``"replicate"`` repeats
    the border pixels, so a constant image has zero gradient everywhere.

    Matches the authors' ``nn.Conv2d(1, 1, 3, padding=1)`` with kernels ``[[1, 0, -1], [2, 0, -2],
    [1, 0, -1]]`` (x) and its transpose ``[[1, 2, 1], [0, 0, 0], [-1, -2, -1]]`` (y) applied as
    cross-correlation: ``gx[i, j] = sum_k w_k (I[i+k, j-1] - I[i+k, j+1])``, i.e. the *negative* of
    the derivative along columns (and rows for gy). The sign is irrelevant to every loss here because
    both images get the same operator.
    """
    if padding not in _PADDING:
        raise ValueError(f"unknown padding {padding!r}: choose one of {_PADDING}")
    if padding == "zeros":
        p = torch.nn.functional.pad(image, (1, 1, 1, 1))
    else:
        p = torch.nn.functional.pad(image[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    # Row-smoothed column difference and column-smoothed row difference, written with slices.
    left, right = p[:, :, :-2], p[:, :, 2:]
    dx = left - right  # (B, H+2, W)
    gx = dx[:, :-2] + 2 * dx[:, 1:-1] + dx[:, 2:]
    up, down = p[:, :-2, :], p[:, 2:, :]
    dy = up - down  # (B, H, W+2)
    gy = dy[:, :, :-2] + 2 * dy[:, :, 1:-1] + dy[:, :, 2:]
    return gx, gy


def _centred(a: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """``a`` minus its (weighted) mean per case over the last two axes."""
    if weight is None:
        return a - a.mean(dim=(-2, -1), keepdim=True)
    count = weight.sum(dim=(-2, -1), keepdim=True).clamp_min(1.0)
    return a - (weight * a).sum(dim=(-2, -1), keepdim=True) / count


def _sum(x: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    return x.sum(dim=(-2, -1)) if weight is None else (weight * x).sum(dim=(-2, -1))


def _authors_ncc(a: torch.Tensor, b: torch.Tensor, eps: float, weight: torch.Tensor | None = None) -> torch.Tensor:
    """The authors' ``cal_ncc`` per case: sum(a' b') / sum(sqrt(a'^2 b'^2 + eps)), a' = a - mean(a)."""
    a, b = _centred(a, weight), _centred(b, weight)
    return _sum(a * b, weight) / (_sum(torch.sqrt(a * a * (b * b) + eps), weight) + (0 if weight is None else eps))


def _pearson(a: torch.Tensor, b: torch.Tensor, eps: float, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Textbook correlation per case over the last two axes; 0 where either image is constant."""
    a, b = _centred(a, weight), _centred(b, weight)
    num = _sum(a * b, weight)
    den = torch.sqrt(_sum(a * a, weight) * _sum(b * b, weight) + eps)
    return num / den


def _sobel_weight(weight: torch.Tensor) -> torch.Tensor:
    """Weights of Sobel gradient pixels: the minimum of ``weight`` over each 3 x 3 neighbourhood,
    0 where the neighbourhood leaves the image."""
    p = torch.nn.functional.pad(weight, (1, 1, 1, 1))
    height, width = weight.shape[-2:]
    out = weight
    for di in range(3):
        for dj in range(3):
            out = torch.minimum(out, p[:, di : di + height, dj : dj + width])
    return out


def _sobel_pair(moving, target, name: str, mask, padding: str):
    """The gradient losses' inputs: the Sobel gradients (gx, gy) of ``moving`` and of ``target``
    (checked by :func:`_pair` for ``name``), and the mask's weight at the gradients' pixels (None
    without a mask)."""
    moving, target, weight = _pair(moving, target, name, mask)
    moving_xy, target_xy = sobel(moving, padding), sobel(target, padding)
    return moving_xy, target_xy, None if weight is None else _sobel_weight(weight)


def grad_ncc(
    moving: torch.Tensor, target: torch.Tensor, eps: float = 1e-10, padding: str = "zeros", mask=None
) -> torch.Tensor:
    """The authors' gradient-NCC loss, per case: ``1 - ncc(gx_m, gx_t)/2 - ncc(gy_m, gy_t)/2``.

    Args:
        moving, target: (B, H, W) or (B, 1, H, W) images (any intensity scale).
        eps: added under the square root of each pixel's ``dI^2 dJ^2`` (the authors' 1e-10).
        padding: Sobel border handling, "zeros" (the authors') or "replicate" (see :func:`sobel`).
        mask: optional (B, H, W) pixels to use (see the module docstring).

    Returns:
        (B,) loss in [0, 2]; 0 when the centred Sobel gradients of the two images agree in sign at
        every pixel (in particular for identical images). See the module docstring for how this
        differs from the textbook gradient correlation (:func:`grad_ncc_standard`).
    """
    (mx, my), (tx, ty), weight = _sobel_pair(moving, target, "grad_ncc", mask, padding)
    return 1 - 0.5 * _authors_ncc(mx, tx, eps, weight) - 0.5 * _authors_ncc(my, ty, eps, weight)


def grad_ncc_standard(
    moving: torch.Tensor, target: torch.Tensor, eps: float = 1e-10, padding: str = "zeros", mask=None
) -> torch.Tensor:
    """Textbook gradient-correlation loss (Penney et al. 1998), per case.

    ``1 - (NCC(gx_m, gx_t) + NCC(gy_m, gy_t)) / 2`` with Sobel gradients and Pearson NCC
    ``sum(a' b') / sqrt(sum a'^2 sum b'^2)``. (B,) in [0, 2]; 0 only when each gradient image is a
    positive multiple of the other's (plus a constant).
    """
    (mx, my), (tx, ty), weight = _sobel_pair(moving, target, "grad_ncc_standard", mask, padding)
    return 1 - 0.5 * _pearson(mx, tx, eps, weight) - 0.5 * _pearson(my, ty, eps, weight)


def ncc(moving: torch.Tensor, target: torch.Tensor, eps: float = 1e-10, mask=None) -> torch.Tensor:
    """``1 - `` Pearson correlation of the two images over all (masked) pixels, per case: (B,) in [0, 2]."""
    moving, target, weight = _pair(moving, target, "ncc", mask)
    return 1 - _pearson(moving, target, eps, weight)


def _local_ncc(
    moving: torch.Tensor, target: torch.Tensor, patch: int, eps: float, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean over all ``patch x patch`` windows (stride 1, fully inside the image) of windowed NCC.

    With ``weight``, each window's statistics run over its masked pixels and the window counts in
    the mean by the fraction of its pixels that are masked in.
    """
    pool = torch.nn.functional.avg_pool2d
    # Centre each image first: local NCC is unchanged, and E[x^2] - E[x]^2 loses less to cancellation.
    moving, target = _centred(moving, weight), _centred(target, weight)
    m, t = moving[:, None], target[:, None]
    if weight is None:
        mu_m, mu_t = pool(m, patch, stride=1), pool(t, patch, stride=1)
        var_m = (pool(m * m, patch, stride=1) - mu_m * mu_m).clamp_min(0)
        var_t = (pool(t * t, patch, stride=1) - mu_t * mu_t).clamp_min(0)
        cov = pool(m * t, patch, stride=1) - mu_m * mu_t
        return (cov / torch.sqrt(var_m * var_t + eps)).mean(dim=(1, 2, 3))
    w = weight[:, None]
    fraction = pool(w, patch, stride=1)
    count = fraction.clamp_min(1.0 / (patch * patch))
    mu_m, mu_t = pool(w * m, patch, stride=1) / count, pool(w * t, patch, stride=1) / count
    var_m = (pool(w * m * m, patch, stride=1) / count - mu_m * mu_m).clamp_min(0)
    var_t = (pool(w * t * t, patch, stride=1) / count - mu_t * mu_t).clamp_min(0)
    cov = pool(w * m * t, patch, stride=1) / count - mu_m * mu_t
    corr = cov / torch.sqrt(var_m * var_t + eps)
    return (fraction * corr).sum(dim=(1, 2, 3)) / fraction.sum(dim=(1, 2, 3)).clamp_min(eps)


def _check_patch(name: str, patch, height: int, width: int) -> None:
    if not isinstance(patch, int) or isinstance(patch, bool) or patch < 2 or patch > min(height, width):
        raise ValueError(
            f"{name}: patch size must be an integer in [2, {min(height, width)}] for "
            f"{height} x {width} images, got {patch!r}"
        )


def local_ncc(moving: torch.Tensor, target: torch.Tensor, patch: int = 5, eps: float = 1e-10, mask=None) -> torch.Tensor:
    """``1 - `` the mean over all ``patch x patch`` windows (stride 1, fully inside the image) of
    their Pearson correlation, per case: (B,) in [0, 2].

    Args:
        patch: window side in pixels (an integer from 2 to the image's shorter side; default 5, the
            size :data:`~warpdrr.register.xray_method.REFINE_LEVELS` uses, chosen by measurement in
            ``docs/estimator.md``).
        mask: optional (B, H, W) pixels to use (see the module docstring); a window's statistics run
            over its masked pixels and it counts by the fraction of them.

    Flat windows (zero variance in either image, e.g. air around the anatomy) contribute correlation 0.
    """
    moving, target, weight = _pair(moving, target, "local_ncc", mask)
    _check_patch("local_ncc", patch, *moving.shape[-2:])
    return 1 - _local_ncc(moving, target, patch, eps, weight)


def multiscale_ncc(
    moving: torch.Tensor,
    target: torch.Tensor,
    patch_sizes: tuple = (None, 9),
    weights: tuple = (0.5, 0.5),
    eps: float = 1e-10,
    mask=None,
) -> torch.Tensor:
    """Weighted mean of NCC losses at several scales, per case: (B,).

    Args:
        patch_sizes: ``None`` for the whole image (global :func:`ncc`) or an odd-or-even window size
            in pixels for local NCC averaged over every window position that fits inside the image
            (stride 1, no padding, so no pixel is dropped and none is invented).
        weights: one non-negative weight per patch size; normalised to sum to 1.
        mask: optional (B, H, W) pixels to use (see the module docstring); a window counts by the
            fraction of its pixels in the mask.

    Flat windows (zero variance in either image, e.g. air around the anatomy) contribute correlation 0,
    as in DiffDRR.
    """
    moving, target, weight = _pair(moving, target, "multiscale_ncc", mask)
    if len(patch_sizes) == 0 or len(patch_sizes) != len(weights):
        raise ValueError(
            f"multiscale_ncc: need one weight per patch size, got {len(patch_sizes)} sizes and {len(weights)} weights"
        )
    # Python floats, not a tensor: no host-to-device copy, so a CUDA graph can capture the loss.
    w = [float(x) for x in weights]
    if not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0:
        raise ValueError(f"multiscale_ncc: weights must be non-negative with a positive sum, got {weights}")
    w = [x / sum(w) for x in w]
    height, width = moving.shape[-2:]
    total = 0
    for scale_weight, patch in zip(w, patch_sizes):
        if patch is None:
            corr = _pearson(moving, target, eps, weight)
        else:
            _check_patch("multiscale_ncc", patch, height, width)
            corr = _local_ncc(moving, target, patch, eps, weight)
        total = total + scale_weight * (1 - corr)
    return total


SIMILARITIES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "grad_ncc": grad_ncc,
    "grad_ncc_standard": grad_ncc_standard,
    "ncc": ncc,
    "local_ncc": local_ncc,
    "multiscale_ncc": multiscale_ncc,
}


def get_similarity(similarity) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A loss function from its name in :data:`SIMILARITIES`, or a callable passed through unchanged."""
    if callable(similarity):
        return similarity
    if similarity not in SIMILARITIES:
        raise ValueError(f"unknown similarity {similarity!r}: choose one of {sorted(SIMILARITIES)} or pass a callable")
    return SIMILARITIES[similarity]
