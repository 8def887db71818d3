import cv2
import numpy as np
import pytest

from motionparallax.runtime.factory import load_images
from motionparallax.sources.images import ImageError, builtin_images, load_folder, read_image, to_grey_float


def test_builtin_set_is_fixed_diverse_and_in_range():
    a = builtin_images(count=4, size=160)
    b = builtin_images(count=4, size=160)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    for im in a:
        assert im.shape == (160, 160) and im.dtype == np.float32
        assert 0.0 <= im.min() and im.max() <= 1.0 and im.std() > 0.1
    assert not np.array_equal(a[0], a[1])


def test_grey_rgb_rgba_16bit_files_convert(tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (64, 80), dtype=np.uint8)
    rgb = np.repeat(grey[..., None], 3, -1)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    cv2.imwrite(str(tmp_path / "c.jpg"), rgb, [cv2.IMWRITE_JPEG_QUALITY, 100])
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([rgb, np.full_like(grey, 255)]))
    cv2.imwrite(str(tmp_path / "w.tif"), grey.astype(np.uint16) * 257)
    g = read_image(tmp_path / "g.png")
    np.testing.assert_allclose(g, grey / 255.0, atol=1e-6)
    np.testing.assert_allclose(read_image(tmp_path / "a.png"), g, atol=1e-5)
    np.testing.assert_allclose(read_image(tmp_path / "w.tif"), g, atol=1e-5)
    np.testing.assert_allclose(read_image(tmp_path / "c.jpg"), g, atol=0.03)
    assert len(load_folder(tmp_path, 64, 80)) == 4


def test_bad_folders_and_files_name_the_problem(tmp_path):
    with pytest.raises(ImageError, match="no such folder"):
        load_folder(tmp_path / "nope", 10, 10)
    with pytest.raises(ImageError, match="no images found"):
        load_folder(tmp_path, 10, 10)
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ImageError, match=r"broken\.png: cannot be read"):
        load_folder(tmp_path, 10, 10)
    (tmp_path / "broken.png").unlink()
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((100, 150), np.uint8))
    with pytest.raises(ImageError, match=r"small\.png: 150×100 px is smaller than the 182×128"):
        load_folder(tmp_path, 128, 182)


def test_window_plus_shift_range_sets_the_minimum_size(tmp_path, compose):
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((200, 170), np.uint8))
    cfg = compose([f"data.images={tmp_path}"])
    with pytest.raises(ImageError, match="lower data.max_disparity"):
        load_images(cfg.data, 128)


def test_array_conversion_errors():
    with pytest.raises(ImageError, match="channels"):
        to_grey_float(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ImageError, match="NaN"):
        to_grey_float(np.full((4, 4), np.nan, np.float32))
    with pytest.raises(ImageError, match=r"\[0, 1\], got \[3, 3\]; scale them"):
        to_grey_float(np.full((4, 4), 3.0))
    with pytest.raises(ImageError, match=r"got \[0, 1.001\]"):  # the message shows what is out of range
        to_grey_float(np.array([[0.0, 1.001]], np.float32))
    # A rendered frame's interpolation rounding (1.0000001) is not a wrong scale: accepted, clipped.
    assert to_grey_float(np.array([[-1e-7, 1.0000001]], np.float32)).tolist() == [[0.0, 1.0]]
    with pytest.raises(ImageError, match="unsupported pixel type"):
        to_grey_float(np.zeros((4, 4), np.int64))
