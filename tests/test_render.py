"""The renderer: Warp kernels against the torch reference, finite differences and pinhole geometry.

Every test with a `device` argument also runs on CUDA (`pytest -m cuda` on the GPU machine).
"""

import gc
import weakref
from dataclasses import replace

import pytest
import torch

import warpdrr as wd
from warpdrr import bridge

# A small detector and volume so that all of this runs in seconds on one CPU core.
GEOMETRY = wd.Geometry(sdd=1020.0, sid=800.0, height=18, width=15, pixel_size=4.0, step=1.5)
# The same detector with rectangular pixels and its centre off the principal point.
OFFSET_GEOMETRY = wd.Geometry(
    sdd=1020.0, sid=800.0, height=18, width=15, pixel_size=4.0, step=1.5, pixel_size_y=3.1, x0=9.0, y0=-6.5
)


def blob_volume(device="cpu", seed=0, shape=(20, 18, 22), spacing=(2.0, 2.5, 1.8)):
    """A smooth random blob surrounded by air: interior gradients everywhere, empty cells around it.

    Smoothed like real anatomy is against its voxels, so finite differences of float32 images see a
    smooth function and not only the kinks of trilinear interpolation.
    """
    g = torch.Generator().manual_seed(seed)
    values = torch.zeros(shape)
    core = torch.rand((1, 1, shape[0] - 8, shape[1] - 6, shape[2] - 8), generator=g) * 0.1
    core = torch.nn.functional.avg_pool3d(core, 3, stride=1, padding=1, count_include_pad=False)[0, 0]
    values[4:-4, 3:-3, 4:-4] = core
    return wd.Volume(values.to(device), spacing)


def random_poses(n, seed, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    half = torch.tensor([15.0, 15.0, 15.0, 10.0, 10.0, 30.0], dtype=dtype)
    return ((torch.rand((n, 6), generator=g, dtype=dtype) * 2 - 1) * half).to(device)


def test_warp_image_equals_reference(device):
    volume = blob_volume(device)
    pose = random_poses(3, seed=1, device=device)
    image = wd.render(volume, pose, GEOMETRY)
    reference = wd.render_reference(volume, pose, GEOMETRY)
    assert image.shape == (3, GEOMETRY.height, GEOMETRY.width) and image.dtype == torch.float32
    assert image.max() > 0.1
    torch.testing.assert_close(image.double(), reference, rtol=1e-4, atol=1e-5)


def test_empty_space_skipping_is_exact(device):
    volume = blob_volume(device)
    pose = random_poses(3, seed=2, device=device).requires_grad_(True)
    weights = torch.randn(3, GEOMETRY.height, GEOMETRY.width, device=device)
    grads = []
    images = []
    for skip, cell in ((False, 8), (True, 2), (True, 5), (True, 8)):
        image = wd.render(volume, pose, GEOMETRY, skip_empty=skip, cell=cell)
        (grad,) = torch.autograd.grad((image * weights).sum(), pose)
        images.append(image)
        grads.append(grad)
    for image, grad in zip(images[1:], grads[1:]):
        torch.testing.assert_close(image, images[0], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(grad, grads[0], rtol=1e-5, atol=1e-6)


def test_pose_gradient_matches_reference_autograd(device):
    volume = blob_volume(device)
    pose = random_poses(4, seed=3, device=device).requires_grad_(True)
    weights = torch.randn(4, GEOMETRY.height, GEOMETRY.width, dtype=torch.float64, device=device)
    (warp_grad,) = torch.autograd.grad((wd.render(volume, pose, GEOMETRY) * weights).sum(), pose)
    (ref_grad,) = torch.autograd.grad((wd.render_reference(volume, pose, GEOMETRY) * weights).sum(), pose)
    torch.testing.assert_close(warp_grad, ref_grad, rtol=2e-4, atol=2e-4 * ref_grad.abs().max().item())


@pytest.mark.parametrize("seed, geometry", [(4, GEOMETRY), (5, GEOMETRY), (6, GEOMETRY), (4, OFFSET_GEOMETRY), (7, OFFSET_GEOMETRY)])
def test_pose_gradient_matches_central_differences(seed, geometry):
    """float64 central differences of the (identical) reference function, per parameter, also with
    rectangular pixels and a detector off the principal point."""
    volume = blob_volume()
    pose = random_poses(1, seed=seed)
    weights = torch.randn(1, geometry.height, geometry.width, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))

    def loss(p):
        return (wd.render_reference(volume, p, geometry) * weights).sum()

    p = pose.clone().requires_grad_(True)
    (warp_grad,) = torch.autograd.grad((wd.render(volume, p, geometry) * weights).sum(), p)
    eps = 1e-4
    fd = torch.zeros(6, dtype=torch.float64)
    for k in range(6):
        step = torch.zeros_like(pose)
        step[0, k] = eps
        fd[k] = (loss(pose + step) - loss(pose - step)) / (2 * eps)
    torch.testing.assert_close(warp_grad[0], fd, rtol=2e-3, atol=2e-3 * fd.abs().max().item())


def test_pose_gradient_matches_warp_finite_differences():
    """The kernels' own float32 image, differenced with a step large against float32 rounding."""
    volume = blob_volume()
    pose = random_poses(2, seed=7)
    weights = torch.randn(2, GEOMETRY.height, GEOMETRY.width, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    p = pose.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad((wd.render(volume, p, GEOMETRY) * weights).sum(), p)
    eps = 0.02
    fd = torch.zeros_like(pose)
    for k in range(6):
        step = torch.zeros_like(pose)
        step[:, k] = eps
        plus = (wd.render(volume, pose + step, GEOMETRY).double() * weights).sum((1, 2))
        minus = (wd.render(volume, pose - step, GEOMETRY).double() * weights).sum((1, 2))
        fd[:, k] = (plus - minus) / (2 * eps)
    torch.testing.assert_close(grad, fd, rtol=2e-2, atol=2e-2 * fd.abs().max().item())


def test_volume_gradient(device):
    volume = blob_volume(device)
    values = volume.values.clone().requires_grad_(True)
    pose = random_poses(2, seed=8, device=device)
    weights = torch.randn(2, GEOMETRY.height, GEOMETRY.width, device=device)
    (warp_grad,) = torch.autograd.grad((wd.render(wd.Volume(values, volume.spacing), pose, GEOMETRY) * weights).sum(), values)
    ref_values = volume.values.clone().requires_grad_(True)
    ref = wd.render_reference(wd.Volume(ref_values, volume.spacing), pose, GEOMETRY)
    (ref_grad,) = torch.autograd.grad((ref * weights.double()).sum(), ref_values)
    assert warp_grad.abs().sum() > 0
    # Voxels in the surrounding air get gradient too: skipping is off when values require grad.
    assert warp_grad[0].abs().sum() > 0 or warp_grad[-1].abs().sum() > 0
    torch.testing.assert_close(warp_grad, ref_grad.float(), rtol=1e-4, atol=1e-4 * ref_grad.abs().max().item())
    # The image is linear in the values, so a central difference of any size is exact up to rounding.
    flat = warp_grad.flatten()
    for index in [int(flat.abs().argmax()), int(flat.abs().argmin()), 1234]:
        bump = torch.zeros_like(volume.values).flatten()
        bump[index] = 0.5
        bump = bump.reshape(volume.shape)
        plus = (wd.render_reference(wd.Volume(volume.values + bump, volume.spacing), pose, GEOMETRY) * weights.double()).sum()
        minus = (wd.render_reference(wd.Volume(volume.values - bump, volume.spacing), pose, GEOMETRY) * weights.double()).sum()
        assert float(flat[index]) == pytest.approx(float((plus - minus) / 1.0), rel=1e-3, abs=1e-4)


def test_reference_is_twice_differentiable():
    volume = blob_volume(shape=(12, 12, 12), spacing=(5.0, 5.0, 5.0))
    g = wd.Geometry(sdd=1020.0, sid=800.0, height=5, width=4, pixel_size=10.0, step=4.0)
    pose = random_poses(1, seed=9).requires_grad_(True)
    image = wd.render_reference(volume, pose, g)
    (grad,) = torch.autograd.grad(image.square().sum(), pose, create_graph=True)
    (second,) = torch.autograd.grad(grad.square().sum(), pose)
    assert torch.isfinite(second).all() and second.abs().sum() > 0


PINHOLE_GEOMETRIES = {
    "centred-square": wd.Geometry(sdd=1020.0, sid=800.0, height=61, width=71, pixel_size=1.0, step=0.25),
    # Centred square pixels would put the voxel 6.5 columns and about 9 rows away.
    "offset-rectangular": wd.Geometry(
        sdd=1020.0, sid=800.0, height=41, width=71, pixel_size=1.0, step=0.25, pixel_size_y=1.7, x0=6.5, y0=-9.0
    ),
}


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("name", sorted(PINHOLE_GEOMETRIES))
def test_single_voxel_projects_onto_its_pinhole_pixel(device, backend, name):
    """A point at camera (X, Y, Z) projects to x = X * sdd / (sid + Z), y likewise, and so onto
    column (x - x0) / pixel_size + (W - 1) / 2 and row (y - y0) / pixel_size_y + (H - 1) / 2: with
    the detector centred on the beam and square pixels, and with rectangular pixels and the
    detector's centre at (x0, y0) from the principal point."""
    values = torch.zeros(41, 41, 41)
    values[20 + 6, 20 - 5, 20 + 8] = 1.0  # volume point (x, y, z) = (8, -5, 6) * spacing
    spacing = 2.0
    volume = wd.Volume(values.to(device), (spacing,) * 3)
    g = PINHOLE_GEOMETRIES[name]
    pose = torch.tensor([[0.0, 0.0, 0.0, 7.0, -3.0, 20.0]], dtype=torch.float64, device=device)
    image = wd.render(volume, pose, g, backend=backend)[0].cpu().double()
    point = torch.tensor([8.0, -5.0, 6.0], dtype=torch.float64) * spacing + pose[0, 3:].cpu()
    scale = g.sdd / (g.sid + point[2])
    col = (point[0] * scale - g.x0) / g.pixel_size + (g.width - 1) / 2
    row = (point[1] * scale - g.y0) / g.pixel_size_y + (g.height - 1) / 2
    peak = int(image.argmax())
    assert (peak // g.width, peak % g.width) == (round(float(row)), round(float(col)))
    rows, cols = torch.meshgrid(torch.arange(g.height), torch.arange(g.width), indexing="ij")
    total = image.sum()
    assert float((image * rows).sum() / total) == pytest.approx(float(row), abs=0.05)
    assert float((image * cols).sum() / total) == pytest.approx(float(col), abs=0.05)


def test_moving_the_detector_by_one_pitch_shifts_the_image_by_one_pixel():
    """x0 = pixel_size puts column j where column j + 1 was (and y0 = pixel_size_y row i where row
    i + 1 was): the same rays up to the rounding of the pixel positions."""
    volume = blob_volume()
    pose = random_poses(2, seed=25)
    base = wd.render(volume, pose, OFFSET_GEOMETRY)
    g = OFFSET_GEOMETRY
    moved = wd.render(volume, pose, replace(g, x0=g.x0 + g.pixel_size, y0=g.y0 + g.pixel_size_y))
    assert not torch.allclose(moved, base)
    torch.testing.assert_close(moved[:, :-1, :-1], base[:, 1:, 1:], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("sampler", ["exact", "texture"])
@pytest.mark.parametrize("skip", [False, True])
def test_every_kernel_honours_the_detector_intrinsics(device, sampler, skip, monkeypatch):
    """Images (forward), pose gradients (pose adjoint, whole rays and split into segments) and volume
    gradients (volume adjoint) with rectangular pixels and an offset detector, against the torch
    reference and its autograd. (The smooth blob: on rough values a sample a hair from a voxel face
    has float32 and float64 gradients from either side of it.)"""
    volume = blob_volume(device)
    geometry = replace(OFFSET_GEOMETRY, step=0.3)
    pose = random_poses(3, seed=26, device=device)
    reference_pose = pose.clone().requires_grad_(True)
    reference = wd.render_reference(volume, reference_pose, geometry)
    weights = torch.rand(reference.shape, generator=torch.Generator().manual_seed(26), dtype=torch.float64).to(device)
    (reference_grad,) = torch.autograd.grad((reference * weights).sum(), reference_pose)
    for segments in (1, 3):
        force_segments(monkeypatch, segments)
        leaf = pose.float().requires_grad_(True)
        image = wd.render(volume, leaf, geometry, sampler=sampler, skip_empty=skip, cell=2)
        (grad,) = torch.autograd.grad((image * weights.float()).sum(), leaf)
        tolerance = 1e-4 if device == "cpu" or sampler == "exact" else 5e-3
        reference = reference.detach()
        torch.testing.assert_close(image.double(), reference, rtol=tolerance, atol=tolerance * float(reference.max()))
        # float32 rays (sample positions good to ~1e-7 of the ~1 m from the source) against float64
        # ones: the small tz components differ by a few 1e-3 of the largest component.
        torch.testing.assert_close(grad.double(), reference_grad, rtol=1e-3, atol=5e-3 * float(reference_grad.abs().max()))
    values = volume.values.clone().requires_grad_(True)
    image = wd.render(wd.Volume(values, volume.spacing), pose, geometry)
    (grad_values,) = torch.autograd.grad((image * weights.float()).sum(), values)
    reference_values = volume.values.clone().requires_grad_(True)
    reference = wd.render_reference(wd.Volume(reference_values, volume.spacing), pose, geometry)
    (reference_grad_values,) = torch.autograd.grad((reference * weights).sum(), reference_values)
    torch.testing.assert_close(grad_values.double(), reference_grad_values.double(), rtol=1e-4,
                               atol=1e-4 * float(reference_grad_values.abs().max()))


def test_ray_directions_follow_the_detector_intrinsics():
    g = wd.Geometry(sdd=1000.0, sid=700.0, height=3, width=4, pixel_size=2.0, step=1.0, pixel_size_y=5.0, x0=1.0, y0=-2.0)
    directions = wd.ray_directions(g, torch.float64)
    # Pixel (row 0, column 3): x = 1 + (3 - 1.5) * 2 = 4, y = -2 + (0 - 1) * 5 = -7, z = sdd.
    expected = torch.tensor([4.0, -7.0, 1000.0], dtype=torch.float64)
    torch.testing.assert_close(directions[0, 3], expected / expected.norm())


def centroid_spread(image):
    cols = torch.arange(image.shape[-1], dtype=torch.float64)
    profile = image.double().sum(-2)
    mean = (profile * cols).sum() / profile.sum()
    return torch.sqrt((profile * (cols - mean) ** 2).sum() / profile.sum())


def test_magnification_is_sdd_over_source_distance():
    """Two points 60 mm apart at depth z appear sdd / (sid + z) * 60 mm apart on the detector.

    Moving the object by +tz (towards the detector) therefore shrinks it, as in a real C-arm.
    """
    values = torch.zeros(9, 9, 81)
    values[4, 4, 40 - 30] = 1.0
    values[4, 4, 40 + 30] = 1.0
    volume = wd.Volume(values, (1.0, 1.0, 1.0))
    g = wd.Geometry(sdd=1020.0, sid=800.0, height=3, width=301, pixel_size=0.5, step=0.2)
    spreads = []
    for tz in (0.0, 100.0, -100.0):
        image = wd.render(volume, torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, tz]]), g)[0]
        spreads.append(float(centroid_spread(image)) * g.pixel_size)
        assert spreads[-1] == pytest.approx(30.0 * g.sdd / (g.sid + tz), rel=2e-3)
    assert spreads[1] < spreads[0] < spreads[2]
    assert spreads[0] / 30.0 == pytest.approx(g.magnification, rel=2e-3)


def test_identity_pose_is_parallel_projection_in_the_far_field():
    volume = blob_volume()
    D, H, W = volume.shape
    s0, s1, s2 = volume.spacing
    # A source very far away makes the rays parallel; pixels then sit on the voxel columns when
    # pixel_size * sid / sdd equals the voxel size (square voxels in x, y are needed for that).
    values = volume.values
    square = wd.Volume(values, (s0, 2.0, 2.0))
    sid = 1.0e6
    # The detector 50 mm past the isocentre, beyond the blob's +-20 mm: the whole blob is in the beam.
    g = wd.Geometry(sdd=sid + 50.0, sid=sid, height=H, width=W, pixel_size=2.0 * (sid + 50.0) / sid, step=0.05)
    image = wd.render(square, torch.zeros(1, 6), g)[0]
    torch.testing.assert_close(image, values.sum(0) * s0, rtol=2e-3, atol=2e-4)


def test_batch_independence(device):
    volume = blob_volume(device)
    poses = random_poses(5, seed=10, dtype=torch.float32, device=device)
    together = wd.render(volume, poses, GEOMETRY)
    for b in range(5):
        alone = wd.render(volume, poses[b : b + 1], GEOMETRY)
        assert torch.equal(alone[0], together[b])
    shuffled = wd.render(volume, poses.flip(0), GEOMETRY)
    assert torch.equal(shuffled.flip(0), together)


def test_pose_gradient_of_a_case_ignores_its_batch_mates(device):
    volume = blob_volume(device)
    poses = random_poses(4, seed=11, dtype=torch.float32, device=device).requires_grad_(True)
    image = wd.render(volume, poses, GEOMETRY)
    (grad_all,) = torch.autograd.grad(image.square().sum(), poses)
    single = poses[2:3].detach().clone().requires_grad_(True)
    (grad_single,) = torch.autograd.grad(wd.render(volume, single, GEOMETRY).square().sum(), single)
    torch.testing.assert_close(grad_all[2:3], grad_single, rtol=1e-6, atol=1e-7)


def test_repeated_backward_and_retain_graph(device):
    volume = blob_volume(device)
    pose = random_poses(2, seed=12, dtype=torch.float32, device=device).requires_grad_(True)
    image = wd.render(volume, pose, GEOMETRY)
    loss = image.square().sum()
    loss.backward(retain_graph=True)
    first = pose.grad.clone()
    loss.backward()
    torch.testing.assert_close(pose.grad, 2 * first)  # torch accumulates; the bridge never doubles or zeroes
    pose.grad = None
    wd.render(volume, pose, GEOMETRY).square().sum().backward()
    assert torch.equal(pose.grad, first)  # deterministic: bit-identical on a fresh graph


def test_threads_rendering_at_once_each_get_their_own_images():
    # Threads share the recorded launches (same detector and batch); each must still get its own
    # volume's image and gradient.
    from concurrent.futures import ThreadPoolExecutor

    volumes = [blob_volume(seed=s) for s in range(4)]
    pose = random_poses(2, seed=18, dtype=torch.float32)

    def image_and_grad(volume):
        leaf = pose.clone().requires_grad_(True)
        image = wd.render(volume, leaf, GEOMETRY)
        (grad,) = torch.autograd.grad(image.square().sum(), leaf)
        return image.detach(), grad

    expected = [image_and_grad(v) for v in volumes]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda i: image_and_grad(volumes[i % 4]), range(64)))
    for i, (image, grad) in enumerate(results):
        assert torch.equal(image, expected[i % 4][0])
        assert torch.equal(grad, expected[i % 4][1])


def test_grad_output_buffer_reuse_does_not_corrupt_gradients():
    volume = blob_volume()
    pose = random_poses(1, seed=13, dtype=torch.float32).requires_grad_(True)
    grad_out = torch.ones(1, GEOMETRY.height, GEOMETRY.width)
    results = []
    for _ in range(3):
        image = wd.render(volume, pose, GEOMETRY)
        (g,) = torch.autograd.grad(image, pose, grad_out)
        results.append(g)
    assert results[0].abs().sum() > 0
    for g in results[1:]:
        assert torch.equal(g, results[0])


def test_replayed_launches_take_each_calls_arguments(device):
    # Same detector and batch, so every call after the first replays the same recorded launches; the
    # volumes, spacings, steps and distances differ, and each call must see only its own.
    volumes = [blob_volume(device), blob_volume(device, seed=3, shape=(16, 20, 18), spacing=(1.5, 2.0, 2.2))]
    geometries = [GEOMETRY, wd.Geometry(sdd=900.0, sid=700.0, height=18, width=15, pixel_size=3.5, step=1.2)]
    poses = random_poses(2, seed=15, device=device)
    for volume, geometry in [(volumes[0], geometries[0]), (volumes[1], geometries[1]), (volumes[0], geometries[1])] * 2:
        pose = poses.float().requires_grad_(True)
        image = wd.render(volume, pose, geometry)
        (grad,) = torch.autograd.grad(image.square().sum(), pose)
        reference_pose = poses.clone().requires_grad_(True)
        reference = wd.render_reference(volume, reference_pose, geometry)
        (reference_grad,) = torch.autograd.grad(reference.square().sum(), reference_pose)
        torch.testing.assert_close(image.double(), reference, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(grad.double(), reference_grad, rtol=2e-3, atol=1e-3)


def test_a_later_render_leaves_an_earlier_ones_backward_alone(device):
    # Renders of two volumes (other spacings and values) on the same detector and batch replay the
    # same recorded launches; the first's backward, run after the second's forward, must still use
    # the first's spacing and volume.
    first = blob_volume(device)
    second = blob_volume(device, seed=3, spacing=(1.5, 2.0, 2.2))
    poses = random_poses(2, seed=22, device=device)
    pose = poses.float().requires_grad_(True)
    image = wd.render(first, pose, GEOMETRY)
    wd.render(second, poses.float().requires_grad_(True), GEOMETRY).sum().backward()
    (grad,) = torch.autograd.grad(image.square().sum(), pose)
    reference_pose = poses.clone().requires_grad_(True)
    (reference_grad,) = torch.autograd.grad(
        wd.render_reference(first, reference_pose, GEOMETRY).square().sum(), reference_pose
    )
    torch.testing.assert_close(grad.double(), reference_grad, rtol=1e-3, atol=1e-4)


def test_renders_keep_no_tensor_alive(device):
    # The bridge caches Warp descriptors of the tensors it launches on; images, gradients and poses
    # must still be freed once the caller drops them (a cache holding them took 1.2 GB at batch 256).
    volume = blob_volume(device)
    pose = random_poses(3, seed=23, dtype=torch.float32, device=device).requires_grad_(True)
    image = wd.render(volume, pose, GEOMETRY)
    (grad,) = torch.autograd.grad(image.square().sum(), pose)
    refs = [weakref.ref(t) for t in (image, grad)]
    del image, grad
    gc.collect()
    assert all(ref() is None for ref in refs)


def test_odd_detector_sizes_and_any_batch():
    volume = blob_volume()
    g = wd.Geometry(sdd=1020.0, sid=800.0, height=37, width=23, pixel_size=2.5, step=2.0)
    pose = random_poses(7, seed=14)
    torch.testing.assert_close(wd.render(volume, pose, g).double(), wd.render_reference(volume, pose, g), rtol=1e-4, atol=1e-5)


def test_ray_missing_the_volume_gives_zero():
    volume = blob_volume()
    image = wd.render(volume, torch.tensor([[0.0, 0.0, 0.0, 5000.0, 0.0, 0.0]]), GEOMETRY)
    assert torch.equal(image, torch.zeros_like(image))


def test_only_anatomy_between_source_and_detector_is_in_the_beam(device):
    # GEOMETRY's source is at z = -800 mm, its detector at z = +220; the blob is about 40 mm across.
    volume = blob_volume(device)
    depths = torch.tensor([-900.0, -800.0, 0.0, 220.0, 400.0], dtype=torch.float64)
    pose = torch.zeros((5, 6), dtype=torch.float64)
    pose[:, 5] = depths
    image = wd.render(volume, pose.to(device), GEOMETRY).double().cpu()
    torch.testing.assert_close(image, wd.render_reference(volume, pose.to(device), GEOMETRY).cpu(), rtol=1e-4, atol=1e-5)
    total = image.sum((1, 2))
    assert total[0] == 0 and total[4] == 0  # wholly behind the source, wholly beyond the detector
    # Cut by the detector plane: the half before it only (the projection of the near half is smaller
    # than the whole blob's, so compare with the whole blob's line integrals along the central ray).
    centre = (GEOMETRY.height // 2, GEOMETRY.width // 2)
    assert 0 < image[3][centre] < 0.75 * image[2][centre]
    assert total[1] > 0  # straddling the source: the half ahead of it


@pytest.mark.parametrize(
    "pose, error, word",
    [
        (torch.tensor([[0.0, float("nan"), 0, 0, 0, 0]]), ValueError, "NaN"),
        (torch.tensor([[0.0, 0, 0, float("inf"), 0, 0]]), ValueError, "infinity"),
        # Finite in float64, infinite in the kernels' float32.
        (torch.tensor([[0.0] * 6, [0.0, 0, 0, 0, 1e39, 0]], dtype=torch.float64), ValueError, r"float32.*rows \[1\]"),
        (torch.zeros(6), ValueError, r"\(B, 6\)"),
        (torch.zeros(2, 7), ValueError, r"\(B, 6\)"),
        (torch.zeros(0, 6), ValueError, "empty"),
        (torch.zeros(1, 6, dtype=torch.int64), TypeError, "floating point"),
        ([[0.0] * 6], TypeError, "torch tensor"),
    ],
)
def test_bad_poses_are_rejected(pose, error, word, device):
    # The NaN / infinity test is a kernel queued ahead of the ray march (on CUDA its answer is read
    # after the march is queued); the error is the one check_pose gives.
    pose = pose.to(device) if isinstance(pose, torch.Tensor) else pose
    for sampler in ("exact", "texture"):
        with pytest.raises(error, match=word):
            wd.render(blob_volume(device), pose, GEOMETRY, sampler=sampler)
    # A rejected call leaves nothing behind (recorded launches, the pending NaN test) that the next,
    # good call could see.
    good = random_poses(2, seed=16, dtype=torch.float32, device=device)
    torch.testing.assert_close(wd.render(blob_volume(device), good, GEOMETRY).double(),
                               wd.render_reference(blob_volume(device), good.double(), GEOMETRY), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_kernels_march_no_samples_on_a_non_finite_pose(bad, device):
    # The renderer rejects such a pose, but only after its kernels have been queued on it (the test
    # is itself a kernel): they must end (no 2**31-sample march) and leave the other poses of the
    # batch alone. The test's flag says which batches were bad.
    volume = blob_volume(device)
    poses = random_poses(3, seed=17, dtype=torch.float32, device=device)
    for column in range(6):
        broken = poses.clone()
        broken[1, column] = bad
        broken.requires_grad_(True)
        finite_test = bridge.FiniteTest(torch.device(device))
        image = bridge.march(volume, broken, GEOMETRY, skip_empty=True, cell=8, sampler="exact", finite_test=finite_test)
        with pytest.raises(ValueError, match=r"rows \[1\]"):
            finite_test.raise_unless_finite(broken)
        (grad,) = torch.autograd.grad(image.sum(), broken)
        assert torch.equal(image[1], torch.zeros_like(image[1]))
        assert torch.equal(image[[0, 2]], wd.render(volume, poses[[0, 2]], GEOMETRY))
        assert torch.isfinite(grad[[0, 2]]).all()


def test_device_mismatch_and_bad_options_are_rejected():
    volume = blob_volume()
    with pytest.raises(ValueError, match="move one with"):
        wd.render(volume, torch.zeros(1, 6, device="meta"), GEOMETRY)
    with pytest.raises(ValueError, match="unknown backend"):
        wd.render(volume, torch.zeros(1, 6), GEOMETRY, backend="cuda")
    with pytest.raises(ValueError, match="cell"):
        wd.render(volume, torch.zeros(1, 6), GEOMETRY, cell=0)
    with pytest.raises(TypeError, match="Volume"):
        wd.render(volume.values, torch.zeros(1, 6), GEOMETRY)
    with pytest.raises(TypeError, match="Geometry"):
        wd.render(volume, torch.zeros(1, 6), (1020, 800))


@pytest.mark.cuda
def test_cuda_matches_cpu():
    volume = blob_volume()
    pose = random_poses(3, seed=15, dtype=torch.float32).requires_grad_(True)
    cpu_image = wd.render(volume, pose, GEOMETRY)
    (cpu_grad,) = torch.autograd.grad(cpu_image.sum(), pose)
    cuda_pose = pose.detach().cuda().requires_grad_(True)
    cuda_image = wd.render(volume.to("cuda"), cuda_pose, GEOMETRY)
    (cuda_grad,) = torch.autograd.grad(cuda_image.sum(), cuda_pose)
    torch.testing.assert_close(cuda_image.cpu(), cpu_image, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(cuda_grad.cpu(), cpu_grad, rtol=1e-4, atol=1e-4)


@pytest.mark.cuda
def test_kernels_run_on_torchs_current_stream():
    """Under ``torch.cuda.stream(side)`` the kernels must be ordered on the side stream: the images
    and pose gradients torch reads right after render and backward, on that stream, are complete.
    The side stream is held back by a GPU sleep before the backward, so a kernel queued on any other
    stream would run too early (before its input gradient exists) or be read too early."""
    volume = wd.pelvis_phantom(1).to("cuda")
    geometry = wd.Geometry.paper()
    pose = wd.sample_poses(64, "gao", torch.Generator().manual_seed(21)).cuda()
    weights = torch.rand((64, geometry.height, geometry.width), generator=torch.Generator().manual_seed(22)).cuda()
    expected = wd.render(volume, pose, geometry)
    leaf = pose.clone().requires_grad_(True)
    (expected_grad,) = torch.autograd.grad((wd.render(volume, leaf, geometry) * weights).sum(), leaf)
    torch.cuda.synchronize()

    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        side_leaf = pose.clone().requires_grad_(True)
        image = wd.render(volume, side_leaf, geometry)
        image_copy = image.detach().clone()  # read on the side stream, right after the launch
        torch.cuda._sleep(20_000_000)  # tens of milliseconds of GPU time on the side stream only
        (grad,) = torch.autograd.grad((image * weights).sum(), side_leaf)
        grad_copy = grad.clone()
    torch.cuda.current_stream().wait_stream(side)
    torch.testing.assert_close(image_copy, expected, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad_copy, expected_grad, rtol=1e-5, atol=1e-5)


def test_texture_sampler(device):
    """Software filtering on CPU is exact; CUDA's hardware filter keeps 8 fractional weight bits."""
    volume = blob_volume(device)
    pose = random_poses(3, seed=16, dtype=torch.float32, device=device)
    exact = wd.render(volume, pose, GEOMETRY)
    texture = wd.render(volume, pose, GEOMETRY, sampler="texture")
    tolerance = 1e-6 if device == "cpu" else 5e-3
    torch.testing.assert_close(texture, exact, rtol=tolerance, atol=tolerance * float(exact.max()))
    with pytest.raises(ValueError, match="unknown sampler"):
        wd.render(volume, pose, GEOMETRY, sampler="cubic")


# --- The kernels' zero-padded volume, cell-by-cell skipping and specialised launches. ---


def test_texture_follows_the_volume_not_its_address(device):
    """Consecutive volumes of one shape and an in-place edit each get a texture of their own values.
    (The cache is keyed by the volume's padded copy, not by address: an address reuse cannot be forced
    here, so this checks the behaviour, not that case.)"""
    pose = random_poses(2, seed=17, dtype=torch.float32, device=device)
    tolerance = 1e-6 if device == "cpu" else 5e-3
    for seed in range(3):
        volume = blob_volume(device, seed=seed)
        exact = wd.render(volume, pose, GEOMETRY)
        texture = wd.render(volume, pose, GEOMETRY, sampler="texture")
        torch.testing.assert_close(texture, exact, rtol=tolerance, atol=tolerance * float(exact.max()))
        del volume, exact, texture
    volume = blob_volume(device, seed=5)
    wd.render(volume, pose, GEOMETRY, sampler="texture")
    with torch.no_grad():
        volume.values.mul_(0.5)
    exact = wd.render(volume, pose, GEOMETRY)
    texture = wd.render(volume, pose, GEOMETRY, sampler="texture")
    torch.testing.assert_close(texture, exact, rtol=tolerance, atol=tolerance * float(exact.max()))


@pytest.mark.parametrize("cell", [1, 2, 4])
def test_empty_space_is_the_chessboard_distance_to_occupied_cells(cell):
    from scipy import ndimage

    values = torch.zeros(30, 20, 26)
    values[2, 3, 4] = 1.0
    values[25, 15, 20] = 2.0
    occupied = bridge.occupied_cells(values, cell).numpy().astype(bool)
    expected = ndimage.distance_transform_cdt(~occupied, metric="chessboard").clip(max=255)
    distance = bridge.empty_space(values, cell)
    assert distance.dtype == torch.uint8 and distance.shape == occupied.shape
    assert distance.max() >= 4  # far enough apart for leaps over several cells
    assert (distance.numpy() == expected).all()


def test_occupied_cells_are_those_that_touch_non_zero_voxels():
    values = torch.zeros(20, 20, 20)
    values[9, 3, 15] = 1.0
    occ = bridge.occupied_cells(values, 4)
    assert occ.shape == (6, 6, 6)
    # Continuous index u touches voxel n when u in (n - 1, n + 1): cells holding (u + 1) / 4 in (n/4, (n+2)/4).
    expected = torch.zeros(6, 6, 6, dtype=torch.uint8)
    for cz in range(6):
        for cy in range(6):
            for cx in range(6):
                near = all(c * 4 < n + 2 and (c + 1) * 4 > n for c, n in ((cz, 9), (cy, 3), (cx, 15)))
                expected[cz, cy, cx] = near
    assert torch.equal(occ, expected)


def test_padded_volume_follows_in_place_changes(device):
    """The padded copy the samplers read is cached; in-place writes to the values must refresh it."""
    volume = blob_volume(device)
    pose = random_poses(2, seed=17, dtype=torch.float32, device=device).requires_grad_(True)
    for skip in (False, True):
        wd.render(volume, pose, GEOMETRY, skip_empty=skip)  # fills the caches
    volume.values.mul_(2.0)
    volume.values[8:11, 6:9, 5:7] = 0.07  # also changes which cells are occupied
    fresh = wd.Volume(volume.values.clone(), volume.spacing)
    for skip in (False, True):
        image = wd.render(volume, pose, GEOMETRY, skip_empty=skip)
        expected = wd.render(fresh, pose, GEOMETRY, skip_empty=skip)
        assert torch.equal(image, expected)
        (grad,) = torch.autograd.grad(image.sum(), pose)
        (expected_grad,) = torch.autograd.grad(expected.sum(), pose)
        assert torch.equal(grad, expected_grad)
    torch.testing.assert_close(
        image.double(), wd.render_reference(volume, pose.detach().double(), GEOMETRY), rtol=1e-4, atol=1e-5
    )


def assert_skipping_is_the_dense_march(volume, pose, cells, device, sampler="exact"):
    """Images and pose gradients of sum(w * I) with skipping at each cell size equal the dense
    march's: bit for bit on CPU, to float rounding on CUDA (another reduction order)."""
    pose = pose.detach().requires_grad_(True)
    weights = torch.randn(pose.shape[0], GEOMETRY.height, GEOMETRY.width, device=device)

    def run(**options):
        image = wd.render(volume, pose, GEOMETRY, sampler=sampler, **options)
        (grad,) = torch.autograd.grad((image * weights).sum(), pose)
        return image, grad

    dense_image, dense_grad = run(skip_empty=False)
    assert dense_image.max() > 0.1
    for cell in cells:
        image, grad = run(skip_empty=True, cell=cell)
        if device == "cpu":
            assert torch.equal(image, dense_image), cell
            assert torch.equal(grad, dense_grad), cell
        else:
            torch.testing.assert_close(image, dense_image, rtol=1e-6, atol=1e-6)
            torch.testing.assert_close(grad, dense_grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("sampler", ["exact", "texture"])
def test_skipping_matches_dense_march_for_any_cell(device, sampler):
    """Cell-by-cell marching evaluates exactly the dense march's non-zero samples in the same order:
    bit-identical images and pose gradients on CPU, for cells of 1 voxel up to one larger than the volume."""
    pose = random_poses(3, seed=18, dtype=torch.float32, device=device)
    assert_skipping_is_the_dense_march(blob_volume(device), pose, (1, 3, 8, 64), device, sampler)


def test_leaps_over_empty_cells_keep_the_dense_march(device):
    """A probe in an empty cell far from anything occupied leaps over the cube of empty cells around
    it (bridge.empty_space): with small bodies scattered in air, at oblique poses, the image and the
    pose gradient are still the dense march's, bit for bit on CPU."""
    values = torch.zeros(28, 24, 30)
    g = torch.Generator().manual_seed(4)
    for z, y, x in ((3, 4, 5), (20, 6, 24), (12, 18, 10), (24, 20, 4)):
        values[z : z + 2, y : y + 3, x : x + 2] = 0.05 + 0.1 * torch.rand((2, 3, 2), generator=g)
    volume = wd.Volume(values.to(device), (2.0, 2.5, 1.8))
    assert bridge.empty_space(volume.values, 1).max() >= 5
    pose = random_poses(3, seed=19, dtype=torch.float32, device=device)
    assert_skipping_is_the_dense_march(volume, pose, (1, 2, 3), device)


def rough_volume(device):
    """Rough values (not the smooth blob: summed in another order, many pixels would differ in their
    last bits, so equality tests the order) with two slabs of air to skip, and a geometry whose rays
    have several segments of samples."""
    values = torch.rand((20, 18, 22), generator=torch.Generator().manual_seed(3))
    values[:6] = 0.0
    values[:, :, :6] = 0.0
    volume = wd.Volume(values.to(device), (2.0, 2.5, 1.8))
    geometry = wd.Geometry(sdd=1020.0, sid=800.0, height=18, width=15, pixel_size=4.0, step=0.3)
    assert wd.kernels.segments_per_ray(volume.shape, volume.spacing, geometry.step) >= 3
    assert 0.0 < bridge.occupied_cells(volume.values, 2).float().mean() < 0.9
    return volume, geometry


def force_segments(monkeypatch, segments):
    """Make every launch split its rays into ``segments`` (None: the volume's segments_per_ray)."""
    def policy(device, rays, shape, spacing, step):
        return wd.kernels.segments_per_ray(tuple(shape), spacing, step) if segments is None else segments

    monkeypatch.setattr(bridge, "segments_for_launch", policy)


@pytest.mark.parametrize("skip", [False, True])
def test_pose_adjoint_split_into_segments_sums_the_same_terms(device, skip, monkeypatch):
    """Small CUDA launches march the pose adjoint a block per (pixel block, segment): the same terms
    as one thread per ray, added in another order, so equal to float rounding, and close to the
    torch reference's gradient. With fewer segments than a ray needs, the last one takes the rest."""
    volume, geometry = rough_volume(device)
    pose = random_poses(3, seed=24, dtype=torch.float32, device=device)

    def pose_grad():
        leaf = pose.clone().requires_grad_(True)
        image = wd.render(volume, leaf, geometry, skip_empty=skip, cell=2)
        return torch.autograd.grad((image * image.detach().flip(-1)).sum(), leaf)[0]

    force_segments(monkeypatch, 1)
    whole = pose_grad()
    force_segments(monkeypatch, None)
    split = pose_grad()
    force_segments(monkeypatch, 2)
    two = pose_grad()
    assert whole.abs().max() > 1e-3
    assert not torch.equal(split, whole)  # the split did run: another order of additions
    # float32 sums of some thousand terms in another order: a few 1e-5 relative.
    torch.testing.assert_close(split, whole, rtol=5e-5, atol=1e-5)
    torch.testing.assert_close(two, whole, rtol=5e-5, atol=1e-5)
    reference_pose = pose.double().requires_grad_(True)
    reference = wd.render_reference(volume, reference_pose, geometry)
    (reference_grad,) = torch.autograd.grad((reference * reference.detach().flip(-1)).sum(), reference_pose)
    torch.testing.assert_close(split.double(), reference_grad, rtol=1e-3, atol=1e-3)


def test_segments_cover_the_longest_ray():
    """segments_per_ray bounds every ray's samples: rays along the support box's diagonal, the
    longest chord, have no more samples than the segments hold."""
    shape, spacing, step = (20, 18, 22), (2.0, 2.5, 1.8), 0.3
    box = torch.tensor([(n + 1) * d for n, d in zip(shape, spacing)], dtype=torch.float64)
    samples = int((box.norm() / step).floor()) + 1  # at most this many (k + 0.5) * step in the chord
    assert samples <= wd.kernels.segments_per_ray(shape, spacing, step) * wd.kernels.SEGMENT


def test_only_small_cuda_launches_split_their_rays():
    shape, spacing, step = (20, 18, 22), (2.0, 2.5, 1.8), 0.3
    assert bridge.segments_for_launch(torch.device("cpu"), 1, shape, spacing, step) == 1
    if torch.cuda.is_available():
        cuda = torch.device("cuda")
        per_sm = bridge.SPLIT_RAYS_PER_SM * bridge.sm_count(cuda)
        assert bridge.segments_for_launch(cuda, per_sm, shape, spacing, step) == wd.kernels.segments_per_ray(shape, spacing, step)
        assert bridge.segments_for_launch(cuda, per_sm + 1, shape, spacing, step) == 1


def test_samples_at_the_support_edges(device):
    """A volume non-zero up to its faces, rays whose samples land on the support's ends (u = -1 and
    u = grid along the beam) and rays grazing a side face just inside it: the padded lookup must give
    zero padding's values there, with and without skipping."""
    g = torch.Generator().manual_seed(19)
    values = 0.01 + 0.05 * torch.rand((9, 7, 11), generator=g)
    volume = wd.Volume(values.to(device), (1.0, 1.0, 1.0))
    geometry = wd.Geometry(sdd=1020.0, sid=800.0, height=7, width=9, pixel_size=0.5, step=1.0)
    # tz = 0.5 puts samples (k + 0.5) * step exactly at the support's ends along the central ray;
    # tx, ty move the central ray to within 1e-3 voxel of a side face, inside the support.
    edge_x = (11 + 1) / 2 - 1e-3
    edge_y = (7 + 1) / 2 - 1e-3
    pose = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.5],
            [0.0, 0.0, 0.0, edge_x, 0.0, 0.5],
            [0.0, 0.0, 0.0, -edge_x, 0.0, 0.5],
            [0.0, 0.0, 0.0, 0.0, edge_y, 0.5],
            [0.0, 0.0, 0.0, 0.0, -edge_y, 0.5],
            [0.0, 0.0, 0.0, edge_x, edge_y, 0.5],
        ],
        dtype=torch.float64,
        device=device,
    )
    reference = wd.render_reference(volume, pose, geometry)
    dense = wd.render(volume, pose, geometry, skip_empty=False)
    torch.testing.assert_close(dense.double(), reference, rtol=1e-4, atol=1e-6)
    for cell in (1, 4):
        torch.testing.assert_close(wd.render(volume, pose, geometry, cell=cell), dense, rtol=1e-6, atol=1e-7)
    # The grazing rays see only a sliver of the face voxels: small but not zero.
    centre = (geometry.height // 2, geometry.width // 2)
    assert 0 < float(dense[1][centre]) < 0.01 * float(dense[0][centre])


def test_padded_lookup_is_zero_padding_for_any_point():
    """The kernels' trilinear value and gradient on the padded copy against the torch reference
    (zero padding, no copy) at points in, on the edge of, just outside and far outside the grid."""
    import warp as wp

    from warpdrr.kernels import raymarch
    from warpdrr.reference import trilinear_reference

    @wp.kernel
    def probe(padded: wp.array3d(dtype=wp.float32), points: wp.array(dtype=wp.vec3), value: wp.array(dtype=float), grad: wp.array(dtype=wp.vec3)):
        t = wp.tid()
        value[t] = raymarch.trilinear(padded, points[t])
        grad[t] = raymarch.trilinear_gradient(padded, points[t])

    g = torch.Generator().manual_seed(20)
    values = 0.5 + torch.rand((5, 4, 6), generator=g)
    volume = wd.Volume(values, (1.0, 1.0, 1.0))
    grid = torch.tensor([6.0, 4.0, 5.0])
    special = torch.tensor([-1e6, -3.5, -2.0, -1.5, -1.0 - 1e-5, -1.0, -1.0 + 1e-5, -0.5, 0.0, 1e6])
    points = [torch.rand((200, 3), generator=g) * (grid + 6) - 3]
    for a in range(3):
        for x in torch.cat([special, grid[a] - 1 + torch.tensor([0.0, 0.5]), grid[a] + torch.tensor([-1e-5, 0.0, 1e-5, 0.5, 1.0, 1.5, 7.0])]):
            p = torch.rand((3, 3), generator=g) * grid - 0.5
            p[:, a] = x
            points.append(p)
    points = torch.cat(points).contiguous()
    padded = bridge.padded_values(volume.values, raymarch.VOLUME_PAD)
    value = wp.zeros(len(points), dtype=float, device="cpu")
    grad = wp.zeros(len(points), dtype=wp.vec3, device="cpu")
    wp.launch(probe, dim=len(points), inputs=[wp.from_torch(padded), wp.from_torch(points, dtype=wp.vec3), value, grad], device="cpu")
    u = points.double().requires_grad_(True)
    expected = trilinear_reference(values.double(), u)
    (expected_grad,) = torch.autograd.grad(expected.sum(), u)
    torch.testing.assert_close(wp.to_torch(value).double(), expected.detach(), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(wp.to_torch(grad).double(), expected_grad, rtol=1e-5, atol=1e-5)
    outside = ((points < -1) | (points >= grid)).any(-1)
    assert outside.sum() > 30 and torch.equal(wp.to_torch(value)[outside], torch.zeros(int(outside.sum())))


def test_pose_kernels_match_torch_pose_conversion_and_its_autograd(device):
    """The kernels' pose conversion (``pose_rt``, which every ray-march thread calls) and chain rule
    (dL/dR, dL/dt -> dL/dpose) against warpdrr.pose_to_rt and torch autograd through it, at poses far
    from zero (up to 170 deg, where a sign slip would show)."""
    import warp as wp

    from warpdrr import kernels

    @wp.kernel
    def convert(poses: wp.array2d(dtype=wp.float32), rotations: wp.array(dtype=wp.mat33), translations: wp.array(dtype=wp.vec3)):
        b = wp.tid()
        rot, trans = kernels.pose_rt(poses, b)
        rotations[b] = rot
        translations[b] = trans

    g = torch.Generator().manual_seed(11)
    pose = ((torch.rand((7, 6), generator=g) * 2 - 1) * torch.tensor([170.0, 85.0, 170.0, 50.0, 50.0, 200.0])).to(device)
    blocks = 300  # more than a CUDA block's threads: each thread adds several blocks' partials
    partials = torch.randn((7, blocks, kernels.POSE_ADJOINT_SIZE), generator=g).to(device)
    rotations = torch.empty((7, 3, 3), device=device)
    translations = torch.empty((7, 3), device=device)
    grad_pose = torch.empty((7, 6), device=device)
    launcher = bridge.Launcher(pose.device)
    a = launcher.array
    launcher.launch(convert, 7, [a(pose), a(rotations, wp.mat33), a(translations, wp.vec3)])
    block = kernels.ADJOINT_BLOCK if device == "cuda" else 1  # as the bridge launches it (tiled)
    launcher.launch(kernels.pose_gradient, (7,), [a(pose), a(partials), a(grad_pose)], block_dim=block)
    pose64 = pose.double().requires_grad_(True)
    r_ref, t_ref = wd.pose_to_rt(pose64)
    torch.testing.assert_close(rotations.double(), r_ref.detach(), atol=2e-6, rtol=0)
    assert torch.equal(translations, pose[:, 3:])
    summed = partials.double().sum(1)
    loss = (r_ref.reshape(7, 9) * summed[:, :9]).sum() + (t_ref * summed[:, 9:]).sum()
    (expected,) = torch.autograd.grad(loss, pose64)
    torch.testing.assert_close(grad_pose.double(), expected, rtol=1e-5, atol=1e-6)


# --- render_channels: several volumes on one grid, four channels per march. ---


@pytest.mark.parametrize("count", [1, 3, 5])
@pytest.mark.parametrize("skip", [False, True])
def test_each_channel_is_the_render_of_its_values(device, count, skip):
    """Channel c of render_channels is render() of a Volume of channel c's values (the same rays,
    samples and interpolant), for one channel, a partial group of four and more than one group;
    with rectangular pixels and an offset detector too."""
    spacing = (2.0, 2.5, 1.8)
    values = [blob_volume(device, seed=seed, spacing=spacing).values for seed in range(count)]
    # Channels empty where others are not: a cell empty in one channel is not empty in the group.
    values[0] = values[0].clone()
    values[0][:, :, :11] = 0.0
    channels = torch.stack(values)
    pose = random_poses(3, seed=27, dtype=torch.float32, device=device)
    for geometry in (GEOMETRY, OFFSET_GEOMETRY):
        images = wd.render_channels(channels, spacing, pose, geometry, skip_empty=skip, cell=2)
        assert images.shape == (3, count, geometry.height, geometry.width) and images.dtype == torch.float32
        for c in range(count):
            expected = wd.render(wd.Volume(channels[c], spacing), pose, geometry, skip_empty=skip, cell=2)
            assert expected.max() > 0.1
            torch.testing.assert_close(images[:, c], expected, rtol=1e-6, atol=1e-6)


def test_render_channels_is_forward_only_and_checks_its_inputs(device):
    spacing = (2.0, 2.5, 1.8)
    channels = torch.stack([blob_volume(device).values] * 2)
    pose = random_poses(2, seed=28, dtype=torch.float32, device=device).requires_grad_(True)
    images = wd.render_channels(channels.clone().requires_grad_(True), spacing, pose, GEOMETRY)
    assert not images.requires_grad  # not differentiable, and says so by not requiring grad
    with pytest.raises(TypeError, match="float32"):
        wd.render_channels(channels.double(), spacing, pose, GEOMETRY)
    with pytest.raises(ValueError, match=r"\(C, D, H, W\)"):
        wd.render_channels(channels[0], spacing, pose, GEOMETRY)
    with pytest.raises(ValueError, match="empty"):
        wd.render_channels(channels[:0], spacing, pose, GEOMETRY)
    with pytest.raises(TypeError, match="torch tensor"):
        wd.render_channels(channels.cpu().numpy(), spacing, pose, GEOMETRY)
    with pytest.raises(ValueError, match="spacing"):
        wd.render_channels(channels, (1.0, -1.0, 1.0), pose, GEOMETRY)
    with pytest.raises(ValueError, match="NaN or infinity"):
        wd.render_channels(torch.full_like(channels, float("nan")), spacing, pose, GEOMETRY)
    with pytest.raises(ValueError, match="move one with"):
        wd.render_channels(channels, spacing, pose.detach().to("meta"), GEOMETRY)
    with pytest.raises(TypeError, match="Geometry"):
        wd.render_channels(channels, spacing, pose, (1020.0, 800.0))
    bad = pose.detach().clone()
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError, match=r"rows \[1\]"):
        wd.render_channels(channels, spacing, bad, GEOMETRY)
    with pytest.raises(ValueError, match="cell"):
        wd.render_channels(channels, spacing, pose, GEOMETRY, cell=0)


# --- Sizes and steps the kernels cannot serve: refused before anything is allocated. ---


def test_a_step_so_large_that_rays_get_no_or_one_sample_is_refused(device):
    volume = blob_volume(device)
    pose = random_poses(1, seed=29, device=device)
    channels = volume.values[None]
    for step in (1e6, 30.0):  # the blob's support is 42 x 47.5 x 41.4 mm: 30 mm would leave 1 sample
        geometry = replace(GEOMETRY, step=step)
        for call in (
            lambda: wd.render(volume, pose, geometry),
            lambda: wd.render_reference(volume, pose, geometry),
            lambda: wd.GraphedRenderer(volume, geometry, 1),
            lambda: wd.render_channels(channels, volume.spacing, pose, geometry),
        ):
            with pytest.raises(ValueError, match="step = .* mm is too large for this volume"):
                call()
    assert wd.render(volume, pose, replace(GEOMETRY, step=20.0)).max() > 0  # at most half the smallest side


def test_a_step_so_small_that_rays_get_more_samples_than_the_kernels_count_is_refused(monkeypatch):
    volume = blob_volume()  # smallest voxel side 1.8 mm
    with pytest.raises(ValueError, match=r"too small for this volume: under 0.01 of its smallest voxel"):
        wd.render(volume, torch.zeros(1, 6), replace(GEOMETRY, step=0.0179))
    assert wd.render(volume, torch.zeros(1, 6), replace(GEOMETRY, step=0.018)).max() > 0  # the bound passes
    monkeypatch.setattr(wd.geometry, "MIN_STEP_PER_VOXEL", 0.0)
    with pytest.raises(ValueError, match=r"too small for this volume: its longest ray would get .* 2\*\*31"):
        wd.render(volume, torch.zeros(1, 6), replace(GEOMETRY, step=1e-8))


def test_huge_detectors_and_batches_are_refused_before_allocating(monkeypatch):
    volume = blob_volume()
    huge = wd.Geometry(height=200_000, width=200_000, pixel_size=0.01)
    pose = torch.zeros(1, 6)
    many = torch.zeros(1, 6).expand(10**9, 6)  # a billion poses in 24 bytes
    for call in (
        lambda: wd.render(volume, pose, huge),
        lambda: wd.render(volume, many, GEOMETRY),
        lambda: wd.render_reference(volume, many, GEOMETRY),
        lambda: wd.render_channels(volume.values[None].expand(4, -1, -1, -1), volume.spacing, many, GEOMETRY),
        lambda: wd.GraphedRenderer(volume, huge, 1),
        lambda: wd.GraphedRenderer(volume, GEOMETRY, 10**9),
    ):
        with pytest.raises(ValueError, match=r"would allocate .* GiB .* above warpdrr.geometry.max_render_bytes"):
            call()
    # The limit is the caller's to change.
    monkeypatch.setattr(wd.geometry, "max_render_bytes", 1000)
    with pytest.raises(ValueError, match="max_render_bytes"):
        wd.render(volume, torch.zeros(1, 6), GEOMETRY)  # 18 x 15 float32: 1080 bytes
    monkeypatch.setattr(wd.geometry, "max_render_bytes", 2000)
    assert wd.render(volume, torch.zeros(1, 6), GEOMETRY).shape == (1, 18, 15)
    # Past the memory limit, a Warp launch has at most 2**31 threads: a clear error too.
    monkeypatch.setattr(wd.geometry, "max_render_bytes", 2**50)
    with pytest.raises(ValueError, match="more than a Warp launch's 2\\*\\*31"):
        wd.render(volume, pose, wd.Geometry(height=50_000, width=50_000, pixel_size=0.01))
