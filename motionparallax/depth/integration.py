"""Cue integration (thesis, open question 4.3.2): stereo, motion parallax and looming read one scene, and a fusion
stage decides which to trust.

Every cue is an agent trained by the same principle — its eye moves until the coder's reconstruction error is
least — on its own task (``task=vergence``, ``task=parallax``, ``task=looming``).  The integrated task composes
trained cues on one body, a binocular head on a moving base (:class:`~motionparallax.sources.binocular.HeadGeometry`):

* **stereo**: the vergence agent fixates the left and right eye's views, starting at the disparity of the middle
  of the depth range; a depth head (the chapter-3 network, fitted as there) reads depth from the vergence; the
  confidence is :func:`~motionparallax.depth.confidence.fixation_confidence` times the uniqueness of the settled
  vergence over the eye's reach (:meth:`StereoCue.uniqueness`: 0 where a periodic texture has another minimum);
* **parallax**, **looming**: the cue's :class:`~motionparallax.depth.estimator.DepthEstimator` (its own depth head
  and sweep confidence) on the head's sideways and forward sweeps.

:class:`~motionparallax.depth.fusion.CueFusion`, fitted on calibration scenes of known depth (the cues' training
images, ordinary and made blind for some cues: :mod:`motionparallax.sources.cue_conflict`), returns one depth, its
confidence and the weight of every cue.
:class:`IntegratedEstimator` is the inference side: ``load_integrated(run)`` (:mod:`motionparallax.apps.integrate`)
gives one, ``estimate(views)`` fuses one scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from motionparallax.depth import confidence as conf
from motionparallax.depth.disparity import VergenceAgent
from motionparallax.depth.estimator import DepthEstimator
from motionparallax.depth.fusion import CueFusion, FusedDepth
from motionparallax.depth.head import DepthHead
from motionparallax.sources.binocular import HeadGeometry
from motionparallax.sources.cue_conflict import ConflictCase
from motionparallax.sources.perturb import Perturbation, gaussian_blur

CUES = ("stereo", "parallax", "looming")
SWEEP_CUES = {"parallax": "lateral", "looming": "forward"}  # cue → the head's views it reads
SCENE_CHUNK = 128  # scenes rendered and read at a time (read_cases): a multiple of read_sweeps' chunk of 64


@dataclass
class SceneViews:
    """What the head sees of one scene: the stereo pair and the two sweeps (``(K, H, W)`` float32)."""

    left: np.ndarray
    right: np.ndarray
    lateral: np.ndarray
    forward: np.ndarray

    @classmethod
    def render(cls, head: HeadGeometry, planes) -> SceneViews:
        left, right = head.stereo(planes)
        return cls(left, right, head.lateral(planes), head.forward(planes))


@dataclass
class IntegratedResult:
    """``depth_m``, ``confidence``: the fused estimate; ``weights``: each cue's share; ``leaned_on``: the cue with the
    largest; ``cues``: each cue's own ``(depth_m, confidence)``; ``stereo_disparity_px``: the vergence read;
    ``prior_weight``: the depth prior's share (:class:`~motionparallax.depth.fusion.FusedDepth`)."""

    depth_m: float
    confidence: float
    weights: dict[str, float]
    leaned_on: str | None
    cues: dict[str, tuple[float, float]] = field(default_factory=dict)
    stereo_disparity_px: float = float("nan")
    prior_weight: float = 0.0


class StereoCue:
    """A trained vergence agent on the head's two eyes: ``read(lefts, rights)`` → vergences and confidences."""

    def __init__(self, agent: VergenceAgent, head: HeadGeometry, depth_range: tuple[float, float], steps: int = 10):
        self.agent, self.head, self.steps = agent, head, int(steps)
        self.match: tuple[str, float] | None = None  # (eye, σ px): blur the sharper eye to match the other
        lo, hi = (float(v) for v in depth_range)
        self.start = head.camera.focal_px * head.eye_baseline * 0.5 * (1.0 / lo + 1.0 / hi)  # middle disparity
        reach = head.disparity_px(lo) - self.start
        if reach > agent.max_vergence:
            raise ValueError(
                f"stereo disparities {head.disparity_px(hi):.1f}–{head.disparity_px(lo):.1f} px over depths "
                f"{lo}–{hi} m "
                f"need a reach of ±{reach:.1f} px about {self.start:.1f}; the vergence agent moves ±"
                f"{agent.max_vergence:g} px: narrow the depth range or the eye baseline"
            )

    @torch.no_grad()
    def read(self, lefts: np.ndarray, rights: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(N, H, W)`` left and right frames → ``(N,)`` vergence (px) and confidence, windows at the image centre;
        the eye :attr:`match` names blurred first by its σ (a self-calibration found the other eye blurrier:
        :func:`~motionparallax.depth.recalibration.match_eyes`)."""
        a, dev = self.agent, self.agent.device
        if self.match is not None:
            eye, sigma = self.match
            lefts, rights = (
                (gaussian_blur(lefts, sigma), rights) if eye == "left" else (lefts, gaussian_blur(rights, sigma))
            )
        n, h, w = lefts.shape
        s = a.retina.view_size
        x0, y0 = float(round(w / 2.0 - s / 2)), int(round(h / 2.0 - s / 2))
        bank = torch.from_numpy(np.ascontiguousarray(np.stack([lefts, rights], 1).reshape(2 * n, h, w))).to(dev)
        lidx = torch.arange(n, device=dev) * 2
        x = torch.full((n,), x0, device=dev)
        y = torch.full((n,), y0, device=dev, dtype=torch.long)
        trace = a.fixate(
            bank, lidx, x, lidx + 1, x, y, torch.full((n,), self.start, device=dev), self.steps,
            self.start - a.max_vergence, self.start + a.max_vergence,
        )  # fmt: skip
        v = trace[-conf.SETTLE_STEPS :].mean(0)
        curv = a.curvature_at(bank, lidx, x, lidx + 1, x - v, y)
        fixation = conf.fixation_confidence(curv, conf.settle_spread(trace))
        return v.cpu(), (fixation * self.uniqueness(bank, lidx, x, y, v)).cpu()

    def uniqueness(self, bank, lidx, x, y, v, guard: float = 3.0, margin: float = 0.1) -> torch.Tensor:
        """How much better the settled vergence ``v`` explains the pair than any other of the reach (whole px, at
        least ``guard`` px away): ``clamp((1 − e_v/e_far)/margin, 0, 1)``, the sweep confidence's form.  A periodic
        texture, locked one period off, has another minimum as deep: 0.  As there, ``e_v`` is taken at the grid's
        resolution, the mean of ``e`` at ``v ± 0.5`` px: the grid sees another minimum up to 0.5 px from its bottom."""
        a = self.agent
        grid = torch.arange(-a.max_vergence, a.max_vergence + 1e-6, 1.0, device=v.device) + self.start
        vs = torch.cat([(v - 0.5).unsqueeze(0), (v + 0.5).unsqueeze(0), grid.unsqueeze(1).expand(-1, v.numel())])
        e = torch.stack([a.errors_at(bank, lidx, x, lidx + 1, x - row, y) for row in vs])  # one vergence at a time
        far = (grid.unsqueeze(1) - v.unsqueeze(0)).abs() >= guard
        e_far = torch.where(far, e[2:], torch.full_like(e[2:], float("inf"))).min(0).values
        ambiguity = torch.nan_to_num(0.5 * (e[0] + e[1]) / e_far.clamp_min(1e-8), nan=1.0, posinf=1.0)
        return ((1.0 - ambiguity) / margin).clamp(0.0, 1.0)


class IntegratedEstimator:
    """The composed cues, the stereo depth head and the fusion; ``head`` is the body they run on."""

    def __init__(
        self,
        head: HeadGeometry,
        stereo: StereoCue | None,
        stereo_head: DepthHead | None,
        sweeps: dict[str, DepthEstimator],
        fusion: CueFusion,
    ):
        self.head, self.stereo, self.stereo_head, self.sweeps, self.fusion = head, stereo, stereo_head, sweeps, fusion
        self.cues = fusion.cues
        self.centers: dict[str, tuple[float, float]] = {}  # a sweep cue's window in the first frame (default: its own)
        self.body = Perturbation()  # the change of the body since the cues were trained (perturb=): the world's

    @property
    def world(self) -> HeadGeometry:
        """The head as it now is (:attr:`head` changed by :attr:`body`): what renders the scenes it sees; its sideways
        sweep as long as the lateral cue reads (:meth:`~motionparallax.depth.estimator.DepthEstimator.set_frames`)."""
        world = self.body.head(self.head)
        for name, view in SWEEP_CUES.items():
            if view == "lateral" and name in self.sweeps and self.sweeps[name].frames != world.frames:
                world = replace(world, lateral_frames=self.sweeps[name].frames)
        return world

    def render(self, planes) -> SceneViews:
        """One scene as this head now sees it: the changed body, the right eye's defect."""
        views = SceneViews.render(self.world, planes)
        views.right = self.body.right_eye(views.right)
        return views

    @torch.no_grad()
    def read_cues(self, views: list[SceneViews]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Every cue's ``(N,)`` depths and confidences of the scenes (the stereo one also as its raw vergence under
        the key ``"stereo_vergence"``, a sweep cue's :class:`~motionparallax.depth.readout.SweepReading` under
        ``"<cue>_reading"``)."""
        out = {}
        if self.stereo is not None:
            v, c = self.stereo.read(np.stack([s.left for s in views]), np.stack([s.right for s in views]))
            out["stereo_vergence"] = (v, c)
            if self.stereo_head is not None:
                dtype = self.stereo_head.input_mean.dtype
                out["stereo"] = (self.stereo_head(v.to(dtype).reshape(-1, 1)).reshape(-1).float(), c)
        for name, est in self.sweeps.items():
            frames = torch.from_numpy(np.stack([getattr(s, SWEEP_CUES[name]) for s in views])).to(est.device)
            d, k, reading = read_sweeps(est, frames, self.centers.get(name), detail=True)
            out[name] = (d, k)
            out[f"{name}_reading"] = reading  # the eye's readings (SweepReading): what the depth head reads
        return out

    def table(self, readings: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`read_cues`' readings as the fusion's ``(N, C)`` depths and confidences, in :attr:`cues` order."""
        depth = torch.stack([readings[c][0].float() for c in self.cues], 1)
        confidence = torch.stack([readings[c][1].float() for c in self.cues], 1)
        return depth, confidence

    def fuse(self, readings: dict) -> FusedDepth:
        return self.fusion(*self.table(readings))

    @torch.no_grad()
    def estimate(self, views: SceneViews) -> IntegratedResult:
        readings = self.read_cues([views])
        f = self.fuse(readings)
        lean = int(f.leaned_on[0])
        return IntegratedResult(
            float(f.depth_m[0]),
            float(f.confidence[0]),
            {c: float(f.weights[0, i]) for i, c in enumerate(self.cues)},
            self.cues[lean] if lean >= 0 else None,
            {c: (float(readings[c][0][0]), float(readings[c][1][0])) for c in self.cues},
            float(readings["stereo_vergence"][0][0]) if "stereo_vergence" in readings else float("nan"),
            float(f.prior_weight[0]),
        )


@torch.no_grad()
def read_sweeps(est: DepthEstimator, frames: torch.Tensor, center=None, chunk: int = 64, detail: bool = False):
    """``(N, K, H, W)`` sweeps → the estimator's ``(N,)`` depths and confidences, each fixated from ``center`` (x, y)
    of the first frame, default :meth:`~DepthEstimator.default_center`; ``detail``: and the eye's
    :class:`~motionparallax.depth.readout.SweepReading`."""
    from motionparallax.depth.readout import SweepReading, track_sweeps

    h, w = frames.shape[-2:]
    xy = est.default_center(w, h) if center is None else (float(center[0]), float(center[1]))
    depths, confs, readings = [], [], []
    for i in range(0, frames.shape[0], chunk):
        part = frames[i : i + chunk]
        centers = torch.tensor([xy] * part.shape[0], dtype=torch.float32)
        reading = track_sweeps(part, centers, est.retina, est.coder, est.agent, **est.settings)
        d, k, _ = est._evidence_and_confidence(part, centers, reading)
        depths.append(d.float())
        confs.append(k.float())
        readings.append(reading)
    if detail:
        return torch.cat(depths), torch.cat(confs), SweepReading.cat(readings)
    return torch.cat(depths), torch.cat(confs)


def background_picks(count: int, backgrounds: list, rng) -> list[int]:
    """Which of ``backgrounds`` each of ``count`` scenes stands before: one draw of ``rng`` a scene, in order."""
    return [int(rng.integers(len(backgrounds))) for _ in range(count)]


def render_case(head: HeadGeometry, case: ConflictCase, background: np.ndarray, scene=None, body=None, nearer=0):
    """One case's scene (its board before ``background``) as the head sees it: by exact projection, or by ``scene``
    (a :class:`~motionparallax.sources.binocular.PyBulletHead`) where given; ``body`` gives the right eye's defect;
    ``nearer``: seen after that many forward steps (exact projection only)."""
    if scene is not None:
        views = scene.views(case.texture, background, case.depth, case.object_size)
    else:
        planes = head.nearer(head.scene(case.texture, background, case.depth, case.object_size), nearer)
        views = SceneViews.render(head, planes)
    if body is not None:
        views.right = body.right_eye(views.right)
    return views


def merge_readings(parts: list[dict]) -> dict:
    """:meth:`IntegratedEstimator.read_cues`' readings of several batches of scenes as one."""
    from motionparallax.depth.readout import SweepReading

    out = {}
    for key, first in parts[0].items():
        if isinstance(first, SweepReading):
            out[key] = SweepReading.cat([p[key] for p in parts])
        else:
            out[key] = tuple(torch.cat([p[key][i] for p in parts]) for i in range(len(first)))
    return out


def read_cases(
    est: IntegratedEstimator,
    cases: list[ConflictCase],
    backgrounds: list[np.ndarray],
    picks: list[int],
    scene=None,
    nearer: int = 0,
    chunk: int = SCENE_CHUNK,
) -> dict:
    """``est.read_cues`` of the cases' scenes as the head now sees them (:attr:`IntegratedEstimator.world`, the right
    eye's defect), case ``i`` before ``backgrounds[picks[i]]``, rendered and read ``chunk`` scenes at a time, so that
    memory does not grow with the number of scenes.  The sweeps are read in chunks of 64 either way
    (:func:`read_sweeps`); the stereo fixation's GEMMs see another batch size, which moves its readings by float
    rounding (1e-6 of a confidence on 2 of 140 scenes)."""
    if len(picks) != len(cases):
        raise ValueError(f"{len(picks)} background picks for {len(cases)} cases")
    if not cases:
        raise ValueError("no scenes to read")
    parts = []
    for i in range(0, len(cases), chunk):
        views = [
            render_case(est.world, c, backgrounds[b], scene, est.body, nearer)
            for c, b in zip(cases[i : i + chunk], picks[i : i + chunk], strict=True)
        ]
        parts.append(est.read_cues(views))
    return merge_readings(parts)
