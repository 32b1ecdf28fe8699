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
    img = _blobs(2)
    assert torch.all(fn(img, img).abs() < 1e-6)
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


@pytest.mark.parametrize("name", ["ncc", "multiscale_ncc"])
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
    with pytest.raises(ValueError, match="one weight per patch size"):
        S.multiscale_ncc(img, img, patch_sizes=(None, 5), weights=(1.0,))
    with pytest.raises(ValueError, match="unknown padding"):
        S.grad_ncc(img, img, padding="reflect")
    with pytest.raises(ValueError, match="unknown similarity"):
        S.get_similarity("mutual_information")
