"""Evaluation app: ``python -m motionparallax.evaluate checkpoint=PATH [data.images=DIR]``.

Runs the learned policy greedily (the most probable action), with no learning of the coder, the policy
or the feature statistics, over ``trials`` stimuli at once: each trial is one image, window and input
disparity, the vergence starts at 0, and the error is read after ``task.ame_iteration`` actions
(eq. 2.16).  Disparities cover the range evenly so that the error per disparity is meaningful.
Writes ``metrics.json``, ``ame_curve.png`` (the training AME, fig. 2.11) and ``tracking.png``
(fig. 2.13/2.14) to the run's output dir.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp  # noqa: E402

from .build import build_vergence_env, load_trained, seed_everything  # noqa: E402
from .checkpoint import atomic_write_bytes, load_checkpoint  # noqa: E402
from .train import CONF_DIR  # noqa: E402


def trial_disparities(n: int, max_disparity: float, integer: bool) -> torch.Tensor:
    if integer:
        m = int(max_disparity)
        return torch.tensor([(-m + i % (2 * m + 1)) for i in range(n)], dtype=torch.float32)
    return torch.linspace(-max_disparity, max_disparity, n)


@torch.no_grad()
def greedy_trials(cfg, retina, coder, agent, *, trials: int, seed: int) -> dict:
    """AME of the greedy policy over ``trials`` fresh stimuli; returns metrics."""
    env = build_vergence_env(cfg, retina, coder, batch=trials, seed=seed, learn_coder=False)
    disp = trial_disparities(trials, float(cfg.data.max_disparity), bool(cfg.data.integer_disparity))
    env.override_disparity = disp
    it = int(cfg.task.ame_iteration)
    curve = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        curve.append(td["retinal_disparity"].abs().mean().item())
        for _ in range(it):
            agent.policy(td)
            td = step_mdp(env.step(td))
            curve.append(td["retinal_disparity"].abs().mean().item())
    err = td["retinal_disparity"].reshape(-1).abs().cpu()
    per = {}
    for d in torch.unique(disp).tolist():
        m = disp == d
        per[f"{d:g}"] = err[m].mean().item()
    return {"ame_px": err.mean().item(), "n_trials": trials, "ame_iteration": it,
            "max_abs_error_px": err.max().item(), "fixated_fraction": (err <= 0.5).float().mean().item(),
            "mae_per_disparity_px": per, "mean_abs_error_by_iteration_px": curve}


@torch.no_grad()
def tracking_test(cfg, retina, coder, agent, *, disparities, steps_per_disparity: int, seed: int) -> dict:
    """One eye on one image; the input disparity steps through ``disparities`` and the vergence follows."""
    env = build_vergence_env(cfg, retina, coder, batch=1, seed=seed, learn_coder=False, stimulus_period=10**9)
    env.override_disparity = torch.tensor([float(disparities[0])])
    dis, ver = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        env.reset()
        for d in disparities:
            td = env.set_disparity(float(d))
            for _ in range(steps_per_disparity):
                agent.policy(td)
                td = step_mdp(env.step(td))
                dis.append(float(d))
                ver.append(td["vergence"].item())
    return {"disparity": dis, "vergence": ver}


def plot_ame_curve(history, path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if history:
        s, a = zip(*history)
        ax.plot(s, a)
    ax.set_xlabel("training step")
    ax.set_ylabel("AME (px)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_tracking(tr: dict, path: Path) -> None:
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.step(range(len(tr["disparity"])), tr["disparity"], where="post", label="input disparity")
    a1.plot(tr["vergence"], label="vergence")
    a1.set_ylabel("px")
    a1.legend(loc="best")
    a1.set_title("Vergence tracking (fig. 2.13)")
    a2.plot([v - d for v, d in zip(tr["vergence"], tr["disparity"])], color="C3")
    a2.set_ylabel("vergence error (px)")
    a2.set_xlabel("iteration")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_evaluation(cfg: DictConfig, out_dir: str | Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    seed_everything(int(cfg.seed))
    ck = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
    overrides = OmegaConf.to_container(cfg.data, resolve=True)
    tcfg, retina, coder, agent = load_trained(ck, cfg.device, overrides)
    metrics = greedy_trials(tcfg, retina, coder, agent, trials=int(cfg.trials), seed=int(cfg.seed))
    tr = tracking_test(tcfg, retina, coder, agent, disparities=list(cfg.tracking.disparities),
                       steps_per_disparity=int(cfg.tracking.steps_per_disparity), seed=int(cfg.seed))
    after = int(cfg.tracking.settle_after)
    settle = [abs(v - d) for i, (v, d) in enumerate(zip(tr["vergence"], tr["disparity"]))
              if i % int(cfg.tracking.steps_per_disparity) >= after]
    metrics.update({
        "checkpoint": str(cfg.checkpoint), "trained_steps": ck["step"],
        "images": str(tcfg.data.images) if tcfg.data.images else "built-in",
        "tracking_settled_mae_px": sum(settle) / len(settle) if settle else None,
        "tracking_settled_max_px": max(settle) if settle else None,
    })
    plot_ame_curve(ck.get("history", []), out_dir / "ame_curve.png", "Training AME (fig. 2.11)")
    plot_tracking(tr, out_dir / "tracking.png")
    atomic_write_bytes(out_dir / "metrics.json", lambda f: f.write(json.dumps(metrics, indent=2).encode()))
    return metrics


@hydra.main(config_path=CONF_DIR, config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> float:
    m = run_evaluation(cfg, HydraConfig.get().runtime.output_dir)
    print(json.dumps({k: v for k, v in m.items() if k != "mean_abs_error_by_iteration_px"}, indent=2))
    return m["ame_px"]


if __name__ == "__main__":
    main()
