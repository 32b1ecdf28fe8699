"""The training target of the learned similarities: which way the pose gradient should point.

Everything is in the coordinates that :func:`warpdrr.register`'s optimiser moves (its default
``rotation="increment"``, :class:`warpdrr.register.Parameterisation`): at a current pose with rotation
``R_c`` and translation ``t_c`` the optimiser's parameters are ``x = (w, t)``, ``R = Exp(w) R_c``
(``w`` a rotation vector in radians about the camera axes, through the volume's centre, starting at
0) and ``t`` in mm. In these coordinates the shortest way to the true pose ``(R*, t*)`` is the
straight line ``x(s) = s * (w*, t* - t_c)``, ``s`` in [0, 1], with ``w* = log(R* R_c^T)``: its rotation
part is the SO(3) geodesic ``Exp(s w*) R_c`` and its translation part the straight segment. (This is
the geodesic of SO(3) x R^3 with rotations about the volume centre, which is what the optimiser can
follow; the authors used the SE(3) log of geomstats, whose rotation part is the same and whose
translation part bends along a screw motion. See docs/learned_similarity.md.)

A similarity ``L`` is "right" at a pose when gradient descent, ``x <- x - lr * dL/dx``, moves along that
line, i.e. when ``-dL/dw`` is parallel to ``w*`` and ``-dL/dt`` to ``t* - t_c``. :func:`direction_loss`
measures how far it is from that, rotation and translation separately (their units differ).
"""

from __future__ import annotations

import torch

from ..geometry import check_pose, euler_to_matrix, matrix_to_axis_angle

__all__ = ["geodesic_direction", "direction_loss", "unit"]


def geodesic_direction(current: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, 6) = (w rad, dt mm): the optimiser step that takes each ``current`` pose exactly to ``truth``.

    Args:
        current, truth: (B, 6) poses (rx, ry, rz deg; tx, ty, tz mm), the convention of
            :mod:`warpdrr.geometry`.

    Returns:
        ``w`` with ``Exp(w) R(current) = R(truth)`` (rotation vector in the camera frame, radians,
        angle in [0, pi]) and ``dt = t(truth) - t(current)`` in mm, in ``current``'s dtype. Computed in
        float64.
    """
    check_pose(current, "current")
    check_pose(truth, "truth")
    if current.shape != truth.shape:
        raise ValueError(f"current {tuple(current.shape)} and truth {tuple(truth.shape)} must have the same shape")
    c, t = current.detach().double(), truth.detach().to(device=current.device).double()
    relative = euler_to_matrix(t[:, :3]) @ euler_to_matrix(c[:, :3]).transpose(-1, -2)
    w = matrix_to_axis_angle(relative)
    return torch.cat([w, t[:, 3:] - c[:, 3:]], -1).to(current.dtype)


def unit(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``v / |v|`` along the last axis, smooth at 0 (``v / sqrt(|v|^2 + eps^2)``, 0 for v = 0)."""
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + eps * eps)


def direction_loss(grad: torch.Tensor, direction: torch.Tensor, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor]:
    """The geodesic-gradient loss of Gao et al. 2020, rotation and translation separately.

    ``rot = || unit(dL/dw) - unit(-w*) ||^2``, ``trans = || unit(dL/dt) - unit(-(t* - t_c)) ||^2``:
    0 when the descent direction ``-dL/dx`` points straight at the truth, 2 when it is orthogonal to
    that, 4 when it points away; ``2 - 2 cos(angle between -grad and the geodesic)``.

    Args:
        grad: (B, 6) ``dL/dx`` in the optimiser's coordinates (per rad, per mm).
        direction: (B, 6) :func:`geodesic_direction` (rad, mm).
        eps: makes the normalisation smooth; a zero gradient scores 1.

    Returns:
        (rot (B,), trans (B,)).
    """
    if grad.shape != direction.shape or grad.ndim != 2 or grad.shape[-1] != 6:
        raise ValueError(f"grad {tuple(grad.shape)} and direction {tuple(direction.shape)} must both be (B, 6)")
    direction = direction.to(grad.dtype)
    rot = (unit(grad[:, :3], eps) + unit(direction[:, :3], eps)).pow(2).sum(-1)
    trans = (unit(grad[:, 3:], eps) + unit(direction[:, 3:], eps)).pow(2).sum(-1)
    return rot, trans
