"""A binocular head on a moving base: the views of every depth cue of one scene (the integrated task).

The head carries two eyes ``eye_baseline`` metres apart; its base steps sideways ``lateral_step`` metres
between frames (motion parallax) and forward ``forward_step`` metres between frames (looming), ``frames`` of
each (``lateral_frames`` sideways where a self-calibration lengthened the sweep).  One scene — planes from
:mod:`motionparallax.sources.projection`, rendered exactly — gives three sets of views:

* ``stereo``: the left and right eye at the start, at ``x = x₀ ∓ eye_baseline/2`` about the object's middle
  ``x₀``: an object at depth ``Z`` has the disparity ``x_left − x_right = f·B/Z``;
* ``lateral``: the left eye's sweep sideways, from ``x = 0`` in steps of ``lateral_step`` (the object's middle
  ``x₀`` is the sweep's middle, as :class:`~motionparallax.sources.projection.SweepGeometry`);
* ``forward``: the left eye moving forward along its optical axis from ``x = x₀`` (the object is centred on the
  focus of expansion): frame ``k`` sees every plane ``k·forward_step`` nearer.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from motionparallax.sources.projection import Camera, Plane, SweepGeometry, render, render_depth


@dataclass(frozen=True)
class HeadGeometry:
    """The head and its base's motion; ``sweep`` is the lateral sweep's :class:`SweepGeometry`.  ``lateral_frames``:
    the sideways sweep's frames where they differ from ``frames`` (``None``: as many): a self-calibration lengthens
    the sweep after a shorter step (:func:`~motionparallax.depth.recalibration.sweep_pairs`)."""

    camera: Camera
    eye_baseline: float = 0.065
    lateral_step: float = 0.10
    forward_step: float = 0.10
    frames: int = 5
    object_size: tuple[float, float] = (1.0, 0.75)
    background_depth: float = 4.0
    lateral_frames: int | None = None

    def __post_init__(self) -> None:
        for name in ("eye_baseline", "lateral_step", "forward_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"task.{name}={getattr(self, name)} must be > 0 (metres)")
        if self.frames < 2:
            raise ValueError(f"task.frames={self.frames}: a sweep needs at least 2 frames")
        if self.lateral_frames is not None and self.lateral_frames < 2:
            raise ValueError(f"lateral_frames={self.lateral_frames}: a sweep needs at least 2 frames")

    @property
    def sweep_frames(self) -> int:
        """The sideways sweep's frames."""
        return self.frames if self.lateral_frames is None else int(self.lateral_frames)

    @property
    def sweep(self) -> SweepGeometry:
        return SweepGeometry(
            self.camera, self.sweep_frames, self.lateral_step, tuple(self.object_size), float(self.background_depth)
        )

    @property
    def object_x(self) -> float:
        return self.sweep.object_x

    def disparity_px(self, depth: float) -> float:
        """The stereo disparity ``f·B/Z`` of a point at ``depth``."""
        return self.camera.focal_px * self.eye_baseline / depth

    def scene(self, texture: np.ndarray, bg_texture: np.ndarray, depth: float, object_size=None) -> list[Plane]:
        """The background and one board (``object_size``, default the head's) at ``depth`` before it; the
        background covers every view of every cue."""
        geom = self.sweep if object_size is None else replace(self.sweep, object_size=tuple(object_size))
        bg, board = geom.scene(texture, bg_texture, depth)
        margin = self.eye_baseline + self.lateral_step  # the stereo eyes stand beyond the lateral sweep's ends
        w, h = bg.size
        return [Plane(bg.texture, (w + 2 * margin, h), bg.center, bg.depth), board]

    def stereo(self, planes: list[Plane]) -> tuple[np.ndarray, np.ndarray]:
        """The left and right eye's frames, ``(H, W)`` float32 each."""
        half = self.eye_baseline / 2.0
        return render(self.camera, planes, self.object_x - half), render(self.camera, planes, self.object_x + half)

    def lateral(self, planes: list[Plane]) -> np.ndarray:
        """``(sweep_frames, H, W)``: the left eye's sideways sweep."""
        return np.stack([render(self.camera, planes, k * self.lateral_step) for k in range(self.sweep_frames)])

    def forward(self, planes: list[Plane]) -> np.ndarray:
        """``(frames, H, W)``: the left eye moving forward, centred on the object."""
        return np.stack([render(self.camera, self.nearer(planes, k), self.object_x) for k in range(self.frames)])

    def nearer(self, planes: list[Plane], k: int) -> list[Plane]:
        """The planes as frame ``k`` of the forward motion sees them: ``k·forward_step`` nearer."""
        dz = k * self.forward_step
        if any(not p.depth - dz > 0 for p in planes):
            raise ValueError(
                f"frame {k} of the forward motion ({dz:g} m) reaches a plane: keep frames·forward_step below the depth"
            )
        return [replace(p, depth=p.depth - dz) for p in planes]

    def forward_depth(self, planes: list[Plane], k: int) -> np.ndarray:
        """Ground truth of :meth:`forward`'s frame ``k`` (depth from that frame's camera)."""
        return render_depth(self.camera, self.nearer(planes, k), self.object_x)


class PyBulletHead:
    """The same head in the PyBullet scene (:mod:`motionparallax.sources.scene`: floor, textured wall, TinyRenderer):
    ``views(texture, bg_texture, depth, object_size)`` places a board of that texture and size ``depth`` metres
    before the camera, the wall behind it, and renders what every cue sees.  Cameras look along +y from
    ``eye_height``; lateral positions as :class:`HeadGeometry`, forward motion moves the camera, not the planes."""

    def __init__(self, head: HeadGeometry, *, eye_height: float = 0.6, near: float = 0.05, far: float = 20.0):
        import tempfile

        import pybullet as pb
        import pybullet_data

        from motionparallax.sources.scene import projection_matrix, wall

        self.pb, self.head, self.eye_height = pb, head, float(eye_height)
        self.client = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        self._tmp = tempfile.TemporaryDirectory(prefix="mp_head_")
        cam = head.camera
        self._proj = projection_matrix(pb, cam, near, far)  # on the principal point: the forward views expand about it
        pb.loadURDF("plane.urdf", physicsClientId=self.client)
        travel = (head.sweep_frames - 1) * head.lateral_step + 2 * head.eye_baseline  # the sweep and the stereo eyes
        self.wall = wall(pb, self.client, cam, head.background_depth, travel, head.object_x, self.eye_height)
        self.board = None
        self._textures, self._shapes = {}, {}

    def _board_shape(self, w: float, h: float) -> int:
        """One visual quad per board size, made once."""
        from motionparallax.sources.scene import _quad

        if (w, h) not in self._shapes:
            self._shapes[(w, h)] = _quad(self.pb, self.client, w, h)
        return self._shapes[(w, h)]

    def _texture(self, img: np.ndarray) -> int:
        import hashlib

        import cv2

        key = hashlib.sha1(np.ascontiguousarray(img, np.float32).tobytes()).hexdigest()
        if key not in self._textures:
            path = f"{self._tmp.name}/{key}.png"
            cv2.imwrite(path, (np.clip(img, 0, 1) * 255).round().astype(np.uint8))
            self._textures[key] = self.pb.loadTexture(path, physicsClientId=self.client)
        return self._textures[key]

    def _render(self, x: float, y: float) -> np.ndarray:
        import cv2

        pb, cam, h = self.pb, self.head.camera, self.eye_height
        view = pb.computeViewMatrix([x, y, h], [x, y + 1, h], [0, 0, 1], physicsClientId=self.client)
        _, _, rgba, _, _ = pb.getCameraImage(
            cam.width, cam.height, view, self._proj, renderer=pb.ER_TINY_RENDERER, lightDirection=[0, -1, 0.3],
            shadow=0, lightAmbientCoeff=0.6, lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0, physicsClientId=self.client,
        )  # fmt: skip
        rgb = np.asarray(rgba, np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0

    def views(self, texture: np.ndarray, bg_texture: np.ndarray, depth: float, object_size=None):
        """The :class:`~motionparallax.depth.integration.SceneViews` of one board at ``depth`` before the wall."""
        from motionparallax.depth.integration import SceneViews

        pb, c, hd = self.pb, self.client, self.head
        if not (0 < depth - (hd.frames - 1) * hd.forward_step and depth < hd.background_depth):
            raise ValueError(f"board depth {depth} m: the forward motion must stay before it and the wall")
        w, h = object_size or hd.object_size
        if self.board is not None:
            pb.removeBody(self.board, physicsClientId=c)
        self.board = pb.createMultiBody(
            baseMass=0,
            baseVisualShapeIndex=self._board_shape(float(w), float(h)),
            basePosition=[hd.object_x, float(depth), self.eye_height],
            physicsClientId=c,
        )
        for body, img in ((self.board, texture), (self.wall, bg_texture)):
            tex = self._texture(img)
            pb.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        half = hd.eye_baseline / 2.0
        left, right = self._render(hd.object_x - half, 0.0), self._render(hd.object_x + half, 0.0)
        lateral = np.stack([self._render(k * hd.lateral_step, 0.0) for k in range(hd.sweep_frames)])
        forward = np.stack([self._render(hd.object_x, k * hd.forward_step) for k in range(hd.frames)])
        return SceneViews(left, right, lateral, forward)

    def close(self) -> None:
        try:
            self.pb.disconnect(physicsClientId=self.client)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self._tmp.cleanup()
