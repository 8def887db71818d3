import cv2
import numpy as np
import pytest
import torch

from motionparallax.coding.retina import COARSE, FINE, Retina, ScaleSpec, pyr_down, pyramid_matrix
from motionparallax.sources.image_bank import crop_views


@pytest.mark.parametrize("n,levels", [(128, 3), (80, 1), (37, 2)])
def test_pyramid_equals_opencv_pyrdown(n, levels):
    x = np.random.default_rng(0).random((n, n), dtype=np.float32)
    ref = x
    for _ in range(levels):
        ref = cv2.pyrDown(ref)
    a = pyramid_matrix(n, levels)
    t = torch.from_numpy(x)
    np.testing.assert_allclose((a @ t @ a.T).numpy(), ref, atol=1e-5)
    y = t[None]
    for _ in range(levels):
        y = pyr_down(y)
    np.testing.assert_allclose(y[0].numpy(), ref, atol=1e-5)


def test_thesis_geometry_and_normalisation():
    assert COARSE.n_patches == 81 and FINE.n_patches == 81
    r = Retina()
    left, right = torch.rand(2, 128, 128), torch.rand(2, 128, 128)
    out = r(left, right)
    assert set(out) == {"coarse", "fine"}
    for v in out.values():
        assert v.shape == (2, 81, 128)
        for half in (v[..., :64], v[..., 64:]):
            torch.testing.assert_close(half.mean(-1), torch.zeros(2, 81), atol=1e-5, rtol=0)
            torch.testing.assert_close(half.norm(dim=-1), torch.ones(2, 81), atol=1e-4, rtol=0)
    # the left half comes from the left view only
    out2 = r(left, torch.rand(2, 128, 128))
    torch.testing.assert_close(out2["fine"][..., :64], out["fine"][..., :64])


def test_flat_patch_stays_zero_and_bad_specs_fail():
    r = Retina()
    flat = torch.full((1, 128, 128), 0.5)
    out = r(flat, flat)
    assert torch.isfinite(out["coarse"]).all() and out["coarse"].abs().max() == 0
    with pytest.raises(ValueError, match="power of two"):
        ScaleSpec(window=128, downsample=3, stride=1)
    with pytest.raises(ValueError, match="smaller than the 8 px patch"):
        ScaleSpec(window=32, downsample=8, stride=1)
    with pytest.raises(ValueError, match="views must both be"):
        r(torch.rand(1, 100, 100), torch.rand(1, 100, 100))


def test_crop_is_subpixel_linear_in_x():
    img = torch.rand(2, 20, 30)
    v = crop_views(img, torch.tensor([1]), torch.tensor([3.25]), torch.tensor([4]), 8)
    a = img[1, 4:12, 3:11]
    b = img[1, 4:12, 4:12]
    torch.testing.assert_close(v[0], 0.75 * a + 0.25 * b)
    w = crop_views(img, torch.tensor([0]), torch.tensor([5.0]), torch.tensor([2]), 8)
    torch.testing.assert_close(w[0], img[0, 2:10, 5:13])
