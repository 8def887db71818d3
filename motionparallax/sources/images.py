"""Image sets: a built-in procedural set (no download) and user folders, loaded to grey float32 in [0, 1].

The built-in set is made of "dead leaves" images — occluding shapes with power-law sizes, the classic
model of natural-image statistics (edges at every scale, flat regions, occlusions) — with shading,
fine texture and 1/f noise mixed in, so that an agent trained on it meets both textured and smooth
regions.  It is generated from a fixed seed of its own, identically on every machine and independent
of the training seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
BUILTIN_SEED = 20150101


class ImageError(ValueError):
    """A user image or folder that cannot be used; the message names the file and the fix."""


FLOAT_SLACK = 1e-5  # float images may overshoot [0, 1] by this much (interpolation rounding); they are clipped


def to_grey_float(img: np.ndarray, name: str = "image") -> np.ndarray:
    """Grey, RGB, RGBA, 8- or 16-bit, or float arrays → ``(H, W)`` float32 in [0, 1]."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3:
        if a.shape[2] not in (3, 4):
            raise ImageError(f"{name}: {a.shape[2]} channels; expected grey, RGB or RGBA")
        a = a[..., :3]
    elif a.ndim != 2:
        raise ImageError(f"{name}: array of shape {a.shape} is not an image; expected (H, W) or (H, W, 3|4)")
    if a.dtype == np.uint8:
        f = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        f = a.astype(np.float32) / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        f = a.astype(np.float32)
        if not np.isfinite(f).all():
            raise ImageError(f"{name}: contains NaN or inf values")
        if f.size and (f.min() < -FLOAT_SLACK or f.max() > 1.0 + FLOAT_SLACK):
            raise ImageError(
                f"{name}: float image values must lie in [0, 1], got [{f.min():.6g}, {f.max():.6g}]; "
                "scale them (e.g. divide by 255) or pass uint8"
            )
        f = np.clip(f, 0.0, 1.0)  # rounding of an interpolation (1.0000001) is not a wrong scale
    else:
        raise ImageError(f"{name}: unsupported pixel type {a.dtype}; use uint8, uint16 or float in [0, 1]")
    if f.ndim == 3:  # luminance, ITU-R BT.601 weights as OpenCV's RGB2GRAY
        f = f @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return np.ascontiguousarray(f, dtype=np.float32)


def read_image(path: str | Path) -> np.ndarray:
    """Read one file to grey float32 in [0, 1]; RGB order, any bit depth OpenCV reads."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{path}: cannot be read as an image (corrupt or unsupported format)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return to_grey_float(img, str(path))


def load_folder(folder: str | Path, min_height: int, min_width: int) -> list[np.ndarray]:
    """All images of a folder (sorted by name), each checked to be at least ``min_height × min_width``."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise ImageError(f"data.images={folder}: no such folder; give a folder of PNG/JPEG/TIFF images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise ImageError(
            f"data.images={folder}: no images found (looked for {', '.join(IMAGE_SUFFIXES)}); "
            "put image files in it or leave data.images unset for the built-in set"
        )
    images = []
    for p in files:
        img = read_image(p)
        check_size(img, min_height, min_width, str(p))
        images.append(img)
    return images


def check_size(img: np.ndarray, min_height: int, min_width: int, name: str) -> None:
    h, w = img.shape[:2]
    if h < min_height or w < min_width:
        raise ImageError(
            f"{name}: {w}×{h} px is smaller than the {min_width}×{min_height} px that the window plus "
            "the disparity/vergence range needs; use a larger image or lower data.max_disparity / the windows"
        )


def _dead_leaves(rng: np.random.Generator, size: int, rmin: float, rmax: float) -> np.ndarray:
    """Occluding leaves with radii ∝ r⁻³ (scale invariance); each leaf gets its own grey level, a shading
    gradient and a texture amplitude, so regions range from flat to gently shaded to textured."""
    labels = np.zeros((size, size), np.float32)
    n = int(6 * size * size / (np.pi * rmin * rmax))
    u = rng.uniform(size=n)
    radii = 1.0 / np.sqrt(u / rmin**2 + (1 - u) / rmax**2)  # inverse CDF of the r⁻³ density
    for i, r in enumerate(radii, start=1):
        cx, cy = rng.uniform(-r, size + r, 2)
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(labels, (int(cx), int(cy)), int(r), float(i), -1, cv2.LINE_8)
        elif kind == 1:
            axes = (int(r), max(1, int(r * rng.uniform(0.3, 1.0))))
            cv2.ellipse(labels, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, float(i), -1, cv2.LINE_8)
        else:
            w, h = r * rng.uniform(0.5, 1.5, 2)
            box = ((float(cx), float(cy)), (float(2 * w), float(2 * h)), float(rng.uniform(0, 90)))
            cv2.fillConvexPoly(labels, cv2.boxPoints(box).astype(np.int32), float(i), cv2.LINE_8)
    lab = labels.astype(np.int64)
    m = n + 1
    grey = rng.beta(1.2, 1.2, m).astype(np.float32)
    grad = (rng.normal(0, 0.6, (m, 2)) * (rng.uniform(size=(m, 1)) < 0.5)).astype(np.float32)
    tex = (rng.uniform(0, 0.15, m) * (rng.uniform(size=m) < 0.4)).astype(np.float32)
    yy, xx = (np.mgrid[0:size, 0:size].astype(np.float32) / size) - 0.5
    noise = _pink_noise(rng, size, exponent=1.0)
    img = grey[lab] + grad[lab, 0] * xx + grad[lab, 1] * yy + tex[lab] * noise
    return cv2.GaussianBlur(img, (0, 0), 0.5)


def _pink_noise(rng: np.random.Generator, size: int, exponent: float) -> np.ndarray:
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) / f**exponent
    spec[0, 0] = 0
    n = np.fft.irfft2(spec, s=(size, size)).astype(np.float32)
    return (n - n.mean()) / (n.std() + 1e-8)


def builtin_images(count: int = 32, size: int = 320, seed: int = BUILTIN_SEED) -> list[np.ndarray]:
    """The built-in training set: ``count`` grey ``size × size`` float32 images in [0, 1]."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        rmin = float(rng.uniform(1.5, 4.0))
        img = _dead_leaves(rng, size, rmin=rmin, rmax=float(rng.uniform(40, 160)))
        # Shading (smooth illumination), fine texture inside regions, and 1/f noise at random strengths.
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
        shade = 1.0 + rng.uniform(-0.4, 0.4) * (xx - 0.5) + rng.uniform(-0.4, 0.4) * (yy - 0.5)
        img = img * shade
        img += float(rng.uniform(0.0, 0.08)) * _pink_noise(rng, size, exponent=float(rng.uniform(1.0, 2.0)))
        img += float(rng.uniform(0.0, 0.03)) * rng.normal(size=img.shape).astype(np.float32)
        sigma = float(rng.choice([0.0, 0.0, 0.7, 1.4, 2.5]))
        if sigma:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        lo, hi = np.percentile(img, [0.5, 99.5])
        out.append(np.clip((img - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32))
    return out
