"""Inference on a user's own stereo pair: ``VergenceAgent.from_checkpoint(path).converge(left, right)``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from motionparallax.envs.vergence import encode_views
from motionparallax.runtime.checkpoint import CheckpointError, load_checkpoint
from motionparallax.runtime.factory import load_trained
from motionparallax.sources.images import ImageError, to_grey_float


@dataclass
class VergenceResult:
    """``vergence``: final vergence in px (for a rectified pair: the disparity ``x_left − x_right`` of
    what lies in the window); ``trace``: the vergence after each step, starting with the initial 0."""

    vergence: float
    trace: list[float]


class VergenceAgent:
    """A trained vergence agent, run greedily with no learning."""

    def __init__(self, cfg, retina, coder, agent, device="cpu") -> None:
        self.cfg, self.retina, self.coder, self.agent, self.device = cfg, retina, coder, agent, torch.device(device)
        self.actions = torch.tensor(list(cfg.agent.actions), dtype=torch.float32, device=self.device)
        self.max_vergence = float(cfg.data.max_vergence)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> VergenceAgent:
        ck = load_checkpoint(path, map_location=device)
        cfg, retina, coder, agent = load_trained(ck, device)
        if cfg.task.name != "vergence":
            raise CheckpointError(
                f"{ck.path}: checkpoint of task {cfg.task.name!r}, not a vergence agent; load it "
                "with DepthEstimator.from_checkpoint"
            )
        return cls(cfg, retina, coder, agent, device)

    @torch.no_grad()
    def converge(self, left: np.ndarray, right: np.ndarray, steps: int = 10, center=None) -> VergenceResult:
        """Run ``steps`` greedy vergence steps on two images (numpy uint8/uint16/float, grey or RGB, same size).

        ``center``: ``(x, y)`` of the windows' centre in the left image (default: the image centre).
        """
        lg, rg = to_grey_float(left, "left"), to_grey_float(right, "right")
        if lg.shape != rg.shape:
            raise ImageError(
                f"left image is {lg.shape[1]}×{lg.shape[0]} px, right is {rg.shape[1]}×{rg.shape[0]}: "
                "give a pair of the same size"
            )
        h, w = lg.shape
        s = self.retina.view_size
        cx, cy = (w / 2.0, h / 2.0) if center is None else (float(center[0]), float(center[1]))
        x0, y0 = int(round(cx - s / 2)), int(round(cy - s / 2))
        m = int(np.ceil(self.max_vergence))
        if y0 < 0 or y0 + s > h or x0 - m < 0 or x0 + s + m + 1 > w:
            raise ImageError(
                f"a {s} px window at centre ({cx:.0f}, {cy:.0f}) with ±{m} px of vergence does not fit "
                f"in a {w}×{h} px image: move center away from the border or use a larger image"
            )
        bank = torch.from_numpy(np.stack([lg, rg])).to(self.device)
        zero = torch.zeros(1, dtype=torch.long, device=self.device)
        y = torch.tensor([y0], device=self.device)
        lview = self.retina.crop(bank, zero, torch.tensor([float(x0)], device=self.device), y)
        v = 0.0
        trace = [v]
        for _ in range(steps):
            # The right window sits at x_left − v: vergence v = d brings a point of disparity d into register.
            rview = self.retina.crop(bank, zero + 1, torch.tensor([x0 - v], device=self.device), y)
            pooled, _ = encode_views(self.retina, self.coder, self.cfg.task.combine, lview, rview)
            a = self.agent.gibbs(self.agent.scaler(pooled)).argmax(-1)
            v = float(np.clip(v + self.actions[a].item(), -self.max_vergence, self.max_vergence))
            trace.append(v)
        return VergenceResult(v, trace)
