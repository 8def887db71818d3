"""The only part that knows C/C++, and the one place that plugs it in.

The reference modules (:mod:`motionparallax.coding`, :mod:`~motionparallax.agent`, :mod:`~motionparallax.envs`,
:mod:`~motionparallax.sources`, :mod:`~motionparallax.depth`) are plain torch and import nothing from here.
This package holds the faster implementations of the same interfaces and registers them:

    :mod:`.kernel`      the matching-pursuit C kernel (``csrc/matching_pursuit.c``, ctypes): picks, patches, crops
    :mod:`.operators`   the training step's parts as torch operators (``csrc/step.cpp``)
    :mod:`.modules`     the reference classes' native subclasses (``NativeSparseCoder``, ``NativeRetina``, …)
    :mod:`.fused`       the training step on plain tensors (:class:`~.fused.FusedStep`, the modules' methods only)
    :mod:`.step`        the native step (:class:`~.step.NativeStep`: the one-call ``pair_step``)
    :mod:`.build_cache` the private compiler cache (also the rig emulator's)

:func:`implementation` names the class that implements a reference class for a backend, :func:`accelerate`
gives the parts of a built module those classes in place (their ``state_dict`` is the reference one's),
and :func:`select_step` picks the training step for a config.  The config factory
(:mod:`motionparallax.runtime.factory`) calls them with ``coder.backend``: ``auto`` (native where it runs),
``native`` (the coder and the training step refuse to run otherwise) or ``torch`` (the reference modules
alone).  A module built by hand, ``SparseCoder(...)``, is the reference.

Where a native part cannot be built, one warning a process says which, why and what it costs, and its
methods fall back to the reference ones; ``MOTIONPARALLAX_NATIVE=0`` turns every native part off silently.
The submodules are imported on first use, so that importing :mod:`.build_cache` stays cheap.
"""

from __future__ import annotations

import dataclasses

BACKENDS = ("auto", "native", "torch")  # coder.backend: native where it runs, always native, the reference only

_NATIVE_CLASSES = (
    "NativeRetina",
    "NativeSparseCoder",
    "NativeMultiScaleCoder",
    "NativeFeatureScaler",
    "NativeNaturalActorCriticLoss",
    "NativeVergenceEnv",
    "NativeParallaxEnv",
)


def __getattr__(name: str):  # the native classes and the native crop_views, imported on first use
    if name in (*_NATIVE_CLASSES, "NativeSparseCode", "crop_views", "matching_pursuit"):
        from motionparallax.accel import modules

        return getattr(modules, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"coder.backend={backend!r}: choose one of {BACKENDS}")
    return backend


def registry() -> dict[type, type]:
    """Reference class → its native implementation: every one there is, in one table."""
    from motionparallax.accel import modules as m
    from motionparallax.agent.features import FeatureScaler
    from motionparallax.agent.nac import NaturalActorCriticLoss
    from motionparallax.coding.coder import MultiScaleCoder, SparseCoder
    from motionparallax.coding.retina import Retina
    from motionparallax.envs.parallax import ParallaxEnv
    from motionparallax.envs.vergence import VergenceEnv

    return {
        Retina: m.NativeRetina,
        SparseCoder: m.NativeSparseCoder,
        MultiScaleCoder: m.NativeMultiScaleCoder,
        FeatureScaler: m.NativeFeatureScaler,
        NaturalActorCriticLoss: m.NativeNaturalActorCriticLoss,
        VergenceEnv: m.NativeVergenceEnv,
        ParallaxEnv: m.NativeParallaxEnv,
    }


def implementation(cls: type, backend: str = "auto") -> type:
    """The class that implements reference class ``cls`` for ``backend``: its registered native subclass
    (``auto``/``native``), or ``cls`` itself (``torch``, or no native implementation)."""
    if check_backend(backend) == "torch":
        return cls
    return registry().get(cls, cls)


def _parts(obj):
    """``obj`` and everything it is made of: an ``nn.Module``'s submodules (an env's retina and coder, a loss's
    scaler, actor and critic), a dataclass's fields (the factory's ``Agent``)."""
    import torch

    if isinstance(obj, torch.nn.Module):
        yield from obj.modules()
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _parts(getattr(obj, f.name))


def accelerate(obj, backend: str = "auto"):
    """Give every part of ``obj`` (see :func:`_parts`) whose class is a reference class with a native
    implementation that class, in place (``backend`` ``auto`` or ``native``), or its reference class back
    (``torch``); returns ``obj``.  The native classes add no parameters, buffers or constructor arguments,
    so the parts keep their tensors and ``state_dict`` keys.  Parts of other classes (a subclass of your own
    among them) are left as they are."""
    check_backend(backend)
    table = registry()
    reference = {native: ref for ref, native in table.items()}
    seen = set()
    for part in _parts(obj):
        if id(part) in seen:
            continue
        seen.add(id(part))
        cls = type(part)
        ref = reference.get(cls, cls)
        if ref not in table:
            continue
        if backend == "torch":
            part.__class__ = ref
            part.__dict__.pop("backend", None)
        else:
            part.__class__ = table[ref]
            part.backend = backend
    return obj


def select_step(cfg, env, agent):
    """The training step for ``cfg``, after fitting the env's and the agent's implementations to
    ``coder.backend`` (:func:`accelerate`): None for ``train.fused=false`` (the caller runs TorchRL's
    ``env.step_and_maybe_reset``, the policy and the loss's backward), else a
    :class:`~motionparallax.accel.fused.FusedStep` (``coder.backend=torch``, a device other than the CPU, or
    where the native operators cannot be built) or a :class:`~motionparallax.accel.step.NativeStep` (the native
    draw, and for vergence, sideways parallax and looming the whole step in one operator call).  Raises TypeError for an
    env without the plain-tensor step, RuntimeError for ``coder.backend=native`` where the native step cannot be
    built."""
    import torch

    backend = check_backend(str(cfg.coder.get("backend", "auto")))
    accelerate(env, backend)
    accelerate(agent, backend)
    if not cfg.train.fused:
        return None
    from motionparallax.accel.fused import FusedStep

    if backend == "torch" or torch.device(cfg.device).type != "cpu":
        return FusedStep(env, agent)
    from motionparallax.accel import operators
    from motionparallax.accel.step import NativeStep

    if not operators.load():
        if backend == "native":
            raise RuntimeError(
                f"coder.backend=native: the native training step cannot be built here "
                f"({operators.unavailable_reason()}); use coder.backend=auto or torch"
            )
        return FusedStep(env, agent)  # operators.load has warned, once
    return NativeStep(env, agent)


def tune_allocator() -> bool:
    """:func:`motionparallax.accel.kernel.tune_allocator`: glibc keeps freed blocks of up to 32 MB (process-wide)."""
    from motionparallax.accel import kernel

    return kernel.tune_allocator()
