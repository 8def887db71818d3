"""Depth from a sweep of frames: ``DepthEstimator.from_checkpoint(path).estimate(frames)``.

The frames are ``K`` views of one camera moved sideways by the lateral step the checkpoint was trained
with (``task.baseline``, ``task.frames``, ``task.camera``).  The trained eye fixates through them
(:func:`motionparallax.depth.readout.track_sweeps`), and the depth head turns its reading of ``q`` into metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from motionparallax.depth.calibration import sweep_settings
from motionparallax.depth.head import DepthHead
from motionparallax.depth.readout import track_sweeps
from motionparallax.runtime.checkpoint import CheckpointError, load_checkpoint, load_state, resolve_checkpoint_path
from motionparallax.runtime.factory import build_geometry, load_trained
from motionparallax.sources.images import ImageError, to_grey_float


@dataclass
class DepthResult:
    """``depth_m``: the estimate; ``shift_px``: the eye rotation it was read from; ``pair_shifts_px``: each pair's
    reading; ``trace_px``: q before and after every action of every pair."""

    depth_m: float
    shift_px: float
    pair_shifts_px: list[float]
    trace_px: list[list[float]]


class DepthEstimator:
    """A trained parallax agent and its depth head, run greedily with no learning."""

    def __init__(self, cfg, retina, coder, agent, head: DepthHead, device="cpu") -> None:
        self.cfg, self.retina, self.coder, self.agent, self.head = cfg, retina, coder, agent, head
        self.device = torch.device(device)
        self.geometry = build_geometry(cfg.task)
        self.settings = sweep_settings(cfg, self.geometry)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> DepthEstimator:
        ck = load_checkpoint(path, map_location=device)
        cfg, retina, coder, agent = load_trained(ck, device)
        if cfg.task.name != "parallax":
            raise CheckpointError(
                f"{resolve_checkpoint_path(path)}: a {cfg.task.name!r} checkpoint has no depth head; "
                "train one with task=parallax"
            )
        if "depth_head" not in ck:
            raise CheckpointError(
                f"{resolve_checkpoint_path(path)}: parallax checkpoint without a depth head (saved before "
                "calibration finished); use the final checkpoints/last.pt of a completed run"
            )
        head = DepthHead(int(cfg.task.depth.hidden))
        load_state(head, ck["depth_head"], ck, "depth head")
        return cls(cfg, retina, coder, agent, head.to(device), device)

    @property
    def frames(self) -> int:
        return self.geometry.frames

    def default_center(self, width: int, height: int) -> tuple[float, float]:
        """Frame 0's window centre such that, tracking at the start shift, the sweep's middle frame is looked at
        in its centre (the object is assumed there)."""
        cam = self.geometry.camera
        return cam.cx + (self.frames - 1) / 2.0 * self.settings["start_shift"], cam.cy

    @torch.no_grad()
    def estimate(self, frames, center=None) -> float:
        """Depth in metres of what the eye fixates in ``frames`` (a sequence of ``K`` numpy images, grey or RGB)."""
        return self.estimate_detail(frames, center).depth_m

    @torch.no_grad()
    def estimate_detail(self, frames, center=None) -> DepthResult:
        """As :meth:`estimate`, with the readings; ``center`` = (x, y) of the window in the first frame."""
        frames = list(frames)
        if len(frames) != self.frames:
            raise ImageError(
                f"got {len(frames)} frames; this checkpoint was trained on sweeps of {self.frames} frames "
                f"{self.geometry.baseline * 100:g} cm apart: give exactly {self.frames}"
            )
        grey = [to_grey_float(f, f"frame {i}") for i, f in enumerate(frames)]
        shapes = {g.shape for g in grey}
        if len(shapes) != 1:
            raise ImageError(
                f"frames differ in size ({sorted(f'{s[1]}×{s[0]}' for s in shapes)}): give frames of one camera"
            )
        h, w = grey[0].shape
        cam = self.geometry.camera
        if (w, h) != (cam.width, cam.height):
            raise ImageError(
                f"frames are {w}×{h} px but the checkpoint's camera is {cam.width}×{cam.height} px "
                f"(f = {cam.focal_px:.1f} px): the depth head reads eye rotations of that camera only; "
                "resize the frames or train with task.camera set to your camera"
            )
        cx, cy = self.default_center(w, h) if center is None else (float(center[0]), float(center[1]))
        stack = torch.from_numpy(np.stack(grey)).unsqueeze(0).to(self.device)
        reading = track_sweeps(stack, torch.tensor([[cx, cy]]), self.retina, self.coder, self.agent, **self.settings)
        q = reading.shift.reshape(1, 1)
        depth = float(self.head(q.to(self.device)).item())
        return DepthResult(depth, float(q), reading.pair_shift[0].tolist(), reading.trace[0].tolist())
