"""Training app: ``python -m motionparallax.apps.train`` / ``mp-train`` (Hydra 1.3).

One readable loop: the policy picks a vergence change for each of the ``B`` eyes, the env moves the
eyes, codes the new views (the coder learns from them) and returns the pooled activity and the reward
``−(e_C + e_F)``; the natural actor-critic loss steps θ, v, w and Ĵ with plain SGD at lr = 1 (see
:mod:`motionparallax.agent.nac`), and the feature statistics absorb the new pooled activity.  Everything is
written under the run's output dir: TensorBoard events in ``tb/`` (scalars against agent steps, step × B;
the config as HParams with the final training AME as its metrics), checkpoints in ``checkpoints/``.

:func:`_train` is the loop; the pieces it calls, top to bottom: :class:`StepSizes` (the annealing),
:class:`Learner` (one step of every eye, and its checks), :class:`TrainLog` (TensorBoard and the AME
history), :class:`Checkpoints`, :func:`calibrate` (the sweep tasks' depth head), :func:`choose_stop` (the stop chosen
on validation, ``train.select``) and :func:`run_summary`.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # `python -m motionparallax.apps.train`: the entry point's settings before torch loads,
    from motionparallax.apps.launch import run_module  # and the run guarded against SIGINT/SIGTERM

    run_module("config")

import json  # noqa: E402
import math  # noqa: E402
import socket  # noqa: E402
import time  # noqa: E402
from collections import deque  # noqa: E402
from pathlib import Path  # noqa: E402

import hydra  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402
from torch.utils.tensorboard.summary import hparams  # noqa: E402
from tqdm import tqdm  # noqa: E402

from motionparallax import accel  # noqa: E402
from motionparallax.apps.integrate import is_integrated  # noqa: E402
from motionparallax.apps.plots import error_histogram_figure, plot_error_histogram  # noqa: E402
from motionparallax.depth.calibration import calibrate_depth  # noqa: E402
from motionparallax.envs.parallax import SWEEP_TASKS  # noqa: E402
from motionparallax.envs.vergence import feature_count  # noqa: E402
from motionparallax.runtime.checkpoint import (  # noqa: E402
    CheckpointError,
    atomic_write_bytes,
    checkpoint_bytes,
    checkpoint_config,
    load_checkpoint,
    load_state,
    save_checkpoint,
)
from motionparallax.runtime.cli import CONF_DIR, run_app  # noqa: E402
from motionparallax.runtime.factory import (  # noqa: E402
    ConfigError,
    build_agent,
    build_coder,
    build_env,
    build_retina,
    check_common,
    close_source,
    seed_everything,
)
from motionparallax.runtime.guard import NumericalFault, StopSignals, fault_message, find_fault  # noqa: E402
from motionparallax.runtime.resources import (  # noqa: E402
    check_disk,
    check_memory,
    quiet_disk_failures_in_threads,
    resource_failure,
)
from motionparallax.runtime.resume import (  # noqa: E402
    RESUME_FREE,
    config_differences,
    latest_checkpoint,
    restore_run_state,
    run_state,
)
from motionparallax.runtime.rundir import take_over  # noqa: E402
from motionparallax.runtime.schema import check_overrides  # noqa: E402
from motionparallax.runtime.selection import BEST, select_stop, selection_record, selects  # noqa: E402
from motionparallax.sources.perturb import Perturbation  # noqa: E402


def atoms_image(dictionary: torch.Tensor, patch: int) -> torch.Tensor:
    """``(N, 2·patch²)`` atoms → a ``(1, H, W)`` grid image in [0, 1]; each cell is left|right."""
    n = dictionary.shape[0]
    cells = dictionary.detach().float().cpu().view(n, 2, patch, patch)
    cells = torch.cat([cells[:, 0], cells[:, 1]], -1)  # (N, p, 2p)
    lo = cells.amin((1, 2), keepdim=True)
    hi = cells.amax((1, 2), keepdim=True)
    cells = (cells - lo) / (hi - lo + 1e-8)
    cols = 16
    rows = (n + cols - 1) // cols
    grid = torch.ones(rows * (patch + 1), cols * (2 * patch + 1))
    for i in range(n):
        r, c = divmod(i, cols)
        grid[r * (patch + 1) : r * (patch + 1) + patch, c * (2 * patch + 1) : c * (2 * patch + 1) + 2 * patch] = cells[
            i
        ]
    return grid.unsqueeze(0)


def step_size_scale(step: int, anneal_steps) -> float:
    """Diminishing step sizes ``c_t = 1 / (1 + t/τ)`` (``τ = anneal_steps``; none: constant, the thesis)."""
    return 1.0 if not anneal_steps else 1.0 / (1.0 + step / float(anneal_steps))


OBJECTIVES = {"final": "train_ame_px", "mean": "train_ame_mean_px", "tail": "train_ame_tail_px"}


def learning_curve_summary(history: list, tail: float = 0.5) -> dict:
    """The logged training AME (``history``: ``[step, ame]`` rows) as the three objectives of ``train.objective``.

    ``train_ame_px``: the last value (the AME over the last 100 trials at the end; ``None`` without a log).
    ``train_ame_mean_px``: the mean over every logged value — the area under the learning curve per log point,
    so low only for a run that converges early *and* stays converged.  ``train_ame_tail_px``: the mean over
    the last ``tail`` of the logged values — the level it settled at.  The means skip the NaN values logged
    before the first trial ended (NaN if there is no other)."""
    if not history:
        return {"train_ame_px": None, "train_ame_mean_px": None, "train_ame_tail_px": None}

    def mean(rows) -> float:
        vals = [float(a) for _, a in rows if math.isfinite(a)]
        return sum(vals) / len(vals) if vals else float("nan")

    n_tail = max(1, math.ceil(tail * len(history)))
    return {
        "train_ame_px": history[-1][1],
        "train_ame_mean_px": mean(history),
        "train_ame_tail_px": mean(history[-n_tail:]),
    }


def run_training(cfg: DictConfig, out_dir: str | Path) -> dict:
    """Train as configured, writing TensorBoard events and checkpoints under ``out_dir``; returns a summary.

    ``out_dir`` is this process's while it trains (a second run into it is refused), checked writable and
    cleared of the temp files of an interrupted write; a full disk or a failed allocation ends in one line
    naming the last good checkpoint."""
    out_dir = Path(out_dir)
    check_common(cfg)
    resume = cfg.train.get("resume")
    if resume and str(resume) != "auto" and is_integrated(str(resume)):  # a changed body: apps/selfcal.py
        from motionparallax.apps.selfcal import selfcal_run

        lock = take_over(out_dir, "hydra.run.dir", "mp-train")
        try:
            return selfcal_run(cfg, out_dir)
        finally:
            lock.release()
    if cfg.task.name == "integrated":  # composes trained cues: calibration only (motionparallax/apps/integrate.py)
        from motionparallax.apps.integrate import compose_run

        lock = take_over(out_dir, "hydra.run.dir", "mp-train")
        try:
            return compose_run(cfg, out_dir)
        finally:
            lock.release()
    lock = take_over(out_dir, "hydra.run.dir", "mp-train", ("checkpoints",))
    try:
        with quiet_disk_failures_in_threads():
            return _run_training(cfg, out_dir)
    except (OSError, RuntimeError, MemoryError) as e:
        err = resource_failure(e, None, _latest(out_dir))
        if err is None:
            raise
        raise err from None
    finally:
        lock.release()


def _latest(out_dir: Path) -> str | None:
    path = latest_checkpoint(out_dir)
    return str(path) if path else None


def _run_training(cfg: DictConfig, out_dir: Path) -> dict:
    if cfg.train.threads:
        torch.set_num_threads(int(cfg.train.threads))
    accel.tune_allocator()
    seed_everything(int(cfg.seed))
    device = torch.device(cfg.device)
    # Independent streams from the one seed: initial weights (dictionary, θ, v) and the env's stimuli.
    init_seed, env_seed, calib_seed = (int(x) for x in np.random.SeedSequence(int(cfg.seed)).generate_state(3))
    gen = torch.Generator().manual_seed(init_seed)
    B = int(cfg.train.num_envs)

    retina = build_retina(cfg.coder).to(device)
    check_memory(cfg)  # before the eyes and the images take it
    coder = build_coder(cfg.coder, retina, gen).to(device)
    env = build_env(cfg, retina, coder, batch=B, seed=env_seed)
    try:
        agent = build_agent(cfg.agent, feature_count(coder, cfg.task.combine), device, gen)
        return _train(cfg, out_dir, retina, coder, env, agent, calib_seed)
    finally:  # however training ends (done, interrupted, failed): the rig's table stopped, its port closed
        close_source(getattr(env, "source", None))


# --- the pieces of the loop ----------------------------------------------------------------------------
def load_resume(cfg: DictConfig, out_dir: Path, device) -> tuple[dict | None, Path | None]:
    """The checkpoint ``train.resume`` names, checked (``auto``: this run's latest one, or none), and its path."""
    asked = cfg.train.get("resume")
    if not asked:
        return None, None
    path = latest_checkpoint(out_dir) if str(asked) == "auto" else Path(str(asked)).expanduser()
    if path is None:  # auto, and nothing to resume: a fresh start
        return None, None
    run_dir = path if path.is_dir() else None
    if run_dir is not None:  # a run directory goes on from its end (last.pt), bit for bit, not from its model (best.pt)
        path = latest_checkpoint(run_dir) or run_dir
    ck = load_checkpoint(path, map_location=device)
    if run_dir is not None and changed_body(ck, cfg) is not None:  # on a changed body the learnt state goes on:
        ck = load_checkpoint(run_dir, map_location=device)  # the run's model, the one evaluated before the change
        path = ck.path
    if "run_state" not in ck and changed_body(ck, cfg) is None:  # a changed body starts its world afresh
        raise ConfigError(
            f"train.resume={asked}: this checkpoint holds no run state (written by an "
            "older version); it can be evaluated but not resumed"
        )
    diffs = config_differences(checkpoint_config(ck), cfg)
    if diffs:
        made = run_overrides(path)
        raise ConfigError(
            f"train.resume={asked}: the checkpoint was trained with another config; "
            "only "
            + ", ".join(RESUME_FREE)
            + " (and perturb=) may change. Differences: "
            + "; ".join(diffs)
            + (f". The run was made with: {' '.join(made)} — repeat those" if made else "")
        )
    return ck, path


def run_overrides(checkpoint: Path) -> list[str]:
    """The command-line overrides of the run a checkpoint belongs to (its ``.hydra/overrides.yaml``), if recorded."""
    for run_dir in (checkpoint, checkpoint.parent, checkpoint.parent.parent):
        f = run_dir / ".hydra" / "overrides.yaml"
        if f.is_file():
            try:
                return [str(o) for o in OmegaConf.load(f) if not str(o).startswith(("train.resume", "hydra."))]
            except Exception:  # noqa: BLE001 - a damaged record only loses the hint
                return []
    return []


def changed_body(resume: dict | None, cfg: DictConfig) -> dict | None:
    """Where ``cfg`` resumes a checkpoint of another body (``perturb=``): the change, as the run records it."""
    if resume is None:
        return None
    before, after = Perturbation.of(checkpoint_config(resume)), Perturbation.of(cfg)
    if before == after:
        return None
    return {"step": int(resume["step"]), "before": before.as_dict(), "after": after.as_dict()}


HPARAMS_SKIPPED = ("train.resume", "train.progress")  # bookkeeping, not a hyperparameter


def hparam_values(cfg: DictConfig) -> dict:
    """The resolved config, flat (``agent.alpha``: 0.1), as HParams values: lists as text, nulls left out."""
    flat = {}

    def walk(prefix: str, node) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif prefix not in HPARAMS_SKIPPED and node is not None:
            flat[prefix] = node if isinstance(node, (bool, int, float, str)) else str(node)

    walk("", OmegaConf.to_container(cfg, resolve=True))
    return flat


def hparam_metrics(cfg: DictConfig) -> list[str]:
    """The scalar tags the HParams dashboard shows as each run's metrics (written by :func:`write_final_metrics`)."""
    tags = [f"summary/{k}" for k in OBJECTIVES.values()]
    if cfg.task.name in SWEEP_TASKS:
        tags += ["depth/mae_test_m", "depth/calibration_fixation_ame_px"]
    return tags


def write_hparams(writer: SummaryWriter, cfg: DictConfig) -> None:
    """The config as HParams in the run's own events file (not ``add_hparams``' sub-run), so that the
    HParams dashboard lists a multirun's or an Optuna study's jobs side by side with their metrics."""
    exp, ssi, sei = hparams(hparam_values(cfg), {tag: float("nan") for tag in hparam_metrics(cfg)})
    for s in (exp, ssi, sei):
        writer.file_writer.add_summary(s)


def write_final_metrics(writer: SummaryWriter, summary: dict, agent_step: int) -> None:
    """The training AME objectives at the end, under the tags :func:`hparam_metrics` names."""
    for key in OBJECTIVES.values():
        if summary.get(key) is not None:
            writer.add_scalar(f"summary/{key}", summary[key], agent_step)


class StepSizes:
    """The annealed step sizes: the agent's scale ``c_t`` on α, β, ξ and each coder scale's ``η·c_t``."""

    def __init__(self, cfg: DictConfig, agent, coder):
        self.agent, self.coder = agent, coder
        self.anneal_agent, self.anneal_coder = cfg.agent.anneal_steps, cfg.coder.anneal_steps
        self.coder_lr = {name: c.lr for name, c in coder.coders.items()}  # η of each scale before annealing

    def apply(self, step: int) -> None:
        """The step sizes of training step ``step`` (1-based)."""
        if self.anneal_agent:
            self.agent.loss.set_step_scale(step_size_scale(step - 1, self.anneal_agent))
        if self.anneal_coder:
            c = step_size_scale(step - 1, self.anneal_coder)
            for name, coder_s in self.coder.coders.items():
                coder_s.lr = self.coder_lr[name] * c

    def current(self) -> dict:
        """What is in use now, for the log: the agent's step scale and each coder scale's η."""
        return {
            "agent_step_scale": float(self.agent.loss.step_scale),
            **{f"coder_lr_{name}": float(c.lr) for name, c in self.coder.coders.items()},
        }


class Checkpoints:
    """Checkpoints of the current state under ``checkpoints/``, never of a faulty one; remembers the last
    good one for the fault message."""

    def __init__(self, ck_dir: Path, cfg_yaml: str, env, coder, agent, optim, history: list, extra: dict):
        self.dir, self.cfg_yaml, self.env = ck_dir, cfg_yaml, env
        self.coder, self.agent, self.optim = coder, agent, optim
        self.history, self.extra = history, extra  # extra: the depth head and its data, once calibrated
        self.last_good: str | None = None
        ck_dir.mkdir(parents=True, exist_ok=True)

    def fault(self, step: int, what: str) -> NumericalFault:
        return NumericalFault(fault_message(step, what, self.last_good))

    def payload(self, step: int, td, log: TrainLog) -> dict:
        return {
            "step": step,
            "config": self.cfg_yaml,
            "coder": self.coder.state_dict(),
            "agent": self.agent.state_dict(),
            "optimizer": self.optim.state_dict(),
            "history": self.history,
            **self.extra,
            "run_state": run_state(self.env, td, log.acc, log.trials),
        }

    def check_disk(self, step: int, td, log: TrainLog, steps: int, every: int, select: bool = False) -> None:
        """Enough free disk for the checkpoints still to come (their size measured on the current state)?"""
        count = steps // every - (step // every) + 1 + int(select)  # step_*.pt still to come, last.pt (and best.pt)
        check_disk(self.dir, len(checkpoint_bytes(self.payload(step, td, log))), count)

    def save(self, step: int, td, log: TrainLog, *names: str) -> None:
        what = find_fault(None, self.agent, self.coder)
        if what:
            raise self.fault(step, what)
        payload = self.payload(step, td, log)
        for name in names:
            try:
                save_checkpoint(self.dir / name, payload)
            except OSError as e:  # a full disk (ENOSPC), a file-size limit (EFBIG), a folder gone read-only
                e.filename = e.filename or str(self.dir / name)
                err = resource_failure(e, step, self.last_good)
                if err is None:
                    raise
                raise err from None
            self.last_good = str(self.dir / name)


class Learner:
    """One step of every eye: the policy acts, the env moves and codes (the coder learns), the loss steps
    the agent, the feature statistics absorb the views; a value that became NaN or inf stops it."""

    def __init__(self, cfg: DictConfig, env, agent, coder, optim, fused, checkpoints: Checkpoints):
        self.env, self.agent, self.coder, self.optim = env, agent, coder, optim
        self.fused, self.checkpoints = fused, checkpoints
        self.stats_at_onset = cfg.agent.feature_stats == "onset"
        self.every_step = torch.device(cfg.device).type == "cpu"
        self.log_every = int(cfg.train.log_every)
        self.one_eye = int(cfg.train.num_envs) == 1

    def step(self, step: int, td):
        """``(out, next td, losses)`` of training step ``step``."""
        agent = self.agent
        try:
            if self.fused is not None:  # the same step on plain tensors (motionparallax/accel/fused.py)
                out, td, losses = self.fused.step(td, update_stats=not self.stats_at_onset)
            else:
                with torch.no_grad():
                    agent.policy(td)
                out, td = self.env.step_and_maybe_reset(td)
                losses = agent.loss(out)
                total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                self.optim.step()
        except (ValueError, RuntimeError) as e:  # e.g. a Categorical refusing NaN logits
            what = find_fault(td, agent, self.coder)
            if what:
                raise self.checkpoints.fault(step, what) from e
            raise
        # Every step on the CPU; on a GPU only at the log steps (each check is a host-device sync).
        reward = out["next"]["reward"]
        if (self.every_step or step % self.log_every == 0) and not (
            math.isfinite(reward.item()) if self.one_eye else bool(torch.isfinite(reward).all())
        ):
            raise self.checkpoints.fault(step, find_fault(out, agent, self.coder) or "the reward")
        if self.stats_at_onset:  # statistics of the stimulus-onset views only: a policy-independent distribution
            onset = td["iteration"].reshape(-1) == 0
            if onset.any():
                agent.scaler.update(td["pooled_activity"][onset])
        elif self.fused is None:  # every view the policy acts on (the next state, or a new stimulus' first view);
            agent.scaler.update(td["pooled_activity"])  # the fused step has folded it in already
        return out, td, losses

    def check(self, step: int, td) -> None:
        """Every weight and the observation finite (at the log steps)."""
        what = find_fault(td, self.agent, self.coder)
        if what:
            raise self.checkpoints.fault(step, what)


class TrainLog:
    """The step's numbers accumulated every step, written every ``train.log_every`` steps to TensorBoard
    (against agent steps, step × B) and to the AME history; the AME over the last 100 trials (eq. 2.16)."""

    KEYS = ("reward", "err", "ent", "act", "ret", "mask", "td")

    def __init__(self, cfg: DictConfig, writer: SummaryWriter, retina, coder, history: list, bar: tqdm):
        self.writer, self.retina, self.coder, self.history, self.bar = writer, retina, coder, history, bar
        self.B = int(cfg.train.num_envs)
        self.one_eye = self.B == 1
        self.ame_it = int(cfg.task.ame_iteration)
        self.n_actions = len(cfg.agent.actions)
        self.trials: deque[float] = deque(maxlen=100)  # eq. 2.16: AME over the last 100 trials
        self.acc: dict = {k: [] for k in self.KEYS}
        self.t_log = time.perf_counter()

    def record(self, out, losses) -> None:
        nxt = out["next"]
        acc = self.acc
        if self.one_eye:  # the batch means of one eye are its values (views: no arithmetic)
            acc["reward"].append(nxt["reward"].view(()))
            acc["err"].append(nxt["reconstruction_error"][0])
        else:
            acc["reward"].append(nxt["reward"].mean())
            acc["err"].append(nxt["reconstruction_error"].mean(0))
        acc["ent"].append(losses["entropy"])
        acc["td"].append(losses["td_error"])
        acc["act"].append(out["action"].reshape(-1))
        acc["ret"].append(nxt["retinal_disparity"].reshape(-1).abs())
        acc["mask"].append(nxt["iteration"].reshape(-1) == self.ame_it)

    def write(self, step: int, losses, step_sizes: dict) -> None:
        acc, w, x = self.acc, self.writer, step * self.B
        ret, mask = torch.cat(acc["ret"]), torch.cat(acc["mask"])
        self.trials.extend(ret[mask].tolist())
        ame = sum(self.trials) / len(self.trials) if self.trials else float("nan")
        now = time.perf_counter()
        sps = len(acc["reward"]) * self.B / (now - self.t_log)
        self.t_log = now
        errs = torch.stack(acc["err"]).mean(0)
        w.add_scalar("train/reward", torch.stack(acc["reward"]).mean().item(), x)
        for name, e in zip(self.coder.scales, errs.tolist()):
            w.add_scalar(f"train/reconstruction_error_{name}", e, x)
        w.add_scalar("train/ame_px", ame, x)
        w.add_scalar("train/policy_entropy", torch.stack(acc["ent"]).mean().item(), x)
        w.add_scalar("losses/td_error", torch.stack(acc["td"]).mean().item(), x)
        w.add_scalar("losses/avg_reward", losses["avg_reward"].item(), x)
        w.add_scalar("losses/natural_gradient_norm", losses["natural_gradient_norm"].item(), x)
        w.add_histogram("train/actions", torch.cat(acc["act"]).float(), x, bins=self.n_actions)
        w.add_scalar("time/steps_per_second", sps, x)
        for name, v in step_sizes.items():
            w.add_scalar(f"schedule/{name}", v, x)
        self.history.append([step, ame])
        self.bar.set_postfix(ame_px=f"{ame:.2f}", sps=f"{sps:.0f}")
        self.bar.update(step - self.bar.n)
        self.acc = {k: [] for k in self.acc}

    def atoms(self, step: int) -> None:
        for name in self.coder.scales:
            self.writer.add_image(
                f"coder/atoms_{name}", atoms_image(self.coder.coders[name].dictionary, self.retina.patch), step * self.B
            )


def calibrate(
    cfg: DictConfig, out_dir: Path, retina, coder, agent, env, calib_seed: int, writer: SummaryWriter, agent_step: int
) -> tuple[dict, dict]:
    """Parallax: the depth head fitted on greedy sweeps (eq. 3.1); returns the checkpoint's extra entries and
    the summary's, and logs the fit."""
    t_cal = time.perf_counter()
    with torch.random.fork_rng(devices=[]):  # the run's RNG as training left it: a resumed last.pt goes on as if
        head, data, fit = calibrate_depth(cfg, retina, coder, agent, env.source, calib_seed)  # never stopped
    writer.add_histogram("depth/test_error_m", torch.tensor(fit["test_errors_m"]), agent_step)
    for split, v in fit["mae_m"].items():
        writer.add_scalar(f"depth/mae_{split}_m", v, agent_step)
    writer.add_scalar("depth/calibration_fixation_ame_px", fit["calibration_fixation_ame_px"], agent_step)
    writer.add_figure("depth/error_histogram", error_histogram_figure(fit["test_errors_m"]), agent_step)
    plot_error_histogram(fit["test_errors_m"], out_dir / "depth_error_histogram.png")
    return (
        {"depth_head": head.state_dict(), "depth_data": data},
        {
            "depth_fit": {k: v for k, v in fit.items() if k != "test_errors_m"},
            "calibration_s": time.perf_counter() - t_cal,
        },
    )


def end_as_step(cfg: DictConfig, step: int) -> list[str]:
    """Where a run that chooses its stop ends on a multiple of ``train.checkpoint_every``: its end also as a step
    checkpoint, so that the same run continued later (``train.resume=auto``) has every candidate of one that never
    stopped."""
    return [f"step_{step:08d}.pt"] if selects(cfg) and step % int(cfg.train.checkpoint_every) == 0 else []


def choose_stop(cfg, retina, coder, agent, env, checkpoints: Checkpoints, td, log: TrainLog, calib_seed, writer):
    """``train.select``: the checkpoint that fixates the validation set best, with its own depth head, as
    ``checkpoints/best.pt``; returns the summary's entries (none where only the end competes)."""
    steps, B = int(cfg.train.steps), int(cfg.train.num_envs)
    t_sel = time.perf_counter()
    with torch.random.fork_rng(devices=[]):  # as calibrate's: the run's RNG as training left it
        chosen = select_stop(cfg, checkpoints.dir, retina, coder, agent, steps, [calib_seed, 1], checkpoints.history)
    if chosen is None:
        return {}
    record = selection_record(cfg, chosen)
    for step, ame in record["curve"]:
        writer.add_scalar("select/fixation_ame_px", ame, step * B)
    out = {"selection": record, "checkpoint": str(checkpoints.dir / BEST)}
    if chosen["checkpoint"] is None:  # the end won: last.pt as it is
        payload = {**checkpoints.payload(steps, td, log), "selection": record}
    else:  # an earlier step: its state, the run's config, a depth head of its own
        with torch.random.fork_rng(devices=[]):
            head, data, fit = calibrate_depth(cfg, retina, chosen["coder"], chosen["agent"], env.source, calib_seed)
        payload = {
            **chosen["checkpoint"],
            "config": checkpoints.cfg_yaml,
            "depth_head": head.state_dict(),
            "depth_data": data,
            "selection": record,
        }
        for split, v in fit["mae_m"].items():
            writer.add_scalar(f"select/depth_mae_{split}_m", v, steps * B)
        out["depth_fit"] = {k: v for k, v in fit.items() if k != "test_errors_m"}  # the run's model's
    save_checkpoint(checkpoints.dir / BEST, payload)
    out["selection_s"] = time.perf_counter() - t_sel
    return out


def run_summary(
    cfg: DictConfig,
    history: list,
    steps_run: int,
    steps_done: int,
    wall: float,
    ck_dir: Path,
    started_at: float,
    resumed: tuple | None,
) -> dict:
    """``train_summary.json``: the objectives, the speed, where the checkpoint is, when and where it ran."""
    B = int(cfg.train.num_envs)
    curve = learning_curve_summary(history, float(cfg.train.objective_tail))
    summary = {
        "steps": steps_done,
        "num_envs": B,
        **curve,
        "objective": OBJECTIVES[cfg.train.objective],
        "wall_time_s": wall,
        "agent_steps_per_s": steps_run * B / wall,
        "checkpoint": str(ck_dir / "last.pt"),
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started_at": started_at,
    }
    if resumed is not None:
        summary["resumed_from"] = {"checkpoint": str(resumed[0]), "step": int(resumed[1])}
    return summary


def write_summary(out_dir: Path, summary: dict) -> None:
    summary["finished_at"] = time.time()
    atomic_write_bytes(out_dir / "train_summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))


# --- the loop ------------------------------------------------------------------------------------------
def _train(cfg: DictConfig, out_dir: Path, retina, coder, env, agent, calib_seed: int) -> dict:
    """The training loop and, for parallax, the depth calibration after it (see :func:`run_training`)."""
    device = torch.device(cfg.device)
    B = int(cfg.train.num_envs)
    steps = int(cfg.train.steps)
    optim = torch.optim.SGD(agent.loss.parameters(), lr=1.0)
    resume, resume_path = load_resume(cfg, out_dir, device)

    ck_dir = out_dir / "checkpoints"
    writer = SummaryWriter(str(out_dir / "tb"), purge_step=int(resume["step"]) * B + 1 if resume else None)
    cfg_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    writer.add_text("hyperparameters", "```\n" + cfg_yaml + "\n```", 0)
    write_hparams(writer, cfg)
    history: list[list[float]] = []
    extra: dict = {}  # the depth head and its data, once calibrated (parallax)
    checkpoints = Checkpoints(ck_dir, cfg_yaml, env, coder, agent, optim, history, extra)
    step_sizes = StepSizes(cfg, agent, coder)

    try:
        fused = accel.select_step(cfg, env, agent)  # None: TorchRL's step below
    except TypeError as e:  # an env without the plain-tensor step
        raise ConfigError(f"train.fused=true: {e}") from None
    start = 1
    bar = tqdm(
        total=steps,
        initial=int(resume["step"]) if resume else 0,
        disable=not cfg.train.progress,
        unit="step",
        dynamic_ncols=True,
    )
    log = TrainLog(cfg, writer, retina, coder, history, bar)
    body_change = changed_body(resume, cfg)
    if resume is None:
        td = env.reset()
        agent.scaler.update(td["pooled_activity"])
    elif body_change is not None:  # the learnt state goes on; the world (env) starts afresh, as the body changed
        load_state(coder, resume["coder"], resume, "coder")
        load_state(agent, resume["agent"], resume, "agent")
        if resume.get("optimizer") is not None:  # (plain SGD: no state; a cue embedded in an integrated run has none)
            load_state(optim, resume["optimizer"], resume, "optimizer")
        history.extend(resume.get("history", []))
        extra.update({k: resume[k] for k in ("depth_head", "depth_data") if k in resume})  # the stale head
        extra["body_changes"] = [*resume.get("body_changes", []), body_change]
        td = env.reset()
        start = int(resume["step"]) + 1
        checkpoints.last_good = str(resume_path)
        writer.add_text("body_change", json.dumps(body_change), start - 1)
    else:  # everything as it was after step resume["step"], so the run goes on as if never stopped
        load_state(coder, resume["coder"], resume, "coder")
        load_state(agent, resume["agent"], resume, "agent")
        load_state(optim, resume.get("optimizer"), resume, "optimizer")
        try:
            history.extend(resume["history"])
            td, log.acc, past_trials = restore_run_state(resume["run_state"], env)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as e:
            raise CheckpointError(
                f"{resume_path}: damaged checkpoint: its run state does not fit the run "
                f"({type(e).__name__}: {' '.join(str(e).split())[:200]})"
            ) from None
        log.trials.extend(past_trials)
        if "body_changes" in resume:  # a run on a changed body keeps its (stale) head until it is recalibrated
            extra.update({k: resume[k] for k in ("depth_head", "depth_data", "body_changes") if k in resume})
        start = int(resume["step"]) + 1
        checkpoints.last_good = str(resume_path)
    checkpoints.check_disk(start - 1, td, log, steps, int(cfg.train.checkpoint_every), selects(cfg))
    (ck_dir / BEST).unlink(missing_ok=True)  # what it chose is not this run's: it exists beside its summary only
    learner = Learner(cfg, env, agent, coder, optim, fused, checkpoints)

    started_at = time.time()  # wall clock (epoch s): when jobs of a sweep ran, next to pid and host
    t0 = log.t_log = time.perf_counter()
    log_every, atoms_every = int(cfg.train.log_every), int(cfg.train.atoms_every)  # not read per step
    checkpoint_every = int(cfg.train.checkpoint_every)
    step_done, interrupted = start - 1, None
    with StopSignals() as signals:
        for step in range(start, steps + 1):
            step_sizes.apply(step)
            out, td, losses = learner.step(step, td)
            log.record(out, losses)
            if step % log_every == 0 or step == steps:
                learner.check(step, td)
                log.write(step, losses, step_sizes.current())
            if step % atoms_every == 0 or step == steps:
                log.atoms(step)
            step_done = step
            if signals.received:  # SIGINT/SIGTERM: the step is finished; write a checkpoint and stop
                interrupted = signals.received
                break
            if step % checkpoint_every == 0 and step != steps:
                checkpoints.save(step, td, log, f"step_{step:08d}.pt", "last.pt")
    bar.close()
    wall = time.perf_counter() - t0

    summary = run_summary(
        cfg,
        history,
        step_done - start + 1,
        step_done,
        wall,
        ck_dir,
        started_at,
        (resume_path, resume["step"]) if resume is not None else None,
    )
    if extra.get("body_changes"):
        summary["body_changes"] = extra["body_changes"]
    source = getattr(env, "source", None)
    rig = source.stats() if hasattr(source, "stats") else None  # the rig, online: what the table did while learning
    if rig is not None:
        summary["rig"] = {"training": rig, "moves_per_step": rig["moves"] / max(step_done - start + 1, 1)}
    if interrupted:  # no calibration: a partly trained eye would give a meaningless depth head
        checkpoints.save(step_done, td, log, "last.pt", *end_as_step(cfg, step_done))
        summary.update({"interrupted": interrupted, "planned_steps": steps})
        write_summary(out_dir, summary)
        writer.close()
        return summary
    if getattr(source, "renders", 0):  # a rendered scene: how much of the wall time rendering took
        summary.update(
            {
                "renders": source.renders,
                "render_s": source.render_seconds,
                "renders_per_s": source.renders / max(source.render_seconds, 1e-9),
            }
        )
    if cfg.task.name in SWEEP_TASKS and (cfg.train.get("calibrate", True) or "depth_head" not in extra):
        checkpoints.save(steps, td, log, "last.pt")  # the agent is safe before calibration starts
        ck_extra, fit_summary = calibrate(cfg, out_dir, retina, coder, agent, env, calib_seed, writer, steps * B)
        extra.update(ck_extra)
        summary.update(fit_summary)
        if rig is not None:
            total = source.stats()
            summary["rig"]["calibration"] = {k: v - rig[k] for k, v in total.items() if k != "positions_mm"}
    checkpoints.save(steps, td, log, "last.pt", *end_as_step(cfg, steps))
    if selects(cfg) and "depth_fit" in summary:  # the stop chosen on validation (runtime/selection.py)
        chosen = choose_stop(cfg, retina, coder, agent, env, checkpoints, td, log, calib_seed, writer)
        if "depth_fit" in chosen:  # depth_fit: the model's (best.pt); the end's beside it
            summary["end_depth_fit"] = summary["depth_fit"]
        summary.update(chosen)
    write_summary(out_dir, summary)
    write_final_metrics(writer, summary, steps * B)
    writer.add_scalar("time/wall_s", wall, steps * B)
    writer.close()
    return summary


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Train; return the objective ``train.objective`` names (default ``final``: ``train_ame_px``, as always).

    In a multirun (``-m``: a seed sweep, an Optuna study) a run that diverges does not end the sweep: its
    one-line error is printed and the job is recorded as failed (Optuna: a failed trial) while the other
    jobs go on; a config mistake still stops everything at once (exit 2)."""
    hc = HydraConfig.get()
    run_app(check_overrides, list(hc.overrides.task), "config", "mp-train")  # a +key no setting has: exit 2
    summary = run_app(run_training, cfg, hc.runtime.output_dir, raise_faults=hc.mode == RunMode.MULTIRUN)
    print(json.dumps(summary, indent=2))
    return summary[summary["objective"]]
