"""Exact projection of the parallax shift source, measured by phase correlation."""

import numpy as np
import pytest

from motionparallax.sources.images import builtin_images
from motionparallax.sources.projection import Camera, SweepGeometry, crop_to_aspect


def _phase_slope(a: np.ndarray, b: np.ndarray, max_freq: float = 0.15) -> float:
    """Sub-pixel horizontal shift ``s`` with ``b(x) ≈ a(x + s)``, from the slope of the cross-power spectrum's
    phase over low frequencies (phase correlation without the peak-interpolation bias)."""
    h, w = a.shape
    win = np.hanning(w)[None, :] * np.hanning(h)[:, None]
    fa = np.fft.rfft((a - a.mean()) * win, axis=1)
    fb = np.fft.rfft((b - b.mean()) * win, axis=1)
    c = (fa * np.conj(fb)).sum(0)
    f = np.fft.rfftfreq(w)
    m = (f > 0) & (f < max_freq)
    om, wt = 2 * np.pi * f[m], np.abs(c[m])
    return float(-(wt * om * np.angle(c[m])).sum() / (wt * om * om).sum())


def measure_shift(f0: np.ndarray, f1: np.ndarray, rows: slice, cols: slice, max_shift: int = 80) -> float:
    """How far the content of ``f0[rows, cols]`` moved left in ``f1``: whole px by block matching, then
    phase-correlation refinement, iterated."""
    a = f0[rows, cols]
    ssd = [((f1[rows, cols.start - s : cols.stop - s] - a) ** 2).mean() for s in range(max_shift)]
    est = float(np.argmin(ssd))
    for _ in range(3):
        si = int(round(est))
        est = si + _phase_slope(a, f1[rows, cols.start - si : cols.stop - si])
    return est


@pytest.fixture(scope="module")
def textures():
    return builtin_images(count=3, size=320, seed=11)


def test_camera_from_fov():
    cam = Camera.from_fov(640, 480, 60)
    assert cam.focal_px == pytest.approx(554.256, abs=1e-3)
    assert cam.shift_px(0.1, 1.0) == pytest.approx(55.4256, abs=1e-3)
    assert cam.project_x(0.0, 2.0) == pytest.approx(319.5)
    with pytest.raises(ValueError, match="hfov"):
        Camera.from_fov(640, 480, 190)


@pytest.mark.parametrize("depth", [1.0, 1.13, 1.37, 1.81, 2.0])
def test_object_moves_f_b_over_d_between_frames(textures, depth):
    geom = SweepGeometry(Camera.from_fov(640, 480, 60), frames=5, baseline=0.10)
    obj = crop_to_aspect(textures[0], 4 / 3, np.random.default_rng(0))
    frames = geom.render_sweep(obj, textures[1], depth).astype(np.float64)
    expected = geom.camera.shift_px(geom.baseline, depth)
    for k in range(geom.frames - 1):
        lo, _ = geom.object_span_x(depth, k + 1)
        _, hi = geom.object_span_x(depth, k)
        c0 = int(max(lo, 0)) + 90  # a strip that lies on the object in both frames
        c1 = min(int(hi) - 10, c0 + 128, 639)
        measured = measure_shift(frames[k], frames[k + 1], slice(190, 290), slice(c0, c1))
        assert measured == pytest.approx(expected, abs=0.1), (k, measured, expected)


def test_background_moves_less_than_object(textures):
    geom = SweepGeometry(
        Camera.from_fov(640, 480, 60), frames=2, baseline=0.10, object_size=(0.5, 0.4), background_depth=4.0
    )
    frames = geom.render_sweep(textures[0], textures[2], 1.0).astype(np.float64)
    # Top rows lie above the object (0.2 m high half → 111 px at 1 m): only the background is there.
    bg = measure_shift(frames[0], frames[1], slice(10, 90), slice(200, 420), max_shift=40)
    assert bg == pytest.approx(geom.camera.shift_px(0.1, 4.0), abs=0.1)


def test_render_is_deterministic_and_in_range(textures):
    geom = SweepGeometry(Camera.from_fov(320, 240, 60))
    a = geom.render_sweep(textures[0], textures[1], 1.5)
    b = geom.render_sweep(textures[0], textures[1], 1.5)
    assert a.shape == (5, 240, 320) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0.0 and a.max() <= 1.0
    with pytest.raises(ValueError, match="nearer than the background"):
        geom.render_sweep(textures[0], textures[1], 5.0)


@pytest.mark.parametrize("motion", ["lateral", "forward"])
def test_a_sweep_resizes_each_plane_once_with_the_same_pixels(textures, motion, monkeypatch):
    """A sweep's frames share each plane's resized texture where its on-screen size is the same (sideways: every
    frame), and the frames are those of rendering each frame on its own."""
    from motionparallax.sources import projection

    geom = SweepGeometry(Camera.from_fov(320, 240, 60), motion=motion)
    planes = geom.scene(textures[0], textures[1], 1.5)
    alone = np.stack([projection.render(geom.camera, planes, geom.cam_x(k), geom.cam_z(k)) for k in range(5)])
    calls = []
    real = projection.cv2.resize
    monkeypatch.setattr(projection.cv2, "resize", lambda *a, **k: calls.append(1) or real(*a, **k))
    np.testing.assert_array_equal(geom.render_frames(planes), alone)
    assert len(calls) == (2 if motion == "lateral" else 2 * 5)  # object and background: once each, or once a frame
