"""Programs the package compiles on first use (the matching-pursuit kernel, the rig's host firmware), cached.

Each build is keyed by a hash of what the caller passes as ``key`` — the sources, the compiler and its flags,
torch's version, for ``-march=native`` the CPU — made location-free: every path that the compiler command names
is replaced in the key by a hash of the file's bytes (a folder by a placeholder: what lies in it, e.g. torch's
headers, must be in the key by other means, such as torch's version), and the compiler by its identity (a hash of
its executable and its ``--version``).  So two checkouts, or two virtual environments with the same torch, share
one build.  Builds are kept in a private per-user directory — ``$MOTIONPARALLAX_CACHE``, else
``$XDG_CACHE_HOME/motionparallax``, else ``~/.cache/motionparallax`` — created with mode 0700.  A cached file is
used only if this user owns it and nobody else may write it (a shared ``/tmp`` would let another user plant a
library that the training then loads).

A build holds a lock (:class:`filelock.FileLock`, next to the library) so that the jobs of a parallel
multirun compile it once: the first builds, the others wait and then load its result.  The compiler writes to a
temp file that is renamed into place when it has succeeded, so a killed build leaves no library under the
final name (and its temp file is removed by the next build of the same entry).
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import stat
import subprocess
from collections.abc import Sequence
from pathlib import Path

from filelock import FileLock, Timeout

#: How long a build waits for another process' build of the same library (seconds) before giving up.
LOCK_TIMEOUT = 1800.0

#: Flag prefixes followed directly by a path (``-I/usr/include``); ``-Wl,a,b`` lists are split on commas.
_PATH_PREFIXES = ("-I", "-L", "-B", "-isystem", "-iquote", "-include", "--sysroot=")


class BuildError(RuntimeError):
    """A compiler or cache failure; the message says what and how to fix it."""


def cache_dir() -> Path:
    base = os.environ.get("MOTIONPARALLAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "motionparallax"
    )
    path = Path(base)
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as e:
        raise BuildError(
            f"cannot create the build cache {path}: {e}; set MOTIONPARALLAX_CACHE to a writable folder"
        ) from e
    _check_private(path)
    return path


def _check_private(path: Path) -> None:
    st = path.stat()
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise BuildError(f"{path} belongs to another user: remove it or set MOTIONPARALLAX_CACHE to a folder of yours")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise BuildError(f"{path} is writable by others: chmod go-w it or set MOTIONPARALLAX_CACHE to a private folder")


@functools.cache
def _file_token(path: str, size: int, mtime_ns: int) -> str:
    del size, mtime_ns  # part of the cache's key only: a file changed in place is hashed again
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "<file:" + h.hexdigest()[:32] + ">"


def _token(path: str) -> str | None:
    """The location-free stand-in for ``path``: a hash of a file's bytes, a placeholder for a folder, None
    if it names nothing (then it is kept as it is)."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    if stat.S_ISDIR(st.st_mode):
        return "<dir>"
    if stat.S_ISREG(st.st_mode):
        return _file_token(os.path.realpath(path), st.st_size, st.st_mtime_ns)
    return None


def _paths_in(arg: str) -> list[str]:
    """The parts of one compiler argument that may be paths: the argument itself, what follows a path flag's
    prefix, the items of a ``-Wl,...`` list, what follows ``=``."""
    parts = {arg}
    for prefix in _PATH_PREFIXES:
        if arg.startswith(prefix) and len(arg) > len(prefix):
            parts.add(arg[len(prefix) :])
    if arg.startswith("-Wl,") or arg.startswith("-Xlinker,"):
        parts.update(arg.split(",")[1:])
    if "=" in arg:
        parts.add(arg.split("=", 1)[1])
    return [p for p in parts if p]


@functools.cache
def _compiler_version(exe: str) -> str:
    try:
        res = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
        return f"{res.returncode}\n{res.stdout}"
    except (OSError, subprocess.SubprocessError) as e:
        return f"unavailable: {type(e).__name__}"  # the build itself will then say what is wrong


def compiler_identity(compiler: str) -> str:
    """The compiler as the key sees it: a hash of its executable (found on the PATH when it is a bare name)
    and what its ``--version`` prints — not where it is installed."""
    exe = shutil.which(compiler) or compiler
    return f"{_token(exe) or compiler}\n{_compiler_version(exe)}"


def build_key(key: bytes, command: Sequence[str]) -> str:
    """The hex digest that names the cache entry: the caller's ``key`` made location-free.

    Every path that an argument of ``command`` names (the argument itself, or after ``-I``/``-L``/``-Wl,``...)
    is replaced wherever it occurs in ``key`` by a hash of the file's bytes (a folder: by ``<dir>``), and the
    compiler (``command[0]``, a path or a bare name) by :func:`compiler_identity`.  So a caller that writes
    ``" ".join(command)`` into its key gets its sources, compiler and flags keyed by content.
    """
    if not command:
        raise BuildError("an empty compiler command")
    text = key.decode("utf-8", "surrogateescape")
    compiler = str(command[0])
    tokens: dict[str, str] = {}
    for arg in command[1:]:
        for part in _paths_in(str(arg)):
            tok = _token(part) if os.sep in part else None  # a bare word is no location to remove
            if tok is not None:
                tokens[part] = tok
    for path in sorted(tokens, key=len, reverse=True):  # the longest first: a folder may prefix its own files
        text = text.replace(path, tokens[path])
    identity = compiler_identity(compiler)
    if os.sep in compiler:
        text = text.replace(compiler, identity)
    else:  # a bare name ("cc") only as a whole word, not inside other words
        text = re.sub(rf"(?<![^\s\0]){re.escape(compiler)}(?![^\s\0])", lambda _: identity, text)
    return hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:20]


def cached_build(name: str, key: bytes, command: Sequence[str], output_flag_at: int | None = None) -> Path:
    """The cached build ``name-<hash>``, compiled with ``command`` if missing (once, even when several
    processes ask at the same time).

    ``command`` is the compiler call without its output: ``-o <temp file>`` is appended (or inserted at
    ``output_flag_at``).  ``key`` is everything the build depends on: the sources' bytes (headers included),
    the command (``" ".join(command)``: its paths and compiler are keyed by content, see :func:`build_key`),
    torch's version, the CPU for ``-march=native``.  Raises :class:`BuildError` with the compiler's message
    when it fails.
    """
    folder = cache_dir()
    out = folder / f"{name}-{build_key(key, command)}"
    if out.is_file():
        _check_private(out)
        return out
    lock = FileLock(str(folder / f".{out.name}.lock"), timeout=LOCK_TIMEOUT, mode=0o600)
    try:
        with lock:
            if out.is_file():  # another process built it while this one waited
                _check_private(out)
                return out
            for stale in folder.glob(f".{out.name}.*.tmp"):  # a killed build's leftovers (we hold the lock)
                stale.unlink(missing_ok=True)
            tmp = folder / f".{out.name}.{os.getpid()}.tmp"
            args = [str(a) for a in command]
            at = len(args) if output_flag_at is None else output_flag_at
            args[at:at] = ["-o", str(tmp)]
            try:
                try:
                    res = subprocess.run(args, capture_output=True, text=True)
                except OSError as e:
                    raise BuildError(f"compiling {name} failed: cannot run {args[0]!r}: {e}") from e
                if res.returncode:
                    raise BuildError(f"compiling {name} failed ({' '.join(args)}):\n{res.stderr.strip()}")
                if not tmp.is_file():
                    raise BuildError(f"compiling {name} wrote no output ({' '.join(args)})")
                os.chmod(tmp, 0o700)
                os.replace(tmp, out)  # atomic: the library appears whole or not at all
            finally:
                tmp.unlink(missing_ok=True)
    except Timeout as e:
        raise BuildError(
            f"waited {LOCK_TIMEOUT:.0f} s for another process' build of {name} ({lock.lock_file}); if no such "
            "build runs any more, remove that lock file"
        ) from e
    return out
