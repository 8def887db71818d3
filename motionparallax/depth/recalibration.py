"""Self-calibration without ground truth: after the body changes, the cues that stay valid teach the others.

No depth is ever read here.  What the head knows is its own motion: the forward sweep it makes for looming carries
it ``travel = (K − 1)·forward_step`` metres nearer every scene, so any cue's depth of a scene seen from the sweep's
start and from its end must differ by exactly ``travel``.  A cue whose depth head no longer fits the body reads a
changed depth scale (``f·b`` changed under it) and fails that test: its **motion gain**, the median over scenes of
``(d_start − d_end) / travel`` — over the nearer and the farther half of the scenes separately, since a stale head
read beyond its fitted range saturates and its two halves can average out to 1 — leaves 1.  This tells the valid
cues from the stale ones even where two stale cues agree with each other against the one valid cue (a new lens
scales stereo and parallax alike; only looming keeps its scale) — agreement alone would then trust the wrong two.

One round (:meth:`Recalibrator.round`) on unlabelled scenes, each looked at from both ends of the forward travel:

1. every cue reads every look (its depth, its confidence, its raw eye reading: vergence or sweep shift);
2. the eyes' resting points move to the middle of what they now settle on (the stereo start, the sweeps' start
   shift), so a changed disparity range stays within their reach;
3. each cue's motion gain; the cues within ``tolerance`` of 1 are valid;
4. the reference depth of a look is the fusion of the valid cues only (none where all of them reject it);
5. each invalid cue's depth head is refitted in its own form on its own readings against the reference
   (:func:`~motionparallax.depth.head.fit_head`: the chapter-3 network by Levenberg–Marquardt, an
   :class:`~motionparallax.depth.head.InverseDepthHead` by least squares) — on the looks of every round since the
   change — and so is its variance model in the fusion; a refitted sweep's confidence then trusts the readings
   its new head maps into the training depths (:attr:`~motionparallax.depth.estimator.DepthEstimator.refit_q_range`),
   not those the agent's old geometry predicts;
6. a refitted sideways sweep whose new head reads the training depths from a narrower span of shifts (a shorter
   step, a wider lens) is lengthened by as many pairs (:func:`sweep_pairs`), so that it sees as much parallax as
   before: depth precision is set by the whole sweep's image motion, and the base can take more steps.

Before all this, where the round is given the scenes' stereo pairs, the eyes' sharpness is compared
(:func:`match_eyes`): an eye whose images carry much less fine structure than the other's (one eye blurred) has the
other eye blurred to match it before the stereo cue reads them.

Where no cue passes, nothing is refitted and the round says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from motionparallax.depth.fusion import _features, fit_cue_variance, fit_rejected_variance, rejected, set_variance
from motionparallax.depth.head import fit_head, head_q_range, input_dtype
from motionparallax.depth.sweep_confidence import q_range
from motionparallax.sources.perturb import gaussian_blur

MIN_CONFIDENCE = 0.0  # a look counts towards a cue's motion gain where the cue's confidence exceeds this at both ends
# (0: wherever the cue does not reject its own reading; the stereo confidences are small numbers, ~0.01–0.05)
MIN_LOOKS = 8  # fewer confident looks than this: the cue's gain is unknown (NaN), and it is not trusted
MAX_LENGTHEN = 2.0  # a sweep is lengthened to at most this many times the pairs it was trained with
MATCH_BELOW = 0.8  # the eyes are matched where the duller one keeps less than this share of the other's detail


@dataclass
class RoundReport:
    """One round's outcome: each cue's motion gain and confident looks, which cues taught (``valid``) and which were
    refitted, the eyes' new resting points, the refitted heads' fit errors against the reference (m), and how many
    of the round's looks had a reference (``references``: some teacher confident of it), and the readings each
    refitted sweep's head now maps into its training depths (``q_ranges``, px: its confidence's range gate; ``None``
    where none of its fitted readings does, and the gate stays as it was), and the frames of each sideways sweep
    that is read longer than it was trained (``frames``; :func:`sweep_pairs`)."""

    gains: dict[str, float]
    looks: dict[str, int]
    valid: list[str]
    refit: list[str]
    starts: dict[str, float] = field(default_factory=dict)
    refit_mae_m: dict[str, float] = field(default_factory=dict)
    references: int = 0
    q_ranges: dict[str, tuple[float, float] | None] = field(default_factory=dict)
    frames: dict[str, int] = field(default_factory=dict)
    eye_match: dict | None = None

    def as_dict(self) -> dict:
        return {
            "gains": self.gains,
            "looks": self.looks,
            "valid": self.valid,
            "refit": self.refit,
            "starts": self.starts,
            "refit_mae_m": self.refit_mae_m,
            "references": self.references,
            "q_ranges": {c: None if r is None else list(r) for c, r in self.q_ranges.items()},
            "frames": self.frames,
            "eye_match": self.eye_match,
        }


def raw_reading(readings: dict, cue: str) -> torch.Tensor:
    """A cue's eye reading, what its depth head reads: the stereo vergence (px), a sweep's shift (px)."""
    if cue == "stereo":
        return readings["stereo_vergence"][0].double()
    return readings[f"{cue}_reading"].shift.double()


def motion_gains(start: dict, end: dict, cues, travel: float) -> tuple[dict[str, float], dict[str, int]]:
    """Each cue's motion gain: the median ``(d_start − d_end) / travel`` over the looks it is confident of at both
    ends, taken separately over the nearer and the farther half of them (by the cue's own start reading) and
    reported as the half farther from 1.  A head read beyond the range it was fitted on saturates: its far half
    then barely moves while its near half moves too much, and the two can average out to 1."""
    gains, looks = {}, {}
    for c in cues:
        (d0, k0), (d1, k1) = start[c], end[c]
        ok = (k0 > MIN_CONFIDENCE) & (k1 > MIN_CONFIDENCE) & torch.isfinite(d0) & torch.isfinite(d1)
        looks[c] = int(ok.sum())
        if looks[c] < MIN_LOOKS:
            gains[c] = float("nan")
            continue
        g = (d0 - d1)[ok] / travel
        order = torch.argsort(d0[ok])
        half = order.numel() // 2
        near, far = float(g[order[:half]].median()), float(g[order[half:]].median())
        gains[c] = near if abs(near - 1.0) >= abs(far - 1.0) else far
    return gains, looks


def resting_point(values: torch.Tensor) -> float:
    """The middle of the 5th to 95th percentile of where an eye settled: its new start."""
    v = values[torch.isfinite(values)].double()
    lo, hi = torch.quantile(v, 0.05), torch.quantile(v, 0.95)
    return float(0.5 * (lo + hi))


def settle_starts(est, start: dict, end: dict, min_move: float = 2.0) -> dict[str, float]:
    """Move each eye's start to the middle of its settled readings where that is ``min_move`` px or more away."""
    moved = {}
    for c in est.cues:
        both = torch.cat([raw_reading(start, c), raw_reading(end, c)])
        if both.numel() < MIN_LOOKS:
            continue
        new = resting_point(both)
        if c == "stereo":
            if abs(new - est.stereo.start) >= min_move:
                est.stereo.start = new
                moved[c] = new
        else:
            s = est.sweeps[c].settings
            new = float(np.clip(new, 0.0, s["max_shift"]))
            if abs(new - s["start_shift"]) >= min_move:
                s["start_shift"] = new
                moved[c] = new
    return moved


@dataclass(frozen=True)
class EyeMatch:
    """The eyes' sharpness compared: ``ratio``, the duller eye's fine structure (mean squared gradient) over the
    sharper one's; ``eye``, the sharper eye, to be blurred by ``sigma`` px to match (``None``: the eyes match)."""

    eye: str | None
    sigma: float
    ratio: float

    def as_dict(self) -> dict:
        return {"eye": self.eye, "sigma": self.sigma, "ratio": self.ratio}


def detail(images: np.ndarray) -> float:
    """The mean squared difference of neighbouring pixels of ``(N, H, W)`` images, both ways: their fine structure."""
    img = np.asarray(images, dtype=np.float64)
    return float(np.square(np.diff(img, axis=-1)).mean() + np.square(np.diff(img, axis=-2)).mean())


def match_eyes(lefts: np.ndarray, rights: np.ndarray, below: float = MATCH_BELOW, max_sigma: float = 8.0) -> EyeMatch:
    """Compare the eyes on ``(N, H, W)`` stereo pairs of the same scenes and find the Gaussian blur of the sharper
    eye that leaves it as much fine structure as the duller one (:func:`detail`, by bisection: it falls as the blur
    grows); where the duller keeps ``below`` of the sharper's or more, the eyes match (``eye=None``).

    Both eyes see the same scenes a few px apart, so their detail differs by the content at the frames' edges
    only: on 60 scenes of seed 0's integrated run the unchanged eyes keep 0.99 of each other's, and so do the eyes
    after ``misalign 1`` (docs/selfcal.md, session 25).  A right eye blurred by σ = 1 or 2 px keeps 0.55 or 0.28,
    and the blur found is 1.01 or 2.01 px.  Read through matched eyes after ``blur 2``, the stereo cue's error on
    the boards it accepts came to 1.36× / 1.05× / 1.33× its level before the change (seeds 0–2), against 1.60× /
    1.54× / 1.65× unmatched.  The match is the reading's: the stereo cue's own training goes on with the eyes as the
    body gives them (learning on the matched eyes too did worse on the validation photographs; docs/selfcal.md)."""
    d_left, d_right = detail(lefts), detail(rights)
    sharp, eye, dull = (lefts, "left", d_right) if d_left >= d_right else (rights, "right", d_left)
    top = max(d_left, d_right)
    ratio = dull / top if top > 0 else 1.0
    if ratio >= below:
        return EyeMatch(None, 0.0, ratio)
    lo, hi = 0.0, float(max_sigma)
    for _ in range(24):  # to max_sigma / 2²⁴ px
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if detail(gaussian_blur(sharp, mid)) > dull else (lo, mid)
    return EyeMatch(eye, 0.5 * (lo + hi), ratio)


def sweep_pairs(trained_pairs: int, trained_span: tuple[float, float], span: tuple[float, float]) -> int:
    """How many pairs a sideways sweep takes so that its image motion over the training depths is what it was:
    ``trained_pairs`` times the ratio of the spans of shifts (px) its head was trained on (``trained_span``) and
    now reads them from (``span``), rounded; never fewer than it was trained with (a longer step already sees more)
    and at most :data:`MAX_LENGTHEN` times as many.

    A shift reading is as precise in px whatever the step (the coder sees the same windows), so a step ``k`` times
    as long gives a depth error ``1/k`` times as large: after ``lateral_step 0.07`` the parallax student erred 1.65× /
    1.15× / 1.79× its level before the change on its accepted boards (seeds 0–2, docs/selfcal.md, session 24), and
    1.28× / 0.88× / 1.53× on a sweep of 6 pairs instead of 4 (session 25).  The head reads the pairs' mean shift, the
    same ``q`` for any number of pairs, so its fit stays valid."""
    old = float(trained_span[1]) - float(trained_span[0])
    new = float(span[1]) - float(span[0])
    if not (old > 0 and new > 0):
        return int(trained_pairs)
    pairs = round(trained_pairs * old / new)
    return int(min(max(pairs, trained_pairs), math.floor(MAX_LENGTHEN * trained_pairs)))


def cue_head(est, cue: str):
    return est.stereo_head if cue == "stereo" else est.sweeps[cue].head


@torch.no_grad()
def reference_depth(est, readings: dict, valid: list[str]) -> torch.Tensor:
    """The fusion of the ``valid`` cues only, ``(N,)``: NaN where none of them is confident (each rejects its reading,
    or none reads).  The other cues' readings are left out as missing: before session 22 they entered with confidence
    0, so that where every valid cue rejected, the fusion blended the invalid cues' readings into the reference."""
    depth, conf = est.table(readings)
    keep = torch.tensor([c in valid for c in est.cues], device=depth.device).unsqueeze(0)
    depth = torch.where(keep, depth, torch.full_like(depth, float("nan")))
    fused = est.fusion(depth, conf, prior=False)  # the teachers' evidence, not pulled toward the prior's mean
    confident = (keep & torch.isfinite(depth) & ~rejected(conf)).any(-1)
    return torch.where(confident, fused.depth_m, torch.full_like(fused.depth_m, float("nan")))


class Recalibrator:
    """Rounds of recalibration after one change of the body (see the module's docstring).

    A cue that fails the motion test becomes a **student**: from then on its head is refitted every round on all
    the looks gathered since the change (its reading then, against the reference then), so the reference's
    scene-to-scene noise averages out as the data grow; the **teachers** are the cues that pass and were never
    students — a refitted cue passes the test too, but teaching itself would only keep its own errors.
    """

    def __init__(
        self,
        est,
        travel: float,
        *,
        tolerance=0.1,
        generator=None,
        max_epochs=1000,
        max_fail=6,
        lengthen=True,
        match=True,
    ):
        self.est, self.travel, self.tolerance, self.lengthen = est, float(travel), float(tolerance), bool(lengthen)
        self.match = bool(match)
        self.generator, self.max_epochs, self.max_fail = generator, int(max_epochs), int(max_fail)
        self.students: list[str] = []
        self.data: dict[str, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {}  # (reading, ref, conf)

    def round(self, read_looks, stereo_pairs=None) -> RoundReport:
        """One round on ``read_looks() → (start, end)`` (:meth:`IntegratedEstimator.read_cues` of the scenes from
        the forward travel's two ends); refits the students' heads in place.  ``stereo_pairs() → (lefts, rights)``:
        the scenes' stereo pairs as the eyes see them, to match the eyes first (:func:`match_eyes`)."""
        est = self.est
        match = None
        if stereo_pairs is not None and self.match and est.stereo is not None:
            match = match_eyes(*stereo_pairs())
            est.stereo.match = None if match.eye is None else (match.eye, match.sigma)
        start, end = read_looks()
        starts = settle_starts(est, start, end)
        if starts:  # the eyes start elsewhere now: read again from there
            start, end = read_looks()
        gains, looks = motion_gains(start, end, est.cues, self.travel)
        valid = [c for c in est.cues if np.isfinite(gains[c]) and abs(gains[c] - 1.0) <= self.tolerance]
        for c in est.cues:
            if c not in valid and c not in self.students:
                self.students.append(c)
        teachers = [c for c in valid if c not in self.students]
        report = RoundReport(gains, looks, teachers, [], starts, eye_match=None if match is None else match.as_dict())
        if not teachers:
            return report
        refs = torch.cat([reference_depth(est, start, teachers), reference_depth(est, end, teachers)]).double()
        report.references = int(torch.isfinite(refs).sum())
        for c in self.students:
            q = torch.cat([raw_reading(start, c), raw_reading(end, c)])
            conf = torch.cat([start[c][1], end[c][1]]).double()
            self.data.setdefault(c, []).append((q, refs, conf))
            q, ref, conf = (torch.cat(x) for x in zip(*self.data[c]))
            ok = torch.isfinite(ref) & torch.isfinite(q) & (ref > 0)
            if int(ok.sum()) < MIN_LOOKS:
                continue
            head = cue_head(est, c)
            fit_head(head, q[ok], ref[ok], max_epochs=self.max_epochs, max_fail=self.max_fail,
                     generator=self.generator)  # fmt: skip
            with torch.no_grad():
                d = head(q[ok].to(input_dtype(head)).reshape(-1, 1)).reshape(-1).double()
            residual = d - ref[ok]
            report.refit_mae_m[c] = float(residual.abs().mean())
            refit_variance(est.fusion, c, residual, d, conf[ok])
            if c in est.sweeps:  # the readings it now calibrates, for the sweep's confidence (its range gate)
                sweep, fitted = est.sweeps[c], (float(q[ok].min()), float(q[ok].max()))
                task = sweep.cfg.task
                span = head_q_range(head, float(task.depth_min), float(task.depth_max), sweep.settings["max_shift"],
                                    fitted=fitted)  # fmt: skip
                if span is not None:  # None (reported): no fitted reading reads as a training depth; the gate stays
                    sweep.refit_q_range = span
                    if self.lengthen and sweep.geometry.motion == "lateral" and sweep.settings.get("pairs") == "all":
                        pairs = sweep_pairs(int(task.frames) - 1, q_range(task, sweep.geometry), span)
                        if pairs + 1 != sweep.frames:
                            sweep.set_frames(pairs + 1)
                        if sweep.frames != int(task.frames):
                            report.frames[c] = sweep.frames
                report.q_ranges[c] = span
            report.refit.append(c)
        return report


def refit_variance(fusion, cue: str, residual: torch.Tensor, depth: torch.Tensor, confidence: torch.Tensor) -> None:
    """A refitted cue's variance model (fusion's ``log σ² = a + b·log k + g·log d + h·(log d − m)²``, ``h ≥ 0``, ``m``
    kept) fitted on its residuals against the reference, as :func:`~motionparallax.depth.fusion.fit_fusion` fits it
    on known depths, and so its model of rejected readings (none, where too few of them were rejected: the old one
    describes the old body)."""
    c = fusion.cues.index(cue)
    x = _features(depth.reshape(-1), confidence.reshape(-1), fusion)
    set_variance(fusion, c, fit_cue_variance(residual.double(), x))
    refused = rejected(confidence.reshape(-1))
    fit_rejected_variance(fusion, c, residual.reshape(-1)[refused], depth.reshape(-1)[refused])
