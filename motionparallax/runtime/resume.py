"""Resuming a run bit for bit: everything a checkpoint needs beyond the weights.

``run_state`` gathers the env's state (its stimuli and its ``torch.Generator``), the observation the
policy acts on next, the loop's accumulators and every RNG (Python, NumPy, torch); ``restore_run_state``
puts them back; ``latest_checkpoint`` is what ``train.resume=auto`` resumes.  ``config_differences``
compares the checkpoint's config with the new one: only the run-length and bookkeeping keys in
``RESUME_FREE`` may differ, ``train.select.*`` (read after training), ``selfcal.*`` (read only by a
self-calibration run) and ``perturb.*`` — a change of the
body, with which the run continues on the changed body rather than bit for bit (``motionparallax/apps/train.py``).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

# Keys a resumed run may change: how long it runs, how often it logs/saves, where it resumes from, how the eye is
# read when it does not explore, and where the rig's hardware is (the table's port or URL, the camera's index, how
# long a frame may take).
RESUME_FREE = (
    "train.steps",
    "train.resume",
    "train.progress",
    "train.checkpoint_every",
    "train.atoms_every",
    "train.objective",
    "train.objective_tail",
    "train.calibrate",
    "data.url",
    "data.camera",
    "data.camera_timeout",
    "agent.readout",  # how the eye acts when it does not explore (and so in the calibration at a run's end):
    "task.readout",  # not what it learns. task.readout is only agent.readout's default (old runs lack it)
    "task.depth.refine",  # how the depth head reads a sweep, and which sweeps and map points it keeps: read
    "task.depth.confidence_threshold",  # after training, never by it
    "task.depth.map_threshold",
    "task.select_after",  # train.select.after's default: which checkpoint a run ends with, chosen after training
)


def rng_state() -> dict:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = s["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))


def run_state(env, td: TensorDict, acc: dict, trials) -> dict:
    obs = td.to_dict() if hasattr(td, "to_dict") else dict(td)  # a TensorDict, or the fused step's dict
    return {
        "env": env.get_state(),
        "td": obs,
        "acc": {k: list(v) for k, v in acc.items()},
        "trials": list(trials),
        "rng": rng_state(),
    }


def restore_run_state(state: dict, env) -> tuple[TensorDict, dict, list]:
    """Put the env and RNGs back; returns ``(td, acc, trials)``."""
    env.set_state(state["env"])
    set_rng_state(state["rng"])
    td = TensorDict(state["td"], batch_size=env.batch_size, device=env.device)
    return td, {k: list(v) for k, v in state["acc"].items()}, list(state["trials"])


def latest_checkpoint(run_dir) -> Path | None:
    """``train.resume=auto``: the run directory's ``checkpoints/last.pt``, else its latest ``step_*.pt``, else none."""
    ck_dir = Path(run_dir) / "checkpoints"
    last = ck_dir / "last.pt"
    if last.is_file():
        return last
    steps = sorted(ck_dir.glob("step_*.pt"))  # step_00001000.pt: the name sorts by step
    return steps[-1] if steps else None


def _flat(cfg) -> dict:
    out = {}

    def walk(prefix, node):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            out[prefix] = node

    walk("", OmegaConf.to_container(cfg, resolve=True))
    return out


# Keys whose only role is to give another key its default (``${oc.select:task.X,...}``); that key is compared itself.
# A run written before its task had one lacks it, and resumes as long as the key it feeds is unchanged.
FORWARDING = {
    "task.builtin_count": "data.builtin_count",
    "task.feature_transform": "agent.feature_transform",
    "task.integer_disparity": "data.integer_disparity",
}


def config_differences(old, new) -> list[str]:
    """``key: old → new`` for every key that differs, except :data:`RESUME_FREE` and a :data:`FORWARDING` key that one
    side lacks."""
    a, b = _flat(old), _flat(new)
    diffs = []
    for k in sorted(set(a) | set(b)):
        if k in RESUME_FREE or k.startswith(("perturb.", "selfcal.", "train.select.")):
            continue
        if k in FORWARDING and (k not in a or k not in b):
            continue
        if a.get(k, "<absent>") != b.get(k, "<absent>"):
            diffs.append(f"{k}: {a.get(k, '<absent>')!r} → {b.get(k, '<absent>')!r}")
    return diffs
