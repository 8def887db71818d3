"""Cameras for the rig: a real one through ``cv2.VideoCapture`` and a virtual one riding the XY table.

``RigCamera(spec)`` opens a device index (``0``), a video file or an image-sequence pattern
(``frames/img_%03d.png``), asks for the configured resolution and exposure and records what the device
actually reports (``settings``).  ``cv2.VideoCapture.read()`` has no timeout of its own, so each grab runs
in a watchdog thread: a frame that does not come within ``timeout`` seconds ends in a :class:`CameraError`
(a :class:`RigError`: one line, exit 2); the backend's own ``CAP_PROP_READ_TIMEOUT_MSEC`` is set too where
it has one.  ``capture`` injects another capture object (tests: one whose ``read()`` blocks).
``VirtualCamera`` renders what a camera on the (emulated) table would see at the table's current position,
from a sweep source's geometry: the object plane at the depth the user "placed" it (``set_depth``), by the
exact projection of :mod:`motionparallax.sources.projection`.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from motionparallax.sources.images import ImageError
from motionparallax.sources.projection import SweepGeometry, crop_to_aspect
from motionparallax.sources.rig.xytable import RigError


class CameraError(RigError):
    """The camera stopped delivering frames (a stalled or unplugged device)."""

    def __init__(self, source: str, why: str) -> None:
        self.command, self.reply = "grab", None
        RuntimeError.__init__(self, f"camera {source!r}: {why}")


class RigCamera:
    def __init__(
        self,
        spec: int | str,
        *,
        width: int | None = None,
        height: int | None = None,
        exposure: float | None = None,
        timeout: float = 5.0,
        capture=None,
    ) -> None:
        src = int(spec) if isinstance(spec, int) or str(spec).isdigit() else str(spec)
        self.timeout = float(timeout)
        self.stalled = False  # a read that never returned: the device is not touched again
        self.cap = cv2.VideoCapture(src) if capture is None else capture
        if not self.cap.isOpened():
            raise ImageError(
                f"camera {spec!r}: cannot be opened (a device index, a video file or a pattern like img_%03d.png)"
            )
        if width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        if height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        if exposure is not None:
            self.cap.set(cv2.CAP_PROP_EXPOSURE, float(exposure))
        read_timeout = getattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC", None)
        if read_timeout is not None:  # the backends that have one (FFmpeg streams) stop on their own too
            self.cap.set(read_timeout, self.timeout * 1000.0)
        self.settings = {
            "source": str(spec),
            "width": int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "exposure": float(self.cap.get(cv2.CAP_PROP_EXPOSURE)),
            "requested_exposure": exposure,
        }

    def _read(self):
        """``cap.read()`` in a daemon thread, waited for ``timeout`` s (a hung read cannot hold up the exit)."""
        if self.stalled:
            raise CameraError(self.settings["source"], "stalled earlier; reconnect it and run again")
        box: dict = {}

        def read() -> None:
            try:
                box["result"] = self.cap.read()
            except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
                box["error"] = e

        worker = threading.Thread(target=read, name="camera-read", daemon=True)
        worker.start()
        worker.join(self.timeout)
        if worker.is_alive():
            self.stalled = True
            raise CameraError(
                self.settings["source"],
                f"no frame within {self.timeout:g} s (a stalled or "
                "disconnected camera): check it and its cable, then run again (a capture goes on "
                "from the first missing frame)",
            )
        if "error" in box:
            raise CameraError(self.settings["source"], f"read failed ({type(box['error']).__name__}: {box['error']})")
        return box["result"]

    def grab(self) -> np.ndarray:
        """One grey uint8 frame, within ``timeout`` seconds."""
        ok, frame = self._read()
        if not ok or frame is None:
            raise ImageError(
                f"camera {self.settings['source']!r}: no frame (end of the sequence or a disconnected camera)"
            )
        grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        return np.ascontiguousarray(grey)

    def close(self) -> None:
        if not self.stalled:  # a read still blocked in the device: releasing it could block or crash too
            self.cap.release()


class VirtualCamera:
    """A camera on the table: ``grab()`` renders the scene from ``table.position()`` (mm) with the object at
    the depth last given to ``set_depth`` — the emulated counterpart of moving the object by hand.
    ``origin_mm`` is the table position of the sweep's first frame (lateral position 0 of ``geometry``)."""

    def __init__(
        self, geometry: SweepGeometry, textures: list[np.ndarray], table, *, scene: int = 0, origin_mm: float = 0.0
    ) -> None:
        self.geometry, self.table, self.origin_mm = geometry, table, float(origin_mm)
        w, h = geometry.object_size
        rng = np.random.default_rng(scene)
        self.obj = crop_to_aspect(textures[scene % len(textures)], w / h, rng)
        self.bg = textures[(scene + 1) % len(textures)]
        self.depth = None
        cam = geometry.camera
        self.settings = {"source": "virtual", "width": cam.width, "height": cam.height, "focal_px": cam.focal_px}

    def set_depth(self, depth_m: float) -> None:
        self.depth = float(depth_m)

    def grab(self) -> np.ndarray:
        from motionparallax.sources.projection import render

        if self.depth is None:
            raise RuntimeError("VirtualCamera: place the object first (set_depth)")
        planes = self.geometry.scene(self.obj, self.bg, self.depth)
        frame = render(self.geometry.camera, planes, (self.table.position() - self.origin_mm) / 1000.0)
        return (np.clip(frame, 0, 1) * 255).round().astype(np.uint8)

    def close(self) -> None:
        pass
