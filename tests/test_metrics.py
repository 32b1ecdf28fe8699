"""Pose-error metrics on cases with known answers."""

import math

import pytest
import torch

from warpdrr import Volume
from warpdrr.metrics import bone_points, pose_errors, success, summarize


def test_zero_error():
    pose = torch.tensor([[5.0, -3.0, 10.0, 1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    err = pose_errors(pose, pose, points=torch.randn(50, 3) * 40)
    for key, value in err.items():
        assert value.shape[0] == 2, key
        assert float(value.abs().max()) < 1e-3, key


def test_translation_errors():
    truth = torch.zeros(1, 6)
    est = torch.tensor([[0.0, 0.0, 0.0, 3.0, -4.0, 12.0]])
    err = pose_errors(est, truth, points=torch.randn(20, 3))
    torch.testing.assert_close(err["trans_abs"], torch.tensor([[3.0, 4.0, 12.0]]))
    torch.testing.assert_close(err["trans_rmse"], torch.tensor([math.sqrt((9 + 16 + 144) / 3)]))
    torch.testing.assert_close(err["xy_mae"], torch.tensor([3.5]))
    torch.testing.assert_close(err["z_mae"], torch.tensor([12.0]))
    torch.testing.assert_close(err["authors_trans_mae_sum"], torch.tensor([19.0]))
    torch.testing.assert_close(err["geodesic_mm"], torch.tensor([13.0]))
    torch.testing.assert_close(err["mtre"], torch.tensor([13.0]))  # a pure translation moves every point by |t|


def test_euler_errors_wrap_around_180():
    truth = torch.tensor([[179.0, 0.0, -170.0, 0.0, 0.0, 0.0]])
    est = torch.tensor([[-179.0, 0.0, 175.0, 0.0, 0.0, 0.0]])
    err = pose_errors(est, truth)
    torch.testing.assert_close(err["rot_abs"], torch.tensor([[2.0, 0.0, 15.0]]), atol=1e-4, rtol=0)


def test_single_axis_rotation_all_rotation_metrics_agree():
    truth = torch.zeros(3, 6)
    est = torch.zeros(3, 6)
    for axis in range(3):
        est[axis, axis] = 7.0
    err = pose_errors(est, truth)
    expected = torch.eye(3) * 7.0
    torch.testing.assert_close(err["rot_abs"], expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(err["axis_angle_abs"], expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(err["geodesic_deg"], torch.full((3,), 7.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(err["rot_rmse"], torch.full((3,), 7.0 / math.sqrt(3)), atol=1e-4, rtol=0)
    torch.testing.assert_close(err["authors_rot_mae_sum"], torch.full((3,), 7.0), atol=1e-4, rtol=0)


def test_authors_axis_angle_error_is_difference_of_vectors():
    # Truth rotated 30 deg about z, estimate 30 deg about z then 10 deg more about x: the difference of
    # rotation vectors differs from the rotation vector of the relative rotation; check the former.
    from warpdrr import euler_to_matrix, matrix_to_axis_angle

    truth = torch.tensor([[0.0, 0.0, 30.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    est = torch.tensor([[10.0, 0.0, 30.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    err = pose_errors(est, truth)
    v = matrix_to_axis_angle(euler_to_matrix(est[:, :3])) - matrix_to_axis_angle(euler_to_matrix(truth[:, :3]))
    torch.testing.assert_close(err["axis_angle_abs"], torch.rad2deg(v).abs())
    assert float(err["geodesic_deg"]) == pytest.approx(10.0, abs=1e-6)


def test_mtre_of_rotation_about_the_origin():
    # Points on a circle of radius r in the xy plane, rotated by a about z, move by 2 r sin(a / 2).
    r, a = 50.0, 20.0
    phi = torch.linspace(0, 2 * math.pi, 37)[:-1]
    points = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.zeros_like(phi)], -1)
    est = torch.tensor([[0.0, 0.0, a, 0.0, 0.0, 0.0]])
    err = pose_errors(est, torch.zeros(1, 6), points)
    assert float(err["mtre"]) == pytest.approx(2 * r * math.sin(math.radians(a) / 2), rel=1e-5)


def test_success_and_summarize():
    truth = torch.zeros(4, 6)
    est = torch.zeros(4, 6)
    est[:, 5] = torch.tensor([1.0, 5.0, 20.0, 40.0])  # tz errors
    err = pose_errors(est, truth, points=torch.zeros(1, 3))
    assert success(err["mtre"]).tolist() == [True, True, False, False]
    assert success(err["mtre"], threshold_mm=30.0).tolist() == [True, True, True, False]
    s = summarize(err)
    assert s["cases"] == 4
    assert s["success_rate"] == pytest.approx(0.5)
    assert s["z_mae"] == pytest.approx(16.5)
    assert s["trans_abs_z"] == pytest.approx(16.5)
    per_case_rmse = (est[:, 5] ** 2 / 3).sqrt()
    assert s["trans_rmse"] == pytest.approx(float(per_case_rmse.mean()))
    assert s["trans_rmse_pooled"] == pytest.approx(float((est[:, 5] ** 2 / 3).mean().sqrt()))
    assert s["trans_rmse_pooled"] >= s["trans_rmse"]
    assert s["mtre_median"] == pytest.approx(12.5)
    with pytest.raises(ValueError, match="positive"):
        success(err["mtre"], threshold_mm=-1)


def test_bone_points_use_the_volume_frame():
    values = torch.zeros(5, 7, 9)
    values[1, 2, 3] = 0.05  # axis 0 -> z, axis 1 -> y, axis 2 -> x
    values[4, 6, 8] = 0.001  # soft tissue, below the default threshold
    vol = Volume(values, spacing=(2.0, 3.0, 4.0))
    pts = bone_points(vol)
    expected = torch.tensor([[(3 - 4) * 4.0, (2 - 3) * 3.0, (1 - 2) * 2.0]])
    torch.testing.assert_close(pts, expected)
    assert bone_points(vol, threshold=0.0).shape == (2, 3)
    assert bone_points(vol, threshold=0.0, max_points=1).shape == (1, 3)
    with pytest.raises(ValueError, match="no voxel above"):
        bone_points(vol, threshold=1.0)
    with pytest.raises(ValueError, match="no positive"):
        bone_points(Volume(torch.zeros(2, 2, 2), (1.0, 1.0, 1.0)))


def test_bad_inputs():
    with pytest.raises(ValueError, match="same shape"):
        pose_errors(torch.zeros(2, 6), torch.zeros(3, 6))
    with pytest.raises(ValueError, match="NaN"):
        pose_errors(torch.full((1, 6), float("nan")), torch.zeros(1, 6))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        pose_errors(torch.zeros(1, 6), torch.zeros(1, 6), points=torch.zeros(4, 2))
    with pytest.raises(ValueError, match="empty"):
        summarize({})
