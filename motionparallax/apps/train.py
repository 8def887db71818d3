"""Training app: ``python -m motionparallax.apps.train`` / ``mp-train`` (Hydra 1.3).

One readable loop: the policy picks a vergence change for each of the ``B`` eyes, the env moves the
eyes, codes the new views (the coder learns from them) and returns the pooled activity and the reward
``−(e_C + e_F)``; the natural actor-critic loss steps θ, v, w and Ĵ with plain SGD at lr = 1 (see
:mod:`motionparallax.agent.nac`), and the feature statistics absorb the new pooled activity.  Everything is
written under the run's output dir: TensorBoard events in ``tb/``, checkpoints in ``checkpoints/``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from collections import deque
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from motionparallax.runtime.factory import (ConfigError, build_agent, build_coder, build_env, build_retina, check_common, close_source,
                    seed_everything)
from motionparallax.depth.calibration import calibrate_depth
from motionparallax import accel
from motionparallax.runtime.cli import CONF_DIR, run_app
from motionparallax.runtime.checkpoint import atomic_write_bytes, checkpoint_config, load_checkpoint, save_checkpoint
from motionparallax.envs.vergence import feature_count
from motionparallax.runtime.guard import NumericalFault, StopSignals, fault_message, find_fault
from motionparallax.apps.plots import error_histogram_figure, plot_error_histogram
from motionparallax.runtime.resume import RESUME_FREE, config_differences, restore_run_state, run_state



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
        grid[r * (patch + 1) : r * (patch + 1) + patch, c * (2 * patch + 1) : c * (2 * patch + 1) + 2 * patch] = cells[i]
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
    return {"train_ame_px": history[-1][1], "train_ame_mean_px": mean(history),
            "train_ame_tail_px": mean(history[-n_tail:])}


def run_training(cfg: DictConfig, out_dir: str | Path) -> dict:
    """Train as configured, writing TensorBoard events and checkpoints under ``out_dir``; returns a summary."""
    out_dir = Path(out_dir)
    check_common(cfg)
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
    coder = build_coder(cfg.coder, retina, gen).to(device)
    env = build_env(cfg, retina, coder, batch=B, seed=env_seed)
    try:
        agent = build_agent(cfg.agent, feature_count(coder, cfg.task.combine), device, gen)
        return _train(cfg, out_dir, retina, coder, env, agent, calib_seed)
    finally:  # however training ends (done, interrupted, failed): the rig's table stopped, its port closed
        close_source(getattr(env, "source", None))


def _train(cfg: DictConfig, out_dir: Path, retina, coder, env, agent, calib_seed: int) -> dict:
    """The training loop and, for parallax, the depth calibration after it (see :func:`run_training`)."""
    device = torch.device(cfg.device)
    B = int(cfg.train.num_envs)
    optim = torch.optim.SGD(agent.loss.parameters(), lr=1.0)

    resume = None
    if cfg.train.get("resume"):
        resume = load_checkpoint(cfg.train.resume, map_location=device)
        if "run_state" not in resume:
            raise ConfigError(f"train.resume={cfg.train.resume}: this checkpoint holds no run state (written by an "
                              "older version); it can be evaluated but not resumed")
        diffs = config_differences(checkpoint_config(resume), cfg)
        if diffs:
            raise ConfigError(f"train.resume={cfg.train.resume}: the checkpoint was trained with another config; "
                              "only " + ", ".join(RESUME_FREE) + " may change. Differences: " + "; ".join(diffs))

    ck_dir = out_dir / "checkpoints"
    ck_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(out_dir / "tb"), purge_step=resume["step"] + 1 if resume else None)
    cfg_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    writer.add_text("hyperparameters", "```\n" + cfg_yaml + "\n```", 0)

    history: list[list[float]] = []
    trials: deque[float] = deque(maxlen=100)  # eq. 2.16: AME over the last 100 trials
    steps = int(cfg.train.steps)
    ame_it = int(cfg.task.ame_iteration)
    n_actions = len(cfg.agent.actions)
    log_every = int(cfg.train.log_every)

    extra: dict = {}  # the depth head and its data, once calibrated (parallax)

    def payload(step: int, resumable: bool = True) -> dict:
        p = {"step": step, "config": cfg_yaml, "coder": coder.state_dict(), "agent": agent.state_dict(),
             "optimizer": optim.state_dict(), "history": history, **extra}
        if resumable:
            p["run_state"] = run_state(env, td, acc, trials)
        return p

    coder_lr = {name: c.lr for name, c in coder.coders.items()}
    anneal_agent, anneal_coder = cfg.agent.anneal_steps, cfg.coder.anneal_steps

    stats_at_onset = cfg.agent.feature_stats == "onset"
    try:
        fused = accel.select_step(cfg, env, agent)  # None: TorchRL's step below
    except TypeError as e:  # an env without the plain-tensor step
        raise ConfigError(f"train.fused=true: {e}") from None
    start = 1
    if resume is None:
        td = env.reset()
        agent.scaler.update(td["pooled_activity"])
        acc = {"reward": [], "err": [], "ent": [], "act": [], "ret": [], "mask": [], "td": []}
    else:  # everything as it was after step resume["step"], so the run goes on as if never stopped
        coder.load_state_dict(resume["coder"])
        agent.load_state_dict(resume["agent"])
        optim.load_state_dict(resume["optimizer"])
        history.extend(resume["history"])
        td, acc, past_trials = restore_run_state(resume["run_state"], env)
        trials.extend(past_trials)
        start = int(resume["step"]) + 1
    last_good: list[str | None] = [None]

    def checkpoint(step: int, *names: str, resumable: bool = True) -> None:
        """Write checkpoints of the current state, never of a faulty one."""
        what = find_fault(None, agent, coder)
        if what:
            raise NumericalFault(fault_message(step, what, last_good[0]))
        for name in names:
            save_checkpoint(ck_dir / name, payload(step, resumable))
        last_good[0] = str(ck_dir / names[-1])

    started_at = time.time()  # wall clock (epoch s): when jobs of a sweep ran, next to pid and host
    t0 = t_log = time.perf_counter()
    bar = tqdm(total=steps, initial=start - 1, disable=not cfg.train.progress, unit="step", dynamic_ncols=True)
    atoms_every, checkpoint_every = int(cfg.train.atoms_every), int(cfg.train.checkpoint_every)  # not read per step
    one_eye = B == 1
    step_done, interrupted = start - 1, None
    with StopSignals() as signals:
        for step in range(start, steps + 1):
            if anneal_agent:
                agent.loss.set_step_scale(step_size_scale(step - 1, anneal_agent))
            if anneal_coder:
                c = step_size_scale(step - 1, anneal_coder)
                for name, coder_s in coder.coders.items():
                    coder_s.lr = coder_lr[name] * c
            try:
                if fused is not None:  # the same step on plain tensors (motionparallax/fused.py)
                    out, td, losses = fused.step(td, update_stats=not stats_at_onset)
                else:
                    with torch.no_grad():
                        agent.policy(td)
                    out, td = env.step_and_maybe_reset(td)
                    losses = agent.loss(out)
                    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                    optim.zero_grad(set_to_none=True)
                    total.backward()
                    optim.step()
            except (ValueError, RuntimeError) as e:  # e.g. a Categorical refusing NaN logits
                what = find_fault(td, agent, coder)
                if what:
                    raise NumericalFault(fault_message(step, what, last_good[0])) from e
                raise
            nxt = out["next"]
            # Every step on the CPU; on a GPU only at the log steps below (each check is a host-device sync).
            reward = nxt["reward"]
            if (device.type == "cpu" or step % log_every == 0) and not (
                    math.isfinite(reward.item()) if one_eye else bool(torch.isfinite(reward).all())):
                raise NumericalFault(fault_message(step, find_fault(out, agent, coder) or "the reward", last_good[0]))
            if stats_at_onset:  # statistics of the stimulus-onset views only: a policy-independent distribution
                onset = td["iteration"].reshape(-1) == 0
                if onset.any():
                    agent.scaler.update(td["pooled_activity"][onset])
            elif fused is None:  # every view the policy acts on (the next state, or a new stimulus' first view);
                agent.scaler.update(td["pooled_activity"])  # the fused step has folded it in already

            if one_eye:  # the batch means of one eye are its values (views: no arithmetic)
                acc["reward"].append(reward.view(()))
                acc["err"].append(nxt["reconstruction_error"][0])
            else:
                acc["reward"].append(reward.mean())
                acc["err"].append(nxt["reconstruction_error"].mean(0))
            acc["ent"].append(losses["entropy"])
            acc["td"].append(losses["td_error"])
            acc["act"].append(out["action"].reshape(-1))
            acc["ret"].append(nxt["retinal_disparity"].reshape(-1).abs())
            acc["mask"].append(nxt["iteration"].reshape(-1) == ame_it)

            if step % log_every == 0 or step == steps:
                what = find_fault(td, agent, coder)
                if what:
                    raise NumericalFault(fault_message(step, what, last_good[0]))
                ret, mask = torch.cat(acc["ret"]), torch.cat(acc["mask"])
                trials.extend(ret[mask].tolist())
                ame = sum(trials) / len(trials) if trials else float("nan")
                now = time.perf_counter()
                sps = len(acc["reward"]) * B / (now - t_log)
                t_log = now
                errs = torch.stack(acc["err"]).mean(0)
                writer.add_scalar("train/reward", torch.stack(acc["reward"]).mean().item(), step)
                for name, e in zip(coder.scales, errs.tolist()):
                    writer.add_scalar(f"train/reconstruction_error_{name}", e, step)
                writer.add_scalar("train/ame_px", ame, step)
                writer.add_scalar("train/policy_entropy", torch.stack(acc["ent"]).mean().item(), step)
                writer.add_scalar("losses/td_error", torch.stack(acc["td"]).mean().item(), step)
                writer.add_scalar("losses/avg_reward", losses["avg_reward"].item(), step)
                writer.add_scalar("losses/natural_gradient_norm", losses["natural_gradient_norm"].item(), step)
                writer.add_histogram("train/actions", torch.cat(acc["act"]).float(), step, bins=n_actions)
                writer.add_scalar("time/steps_per_second", sps, step)
                history.append([step, ame])
                bar.set_postfix(ame_px=f"{ame:.2f}", sps=f"{sps:.0f}")
                bar.update(step - bar.n)
                acc = {k: [] for k in acc}
            if step % atoms_every == 0 or step == steps:
                for name in coder.scales:
                    writer.add_image(f"coder/atoms_{name}", atoms_image(coder.coders[name].dictionary, retina.patch), step)
            step_done = step
            if signals.received:  # SIGINT/SIGTERM: the step is finished; write a checkpoint and stop
                interrupted = signals.received
                break
            if step % checkpoint_every == 0 and step != steps:
                checkpoint(step, f"step_{step:08d}.pt", "last.pt")
    bar.close()
    wall = time.perf_counter() - t0
    curve = learning_curve_summary(history, float(cfg.train.objective_tail))
    summary = {"steps": step_done, "num_envs": B, **curve, "objective": OBJECTIVES[cfg.train.objective],
               "wall_time_s": wall, "agent_steps_per_s": (step_done - start + 1) * B / wall,
               "checkpoint": str(ck_dir / "last.pt"), "pid": os.getpid(), "host": socket.gethostname(),
               "started_at": started_at}
    if resume is not None:
        summary["resumed_from"] = {"checkpoint": str(cfg.train.resume), "step": int(resume["step"])}
    source = getattr(env, "source", None)
    rig = source.stats() if hasattr(source, "stats") else None  # the rig, online: what the table did while learning
    if rig is not None:
        summary["rig"] = {"training": rig, "moves_per_step": rig["moves"] / max(step_done - start + 1, 1)}
    if interrupted:  # no calibration: a partly trained eye would give a meaningless depth head
        checkpoint(step_done, "last.pt")
        summary.update({"interrupted": interrupted, "planned_steps": steps})
        summary["finished_at"] = time.time()
        atomic_write_bytes(out_dir / "train_summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
        writer.close()
        return summary
    if getattr(source, "renders", 0):  # a rendered scene: how much of the wall time rendering took
        summary.update({"renders": source.renders, "render_s": source.render_seconds,
                        "renders_per_s": source.renders / max(source.render_seconds, 1e-9)})
    if cfg.task.name == "parallax":
        checkpoint(steps, "last.pt")  # the agent is safe before calibration starts
        t_cal = time.perf_counter()
        head, data, fit = calibrate_depth(cfg, retina, coder, agent, env.source, calib_seed)
        extra.update({"depth_head": head.state_dict(), "depth_data": data})
        summary.update({"depth_fit": {k: v for k, v in fit.items() if k != "test_errors_m"},
                        "calibration_s": time.perf_counter() - t_cal})
        writer.add_histogram("depth/test_error_m", torch.tensor(fit["test_errors_m"]), steps)
        for split, v in fit["mae_m"].items():
            writer.add_scalar(f"depth/mae_{split}_m", v, steps)
        writer.add_scalar("depth/calibration_fixation_ame_px", fit["calibration_fixation_ame_px"], steps)
        writer.add_figure("depth/error_histogram", error_histogram_figure(fit["test_errors_m"]), steps)
        plot_error_histogram(fit["test_errors_m"], out_dir / "depth_error_histogram.png")
        if rig is not None:
            total = source.stats()
            summary["rig"]["calibration"] = {k: v - rig[k] for k, v in total.items() if k != "positions_mm"}
    checkpoint(steps, "last.pt")
    summary["finished_at"] = time.time()
    atomic_write_bytes(out_dir / "train_summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    writer.add_scalar("time/wall_s", wall, steps)
    writer.close()
    return summary


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Train; return the objective ``train.objective`` names (default ``final``: ``train_ame_px``, as always).

    In a multirun (``-m``: a seed sweep, an Optuna study) a run that diverges does not end the sweep: its
    one-line error is printed and the job is recorded as failed (Optuna: a failed trial) while the other
    jobs go on; a config mistake still stops everything at once (exit 2)."""
    hc = HydraConfig.get()
    summary = run_app(run_training, cfg, hc.runtime.output_dir, raise_faults=hc.mode == RunMode.MULTIRUN)
    print(json.dumps(summary, indent=2))
    return summary[summary["objective"]]


if __name__ == "__main__":
    main()
