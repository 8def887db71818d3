"""Checkpoints: written atomically (temp file + rename), read with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors and builtins: ``format``, ``version``, ``step``, ``config`` (the
resolved config as YAML text), ``coder`` and ``agent`` state dicts, ``optimizer`` state and ``history``
(the training AME curve as ``[[step, ame_px], ...]``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

FORMAT = "motionparallax-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a usable motionparallax checkpoint; the message says why."""


def atomic_write_bytes(path: str | Path, write) -> None:
    """Call ``write(file_object)`` on a temp file beside ``path``, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: str | Path, payload: dict) -> None:
    payload = {"format": FORMAT, "version": VERSION, **payload}
    atomic_write_bytes(path, lambda f: torch.save(payload, f))


def resolve_checkpoint_path(path: str | Path) -> Path:
    """A checkpoint file, or a run directory holding ``checkpoints/last.pt``."""
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / "checkpoints" / "last.pt"
    if not p.is_file():
        raise CheckpointError(
            f"checkpoint={path}: no such file (give a .pt file or a run directory with checkpoints/last.pt)"
        )
    return p


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    p = resolve_checkpoint_path(path)
    try:
        ck = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # pickle errors, zip errors, unsafe globals...
        raise CheckpointError(
            f"{p}: not a motionparallax checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a motionparallax checkpoint (no '{FORMAT}' marker)")
    if ck.get("version") != VERSION:
        raise CheckpointError(
            f"{p}: checkpoint version {ck.get('version')} is not supported (this package reads {VERSION})"
        )
    return ck


def checkpoint_config(ck: dict) -> DictConfig:
    return OmegaConf.create(ck["config"])
