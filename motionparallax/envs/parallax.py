"""Motion parallax on the shift source (thesis chapter 3, section 3.3.1), as a batched TorchRL environment.

One camera sweeps sideways: ``frames`` views ``baseline`` metres apart of a textured object plane at depth
``d`` in front of a farther background (rendered by exact projection, :mod:`motionparallax.projection`).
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
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..coder import MultiScaleCoder
from ..projection import SweepGeometry
from ..retina import Retina, crop_views
from .vergence import COMBINE, ActiveCodingMixin


def depth_schedule(depth_min: float, depth_max: float, depth_step: float) -> list[float]:
    """The training depths ``depth_min, depth_min + step, ..., depth_max`` (thesis: 1.0, 1.1, ..., 2.0 m)."""
    if not 0 < depth_min <= depth_max:
        raise ValueError(f"task.depth_min={depth_min}, depth_max={depth_max}: need 0 < depth_min ≤ depth_max")
    if not depth_step > 0:
        raise ValueError(f"task.depth_step={depth_step} must be > 0")
    n = int(np.floor((depth_max - depth_min) / depth_step + 1e-6)) + 1
    return [round(depth_min + i * depth_step, 10) for i in range(n)]


def window_range(geom: SweepGeometry, depth: float, t: int, view: int, q_lo: float, q_hi: float):
    """Integer ranges ``(u_lo, u_hi), (v_lo, v_hi)`` of the centre of frame ``t``'s window such that it lies on
    the object, and frame ``t+1``'s window (at ``u − q`` for any ``q`` in ``[q_lo, q_hi]``) inside the frame."""
    cam = geom.camera
    half = view / 2.0
    left, right = geom.object_span_x(depth, t)
    top, bottom = geom.object_span_y(depth)
    u_lo = max(left + half, half, half + q_hi)
    u_hi = min(right - half, cam.width - half - 1, cam.width - half - 1 + q_lo)
    v_lo = max(top + half, half)
    v_hi = min(bottom - half, cam.height - half)
    return (int(np.ceil(u_lo)), int(np.floor(u_hi))), (int(np.ceil(v_lo)), int(np.floor(v_hi)))


class ParallaxEnv(ActiveCodingMixin, EnvBase):
    """Batched motion-parallax fixation on rendered sweeps.

    Args:
        source: a sweep source — :class:`~motionparallax.projection.ShiftSweeps` or
            :class:`~motionparallax.scene.PyBulletSweeps` — with its ``geometry`` (camera, frames, baseline,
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
        max_shift: ``q`` is clipped to ``[0, max_shift]``.
        combine, learn_coder, batch_size, device, seed: as :class:`~motionparallax.envs.vergence.VergenceEnv`.
    """

    def __init__(self, source, retina: Retina, coder: MultiScaleCoder, *,
                 actions=(-2, -1, 0, 1, 2), depths=(1.0, 1.5, 2.0), pairs_per_depth: int = 5, pair_period: int = 15,
                 start_shift: float = 40.0, start_jitter: float = 2.0, max_shift: float = 64.0,
                 combine: str = "concat", learn_coder: bool = True, batch_size=(1,), device="cpu",
                 seed: int | None = None) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        if len(self.batch_size) != 1:
            raise ValueError(f"batch_size must be one dim [B], got {list(self.batch_size)}")
        if combine not in COMBINE:
            raise ValueError(f"task.combine={combine!r}: choose one of {COMBINE}")
        if not actions:
            raise ValueError("task.actions is empty: give the eye-rotation changes in px, e.g. [-2,-1,0,1,2]")
        if pairs_per_depth < 1 or pair_period < 1:
            raise ValueError(f"task.pairs_per_depth={pairs_per_depth} and task.pair_period={pair_period} must be ≥ 1")
        if set(coder.scales) != set(retina.scales):
            raise ValueError(f"coder scales {coder.scales} differ from retina scales {list(retina.scales)}")
        geometry = source.geometry
        self.source, self.geometry, self.retina, self.coder = source, geometry, retina, coder
        self.actions = torch.as_tensor(list(actions), dtype=torch.float32, device=self.device)
        self.depths = [float(d) for d in depths]
        self.pairs_per_depth, self.pair_period = int(pairs_per_depth), int(pair_period)
        self.start_shift, self.start_jitter, self.max_shift = float(start_shift), float(start_jitter), float(max_shift)
        self.combine, self.learn_coder = combine, bool(learn_coder)
        self.view = retina.view_size
        self._ranges = {}
        for d in self.depths:  # every window position this env can need must fit: fail now, not mid-run
            for t in range(geometry.frames - 1):
                (ul, uh), (vl, vh) = window_range(geometry, d, t, self.view, 0.0, self.max_shift)
                if ul > uh or vl > vh:
                    raise ValueError(
                        f"at depth {d} m, frame {t}: no position of the {self.view} px window lies on the object and "
                        f"leaves room for shifts up to {self.max_shift:.1f} px in a {geometry.camera.width}×"
                        f"{geometry.camera.height} px frame; enlarge task.object_size or the camera, or narrow the depths")
                self._ranges[(d, t)] = ((ul, uh), (vl, vh))

        b = self.batch_size
        nf = self._n_features()
        self.observation_spec = Composite(
            pooled_activity=Unbounded((*b, nf), device=self.device),
            reconstruction_error=Unbounded((*b, len(coder.scales)), device=self.device),
            depth=Unbounded((*b, 1), device=self.device),
            target_shift=Unbounded((*b, 1), device=self.device),
            shift=Unbounded((*b, 1), device=self.device),
            retinal_disparity=Unbounded((*b, 1), device=self.device),
            iteration=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.action_spec = Categorical(len(self.actions), shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)
        self.full_done_spec = Composite(
            done=Categorical(2, (*b, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (*b, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (*b, 1), dtype=torch.bool, device=self.device),
            shape=b,
            device=self.device,
        )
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
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng.manual_seed(int(seed))

    def _randint(self, lo: int, hi: int) -> int:
        """Uniform integer in ``[lo, hi]`` from the env's generator."""
        return int(torch.randint(lo, hi + 1, (1,), generator=self.rng).item())

    def _new_scene(self, i: int) -> None:
        """A new scene (textures) for env ``i`` at its current depth: its whole sweep, from the source."""
        rng = np.random.default_rng(self._randint(0, 2**31 - 1))
        sweep = self.source.new_scene(float(self._depth[i]), rng)
        self._frames[i] = torch.from_numpy(sweep).to(self.device)

    def _new_pairs(self, mask: torch.Tensor) -> None:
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
            self._pair[i], self._u[i], self._v[i] = t, self._randint(ul, uh), self._randint(vl, vh)
            self._target[i] = self.geometry.camera.shift_px(self.geometry.baseline, d)
            jitter = (2 * torch.rand((), generator=self.rng).item() - 1) * self.start_jitter
            self._shift[i] = min(max(self.start_shift + jitter, 0.0), self.max_shift)
            self._iteration[i] = 0
        self._started = True

    _STATE = ("_frames", "_depth_index", "_pair_count", "_pair", "_u", "_v", "_depth", "_target", "_shift", "_iteration")

    def get_state(self) -> dict:
        """The current scenes (their rendered sweeps), pairs and eye rotations, and the generator's state."""
        return {**{k: getattr(self, k).clone() for k in self._STATE}, "started": self._started,
                "rng": self.rng.get_state()}

    def set_state(self, state: dict) -> None:
        for k in self._STATE:
            setattr(self, k, state[k].clone().to(self.device))
        self._started = bool(state["started"])
        self.rng.set_state(state["rng"])

    def views(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The current ``(B, S, S)`` windows of frame ``t`` (centred at ``u``) and frame ``t+1`` (at ``u − q``)."""
        k = self.geometry.frames
        flat = self._frames.view(-1, *self._frames.shape[2:])
        idx = torch.arange(self.batch_size[0], device=self.device) * k + self._pair
        half = self.view // 2
        x0 = (self._u - half).float()
        y0 = self._v - half
        first = crop_views(flat, idx, x0, y0, self.view)
        second = crop_views(flat, idx + 1, x0 - self._shift, y0, self.view)
        return first, second

    def _observe(self, learn: bool) -> TensorDict:
        first, second = self.views()
        pooled, errors = self.encode(first, second, learn)
        return TensorDict(
            {
                "pooled_activity": pooled,
                "reconstruction_error": errors,
                "depth": self._depth.unsqueeze(-1).clone(),
                "target_shift": self._target.unsqueeze(-1).clone(),
                "shift": self._shift.unsqueeze(-1).clone(),
                "retinal_disparity": (self._target - self._shift).unsqueeze(-1),
                "iteration": self._iteration.unsqueeze(-1).clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # --- TorchRL hooks -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size)
        else:
            mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        self._new_pairs(mask)
        out = self._observe(learn=False)
        f = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": f, "terminated": f.clone(), "truncated": f.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        a = tensordict.get("action").reshape(self.batch_size).long()
        self._shift = (self._shift + self.actions[a]).clamp(0.0, self.max_shift)
        self._iteration = self._iteration + 1
        out = self._observe(learn=self.learn_coder)
        out.set("reward", -out.get("reconstruction_error").sum(-1, keepdim=True))
        trunc = (self._iteration >= self.pair_period).unsqueeze(-1)
        out.update({"done": trunc, "terminated": torch.zeros_like(trunc), "truncated": trunc.clone()})
        return out
