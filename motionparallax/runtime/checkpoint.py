"""Checkpoints: written atomically (temp file + rename), read with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors and builtins: ``format``, ``version``, ``step``, ``config`` (the
resolved config as YAML text), ``coder`` and ``agent`` state dicts, ``optimizer`` state and ``history``
(the training AME curve as ``[[step, ame_px], ...]``).

Every load is checked (:func:`load_checkpoint`): the file is not empty, unpickles with ``weights_only``,
carries the format marker and version, has the keys every reader needs, a config that parses, and
every tensor finite; :func:`load_state` puts a state dict into a module and names a wrong shape or a
missing key.  Each failure is one :class:`CheckpointError` line.  A write is serialised in memory first,
so a full disk is a plain ``OSError`` (ENOSPC) of the file write, and leaves no temp file behind;
:func:`remove_stale_temps` removes those a SIGKILL left (``.NAME.XXXXXXXX.tmp``, our pattern only).
"""

from __future__ import annotations

import io
import os
import re
import tempfile
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf, open_dict

FORMAT = "motionparallax-checkpoint"
VERSION = 1


REQUIRED = ("step", "config", "coder", "agent")  # what evaluate, infer, resume and from_checkpoint all read
TEMP_RE = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")  # tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")


class CheckpointError(ValueError):
    """A file that is not a usable motionparallax checkpoint; the message says why."""


class Checkpoint(dict):
    """A loaded checkpoint: the saved dict, and ``path``, the file it came from (for messages)."""

    path: Path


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


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove the temp files an interrupted :func:`atomic_write_bytes` left in ``folder`` (not below it);
    only names of our pattern whose target sits beside them. Call it only while owning the folder."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if TEMP_RE.match(p.name) and p.is_file() and not p.is_symlink():
            try:
                p.unlink()
                removed.append(p)
            except FileNotFoundError:
                pass
    return removed


def checkpoint_bytes(payload: dict) -> bytes:
    """The checkpoint file's bytes (``format`` and ``version`` added)."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, buf)
    return buf.getvalue()


def save_checkpoint(path: str | Path, payload: dict) -> int:
    """Write the checkpoint atomically; returns its size in bytes."""
    data = checkpoint_bytes(payload)
    atomic_write_bytes(path, lambda f: f.write(data))
    return len(data)


def resolve_checkpoint_path(path: str | Path) -> Path:
    """A checkpoint file, or a run directory: its ``checkpoints/best.pt`` (the stop chosen on validation,
    :mod:`motionparallax.runtime.selection`) if it has one, else ``checkpoints/last.pt``."""
    p = Path(path).expanduser()
    if p.is_dir():
        best = p / "checkpoints" / "best.pt"
        p = best if best.is_file() else p / "checkpoints" / "last.pt"
    if not p.is_file():
        raise CheckpointError(
            f"checkpoint={path}: no such file (give a .pt file or a run directory with checkpoints/last.pt)"
        )
    return p


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[0][:200]}" if lines else type(e).__name__


def first_nonfinite(obj, where: str = "") -> str | None:
    """The key path of the first floating tensor in ``obj`` (nested dicts/lists) holding NaN or inf."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() or obj.is_complex():
            if not bool(torch.isfinite(obj).all()):
                return where or "a tensor"
        return None
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    else:
        return None
    for k, v in items:
        found = first_nonfinite(v, f"{where}[{k!r}]" if where else str(k))
        if found:
            return found
    return None


FINITE_CHECKED = ("coder", "agent", "optimizer", "depth_head", "run_state")  # the AME history may hold NaN


def load_checkpoint(path: str | Path, map_location="cpu") -> Checkpoint:
    """The checkpoint at ``path`` (a file or a run directory), checked; raises one :class:`CheckpointError`."""
    p = resolve_checkpoint_path(path)
    try:
        size = p.stat().st_size
    except OSError as e:
        raise CheckpointError(f"{p}: cannot be read ({_first_line(e)})") from None
    if size == 0:
        raise CheckpointError(
            f"{p}: the file is empty (0 bytes), not a checkpoint; use another one, e.g. a step_*.pt of the same run"
        )
    try:
        ck = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle errors, zip errors, unsafe globals, truncation...
        raise CheckpointError(f"{p}: not a motionparallax checkpoint ({_first_line(e)})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a motionparallax checkpoint (no '{FORMAT}' marker)")
    if ck.get("version") != VERSION:
        raise CheckpointError(
            f"{p}: checkpoint version {ck.get('version')} is not supported (this package reads {VERSION})"
        )
    missing = [k for k in REQUIRED if k not in ck]
    if missing:
        raise CheckpointError(f"{p}: damaged checkpoint: no {', '.join(missing)} entry")
    if not isinstance(ck["step"], int) or isinstance(ck["step"], bool) or ck["step"] < 0:
        raise CheckpointError(f"{p}: damaged checkpoint: step is {ck['step']!r}, not a step count")
    for key in ("coder", "agent"):
        if not isinstance(ck[key], dict):
            raise CheckpointError(f"{p}: damaged checkpoint: {key} is a {type(ck[key]).__name__}, not a state dict")
    if not isinstance(ck["agent"].get("loss"), dict):
        raise CheckpointError(f"{p}: damaged checkpoint: agent has no 'loss' state dict")
    out = Checkpoint(ck)
    out.path = p
    checkpoint_config(out)  # the config parses
    bad = first_nonfinite({k: ck[k] for k in FINITE_CHECKED if k in ck})
    if bad:
        raise CheckpointError(
            f"{p}: {bad} holds NaN or inf; the weights are unusable: use an earlier checkpoint "
            "of the run (checkpoints/step_*.pt)"
        )
    return out


def checkpoint_config(ck: dict) -> DictConfig:
    where = getattr(ck, "path", "checkpoint")
    try:
        cfg = OmegaConf.create(ck["config"])
    except Exception as e:  # noqa: BLE001 - not YAML, or not a mapping
        raise CheckpointError(f"{where}: damaged checkpoint: its config does not parse ({_first_line(e)})") from None
    if not isinstance(cfg, DictConfig) or any(k not in cfg for k in ("coder", "agent", "task", "data")):
        raise CheckpointError(f"{where}: damaged checkpoint: its config lacks coder, agent, task or data")
    return upgrade_config(cfg)


# Keys added after checkpoints were written, with the value that keeps such a checkpoint's behaviour.
ADDED_KEYS = {
    "agent.readout": "mode",  # session 11; before it, the eye always made the most probable action
    "task.depth.refine": "none",  # session 12; before it, the depth head read where the eye stopped
}


# Keys of one task's config added after checkpoints were written: (the tasks that have it, the old behaviour).
ADDED_TASK_KEYS = {
    "task.subpixel_phase": (("vergence",), False),  # session 23; before it, only the right window was interpolated
}


# Sections added after checkpoints were written: a config whose parent section is there but which lacks the section
# gets it whole, with the values that keep such a run's behaviour (train.select: session 21; before it a run's end was
# its model).
ADDED_SECTIONS = {
    "train.select": {"after": None, "builtin_seed": 2, "builtin_count": 32, "images": None, "sweeps": 20},
}


def upgrade_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` (a checkpoint's config) with every :data:`ADDED_SECTIONS` section, :data:`ADDED_KEYS` key and
    :data:`ADDED_TASK_KEYS` key of its task it lacks set
    to its old behaviour, so that an older run evaluates, resumes and continues as it did (a key whose section the task
    has not, such as ``task.depth`` of a vergence task, is left out)."""
    for key, section in ADDED_SECTIONS.items():
        parent, _, name = key.rpartition(".")
        node = OmegaConf.select(cfg, parent, default=None)
        if isinstance(node, DictConfig) and name not in node:
            with open_dict(cfg):
                OmegaConf.update(cfg, key, dict(section), force_add=True)
    for key, value in ADDED_KEYS.items():
        if OmegaConf.select(cfg, key.rpartition(".")[0], default=None) is None:
            continue
        if OmegaConf.select(cfg, key, default=None) is None:
            with open_dict(cfg):
                OmegaConf.update(cfg, key, value, force_add=True)
    for key, (tasks, value) in ADDED_TASK_KEYS.items():
        if (
            OmegaConf.select(cfg, "task.name", default=None) in tasks
            and OmegaConf.select(cfg, key, default=None) is None
        ):
            with open_dict(cfg):
                OmegaConf.update(cfg, key, value, force_add=True)
    return cfg


def load_state(module, state: dict, ck: dict, what: str) -> None:
    """``module.load_state_dict(state)``, a wrong shape or a missing/unexpected key as one :class:`CheckpointError`."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        if isinstance(e, CheckpointError):
            raise
        msg = " ".join(str(e).split())  # torch's message spans lines: one line, the first problems
        raise CheckpointError(
            f"{getattr(ck, 'path', 'checkpoint')}: the {what} weights do not fit its config "
            f"({type(e).__name__}: {msg[:300]})"
        ) from None
