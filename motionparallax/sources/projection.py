"""Exact pinhole projection of textured fronto-parallel planes: the shift source of the parallax task.

A camera of focal length ``f`` px translates sideways; a plane at depth ``Z`` facing it is, in the image,
its texture scaled by ``f/Z`` and translated by ``−f·x_cam/Z``.  So a scene of an object plane in front
of a farther background plane is rendered exactly (up to the bilinear interpolation of sub-pixel
positions and the anti-aliasing of the scaled texture) with OpenCV: ``cv2.resize`` (INTER_AREA when
shrinking) to the plane's on-screen size, then ``cv2.warpAffine`` with the residual scale and the
sub-pixel translation.  Between two frames ``b`` metres apart the object moves by exactly ``f·b/Z`` px.

Coordinates: pixel column ``i`` (centre at integer ``i``) sees ``X = x_cam + (i − c_x)·Z/f`` with the
principal point ``c = ((W−1)/2, (H−1)/2)``; ``X`` grows to the right, ``Y`` downwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics: ``width × height`` px and focal length ``focal_px`` (``f = (W/2)/tan(hfov/2)``)."""

    width: int
    height: int
    focal_px: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1 or not self.focal_px > 0:
            raise ValueError(
                f"camera {self.width}×{self.height} px, f={self.focal_px}: sizes and focal length must be > 0"
            )

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Camera:
        if not 0 < hfov_deg < 180:
            raise ValueError(f"camera hfov_deg={hfov_deg} must lie in (0, 180)")
        return cls(int(width), int(height), (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0))

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def project_x(self, x: float, depth: float, cam_x: float = 0.0) -> float:
        """Image column of a world point at lateral position ``x`` and ``depth``, camera at ``cam_x``."""
        return self.cx + self.focal_px * (x - cam_x) / depth

    def shift_px(self, baseline: float, depth: float) -> float:
        """Image motion of a point at ``depth`` when the camera moves ``baseline`` metres: ``f·b/Z``."""
        return self.focal_px * baseline / depth


@dataclass(frozen=True)
class Plane:
    """A textured rectangle facing the camera: ``texture`` (grey float32) spans ``size`` = (w, h) metres,
    centred at ``center`` = (X, Y) metres, at ``depth`` metres."""

    texture: np.ndarray
    size: tuple[float, float]
    center: tuple[float, float]
    depth: float


def _draw_plane(frame: np.ndarray, cam: Camera, plane: Plane, cam_x: float) -> None:
    """Composite ``plane`` onto ``frame`` in place (opaque, nearest plane drawn last)."""
    tex = plane.texture
    w_m, h_m = plane.size
    ppm = cam.focal_px / plane.depth  # px per metre on this plane
    w_px, h_px = w_m * ppm, h_m * ppm
    rw, rh = max(1, int(round(w_px))), max(1, int(round(h_px)))
    shrink = rw < tex.shape[1] or rh < tex.shape[0]
    scaled = cv2.resize(tex, (rw, rh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    sx, sy = w_px / rw, h_px / rh  # residual scale (≈ 1): keeps the on-screen size exact
    left = cam.cx + ppm * (plane.center[0] - w_m / 2.0 - cam_x)  # image x of the plane's left edge
    top = cam.cy + ppm * (plane.center[1] - h_m / 2.0)
    # Texel j (centre) lies at edge + (j + 0.5)·s in the image.
    m = np.array([[sx, 0.0, left + 0.5 * sx - 0.5], [0.0, sy, top + 0.5 * sy - 0.5]])
    cv2.warpAffine(
        scaled, m, (cam.width, cam.height), dst=frame, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT
    )


def render(cam: Camera, planes: list[Plane], cam_x: float) -> np.ndarray:
    """One grey ``(H, W)`` float32 frame of ``planes`` (drawn far to near) seen from lateral position ``cam_x``."""
    frame = np.zeros((cam.height, cam.width), np.float32)
    for p in sorted(planes, key=lambda p: -p.depth):
        _draw_plane(frame, cam, p, cam_x)
    return frame


def cover_size(img: np.ndarray, min_w: float, min_h: float) -> tuple[float, float]:
    """Size in metres of ``img`` scaled uniformly (no distortion) so that it covers ``min_w × min_h``."""
    s = max(min_w / img.shape[1], min_h / img.shape[0])
    return img.shape[1] * s, img.shape[0] * s


def crop_to_aspect(img: np.ndarray, aspect: float, rng: np.random.Generator) -> np.ndarray:
    """The largest crop of ``img`` with width/height = ``aspect``, at a random position."""
    h, w = img.shape
    if w / h > aspect:
        cw = max(1, int(round(h * aspect)))
        x = int(rng.integers(0, w - cw + 1))
        return img[:, x : x + cw]
    ch = max(1, int(round(w / aspect)))
    y = int(rng.integers(0, h - ch + 1))
    return img[y : y + ch, :]


@dataclass(frozen=True)
class SweepGeometry:
    """A parallax sweep: ``frames`` views at lateral positions ``k·baseline``; the object plane (``object_size``
    metres) is centred on the sweep's middle, the background plane lies at ``background_depth``."""

    camera: Camera
    frames: int = 5
    baseline: float = 0.10
    object_size: tuple[float, float] = (1.0, 0.75)
    background_depth: float = 4.0

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"task.frames={self.frames}: a sweep needs at least 2 frames")
        if not self.baseline > 0:
            raise ValueError(f"task.baseline={self.baseline} must be > 0 (metres between frames)")

    @property
    def object_x(self) -> float:
        return (self.frames - 1) * self.baseline / 2.0

    def cam_x(self, k: int) -> float:
        return k * self.baseline

    def scene(self, obj_tex: np.ndarray, bg_tex: np.ndarray, depth: float) -> list[Plane]:
        """The two planes of a scene with the object at ``depth``."""
        if not depth < self.background_depth:
            raise ValueError(f"object depth {depth} m must be nearer than the background at {self.background_depth} m")
        cam = self.camera
        zb = self.background_depth
        need_w = cam.width * zb / cam.focal_px + (self.frames - 1) * self.baseline
        need_h = cam.height * zb / cam.focal_px
        bg = Plane(bg_tex, cover_size(bg_tex, need_w * 1.05, need_h * 1.05), (self.object_x, 0.0), zb)
        return [bg, Plane(obj_tex, tuple(self.object_size), (self.object_x, 0.0), float(depth))]

    def render_sweep(self, obj_tex: np.ndarray, bg_tex: np.ndarray, depth: float) -> np.ndarray:
        """``(frames, H, W)`` float32: the sweep of a scene with the object at ``depth``."""
        planes = self.scene(obj_tex, bg_tex, depth)
        return np.stack([render(self.camera, planes, self.cam_x(k)) for k in range(self.frames)])

    def object_span_x(self, depth: float, k: int) -> tuple[float, float]:
        """Image columns ``(left, right)`` of the object's edges in frame ``k``."""
        half = self.object_size[0] / 2.0
        return (
            self.camera.project_x(self.object_x - half, depth, self.cam_x(k)),
            self.camera.project_x(self.object_x + half, depth, self.cam_x(k)),
        )

    def object_span_y(self, depth: float) -> tuple[float, float]:
        ppm = self.camera.focal_px / depth
        return self.camera.cy - ppm * self.object_size[1] / 2.0, self.camera.cy + ppm * self.object_size[1] / 2.0


class ShiftSweeps:
    """The shift source of the parallax task: every scene takes a random image for the object (a random crop
    of the object's aspect) and another for the background, rendered by exact projection.

    A sweep source has ``geometry`` (a :class:`SweepGeometry`) and ``new_scene(depth, rng) -> (K, H, W)``
    float32 frames in [0, 1]; :mod:`motionparallax.sources.scene` has the PyBullet one.
    """

    def __init__(self, images: list[np.ndarray], geometry: SweepGeometry) -> None:
        if not images:
            raise ValueError("no images for the object and background planes")
        self.images, self.geometry = images, geometry

    def new_scene(self, depth: float, rng: np.random.Generator) -> np.ndarray:
        n = len(self.images)
        oi = int(rng.integers(n))
        bi = int(rng.integers(n - 1)) if n > 1 else 0
        bi = bi + 1 if n > 1 and bi >= oi else bi
        w, h = self.geometry.object_size
        obj = crop_to_aspect(self.images[oi], w / h, rng)
        return self.geometry.render_sweep(obj, self.images[bi], float(depth))
