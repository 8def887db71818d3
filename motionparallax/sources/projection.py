"""Exact pinhole projection of textured fronto-parallel planes: the shift source of the parallax and looming tasks.

A camera of focal length ``f`` px translates sideways (parallax) or forward along its optical axis (looming); a
plane at depth ``Z`` facing it is, in the image, its texture scaled by ``f/(Z − z_cam)`` and translated by
``−f·x_cam/(Z − z_cam)``.  So a scene of an object plane in front
of a farther background plane is rendered exactly (up to the bilinear interpolation of sub-pixel
positions and the anti-aliasing of the scaled texture) with OpenCV: ``cv2.resize`` (INTER_AREA when
shrinking) to the plane's on-screen size, then ``cv2.warpAffine`` with the residual scale and the
sub-pixel translation.  Between two frames ``b`` metres apart the object moves by exactly ``f·b/Z`` px
(sideways) or grows by exactly ``s = Z/(Z − b)`` about the principal point (forward).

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


MOTIONS = ("lateral", "forward")  # how the camera steps between frames: sideways (parallax) or forward (looming)


def _draw_plane(
    frame: np.ndarray, cam: Camera, plane: Plane, cam_x: float, cam_z: float = 0.0, resized: dict | None = None
) -> None:
    """Composite ``plane`` onto ``frame`` in place (opaque, nearest plane drawn last); the camera at
    ``(cam_x, cam_z)``: a plane at depth ``Z`` is ``Z − cam_z`` in front of it.  ``resized`` keeps the texture
    resized to each on-screen size already drawn (the frames of a sideways sweep see a plane at one size: one
    resize instead of one a frame, the same pixels)."""
    tex = plane.texture
    w_m, h_m = plane.size
    if not plane.depth - cam_z > 0:
        return  # behind the camera
    ppm = cam.focal_px / (plane.depth - cam_z)  # px per metre on this plane
    w_px, h_px = w_m * ppm, h_m * ppm
    rw, rh = max(1, int(round(w_px))), max(1, int(round(h_px)))
    shrink = rw < tex.shape[1] or rh < tex.shape[0]
    key = (id(plane), rw, rh)
    kept = resized.get(key) if resized is not None else None
    if kept is not None and kept[0] is plane:  # (the plane itself kept too: an id is never taken for another)
        scaled = kept[1]
    else:
        scaled = cv2.resize(tex, (rw, rh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        if resized is not None:
            resized[key] = (plane, scaled)
    sx, sy = w_px / rw, h_px / rh  # residual scale (≈ 1): keeps the on-screen size exact
    left = cam.cx + ppm * (plane.center[0] - w_m / 2.0 - cam_x)  # image x of the plane's left edge
    top = cam.cy + ppm * (plane.center[1] - h_m / 2.0)
    # Texel j (centre) lies at edge + (j + 0.5)·s in the image, pixel centres at integers (column i sees
    # X = x_cam + (i − c_x)·Z/f): the projection is about the principal point exactly, which forward motion needs
    # (the image expands about it).
    m = np.array([[sx, 0.0, left + 0.5 * sx], [0.0, sy, top + 0.5 * sy]])
    cv2.warpAffine(
        scaled, m, (cam.width, cam.height), dst=frame, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT
    )


def render(
    cam: Camera, planes: list[Plane], cam_x: float, cam_z: float = 0.0, resized: dict | None = None
) -> np.ndarray:
    """One grey ``(H, W)`` float32 frame of ``planes`` (drawn far to near) seen from lateral position ``cam_x``
    and forward position ``cam_z`` (``resized``: the textures' resized copies, shared by a sweep's frames)."""
    frame = np.zeros((cam.height, cam.width), np.float32)
    for p in sorted(planes, key=lambda p: -p.depth):
        _draw_plane(frame, cam, p, cam_x, cam_z, resized)
    return frame


def render_depth(cam: Camera, planes: list[Plane], cam_x: float, cam_z: float = 0.0) -> np.ndarray:
    """The ground truth of :func:`render`: ``(H, W)`` float32 depth (m) of the nearest plane each pixel centre
    falls on (``inf`` where none), with the pixel footprint :func:`render` draws a plane with — its columns
    ``[edge, edge + width)`` in pixel-centre coordinates, where ``edge`` is the projected left edge.  The
    depth is the distance from the camera, ``Z − cam_z``."""
    depth = np.full((cam.height, cam.width), np.inf, np.float32)
    cols, rows = np.arange(cam.width), np.arange(cam.height)
    for p in sorted(planes, key=lambda p: -p.depth):
        if not p.depth - cam_z > 0:
            continue
        ppm = cam.focal_px / (p.depth - cam_z)
        left = cam.cx + ppm * (p.center[0] - p.size[0] / 2.0 - cam_x)
        top = cam.cy + ppm * (p.center[1] - p.size[1] / 2.0)
        in_x = (cols >= left) & (cols < left + ppm * p.size[0])
        in_y = (rows >= top) & (rows < top + ppm * p.size[1])
        depth[np.ix_(in_y, in_x)] = p.depth - cam_z
    return depth


@dataclass(frozen=True)
class SceneObject:
    """One board of a multi-object scene (``data.objects``): ``size`` = (w, h) metres, centred ``x`` metres to the
    right of the sweep's middle and ``y`` metres above the camera's height, at ``depth`` metres (``None``: the
    depth the sweep is asked for), textured with image ``texture`` of the set (``None``: a random one)."""

    size: tuple[float, float]
    x: float = 0.0
    y: float = 0.0
    depth: float | None = None
    texture: int | None = None


def parse_objects(spec) -> list[SceneObject] | None:
    """``data.objects`` (``None`` or a list of mappings with ``size``, ``x``, ``y``, ``depth``, ``texture``) →
    :class:`SceneObject` s; raises ``ValueError`` naming what is wrong."""
    if spec is None:
        return None
    objects = []
    for i, o in enumerate(spec):
        o = dict(o)
        unknown = set(o) - {"size", "x", "y", "depth", "texture"}
        if unknown:
            raise ValueError(f"data.objects[{i}]: unknown keys {sorted(unknown)}; give size, x, y, depth, texture")
        if "size" not in o or len(o["size"]) != 2 or min(float(v) for v in o["size"]) <= 0:
            raise ValueError(f"data.objects[{i}]: size must be [width, height] in metres, both > 0")
        depth = o.get("depth")
        if depth is not None and not float(depth) > 0:
            raise ValueError(f"data.objects[{i}].depth={depth}: must be > 0 (metres), or null for the sweep's depth")
        tex = o.get("texture")
        objects.append(
            SceneObject(
                (float(o["size"][0]), float(o["size"][1])),
                float(o.get("x") or 0.0),
                float(o.get("y") or 0.0),
                None if depth is None else float(depth),
                None if tex is None else int(tex),
            )
        )
    if not objects:
        raise ValueError("data.objects is empty: give at least one object, or null for the task's single object")
    return objects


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
    """A sweep of ``frames`` views ``baseline`` metres apart.  ``motion="lateral"`` (parallax): the camera steps
    sideways, frame ``k`` at ``x = k·b``, and the object plane (``object_size`` metres) is centred on the sweep's
    middle.  ``motion="forward"`` (looming): the camera steps along its optical axis, frame ``k`` at ``z = k·b``, so
    a plane at depth ``Z`` is seen at ``Z − k·b``, and the object is centred on the focus of expansion (the
    principal point).  The background plane lies at ``background_depth``.

    The eye's state ``q`` (px) and its target: sideways, the shift of frame ``t+1``'s window, target ``f·b/Z``;
    forward, the scale ``s = 1 + q/R`` of frame ``t+1``'s window about the focus of expansion, written as the px
    by which it moves a point ``R = edge_radius`` px from the focus (the window's edge), target
    ``R·(s* − 1) = R·b/(Z_t − b)`` with ``Z_t = Z − t·b`` the object's distance at frame ``t``.
    """

    camera: Camera
    frames: int = 5
    baseline: float = 0.10
    object_size: tuple[float, float] = (1.0, 0.75)
    background_depth: float = 4.0
    motion: str = "lateral"
    edge_radius: float = 256.0

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"task.frames={self.frames}: a sweep needs at least 2 frames")
        if not self.baseline > 0:
            raise ValueError(f"task.baseline={self.baseline} must be > 0 (metres between frames)")
        if self.motion not in MOTIONS:
            raise ValueError(f"task.motion={self.motion!r}: choose one of {MOTIONS}")
        if not self.edge_radius > 0:
            raise ValueError(f"task.edge_radius={self.edge_radius} must be > 0 px")

    @property
    def forward(self) -> bool:
        return self.motion == "forward"

    @property
    def travel(self) -> float:
        """How far the camera moves over the sweep (m)."""
        return (self.frames - 1) * self.baseline

    @property
    def object_x(self) -> float:
        return 0.0 if self.forward else self.travel / 2.0

    @property
    def focus(self) -> tuple[float, float]:
        """The focus of expansion of forward motion: the principal point (px)."""
        return self.camera.cx, self.camera.cy

    def cam_x(self, k: int) -> float:
        return 0.0 if self.forward else k * self.baseline

    def cam_z(self, k: int) -> float:
        return k * self.baseline if self.forward else 0.0

    def check_depth(self, depth: float) -> None:
        """Raise ``ValueError`` if an object at ``depth`` cannot be swept (behind the background, or reached by the
        forward-moving camera)."""
        if not depth < self.background_depth:
            raise ValueError(f"object depth {depth} m must be nearer than the background at {self.background_depth} m")
        if self.forward and not depth - self.travel > self.baseline:
            raise ValueError(
                f"object depth {depth} m: the camera moves {self.travel:g} m forward over the sweep; the object "
                f"must stay more than one step ({self.baseline:g} m) ahead of it — need depth > "
                f"{self.travel + self.baseline:g} m"
            )

    # --- the eye's state q and its target -------------------------------------------------------
    def target(self, depth, t: int = 0):
        """The ``q`` that fixates the object at ``depth`` (m, at frame 0) in the pair ``(t, t+1)``: ``f·b/Z``
        sideways, ``R·b/(Z − t·b − b)`` forward (float or tensor)."""
        if self.forward:
            return self.edge_radius * self.baseline / (depth - (t + 1) * self.baseline)
        return self.camera.focal_px * self.baseline / depth

    def scale(self, q):
        """The scale of frame ``t+1``'s window that eye state ``q`` means (forward motion)."""
        return 1.0 + q / self.edge_radius

    def to_first(self, q, t: int):
        """Pair ``t``'s ``q`` as the ``q`` of pair 0 of the same object (forward: ``q·R/(R + t·q)``, exact for a
        fronto-parallel object; sideways the pairs agree and ``q`` is returned as it is)."""
        if not self.forward or t == 0:
            return q
        return q * self.edge_radius / (self.edge_radius + t * q)

    def from_first(self, q0, t: int):
        """The inverse of :meth:`to_first`: pair 0's ``q`` as pair ``t``'s."""
        if not self.forward or t == 0:
            return q0
        return q0 * self.edge_radius / (self.edge_radius - t * q0)

    def depth_per_px(self, depth):
        """``|∂d/∂q|`` of pair 0 (m per px) at ``depth``: ``d²/(f·b)`` sideways, ``(d − b)²/(R·b)`` forward."""
        if self.forward:
            return (depth - self.baseline) ** 2 / (self.edge_radius * self.baseline)
        return depth**2 / (self.camera.focal_px * self.baseline)

    # --- rendering -------------------------------------------------------------------------------
    def scene(self, obj_tex: np.ndarray, bg_tex: np.ndarray, depth: float) -> list[Plane]:
        """The two planes of a scene with the object at ``depth``."""
        self.check_depth(depth)
        return [self.background(bg_tex), Plane(obj_tex, tuple(self.object_size), (self.object_x, 0.0), float(depth))]

    def render_frames(self, planes: list[Plane]) -> np.ndarray:
        """``(frames, H, W)`` float32: ``planes`` from every camera position of the sweep."""
        resized: dict = {}  # (plane, size) → resized texture, for the frames that see a plane at one size
        return np.stack(
            [render(self.camera, planes, self.cam_x(k), self.cam_z(k), resized) for k in range(self.frames)]
        )

    def render_sweep(self, obj_tex: np.ndarray, bg_tex: np.ndarray, depth: float) -> np.ndarray:
        """``(frames, H, W)`` float32: the sweep of a scene with the object at ``depth``."""
        return self.render_frames(self.scene(obj_tex, bg_tex, depth))

    def background(self, bg_tex: np.ndarray) -> Plane:
        """The background plane, large enough to fill every frame of the sweep."""
        cam, zb = self.camera, self.background_depth
        lateral = 0.0 if self.forward else self.travel
        need_w = cam.width * zb / cam.focal_px + lateral
        need_h = cam.height * zb / cam.focal_px
        return Plane(bg_tex, cover_size(bg_tex, need_w * 1.05, need_h * 1.05), (self.object_x, 0.0), zb)

    def object_planes(self, objects: list[SceneObject], textures: list[np.ndarray], depth: float) -> list[Plane]:
        """The planes of ``objects`` (a depth of ``None`` is ``depth``), ``textures[i]`` on object ``i``."""
        planes = []
        for o, tex in zip(objects, textures):
            z = float(depth) if o.depth is None else o.depth
            self.check_depth(z)
            planes.append(Plane(tex, o.size, (self.object_x + o.x, -o.y), z))
        return planes

    def render_planes(self, planes: list[Plane]) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, H, W)`` float32 frames and their per-pixel ground-truth depth (:func:`render_depth`)."""
        ks = range(self.frames)
        return (
            self.render_frames(planes),
            np.stack([render_depth(self.camera, planes, self.cam_x(k), self.cam_z(k)) for k in ks]),
        )

    def object_span_x(self, depth: float, k: int) -> tuple[float, float]:
        """Image columns ``(left, right)`` of the object's edges in frame ``k``."""
        half = self.object_size[0] / 2.0
        z = depth - self.cam_z(k)
        return (
            self.camera.project_x(self.object_x - half, z, self.cam_x(k)),
            self.camera.project_x(self.object_x + half, z, self.cam_x(k)),
        )

    def object_span_y(self, depth: float, k: int = 0) -> tuple[float, float]:
        ppm = self.camera.focal_px / (depth - self.cam_z(k))
        return self.camera.cy - ppm * self.object_size[1] / 2.0, self.camera.cy + ppm * self.object_size[1] / 2.0


class ShiftSweeps:
    """The shift source of the parallax task: every scene takes a random image for the object (a random crop
    of the object's aspect) and another for the background, rendered by exact projection.

    A sweep source has ``geometry`` (a :class:`SweepGeometry`) and ``new_scene(depth, rng) -> (K, H, W)``
    float32 frames in [0, 1]; :mod:`motionparallax.sources.scene` has the PyBullet one.
    """

    def __init__(self, images: list[np.ndarray], geometry: SweepGeometry, objects: list[SceneObject] | None = None):
        if not images:
            raise ValueError("no images for the object and background planes")
        for i, o in enumerate(objects or []):
            if o.texture is not None and not 0 <= o.texture < len(images):
                raise ValueError(f"data.objects[{i}].texture={o.texture}: the image set has {len(images)} images")
        self.images, self.geometry, self.objects = images, geometry, objects

    def new_scene(self, depth: float, rng: np.random.Generator) -> np.ndarray:
        if self.objects is not None:
            return self.new_scene_with_depth(depth, rng)[0]
        n = len(self.images)
        oi = int(rng.integers(n))
        bi = int(rng.integers(n - 1)) if n > 1 else 0
        bi = bi + 1 if n > 1 and bi >= oi else bi
        w, h = self.geometry.object_size
        obj = crop_to_aspect(self.images[oi], w / h, rng)
        return self.geometry.render_sweep(obj, self.images[bi], float(depth))

    def new_scene_with_depth(self, depth: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A new scene's frames and per-pixel ground-truth depth, both ``(K, H, W)`` float32; with ``data.objects``
        its boards before the background, else the task's single object."""
        n = len(self.images)
        if self.objects is None:
            objects = [SceneObject(tuple(self.geometry.object_size))]
        else:
            objects = self.objects
        picks = list(rng.permutation(n)) * (len(objects) + 2)
        textures, used = [], set()
        for o in objects:
            i = o.texture if o.texture is not None else next(j for j in picks if j not in used or len(used) >= n)
            used.add(int(i))
            textures.append(crop_to_aspect(self.images[int(i)], o.size[0] / o.size[1], rng))
        bg = next((j for j in picks if j not in used), picks[0])
        planes = [self.geometry.background(self.images[int(bg)])]
        planes += self.geometry.object_planes(objects, textures, depth)
        return self.geometry.render_planes(planes)


def attach_objects(source, data_cfg):
    """Give a :class:`ShiftSweeps` the boards of ``data.objects`` (a no-op without them or for other sources, which
    read ``data.objects`` themselves); returns ``source``."""
    spec = data_cfg.get("objects") if data_cfg is not None else None
    if spec is not None and isinstance(source, ShiftSweeps):
        objects = parse_objects(spec)
        ShiftSweeps.__init__(source, source.images, source.geometry, objects)
    return source
