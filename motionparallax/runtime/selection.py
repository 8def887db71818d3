"""The stop chosen on validation (``train.select``): which of a sweep run's checkpoints becomes its model.

A policy that still moves by tenths of a pixel late in training ends where the step count says, not where it
fixates best: looming seed 2 fixated fresh textures to 0.38 px at 50k steps and to 0.52 px at its end, 60k
(docs/looming.md).  With ``train.select.after`` set, the run's step checkpoints from that step on and its end
compete on one set of greedy sweeps of a validation set that training never sees (fresh built-in textures by
default: seed 2, the project's validation seed; ``mp-evaluate``'s fresh set is seed 1), ``train.select.sweeps``
at each training depth.  The lowest fixation AME (the first pair's ``|q − q*|``, as ``mp-evaluate`` reports it)
wins, a tie going to the later step.  The winner gets its own depth head, calibrated as the end's is, and is
written as ``checkpoints/best.pt`` with the run's config; a run directory then resolves to it
(:func:`~motionparallax.runtime.checkpoint.resolve_checkpoint_path`: evaluation, inference, composition).
``last.pt`` stays the end, which ``train.resume`` continues from on the same body.  With one candidate only (the
run shorter than ``after``) nothing is read and there is no ``best.pt``; a run that starts training into a
directory removes the ``best.pt`` it finds there, so one exists only beside the summary that chose it.

Every candidate reads the same sweeps (one generator seeded from the run's seed) and none learns while it reads.
The candidates are this directory's step checkpoints of this run: the same body, and a training history that the
run's own continues.  So a run resumed in its own directory (``train.resume=auto``) selects as the run that never
stopped; one continued into another directory has only its new checkpoints to choose from.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, open_dict

from motionparallax.envs.parallax import SWEEP_TASKS, depth_schedule
from motionparallax.runtime.checkpoint import checkpoint_config, load_checkpoint, load_state
from motionparallax.runtime.resume import config_differences

BEST = "best.pt"


def selects(cfg: DictConfig) -> bool:
    """Does this run choose its stop on validation?"""
    return cfg.task.name in SWEEP_TASKS and cfg.train.get("select", {}).get("after") is not None


def validation_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` with the validation set as its data: fresh built-in textures, or ``train.select.images``."""
    sel = cfg.train.select
    out = copy.deepcopy(cfg)
    with open_dict(out):
        out.data.images = sel.images
        out.data.builtin_seed = int(sel.builtin_seed)
        out.data.builtin_count = int(sel.builtin_count)
    return out


def candidates(ck_dir: Path, cfg: DictConfig, steps: int) -> list[tuple[int, Path]]:
    """``(step, path)`` of the step checkpoints at ``train.select.after ≤ step < steps`` (the end competes as the
    modules in memory); :func:`select_stop` keeps those of this run."""
    after = int(cfg.train.select.after)
    out = []
    for path in sorted(Path(ck_dir).glob("step_*.pt")):
        try:
            step = int(path.stem.removeprefix("step_"))
        except ValueError:
            continue
        if after <= step < steps:
            out.append((step, path))
    return out


def validation_fixation(cfg, retina, coder, agent, source, seed) -> float:
    """Fixation AME (px, first pair) of greedy sweeps of ``source`` at every training depth, ``train.select.sweeps``
    each; the same ``seed`` gives every candidate the same scenes and windows."""
    from motionparallax.depth.calibration import read_depths
    from motionparallax.depth.readout import fixation_errors

    t = cfg.task
    depths = depth_schedule(float(t.depth_min), float(t.depth_max), float(t.depth_step)) * int(cfg.train.select.sweeps)
    d, reading = read_depths(cfg, retina, coder, agent, source, depths, np.random.default_rng(seed))
    return float(fixation_errors(reading, d, source.geometry)[:, 0].mean())


def of_this_run(ck: dict, cfg: DictConfig, history: list) -> bool:
    """Was ``ck`` written by the run that ``cfg`` and its training ``history`` describe: its config (but for what a
    resume may change), its body, and a history that this one continues?"""
    from motionparallax.sources.perturb import Perturbation

    old = checkpoint_config(ck)
    if config_differences(old, cfg) or Perturbation.of(old) != Perturbation.of(cfg):
        return False
    past = ck.get("history", [])
    return str(past) == str(history[: len(past)])  # as text: NaN-safe (the AME is NaN before the first trial)


def select_stop(cfg, ck_dir: Path, retina, coder, agent, steps: int, seed, history: list) -> dict | None:
    """The candidates' validation fixation, and the winner; ``None`` where only the end competes.

    Returns ``{"curve": [[step, ame_px], ...], "step": chosen, "ame_px": its AME, "checkpoint": its ck or None
    (the end), "coder"/"agent": its modules}``.  A non-finite AME never wins."""
    from motionparallax.runtime.factory import build_sweep_source, close_source

    found = []
    for step, path in candidates(ck_dir, cfg, steps):
        ck = load_checkpoint(path)
        if of_this_run(ck, cfg, history):  # not another run's file, nor one of the body before a change
            found.append((step, ck))
    if not found:
        return None
    vcfg = validation_config(cfg)
    source = build_sweep_source(vcfg)
    try:
        curve, best = [], None
        for step, ck in [*found, (steps, None)]:
            c, a = (coder, agent) if ck is None else (copy.deepcopy(coder), copy.deepcopy(agent))
            if ck is not None:
                load_state(c, ck["coder"], ck, "coder")
                load_state(a, ck["agent"], ck, "agent")
            with torch.no_grad():
                ame = validation_fixation(vcfg, retina, c, a, source, seed)
            curve.append([step, ame])
            score = ame if np.isfinite(ame) else float("inf")
            if best is None or score <= best["score"]:  # a tie: the later step
                best = {"step": step, "ame_px": ame, "score": score, "checkpoint": ck, "coder": c, "agent": a}
    finally:
        close_source(source)
    return {**best, "curve": curve}


def selection_record(cfg: DictConfig, chosen: dict) -> dict:
    """What ``best.pt`` and ``train_summary.json`` say about the choice."""
    sel = cfg.train.select
    data = f"images {sel.images}" if sel.images else f"built-in: {sel.builtin_count} textures, seed {sel.builtin_seed}"
    return {
        "metric": "fixation_ame_px",
        "validation": data,
        "sweeps_per_depth": int(sel.sweeps),
        "curve": chosen["curve"],
        "step": int(chosen["step"]),
        "ame_px": float(chosen["ame_px"]),
    }
