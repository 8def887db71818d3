"""A run directory owned by one process: a lock, a write probe, and the cleanup of interrupted writes.

:class:`RunLock` holds ``fcntl.flock`` on ``RUN/.lock`` (the holder's pid, host and start time written in it)
for as long as the app runs: a second training into the same directory is refused with one line naming the
holder.  The lock goes with its process, so a resume of a finished, crashed or SIGKILLed run simply takes it
(nothing stale to clear).  :func:`check_writable` probes a folder with a temp file of our own pattern before
any work; :func:`take_over` does both and removes the temp files an interrupted write left behind.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import tempfile
import time
from pathlib import Path

from motionparallax.runtime.checkpoint import remove_stale_temps

LOCK_NAME = ".lock"


class RunDirError(RuntimeError):
    """A run directory that cannot be used: in use by another process, or not writable; the message says which."""


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info.get("pid"):
        return "another process"
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info["started_at"])) if info.get("started_at") else "?"
    return f"pid {info['pid']} on {info.get('host', '?')} (since {since}, {info.get('app', 'an app')})"


class RunLock:
    """``with RunLock(run_dir, what="hydra.run.dir"):`` — the directory is this process's until the block ends."""

    def __init__(self, folder: str | Path, what: str = "the run directory", app: str = "mp-train") -> None:
        self.folder, self.what, self.app = Path(folder), what, app
        self.path = self.folder / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> RunLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirError(
                    f"{self.what}={self.folder} is in use by {_holder(self.path)}: two runs into one "
                    "directory would overwrite each other's checkpoints; give another directory, or "
                    "wait for that run to end (then train.resume=auto continues it)"
                ) from None
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started_at": time.time(), "app": self.app}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:  # the file stays: removing it would let a third process lock another inode
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_writable(folder: str | Path, what: str) -> None:
    """Raise :class:`RunDirError` unless a file can be created in ``folder`` (``os.access`` and a probe file:
    as root ``os.access`` says yes to everything but a read-only mount or an immutable folder refuses)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(
            f"{what}={folder}: cannot be created ({e.strerror or e}): give a writable directory"
        ) from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RunDirError(
            f"{what}={folder}: not writable (permissions, a read-only mount or an immutable folder): "
            "give a writable directory"
        )
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-probe.", suffix=".tmp", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise RunDirError(
            f"{what}={folder}: cannot write there ({e.strerror or e}): give a writable directory"
        ) from None


def take_over(folder: str | Path, what: str, app: str, subfolders: tuple[str, ...] = ()) -> RunLock:
    """Lock ``folder``, check that it and its ``subfolders`` are writable, remove the temp files of an interrupted
    write there; returns the held lock (release it when done)."""
    folder = Path(folder)
    check_writable(folder, what)
    lock = RunLock(folder, what, app).acquire()
    try:
        for sub in ("", *subfolders):
            if sub:
                check_writable(folder / sub, f"{what}/{sub}")
            remove_stale_temps(folder / sub)
    except BaseException:
        lock.release()
        raise
    return lock
