"""Depth calibration after parallax or looming training: the depth data ``D`` (eq. 3.1) and the fitted depth head.

The trained agent runs greedily (no learning) through ``task.depth.calibration_sweeps`` fresh sweeps at
each training depth, rendered by the training sweep source; each sweep's reading ``q`` (see
:mod:`motionparallax.depth.readout`) and its true depth ``d`` make one column of ``D``.  The depth head is then
fitted on ``D`` by Levenberg–Marquardt with a 70/15/15 split (:func:`~motionparallax.depth.head.fit_depth_head`).
On the rig, live (``data=serial``), the sweeps are read depth by depth and those at one depth share one
capture (the object stays where it was put; only their windows differ), so calibrating moves the object
once and the table ``K + 1`` times (HOME, K MOVEs) per training depth.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from motionparallax.depth.head import DepthHead, fit_depth_head
from motionparallax.depth.readout import SweepReading, fixation_errors, render_sweeps, track_sweeps
from motionparallax.envs.parallax import depth_schedule
from motionparallax.runtime.factory import build_geometry, parallax_shifts


def sweep_settings(cfg, geom) -> dict:
    """The keyword arguments of :func:`track_sweeps` that a parallax or looming config implies."""
    start, max_shift = parallax_shifts(cfg.task, geom)
    return {
        "geometry": geom,
        "combine": cfg.task.combine,
        "start_shift": start,
        "max_shift": max_shift,
        "iterations": int(cfg.task.ame_iteration),
        "average_from": int(cfg.task.depth.average_from),
        "pairs": str(cfg.task.depth.pairs),
        "refine": str(cfg.task.depth.refine),  # a checkpoint from before the key: checkpoint.ADDED_KEYS fills in none
    }


@torch.no_grad()
def read_depths(
    cfg, retina, coder, agent, source, depths, rng: np.random.Generator, chunk: int = 32, evidence: bool = False
):
    """Render one fresh sweep of ``source`` per entry of ``depths`` and read it greedily; returns
    ``(depths, readings)`` (a physical source, the rig, reads them sorted by depth: the object is moved once per
    depth, not once per sweep); with ``evidence``, ``(depths, readings, evidence)``, the sweeps'
    :class:`~motionparallax.depth.sweep_confidence.SweepEvidence`."""
    from motionparallax.depth.sweep_confidence import SweepEvidence, q_range, sweep_evidence

    belief = build_geometry(cfg.task)  # the agent reads as it was built; the source renders the body as it is
    kw = sweep_settings(cfg, belief)
    min_radius = float(cfg.task.get("min_radius") or 0.0)
    parts, evs = [], []
    depths = [float(d) for d in depths]
    if getattr(source, "physical", False):
        depths.sort()
    for i in range(0, len(depths), chunk):
        part = depths[i : i + chunk]
        frames, centers = render_sweeps(source, part, retina.view_size, kw["max_shift"], rng, min_radius)
        frames = frames.to(cfg.device)
        parts.append(track_sweeps(frames, centers, retina, coder, agent, **kw))
        if evidence:
            evs.append(
                sweep_evidence(
                    frames,
                    centers,
                    parts[-1],
                    retina,
                    coder,
                    combine=kw["combine"],
                    max_shift=kw["max_shift"],
                    q_range=q_range(cfg.task, belief),
                    average_from=kw["average_from"],
                    geometry=belief,
                )
            )
    if evidence:
        return torch.tensor(depths), SweepReading.cat(parts), SweepEvidence.cat(evs)
    return torch.tensor(depths), SweepReading.cat(parts)


def calibrate_depth(cfg, retina, coder, agent, source, seed: int):
    """Collect ``D`` with the trained agent and fit a :class:`DepthHead`; returns ``(head, D, fit)`` with
    ``D`` a ``(2, n)`` tensor (row 0: q in px, row 1: depth in m) and ``fit`` a dict of the fit's errors."""
    t = cfg.task
    rng = np.random.default_rng(seed)
    depths = depth_schedule(float(t.depth_min), float(t.depth_max), float(t.depth_step)) * int(
        t.depth.calibration_sweeps
    )
    rng.shuffle(depths)
    d, reading = read_depths(cfg, retina, coder, agent, source, depths, rng)
    gen = torch.Generator().manual_seed(int(seed))
    head = DepthHead(int(t.depth.hidden), generator=gen)
    fit = fit_depth_head(
        head, reading.shift, d, max_epochs=int(t.depth.max_epochs), max_fail=int(t.depth.max_fail), generator=gen
    )
    ame = fixation_errors(reading, d, source.geometry).mean()
    return head, torch.stack([reading.shift, d]), {**asdict(fit), "calibration_fixation_ame_px": float(ame)}
