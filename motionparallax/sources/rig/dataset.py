"""Captured sweep datasets: a folder of PNG frames plus ``manifest.json``, every file written atomically.

``manifest.json``: ``{"format": "motionparallax-sweeps", "version": 1, "camera": {...settings},
"lateral_step_m": b, "frames_per_sweep": K, "sweeps": [{"depth_m": d, "frames": [{"file", "x_m", "time"},
...]}, ...]}``.  A sweep is complete when it has K frames; an interrupted capture goes on from the first
missing frame.  :class:`RecordedSweeps` serves a dataset as a parallax sweep source (``data=recorded``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from motionparallax.runtime.checkpoint import atomic_write_bytes
from motionparallax.sources.images import ImageError, read_image

FORMAT = "motionparallax-sweeps"


class SweepDataset:
    def __init__(
        self,
        folder: str | Path,
        *,
        lateral_step_m: float | None = None,
        frames_per_sweep: int | None = None,
        camera: dict | None = None,
    ) -> None:
        self.folder = Path(folder).expanduser()
        self.path = self.folder / "manifest.json"
        if self.path.is_file():
            m = json.loads(self.path.read_text())
            if m.get("format") != FORMAT:
                raise ImageError(f"{self.path}: not a motionparallax sweep manifest")
            for key, want in (("lateral_step_m", lateral_step_m), ("frames_per_sweep", frames_per_sweep)):
                if want is not None and abs(float(m[key]) - float(want)) > 1e-9:
                    raise ImageError(f"{self.path}: captured with {key}={m[key]}, not {want}: use another folder")
            self.manifest = m
        else:
            if lateral_step_m is None or frames_per_sweep is None:
                raise ImageError(f"{self.folder}: no manifest.json; not a captured dataset")
            self.manifest = {
                "format": FORMAT,
                "version": 1,
                "camera": camera or {},
                "lateral_step_m": float(lateral_step_m),
                "frames_per_sweep": int(frames_per_sweep),
                "sweeps": [],
            }

    @property
    def frames_per_sweep(self) -> int:
        return int(self.manifest["frames_per_sweep"])

    def sweep(self, depth_m: float) -> dict:
        for s in self.manifest["sweeps"]:
            if abs(s["depth_m"] - depth_m) < 1e-9:
                return s
        s = {"depth_m": float(depth_m), "frames": []}
        self.manifest["sweeps"].append(s)
        return s

    def complete(self, depth_m: float) -> bool:
        return len(self.sweep(depth_m)["frames"]) >= self.frames_per_sweep

    def add_frame(self, depth_m: float, k: int, x_m: float, frame: np.ndarray, time_s: float) -> None:
        """Write frame ``k`` of the sweep at ``depth_m`` (PNG, atomically), then the manifest (atomically)."""
        name = f"d{round(depth_m * 1000):05d}mm_k{k}.png"
        ok, png = cv2.imencode(".png", frame)
        if not ok:
            raise ImageError(f"cannot encode frame {name}")
        atomic_write_bytes(self.folder / name, lambda f: f.write(png.tobytes()))
        s = self.sweep(depth_m)
        s["frames"] = [fr for fr in s["frames"] if fr["k"] != k] + [{"k": k, "file": name, "x_m": x_m, "time": time_s}]
        s["frames"].sort(key=lambda fr: fr["k"])
        self.save()

    def save(self) -> None:
        atomic_write_bytes(self.path, lambda f: f.write(json.dumps(self.manifest, indent=2).encode()))

    def frames(self, depth_m: float) -> np.ndarray:
        s = self.sweep(depth_m)
        if len(s["frames"]) < self.frames_per_sweep:
            raise ImageError(f"{self.folder}: the sweep at {depth_m} m is incomplete; finish the capture")
        return np.stack([read_image(self.folder / fr["file"]) for fr in s["frames"]])

    def depths(self) -> list[float]:
        return sorted(s["depth_m"] for s in self.manifest["sweeps"] if len(s["frames"]) >= self.frames_per_sweep)


class RecordedSweeps:
    """A captured dataset as a sweep source: ``new_scene(depth)`` returns the recorded sweep at that depth."""

    def __init__(self, dataset: SweepDataset, geometry) -> None:
        self.dataset, self.geometry = dataset, geometry
        self._cache = {d: dataset.frames(d) for d in dataset.depths()}
        if not self._cache:
            raise ImageError(f"{dataset.folder}: no complete sweep recorded")
        shape = next(iter(self._cache.values())).shape
        cam = geometry.camera
        if shape[1:] != (cam.height, cam.width) or shape[0] != geometry.frames:
            raise ImageError(
                f"{dataset.folder}: sweeps of {shape[0]} frames of {shape[2]}×{shape[1]} px, but the task "
                f"expects {geometry.frames} of {cam.width}×{cam.height}: set task.frames and task.camera"
            )

    def new_scene(self, depth: float, rng: np.random.Generator) -> np.ndarray:
        for d, frames in self._cache.items():
            if abs(d - depth) < 1e-6:
                return frames
        raise ImageError(f"{self.dataset.folder}: no sweep recorded at {depth} m (recorded: {sorted(self._cache)})")
