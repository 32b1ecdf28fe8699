"""Piecewise-linear interpolation of torch tensors (torch has no ``np.interp``).

One implementation for the knots of the CT-number calibration (``simulate.materials``) and the
phantom's shape profiles (``phantom.pelvis``), on any device. It computes in float64 the way
``np.interp`` does, so its values are ``np.interp``'s, cast to the input's dtype.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["piecewise_linear"]


def piecewise_linear(x: torch.Tensor, xp: Sequence[float], fp: Sequence[float]) -> torch.Tensor:
    """``fp`` interpolated linearly between the knots ``xp`` (increasing) at ``x`` (any shape),
    constant beyond the end knots; same shape, dtype and device as ``x``.

    >>> piecewise_linear(torch.tensor([-1.0, 0.5, 3.0]), [0.0, 1.0, 2.0], [0.0, 10.0, 0.0])
    tensor([0., 5., 0.])
    """
    if len(xp) != len(fp) or len(xp) < 2:
        raise ValueError(f"piecewise_linear needs at least 2 knots and as many values, got {len(xp)} and {len(fp)}")
    knots = torch.as_tensor(xp, dtype=torch.float64, device=x.device)
    values = torch.as_tensor(fp, dtype=torch.float64, device=x.device)
    if not bool((knots[1:] > knots[:-1]).all()):
        raise ValueError("piecewise_linear's knots xp must be strictly increasing")
    at = x.to(torch.float64)
    # The interval [xp[j], xp[j + 1]) holding each point, as np.interp picks it.
    j = (torch.bucketize(at, knots, right=True) - 1).clamp(0, len(knots) - 2)
    slope = (values[j + 1] - values[j]) / (knots[j + 1] - knots[j])
    inside = slope * (at - knots[j]) + values[j]
    out = torch.where(at < knots[0], values[0], torch.where(at >= knots[-1], values[-1], inside))
    return out.to(x.dtype)
