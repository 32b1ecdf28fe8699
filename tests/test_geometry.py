import json
import math

import pytest
import numpy as np
import torch

import warpdrr as wd


def test_presets_match_notes():
    paper = wd.Geometry.paper()
    assert (paper.sdd, paper.sid, paper.height, paper.width, paper.pixel_size) == (1020, 800, 128, 128, 2.176)
    code = wd.Geometry.prost_code()
    assert (code.sdd, code.sid, code.height, code.width, code.pixel_size) == (1020, 620, 128, 128, 2.92)
    assert code.step == 1.75


def test_with_detector_keeps_field_of_view():
    g = wd.Geometry.paper().with_detector(37, 64)
    assert (g.height, g.width) == (37, 64)
    assert g.width * g.pixel_size <= 128 * 2.176 + 1e-9
    assert g.pixel_size == pytest.approx(2.176 * 128 / 64)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"sdd": -1.0}, "sdd"),
        ({"sid": float("nan")}, "sid"),
        ({"height": 0}, "height"),
        ({"width": 12.5}, "width"),
        ({"step": 0.0}, "step"),
        ({"sid": 1200.0}, "smaller than sdd"),
    ],
)
def test_geometry_rejects_bad_values(kwargs, word):
    with pytest.raises(ValueError, match=word):
        wd.Geometry(**kwargs)


def test_with_detector_scales_each_axis_by_its_own_ratio():
    g = wd.Geometry(height=100, width=80, pixel_size=2.0, pixel_size_y=3.0, x0=5.0, y0=-4.0)
    small = g.with_detector(25, 40)
    assert (small.pixel_size, small.pixel_size_y) == (4.0, 12.0)
    assert small.width * small.pixel_size == g.width * g.pixel_size
    assert small.height * small.pixel_size_y == g.height * g.pixel_size_y
    assert (small.x0, small.y0) == (5.0, -4.0)  # the detector's centre stays where it is
    assert g.with_detector(50) == g.with_detector(50, 50)


def test_geometry_dict_round_trip():
    g = wd.Geometry.prost_code()
    assert wd.Geometry.from_dict(g.to_dict()) == g
    offset = wd.Geometry(pixel_size=0.5, pixel_size_y=0.6, x0=1.5, y0=-2.0)
    assert wd.Geometry.from_dict(offset.to_dict()) == offset
    assert offset.to_dict()["pixel_size_y"] == 0.6 and offset.to_dict()["x0"] == 1.5


def test_geometry_dict_without_intrinsics_loads_as_square_and_centred():
    """Checkpoints store geometry dicts written before pixel_size_y, x0 and y0 existed."""
    old = {"sdd": 1020.0, "sid": 800.0, "height": 128, "width": 128, "pixel_size": 2.176, "step": 1.0}
    g = wd.Geometry.from_dict(old)
    assert g == wd.Geometry.paper()
    assert (g.pixel_size_y, g.x0, g.y0) == (2.176, 0.0, 0.0)
    with pytest.raises(ValueError, match="needs sid"):
        wd.Geometry.from_dict({k: v for k, v in old.items() if k != "sid"})


def test_square_pixels_are_stored_as_the_row_pitch():
    g = wd.Geometry(pixel_size=1.25)
    assert g.pixel_size_y == 1.25 and g == wd.Geometry(pixel_size=1.25, pixel_size_y=1.25)
    with pytest.raises(TypeError):
        wd.Geometry(1020.0, 800.0, 128, 128, 2.0, 1.0, 2.0)  # pixel_size_y, x0, y0 are keyword-only


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"pixel_size_y": 0.0}, "pixel_size_y"),
        ({"pixel_size_y": -1.0}, "pixel_size_y"),
        ({"x0": float("inf")}, "x0"),
        ({"y0": float("nan")}, "y0"),
    ],
)
def test_geometry_rejects_bad_intrinsics(kwargs, word):
    with pytest.raises(ValueError, match=word):
        wd.Geometry(**kwargs)


def test_euler_convention_is_rx_ry_rz():
    angles = torch.tensor([30.0, -20.0, 50.0], dtype=torch.float64)
    a = torch.deg2rad(angles)
    rx = torch.tensor([[1, 0, 0], [0, math.cos(a[0]), -math.sin(a[0])], [0, math.sin(a[0]), math.cos(a[0])]])
    ry = torch.tensor([[math.cos(a[1]), 0, math.sin(a[1])], [0, 1, 0], [-math.sin(a[1]), 0, math.cos(a[1])]])
    rz = torch.tensor([[math.cos(a[2]), -math.sin(a[2]), 0], [math.sin(a[2]), math.cos(a[2]), 0], [0, 0, 1]])
    expected = (rx @ ry @ rz).to(torch.float64)
    assert torch.allclose(wd.euler_to_matrix(angles), expected, atol=1e-12)


def test_euler_round_trip():
    g = torch.Generator().manual_seed(0)
    angles = (torch.rand(200, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([179.0, 89.0, 179.0])
    back = wd.matrix_to_euler(wd.euler_to_matrix(angles))
    assert torch.allclose(back, angles, atol=1e-8)


def test_axis_angle_round_trip_and_small_angles():
    g = torch.Generator().manual_seed(1)
    v = torch.randn(300, 3, generator=g, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand(300, 1, generator=g, dtype=torch.float64) * 3.1
    R = wd.axis_angle_to_matrix(v)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-12)
    assert torch.allclose(wd.matrix_to_axis_angle(R), v, atol=1e-7)
    tiny = torch.tensor([[1e-9, -2e-9, 3e-9]], dtype=torch.float64, requires_grad=True)
    wd.axis_angle_to_matrix(tiny).sum().backward()
    assert torch.isfinite(tiny.grad).all()


def test_axis_angle_near_pi():
    v = torch.tensor([[0.0, math.pi - 1e-9, 0.0], [math.pi / math.sqrt(2), -math.pi / math.sqrt(2), 0.0]], dtype=torch.float64)
    back = wd.matrix_to_axis_angle(wd.axis_angle_to_matrix(v))
    # At pi, v and -v are the same rotation.
    assert torch.allclose(wd.axis_angle_to_matrix(back), wd.axis_angle_to_matrix(v), atol=1e-7)


def test_sample_poses_ranges_and_errors():
    g = torch.Generator().manual_seed(0)
    p = wd.sample_poses(5000, "extended", g)
    assert p.shape == (5000, 6)
    assert p[:, :3].abs().max() <= 45 and p[:, 3:].abs().max() <= 50
    assert p[:, :3].abs().max() > 44 and p[:, 3:].abs().max() > 49
    q = wd.sample_poses(10, "gao", torch.Generator().manual_seed(3))
    assert torch.equal(q, wd.sample_poses(10, "gao", torch.Generator().manual_seed(3)))
    with pytest.raises(ValueError, match="unknown pose range"):
        wd.sample_poses(3, "huge")
    with pytest.raises(ValueError, match="positive integer"):
        wd.sample_poses(0)


def test_volume_validation():
    with pytest.raises(ValueError, match="empty"):
        wd.Volume(torch.zeros(0, 4, 4), (1, 1, 1))
    with pytest.raises(ValueError, match=r"\(D, H, W\)"):
        wd.Volume(torch.zeros(4, 4), (1, 1, 1))
    with pytest.raises(TypeError, match="float32"):
        wd.Volume(torch.zeros(4, 4, 4, dtype=torch.float64), (1, 1, 1))
    with pytest.raises(ValueError, match="NaN"):
        wd.Volume(torch.full((2, 2, 2), float("nan")), (1, 1, 1))
    with pytest.raises(ValueError, match="spacing"):
        wd.Volume(torch.zeros(2, 2, 2), (1, 0, 1))
    v = wd.Volume(torch.zeros(3, 4, 5).numpy(), (1.0, 2.0, 3.0))
    assert v.shape == (3, 4, 5) and v.extent == (3.0, 8.0, 15.0)


def test_volume_carries_hu_on_its_grid_and_device():
    Volume = wd.Volume
    values = torch.full((4, 5, 6), 0.02)
    hu = torch.full((4, 5, 6), 40.0)
    volume = Volume(values, (1.0, 2.0, 3.0), hu=hu)
    assert volume.to("cpu").hu is not None and torch.equal(volume.to("cpu").hu, hu)
    assert Volume(values, (1.0, 1.0, 1.0)).hu is None
    with pytest.raises(ValueError, match="hu has shape"):
        Volume(values, (1.0, 1.0, 1.0), hu=torch.zeros(4, 5, 5))
    with pytest.raises(TypeError, match="float32"):
        Volume(values, (1.0, 1.0, 1.0), hu=torch.zeros(4, 5, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        Volume(values, (1.0, 1.0, 1.0), hu=torch.full((4, 5, 6), float("nan")))


# --- Bad geometry values: each is refused with a message naming the field and the value. ---


def test_distances_accept_numpy_and_zero_dim_tensor_numbers_stored_as_float():
    g = wd.Geometry(
        sdd=np.float32(1000.0), sid=torch.tensor(700.0), height=np.int32(40), width=torch.tensor(30),
        pixel_size=np.float64(1.5), step=torch.tensor(2.0, dtype=torch.float64), x0=np.float32(1.25), y0=-2,
    )
    assert g == wd.Geometry(sdd=1000.0, sid=700.0, height=40, width=30, pixel_size=1.5, step=2.0, x0=1.25, y0=-2.0)
    for name in ("sdd", "sid", "pixel_size", "pixel_size_y", "step", "x0", "y0"):
        assert type(getattr(g, name)) is float, name
    assert type(g.height) is int and type(g.width) is int
    json.dumps(g.to_dict())  # plain Python numbers


@pytest.mark.parametrize("value", [True, np.bool_(False), torch.tensor(True), torch.tensor([1.0]), "1.0", None])
def test_distances_refuse_bools_and_non_numbers(value):
    with pytest.raises(TypeError, match="Geometry.step must be a number"):
        wd.Geometry(step=value)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"sdd": 1e39, "sid": 800.0}, "sdd = 1e\\+39 mm is beyond what the float32 kernels"),
        ({"sdd": 2e20, "sid": 800.0}, "sdd = 2e\\+20 mm"),  # finite in float32, its square is not
        ({"step": 1e-46}, "step = 1e-46 mm rounds to zero in float32"),
        ({"x0": -1e30}, "x0"),
        ({"pixel_size": 1e16, "width": 1000}, "detector reaches .* along its width"),
    ],
)
def test_geometry_beyond_float32_range_is_an_error(kwargs, words):
    with pytest.raises(ValueError, match=words):
        wd.Geometry(**kwargs)


@pytest.mark.parametrize("args, word", [((-4,), "height"), ((0,), "height"), ((8, -1), "width"), ((8, 2.5), "width")])
def test_with_detector_names_the_detector_size(args, word):
    with pytest.raises(ValueError, match=f"with_detector: {word} must be a positive integer number of pixels"):
        wd.Geometry.paper().with_detector(*args)


def test_perturb_poses_stays_within_its_bounds_and_repeats_with_its_seed():
    poses = wd.sample_poses(400, "gao", generator=torch.Generator().manual_seed(0)).double()
    near = wd.perturb_poses(poses, 10.0, 15.0, torch.Generator().manual_seed(1))
    offsets = near - poses
    assert near.dtype == torch.float64 and near.shape == poses.shape
    assert offsets[:, :3].abs().max() <= 10.0 and offsets[:, 3:].abs().max() <= 15.0
    # Uniform over the whole box, not a corner of it: every parameter reaches past 80 % of its bound.
    assert (offsets.abs().amax(0) / torch.tensor([10.0] * 3 + [15.0] * 3, dtype=torch.float64) > 0.8).all()
    assert torch.equal(near, wd.perturb_poses(poses, 10.0, 15.0, torch.Generator().manual_seed(1)))
    assert torch.equal(wd.perturb_poses(poses, 0.0, 0.0), poses)


@pytest.mark.parametrize("rot, trans, message", [(-1.0, 5.0, "rot_deg"), (5.0, float("nan"), "trans_mm"),
                                                 (True, 5.0, "rot_deg")])
def test_perturb_poses_bad_bounds(rot, trans, message):
    with pytest.raises(ValueError, match=message):
        wd.perturb_poses(torch.zeros(2, 6), rot, trans)
    with pytest.raises(ValueError, match=r"shape \(B, 6\)"):
        wd.perturb_poses(torch.zeros(2, 5), 1.0, 1.0)
