"""The PyBullet scene: a simulated robot's left eye stepping sideways in front of a bookshelf-like object
(thesis section 3.3, where V-REP and a HOAP3 robot were used), as a parallax sweep source.

PyBullet runs in DIRECT mode with its TinyRenderer (no display, no GPU).  The scene has a floor, a
textured background wall at ``task.background_depth`` and, in front of it, the object: by default a
box of ``task.object_size`` (w × h) and ``data.object_thickness`` depth whose front face carries the
texture (a quad with its own UVs, so the whole image is mapped onto it), or the user's URDF/OBJ model.
The camera is at ``data.eye_height``, looks straight ahead (+y), and has the intrinsics of ``task.camera``
(PyBullet's projection takes the vertical field of view, computed from the focal length).  It moves
``task.baseline`` to the right per frame (+x), or, for ``task=looming`` (``task.motion=forward``), towards the
object along its optical axis (+y), the object then centred on the axis.  The depth of the object is the
distance from the (first frame's) camera plane to its front face.

Rendering is slow (~0.1 s a 640×480 frame here), so every (scene, depth) sweep is rendered once and
cached as uint8; the eye's rotation stays a window shift, as in the thesis.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np

from motionparallax.runtime.checkpoint import atomic_write_bytes
from motionparallax.sources.projection import SceneObject, SweepGeometry, crop_to_aspect, parse_objects


def projection_matrix(pb, cam, near: float, far: float, on_principal_point: bool = True):
    """PyBullet's projection for ``cam``.  TinyRenderer's symmetric frustum puts the optical axis at pixel
    (W/2, H/2 − 1), half a pixel right of and above the principal point ((W − 1)/2, (H − 1)/2) that the shift
    source and the looming task's focus of expansion use (measured: the image expands about (320.0, 239.0) at
    640 × 480); ``on_principal_point`` moves the frustum by that half pixel, which forward motion needs (it expands
    the image about the axis)."""
    if not on_principal_point:
        vfov = math.degrees(2 * math.atan(cam.height / 2.0 / cam.focal_px))
        return pb.computeProjectionMatrixFOV(vfov, cam.width / cam.height, near, far)
    k = near / cam.focal_px
    return pb.computeProjectionMatrix(
        (-cam.width / 2 + 0.5) * k,
        (cam.width / 2 + 0.5) * k,
        (-cam.height / 2 + 0.5) * k,
        (cam.height / 2 + 0.5) * k,
        near,
        far,
    )


def wall(pb, client: int, cam, depth: float, travel: float, x: float, eye_height: float) -> int:
    """The textured background wall at ``depth``, centred at ``x`` and eye height, wide enough for every view of a
    camera that moves ``travel`` metres sideways."""
    width = cam.width * depth / cam.focal_px + travel + 1.0
    height = 2 * max(cam.height * depth / cam.focal_px, eye_height + 0.5)
    return pb.createMultiBody(
        baseMass=0,
        baseVisualShapeIndex=_quad(pb, client, width, height),
        basePosition=[x, depth, eye_height],
        physicsClientId=client,
    )


def _quad(pb, client: int, width: float, height: float) -> int:
    """A visual quad in the x–z plane facing −y, with UVs spanning the whole texture (upright)."""
    v = [
        [-width / 2, 0, -height / 2],
        [width / 2, 0, -height / 2],
        [width / 2, 0, height / 2],
        [-width / 2, 0, height / 2],
    ]
    return pb.createVisualShape(
        pb.GEOM_MESH,
        vertices=v,
        indices=[0, 1, 2, 0, 2, 3],
        uvs=[[0, 1], [1, 1], [1, 0], [0, 0]],
        normals=[[0, -1, 0]] * 4,
        physicsClientId=client,
    )


class PyBulletSweeps:
    """Sweeps rendered by PyBullet; a sweep source like :class:`~motionparallax.sources.projection.ShiftSweeps`.

    Args:
        textures: grey float32 images; scene ``i`` puts texture ``i`` on the object and texture ``i+1`` on the wall.
        geometry: camera, frames, baseline, object size and background depth.

    Keyword Args:
        eye_height: camera height above the floor (m); the object is centred at this height.
        near, far: clipping planes (m).
        object_thickness: depth of the default box behind its textured face (m).
        object_model: a ``.urdf`` or ``.obj`` file used as the object instead of the box, placed with its
            origin at the object's centre on the front plane; an OBJ with UVs gets the scene's texture.
        object_scale: scale of ``object_model``.
        light_ambient, light_diffuse: TinyRenderer lighting (light from behind the camera, no shadows).
        cache_dir: also keep rendered sweeps on disk there (one ``.npy`` per sweep, written atomically, named
            by a hash of everything that determines the image), so that later runs and evaluations of the
            same scene do not render again.
        objects: several textured boards (:class:`~motionparallax.sources.projection.SceneObject`, ``data.objects``)
            in place of the one object; :meth:`new_scene_with_depth` then also gives the per-pixel ground truth,
            read from the renderer's depth buffer.
    """

    def __init__(
        self,
        textures: list[np.ndarray],
        geometry: SweepGeometry,
        *,
        eye_height: float = 0.6,
        near: float = 0.05,
        far: float = 20.0,
        object_thickness: float = 0.3,
        object_model: str | None = None,
        object_scale: float = 1.0,
        light_ambient: float = 0.6,
        light_diffuse: float = 0.4,
        cache_dir: str | None = None,
        objects: list[SceneObject] | None = None,
    ) -> None:
        import pybullet as pb
        import pybullet_data

        if not textures:
            raise ValueError("no textures for the PyBullet scene")
        if not 0 < near < geometry.background_depth < far:
            raise ValueError(
                f"data.near={near}, data.far={far}: need 0 < near < background depth "
                f"({geometry.background_depth} m) < far"
            )
        self.pb, self.geometry = pb, geometry
        self.eye_height, self.near, self.far = float(eye_height), float(near), float(far)
        self.light = (float(light_ambient), float(light_diffuse))
        self.client = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        self._tmp = tempfile.TemporaryDirectory(prefix="mp_textures_")
        self.cache: dict[tuple[int, float], np.ndarray] = {}
        self.renders = 0
        self.render_seconds = 0.0
        self.disk_hits = 0
        cam = geometry.camera
        # Lateral sweeps keep the symmetric frustum (a constant half-pixel shift of every frame) and their cache.
        self._proj = projection_matrix(pb, cam, self.near, self.far, on_principal_point=geometry.forward)
        pb.loadURDF("plane.urdf", physicsClientId=self.client)
        # The wall covers the view from every camera position of the sweep.
        travel = (geometry.frames - 1) * geometry.baseline
        self.wall = wall(pb, self.client, cam, geometry.background_depth, travel, geometry.object_x, self.eye_height)
        w, h = geometry.object_size
        self.object_model = object_model
        self.objects = objects
        self.truth: dict[tuple[int, float], np.ndarray] = {}
        self.boards = []
        for i, o in enumerate(objects or []):
            if o.texture is not None and not 0 <= o.texture < len(textures):
                raise ValueError(f"data.objects[{i}].texture={o.texture}: the texture set has {len(textures)} images")
            self.boards.append(
                pb.createMultiBody(
                    baseMass=0,
                    baseVisualShapeIndex=_quad(pb, self.client, *o.size),
                    basePosition=[0, -10.0 - i, self.eye_height],  # behind the camera until a scene places it
                    physicsClientId=self.client,
                )
            )
        if objects:
            object_model = None
            self.object = self.body = None
        elif object_model is None:
            self.object = pb.createMultiBody(
                baseMass=0,
                baseVisualShapeIndex=_quad(pb, self.client, w, h),
                basePosition=[0, 1, self.eye_height],
                physicsClientId=self.client,
            )
            box = pb.createVisualShape(
                pb.GEOM_BOX,
                halfExtents=[w / 2, object_thickness / 2, h / 2],
                rgbaColor=[0.45, 0.35, 0.25, 1],
                physicsClientId=self.client,
            )
            self.body = pb.createMultiBody(
                baseMass=0, baseVisualShapeIndex=box, basePosition=[0, 1, self.eye_height], physicsClientId=self.client
            )
            self._body_offset = object_thickness / 2 + 1e-3  # the box sits just behind the textured face
        else:
            path = Path(object_model).expanduser()
            if not path.is_file() or path.suffix.lower() not in (".urdf", ".obj"):
                raise ValueError(f"data.object_model={object_model}: give an existing .urdf or .obj file")
            if path.suffix.lower() == ".urdf":
                self.object = pb.loadURDF(
                    str(path), useFixedBase=True, globalScaling=float(object_scale), physicsClientId=self.client
                )
            else:
                vs = pb.createVisualShape(
                    pb.GEOM_MESH, fileName=str(path), meshScale=[float(object_scale)] * 3, physicsClientId=self.client
                )
                self.object = pb.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=self.client)
            self.body = None
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir and not objects else None
        self._scene_hash = [
            self._hash_scene(i, textures, object_thickness, object_model, object_scale) for i in range(len(textures))
        ]
        self.textures = []
        for i, tex in enumerate(textures):
            f = Path(self._tmp.name) / f"texture_{i}.png"
            cv2.imwrite(str(f), (np.clip(tex, 0, 1) * 255).round().astype(np.uint8))
            self.textures.append(pb.loadTexture(str(f), physicsClientId=self.client))
        self._object_textures = []
        for i, tex in enumerate(textures):  # the object's texture cropped to its face's aspect, once
            f = Path(self._tmp.name) / f"object_{i}.png"
            crop = crop_to_aspect(tex, w / h, np.random.default_rng(i))
            cv2.imwrite(str(f), (np.clip(crop, 0, 1) * 255).round().astype(np.uint8))
            self._object_textures.append(pb.loadTexture(str(f), physicsClientId=self.client))
        self._board_textures = {}
        for j, o in enumerate(objects or []):  # each board's texture cropped to its aspect, per image, once
            for i, tex in enumerate(textures):
                f = Path(self._tmp.name) / f"board_{j}_{i}.png"
                crop = crop_to_aspect(tex, o.size[0] / o.size[1], np.random.default_rng(1000 * j + i))
                cv2.imwrite(str(f), (np.clip(crop, 0, 1) * 255).round().astype(np.uint8))
                self._board_textures[(j, i)] = pb.loadTexture(str(f), physicsClientId=self.client)

    def _hash_scene(self, i: int, textures, thickness, model, scale) -> str:
        g, cam = self.geometry, self.geometry.camera
        h = hashlib.sha1()
        h.update(
            repr(
                (
                    "v1",
                    cam.width,
                    cam.height,
                    round(cam.focal_px, 6),
                    g.frames,
                    g.baseline,
                    tuple(g.object_size),
                    g.background_depth,
                    self.eye_height,
                    self.near,
                    self.far,
                    self.light,
                    thickness,
                    str(model),
                    scale,
                    *(("forward",) if g.forward else ()),  # lateral sweeps keep their cached hashes
                )
            ).encode()
        )
        for tex in (textures[i], textures[(i + 1) % len(textures)]):
            h.update(np.ascontiguousarray(tex, np.float32).tobytes())
        if model:
            h.update(Path(model).expanduser().read_bytes())
        return h.hexdigest()[:20]

    def _disk_path(self, scene: int, depth: float) -> Path | None:
        return None if self.cache_dir is None else self.cache_dir / f"{self._scene_hash[scene]}_{depth:.6f}.npy"

    @property
    def n_scenes(self) -> int:
        return len(self.textures)

    def _set_scene(self, scene: int, depth: float) -> None:
        pb, c = self.pb, self.client
        x = self.geometry.object_x
        if self.objects:
            n = self.n_scenes
            for j, (o, body) in enumerate(zip(self.objects, self.boards)):
                z = float(depth) if o.depth is None else o.depth
                pb.resetBasePositionAndOrientation(
                    body, [x + o.x, z, self.eye_height + o.y], [0, 0, 0, 1], physicsClientId=c
                )
                tex = o.texture if o.texture is not None else (scene + 2 + j) % n
                pb.changeVisualShape(
                    body, -1, textureUniqueId=self._board_textures[(j, tex)], rgbaColor=[1, 1, 1, 1], physicsClientId=c
                )
            pb.changeVisualShape(
                self.wall, -1, textureUniqueId=self.textures[(scene + 1) % n], rgbaColor=[1, 1, 1, 1], physicsClientId=c
            )
            return
        pb.resetBasePositionAndOrientation(self.object, [x, depth, self.eye_height], [0, 0, 0, 1], physicsClientId=c)
        if self.body is not None:
            pb.resetBasePositionAndOrientation(
                self.body, [x, depth + self._body_offset, self.eye_height], [0, 0, 0, 1], physicsClientId=c
            )
        if self.object_model is None or self.object_model.lower().endswith(".obj"):
            pb.changeVisualShape(
                self.object, -1, textureUniqueId=self._object_textures[scene], rgbaColor=[1, 1, 1, 1], physicsClientId=c
            )
        pb.changeVisualShape(
            self.wall,
            -1,
            textureUniqueId=self.textures[(scene + 1) % self.n_scenes],
            rgbaColor=[1, 1, 1, 1],
            physicsClientId=c,
        )

    def render(self, cam_x: float, cam_z: float = 0.0) -> np.ndarray:
        """One grey ``(H, W)`` float32 frame in [0, 1] from lateral position ``cam_x`` and forward position
        ``cam_z`` (the current scene)."""
        import time

        pb, cam, h = self.pb, self.geometry.camera, self.eye_height
        view = pb.computeViewMatrix([cam_x, cam_z, h], [cam_x, cam_z + 1, h], [0, 0, 1], physicsClientId=self.client)
        t0 = time.perf_counter()
        _, _, rgba, zbuf, _ = pb.getCameraImage(
            cam.width,
            cam.height,
            view,
            self._proj,
            renderer=pb.ER_TINY_RENDERER,
            lightDirection=[0, -1, 0.3],
            shadow=0,
            lightAmbientCoeff=self.light[0],
            lightDiffuseCoeff=self.light[1],
            lightSpecularCoeff=0.0,
            physicsClientId=self.client,
        )
        self.render_seconds += time.perf_counter() - t0
        self.renders += 1
        rgb = np.asarray(rgba, np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        self._last_depth = zbuf
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0

    def _truth(self, zbuf, depths: list[float]) -> np.ndarray:
        """Metric depth (distance from the camera plane) of a depth buffer, snapped to the boards' and the wall's
        depths where within 5 mm of one (the floor keeps its own)."""
        zb = np.asarray(zbuf, np.float64).reshape(self.geometry.camera.height, self.geometry.camera.width)
        z = self.far * self.near / (self.far - (self.far - self.near) * zb)
        for d in depths:
            z = np.where(np.abs(z - d) < 5e-3, d, z)
        return z.astype(np.float32)

    def sweep(self, scene: int, depth: float) -> np.ndarray:
        """``(K, H, W)`` float32 frames of scene ``scene`` with the object at ``depth``, rendered once then cached."""
        key = (int(scene), round(float(depth), 6))
        if key not in self.cache:
            if not depth < self.geometry.background_depth:
                raise ValueError(
                    f"object depth {depth} m must be nearer than the wall at {self.geometry.background_depth} m"
                )
            self.geometry.check_depth(float(depth))
            disk = self._disk_path(*key)
            if disk is not None and disk.is_file():
                self.cache[key] = np.load(disk)
                self.disk_hits += 1
            else:
                self._set_scene(*key)
                views, truth = [], []
                planes = [self.geometry.background_depth] + [
                    float(depth) if o.depth is None else o.depth for o in (self.objects or [])
                ]
                g = self.geometry
                for k in range(g.frames):
                    views.append(self.render(g.cam_x(k), g.cam_z(k)))
                    if self.objects:  # distances from frame k's camera
                        truth.append(self._truth(self._last_depth, [z - g.cam_z(k) for z in planes]))
                frames = np.stack(views)
                if self.objects:
                    self.truth[key] = np.stack(truth)
                self.cache[key] = (frames * 255).round().astype(np.uint8)
                if disk is not None:
                    atomic_write_bytes(disk, lambda f: np.save(f, self.cache[key]))
        return self.cache[key].astype(np.float32) / 255.0

    def new_scene(self, depth: float, rng: np.random.Generator) -> np.ndarray:
        return self.sweep(int(rng.integers(self.n_scenes)), depth)

    def new_scene_with_depth(self, depth: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A scene's frames and per-pixel ground-truth depth (m), both ``(K, H, W)`` float32 (``data.objects``)."""
        if not self.objects:
            raise ValueError("the per-pixel ground truth of the PyBullet scene needs data.objects (its boards)")
        scene = int(rng.integers(self.n_scenes))
        frames = self.sweep(scene, depth)
        return frames, self.truth[(scene, round(float(depth), 6))]

    def close(self) -> None:
        try:
            self.pb.disconnect(physicsClientId=self.client)
        except Exception:  # already gone (interpreter shutdown)
            pass
        self._tmp.cleanup()

    def __del__(self) -> None:
        if getattr(self, "client", None) is not None and getattr(self, "pb", None) is not None:
            self.close()


def build_pybullet_source(cfg, geometry: SweepGeometry, textures: list[np.ndarray]) -> PyBulletSweeps:
    """The PyBullet sweep source of a ``data=pybullet`` config, its planes textured with ``textures``."""
    from motionparallax.runtime.schema import ConfigError

    d = cfg.data
    try:
        objects = parse_objects(d.get("objects"))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return PyBulletSweeps(
        textures,
        geometry,
        eye_height=float(d.eye_height),
        near=float(d.near),
        far=float(d.far),
        object_thickness=float(d.object_thickness),
        object_model=d.object_model,
        object_scale=float(d.object_scale),
        light_ambient=float(d.light_ambient),
        light_diffuse=float(d.light_diffuse),
        cache_dir=d.get("cache_dir"),
        objects=objects,
    )
