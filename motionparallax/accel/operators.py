"""The training step's hot path as torch operators (``csrc/step.cpp``), compiled on first use.

At one eye a training step's arithmetic takes less time than dispatching the few dozen tensor ops the
Python modules spell it with (README "Speed"), so the step's parts are also written as four operators:

    code_views      views → retina → matching pursuit → the dictionary's step, every scale in one call
    policy_sample   pooled activity → features → Gibbs policy → a sampled action (torch's own draw)
    nac_update      the natural actor-critic recurrences (table 2.1)
    stats_update    the feature statistics' running mean and variance

registered as ``torch.ops.motionparallax.*``, plus ``code_pairs`` (the shift source's crops and
``code_views`` in one call) and ``pair_step`` (a whole training step of the vergence task, of sideways
parallax or of looming).  They do what :mod:`motionparallax.coding.retina`, :mod:`~motionparallax.coding.coder`,
:mod:`~motionparallax.agent.features` and :mod:`~motionparallax.agent.nac` do, which stay the reference
(``tests/test_native_step.py`` compares them); the accelerated modules of :mod:`motionparallax.accel.modules`
and the native step (:mod:`motionparallax.accel.step`) call them where they can run — float32 on the CPU —
and the reference modules' methods elsewhere.  The library is built with the C++ compiler against the
installed torch's headers (``-march=native``, cached per source, torch and CPU in the same private cache
as the kernel, :mod:`motionparallax.accel.build_cache`); where that fails, :func:`unavailable_reason` says
why and :mod:`motionparallax.accel` warns once.  ``MOTIONPARALLAX_NATIVE=0`` turns it off with the kernel.

The operators take long positional argument lists; they are built once as :class:`CodingArgs`,
:class:`AgentArgs` and :class:`EnvArgs` and flattened here only, in the order of ``csrc/step.cpp``'s schemas.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from motionparallax.accel import kernel
from motionparallax.accel.build_cache import BuildError, cached_build, compiler_identity
from motionparallax.agent.features import SCALINGS

SOURCE = kernel.SOURCE.parent / "step.cpp"
FLAGS = ["-O3", "-march=native", "-shared", "-fPIC", "-std=c++20", "-Wno-psabi"]
OPENMP_PROBE = kernel.SOURCE.parent / "openmp_probe.cpp"

_loaded = False
_error: str | None = None


def _torch_runs_gnu_openmp() -> bool:
    """Whether torch's OpenMP runtime in this process is GNU's (a ``libgomp`` is mapped, Linux): the one a GCC build
    with ``-fopenmp`` links, so that the library shares torch's pool instead of starting a second runtime."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return False
    return any(Path(line.split()[-1]).name.startswith("libgomp") for line in maps.splitlines() if "/" in line)


def _openmp_flags(cxx: str) -> list[str]:
    """``["-fopenmp"]`` where the library can run ATen's ``parallel_for`` (inline in its headers) and the C
    kernel's jobs (``mp_set_runner``) on torch's own OpenMP pool: torch runs GNU OpenMP, the compiler is GCC (clang
    links its own libomp) and builds a probe with ``-fopenmp`` (once, cached).  Else ``[]``: ``parallel_for`` runs
    serially and the jobs on threads of their own, as before session 18."""
    if not _torch_runs_gnu_openmp() or "Free Software Foundation" not in compiler_identity(cxx):
        return []
    command = [cxx, "-fopenmp", "-shared", "-fPIC", str(OPENMP_PROBE)]
    try:
        cached_build("openmp-probe.so", OPENMP_PROBE.read_bytes() + " ".join(command).encode(), command)
    except BuildError:
        return []
    return ["-fopenmp"]


def _compile(cxx: str) -> str:
    root = Path(torch.__file__).resolve().parent  # what torch.utils.cpp_extension.include_paths() names, without
    includes = [f"-I{root / 'include'}", f"-I{root / 'include' / 'torch' / 'csrc' / 'api' / 'include'}"]  # setuptools
    libdir = str(root / "lib")
    abi = f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"
    openmp = _openmp_flags(cxx)
    command = [
        cxx,
        *FLAGS,
        *openmp,
        abi,
        *includes,
        str(SOURCE),
        "-x",
        "c",
        str(kernel.SOURCE),
        "-x",
        "none",
        f"-L{libdir}",
        "-lc10",
        "-ltorch_cpu",
        f"-Wl,-rpath,{libdir}",
        "-Wl,-Bsymbolic",
        "-lpthread",
        "-lm",
    ]
    key = (
        SOURCE.read_bytes()
        + kernel.SOURCE.read_bytes()
        + " ".join(command).encode()
        + torch.__version__.encode()
        + kernel._cpu_signature()
    )
    name = "mp-step.so" if openmp else "mp-step-serial.so"
    try:
        return str(cached_build(name, key, command))
    except BuildError:  # a compiler without -march=native for this CPU: the portable build
        command = [f for f in command if f != "-march=native"]
        return str(cached_build(name.replace(".so", "-portable.so"), key, command))


def load() -> bool:
    """Whether the operators are registered (built and loaded at most once a process; where they cannot be,
    :func:`unavailable_reason` says why and a warning said so once)."""
    global _loaded, _error
    if _loaded or _error is not None:
        return _loaded
    if kernel.turned_off():
        _error = "MOTIONPARALLAX_NATIVE=0 turns it off"
        return False
    cxx = kernel.find_compiler("CXX", ("c++", "g++", "clang++"))
    try:
        if cxx is None:
            raise BuildError("no C++ compiler found (install g++, or set CXX)")
        torch.ops.load_library(_compile(cxx))
    except (OSError, BuildError, RuntimeError) as e:
        _error = str(e)
        kernel.warn_unavailable(
            "the native training step",
            _error,
            "training runs the Python step, about 2-3x slower at B = 1 (the feature "
            "statistics, NAC updates and one-call coding run as torch ops)",
        )
        return False
    _loaded = True
    return True


def unavailable_reason() -> str | None:
    load()
    return _error


def can_code(retina, coder) -> bool:
    """Whether :func:`code_views` can code for this retina and multi-scale coder (CPU float32, the scales the
    retina has, one k and one N for every scale) and the operators are loaded.  It does not ask whether the
    modules are the accelerated ones: :class:`~motionparallax.accel.modules.NativeMultiScaleCoder` does."""
    if list(coder.scales) != list(retina.scales):
        return False
    coders = list(coder.coders.values())
    if len({c.k for c in coders}) != 1 or len({c.n_atoms for c in coders}) != 1:
        return False  # the operator takes one k and one N for every scale
    for c in coders:
        if (
            not kernel.supports(c.dictionary, c.dictionary)
            or c.gram.shape != (c.n_atoms, c.n_atoms)
            or not c.gram.is_contiguous()
            or not c.dictionary.is_contiguous()
        ):
            return False
    return load()


def _ops():
    """``torch.ops.motionparallax``, built and loaded first; raises with the reason where it cannot be."""
    if not load():
        raise RuntimeError(f"the native step is unavailable: {_error}")
    return torch.ops.motionparallax


@dataclass
class CodingArgs:
    """The coder's part of the coding operators' arguments, built once for a retina, a multi-scale coder and a
    way of combining the scales' pooled activity (:meth:`of`): the pyramids, atoms, Gram matrices, windows,
    strides, patch, k and concatenated pooling.  The scales' learning rates (a schedule changes them) and
    ``learn`` are read at each call (:meth:`flat`).  The tensors are the modules' own: the operators step
    the atoms and Gram matrices in place."""

    pyramids: list[torch.Tensor]
    dictionaries: list[torch.Tensor]
    grams: list[torch.Tensor]
    windows: list[int]
    strides: list[int]
    patch: int
    k: int
    coders: list  # the scales' SparseCoders, for their current learning rates
    concat: bool

    @classmethod
    def of(cls, retina, coder, combine: str) -> CodingArgs:
        names = list(retina.scales)
        coders = [coder.coders[s] for s in names]
        specs = [retina.scales[s] for s in names]
        return cls(
            [getattr(retina, f"pyramid_{s}") for s in names],
            [c.dictionary for c in coders],
            [c.gram for c in coders],
            [sp.window for sp in specs],
            [sp.stride for sp in specs],
            retina.patch,
            coders[0].k,
            coders,
            combine == "concat",
        )

    def flat(self, learn: bool) -> list:
        """The arguments in the operators' order (``pyramids … lrs, learn, concat``)."""
        return [
            self.pyramids,
            self.dictionaries,
            self.grams,
            self.windows,
            self.strides,
            self.patch,
            self.k,
            [c.lr for c in self.coders],
            bool(learn),
            self.concat,
        ]


def _scaling(scaler) -> tuple:
    """The feature scaler's settings as the operators take them (``SCALINGS``' index is the C++ enum)."""
    return SCALINGS.index(scaler.scaling), scaler.transform == "sqrt", scaler.gain, scaler.bias, scaler.eps


@dataclass
class AgentArgs:
    """The agent's part of ``pair_step``'s arguments (:meth:`of`): the feature scaler's statistics and
    settings, θ, w, v and Ĵ (the modules' own tensors, updated in place) and, read at each call
    (:meth:`flat`), the step sizes α, β, ξ with the schedule's scale and the weight decay."""

    scaler: object
    loss: object
    mean: torch.Tensor
    var: torch.Tensor
    scaling: tuple
    theta: torch.Tensor
    w: torch.Tensor
    v: torch.Tensor
    avg_reward: torch.Tensor

    @classmethod
    def of(cls, agent) -> AgentArgs:
        loss = agent.loss
        return cls(
            agent.scaler,
            loss,
            agent.scaler.mean,
            agent.scaler.var,
            _scaling(agent.scaler),
            loss.actor.weight,
            loss.natural_gradient,
            loss.critic.module.weight,
            loss.avg_reward,
        )

    def current(self, agent) -> bool:
        """Whether these are still ``agent``'s tensors (not after θ or the statistics were replaced)."""
        return (
            self.scaler is agent.scaler
            and self.loss is agent.loss
            and self.mean is agent.scaler.mean
            and self.theta is agent.loss.actor.weight
        )

    def flat(self) -> list:
        loss, c = self.loss, self.loss.step_scale
        return [
            self.mean,
            self.var,
            *self.scaling,
            self.theta,
            self.w,
            self.v,
            self.avg_reward,
            loss.alpha * c,
            loss.beta * c,
            loss.xi * c,
            loss.weight_decay,
        ]


@dataclass
class EnvArgs:
    """An env's part of ``pair_step``'s arguments: what its ``pair_args()`` returns at each call (the env replaces
    its state tensors on reset; the operator moves the eye state and the iteration in place) — images, the two
    views' image indices, the first view's corner, the base the state is taken from (the second view lies at
    ``x0 + base − state``), the state, the iteration, actions, the state's clip, the period, the view size and
    ``forward`` (``[]``; forward motion ``[focus x, focus y, R]``: the second view scaled by ``1 + state/R`` about
    the focus, both turned outward) — and its coder's :class:`CodingArgs`."""

    env: object
    coding: CodingArgs

    def flat(self) -> list:
        return [*self.env.pair_args(), *self.coding.flat(self.env.learn_coder)]


def code_shifted_pairs(
    bank,
    index: torch.Tensor,
    x0: torch.Tensor,
    y0: torch.Tensor,
    shift: torch.Tensor,
    coding: CodingArgs,
    learn: bool,
    second_index: torch.Tensor | None = None,
    phase: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`code_views` of the B binocular pairs of the shift source, cropped in the same call: the left
    views at ``(x0, y0)`` of ``bank`` image ``index``, the right ones at ``x0 + shift`` of image
    ``second_index`` (default ``index``; the right eye's own copy of each image for a blurred or misaligned eye)
    (``(B,)`` each; the crop of :meth:`ImageBank.crop`); ``phase`` ``(B,)`` moves both views by it
    (``task.subpixel_phase``).  Raises IndexError when a view leaves the bank."""
    second = index if second_index is None else second_index
    phase = torch.empty(0) if phase is None else phase.to(torch.float32).contiguous()
    return _ops().code_pairs(
        bank.images, index, second, x0, y0, shift.to(torch.float32), bank.view, [], phase, *coding.flat(learn)
    )


def code_views(views: torch.Tensor, coding: CodingArgs, learn: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(2B, S, S)`` views (B left, then B right) → pooled activity ``(B, F)`` and reconstruction error
    per scale ``(B, n_scales)``, with one learning step of every scale's dictionary when ``learn`` — what
    retina → coder → ``coder.learn`` do (see :func:`motionparallax.envs.vergence.encode_views`)."""
    return _ops().code_views(views, *coding.flat(learn))


def code_shared(
    first: torch.Tensor,
    second: torch.Tensor,
    which: torch.Tensor,
    coding: CodingArgs,
    prepared: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs that share their first views, coded without learning: pair ``m`` is ``first[which[m]]`` (``(U, S, S)``)
    with ``second[m]`` (``(M, S, S)``), ``which`` ``(M,)`` non-decreasing → pooled activity ``(M, F)`` and errors
    ``(M, n_scales)``, what :func:`code_views` gives for the stacked pairs (to float rounding: each first view's
    half of the correlations is computed once and added, so a pick on a near-tie can differ).  ``prepared``:
    :func:`prepare_shared` of these ``first`` views and dictionaries (their part is then not computed again)."""
    return _ops().code_shared(first, second, which, *coding.flat(False), list(prepared or []))


def prepare_shared(first: torch.Tensor, coding: CodingArgs) -> list[torch.Tensor]:
    """Each first view's reduced windows and half of the correlations, per scale, for :func:`code_shared` calls
    that pair the same ``first`` views with other second views (a fixation's actions); they hold for the
    dictionaries as they are now (code without learning in between)."""
    c = coding
    return _ops().prepare_shared(first, c.pyramids, c.dictionaries, c.windows, c.strides, c.patch)


def can_act(scaler, theta: torch.Tensor) -> bool:
    """Whether :func:`policy_sample` and :func:`nac_update` can run for this scaler and actor (CPU float32)."""
    mean = scaler.mean
    return (
        mean.device.type == "cpu"
        and mean.dtype == torch.float32
        and theta.device.type == "cpu"
        and theta.dtype == torch.float32
        and load()
    )


def features(scaler, pooled: torch.Tensor) -> torch.Tensor:
    """``scaler(pooled)`` (:class:`~motionparallax.agent.features.FeatureScaler`) for ``(B, F)`` pooled activity."""
    return _ops().scale_features(pooled.contiguous(), scaler.mean, scaler.var, *_scaling(scaler))


def policy_sample(scaler, theta: torch.Tensor, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, F)`` pooled activity → ``(B,)`` actions drawn from the Gibbs policy with torch's default generator
    (the draw ``torch.distributions.Categorical(logits=θf).sample()`` makes: ``argmax π/q``, ``q ~ Exp(1)``)
    and the features ``(B, F')`` they were drawn from.  π is computed here, not by torch's softmax, so where
    two of the ``π_a/q_a`` lie within float rounding of each other the pick may differ from torch's."""
    return _ops().policy_sample(pooled.contiguous(), scaler.mean, scaler.var, theta.detach(), *_scaling(scaler))


def nac_update(
    scaler,
    features: torch.Tensor,
    action: torch.Tensor,
    next_pooled: torch.Tensor,
    reward: torch.Tensor,
    theta: torch.Tensor,
    w: torch.Tensor,
    v: torch.Tensor,
    avg_reward: torch.Tensor,
    alpha: float,
    beta: float,
    xi: float,
    weight_decay: float,
) -> torch.Tensor:
    """The recurrences of table 2.1 in place on θ, w, v and Ĵ, for features ``(B, F')``, actions ``(B,)``, the
    next pooled activity ``(B, F)`` (scaled here as ``scaler`` does) and rewards ``(B, 1)``; returns
    (td_error, avg_reward, entropy, natural_gradient_norm) as one ``(4,)`` tensor (see
    :meth:`NaturalActorCriticLoss.update`)."""
    f = features.to(torch.float32).contiguous()
    return _ops().nac_update(
        f,
        action.reshape(-1).long().contiguous(),
        next_pooled.to(torch.float32).contiguous(),
        reward.reshape(-1, 1).to(torch.float32).contiguous(),
        scaler.mean,
        scaler.var,
        *_scaling(scaler),
        theta,
        w,
        v,
        avg_reward,
        alpha,
        beta,
        xi,
        weight_decay,
    )


def stats_update(scaler, pooled: torch.Tensor) -> None:
    """``scaler.update(pooled)`` for ``(B, F)`` pooled activity, in place."""
    _ops().stats_update(
        pooled.contiguous(), scaler.mean, scaler.var, scaler.count, scaler.transform == "sqrt", scaler.rate
    )


def pair_step(pooled: torch.Tensor, agent: AgentArgs, env: EnvArgs, update_stats: bool) -> list[torch.Tensor]:
    """``torch.ops.motionparallax.pair_step``: one whole training step of a task whose views are a pair (vergence,
    sideways parallax, looming) from the ``(B, F)`` pooled activity the policy acts on (see ``csrc/step.cpp`` and
    :meth:`motionparallax.accel.step.NativeStep.step`); with ``update_stats`` the feature statistics also take
    the next pooled activity.  Returns (action, pooled, errors, reward, base, state, shift, iteration, done,
    terminated, truncated, td_error, avg_reward, entropy, natural_gradient_norm), the (B, 1) ones after the move."""
    scaler = agent.scaler
    return _ops().pair_step(
        pooled.contiguous(), *agent.flat(), *env.flat(), scaler.count, scaler.rate, bool(update_stats)
    )


PROFILE_PARTS = ("crop", "pyramid", "patches", "correlations", "picks", "learning", "gram", "agent", "operators")


def profile(on: bool) -> dict[str, float]:
    """The seconds each part of the native operators took since the last call, and the clock turned ``on`` or
    off from now (``scripts/bench.py --profile``).  Parts: the views' crop, the Gaussian pyramid, the patches,
    the correlation GEMMs, matching pursuit's picks, the dictionary's learning step, the Gram rows, the
    agent (features, policy, NAC, statistics) — thread time: scales coded side by side add up — and
    ``operators``, the wall time of the operator calls (what a step spends outside them is Python)."""
    seconds = _ops().profile(bool(on)).tolist()
    return dict(zip(PROFILE_PARTS, seconds, strict=True))
