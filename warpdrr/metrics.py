"""Pose-error metrics for registration results: the paper's, the authors' code's, and standard ones.

All poses are (B, 6) tensors ``(rx, ry, rz deg, tx, ty, tz mm)`` in the convention of
:mod:`warpdrr.geometry` (``p_cam = R p_vol + t``, ``R = Rx Ry Rz``). Every metric is per case.

Which rotation error is which (see NOTES, "Their metrics"):

* ``rot_abs``: per-axis Euler-angle error ``|rx_e - rx_t|`` ..., wrapped to [-180, 180] before the
  absolute value. This is what the paper's tables call rotation RMSE / MAE (per-parameter errors).
* ``axis_angle_abs``: the authors' code's rotation error: both rotations are converted to rotation
  vectors (``matrix_to_axis_angle`` of ``euler_to_matrix``) and the *difference of the two vectors*
  is taken per component, in degrees (``rtvec - rtvec_gt`` in their ``ProST_*.py``). It is not the
  rotation vector of ``R_e R_t^T``; for small errors the two agree to first order.
* ``geodesic_deg``: the angle of ``R_e^T R_t`` (the SE(3)/SO(3) geodesic rotation distance).

Translations: ``trans_abs`` is the per-axis |t_e - t_t| in mm (the same in the authors' code, whose
normalised translations are scaled back by their norm factor). ``geodesic_mm`` is the norm of the
translation part of the relative transform ``T_e^{-1} T_t``, i.e. ``||R_e^T (t_t - t_e)|| =
||t_t - t_e||`` (rotations preserve length): the translation distance in mm, reported beside the
rotation angle as a (deg, mm) pair rather than mixed into one number with an arbitrary length scale.
"""

from __future__ import annotations

import math

import torch

from .geometry import Volume, check_pose, euler_to_matrix, matrix_to_axis_angle

__all__ = ["pose_errors", "success", "summarize", "bone_points", "bone_threshold", "SUCCESS_THRESHOLD_MM"]

# The TMI paper's and the success criterion: mean target registration error below 10 mm.
SUCCESS_THRESHOLD_MM = 10.0


def _wrap_deg(x: torch.Tensor) -> torch.Tensor:
    """Wrap angles in degrees to [-180, 180)."""
    return torch.remainder(x + 180.0, 360.0) - 180.0


def pose_errors(estimate: torch.Tensor, truth: torch.Tensor, points: torch.Tensor | None = None) -> dict:
    """Per-case errors of ``estimate`` against ``truth``, both (B, 6) (or (6,), treated as B = 1).

    Args:
        estimate, truth: poses (rx, ry, rz deg; tx, ty, tz mm), same shape, same device.
        points: optional (N, 3) points in the volume frame, mm (e.g. :func:`bone_points`), for mTRE.

    Returns:
        dict of tensors, each with a leading batch axis B:

        * ``rot_abs`` (B, 3) deg: per-axis Euler error, wrapped to [-180, 180] then absolute.
        * ``trans_abs`` (B, 3) mm: per-axis translation error.
        * ``rot_rmse``, ``trans_rmse`` (B,): sqrt(mean of the three squared components).
        * ``rot_mae`` (B,) deg: mean of ``rot_abs``; ``xy_mae`` (B,) mm: mean of |tx|, |ty| errors
          (in-plane); ``z_mae`` (B,) mm: |tz| error (out-of-plane, depth).
        * ``axis_angle_abs`` (B, 3) deg: the authors' per-component |difference of rotation vectors|.
        * ``authors_rot_mae_sum`` (B,) deg and ``authors_trans_mae_sum`` (B,) mm: the authors' "MAE"
          columns, the *sum* of the three absolute components (``axis_angle_abs``, ``trans_abs``).
        * ``geodesic_deg`` (B,): rotation angle of ``R_e^T R_t``; ``geodesic_mm`` (B,): ``||t_e - t_t||``.
        * ``mtre`` (B,) mm, only when ``points`` is given: mean over points of
          ``||(R_e p + t_e) - (R_t p + t_t)||``.
    """
    if isinstance(estimate, torch.Tensor) and estimate.ndim == 1:
        estimate = estimate[None]
    if isinstance(truth, torch.Tensor) and truth.ndim == 1:
        truth = truth[None]
    check_pose(estimate, "estimate")
    check_pose(truth, "truth")
    if estimate.shape != truth.shape:
        raise ValueError(f"estimate {tuple(estimate.shape)} and truth {tuple(truth.shape)} must have the same shape")
    estimate = estimate.detach()
    truth = truth.detach().to(device=estimate.device, dtype=estimate.dtype)
    # Rotation conversions in float64: acos near 0 deg loses about 0.03 deg in float32.
    est64, tru64 = estimate.double(), truth.double()
    R_e, R_t = euler_to_matrix(est64[:, :3]), euler_to_matrix(tru64[:, :3])

    rot_abs = _wrap_deg(est64[:, :3] - tru64[:, :3]).abs()
    trans_abs = (est64[:, 3:] - tru64[:, 3:]).abs()
    aa_abs = torch.rad2deg(matrix_to_axis_angle(R_e) - matrix_to_axis_angle(R_t)).abs()
    relative = R_e.transpose(-1, -2) @ R_t
    cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    out = {
        "rot_abs": rot_abs,
        "trans_abs": trans_abs,
        "rot_rmse": rot_abs.square().mean(-1).sqrt(),
        "trans_rmse": trans_abs.square().mean(-1).sqrt(),
        "rot_mae": rot_abs.mean(-1),
        "xy_mae": trans_abs[:, :2].mean(-1),
        "z_mae": trans_abs[:, 2],
        "axis_angle_abs": aa_abs,
        "authors_rot_mae_sum": aa_abs.sum(-1),
        "authors_trans_mae_sum": trans_abs.sum(-1),
        "geodesic_deg": torch.rad2deg(torch.acos(cos)),
        "geodesic_mm": (est64[:, 3:] - tru64[:, 3:]).norm(dim=-1),
    }
    if points is not None:
        if not isinstance(points, torch.Tensor) or points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
            shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
            raise ValueError(f"points must be a non-empty (N, 3) tensor of volume-frame mm, got {shape}")
        p = points.detach().to(device=estimate.device, dtype=torch.float64)
        moved_e = p @ R_e.transpose(-1, -2) + est64[:, None, 3:]
        moved_t = p @ R_t.transpose(-1, -2) + tru64[:, None, 3:]
        out["mtre"] = (moved_e - moved_t).norm(dim=-1).mean(-1)
    return {k: v.to(estimate.dtype) for k, v in out.items()}


def success(mtre: torch.Tensor, threshold_mm: float = SUCCESS_THRESHOLD_MM) -> torch.Tensor:
    """(B,) bool: registration succeeded when the mean target registration error is below ``threshold_mm``."""
    if not isinstance(mtre, torch.Tensor):
        raise TypeError(f"mtre must be a tensor of mm, got {type(mtre).__name__}")
    if not (isinstance(threshold_mm, (int, float)) and math.isfinite(threshold_mm) and threshold_mm > 0):
        raise ValueError(f"threshold_mm must be a positive number of mm, got {threshold_mm!r}")
    return mtre < threshold_mm


def summarize(errors: dict, threshold_mm: float = SUCCESS_THRESHOLD_MM) -> dict:
    """Means over cases of :func:`pose_errors` output, as plain floats.

    Per-component entries (``rot_abs``, ``trans_abs``, ``axis_angle_abs``) become one float per axis
    (``rot_abs_x`` ...). RMSE rows are aggregated as the **mean of the per-case RMSE** (each case's
    sqrt(mean of its 3 squared errors), then averaged over cases), which is how the authors' tables
    average per-case rows; the pooled root-mean-square over all cases and axes (always >= that mean) is
    added as ``rot_rmse_pooled`` / ``trans_rmse_pooled``. When ``mtre`` is present, ``mtre_median``
    and ``success_rate`` (fraction with mTRE < ``threshold_mm``) are added. ``cases`` counts the rows.
    """
    if not errors:
        raise ValueError("summarize: errors is empty")
    out: dict[str, float] = {}
    for key, value in errors.items():
        value = value.detach().double()
        if value.ndim == 2:
            for axis, name in enumerate("xyz"):
                out[f"{key}_{name}"] = float(value[:, axis].mean())
        else:
            out[key] = float(value.mean())
    out["cases"] = int(next(iter(errors.values())).shape[0])
    if "rot_abs" in errors:
        out["rot_rmse_pooled"] = float(errors["rot_abs"].double().square().mean().sqrt())
    if "trans_abs" in errors:
        out["trans_rmse_pooled"] = float(errors["trans_abs"].double().square().mean().sqrt())
    if "mtre" in errors:
        out["mtre_median"] = float(torch.quantile(errors["mtre"].double(), 0.5))  # mean of the middle two
        out["success_rate"] = float(success(errors["mtre"], threshold_mm).double().mean())
    return out


def bone_threshold(volume: Volume) -> float:
    """The attenuation (1/mm) above which a voxel counts as bone: half of the volume's 99.5th
    percentile of non-zero values, which picks cortical and dense trabecular bone in a pelvis CT and
    every voxel of a bone-segmented volume whose values are roughly uniform. ValueError for a volume
    with no positive value."""
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    values = volume.values.detach().cpu()
    nonzero = values[values > 0]
    if nonzero.numel() == 0:
        raise ValueError("the volume has no positive attenuation values: it holds no bone")
    # quantile() has an input-size limit; a strided subsample estimates the percentile well.
    sample = nonzero[:: max(1, nonzero.numel() // 1_000_000)]
    return 0.5 * float(torch.quantile(sample.float(), 0.995))


def bone_points(
    volume: Volume,
    threshold: float | None = None,
    max_points: int = 4096,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """(N, 3) volume-frame points (x, y, z mm) at centres of voxels holding bone, for mTRE and traces.

    Args:
        volume: the CT (attenuation per mm).
        threshold: attenuation (1/mm) above which a voxel counts as bone; default
            :func:`bone_threshold`.
        max_points: keep at most this many, drawn without replacement (seeded by ``generator``;
            a fixed seed 0 when none is given, so metrics are reproducible).
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(max_points, int) or max_points < 1:
        raise ValueError(f"max_points must be a positive integer, got {max_points!r}")
    values = volume.values.detach().cpu()
    if threshold is None:
        threshold = bone_threshold(volume)
    index = (values > threshold).nonzero()
    if index.shape[0] == 0:
        raise ValueError(f"bone_points: no voxel above threshold {threshold} /mm")
    if index.shape[0] > max_points:
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        index = index[torch.randperm(index.shape[0], generator=gen)[:max_points]]
    D, H, W = volume.shape
    s0, s1, s2 = volume.spacing
    k, i, j = index[:, 0].double(), index[:, 1].double(), index[:, 2].double()
    xyz = torch.stack([(j - (W - 1) / 2) * s2, (i - (H - 1) / 2) * s1, (k - (D - 1) / 2) * s0], -1)
    return xyz.to(torch.float32)
