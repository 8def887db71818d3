"""Capture app: ``python -m motionparallax.apps.capture out=DIR port=URL camera=0 [interactive=false] [emulate=true]``.

For each object depth (the user moves the object and confirms, or ``interactive=false`` for automation): home
the table, step through the sweep, grab a frame at each position.  Every frame and the manifest are
written atomically as they come, so an interrupted capture, run again with the same ``out``, goes on
from the first missing frame without redoing or losing any.  ``out`` is this process's while it captures
(a second capture into it is refused), checked writable, and cleared of an interrupted write's temp files;
a camera that stops delivering frames ends it after ``camera_timeout`` seconds; SIGINT/SIGTERM: one line,
exit 130/143, the table stopped.
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m motionparallax.apps.capture`: imported and run by launch, signals guarded
    from motionparallax.apps.launch import run_module

    run_module("capture")

import time

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from motionparallax.runtime.cli import CONF_DIR, run_app
from motionparallax.runtime.rundir import take_over
from motionparallax.runtime.schema import ConfigError, check_overrides
from motionparallax.sources.images import builtin_images
from motionparallax.sources.projection import Camera, SweepGeometry
from motionparallax.sources.rig import RigEmulator, RigError, XYTable
from motionparallax.sources.rig.camera import RigCamera, VirtualCamera
from motionparallax.sources.rig.dataset import SweepDataset


def capture(cfg: DictConfig, ask=input, log=print) -> SweepDataset:
    lock = take_over(cfg.out, "out", "capture")
    try:
        return _capture(cfg, ask, log)
    finally:
        lock.release()


def _confirm(ask, prompt: str) -> None:
    try:
        ask(prompt)
    except EOFError:  # no terminal (a job, a pipe): nobody can confirm
        raise ConfigError(
            "interactive=true but the input is closed: nobody can confirm the object's placement; use interactive=false"
        ) from None


def _capture(cfg: DictConfig, ask, log) -> SweepDataset:
    frames = int(cfg.steps) + 1
    step_m = float(cfg.lateral_step_mm) / 1000.0
    emulator = RigEmulator(fault=cfg.emulator.fault, fault_after=int(cfg.emulator.fault_after)) if cfg.emulate else None
    try:
        url = emulator.url if emulator else cfg.port
        if not url:
            raise RigError("open", None, "no port: give port=/dev/ttyACM0 (or a pyserial URL), or emulate=true")
        with XYTable(url, timeout=float(cfg.timeout)) as table:
            if emulator:
                v = cfg.virtual
                cam = (
                    Camera(int(v.camera.width), int(v.camera.height), float(v.camera.focal_px))
                    if v.camera.focal_px
                    else Camera.from_fov(int(v.camera.width), int(v.camera.height), float(v.camera.hfov_deg))
                )
                geom = SweepGeometry(
                    cam,
                    frames=frames,
                    baseline=step_m,
                    object_size=tuple(v.object_size),
                    background_depth=float(v.background_depth),
                )
                camera = VirtualCamera(
                    geom, builtin_images(4, 640, seed=int(cfg.seed) + 1), table, origin_mm=float(cfg.start_mm)
                )
            else:
                camera = RigCamera(
                    cfg.camera,
                    width=cfg.width,
                    height=cfg.height,
                    exposure=cfg.exposure,
                    timeout=float(cfg.camera_timeout),
                )
            data = SweepDataset(cfg.out, lateral_step_m=step_m, frames_per_sweep=frames, camera=camera.settings)
            try:
                for depth in [float(d) for d in cfg.depths]:
                    done = {fr["k"] for fr in data.sweep(depth)["frames"]}
                    if len(done) >= frames:
                        log(f"depth {depth:.2f} m: already captured")
                        continue
                    if emulator:
                        camera.set_depth(depth)
                    if cfg.interactive:
                        _confirm(ask, f"Place the object at {depth:.2f} m and press Enter ")
                    table.home()
                    for k in range(frames):
                        if k in done:
                            continue
                        x_mm = float(cfg.start_mm) + k * float(cfg.lateral_step_mm)
                        table.move(x_mm)
                        data.add_frame(depth, k, k * step_m, camera.grab(), time.time())
                    log(f"depth {depth:.2f} m: {frames} frames")
            finally:
                camera.close()
        return data
    finally:
        if emulator:
            emulator.close()


@hydra.main(config_path=CONF_DIR, config_name="capture", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_app(check_overrides, list(HydraConfig.get().overrides.task), "capture", "python -m motionparallax.apps.capture")
    data = run_app(capture, cfg)
    print(f"{data.folder}: {len(data.depths())} complete sweeps at {data.depths()} m")
