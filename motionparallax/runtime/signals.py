"""SIGINT / SIGTERM outside the training loop: one line and the conventional exit code, nothing half-written.

:func:`install_exit_signals` makes SIGTERM raise :class:`Interrupted` (a ``KeyboardInterrupt``, as SIGINT
raises), so ``finally`` blocks run — the rig's table stopped, its port closed — and :func:`interrupt_exit`
ends the app with one line and 130 (SIGINT) or 143 (SIGTERM).  Every file is written atomically, so nothing
is left half-written.  Imports nothing heavy: the app launchers enter :func:`exit_on_signals` before torch
loads, so a signal while it loads is one line too.  (The training loop's own graceful stop — finish the
step, write a checkpoint, exit 0 — is :class:`motionparallax.runtime.guard.StopSignals`.)
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or another stop signal) as an exception; ``signal_name`` says which."""

    def __init__(self, signal_name: str = "SIGTERM") -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signal.Signals(signum).name)


def install_exit_signals() -> None:
    """SIGTERM raises :class:`Interrupted`, SIGINT ``KeyboardInterrupt`` (unless someone set other handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, _raise_interrupted)
    if signal.getsignal(signal.SIGINT) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGINT, signal.default_int_handler)


def interrupt_exit(e: KeyboardInterrupt) -> None:
    """One line for an interrupt, then ``sys.exit`` with 128 + the signal's number."""
    name = getattr(e, "signal_name", "SIGINT")
    try:
        sys.stdout.flush()
    except Exception:  # noqa: BLE001 - a closed pipe: the line below still goes to stderr
        pass
    print(_message(name), file=sys.stderr)
    # CPython keeps a flag when a KeyboardInterrupt ended code run from a string (exec/eval: dataclasses and
    # namedtuples are made that way), caught or not; under `python -m` the interpreter then kills itself with
    # SIGINT after it exits, whatever code sys.exit asked for (rc −2 instead of 130/143).  Running a string
    # clears the flag.
    exec("")
    sys.exit(128 + int(getattr(signal, name, signal.SIGINT)))


def _message(name: str) -> str:
    return (
        f"error: interrupted by {name}; stopped before the work was done (every file written so far is "
        "complete: run the same command again to go on)"
    )


@contextmanager
def exit_at_once_on_signals():
    """While inside (the imports and checks before an app starts its work), SIGINT/SIGTERM print one line and
    end the process at once with 130/143.  An exception raised in the middle of an import (torch's, numpy's)
    can leave a half-initialised module that fails later with an unrelated error; nothing has been written
    yet, so there is nothing to clean up.  On leaving, the previous handlers are back."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame) -> None:
        name = signal.Signals(signum).name
        try:
            sys.stderr.write(_message(name) + "\n")
            sys.stderr.flush()
        finally:
            os._exit(128 + signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def exit_on_signals():
    """``with exit_on_signals():`` — SIGINT/SIGTERM inside end the process with one line and 130/143."""
    install_exit_signals()
    try:
        yield
    except KeyboardInterrupt as e:
        interrupt_exit(e)
