"""Run guards for long unattended training: numerical-fault checks and graceful SIGINT/SIGTERM.

``find_fault`` names the first non-finite quantity among the observation, the policy's features, the
reward, the dictionaries and the agent's weights; the training loop calls it cheaply (the reward every
step, everything at each log and checkpoint step, and whenever the policy or the loss raises), and
stops with a :class:`NumericalFault` that names the step, the quantity and the last good checkpoint —
a bad state is never written.  ``StopSignals`` turns SIGINT/SIGTERM into a flag that the loop reads
after each step, so the step finishes, a checkpoint is written and the run exits cleanly.
Outside the training loop, SIGINT/SIGTERM end an app with one line and exit 130/143:
:mod:`motionparallax.runtime.signals`.
"""

from __future__ import annotations

import signal
import threading

import torch


class NumericalFault(RuntimeError):
    """A NaN or inf appeared in training; the message names the step, the quantity and what to do."""


def _bad(x: torch.Tensor) -> bool:
    return not bool(torch.isfinite(x).all())


def _lookup(td, key):
    """``td[key]`` for a (nested) key of a TensorDict or a dict, or ``None`` when it is absent."""
    for part in key if isinstance(key, tuple) else (key,):
        if td is None or part not in td.keys():
            return None
        td = td[part]
    return td


def find_fault(td, agent, coder) -> str | None:
    """The name of the first non-finite quantity, or ``None`` when everything is finite; ``td`` is the
    observation or a step's output, a TensorDict or a dict of tensors (the fused step's)."""
    if td is not None:
        for key in ("pooled_activity", "reward", ("next", "reward"), ("next", "pooled_activity")):
            val = _lookup(td, key)
            if val is not None and _bad(val):
                return "the reward" if "reward" in key else "the pooled activity (features before scaling)"
        pooled = _lookup(td, "pooled_activity")
        if pooled is not None:
            with torch.no_grad():
                if _bad(agent.scaler(pooled)):
                    return "the policy's features (running statistics or agent.feature_gain)"
    for name, c in coder.coders.items():
        if _bad(c.dictionary):
            return f"the {name} dictionary"
    for name, p in agent.loss.named_parameters():
        if _bad(p.detach()):
            return f"the agent's {name}"
    for name, b in agent.loss.named_buffers():
        if b.is_floating_point() and _bad(b):
            return f"the agent's {name}"
    return None


def fault_message(step: int, what: str, last_good: str | None) -> str:
    keep = f"the last good checkpoint is {last_good}" if last_good else "no checkpoint had been written yet"
    return (
        f"step {step}: {what} became NaN or inf; training stopped and {keep}. Lower the step sizes "
        "(agent.alpha, agent.beta, coder.lr) or check the images and config values"
    )


class StopSignals:
    """Context manager: while active, SIGINT and SIGTERM set ``received`` (the signal's name) instead of
    killing the process; a second signal of the same kind acts as usual.  A no-op outside the main thread."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame) -> None:
        self.received = signal.Signals(signum).name
        signal.signal(signum, self._old.get(signum, signal.SIG_DFL))  # a second one is not caught

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
