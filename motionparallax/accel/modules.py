"""The native implementations behind the reference modules' interfaces.

Each class here subclasses a reference class of :mod:`motionparallax.coding`, :mod:`motionparallax.agent` or
:mod:`motionparallax.envs` and overrides only the methods it runs natively, where it can (float32 on the CPU,
the kernel or the operators built), calling the reference method elsewhere:

    NativeRetina                  patches cut and normalised in one kernel pass; crops (shifted, scaled) by
                                  the kernel
    NativeSparseCoder             matching pursuit and its learning step in the C kernel (sparse codes)
    NativeMultiScaleCoder         retina → coder → learning step in one operator call (``code_views``)
    NativeFeatureScaler           the running statistics' update in one operator call
    NativeNaturalActorCriticLoss  the NAC recurrences in one operator call
    NativeVergenceEnv             the shift source's crops and coding in one call; the env's part of the
                                  one-call training step (:mod:`motionparallax.accel.step`)
    NativeParallaxEnv             sideways parallax's and looming's part of the same one-call step (frame t,
                                  frame t + 1)

They add no parameters, buffers or constructor arguments, so their ``state_dict`` is the reference class's
and :func:`motionparallax.accel.accelerate` can give an existing module its native class in place.  Their
``backend`` is ``"auto"`` (native where it runs, else the reference method) or ``"native"`` (the coder
refuses, with the reason, to run otherwise).  The kernel is :mod:`motionparallax.accel.kernel`, the
operators :mod:`motionparallax.accel.operators`.
"""

from __future__ import annotations

import torch

from motionparallax.accel import check_backend, kernel
from motionparallax.accel import operators as ops
from motionparallax.agent.features import FeatureScaler
from motionparallax.agent.nac import NaturalActorCriticLoss
from motionparallax.coding.coder import _EPS, MultiScaleCoder, SparseCode, SparseCoder
from motionparallax.coding.coder import matching_pursuit as torch_pursuit
from motionparallax.coding.retina import Retina
from motionparallax.envs.parallax import ParallaxEnv
from motionparallax.envs.vergence import ActiveCodingMixin, VergenceEnv
from motionparallax.sources.image_bank import crop_views as torch_crop_views


def crop_views(
    images: torch.Tensor,
    index: torch.Tensor,
    x0: torch.Tensor,
    y0: torch.Tensor,
    size: int,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`motionparallax.sources.image_bank.crop_views` by the kernel where it runs (float32 CPU bank),
    written into ``out`` when it fits; the reference crop elsewhere."""
    if kernel.supports(images, images) and kernel.load() is not None:
        xf = torch.floor(x0)
        return kernel.crop(images, index, xf.long(), y0.long(), x0 - xf, size, out)
    return torch_crop_views(images, index, x0, y0, size, out)


def _kernel_runs(x: torch.Tensor, dictionary: torch.Tensor, backend: str) -> bool:
    """Whether ``backend`` means the C kernel for these tensors (raises when ``native`` cannot run)."""
    if backend == "torch":
        return False
    if kernel.supports(x, dictionary) and kernel.load() is not None:
        return True
    if backend == "native":
        why = (
            kernel.unavailable_reason()
            if kernel.supports(x, dictionary)
            else f"it takes float32 CPU tensors of at most {kernel.MAX_DIM} dimensions"
        )
        raise RuntimeError(f"coder.backend=native cannot run here: {why}; use coder.backend=auto or torch")
    return False


def matching_pursuit(
    x: torch.Tensor, dictionary: torch.Tensor, k: int, gram: torch.Tensor | None = None, backend: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`motionparallax.coding.coder.matching_pursuit` with ``backend``: ``"native"`` (the C kernel;
    float32 on the CPU), ``"torch"`` (the reference), or ``"auto"``: native where it can run.  Both make
    the same picks; coefficients and residuals agree to float rounding."""
    check_backend(backend)
    if gram is None:
        gram = dictionary @ dictionary.T
    lead = x.shape[:-1]
    flat = x.reshape(-1, x.shape[-1])
    if not _kernel_runs(flat, dictionary, backend):
        return torch_pursuit(x, dictionary, k, gram)
    code = kernel.encode(flat, dictionary, k, gram, group=1)
    return code.coefficients().reshape(*lead, -1), code.residual().reshape(*lead, -1)


class NativeRetina(Retina):
    """:class:`~motionparallax.coding.retina.Retina` with the kernel's patch pass (the pyramid as two GEMMs,
    then cut + normalise + left|right in one pass) and crops, on float32 CPU views."""

    backend = "auto"

    def binocular(self, both: torch.Tensor, name: str) -> torch.Tensor:
        if kernel.supports(both, both) and kernel.load() is not None:
            spec = self.scales[name]
            return kernel.binocular_patches(self.reduce(both, name), spec.patch, spec.stride, _EPS)
        return super().binocular(both, name)

    def crop(
        self,
        images: torch.Tensor,
        index: torch.Tensor,
        x0: torch.Tensor,
        y0: torch.Tensor,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return crop_views(images, index, x0, y0, self.view_size, out)

    def crop_scaled(
        self,
        images: torch.Tensor,
        index: torch.Tensor,
        cx: torch.Tensor,
        cy: torch.Tensor,
        scale: torch.Tensor,
        about: tuple[float, float],
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if (
            images.device.type == "cpu"
            and images.dtype == torch.float32
            and not images.requires_grad
            and self.view_size <= kernel.MAX_VIEW
            and kernel.load() is not None
        ):
            return kernel.crop_scaled(images, index, cx, cy, scale, about, self.view_size, out)
        return super().crop_scaled(images, index, cx, cy, scale, about, out)


class NativeSparseCode(SparseCode):
    """A :class:`~motionparallax.coding.coder.SparseCode` kept in the kernel's sparse form (``kernel``, a
    :class:`~motionparallax.accel.kernel.NativeCode`); the dense ``coefficients`` and ``residual`` are built on
    first access."""

    __slots__ = ("kernel", "_shape")

    def __init__(
        self, error: torch.Tensor, pooled: torch.Tensor, code: kernel.NativeCode, shape: tuple[int, ...]
    ) -> None:
        super().__init__(None, None, error, pooled)
        self.kernel, self._shape = code, shape  # shape: (*B, P, D) of the input, to shape the lazily built tensors

    @property
    def coefficients(self) -> torch.Tensor:
        if self._coefficients is None:
            *lead, _ = self._shape
            self._coefficients = self.kernel.coefficients().reshape(*lead, -1)
        return self._coefficients

    @property
    def residual(self) -> torch.Tensor:
        if self._residual is None:
            self._residual = self.kernel.residual().reshape(self._shape)
        return self._residual


class NativeSparseCoder(SparseCoder):
    """:class:`~motionparallax.coding.coder.SparseCoder` whose picks run in the C kernel (float32 CPU, rows of at
    most :data:`~motionparallax.accel.kernel.MAX_DIM`): codes come back as :class:`NativeSparseCode`, and the
    learning step sums the gradient over each patch's k picks only (k·D instead of N·D multiply-adds), steps
    and renormalises only the atoms some code picked and recomputes only their Gram rows and columns."""

    backend = "auto"

    def forward(self, x: torch.Tensor, corr: torch.Tensor | None = None) -> SparseCode:
        if x.shape[-1] != self.atom_dim or not _kernel_runs(x, self.dictionary, self.backend):
            return super().forward(x, corr)
        lead, p = x.shape[:-2], x.shape[-2]
        flat_corr = None if corr is None else corr.reshape(-1, self.n_atoms)
        nc = kernel.encode(x.reshape(-1, self.atom_dim), self.dictionary, self.k, self.gram, group=p, corr=flat_corr)
        error = (nc.residual_energy / (nc.signal_energy + _EPS)).reshape(*lead, p).mean(-1)
        return NativeSparseCode(error, nc.pooled.reshape(*lead, self.n_atoms), nc, tuple(x.shape))

    @torch.no_grad()
    def learn(self, x: torch.Tensor, code: SparseCode) -> None:
        sparse = getattr(code, "kernel", None)
        if sparse is None:  # a dense code (the torch loop made it)
            return super().learn(x, code)
        rows = sparse.x.shape[0]
        gsum = kernel.gradient_sum(sparse, _EPS)  # −grad · rows / 2
        moved = kernel.step_atoms(self.dictionary, gsum, 2.0 * self.lr / rows, _EPS)
        if self._gram_fits():
            kernel.refresh_gram(self.dictionary, self.gram, moved)  # the moved atoms' rows and columns
        else:
            self._refresh_gram()


class NativeMultiScaleCoder(MultiScaleCoder):
    """:class:`~motionparallax.coding.coder.MultiScaleCoder` whose :meth:`code_views` is the ``code_views``
    operator — retina, every scale's coding and learning step in one call — for a :class:`NativeRetina` and
    :class:`NativeSparseCoder` scales (not ``backend="torch"``) on float32 CPU tensors."""

    backend = "auto"
    _coding_key: tuple | None = None
    _coding: ops.CodingArgs | None = None

    def coding(self, retina, combine: str) -> ops.CodingArgs | None:
        """The operators' :class:`~motionparallax.accel.operators.CodingArgs` for ``retina`` and this coder, or
        None where they cannot code for them; asked again only when the retina, the scales' coders, their
        classes, k, atoms or Gram matrices are other objects than last time (a load, a move to another device).
        The key holds the objects themselves, so no id is reused while it is kept."""
        coders = self.coders.values()
        key = (
            retina,
            type(retina),
            combine,
            *(x for c in coders for x in (c, type(c), c.backend, c.k, c.dictionary, c.gram)),
        )
        old = self._coding_key
        if old is None or len(old) != len(key) or any(a is not b for a, b in zip(old, key)):
            ok = (
                isinstance(retina, NativeRetina)
                and all(isinstance(c, NativeSparseCoder) and c.backend != "torch" for c in coders)
                and ops.can_code(retina, self)
            )
            self._coding_key, self._coding = key, ops.CodingArgs.of(retina, self, combine) if ok else None
        return self._coding

    def code_views(
        self, retina, left: torch.Tensor, right: torch.Tensor | None, learn: bool, combine: str
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        coding = self.coding(retina, combine)
        if coding is None:
            return None
        views = left if right is None else torch.cat([left, right], 0)
        if (
            views.dim() == 3
            and views.shape[0] % 2 == 0
            and views.shape[-1] == views.shape[-2] == retina.view_size
            and views.dtype == torch.float32
            and views.is_contiguous()
        ):
            return ops.code_views(views, coding, learn)
        return None

    def code_shared(
        self, retina, first: torch.Tensor, second: torch.Tensor, which: torch.Tensor, combine: str, prepared=None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        coding = self.coding(retina, combine)
        if coding is None or not _views_fit(retina, first, second):
            return None
        return ops.code_shared(first, second, which.to(torch.long).contiguous(), coding, prepared)

    def prepare_shared(self, retina, first: torch.Tensor, combine: str) -> list[torch.Tensor] | None:
        coding = self.coding(retina, combine)
        if coding is None or not _views_fit(retina, first):
            return None
        return ops.prepare_shared(first, coding)


def _views_fit(retina, *views: torch.Tensor) -> bool:
    """Whether ``views`` are ``(V, S, S)`` contiguous float32 views of the retina's size (what the operators take)."""
    s = retina.view_size
    return all(
        v.dim() == 3 and v.shape[-1] == v.shape[-2] == s and v.dtype == torch.float32 and v.is_contiguous()
        for v in views
    )


class NativeFeatureScaler(FeatureScaler):
    """:class:`~motionparallax.agent.features.FeatureScaler` whose :meth:`update` of ``(B, F)`` float32 CPU
    pooled activity is one operator call (the same update, to float rounding)."""

    backend = "auto"

    @torch.no_grad()
    def update(self, pooled: torch.Tensor) -> None:
        if self.tracks_stats and pooled.dim() == 2 and pooled.dtype == torch.float32 and ops.can_act(self, self.mean):
            ops.stats_update(self, pooled)
            return
        super().update(pooled)


class NativeNaturalActorCriticLoss(NaturalActorCriticLoss):
    """:class:`~motionparallax.agent.nac.NaturalActorCriticLoss` whose :meth:`update` (the recurrences without
    autograd, what the fused step uses) runs in native loops for ``(B, F)`` float32 CPU tensors."""

    backend = "auto"

    @torch.no_grad()
    def update(
        self,
        pooled: torch.Tensor,
        action: torch.Tensor,
        next_pooled: torch.Tensor,
        reward: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        theta = self.actor.weight
        if pooled.dim() != 2 or not ops.can_act(self.scaler, theta):
            return super().update(pooled, action, next_pooled, reward, features)
        alpha, beta, xi = (c * self.step_scale for c in (self.alpha, self.beta, self.xi))
        f = ops.features(self.scaler, pooled) if features is None else features
        d = ops.nac_update(
            self.scaler,
            f,
            action,
            next_pooled,
            reward,
            theta,
            self.natural_gradient,
            self.critic.module.weight,
            self.avg_reward,
            alpha,
            beta,
            xi,
            self.weight_decay,
        ).unbind()
        return {"td_error": d[0], "avg_reward": d[1], "entropy": d[2], "natural_gradient_norm": d[3]}


_NO_PHASE = torch.empty(0)  # pair_step's phase where the views have none


class NativeVergenceEnv(VergenceEnv):
    """:class:`~motionparallax.envs.vergence.VergenceEnv` whose observation crops the binocular pairs and codes
    them in one operator call (``code_pairs``) where its coder can (:meth:`NativeMultiScaleCoder.coding`)
    and the bank is on the CPU, and which offers its part of the one-call training step (:meth:`step_args`)."""

    backend = "auto"

    def _coding(self) -> ops.CodingArgs | None:
        coding = getattr(self.coder, "coding", None)
        if coding is None or self.bank.images.device.type != "cpu":
            return None
        return coding(self.retina, self.combine)

    def step_args(self) -> ops.EnvArgs | None:
        """The env's part of the arguments of ``pair_step`` (:mod:`motionparallax.accel.step`), or None where
        it cannot run (then the step calls :meth:`step_arrays`): not for a subclass that moves, observes or
        steps otherwise (it keeps its own Python methods)."""
        cls = type(self)
        if (
            cls._move is not VergenceEnv._move
            or cls.observe_arrays is not NativeVergenceEnv.observe_arrays
            or cls.step_arrays is not ActiveCodingMixin.step_arrays
        ):
            return None
        coding = self._coding()
        return None if coding is None else ops.EnvArgs(self, coding)

    def _right_index(self) -> torch.Tensor:
        """The right eye's images: the left eye's, or their copies ``right_offset`` on (a blurred or misaligned
        eye)."""
        return self._index + self.right_offset if self.right_offset else self._index

    def pair_args(self) -> list:
        """``pair_step``'s env arguments (:class:`~motionparallax.accel.operators.EnvArgs`): the views from image
        ``index`` and the right eye's image of it, the second at ``x0 + disparity − vergence``."""
        return [
            self.bank.images,
            self._index,
            self._right_index(),
            self._x0,
            self._y0,
            self._disparity,
            self._vergence,
            self._iteration,
            self.actions,
            -self.max_vergence,
            self.max_vergence,
            self._period,
            self.bank.view,
            [],
            self._phase if self.subpixel_phase else _NO_PHASE,
        ]

    def pair_observation(self, pooled, errors, shift) -> dict[str, torch.Tensor]:
        """The observation :meth:`observe_arrays` makes, from ``pair_step``'s outputs (the env's state moved)."""
        return self._observation(pooled, errors, shift.view(-1))

    def observe_arrays(self, learn: bool) -> dict[str, torch.Tensor]:
        coding = self._coding()
        if coding is None:
            return super().observe_arrays(learn)
        retinal = self._disparity - self._vergence  # crop and code in one native call
        pooled, errors = ops.code_shifted_pairs(
            self.bank,
            self._index,
            self._x0,
            self._y0,
            retinal,
            coding,
            learn,
            self._right_index(),
            self._phase if self.subpixel_phase else None,
        )
        return self._observation(pooled, errors, retinal)


class NativeParallaxEnv(ParallaxEnv):
    """:class:`~motionparallax.envs.parallax.ParallaxEnv` that offers its part of the one-call training step
    (:meth:`step_args`): sideways, frame ``t``'s window at ``u`` and frame ``t + 1``'s at ``u − q`` (the crop of
    :meth:`views`: whole-pixel rows, the second window's column interpolated); forward (looming), frame ``t + 1``'s
    window scaled by ``1 + q/R`` about the focus of expansion and both turned outward.  ``pair_step`` crops and
    codes them with the operators the Python step calls, so both steps compute the same numbers."""

    backend = "auto"

    def step_args(self) -> ops.EnvArgs | None:
        """The env's part of ``pair_step``'s arguments, or None where it cannot run (then the step calls
        :meth:`step_arrays`): frames off the CPU, a coder the operator cannot run (which includes a retina other
        than :class:`NativeRetina`, whose scaled crop the operator's is), or a subclass that moves, observes or steps
        otherwise."""
        cls = type(self)
        if (
            self._frames.device.type != "cpu"
            or cls._move is not ParallaxEnv._move
            or cls.observe_arrays is not ParallaxEnv.observe_arrays
            or cls.views is not ParallaxEnv.views
            or cls.step_arrays is not ActiveCodingMixin.step_arrays
        ):
            return None
        coding = getattr(self.coder, "coding", None)
        if coding is None or not self._frames.is_contiguous():
            return None
        coding = coding(self.retina, self.combine)
        return None if coding is None else ops.EnvArgs(self, coding)

    def pair_args(self) -> list:
        """Frame ``t`` (``index``) and ``t + 1`` of each eye's sweep, the first window's corner ``(u − S/2,
        v − S/2)``, base 0 and the state ``q`` (the second window at ``u − S/2 − q``; forward, scaled by ``1 + q/R``
        about the focus), clipped to ``[0, max_shift]``."""
        k, half = self.geometry.frames, self.view // 2
        flat = self._frames.view(-1, *self._frames.shape[2:])
        index = torch.arange(self.batch_size[0], device=self.device) * k + self._pair
        zero = self.__dict__.get("_zero_base")
        if zero is None or zero.shape != self._shift.shape:
            zero = self.__dict__["_zero_base"] = torch.zeros_like(self._shift)
        return [
            flat,
            index,
            index + 1,
            self._u - half,
            self._v - half,
            zero,
            self._shift,
            self._iteration,
            self.actions,
            0.0,
            self.max_shift,
            self._period,
            self.view,
            [*self.geometry.focus, float(self.geometry.edge_radius)] if self.geometry.forward else [],
            _NO_PHASE,
        ]

    def pair_observation(self, pooled, errors, shift) -> dict[str, torch.Tensor]:
        """The observation :meth:`observe_arrays` makes, from ``pair_step``'s outputs (the env's state moved)."""
        return self._observation(pooled, errors)
