"""GraphedRenderer: render()'s images and pose gradients, from fixed buffers and (on CUDA) CUDA graphs;
the buffers never leak one call's pose or image into another's results.

Every test with a `device` argument also runs on CUDA (`pytest -m cuda` on the GPU machine), where
the graphs are captured and replayed.
"""

import pytest
import torch

import warpdrr as wd
from test_render import GEOMETRY, OFFSET_GEOMETRY, blob_volume, force_segments, random_poses, rough_volume


def pools_holding_memory(device):
    """Ids of the CUDA graph memory pools that hold allocator segments on ``device`` (the default
    pool, (0, 0), left out)."""
    index = device.index if device.index is not None else torch.cuda.current_device()
    return {
        tuple(segment["segment_pool_id"])
        for segment in torch.cuda.memory_snapshot()
        if segment["device"] == index and tuple(segment["segment_pool_id"]) != (0, 0)
    }


def image_and_grad(render, pose):
    """The image and the pose gradient of sum(w * image), w fixed (not of the image: a gradient
    comparison must not inherit an image's last-bit differences)."""
    leaf = pose.clone().requires_grad_(True)
    image = render(leaf)
    weights = torch.rand(image.shape, generator=torch.Generator().manual_seed(5)).to(image.device)
    (grad,) = torch.autograd.grad((image * weights).sum(), leaf)
    return image.detach(), grad


def assert_same_image(image, expected, renderer):
    """Bit for bit, unless the renderer's forward graph splits rays into segments (a small CUDA
    batch), whose pixels add the same samples in another order."""
    if renderer.segments == 1:
        assert torch.equal(image, expected)
    else:
        torch.testing.assert_close(image, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("sampler", ["exact", "texture"])
@pytest.mark.parametrize("skip_empty", [True, False])
def test_images_and_pose_gradients_are_renders(device, sampler, skip_empty):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 3, skip_empty=skip_empty, sampler=sampler)
    options = dict(skip_empty=skip_empty, sampler=sampler)
    for seed, dtype in [(30, torch.float32), (31, torch.float64), (32, torch.float32)]:
        pose = random_poses(3, seed=seed, dtype=dtype, device=device)
        image, grad = image_and_grad(renderer, pose)
        expected_image, expected_grad = image_and_grad(lambda p: wd.render(volume, p, GEOMETRY, **options), pose)
        assert image.dtype == torch.float32 and grad.dtype == dtype
        assert image.abs().sum() > 0 and grad.abs().sum() > 0
        assert_same_image(image, expected_image, renderer)
        assert torch.equal(grad, expected_grad)  # the same adjoint launches
        with torch.no_grad():
            assert torch.equal(renderer(pose), image)


@pytest.mark.parametrize("sampler", ["exact", "texture"])
@pytest.mark.parametrize("skip", [False, True])
def test_rays_split_into_segments_give_renders_image(device, sampler, skip, monkeypatch):
    """The forward graph of a small batch runs a thread per (ray, segment) and adds the segments'
    sums: render()'s image of one thread per ray to float rounding (the same samples added in
    another order), the same image every call. With fewer segments than a ray needs, the last one
    takes the rest."""
    volume, geometry = rough_volume(device)
    pose = random_poses(3, seed=21, dtype=torch.float32, device=device)
    options = dict(sampler=sampler, skip_empty=skip, cell=2)
    force_segments(monkeypatch, 1)
    whole = wd.render(volume, pose, geometry, **options)
    assert whole.abs().max() > 0.1
    force_segments(monkeypatch, None)
    renderer = wd.GraphedRenderer(volume, geometry, 3, **options)
    assert renderer.segments >= 3
    split = renderer(pose)
    assert not torch.equal(split, whole)  # the split did run: another order of additions
    torch.testing.assert_close(split, whole, rtol=1e-6, atol=1e-6)
    assert torch.equal(renderer(pose), split)
    force_segments(monkeypatch, 2)
    torch.testing.assert_close(wd.GraphedRenderer(volume, geometry, 3, **options)(pose), whole, rtol=1e-6, atol=1e-6)


def test_split_forward_honours_the_detector_intrinsics(device, monkeypatch):
    """Rectangular pixels and an offset detector through the split forward and the graphed pose
    adjoint: render()'s image (one thread per ray) to float rounding, and its pose gradient."""
    volume = blob_volume(device)
    pose = random_poses(2, seed=62, dtype=torch.float32, device=device)
    force_segments(monkeypatch, 1)
    expected_image, expected_grad = image_and_grad(lambda p: wd.render(volume, p, OFFSET_GEOMETRY), pose)
    force_segments(monkeypatch, 3)
    renderer = wd.GraphedRenderer(volume, OFFSET_GEOMETRY, 2)
    image, grad = image_and_grad(renderer, pose)
    assert expected_image.max() > 0.1
    torch.testing.assert_close(image, expected_image, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad, expected_grad, rtol=5e-5, atol=1e-5)  # the adjoint split in 3 too


def test_renderer_keeps_one_image_of_buffer_and_the_segments_but_the_first(device, monkeypatch):
    """The backward reads its incoming gradient from the buffer the forward wrote the image into (a
    call returns a copy), and a split forward's first segment sums go there too: besides the pose
    and adjoint buffers the renderer holds one image and (segments - 1) segment sums per ray, and
    its images and gradients stay render()'s through alternating forwards and backwards."""
    force_segments(monkeypatch, 3)
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    image_floats = 2 * GEOMETRY.height * GEOMETRY.width
    buffers = renderer.buffers
    assert sorted(buffers) == ["adjoint_partials", "grad_pose", "image", "pose", "segment_sums"]
    # The adjoint's partials are 12 floats per block of rays, and on the CPU a block is one ray.
    large = sorted(v.numel() for name, v in buffers.items() if v.numel() >= image_floats and name != "adjoint_partials")
    assert large == sorted([image_floats, 2 * 2 * wd.kernels.pixel_threads(GEOMETRY.height, GEOMETRY.width)])
    first, second = (random_poses(2, seed=seed, dtype=torch.float32, device=device) for seed in (60, 61))
    for pose in (first, second, first):
        image, grad = image_and_grad(renderer, pose)
        expected_image, expected_grad = image_and_grad(lambda p: wd.render(volume, p, GEOMETRY), pose)
        torch.testing.assert_close(image, expected_image, rtol=1e-6, atol=1e-6)
        assert torch.equal(grad, expected_grad)


def test_each_call_returns_its_own_image(device):
    # The graph writes into one buffer; a call's image must not change when a later call runs.
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    first_pose, second_pose = random_poses(2, seed=33, device=device), random_poses(2, seed=34, device=device)
    first = renderer(first_pose)
    kept = first.clone()
    second = renderer(second_pose)
    assert not torch.equal(first, second)
    assert torch.equal(first, kept)
    assert_same_image(first, wd.render(volume, first_pose, GEOMETRY), renderer)


def test_a_backward_after_a_later_call_uses_its_own_pose(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    poses = [random_poses(2, seed=s, dtype=torch.float32, device=device).requires_grad_(True) for s in (35, 36)]
    weights = torch.rand((2, GEOMETRY.height, GEOMETRY.width), generator=torch.Generator().manual_seed(6)).to(device)
    images = [renderer(p) for p in poses]
    # Backward of the first call after the second has filled the pose buffer, then of the second.
    grads = [torch.autograd.grad((image * weights).sum(), p)[0] for image, p in zip(images, poses)]
    for pose, grad in zip(poses, grads):
        (expected,) = torch.autograd.grad((wd.render(volume, pose, GEOMETRY) * weights).sum(), pose)
        assert torch.equal(grad, expected)


def test_repeated_backward_and_retain_graph(device):
    renderer = wd.GraphedRenderer(blob_volume(device), GEOMETRY, 2)
    pose = random_poses(2, seed=37, dtype=torch.float32, device=device).requires_grad_(True)
    loss = renderer(pose).square().sum()
    loss.backward(retain_graph=True)
    first = pose.grad.clone()
    loss.backward()
    torch.testing.assert_close(pose.grad, 2 * first)
    pose.grad = None
    renderer(pose).square().sum().backward()
    assert torch.equal(pose.grad, first)


def test_non_finite_poses_raise_naming_the_rows(device):
    renderer = wd.GraphedRenderer(blob_volume(device), GEOMETRY, 3)
    pose = random_poses(3, seed=38, device=device)
    pose[1, 4] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or infinity \(batch rows \[1\]\)"):
        renderer(pose)
    pose[1, 4] = 1e39  # finite in float64, infinite in the float32 the kernels compute in
    with pytest.raises(ValueError, match="beyond float32's range"):
        renderer(pose)
    pose[1, 4] = 0.0
    assert_same_image(renderer(pose), wd.render(renderer.volume, pose, GEOMETRY), renderer)  # still usable


def test_a_changed_volume_is_refused(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 1)
    pose = random_poses(1, seed=39, device=device)
    renderer(pose)
    volume.values.mul_(2.0)
    with pytest.raises(ValueError, match="values changed since this GraphedRenderer was built"):
        renderer(pose)
    volume.values = volume.values.clone()
    with pytest.raises(ValueError, match="values changed"):
        renderer(pose)


def test_bad_calls_and_options_are_rejected(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    with pytest.raises(ValueError, match="batches of 2 poses, got 3"):
        renderer(random_poses(3, seed=40, device=device))
    with pytest.raises(ValueError, match=r"shape \(B, 6\)"):
        renderer(torch.zeros((2, 5), device=device))
    with pytest.raises(TypeError, match="floating point"):
        renderer(torch.zeros((2, 6), dtype=torch.int64, device=device))
    if device == "cpu":
        with pytest.raises(ValueError, match="pose is on meta"):
            renderer(torch.zeros((2, 6), device="meta"))
    for batch_size in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="batch_size must be a positive number"):
            wd.GraphedRenderer(volume, GEOMETRY, batch_size)
    with pytest.raises(ValueError, match="unknown sampler"):
        wd.GraphedRenderer(volume, GEOMETRY, 1, sampler="nearest")
    with pytest.raises(ValueError, match="cell must be"):
        wd.GraphedRenderer(volume, GEOMETRY, 1, cell=0)
    with pytest.raises(TypeError, match="geometry must be"):
        wd.GraphedRenderer(volume, None, 1)
    with pytest.raises(TypeError, match="volume must be"):
        wd.GraphedRenderer(volume.values, GEOMETRY, 1)
    trainable = wd.Volume(volume.values.clone().requires_grad_(True), volume.spacing)
    with pytest.raises(ValueError, match="pose only"):
        wd.GraphedRenderer(trainable, GEOMETRY, 1)


@pytest.mark.cuda
def test_cuda_calls_replay_graphs_on_the_current_stream():
    volume = blob_volume("cuda")
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 4)
    assert "CUDA graphs" in repr(renderer)
    pose = random_poses(4, seed=41, dtype=torch.float32, device="cuda")
    expected_image, expected_grad = image_and_grad(lambda p: wd.render(volume, p, GEOMETRY), pose)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        torch.cuda._sleep(50_000_000)  # keeps the stream busy: work queued elsewhere would run first
        image, grad = image_and_grad(renderer, pose)
    torch.cuda.current_stream().wait_stream(stream)
    assert_same_image(image, expected_image, renderer)
    assert torch.equal(grad, expected_grad)


@pytest.mark.cuda
@pytest.mark.parametrize("split", [True, False])  # the split forward writes a buffer of segment sums too
def test_cuda_renderer_graphs_allocate_nothing(split, monkeypatch):
    """Every buffer the graphs write is the renderer's, so their pool holds no allocator segment
    (even a few KB would reserve a 2 MB segment there, for the renderer's lifetime)."""
    force_segments(monkeypatch, 3 if split else 1)
    volume = blob_volume("cuda")
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 3)
    step = renderer.graph_loss(lambda image: image.sum())
    pose = random_poses(3, seed=42, dtype=torch.float32, device="cuda")
    image_and_grad(renderer, pose)
    step(pose)
    assert (renderer.segments > 1) == split
    pools = pools_holding_memory(torch.device("cuda"))
    assert renderer.graph_pool is not None and renderer.graph_pool not in pools
    assert step.graph_pool in pools  # the loss's temporaries are the loss graph's


# ------------------------------------------------------------------------------------ GraphedLoss


def weighted_sums(device, batch, seed=8):
    """A per-pose loss sum(w * image) with a fixed random w, and that w."""
    weights = torch.rand((batch, GEOMETRY.height, GEOMETRY.width), generator=torch.Generator().manual_seed(seed))
    weights = weights.to(device)
    return (lambda image: (image * weights).sum((1, 2))), weights


def render_loss_and_grad(volume, loss, pose, geometry=GEOMETRY, **options):
    leaf = pose.clone().requires_grad_(True)
    value = loss(wd.render(volume, leaf, geometry, **options))
    (grad,) = torch.autograd.grad(value.sum(), leaf)
    return value.detach(), grad


@pytest.mark.parametrize("sampler", ["exact", "texture"])
def test_graph_loss_gives_renders_loss_and_pose_gradient(device, sampler):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 3, sampler=sampler)
    target = wd.render(volume, random_poses(3, seed=50, device=device), GEOMETRY)
    linear, _ = weighted_sums(device, 3)
    losses = {"linear": linear, "grad_ncc": lambda image: wd.similarity.grad_ncc(image, target)}
    for name, loss in losses.items():
        step = renderer.graph_loss(loss)
        for seed, dtype in [(51, torch.float32), (52, torch.float64)]:
            pose = random_poses(3, seed=seed, dtype=dtype, device=device)
            value, grad = step(pose)
            expected_value, expected_grad = render_loss_and_grad(volume, loss, pose, sampler=sampler)
            assert value.shape == (3,) and grad.shape == (3, 6) and grad.dtype == dtype, name
            assert grad.abs().min() > 0, name  # every pose parameter moves the loss
            # The split forward of a small CUDA batch adds a ray's samples in another order.
            torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-6, msg=name)
            torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6, msg=name)


def test_graph_loss_with_rays_split_into_segments_gives_renders_loss_and_gradient(device, monkeypatch):
    """The step marches a small batch's rays in segments, into the renderer's segment-sums buffer,
    which its forward graph writes too: renderer calls and steps must not disturb each other."""
    volume, geometry = rough_volume(device)
    force_segments(monkeypatch, None)
    renderer = wd.GraphedRenderer(volume, geometry, 2)
    assert renderer.segments >= 3
    target = wd.render(volume, random_poses(2, seed=56, device=device), geometry)

    def loss(image):
        return wd.similarity.grad_ncc(image, target)

    step = renderer.graph_loss(loss)
    pose = random_poses(2, seed=57, dtype=torch.float64, device=device)
    expected_value, expected_grad = render_loss_and_grad(volume, loss, pose, geometry)
    other = random_poses(2, seed=58, device=device)
    for _ in range(2):
        value, grad = step(pose)
        torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(renderer(other), wd.render(volume, other, geometry), rtol=1e-6, atol=1e-6)


def test_graph_loss_gives_each_pose_its_own_gradient(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 3)
    loss, _ = weighted_sums(device, 3)
    step = renderer.graph_loss(loss)
    pose = random_poses(3, seed=53, dtype=torch.float32, device=device)
    _, grad = step(pose)
    moved = pose.clone()
    moved[0] += torch.tensor([5.0, -3.0, 2.0, 10.0, -8.0, 20.0], device=device)
    _, grad_moved = step(moved)
    assert not torch.allclose(grad_moved[0], grad[0])
    torch.testing.assert_close(grad_moved[1:], grad[1:], rtol=1e-6, atol=1e-7)


def test_graph_loss_and_renderer_calls_share_buffers_safely(device):
    """A renderer backward pending across a loss step still uses its own pose, and each call's
    results stay its own."""
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    loss, weights = weighted_sums(device, 2)
    step = renderer.graph_loss(loss)
    first = random_poses(2, seed=54, dtype=torch.float32, device=device).requires_grad_(True)
    second = random_poses(2, seed=55, dtype=torch.float32, device=device)
    image = renderer(first)
    kept = image.detach().clone()
    value, grad = step(second)
    (first_grad,) = torch.autograd.grad((image * weights).sum(), first)
    expected_value, expected_grad = render_loss_and_grad(volume, loss, second)
    torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6)
    (expected_first,) = torch.autograd.grad((wd.render(volume, first, GEOMETRY) * weights).sum(), first)
    assert torch.equal(first_grad, expected_first)
    assert torch.equal(image, kept)
    assert first.grad is None  # the step returns gradients, it does not accumulate them
    later_value, _ = step(first.detach())
    assert not torch.equal(later_value, value)  # the earlier value is a copy, not the graph's buffer
    torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-6)


def test_graph_loss_reads_in_place_updates_of_its_tensors(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 1)
    target = wd.render(volume, random_poses(1, seed=56, device=device), GEOMETRY)
    step = renderer.graph_loss(lambda image: wd.similarity.ncc(image, target))
    pose = random_poses(1, seed=57, device=device)
    before, _ = step(pose)
    target.copy_(wd.render(volume, pose, GEOMETRY))  # the target becomes this pose's own image
    after, grad = step(pose)
    assert before.item() > 1e-3 and after.abs().item() < 1e-5


def test_graph_loss_rejects_bad_losses_and_poses(device):
    volume = blob_volume(device)
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 2)
    with pytest.raises(TypeError, match="loss must be a function"):
        renderer.graph_loss(None)
    with pytest.raises(TypeError, match="floating-point tensor, got float"):
        renderer.graph_loss(lambda image: 1.0)
    with pytest.raises(TypeError, match="floating-point tensor, got a torch.int64 tensor"):
        renderer.graph_loss(lambda image: (image > 0).sum())
    with pytest.raises(ValueError, match="does not depend on the image"):
        renderer.graph_loss(lambda image: torch.ones(2, device=image.device))
    with pytest.raises(TypeError, match="must be a warpdrr.GraphedRenderer"):
        wd.GraphedLoss(volume, lambda image: image.sum())
    loss, _ = weighted_sums(device, 2)
    step = renderer.graph_loss(loss)
    pose = random_poses(2, seed=58, device=device)
    pose[1, 2] = float("inf")
    with pytest.raises(ValueError, match=r"NaN or infinity \(batch rows \[1\]\)"):
        step(pose)
    with pytest.raises(ValueError, match="batches of 2 poses, got 1"):
        step(pose[:1])
    pose[1, 2] = 0.0
    expected_value, _ = render_loss_and_grad(volume, loss, pose)
    torch.testing.assert_close(step(pose)[0], expected_value, rtol=1e-5, atol=1e-6)  # still usable
    volume.values.mul_(2.0)
    with pytest.raises(ValueError, match="values changed"):
        step(pose)


def synchronises_only_when_captured(image):
    """Passes the warm-ups and fails the capture itself: the path where torch's capture fails."""
    if torch.cuda.is_current_stream_capturing():
        image.max().item()
    return image.sum()


@pytest.mark.cuda
@pytest.mark.parametrize(
    "loss",
    [lambda image: image.sum() * float(image.max().item() > 0), synchronises_only_when_captured],
    ids=["refused-in-warm-up", "refused-in-capture"],
)
def test_cuda_graph_loss_that_synchronises_is_refused_and_the_device_still_works(loss):
    volume = blob_volume("cuda")
    renderer = wd.GraphedRenderer(volume, GEOMETRY, 1)
    assert renderer.graph_loss(lambda image: image.sum()).graph_pool is not None
    torch.cuda.manual_seed(60)
    expected_random = torch.rand(4, device="cuda")
    torch.cuda.manual_seed(60)
    with pytest.raises(ValueError, match="could not be captured in a CUDA graph"):
        renderer.graph_loss(loss)
    assert torch.cuda.get_sync_debug_mode() == 0
    # A failed capture can leave torch's random generator unusable; it must work and continue its sequence.
    torch.testing.assert_close(torch.rand(4, device="cuda"), expected_random, rtol=0, atol=0)
    pose = random_poses(1, seed=59, device="cuda")
    assert_same_image(renderer(pose), wd.render(volume, pose, GEOMETRY), renderer)
    assert renderer.graph_loss(lambda image: image.sum()).graph_pool is not None
