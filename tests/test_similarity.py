"""Similarity losses: the authors' formula exactly, invariances, known cases, batch independence."""

import pytest
import torch

from warpdrr import similarity as S


def _blobs(batch=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij")
    images = []
    for _ in range(batch):
        img = torch.zeros(size, size, dtype=torch.float64)
        for _ in range(4):
            cy, cx = torch.rand(2, generator=g) * size * 0.6 + size * 0.2
            r = 2 + torch.rand(1, generator=g) * size / 6
            img += torch.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * r**2))
        images.append(img)
    return torch.stack(images)


def _authors_gradncc(I, J, eps=1e-10):
    # Their util.gradncc / cal_ncc, written with conv2d as in their code (single case).
    kx = torch.tensor([[[[1.0, 0, -1], [2, 0, -2], [1, 0, -1]]]], dtype=I.dtype)
    ky = torch.tensor([[[[1.0, 2, 1], [0, 0, 0], [-1, -2, -1]]]], dtype=I.dtype)
    conv = torch.nn.functional.conv2d

    def cal_ncc(a, b):
        cross = (a - a.mean()) * (b - b.mean())
        av = (a - a.mean()) ** 2
        bv = (b - b.mean()) ** 2
        return cross.sum() / torch.sqrt(av * bv + eps).sum()

    I, J = I[None, None], J[None, None]
    return 1 - 0.5 * cal_ncc(conv(I, kx, padding=1), conv(J, kx, padding=1)) - 0.5 * cal_ncc(
        conv(I, ky, padding=1), conv(J, ky, padding=1)
    )


def test_sobel_matches_authors_conv2d():
    img = _blobs(3)
    gx, gy = S.sobel(img)
    kx = torch.tensor([[[[1.0, 0, -1], [2, 0, -2], [1, 0, -1]]]], dtype=img.dtype)
    ky = kx.transpose(-1, -2)
    ref_x = torch.nn.functional.conv2d(img[:, None], kx, padding=1)[:, 0]
    ref_y = torch.nn.functional.conv2d(img[:, None], ky, padding=1)[:, 0]
    torch.testing.assert_close(gx, ref_x, rtol=0, atol=1e-12)
    torch.testing.assert_close(gy, ref_y, rtol=0, atol=1e-12)


def test_grad_ncc_is_the_authors_formula():
    a, b = _blobs(2, seed=1), _blobs(2, seed=2)
    ours = S.grad_ncc(a, b)
    ref = torch.stack([_authors_gradncc(a[i], b[i]) for i in range(2)])
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_identical_images_give_zero_and_shift_increases_loss(name):
    fn = S.SIMILARITIES[name]
    # A faint ramp under the blobs leaves no window flat (local NCC counts a flat window as uncorrelated),
    # and eps=0 keeps nearly flat windows from counting less than fully.
    img = _blobs(2) + 1e-3 * torch.arange(32, dtype=torch.float64)[None, :]
    assert torch.all(fn(img, img, eps=0.0).abs() < 1e-6)
    shifted = [fn(torch.roll(img, s, dims=-1), img) for s in (1, 3, 6)]
    assert torch.all(shifted[0] > 1e-4)
    assert torch.all(shifted[0] < shifted[1]) and torch.all(shifted[1] < shifted[2])


@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_invariant_to_positive_scaling(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(2, seed=3), _blobs(2, seed=4)
    kwargs = {"eps": 0.0}  # eps is the only thing that breaks exact invariance
    torch.testing.assert_close(fn(3.5 * a, b, **kwargs), fn(a, b, **kwargs), rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(fn(a, 0.01 * b, **kwargs), fn(a, b, **kwargs), rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("name", ["ncc", "local_ncc", "multiscale_ncc"])
def test_ncc_invariant_to_offset(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(2, seed=3), _blobs(2, seed=4)
    torch.testing.assert_close(fn(3.5 * a + 7.0, b, eps=0.0), fn(a, b, eps=0.0), rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(fn(a, 0.01 * b - 2.0, eps=0.0), fn(a, b, eps=0.0), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("fn", [S.grad_ncc, S.grad_ncc_standard])
def test_gradient_losses_offset_invariant_only_with_replicate_padding(fn):
    a, b = _blobs(2, seed=3), _blobs(2, seed=4)
    # The authors' zero padding makes an offset a border edge: the loss changes noticeably.
    assert torch.all((fn(a + 7.0, b) - fn(a, b)).abs() > 1e-3)
    torch.testing.assert_close(
        fn(a + 7.0, b, eps=0.0, padding="replicate"), fn(a, b, eps=0.0, padding="replicate"), rtol=1e-9, atol=1e-10
    )


@pytest.mark.parametrize("name", ["grad_ncc", "grad_ncc_standard", "ncc"])
def test_inverted_contrast_gives_two(name):
    img = _blobs(1)
    torch.testing.assert_close(S.SIMILARITIES[name](-img, img), torch.tensor([2.0], dtype=img.dtype), rtol=0, atol=1e-6)


def test_local_ncc_is_multiscale_ncc_of_one_window_size():
    a, b = _blobs(3, seed=10), _blobs(3, seed=11)
    mask = _box_mask(3, 32, 3, 29, 1, 25)
    for patch in (3, 9):
        torch.testing.assert_close(S.local_ncc(a, b, patch=patch, mask=mask),
                                   S.multiscale_ncc(a, b, patch_sizes=(patch,), weights=(1.0,), mask=mask),
                                   rtol=0, atol=0)


def test_local_ncc_forgives_an_intensity_map_that_varies_across_the_image():
    # A gain and an offset that change smoothly across the image (as scatter and a tone curve's local
    # slope do) leave every small window a near-linear map of the original, not the whole image.
    noise = torch.randn(2, 1, 36, 36, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    texture = torch.nn.functional.avg_pool2d(noise, 5, stride=1)[:, 0]
    texture = texture / texture.std()
    x = torch.linspace(0, 1, 32, dtype=torch.float64)
    changed = texture * (0.3 + 1.7 * x)[None, :] + 3.0 * x[:, None]
    local, whole = S.local_ncc(changed, texture, patch=5), S.ncc(changed, texture)
    assert torch.all(whole > 0.15) and torch.all(local < 0.2 * whole)


def test_authors_denominator_differs_from_textbook():
    # Same-sign but non-proportional gradients: the authors' coefficient uses sum |dI||dJ|, so it is
    # larger than Pearson's for such pairs (Cauchy-Schwarz), i.e. its loss is smaller.
    a = _blobs(1, seed=5)
    b = a**3
    authors, textbook = S.grad_ncc(b, a), S.grad_ncc_standard(b, a)
    assert float(textbook) > 0.01
    assert float(authors) < float(textbook)


@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_cases_are_independent_of_batch(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(4, seed=6).float(), _blobs(4, seed=7).float()
    batched = fn(a, b)
    for i in range(4):
        assert torch.equal(fn(a[i : i + 1], b[i : i + 1]), batched[i : i + 1])


def test_accepts_channel_axis_and_gradients_flow():
    a = _blobs(2).requires_grad_(True)
    b = _blobs(2, seed=9)
    loss = S.grad_ncc(a[:, None], b[:, None])
    assert loss.shape == (2,)
    loss.sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_bad_inputs_are_named():
    img = _blobs(2)
    with pytest.raises(ValueError, match="same shape"):
        S.grad_ncc(img, img[:1])
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        S.ncc(img[0, 0], img[0, 0])
    with pytest.raises(TypeError, match="floating point"):
        S.ncc(img.long(), img.long())
    with pytest.raises(ValueError, match="patch size"):
        S.multiscale_ncc(img, img, patch_sizes=(None, 64))
    with pytest.raises(ValueError, match="local_ncc: patch size"):
        S.local_ncc(img, img, patch=1)
    with pytest.raises(ValueError, match="local_ncc: patch size"):
        S.local_ncc(img, img, patch=True)
    with pytest.raises(ValueError, match="one weight per patch size"):
        S.multiscale_ncc(img, img, patch_sizes=(None, 5), weights=(1.0,))
    with pytest.raises(ValueError, match="unknown padding"):
        S.grad_ncc(img, img, padding="reflect")
    with pytest.raises(ValueError, match="unknown similarity"):
        S.get_similarity("mutual_information")


# ----------------------------------------------------------------------------------- masks
def _box_mask(batch, size, top, bottom, left, right):
    mask = torch.zeros(batch, size, size, dtype=torch.bool)
    mask[:, top:bottom, left:right] = True
    return mask


@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_masked_out_pixels_do_not_change_the_loss(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(2, seed=10), _blobs(2, seed=11)
    mask = _box_mask(2, 32, 4, 26, 3, 30)
    mask[1, 10:14, 10:14] = False  # a hole, as a cut face's band can leave
    garbage = torch.rand(a.shape, generator=torch.Generator().manual_seed(0), dtype=a.dtype) * 50
    b2 = torch.where(mask, b, garbage)
    a2 = torch.where(mask, a, -garbage)
    reference = fn(a, b, mask=mask)
    torch.testing.assert_close(fn(a2, b2, mask=mask), reference, rtol=1e-12, atol=1e-12)
    assert torch.all((fn(a2, b2) - reference).abs() > 1e-3)  # unmasked, the garbage counts


def test_masked_ncc_is_ncc_of_the_masked_region():
    a, b = _blobs(2, seed=12), _blobs(2, seed=13)
    mask = _box_mask(2, 32, 5, 21, 2, 29)
    torch.testing.assert_close(S.ncc(a, b, mask=mask), S.ncc(a[:, 5:21, 2:29], b[:, 5:21, 2:29]), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fn", [S.grad_ncc, S.grad_ncc_standard])
def test_masked_gradient_losses_read_gradients_inside_the_mask_only(fn):
    # A gradient pixel counts where its 3 x 3 neighbourhood lies in the mask: for a box mask, the
    # Sobel gradients of the box's interior, i.e. the unmasked loss's terms on the crop's interior.
    a, b = _blobs(2, seed=14), _blobs(2, seed=15)
    mask = _box_mask(2, 32, 4, 24, 6, 30)
    ax, ay = S.sobel(a)
    bx, by = S.sobel(b)
    inner = (slice(None), slice(5, 23), slice(7, 29))

    def corr(p, q):
        p = p - p.mean(dim=(-2, -1), keepdim=True)
        q = q - q.mean(dim=(-2, -1), keepdim=True)
        if fn is S.grad_ncc:  # the authors' denominator, sum |p||q|
            return (p * q).sum(dim=(-2, -1)) / torch.sqrt(p * p * q * q + 1e-10).sum(dim=(-2, -1))
        return (p * q).sum(dim=(-2, -1)) / torch.sqrt((p * p).sum(dim=(-2, -1)) * (q * q).sum(dim=(-2, -1)) + 1e-10)

    expected = 1 - 0.5 * corr(ax[inner], bx[inner]) - 0.5 * corr(ay[inner], by[inner])
    torch.testing.assert_close(fn(a, b, mask=mask), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["ncc", "local_ncc", "multiscale_ncc"])
def test_full_mask_is_the_unmasked_loss(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(3, seed=16), _blobs(3, seed=17)
    full = torch.ones(3, 32, 32, dtype=torch.bool)
    torch.testing.assert_close(fn(a, b, mask=full), fn(a, b), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(fn(a, b, mask=full.double()), fn(a, b), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_masked_cases_are_independent_and_differentiable(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(4, seed=18).float(), _blobs(4, seed=19).float()
    mask = _box_mask(4, 32, 2, 30, 2, 30)
    mask[2] = False  # nothing left: correlation 0, loss 1, finite gradients
    a.requires_grad_(True)
    batched = fn(a, b, mask=mask)
    for i in range(4):
        assert torch.equal(fn(a[i : i + 1], b[i : i + 1], mask=mask[i : i + 1]), batched[i : i + 1])
    torch.testing.assert_close(batched[2], torch.tensor(1.0), rtol=0, atol=1e-6)
    batched.sum().backward()
    assert torch.isfinite(a.grad).all()
    assert float(a.grad[2].abs().max()) == 0.0
    assert float(a.grad[0].abs().sum()) > 0
    # A shared (H, W) mask broadcasts over the batch.
    torch.testing.assert_close(fn(a, b, mask=mask[0]), fn(a, b, mask=mask[0].expand(4, -1, -1)))


def test_bad_masks_are_named():
    img = _blobs(2)
    with pytest.raises(ValueError, match="mask"):
        S.ncc(img, img, mask=torch.ones(2, 16, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        S.ncc(img, img, mask=torch.ones(3, 32, 32, dtype=torch.bool))
    with pytest.raises(TypeError, match="bool or floating point"):
        S.grad_ncc(img, img, mask=torch.ones(2, 32, 32, dtype=torch.int64))
    with pytest.raises(TypeError, match="mask must be a torch tensor"):
        S.multiscale_ncc(img, img, mask=[[True]])


@pytest.mark.cuda
@pytest.mark.parametrize("name", sorted(S.SIMILARITIES))
def test_masked_losses_capture_in_a_cuda_graph(name):
    fn = S.SIMILARITIES[name]
    a, b = _blobs(4, seed=20).float().cuda(), _blobs(4, seed=21).float().cuda()
    mask = _box_mask(4, 32, 3, 29, 1, 31).cuda()
    expected = fn(a, b, mask=mask)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        fn(a, b, mask=mask)  # warm up outside the capture
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = fn(a, b, mask=mask)
    mask.copy_(_box_mask(4, 32, 5, 27, 4, 28).cuda())  # refreshed in place, as a host hook would
    graph.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out, fn(a, b, mask=mask))
    assert not torch.equal(out, expected)
