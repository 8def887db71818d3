"""The training step's hot path as torch operators (``csrc/step.cpp``), compiled on first use.

At one eye a training step's arithmetic takes less time than dispatching the few dozen tensor ops the
Python modules spell it with (README "Speed"), so the step's parts are also written as four operators:

    code_views      views → retina → matching pursuit → the dictionary's step, every scale in one call
    policy_sample   pooled activity → features → Gibbs policy → a sampled action (torch's own draw)
    nac_update      the natural actor-critic recurrences (table 2.1)
    stats_update    the feature statistics' running mean and variance

registered as ``torch.ops.motionparallax.*``.  They do what :mod:`.retina`, :mod:`.coder`,
:mod:`.features` and :mod:`.nac` do, which stay the reference (``tests/test_native_step.py`` compares
them); the envs and the fused step use them where they can run — float32 on the CPU, the native kernel
on, no ``coder.backend=torch`` — and the Python modules elsewhere.  The library is built with the C++
compiler against the installed torch's headers (``-march=native``, cached per source, torch and CPU in
the same private cache as the kernel, :mod:`.buildcache`); where that fails, :func:`unavailable_reason`
says why and everything runs in Python.  ``MOTIONPARALLAX_NATIVE=0`` turns it off with the kernel.
"""

from __future__ import annotations

from pathlib import Path

import torch

from motionparallax.accel import kernel as native
from motionparallax.accel.build_cache import BuildError, cached_build

SOURCE = native.SOURCE.parent / "step.cpp"
FLAGS = ["-O3", "-march=native", "-shared", "-fPIC", "-std=c++20", "-Wno-psabi"]

_loaded = False
_error: str | None = None


def _compile(cxx: str) -> str:
    root = Path(torch.__file__).resolve().parent  # what torch.utils.cpp_extension.include_paths() names, without
    includes = [f"-I{root / 'include'}", f"-I{root / 'include' / 'torch' / 'csrc' / 'api' / 'include'}"]  # setuptools
    libdir = str(root / "lib")
    abi = f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"
    command = [cxx, *FLAGS, abi, *includes, str(SOURCE), "-x", "c", str(native.SOURCE), "-x", "none",
               f"-L{libdir}", "-lc10", "-ltorch_cpu", f"-Wl,-rpath,{libdir}", "-Wl,-Bsymbolic", "-lpthread", "-lm"]
    key = (SOURCE.read_bytes() + native.SOURCE.read_bytes() + " ".join(command).encode() + torch.__version__.encode()
           + native._cpu_signature())
    try:
        return str(cached_build("mp-step.so", key, command))
    except BuildError:  # a compiler without -march=native for this CPU: the portable build
        command = [f for f in command if f != "-march=native"]
        return str(cached_build("mp-step-portable.so", key, command))


def load() -> bool:
    """Whether the operators are registered (built and loaded at most once a process)."""
    global _loaded, _error
    if _loaded or _error is not None:
        return _loaded
    if native.turned_off():
        _error = "MOTIONPARALLAX_NATIVE=0 turns it off"
        return False
    cxx = native.find_compiler("CXX", ("c++", "g++", "clang++"))
    if cxx is None:
        _error = "no C++ compiler found (install g++, or set CXX)"
        return False
    try:
        torch.ops.load_library(_compile(cxx))
    except (OSError, BuildError, RuntimeError) as e:
        _error = str(e)
        return False
    _loaded = True
    return True


def unavailable_reason() -> str | None:
    load()
    return _error


def can_code(retina, coder) -> bool:
    """Whether :func:`code_views` can code for this retina and multi-scale coder (CPU float32, native
    backends, the default concatenated or summed pooling)."""
    if retina.backend == "torch" or any(c.backend == "torch" for c in coder.coders.values()):
        return False
    if list(coder.scales) != list(retina.scales):
        return False
    coders = list(coder.coders.values())
    if len({c.k for c in coders}) != 1 or len({c.n_atoms for c in coders}) != 1:
        return False  # the operator takes one k and one N for every scale
    for c in coders:
        if not native.supports(c.dictionary, c.dictionary) or c.gram.shape != (c.n_atoms, c.n_atoms) \
                or not c.gram.is_contiguous() or not c.dictionary.is_contiguous():
            return False
    return load()


def _ops():
    """``torch.ops.motionparallax``, built and loaded first; raises with the reason where it cannot be."""
    if not load():
        raise RuntimeError(f"the native step is unavailable: {_error}")
    return torch.ops.motionparallax


def coding_args(retina, coder, learn: bool, combine: str) -> list:
    """The coder's part of the arguments of the coding operators (pyramids, atoms, Gram matrices, windows,
    strides, patch, k, the scales' learning rates, ``learn``, concatenated pooling)."""
    names = list(retina.scales)
    coders = [coder.coders[s] for s in names]
    specs = [retina.scales[s] for s in names]
    return [[getattr(retina, f"pyramid_{s}") for s in names], [c.dictionary for c in coders], [c.gram for c in coders],
            [sp.window for sp in specs], [sp.stride for sp in specs], retina.patch, coders[0].k, [c.lr for c in coders],
            learn, combine == "concat"]


def code_shifted_pairs(bank, index: torch.Tensor, x0: torch.Tensor, y0: torch.Tensor, shift: torch.Tensor,
                       args: list) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`code_views` of the B binocular pairs of the shift source, cropped in the same call: the left
    views at ``(x0, y0)`` of ``bank`` image ``index``, the right ones at ``x0 + shift`` (``(B,)`` each; the
    crop of :meth:`ImageBank.crop`); ``args``: :func:`coding_args`.  Raises IndexError when a view leaves
    the bank."""
    return _ops().code_shifted_pairs(bank.images, index, x0, y0, shift.to(torch.float32), bank.view, *args)


def code_views(retina, coder, views: torch.Tensor, learn: bool, combine: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(2B, S, S)`` views (B left, then B right) → pooled activity ``(B, F)`` and reconstruction error
    per scale ``(B, n_scales)``, with one learning step of every scale's dictionary when ``learn`` — what
    ``retina`` → ``coder`` → ``coder.learn`` do (see :func:`motionparallax.envs.vergence.encode_views`)."""
    return _ops().code_views(views, *coding_args(retina, coder, learn, combine))


def can_act(scaler, theta: torch.Tensor) -> bool:
    """Whether :func:`policy_sample` and :func:`nac_update` can run for this scaler and actor (CPU float32)."""
    mean = scaler.mean
    return mean.device.type == "cpu" and mean.dtype == torch.float32 and theta.device.type == "cpu" \
        and theta.dtype == torch.float32 and load()


def _scaling(scaler) -> tuple:
    return _SCALINGS.index(scaler.scaling), scaler.transform == "sqrt", scaler.gain, scaler.bias, scaler.eps


_SCALINGS = ("standardize_l2", "standardize", "rms_l2", "l2", "none")  # features.SCALINGS, in the C++ enum's order


def features(scaler, pooled: torch.Tensor) -> torch.Tensor:
    """``scaler(pooled)`` (:class:`~motionparallax.agent.features.FeatureScaler`) for ``(B, F)`` pooled activity."""
    return _ops().scale_features(pooled.contiguous(), scaler.mean, scaler.var, *_scaling(scaler))


def policy_sample(scaler, theta: torch.Tensor, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, F)`` pooled activity → ``(B,)`` actions drawn from the Gibbs policy with torch's default generator
    (the draw ``torch.distributions.Categorical(logits=θf).sample()`` makes: ``argmax π/q``, ``q ~ Exp(1)``)
    and the features ``(B, F')`` they were drawn from.  π is computed here, not by torch's softmax, so where
    two of the ``π_a/q_a`` lie within float rounding of each other the pick may differ from torch's."""
    return _ops().policy_sample(pooled.contiguous(), scaler.mean, scaler.var, theta.detach(),
                                                  *_scaling(scaler))


def nac_update(scaler, features: torch.Tensor, action: torch.Tensor, next_pooled: torch.Tensor, reward: torch.Tensor,
               theta: torch.Tensor, w: torch.Tensor, v: torch.Tensor, avg_reward: torch.Tensor,
               alpha: float, beta: float, xi: float, weight_decay: float) -> torch.Tensor:
    """The recurrences of table 2.1 in place on θ, w, v and Ĵ, for features ``(B, F')``, actions ``(B,)``, the
    next pooled activity ``(B, F)`` (scaled here as ``scaler`` does) and rewards ``(B, 1)``; returns
    (td_error, avg_reward, entropy, natural_gradient_norm) as one ``(4,)`` tensor (see
    :meth:`NaturalActorCriticLoss.update`)."""
    f = features.to(torch.float32).contiguous()
    return _ops().nac_update(
        f, action.reshape(-1).long().contiguous(), next_pooled.to(torch.float32).contiguous(),
        reward.reshape(-1, 1).to(torch.float32).contiguous(), scaler.mean, scaler.var, *_scaling(scaler), theta, w,
        v, avg_reward, alpha, beta, xi, weight_decay)


def stats_update(scaler, pooled: torch.Tensor) -> None:
    """``scaler.update(pooled)`` for ``(B, F)`` pooled activity, in place."""
    _ops().stats_update(pooled.contiguous(), scaler.mean, scaler.var, scaler.count,
                                          scaler.transform == "sqrt", scaler.rate)


def agent_args(agent, cache: dict | None = None) -> list:
    """The agent's part of the arguments of ``vergence_step``: the feature scaler's statistics and settings,
    θ, w, v and Ĵ, and the step sizes α, β, ξ (with the schedule's scale) and the weight decay.  With a
    ``cache`` (a dict the caller keeps), the tensors are looked up again only when θ or the statistics are
    other tensors than last time."""
    loss = agent.loss
    key = (id(agent.scaler.mean), id(loss.actor.weight))
    if cache is None or cache.get("key") != key:
        tensors = [agent.scaler.mean, agent.scaler.var, *_scaling(agent.scaler), loss.actor.weight,
                   loss.natural_gradient, loss.critic.module.weight, loss.avg_reward]
        if cache is None:
            cache = {}
        cache.update(key=key, tensors=tensors)
    c = loss.step_scale
    return [*cache["tensors"], loss.alpha * c, loss.beta * c, loss.xi * c, loss.weight_decay]


def vergence_step(*args) -> list[torch.Tensor]:
    """``torch.ops.motionparallax.vergence_step``: one whole training step of the vergence task (see
    ``csrc/step.cpp`` and :meth:`motionparallax.accel.fused.FusedStep.step`, which builds the arguments)."""
    return _ops().vergence_step(*args)
