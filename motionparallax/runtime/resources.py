"""Resources checked before the work, and their failures in the middle of it, as one line each.

:func:`check_memory` estimates what ``train.num_envs`` eyes and the image bank take and compares it with the
memory the machine has free (``MemAvailable``, or the physical pages; a GPU's free memory for ``device=cuda``);
:func:`check_disk` compares the free space under the run directory with the checkpoints still to be written.
:func:`resource_failure` turns a full disk (``ENOSPC``, ``EFBIG``, ``EDQUOT``) or a failed allocation met in
the middle of a run into a :class:`ResourceError` that names the last good checkpoint.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import threading
from pathlib import Path

import torch
from omegaconf import DictConfig

from motionparallax.envs.parallax import SWEEP_TASKS

DISK_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO)
GiB = 2**30


class ResourceError(RuntimeError):
    """Not enough memory or disk for the run, or a failure of either in the middle of it."""


def _size(n: float) -> str:
    for unit, scale in (("GiB", GiB), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def available_memory() -> int:
    """Bytes of memory free for a new allocation: ``MemAvailable`` of /proc/meminfo, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def memory_estimate(cfg: DictConfig) -> tuple[int, int]:
    """``(bytes per eye, bytes of the image bank)``, a lower bound: float32 views, patches and matching-pursuit
    buffers of each scale (4 of ``patches × atoms``, 4 of ``patches × atom_dim``); for parallax each eye's sweep."""
    per_eye = 0
    for spec in (cfg.coder.scales or {}).values():
        window, down, stride, patch = (
            int(spec.window),
            int(spec.downsample),
            int(spec.stride),
            int(spec.get("patch", 8)),
        )
        n_patches = max((window // max(down, 1) - patch) // max(stride, 1) + 1, 1) ** 2
        atom_dim = 2 * patch * patch
        per_eye += 4 * n_patches * (4 * int(cfg.coder.n_atoms) + 4 * atom_dim) + 4 * 2 * window * window
    bank = 0
    if cfg.task.name in SWEEP_TASKS:
        c = cfg.task.camera
        per_eye += 4 * int(cfg.task.frames) * int(c.width) * int(c.height)
    if not cfg.data.get("images") and "builtin_count" in cfg.data:  # a folder: sized when it is read
        bank = 2 * 4 * int(cfg.data.builtin_count) * int(cfg.data.builtin_size) ** 2  # numpy, then the tensor
    return per_eye, bank


def check_memory(cfg: DictConfig) -> None:
    """Raise :class:`ResourceError` if ``train.num_envs`` eyes and the images cannot fit the free memory."""
    B = int(cfg.train.num_envs)
    per_eye, bank = memory_estimate(cfg)
    need = B * per_eye + bank
    device = str(cfg.device)
    if device.startswith("cuda") and torch.cuda.is_available():
        free, _ = torch.cuda.mem_get_info(torch.device(device))
        where = f"free on {device}"
    else:
        free, where = available_memory(), "available"
    if need > 0.9 * free:
        fit = max(int((0.9 * free - bank) // max(per_eye, 1)), 0)
        raise ResourceError(
            f"train.num_envs={B}: needs at least {_size(need)} of memory ({_size(per_eye)} per eye, "
            f"{_size(bank)} for the images) but {_size(free)} is {where}: lower train.num_envs "
            f"(at most about {fit} fit)"
        )


def check_disk(folder: str | Path, checkpoint_size: int, count: int) -> None:
    """Raise :class:`ResourceError` if ``count`` checkpoints of ``checkpoint_size`` bytes (and a temp file while
    each is written) do not fit the free space under ``folder``."""
    free = shutil.disk_usage(folder).free
    need = checkpoint_size * (count + 1)
    if need > free:
        raise ResourceError(
            f"{folder}: {_size(free)} free, but the run's {count} checkpoints need about "
            f"{_size(need)} ({_size(checkpoint_size)} each): free some space, give another "
            "hydra.run.dir or raise train.checkpoint_every"
        )


def is_disk_failure(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in DISK_ERRNOS


@contextlib.contextmanager
def quiet_disk_failures_in_threads():
    """While inside, a full disk met by a background thread (TensorBoard's event writer, say) prints nothing:
    the main thread meets the same disk at its next write and reports it in one line.  Any other exception of
    a thread goes to the hook that was there before."""
    previous = threading.excepthook

    def hook(args) -> None:
        if not is_disk_failure(args.exc_value):
            previous(args)

    threading.excepthook = hook
    try:
        yield
    finally:
        threading.excepthook = previous


def is_memory_failure(e: BaseException) -> bool:
    if isinstance(e, MemoryError) or type(e).__name__ == "OutOfMemoryError":
        return True
    return isinstance(e, RuntimeError) and any(
        s in str(e) for s in ("can't allocate memory", "out of memory", "not enough memory")
    )


def resource_failure(e: BaseException, step: int | None, last_good: str | None) -> ResourceError | None:
    """The one-line error for a disk or memory failure met in the middle of a run, or ``None`` for another."""
    keep = f"the last good checkpoint is {last_good}" if last_good else "no checkpoint had been written yet"
    at = f"step {step}: " if step else ""
    if is_disk_failure(e):
        name = f" {e.filename}" if getattr(e, "filename", None) else ""
        return ResourceError(
            f"{at}cannot write{name} ({errno.errorcode.get(e.errno, e.errno)}: {e.strerror}); "
            f"training stopped and {keep}. Free some space (or fix the folder), then resume with "
            "train.resume=auto"
        )
    if is_memory_failure(e):
        return ResourceError(
            f"{at}out of memory ({' '.join(str(e).split())[:160]}); training stopped and {keep}. Lower train.num_envs"
        )
    return None
