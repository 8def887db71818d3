"""Online training on the rig (``data=serial``): the XY table sweeps the camera while the agent learns.

:class:`SerialSweeps` is a parallax sweep source, like :class:`~motionparallax.sources.rig.dataset.RecordedSweeps`,
whose ``new_scene(depth, rng)`` captures the sweep live: the object is placed at ``depth`` (the user is
asked, or the emulator's virtual camera is told), the table homes (before every sweep, or once), moves
the camera to the ``K`` lateral positions ``start_mm + k·b`` and a frame is grabbed at each stop.  The
schedule of section 3.3.1 dwells on one depth for ``pairs_per_depth`` pairs, so the sweep is kept for
as long as the schedule stays at that depth: a depth change costs one HOME and ``K`` MOVEs, anything
else no motion at all.  :func:`open_serial_source` opens the table (a device, a pyserial URL or the
g++-compiled :class:`~motionparallax.sources.rig.RigEmulator`) and the camera (a :class:`RigCamera` or a
:class:`VirtualCamera` riding the emulated table); closing the source stops the table and closes the
port, the camera and the emulator, whatever happened before.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack

import numpy as np

from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.images import ImageError, builtin_images, to_grey_float
from motionparallax.sources.projection import SweepGeometry
from motionparallax.sources.rig.camera import RigCamera, VirtualCamera
from motionparallax.sources.rig.emulator import RigEmulator
from motionparallax.sources.rig.xytable import RigError, XYTable

HOME_WHEN = ("sweep", "start")


class SerialSweeps:
    """The rig as a live sweep source: ``new_scene(depth, rng) -> (K, H, W)`` float32 frames in [0, 1].

    Args:
        table: an open :class:`XYTable`.
        camera: a :class:`RigCamera` or a :class:`VirtualCamera` on ``table`` (``grab()``: a grey uint8 frame).
        geometry: the task's :class:`SweepGeometry`: ``K = frames`` stops ``b = baseline`` metres apart, and the
            camera whose ``H × W`` px the frames must have.

    Keyword Args:
        start_mm: table position of the sweep's first frame (frame ``k`` is taken at ``start_mm + 1000·k·b``).
        home: ``"sweep"``: home before every sweep (re-zeroes against lost steps); ``"start"``: once, before the first.
        settle_s: seconds to wait after each move before grabbing.
        discard_frames: frames read and dropped after each move (a webcam buffers frames from before it).
        interactive: ask (``ask``) the user to place the object at each new depth; a virtual camera is placed
            with ``set_depth`` instead, without asking.
        ask: the prompt function (``input``).
        emulator: the :class:`RigEmulator` serving ``table``, or None (for its reply count in :meth:`stats`).
        closer: an ``ExitStack`` holding the table, camera and emulator; :meth:`close` closes it.
    """

    physical = True  # one object, moved by hand: calibration and evaluation read their sweeps depth by depth

    def __init__(
        self,
        table: XYTable,
        camera,
        geometry: SweepGeometry,
        *,
        start_mm: float = 10.0,
        home: str = "sweep",
        settle_s: float = 0.0,
        discard_frames: int = 0,
        interactive: bool = True,
        ask: Callable[[str], str] = input,
        emulator: RigEmulator | None = None,
        closer: ExitStack | None = None,
    ) -> None:
        if home not in HOME_WHEN:
            raise ConfigError(f"data.home={home!r}: choose one of {HOME_WHEN}")
        self.table, self.camera, self.geometry, self.emulator = table, camera, geometry, emulator
        self.step_mm = 1000.0 * geometry.baseline
        self.start_mm, self.home = float(start_mm), home
        self.settle_s, self.discard_frames = float(settle_s), int(discard_frames)
        self.interactive, self.ask = bool(interactive), ask
        self._closer = closer or ExitStack()
        end = self.start_mm + (geometry.frames - 1) * self.step_mm
        if end > table.travel_mm + 1e-9:
            raise ConfigError(
                f"data.start_mm={self.start_mm:g} + (task.frames−1)·task.baseline = {end:g} mm lies beyond "
                f"the table's travel of {table.travel_mm:g} mm: lower data.start_mm or the sweep"
            )
        self._homed = False
        self._depth: float | None = None
        self._sweep: np.ndarray | None = None
        self.positions_mm: list[float] = []  # every position the table reported reaching, in order
        self.counts = {"sweeps": 0, "cache_hits": 0, "homes": 0, "moves": 0, "frames": 0}
        self.capture_s = 0.0

    # --- the sweep source -----------------------------------------------------------------------
    def new_scene(self, depth: float, rng: np.random.Generator | None = None) -> np.ndarray:
        """The sweep at ``depth``: the cached one while the depth stays the same, else a fresh capture."""
        depth = float(depth)
        if self._sweep is not None and abs(self._depth - depth) < 1e-9:
            self.counts["cache_hits"] += 1
            return self._sweep
        self._sweep = None  # the object moves: the old sweep no longer shows the scene
        self._place(depth)
        self._depth, self._sweep = depth, self.capture()
        return self._sweep

    def _place(self, depth: float) -> None:
        if isinstance(self.camera, VirtualCamera):
            self.camera.set_depth(depth)
        elif self.interactive:
            try:
                self.ask(f"Place the object at {depth:.2f} m and press Enter ")
            except EOFError:
                raise ConfigError(
                    f"the object is to be placed at {depth:.2f} m but stdin is closed: run in a terminal, "
                    "or with data.interactive=false when something else places it"
                ) from None

    def capture(self) -> np.ndarray:
        """Home (as configured), step through the sweep's ``K`` stops, grab a frame at each: ``(K, H, W)`` float32."""
        t0 = time.perf_counter()
        if self.home == "sweep" or not self._homed:
            self.table.home()
            self._homed = True
            self.counts["homes"] += 1
        cam = self.geometry.camera
        frames = []
        for k in range(self.geometry.frames):
            want = self.start_mm + k * self.step_mm
            got = self.table.move(want)
            self.positions_mm.append(got)
            self.counts["moves"] += 1
            if abs(got - want) > 1.0 / self.table.steps_per_mm + 1e-3:
                raise RigError(f"MOVE {want:.3f}", f"OK MOVE {got:.3f}", f"the table stopped at {got:.3f} mm")
            if self.settle_s:
                time.sleep(self.settle_s)
            for _ in range(self.discard_frames):
                self.camera.grab()
            frame = to_grey_float(self.camera.grab(), "camera frame")
            if frame.shape != (cam.height, cam.width):
                raise ImageError(
                    f"camera {self.camera.settings['source']!r}: frames of {frame.shape[1]}×{frame.shape[0]} px, "
                    f"but task.camera is {cam.width}×{cam.height}: set task.camera (and data.width/height)"
                )
            frames.append(frame)
            self.counts["frames"] += 1
        self.counts["sweeps"] += 1
        self.capture_s += time.perf_counter() - t0
        return np.stack(frames)

    # --- bookkeeping ------------------------------------------------------------------------------
    def stats(self) -> dict:
        """What the rig did so far: sweeps captured, cache hits, HOMEs, MOVEs, frames, seconds spent capturing,
        the distinct positions reached (mm) and, on the emulator, how many replies it sent."""
        out = {
            **self.counts,
            "capture_s": self.capture_s,
            "positions_mm": sorted({round(p, 3) for p in self.positions_mm}),
        }
        if self.emulator is not None:
            out["emulator_replies"] = self.emulator.commands
        return out

    def close(self) -> None:
        """Stop the table and close the port, the camera and the emulator (idempotent)."""
        self._closer.close()

    def __enter__(self) -> SerialSweeps:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_serial_source(cfg, geometry: SweepGeometry, ask: Callable[[str], str] = input) -> SerialSweeps:
    """The live sweep source of a ``data=serial`` config: the table at ``data.url`` (or the emulator with
    ``data.emulate=true``) and the camera ``data.camera`` (or the virtual one)."""
    d = cfg.data
    with ExitStack() as stack:
        emulator = None
        if d.emulate:
            e = d.emulator
            emulator = stack.enter_context(
                RigEmulator(
                    fault=e.fault,
                    fault_after=int(e.fault_after),
                    limit_mm=float(e.limit_mm),
                    time_scale=float(e.time_scale),
                )
            )
        url = emulator.url if emulator else d.url
        if not url:
            raise ConfigError(
                "data.url is missing: give data.url=/dev/ttyACM0 (or a pyserial URL such as "
                "socket://host:port), or data.emulate=true for the emulator"
            )
        table = stack.enter_context(
            XYTable(str(url), baudrate=int(d.baudrate), timeout=float(d.timeout), retries=int(d.retries))
        )
        if emulator:
            textures = builtin_images(2, int(cfg.task.builtin_size), seed=int(d.emulator.textures_seed))
            camera = VirtualCamera(geometry, textures, table, origin_mm=float(d.start_mm))
        else:
            camera = RigCamera(
                d.camera,
                width=d.width,
                height=d.height,
                exposure=d.exposure,
                timeout=float(d.get("camera_timeout", 5.0)),
            )
        stack.callback(camera.close)
        source = SerialSweeps(
            table,
            camera,
            geometry,
            start_mm=float(d.start_mm),
            home=str(d.home),
            settle_s=float(d.settle_s),
            discard_frames=int(d.discard_frames),
            interactive=bool(d.interactive),
            ask=ask,
            emulator=emulator,
            closer=stack.pop_all(),
        )
    return source
