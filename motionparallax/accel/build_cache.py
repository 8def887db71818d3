"""Programs the package compiles on first use (the matching-pursuit kernel, the rig's host firmware), cached.

Each build is keyed by a hash of its sources, compiler and flags (and, for ``-march=native``, the CPU)
and kept in a private per-user directory — ``$MOTIONPARALLAX_CACHE``, else ``$XDG_CACHE_HOME/motionparallax``,
else ``~/.cache/motionparallax`` — created with mode 0700.  A cached file is used only if this user owns
it and nobody else may write it (a shared ``/tmp`` would let another user plant a library that the
training then loads).  Builds go to a fresh temp file in that directory and are renamed into place.
"""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence


class BuildError(RuntimeError):
    """A compiler or cache failure; the message says what and how to fix it."""


def cache_dir() -> Path:
    base = os.environ.get("MOTIONPARALLAX_CACHE") or \
        os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "motionparallax")
    path = Path(base)
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as e:
        raise BuildError(f"cannot create the build cache {path}: {e}; set MOTIONPARALLAX_CACHE to a writable folder") from e
    _check_private(path)
    return path


def _check_private(path: Path) -> None:
    st = path.stat()
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise BuildError(f"{path} belongs to another user: remove it or set MOTIONPARALLAX_CACHE to a folder of yours")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise BuildError(f"{path} is writable by others: chmod go-w it or set MOTIONPARALLAX_CACHE to a private folder")


def cached_build(name: str, key: bytes, command: Sequence[str], output_flag_at: int | None = None) -> Path:
    """The cached build ``name-<hash of key>``, compiled with ``command`` if missing.

    ``command`` is the compiler call without its output: ``-o <temp file>`` is appended (or inserted at
    ``output_flag_at``).  Raises :class:`BuildError` with the compiler's message when it fails.
    """
    folder = cache_dir()
    out = folder / f"{name}-{hashlib.sha1(key).hexdigest()[:16]}"
    if out.is_file():
        _check_private(out)
        return out
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}-", suffix=".tmp")
    os.close(fd)
    args = list(command)
    at = len(args) if output_flag_at is None else output_flag_at
    args[at:at] = ["-o", tmp]
    try:
        res = subprocess.run(args, capture_output=True, text=True)
        if res.returncode:
            raise BuildError(f"compiling {name} failed ({' '.join(args)}):\n{res.stderr.strip()}")
        os.chmod(tmp, 0o700)
        os.replace(tmp, out)  # atomic: a concurrent build writes the same bytes
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out
