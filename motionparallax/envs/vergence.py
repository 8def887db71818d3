"""Vergence on the shift source (thesis chapter 2), as a batched TorchRL environment.

Each of the ``B`` eyes looks at an image; the left eye's window is fixed, the right eye sees the image
shifted by the input disparity ``d`` and its window moves with the vergence ``v``, so the retinal
disparity is ``d − v`` (section 2.2).  A stimulus (an image, a window position and a disparity) lasts
``stimulus_period`` actions (thesis: 10); its last step is flagged ``truncated`` and the next reset draws
a new one.  The views go through the retina and the sparse coder, which learns from every view it
encodes; the observation is the pooled activity of both scales and the reward is ``−Σ_scales e``
(eq. 2.15).

Disparity sign: ``d = x_left − x_right`` of the same scene point, positive when the point is seen
farther left in the right image.  Vergence follows the same sign: ``v = d`` fixates.

The env is written with the reference modules' methods; the crop-and-code in one native call (and the
whole training step's environment part) is :class:`~motionparallax.accel.modules.NativeVergenceEnv`, which
:mod:`motionparallax.accel` registers for this class.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from motionparallax.coding.coder import MultiScaleCoder
from motionparallax.coding.retina import Retina
from motionparallax.sources.image_bank import ImageBank

COMBINE = ("concat", "sum")


def combine_pooled(pooled: list[torch.Tensor], how: str) -> torch.Tensor:
    """Pooled activity of all scales → one feature vector: concatenated, or summed as in eq. 2.14."""
    return torch.cat(pooled, -1) if how == "concat" else torch.stack(pooled, 0).sum(0)


def feature_count(coder: MultiScaleCoder, combine: str) -> int:
    """Length of the pooled-activity vector: N atoms per scale, concatenated or summed over scales."""
    n = coder.coders[coder.scales[0]].n_atoms
    return n * len(coder.scales) if combine == "concat" else n


def encode_views(
    retina: Retina,
    coder: MultiScaleCoder,
    combine: str,
    left: torch.Tensor,
    right: torch.Tensor | None,
    learn: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, S, S)`` views (or ``left`` alone: ``(2B, S, S)``, both eyes stacked) → pooled activity ``(B, F)``
    and reconstruction error per scale ``(B, n_scales)``; with ``learn`` the coder takes one learning step.

    Where the coder does all of it in one call (:meth:`MultiScaleCoder.code_views`: an accelerated coder
    of :mod:`motionparallax.accel`) that call runs; else the retina, the coder and its learning step."""
    fused = coder.code_views(retina, left, right, learn, combine)
    if fused is not None:
        return fused
    patches = retina(left, right)
    codes = coder(patches)
    if learn:
        coder.learn(patches, codes)
    pooled = combine_pooled([codes[s].pooled for s in coder.scales], combine)
    errors = torch.stack([codes[s].error for s in coder.scales], -1)
    return pooled, errors


def encode_shared(
    retina: Retina,
    coder: MultiScaleCoder,
    combine: str,
    first: torch.Tensor,
    second: torch.Tensor,
    which: torch.Tensor,
    prepared=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`encode_views` of the pairs ``first[which[m]]`` with ``second[m]`` (``(U, S, S)``, ``(M, S, S)``,
    ``which`` ``(M,)`` non-decreasing), without learning: pooled activity ``(M, F)`` and errors ``(M, n_scales)``.
    Many eye states of one window (the evidence of a sweep's reading) share their first view; where the coder can
    (:meth:`MultiScaleCoder.code_shared`), that view's part of the coding is done once; ``prepared``: the coder's
    :meth:`~MultiScaleCoder.prepare_shared` of these ``first`` views, for several calls (or None)."""
    shared = coder.code_shared(retina, first, second, which, combine, prepared)
    if shared is not None:
        return shared
    return encode_views(retina, coder, combine, torch.cat([first[which], second], 0), None)


class ActiveCodingMixin:
    """Shared by the vergence and parallax envs: views → patches → codes → observation and reward.

    An env using it defines ``_begin(mask)`` (new stimuli for the masked eyes), ``_move(delta_px)`` (turn
    the eyes), ``observe_arrays(learn)`` (the observation as a dict of tensors), ``_period`` (actions per
    stimulus) and ``_STATE`` (its state tensors).
    """

    retina: Retina
    coder: MultiScaleCoder
    combine: str
    _STATE: tuple[str, ...] = ()

    def _n_features(self) -> int:
        return feature_count(self.coder, self.combine)

    def encode(self, left: torch.Tensor, right: torch.Tensor | None, learn: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return encode_views(self.retina, self.coder, self.combine, left, right, learn)

    def _check_common(self, retina: Retina, coder: MultiScaleCoder, actions, combine: str) -> None:
        """The checks every active-coding env makes of its arguments."""
        if len(self.batch_size) != 1:
            raise ValueError(f"batch_size must be one dim [B], got {list(self.batch_size)}")
        if combine not in COMBINE:
            raise ValueError(f"task.combine={combine!r}: choose one of {COMBINE}")
        if not actions:
            raise ValueError("task.actions is empty: give the eye's moves in px, e.g. [-2,-1,0,1,2]")
        if set(coder.scales) != set(retina.scales):
            raise ValueError(f"coder scales {coder.scales} differ from retina scales {list(retina.scales)}")

    def _make_specs(self, **obs) -> None:
        """Observation (pooled activity, reconstruction error per scale, plus ``obs``: name → dtype), discrete
        action, reward and done specs, all with the leading batch dims."""
        b, dev = self.batch_size, self.device
        self.observation_spec = Composite(
            pooled_activity=Unbounded((*b, self._n_features()), device=dev),
            reconstruction_error=Unbounded((*b, len(self.coder.scales)), device=dev),
            **{k: Unbounded((*b, 1), dtype=dt, device=dev) for k, dt in obs.items()},
            shape=b,
            device=dev,
        )
        self.action_spec = Categorical(len(self.actions), shape=b, device=dev)
        self.reward_spec = Unbounded((*b, 1), device=dev)
        flag = lambda: Categorical(2, (*b, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.full_done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=b, device=dev)

    def get_state(self) -> dict:
        """The current stimuli and eyes and the generator's state (for bit-exact resume)."""
        return {**{k: getattr(self, k).clone() for k in self._STATE}, "rng": self.rng.get_state()}

    def set_state(self, state: dict) -> None:
        for k in self._STATE:
            setattr(self, k, state[k].clone().to(self.device))
        self.rng.set_state(state["rng"])

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng.manual_seed(int(seed))

    def _observe(self, learn: bool) -> TensorDict:
        return TensorDict(self.observe_arrays(learn), batch_size=self.batch_size, device=self.device)

    def reset_arrays(self, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """New stimuli for the eyes in ``mask`` (``(B,)`` bool); returns every eye's observation with the
        done flags cleared (the plain-tensor core of ``_reset``)."""
        self._begin(mask)
        out = self.observe_arrays(learn=False)
        f = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": f, "terminated": f.clone(), "truncated": f.clone()})
        return out

    def step_arrays(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Turn the eyes by the actions' moves (``(B,)`` indices), code the new views (the coder learns) and
        return the next observation, the reward (eq. 2.15) and the done flags (the core of ``_step``)."""
        return self.step_moves(self.actions[action.reshape(self.batch_size).long()])

    def step_moves(self, move: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`step_arrays` with the eyes' moves in px (``(B,)`` floats) instead of action indices: the step of an
        eye that makes the policy's expected move (``agent.readout=mean``, evaluation), which lies between the
        action set's."""
        self._move(move.reshape(self.batch_size).to(self.actions.dtype))
        self._iteration = self._iteration + 1
        out = self.observe_arrays(learn=self.learn_coder)
        out["reward"] = -out["reconstruction_error"].sum(-1, keepdim=True)  # eq. 2.15
        trunc = (self._iteration >= self._period).unsqueeze(-1)
        out.update({"done": trunc, "terminated": torch.zeros_like(trunc), "truncated": trunc.clone()})
        return out

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size)
        else:
            mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        return TensorDict(self.reset_arrays(mask), batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        return TensorDict(self.step_arrays(tensordict.get("action")), batch_size=self.batch_size, device=self.device)


PHASE_MARGIN = 1.0  # px the bank's margin grows by with subpixel_phase: the right window lies up to φ < 1 further right


class VergenceEnv(ActiveCodingMixin, EnvBase):
    """Batched binocular vergence on shifted images.

    Args:
        bank: the :class:`ImageBank` of stimuli; its margin must cover ``max_disparity + max_vergence`` (and one
            pixel more with ``subpixel_phase``: the right window then lies up to a pixel further right).
        retina: the :class:`Retina`.
        coder: the :class:`MultiScaleCoder` (one coder per retina scale).

    Keyword Args:
        actions: the vergence changes in px that action indices map to (thesis: −2..2).
        max_disparity: input disparities are drawn from ``[−max_disparity, max_disparity]``.
        integer_disparity: draw whole-pixel disparities (thesis) instead of continuous ones.
        max_vergence: the vergence is clipped to ``[−max_vergence, max_vergence]``.
        stimulus_period: actions per stimulus (thesis: 10).
        random_center: window at a random position of the image (else the centre, as the thesis).
        combine: ``"concat"`` or ``"sum"`` (eq. 2.14) for the two scales' pooled activity.
        learn_coder: the coder learns from every view it encodes.
        batch_size: ``[B]``.
        device: torch device.
        seed: seeds the env's own ``torch.Generator``.
        right_offset: the right eye sees bank image ``index + right_offset`` (0: the left eye's image): a bank of
            ``n`` stimuli followed by their ``n`` right-eye versions (a blurred or misaligned eye) has ``n``.
        subpixel_phase: each stimulus moves both windows by one random sub-pixel phase ``φ ∈ [0, 1)`` (the left
            at ``x0 + φ``, the right at ``x0 + φ + d − v``).  Without it the left window is whole pixels and only the
            right one is interpolated, so its blur depends on the eye state: linear interpolation low-passes the
            view, a blurred patch is cheaper to code, and the coding cost is lowest a quarter to half a pixel off
            fixation — an optimum the policy learns (docs/vergence.md).  With it, the blur does not depend on the
            eye state on average and the cost is lowest at fixation.
    """

    def __init__(
        self,
        bank: ImageBank,
        retina: Retina,
        coder: MultiScaleCoder,
        *,
        actions=(-2, -1, 0, 1, 2),
        max_disparity: float = 10.0,
        integer_disparity: bool = True,
        max_vergence: float = 16.0,
        stimulus_period: int = 10,
        random_center: bool = True,
        combine: str = "concat",
        learn_coder: bool = True,
        batch_size=(1,),
        device="cpu",
        seed: int | None = None,
        right_offset: int = 0,
        subpixel_phase: bool = False,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self._check_common(retina, coder, actions, combine)
        if stimulus_period < 1:
            raise ValueError(f"task.stimulus_period={stimulus_period} must be ≥ 1")
        if bank.view != retina.view_size:
            raise ValueError(f"image bank crops {bank.view} px views, the retina needs {retina.view_size}")
        if bank.margin < max_disparity + max_vergence + (PHASE_MARGIN if subpixel_phase else 0.0):
            raise ValueError(
                "image bank margin must cover max_disparity + max_vergence (+ 1 px with task.subpixel_phase)"
            )
        self.bank, self.retina, self.coder = bank, retina, coder
        if not 0 <= right_offset < len(bank) or (right_offset and len(bank) != 2 * right_offset):
            raise ValueError(f"right_offset={right_offset}: a bank of {len(bank)} images holds 0 or n of 2n")
        self.right_offset = int(right_offset)
        self.stimuli = len(bank) - self.right_offset  # the images stimuli are drawn from
        self.actions = torch.as_tensor(list(actions), dtype=torch.float32, device=self.device)
        self.max_disparity, self.integer_disparity = float(max_disparity), bool(integer_disparity)
        self.max_vergence, self.stimulus_period = float(max_vergence), int(stimulus_period)
        self.random_center, self.combine, self.learn_coder = bool(random_center), combine, bool(learn_coder)
        self.override_disparity: torch.Tensor | None = None  # evaluation can set the next disparities
        self._views: torch.Tensor | None = None  # the crop buffer

        self._make_specs(
            disparity=torch.float32, vergence=torch.float32, retinal_disparity=torch.float32, iteration=torch.int64
        )
        b = self.batch_size
        n = b[0]
        z = lambda dtype=torch.float32: torch.zeros(n, dtype=dtype, device=self.device)  # noqa: E731
        self._index, self._x0, self._y0 = z(torch.long), z(torch.long), z(torch.long)
        self._disparity, self._vergence, self._iteration = z(), z(), z(torch.long)
        self.subpixel_phase = bool(subpixel_phase)
        self._phase = z()  # each eye's sub-pixel phase (0 without subpixel_phase)
        if self.subpixel_phase:
            self._STATE = (*type(self)._STATE, "_phase")
        self.rng = torch.Generator(device=self.device)
        self._set_seed(seed)

    def left_x(self) -> torch.Tensor:
        """The left windows' x (``(B,)`` floats): ``x0``, moved by the eye's phase with ``subpixel_phase``."""
        x = self._x0.to(self.bank.images.dtype)
        return x + self._phase if self.subpixel_phase else x

    def right_x(self, retinal: torch.Tensor) -> torch.Tensor:
        """The right windows' x at retinal disparity ``retinal`` (``(B,)``), summed as the crop sums it:
        ``x0 + (φ + retinal)`` with ``subpixel_phase``, else ``x0 + retinal``."""
        x = self._x0.to(self.bank.images.dtype)
        return x + (self._phase + retinal if self.subpixel_phase else retinal)

    def set_disparity(self, disparity: float | torch.Tensor) -> TensorDict:
        """Change the input disparity of the current stimuli in place (the tracking test of fig. 2.13);
        the vergence carries on from where it is.  Returns the new observation (no learning)."""
        self._disparity = (
            torch.as_tensor(disparity, dtype=torch.float32, device=self.device).expand(self.batch_size).clone()
        )
        return self._observe(learn=False)

    _STATE = ("_index", "_x0", "_y0", "_disparity", "_vergence", "_iteration")

    @property
    def _period(self) -> int:
        return self.stimulus_period

    def _move(self, delta: torch.Tensor) -> None:
        self._vergence = (self._vergence + delta).clamp(-self.max_vergence, self.max_vergence)

    def _begin(self, mask: torch.Tensor) -> None:
        """New stimuli (image, window, disparity) for the masked eyes; the vergence starts at 0."""
        idx = mask.nonzero().squeeze(-1)
        m = idx.numel()
        if m == 0:
            return
        dev = self.device
        img = torch.randint(self.stimuli, (m,), generator=self.rng, device=dev)
        x0, y0 = self.bank.sample_origins(img, self.random_center, self.rng)
        if self.override_disparity is not None:
            d = self.override_disparity.to(dev, torch.float32)[idx]
        elif self.integer_disparity:
            md = int(self.max_disparity)
            d = torch.randint(-md, md + 1, (m,), generator=self.rng, device=dev).float()
        else:
            d = (torch.rand(m, generator=self.rng, device=dev) * 2 - 1) * self.max_disparity
        if self.subpixel_phase:
            self._phase[idx] = torch.rand(m, generator=self.rng, device=dev)
        self._index[idx], self._x0[idx], self._y0[idx] = img, x0, y0
        self._disparity[idx] = d
        self._vergence[idx] = 0.0
        self._iteration[idx] = 0

    def observe_arrays(self, learn: bool) -> dict[str, torch.Tensor]:
        retinal = self._disparity - self._vergence
        two = lambda t: torch.cat([t, t])  # noqa: E731  the left views, then the right ones, in one crop
        x = torch.cat([self.left_x(), self.right_x(retinal)])  # as bank.crop; with a phase, both moved by it
        index = torch.cat([self._index, self._index + self.right_offset])
        views = self.retina.crop(self.bank.images, index, x, two(self._y0), out=self._views)
        self._views = views  # reused next step: the views live only inside this call
        pooled, errors = self.encode(views, None, learn)
        return self._observation(pooled, errors, retinal)

    def _observation(
        self, pooled: torch.Tensor, errors: torch.Tensor, retinal: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        return {
            "pooled_activity": pooled,
            "reconstruction_error": errors,
            "disparity": self._disparity.unsqueeze(-1).clone(),
            "vergence": self._vergence.unsqueeze(-1).clone(),
            "retinal_disparity": retinal.unsqueeze(-1),
            "iteration": self._iteration.unsqueeze(-1).clone(),
        }
