"""Motion parallax on the shift source (thesis chapter 3, section 3.3.1), as a batched TorchRL environment.

One camera sweeps sideways: ``frames`` views ``baseline`` metres apart of a textured object plane at depth
``d`` in front of a farther background (rendered by exact projection, :mod:`motionparallax.sources.projection`).
Between successive frames the object moves ``q* = f·b/d`` px to the left.  The coder sees two successive
frames — frame ``t`` in the first half of each vector, frame ``t+1`` in the second — and the eye's
rotation is a horizontal shift ``q`` of frame ``t+1``'s window (the thesis rotates the eye virtually,
by shifting): the window of frame ``t`` is centred at ``u``, that of frame ``t+1`` at ``u − q``, so the
residual parallax on the retina is ``q* − q`` and ``q = q*`` fixates.

Schedule (section 3.3.1): a random pair of successive frames for ``pair_period`` iterations (15),
``pairs_per_depth`` pairs (5) per depth, then the object moves ``depth_step`` farther, from ``depth_min``
to ``depth_max`` and back to ``depth_min``.  Each of the ``B`` eyes starts at a random point of the cycle;
each new depth brings a new scene (object and background textures drawn from the image set).  Each pair
starts at ``q = start_shift`` (the middle of the range of ``q*``) plus a uniform jitter, so that with the
default actions every depth is reachable within a pair.  The last step of a pair is flagged
``truncated``.

Looming (``task=looming``) is this env on a sweep whose camera steps forward (``SweepGeometry(motion="forward")``):
the object grows by ``s* = Z_t/(Z_t − b)`` about the focus of expansion between frames ``t`` and ``t+1``, and the
eye's ``q`` scales frame ``t+1``'s window by ``1 + q/R`` about the focus (``R = task.edge_radius``: ``q`` is the
px by which the scaled window moves a point at its reference edge), so ``q* = R·b/(Z_t − b)``.  One env serves
both: the schedule, the learning, the observation and the reward are the same and only the geometry of the second
window differs (:func:`second_view`), so a second class would repeat all of it.  Forward, the windows sit off the
focus (at least ``min_radius`` px to its left or right), where the expansion also moves them as a whole, which the
coder sees better than the growth of a window about its own centre.
"""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs import EnvBase

from motionparallax.coding.coder import MultiScaleCoder
from motionparallax.coding.retina import Retina
from motionparallax.envs.vergence import ActiveCodingMixin
from motionparallax.sources.projection import SweepGeometry

SWEEP_TASKS = ("parallax", "looming")  # the tasks whose eye reads depth from a sweep (sideways, forward)


def depth_schedule(depth_min: float, depth_max: float, depth_step: float) -> list[float]:
    """The training depths ``depth_min, depth_min + step, ..., depth_max`` (thesis: 1.0, 1.1, ..., 2.0 m)."""
    if not 0 < depth_min <= depth_max:
        raise ValueError(f"task.depth_min={depth_min}, depth_max={depth_max}: need 0 < depth_min ≤ depth_max")
    if not depth_step > 0:
        raise ValueError(f"task.depth_step={depth_step} must be > 0")
    n = int(np.floor((depth_max - depth_min) / depth_step + 1e-6)) + 1
    return [round(depth_min + i * depth_step, 10) for i in range(n)]


def scaled_reach(geom: SweepGeometry, view: int, q_hi: float) -> tuple[float, float]:
    """Forward motion: how far ``(x, y)`` px from the focus of expansion a window's centre may lie such that the
    window, scaled by up to ``1 + q_hi/R`` about the focus, stays inside the frame (on either side)."""
    s = max(float(geom.scale(q_hi)), 1.0)
    ax, ay = geom.focus
    return ax / s - view / 2.0, ay / s - view / 2.0


def window_range(
    geom: SweepGeometry, depth: float, t: int, view: int, q_lo: float, q_hi: float, min_radius: float = 0.0
):
    """Integer ranges ``(u_lo, u_hi), (v_lo, v_hi)`` of the centre of frame ``t``'s window such that it lies on
    the object, and frame ``t+1``'s window (sideways: at ``u − q``; forward: scaled by ``1 + q/R`` about the focus of
    expansion) for any ``q`` in ``[q_lo, q_hi]`` inside the frame.  Forward, the range is that of the right side,
    at least ``min_radius`` px from the focus (mirror ``u`` to ``W − u`` for the left side, which is alike)."""
    cam = geom.camera
    half = view / 2.0
    left, right = geom.object_span_x(depth, t)
    top, bottom = geom.object_span_y(depth, t)
    if geom.forward:
        (ax, ay), (rx, ry) = geom.focus, scaled_reach(geom, view, q_hi)
        u_lo, u_hi = max(left + half, ax + min_radius), min(right - half, ax + rx)
        v_lo, v_hi = max(top + half, ay - ry), min(bottom - half, ay + ry)
    else:
        u_lo = max(left + half, half, half + q_hi)
        u_hi = min(right - half, cam.width - half - 1, cam.width - half - 1 + q_lo)
        v_lo = max(top + half, half)
        v_hi = min(bottom - half, cam.height - half)
    return (int(np.ceil(u_lo)), int(np.floor(u_hi))), (int(np.ceil(v_lo)), int(np.floor(v_hi)))


def outward(geom: SweepGeometry, view: torch.Tensor, cx, cy) -> torch.Tensor:
    """Forward motion: the ``(B, S, S)`` views of windows at ``(cx, cy)`` mirrored into the lower right quadrant of
    the focus of expansion (left of it: flipped left–right; above it: upside down), so that the expansion always
    points right and down in the view.  Without this a window's residual expansion and contraction on opposite
    sides of the focus look alike (content moving right means "scale up" on the right, "scale down" on the left),
    and a policy that sees only the views cannot tell which way to turn.  The flips are exact (no resampling)."""
    (ax, ay) = geom.focus
    left = (cx.to(view.device) - 0.5 < ax).view(-1, 1, 1)  # the window's centre lies at c − ½ (crop_views' layout)
    above = (cy.to(view.device) - 0.5 < ay).view(-1, 1, 1)
    view = torch.where(left, view.flip(-1), view)
    return torch.where(above, view.flip(-2), view)


def first_view(geom: SweepGeometry, retina: Retina, flat: torch.Tensor, index, cx, cy, out=None) -> torch.Tensor:
    """``(B, S, S)``: the window of frames ``index`` (of ``flat``, ``(n, H, W)``) at ``(cx, cy)`` (float ``(B,)``;
    sideways the row is rounded; forward both are interpolated and the view is turned :func:`outward`); written
    into ``out`` (contiguous ``(B, S, S)``) where given."""
    half = retina.view_size // 2
    if geom.forward:
        view = retina.crop_scaled(flat, index, cx, cy, torch.ones_like(cx), geom.focus, out=out)
        return _into(outward(geom, view, cx, cy), out)
    return _into(retina.crop(flat, index, cx - half, (cy.round() - half).long(), out=out), out)


def second_view(geom: SweepGeometry, retina: Retina, flat: torch.Tensor, index, cx, cy, q, out=None) -> torch.Tensor:
    """``(B, S, S)``: the window of frames ``index + 1`` that eye state ``q`` (px, ``(B,)``) picks for frame
    ``index``'s window at ``(cx, cy)``: shifted by ``−q`` (sideways), scaled by ``1 + q/R`` about the focus of
    expansion (forward; bilinear, turned :func:`outward` as the first); into ``out`` where given."""
    half = retina.view_size // 2
    if geom.forward:
        view = retina.crop_scaled(flat, index + 1, cx, cy, geom.scale(q), geom.focus, out=out)
        return _into(outward(geom, view, cx, cy), out)
    return _into(retina.crop(flat, index + 1, cx - half - q, (cy.round() - half).long(), out=out), out)


def pair_buffer(retina: Retina, b: int, like: torch.Tensor) -> torch.Tensor:
    """``(2B, S, S)``: room for B first views, then their B second views, coded in one call as the stacked pair
    (:func:`~motionparallax.envs.vergence.encode_views` with ``right=None``) without joining two tensors."""
    return like.new_empty(2 * b, retina.view_size, retina.view_size)


def _into(view: torch.Tensor, out: torch.Tensor | None) -> torch.Tensor:
    """``view`` in ``out`` (a crop may have written there already, or ignored it)."""
    if out is None or (view.data_ptr() == out.data_ptr() and view.shape == out.shape):
        return view
    return out.copy_(view)


def carry(geom: SweepGeometry, cx, cy, q):
    """Where the eye's window lies in frame ``t+1`` after fixating with ``q``: the next pair's first window."""
    if geom.forward:
        (ax, ay), s = geom.focus, geom.scale(q)
        return ax + s * (cx - ax), ay + s * (cy - ay)
    return cx - q, cy


class ParallaxEnv(ActiveCodingMixin, EnvBase):
    """Batched motion-parallax fixation on rendered sweeps.

    Args:
        source: a sweep source — :class:`~motionparallax.sources.projection.ShiftSweeps` or
            :class:`~motionparallax.sources.scene.PyBulletSweeps` — with its ``geometry`` (camera, frames, baseline,
            object) and ``new_scene(depth, rng)``.
        retina: the :class:`Retina`.
        coder: the :class:`MultiScaleCoder`.

    Keyword Args:
        actions: eye-rotation changes in px that action indices map to (sub-pixel values are interpolated).
        depths: the training depths in metres, visited in this order, cyclically.
        pairs_per_depth: pairs of successive frames per depth (thesis: 5).
        pair_period: actions per pair (thesis: 15).
        start_shift: ``q`` at the start of each pair (px).
        start_jitter: plus a uniform offset in ``[−jitter, jitter]`` px.
        start_at_random_depth: start each pair at ``f·b/d′`` of a random training depth ``d′`` instead of at
            ``start_shift`` (plus the jitter): the starting error ``q − q*`` is then distributed symmetrically
            about zero, so the coder, learning from it, is not taught a preferred sign of disparity.
        max_shift: ``q`` is clipped to ``[0, max_shift]``.
        min_radius: forward motion: the windows' centres lie at least this many px left or right of the focus.
        combine, learn_coder, batch_size, device, seed: as :class:`~motionparallax.envs.vergence.VergenceEnv`.
    """

    def __init__(
        self,
        source,
        retina: Retina,
        coder: MultiScaleCoder,
        *,
        actions=(-2, -1, 0, 1, 2),
        depths=(1.0, 1.5, 2.0),
        pairs_per_depth: int = 5,
        pair_period: int = 15,
        start_shift: float = 40.0,
        start_jitter: float = 2.0,
        max_shift: float = 64.0,
        start_at_random_depth: bool = False,
        min_radius: float = 0.0,
        combine: str = "concat",
        learn_coder: bool = True,
        batch_size=(1,),
        device="cpu",
        seed: int | None = None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self._check_common(retina, coder, actions, combine)
        if pairs_per_depth < 1 or pair_period < 1:
            raise ValueError(f"task.pairs_per_depth={pairs_per_depth} and task.pair_period={pair_period} must be ≥ 1")
        geometry = source.geometry
        self.source, self.geometry, self.retina, self.coder = source, geometry, retina, coder
        self.actions = torch.as_tensor(list(actions), dtype=torch.float32, device=self.device)
        self.depths = [float(d) for d in depths]
        self.pairs_per_depth, self.pair_period = int(pairs_per_depth), int(pair_period)
        self.start_shift, self.start_jitter, self.max_shift = float(start_shift), float(start_jitter), float(max_shift)
        self.start_at_random_depth = bool(start_at_random_depth)
        self.min_radius = float(min_radius)
        self.combine, self.learn_coder = combine, bool(learn_coder)
        self.view = retina.view_size
        self._ranges = {}
        for d in self.depths:  # every window position this env can need must fit: fail now, not mid-run
            for t in range(geometry.frames - 1):
                (ul, uh), (vl, vh) = window_range(geometry, d, t, self.view, 0.0, self.max_shift, self.min_radius)
                if ul > uh or vl > vh:
                    raise ValueError(
                        f"at depth {d} m, frame {t}: no position of the {self.view} px window lies on the object and "
                        f"leaves room for eye states up to {self.max_shift:.1f} px in a {geometry.camera.width}×"
                        f"{geometry.camera.height} px frame{' off the focus' if geometry.forward else ''}; "
                        "enlarge task.object_size or the camera, or narrow the depths"
                        + (" or lower task.min_radius" if geometry.forward else "")
                    )
                self._ranges[(d, t)] = ((ul, uh), (vl, vh))

        self._make_specs(
            depth=torch.float32,
            target_shift=torch.float32,
            shift=torch.float32,
            retinal_disparity=torch.float32,
            iteration=torch.int64,
        )
        b = self.batch_size
        n, cam = b[0], geometry.camera
        self._frames = torch.zeros(n, geometry.frames, cam.height, cam.width, device=self.device)
        z = lambda dtype=torch.float32: torch.zeros(n, dtype=dtype, device=self.device)  # noqa: E731
        self._depth_index, self._pair_count, self._pair = z(torch.long), z(torch.long), z(torch.long)
        self._u, self._v = z(torch.long), z(torch.long)
        self._depth, self._target, self._shift, self._iteration = z(), z(), z(), z(torch.long)
        self._started = False
        self.rng = torch.Generator(device="cpu")
        self._set_seed(seed)

    # --- scene and pair sampling -----------------------------------------------------------------
    @property
    def _period(self) -> int:
        return self.pair_period

    def _move(self, delta: torch.Tensor) -> None:
        self._shift = (self._shift + delta).clamp(0.0, self.max_shift)

    def _randint(self, lo: int, hi: int) -> int:
        """Uniform integer in ``[lo, hi]`` from the env's generator."""
        return int(torch.randint(lo, hi + 1, (1,), generator=self.rng).item())

    def _new_scene(self, i: int) -> None:
        """A new scene (textures) for env ``i`` at its current depth: its whole sweep, from the source."""
        rng = np.random.default_rng(self._randint(0, 2**31 - 1))
        sweep = self.source.new_scene(float(self._depth[i]), rng)
        self._frames[i] = torch.from_numpy(sweep).to(self.device)

    def _begin(self, mask: torch.Tensor) -> None:
        """The next pair of successive frames (and, every ``pairs_per_depth`` pairs, the next depth and scene)."""
        for i in mask.nonzero().squeeze(-1).tolist():
            if not self._started:
                self._depth_index[i] = self._randint(0, len(self.depths) - 1)
                self._pair_count[i] = 0
                new_scene = True
            else:
                self._pair_count[i] += 1
                new_scene = bool(self._pair_count[i] >= self.pairs_per_depth)
                if new_scene:
                    self._pair_count[i] = 0
                    self._depth_index[i] = (self._depth_index[i] + 1) % len(self.depths)
            d = self.depths[int(self._depth_index[i])]
            self._depth[i] = d
            if new_scene:
                self._new_scene(i)
            t = self._randint(0, self.geometry.frames - 2)
            (ul, uh), (vl, vh) = self._ranges[(d, t)]
            u = self._randint(ul, uh)
            if self.geometry.forward and self._randint(0, 1):
                u = self.geometry.camera.width - u  # the mirror image about the focus: the left side
            self._pair[i], self._u[i], self._v[i] = t, u, self._randint(vl, vh)
            self._target[i] = self.geometry.target(d, t)
            start = self.start_shift
            if self.start_at_random_depth:
                other = self.depths[self._randint(0, len(self.depths) - 1)]
                start = self.geometry.target(other, t)
            jitter = (2 * torch.rand((), generator=self.rng).item() - 1) * self.start_jitter
            self._shift[i] = min(max(start + jitter, 0.0), self.max_shift)
            self._iteration[i] = 0
        self._started = True

    _STATE = (
        "_frames",
        "_depth_index",
        "_pair_count",
        "_pair",
        "_u",
        "_v",
        "_depth",
        "_target",
        "_shift",
        "_iteration",
    )

    def get_state(self) -> dict:
        return {**super().get_state(), "started": self._started}

    def set_state(self, state: dict) -> None:
        super().set_state(state)
        self._started = bool(state["started"])

    def views(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The current ``(B, S, S)`` windows of frame ``t`` (at ``u``) and frame ``t+1`` (at ``u − q`` sideways,
        scaled by ``1 + q/R`` about the focus of expansion forward)."""
        k, g = self.geometry.frames, self.geometry
        flat = self._frames.view(-1, *self._frames.shape[2:])
        idx = torch.arange(self.batch_size[0], device=self.device) * k + self._pair
        u, v = self._u.float(), self._v.float()
        return first_view(g, self.retina, flat, idx, u, v), second_view(g, self.retina, flat, idx, u, v, self._shift)

    def observe_arrays(self, learn: bool) -> dict[str, torch.Tensor]:
        first, second = self.views()
        pooled, errors = self.encode(first, second, learn)
        return self._observation(pooled, errors)

    def _observation(self, pooled: torch.Tensor, errors: torch.Tensor) -> dict[str, torch.Tensor]:
        return {
            "pooled_activity": pooled,
            "reconstruction_error": errors,
            "depth": self._depth.unsqueeze(-1).clone(),
            "target_shift": self._target.unsqueeze(-1).clone(),
            "shift": self._shift.unsqueeze(-1).clone(),
            "retinal_disparity": (self._target - self._shift).unsqueeze(-1),
            "iteration": self._iteration.unsqueeze(-1).clone(),
        }
