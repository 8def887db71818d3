"""Depth from a sweep of frames: ``DepthEstimator.from_checkpoint(path).estimate(frames)``.

The frames are ``K`` views of one camera moved sideways by the lateral step the checkpoint was trained
with (``task.baseline``, ``task.frames``, ``task.camera``).  The trained eye fixates through them
(:func:`motionparallax.depth.readout.track_sweeps`), and the depth head turns its reading of ``q`` into metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from motionparallax.depth.calibration import sweep_settings
from motionparallax.depth.head import DepthHead
from motionparallax.depth.readout import SweepReading, sweep_center_range, track_sweeps
from motionparallax.depth.sweep_confidence import (
    UNIQUE_MARGIN,
    confidence_bound,
    confidence_from_evidence,
    in_calibrated_range,
    q_range,
    sweep_evidence,
    sweep_threshold,
    uncoded_bound,
)
from motionparallax.envs.parallax import SWEEP_TASKS, carry, scaled_reach
from motionparallax.runtime.checkpoint import CheckpointError, load_state
from motionparallax.runtime.factory import build_geometry, load_trained_task
from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.images import ImageError, to_grey_float


@dataclass
class DepthResult:
    """``depth_m``: the estimate; ``shift_px``: the eye rotation it was read from; ``pair_shifts_px``: each pair's
    reading; ``trace_px``: q before and after every action of every pair; ``confidence``: how far to trust the
    estimate, in [0, 1] (:mod:`motionparallax.depth.sweep_confidence`; ``kept``: it reaches the checkpoint's
    threshold); ``evidence``: what the confidence was made of."""

    depth_m: float
    shift_px: float
    pair_shifts_px: list[float]
    trace_px: list[list[float]]
    confidence: float = float("nan")
    kept: bool = True
    evidence: dict = field(default_factory=dict)


MAP_CHUNK = 1024  # grid points a depth map fixates at once


@dataclass
class SweepDepthMap:
    """A sweep's depth map in its first frame's pixels: ``depth_m`` and ``confidence`` are ``(H, W)`` float32, each
    pixel its grid cell's estimate, NaN where there is none (its windows do not fit in the frames) or, in
    ``depth_m``, where the confidence is below ``threshold``.  ``points`` ``(N, 2)``: the grid points (x, y) that
    were fixated, with their ``point_depth_m`` and ``point_confidence`` (NaN: no estimate).  ``point_bounded``
    ``(N,)`` bool: where ``point_confidence`` is only an upper bound, below ``threshold`` (the map does not scan the
    plausible range of a point whose confidence cannot reach it); to cut at a lower threshold, make the map with
    that ``threshold``, not by cutting ``point_confidence``."""

    depth_m: np.ndarray
    confidence: np.ndarray
    points: np.ndarray
    point_depth_m: np.ndarray
    point_confidence: np.ndarray
    step: int
    threshold: float
    point_bounded: np.ndarray

    @property
    def bounded(self) -> np.ndarray:
        """``(H, W)`` bool: the pixels whose ``confidence`` is only an upper bound (their cell's ``point_bounded``)."""
        h, w = self.depth_m.shape
        nx, ny, s = w // self.step, h // self.step, self.step
        out = np.zeros((h, w), bool)
        out[: ny * s, : nx * s] = self.point_bounded.reshape(ny, nx).repeat(s, 0).repeat(s, 1)
        return out

    @property
    def coverage(self) -> float:
        """The fraction of pixels with a kept estimate."""
        return float(np.isfinite(self.depth_m).mean())


class DepthEstimator:
    """A trained parallax or looming agent and its depth head, run greedily with no learning."""

    def __init__(self, cfg, retina, coder, agent, head: DepthHead, device="cpu") -> None:
        self.cfg, self.retina, self.coder, self.agent, self.head = cfg, retina, coder, agent, head
        self.device = torch.device(device)
        self.geometry = build_geometry(cfg.task)
        self.settings = sweep_settings(cfg, self.geometry)
        self.refit_q_range: tuple[float, float] | None = None  # set where a self-calibration refitted the head

    @property
    def calibrated_range(self) -> tuple[float, float]:
        """The first pair's ``q`` (px) the depth head reads as the task's training depths, beyond which (plus a
        margin) a reading is not trusted: :func:`q_range` of the agent's geometry, or, once a self-calibration
        refitted the head on a changed body (:attr:`refit_q_range`), the readings that head maps into those depths
        (:func:`~motionparallax.depth.head.head_q_range`): a shorter step moves the image less, and the refitted
        head reads the smaller shifts as the same depths."""
        return self.refit_q_range if self.refit_q_range is not None else q_range(self.cfg.task, self.geometry)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> DepthEstimator:
        ck, cfg, retina, coder, agent = load_trained_task(
            path, SWEEP_TASKS, "it has no depth head: train one with task=parallax or task=looming", device
        )
        if "depth_head" not in ck:
            raise CheckpointError(
                f"{ck.path}: {cfg.task.name} checkpoint without a depth head (saved before "
                "calibration finished); use a completed run's directory"
            )
        head = DepthHead(int(cfg.task.depth.hidden))
        load_state(head, ck["depth_head"], ck, "depth head")
        return cls(cfg, retina, coder, agent, head.to(device), device)

    @property
    def frames(self) -> int:
        """The frames of a sweep this estimator reads: the task's, or as many as a self-calibration chose
        (:meth:`set_frames`)."""
        return self.geometry.frames

    def set_frames(self, frames: int) -> None:
        """Read sweeps of ``frames`` frames from now on (the step between them as before).  A self-calibration
        lengthens a sideways sweep after the base's step got shorter, to see as much parallax as before
        (:func:`~motionparallax.depth.recalibration.sweep_pairs`); the depth head reads the mean of the pairs'
        shifts, the same ``q`` whatever their number."""
        frames = int(frames)
        if frames < 2:
            raise ValueError(f"frames={frames}: a sweep needs at least 2 frames")
        if self.geometry.forward and frames != self.geometry.frames:
            raise ValueError("a forward sweep keeps its frames: more of them would carry the eye into the object")
        self.geometry = replace(self.geometry, frames=frames)
        self.settings["geometry"] = self.geometry

    @property
    def threshold(self) -> float:
        """The confidence an estimate needs to be kept (``task.depth.confidence_threshold``)."""
        return sweep_threshold(self.cfg)

    @property
    def map_threshold(self) -> float:
        """The confidence a depth map's point needs (``task.depth.map_threshold``; null: :attr:`threshold`).  A map
        point's windows may mix objects at different depths, which the sweep of one object never does, so its
        threshold is chosen on validation maps of its own (docs/sweep_maps.md)."""
        value = self.cfg.task.depth.get("map_threshold")
        return self.threshold if value is None else float(value)

    def _evidence(self, stack, centers, reading, sweep=None, scan_where=None, joint_floor=None):
        """:func:`sweep_evidence` of ``reading`` with this checkpoint's settings."""
        s = self.settings
        return sweep_evidence(
            stack,
            centers,
            reading,
            self.retina,
            self.coder,
            combine=s["combine"],
            max_shift=s["max_shift"],
            q_range=self.calibrated_range,
            average_from=s["average_from"],
            sweep=sweep,
            geometry=self.geometry,
            scan_where=scan_where,
            joint_floor=joint_floor,
        )

    def _evidence_and_confidence(self, stack, centers, reading, sweep=None):
        ev = self._evidence(stack, centers, reading, sweep)
        depth = self.head(reading.shift.reshape(-1, 1).to(self.device)).reshape(-1).cpu()
        conf = confidence_from_evidence(ev, depth, self.geometry, reading.clamped)
        return depth, conf, ev

    def _stack(self, frames) -> torch.Tensor:
        """``frames`` checked against the checkpoint's sweep → ``(1, K, H, W)`` grey float32."""
        frames = list(frames)
        if len(frames) != self.frames:
            raise ImageError(
                f"got {len(frames)} frames; this checkpoint reads sweeps of {self.frames} frames "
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
        return torch.from_numpy(np.stack(grey)).unsqueeze(0).to(self.device)

    def default_center(self, width: int, height: int) -> tuple[float, float]:
        """Frame 0's window centre such that, tracking at the start shift, the sweep's middle frame is looked at
        in its centre (the object is assumed there); forward (looming), right of the focus of expansion, in the
        middle of the positions from which a sweep of the nearest training depth keeps its windows in the frames."""
        cam = self.geometry.camera
        if self.geometry.forward:
            (ul, uh), (vl, vh) = sweep_center_range(
                self.geometry,
                float(self.cfg.task.depth_min),
                self.retina.view_size,
                self.settings["max_shift"],
                float(self.cfg.task.get("min_radius") or 0.0),
            )
            return float((ul + uh) // 2), float((vl + vh) // 2)
        return cam.cx + (self.frames - 1) / 2.0 * self.settings["start_shift"], cam.cy

    @torch.no_grad()
    def estimate(self, frames, center=None) -> float:
        """Depth in metres of what the eye fixates in ``frames`` (a sequence of ``K`` numpy images, grey or RGB)."""
        return self.estimate_detail(frames, center).depth_m

    @torch.no_grad()
    def estimate_detail(self, frames, center=None) -> DepthResult:
        """As :meth:`estimate`, with the readings and the confidence; ``center`` = (x, y) of the window in the
        first frame."""
        stack = self._stack(frames)
        h, w = stack.shape[-2:]
        cx, cy = self.default_center(w, h) if center is None else (float(center[0]), float(center[1]))
        centers = torch.tensor([[cx, cy]])
        reading = track_sweeps(stack, centers, self.retina, self.coder, self.agent, **self.settings)
        depth, conf, ev = self._evidence_and_confidence(stack, centers, reading)
        c = float(conf[0])
        return DepthResult(
            float(depth[0]),
            float(reading.shift[0]),
            reading.pair_shift[0].tolist(),
            reading.trace[0].tolist(),
            c,
            c >= self.threshold,
            ev.as_dict(0),
        )

    def grid_points(self, width: int, height: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        """The grid of :meth:`depth_map`: cell centres every ``step`` px, ``(N, 2)`` (x, y), and whether each one's
        windows can fit in the frames at all (``(N,)`` bool)."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
            raise ConfigError(f"step={step!r}: the grid spacing must be a whole number of px ≥ 1")
        if step > min(width, height):
            raise ConfigError(
                f"step={step} px is larger than the {width}×{height} px frames: the grid would be empty; "
                f"use a step ≤ {min(width, height)}"
            )
        half = self.retina.view_size // 2
        xs = np.arange(width // step) * step + (step - 1) / 2.0
        ys = np.arange(height // step) * step + (step - 1) / 2.0
        gx, gy = np.meshgrid(xs, ys)
        pts = np.stack([gx.ravel(), gy.ravel()], 1)
        if self.geometry.forward:  # the windows, scaled about the focus, stay in the frames for the whole sweep
            g, d = self.geometry, float(self.cfg.task.depth_min)
            (ax, ay), (rx, ry) = g.focus, scaled_reach(g, self.retina.view_size, self.settings["max_shift"])
            grow = d / (d - (self.frames - 2) * g.baseline)  # to the last pair's first frame, at the nearest depth
            fits = (np.abs(pts[:, 0] - ax) * grow <= rx) & (np.abs(pts[:, 1] - ay) * grow <= ry)
            return pts, fits
        y0 = np.round(pts[:, 1]) - half
        fits = (
            (y0 >= 0)
            & (y0 + self.retina.view_size <= height)
            & (pts[:, 0] >= half + self.settings["max_shift"])
            & (pts[:, 0] <= width - half - 1)
        )
        return pts, fits

    @torch.no_grad()
    def depth_map(self, frames, step: int = 16, threshold: float | None = None) -> SweepDepthMap:
        """Depth of every ``step``-th point of the first frame: the eye fixates all the grid's points through the
        sweep at once (one batched :func:`track_sweeps` over points sharing the frames; the readings are not
        refined), each reading gets its confidence (below ``threshold`` possibly only an upper bound:
        :attr:`SweepDepthMap.point_bounded`), and every pixel takes its cell's estimate (NaN: no estimate, or one
        below ``threshold``, default :attr:`map_threshold`).  Points whose windows cannot stay in the frames
        through the sweep (the left part of the first frame, which the sweep's later frames no longer see, and a
        window's half at the top and bottom) have no estimate."""
        stack = self._stack(frames)
        h, w = stack.shape[-2:]
        pts, fits = self.grid_points(w, h, step)
        if not fits.any():
            raise ConfigError(
                f"step={step}: no grid point of the {w}×{h} px frames leaves room for the "
                f"{self.retina.view_size} px windows through the sweep; use a smaller step"
            )
        thr = self.map_threshold if threshold is None else float(threshold)
        sel = np.flatnonzero(fits)
        centers = torch.from_numpy(pts[sel]).float()
        sweep = torch.zeros(len(sel), dtype=torch.long)
        # A map reads where the eye stopped (no task.depth.refine): a window that mixes two depths has an error
        # minimum for each, and moving the reading onto the nearer one made such points confident — on validation
        # maps 4–10 % of the kept points off by > 10 cm, against 0.2 % unrefined (docs/sweep_maps.md).
        settings = self.settings | {"refine": "none"}
        # A chunk of points at a time: a fixation keeps its first views' coding (~0.3 MB a point) for its actions.
        reading = SweepReading.cat(
            [
                track_sweeps(stack, c, self.retina, self.coder, self.agent, sweep=w, **settings)
                for c, w in zip(centers.split(MAP_CHUNK), sweep.split(MAP_CHUNK), strict=True)
            ]
        )
        depth = self.head(reading.shift.reshape(-1, 1).to(self.device)).reshape(-1).cpu()
        conf, bounded = self._map_confidence(stack, centers, reading, sweep, depth, thr)
        point_depth = np.full(len(pts), np.nan, np.float32)
        point_conf = np.full(len(pts), np.nan, np.float32)
        point_bounded = np.zeros(len(pts), bool)
        ok = ~reading.clamped.numpy()
        point_depth[sel[ok]] = depth.numpy()[ok]
        point_conf[sel[ok]] = conf.numpy()[ok]
        point_bounded[sel[ok]] = bounded.numpy()[ok]
        nx, ny = w // step, h // step
        cell_depth = np.where(point_conf >= thr, point_depth, np.nan).reshape(ny, nx)
        cell_conf = point_conf.reshape(ny, nx)
        depth_map = np.full((h, w), np.nan, np.float32)
        conf_map = np.full((h, w), np.nan, np.float32)
        up = np.ones((step, step), np.float32)
        depth_map[: ny * step, : nx * step] = np.kron(cell_depth, up)
        conf_map[: ny * step, : nx * step] = np.kron(cell_conf, up)
        return SweepDepthMap(
            depth_map, conf_map, pts.astype(np.float32), point_depth, point_conf, int(step), thr, point_bounded
        )

    def _map_confidence(self, stack, centers, reading, sweep, depth, threshold: float):
        """A map's confidences ``(B,)`` and where each is only an upper bound ``(B,)`` bool.  Most of a map's cost
        after the fixations is this evidence (the coder's error at 9 offsets and over the plausible range, a pair of
        a point), so it codes only what can change a decision, each step on the points the one before left:

        1. points the confidence gates to 0 (windows moved to stay in the frames, a reading outside the
           calibrated range) are not coded at all;
        2. the 9 offsets only where the bound from the reading alone (:func:`uncoded_bound`) reaches
           ``threshold``;
        3. the plausible range only where the confidence without its uniqueness (:func:`confidence_bound`) does,
           and there only as far as the uniqueness can still fall below 1 (``joint_floor``).

        Where a step stops, its bound, below the threshold, stands in for the confidence.  The confidences that
        reach the threshold are those of :func:`confidence_from_evidence` on the whole evidence."""
        conf = torch.zeros(len(depth))
        bounded = torch.zeros(len(depth), dtype=torch.bool)
        qr = self.calibrated_range
        avg = self.settings["average_from"]
        live = ~reading.clamped.cpu() & in_calibrated_range(reading.shift.cpu(), qr)
        loose = uncoded_bound(reading, depth, self.geometry, qr, avg, reading.clamped)
        conf[live], bounded[live] = loose[live], True
        probe = (live & (loose >= threshold)).nonzero().reshape(-1)
        if len(probe) == 0:
            return conf, bounded
        sub, sub_depth = reading.select(probe), depth[probe]

        def reaches(ev):  # a function of the evidence the scan does not change: the same before and after it
            return confidence_bound(ev, sub_depth, self.geometry) >= threshold

        ev = self._evidence(
            stack,
            centers[probe],
            sub,
            sweep[probe],
            scan_where=lambda e: reaches(e).to(e.vertex_px.device),
            joint_floor=1.0 - UNIQUE_MARGIN,
        )
        mask = reaches(ev)
        exact = confidence_from_evidence(ev, sub_depth, self.geometry)
        conf[probe] = torch.where(mask, exact, confidence_bound(ev, sub_depth, self.geometry))
        bounded[probe] = ~mask
        return conf, bounded


def sweep_depth_map(estimator: DepthEstimator, frames, step: int = 16, threshold: float | None = None):
    """:meth:`DepthEstimator.depth_map` as a function (for the ``mp-depthmap`` app)."""
    return estimator.depth_map(frames, step=step, threshold=threshold)


def single_object_points(truth: np.ndarray, points: np.ndarray, geom, view: int) -> tuple[np.ndarray, np.ndarray]:
    """For a sweep's per-pixel ground truth ``truth`` ``(K, H, W)`` (m) and grid ``points`` ``(N, 2)`` of its
    first frame: each point's true depth ``(N,)`` and whether its windows see one object only ``(N,)`` bool — the
    ``view`` px window centred on the point in frame 0 and, tracked at the point's true image motion ``f·b/Z``, in
    every later frame holds that one depth and lies inside the frame."""
    k, h, w = truth.shape
    half = view // 2
    z = np.full(len(points), np.nan, np.float32)
    single = np.zeros(len(points), bool)
    for i, (x, y) in enumerate(points):
        xi, yi = int(round(x)), int(round(y))
        if not (0 <= xi < w and 0 <= yi < h):
            continue
        z[i] = truth[0, yi, xi]
        if not np.isfinite(z[i]):
            continue
        cx, cy, ok = float(x), float(yi), True
        for t in range(k):
            c, r = int(round(cx)), int(round(cy))
            # truth[t] holds distances from the camera of frame t: forward, z − t·b
            zt = z[i] - geom.cam_z(t)
            ok = (
                r - half >= 0
                and r + half <= h
                and c - half >= 0
                and c + half <= w
                and bool(np.isclose(truth[t, r - half : r + half, c - half : c + half], zt, atol=1e-5).all())
            )
            if not ok:
                break
            cx, cy = carry(geom, cx, cy, float(geom.target(float(z[i]), t)))
        single[i] = ok
    return z, single


def score_depth_map(dmap: SweepDepthMap, truth: np.ndarray, geom, view: int, objects_only: float | None = None) -> dict:
    """How a :class:`SweepDepthMap` compares with its sweep's per-pixel ground truth, per grid point (each stands
    for its cell's pixels): over the points nearer than ``objects_only`` m (the boards, not the wall; ``None``: all)
    whose windows see one object — ``n_single``, ``coverage`` (the kept fraction), ``mae_m``, ``max_abs_m`` — and
    over every kept point, ``n_kept``, ``gross_fraction`` (off by > 10 cm) and ``mixed_kept_fraction`` (kept
    points whose windows mix depths)."""
    z, single = single_object_points(truth, dmap.points, geom, view)
    on = np.isfinite(z) if objects_only is None else np.isfinite(z) & (z < objects_only)
    kept = np.isfinite(dmap.point_depth_m) & (dmap.point_confidence >= dmap.threshold)
    err = np.abs(dmap.point_depth_m - z)
    s = on & single
    sk = s & kept
    nan = float("nan")
    return {
        "n_single": int(s.sum()),
        "coverage": float(sk.sum() / max(1, s.sum())),
        "mae_m": float(err[sk].mean()) if sk.any() else nan,
        "max_abs_m": float(err[sk].max()) if sk.any() else nan,
        "n_kept": int(kept.sum()),
        "gross_fraction": float((err[kept] > 0.1).mean()) if kept.any() else nan,
        "mixed_kept_fraction": float((kept & ~single).sum() / max(1, kept.sum())),
        "n_mixed": int((on & ~single).sum()),
        "mixed_coverage": float((kept & on & ~single).sum() / max(1, (on & ~single).sum())),
    }
