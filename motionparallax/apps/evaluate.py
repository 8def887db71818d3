"""Evaluation app: ``python -m motionparallax.apps.evaluate checkpoint=PATH [data.images=DIR]``.

Runs the learned policy without exploring (``agent.readout``, or ``readout=`` here: the most probable action, or
the policy's expected move), with no learning of the coder, the policy or the feature statistics, over
``trials`` stimuli at once: each trial is one image, window and input disparity, the vergence starts at 0, and
the error is read after ``task.ame_iteration`` actions (eq. 2.16).  Disparities cover the range evenly so that
the error per disparity is meaningful.
Every trial also gets a confidence (:mod:`motionparallax.depth.confidence`); the sparsification curve (the AME
of the most confident 10 %, ..., 100 %) and the threshold that keeps half go to ``metrics.json`` and
``sparsification.png``.  Writes ``metrics.json``, ``ame_curve.png`` (the training AME, fig. 2.11),
``tracking.png`` (fig. 2.13/2.14) and ``sparsification.png`` to the run's output dir.
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m motionparallax.apps.evaluate`: imported and run by launch, signals guarded
    from motionparallax.apps.launch import run_module

    run_module("evaluate")

import json
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from motionparallax.agent.policy import READOUTS
from motionparallax.apps.plots import plot_ame_curve, plot_depth_sparsification, plot_sparsification, plot_tracking
from motionparallax.depth import confidence as conf
from motionparallax.depth.disparity import VergenceAgent
from motionparallax.envs.parallax import SWEEP_TASKS
from motionparallax.runtime.checkpoint import CheckpointError, atomic_write_bytes, load_checkpoint, load_state
from motionparallax.runtime.cli import CONF_DIR, run_app
from motionparallax.runtime.factory import build_geometry, build_vergence_env, load_trained, seed_everything
from motionparallax.runtime.schema import ConfigError, check_overrides
from motionparallax.sources.images import BUILTIN_SEED


def trial_disparities(n: int, max_disparity: float, integer: bool) -> torch.Tensor:
    if integer:
        m = int(max_disparity)
        return torch.tensor([(-m + i % (2 * m + 1)) for i in range(n)], dtype=torch.float32)
    return torch.linspace(-max_disparity, max_disparity, n)


def act(env, agent, td):
    """One step of eyes that do not explore: the agent's move (``agent.readout``: the most probable action's, or the
    policy's expected move) from the observation ``td``; returns the next observation."""
    move = agent.move(td["pooled_activity"])
    return TensorDict(env.step_moves(move), batch_size=env.batch_size, device=env.device)


@torch.no_grad()
def greedy_trials(cfg, retina, coder, agent, *, trials: int, seed: int) -> dict:
    """AME of the greedy policy over ``trials`` fresh stimuli; returns metrics."""
    env = build_vergence_env(cfg, retina, coder, batch=trials, seed=seed, learn_coder=False)
    disp = trial_disparities(trials, float(cfg.data.max_disparity), bool(cfg.data.integer_disparity))
    env.override_disparity = disp
    it = int(cfg.task.ame_iteration)
    curve, trace = [], []
    td = env.reset()
    curve.append(td["retinal_disparity"].abs().mean().item())
    trace.append(td["vergence"].reshape(-1).clone())
    for _ in range(it):
        td = act(env, agent, td)
        curve.append(td["retinal_disparity"].abs().mean().item())
        trace.append(td["vergence"].reshape(-1).clone())
    err = td["retinal_disparity"].reshape(-1).abs().cpu()
    trace_t = torch.stack(trace)
    # each fixation's confidence (motionparallax.depth.confidence): e(v) around where the eye settled, and settling
    va = VergenceAgent(cfg, retina, coder, agent, cfg.device)
    curv = va.curvature_at(
        env.bank.images, env._index, env.left_x(), env._index, env.right_x(td["retinal_disparity"].reshape(-1)), env._y0
    )
    spread = conf.settle_spread(trace_t)
    confidence = conf.fixation_confidence(curv, spread).cpu()
    tail = trace_t[-min(conf.SETTLE_STEPS, trace_t.shape[0]) :].mean(0)
    err_tail = (tail - env._disparity).abs().cpu()
    curve_rows = conf.sparsification(err.numpy(), confidence.numpy())
    per = {}
    for d in torch.unique(disp).tolist():
        m = disp == d
        per[f"{d:g}"] = err[m].mean().item()
    return {
        "ame_px": err.mean().item(),
        "n_trials": trials,
        "ame_iteration": it,
        "readout": agent.readout,
        "max_abs_error_px": err.max().item(),
        "fixated_fraction": (err <= 0.5).float().mean().item(),
        "mae_per_disparity_px": per,
        "mean_abs_error_by_iteration_px": curve,
        "ame_mean_of_last_px": err_tail.mean().item(),  # the mean vergence of the last SETTLE_STEPS steps
        "median_abs_error_px": err.median().item(),
        "sparsification": curve_rows,  # the AME of the most confident 10 %, 20 %, ... of the trials
        "confidence_threshold": conf.default_threshold(curve_rows),  # keeps half of them
        "confidence": confidence.tolist(),
        "abs_error_px": err.tolist(),
    }


@torch.no_grad()
def tracking_test(cfg, retina, coder, agent, *, disparities, steps_per_disparity: int, seed: int) -> dict:
    """One eye on one image; the input disparity steps through ``disparities`` and the vergence follows."""
    env = build_vergence_env(cfg, retina, coder, batch=1, seed=seed, learn_coder=False, stimulus_period=10**9)
    env.override_disparity = torch.tensor([float(disparities[0])])
    dis, ver = [], []
    env.reset()
    for d in disparities:
        td = env.set_disparity(float(d))
        for _ in range(steps_per_disparity):
            td = act(env, agent, td)
            dis.append(float(d))
            ver.append(td["vergence"].item())
    return {"disparity": dis, "vergence": ver}


def data_description(data) -> str:
    """What the evaluation ran on: the recorded dataset, the image folder or the built-in set."""
    if data.get("source") == "recorded":
        return f"recorded:{data.path}"
    if data.get("source") == "serial":
        return "serial:emulator" if data.emulate else f"serial:{data.url}"
    if data.get("images"):
        return str(data.images)
    scene = "pybullet, " if data.get("source") == "pybullet" else ""
    return f"{scene}built-in: {data.get('builtin_count')} textures, seed {data.get('builtin_seed') or BUILTIN_SEED}"


def depth_rows(depths: torch.Tensor, estimates: torch.Tensor) -> list[dict]:
    """One row per distinct depth (tables 3.1/3.2): the mean estimate, its error, and the spread over sweeps."""
    rows = []
    for d in torch.unique(depths).tolist():
        e = estimates[depths == d]
        err = e - d
        rows.append(
            {
                "depth_m": round(d, 4),
                "estimate_m": e.mean().item(),
                "error_m": e.mean().item() - d,
                "mae_m": err.abs().mean().item(),
                "max_abs_m": err.abs().max().item(),
                "n_sweeps": int(e.numel()),
            }
        )
    return rows


@torch.no_grad()
def evaluate_parallax(cfg: DictConfig, ck: dict, tcfg, retina, coder, agent, out_dir: Path) -> dict:
    """Fixation AME and depth errors of a parallax checkpoint on fresh sweeps (tables 3.1, 3.2; figs. 3.8, 3.9)."""
    from motionparallax.depth.head import DepthHead
    from motionparallax.runtime.factory import build_sweep_source, close_source

    if "depth_head" not in ck:
        raise CheckpointError(
            f"{cfg.checkpoint}: {tcfg.task.name} checkpoint without a depth head (saved before calibration "
            "finished); use a finished run's directory"
        )
    t = tcfg.task
    head = DepthHead(int(t.depth.hidden))
    load_state(head, ck["depth_head"], ck, "depth head")
    from motionparallax.sources.projection import attach_objects

    source = build_sweep_source(tcfg)
    try:
        try:
            attach_objects(source, tcfg.data)
        except ValueError as e:  # a malformed data.objects: one line, exit 2
            raise ConfigError(str(e)) from None
        if getattr(source, "objects", None) is not None:
            return _evaluate_maps(cfg, tcfg, retina, coder, agent, head, source, out_dir)
        return _evaluate_sweeps(cfg, ck, tcfg, retina, coder, agent, head, source, out_dir)
    finally:  # the rig (data=serial): table stopped, port closed
        close_source(source)


def _threshold(cfg, key: str, checkpoints: float) -> float:
    """A keep threshold: ``parallax.<key>`` where given, else the checkpoint's (``checkpoints``)."""
    value = cfg.parallax.get(key)
    value = checkpoints if value is None else float(value)
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"parallax.{key}={value}: a confidence lies in [0, 1]")
    return value


def _evaluate_maps(cfg, tcfg, retina, coder, agent, head, source, out_dir: Path) -> dict:
    """``data.objects``: depth maps of ``parallax.map_scenes`` multi-object sweeps (new textures each) against
    their per-pixel ground truth (:func:`~motionparallax.depth.estimator.score_depth_map`; the boards are what is
    nearer than the background), and ``depth_map.png`` of the first."""
    from motionparallax.depth.estimator import DepthEstimator, score_depth_map

    est = DepthEstimator(tcfg, retina, coder, agent, head, tcfg.device)
    rng = np.random.default_rng(int(cfg.seed))
    threshold = _threshold(cfg, "map_threshold", est.map_threshold)
    step = int(cfg.parallax.map_step)
    scores, first = [], None
    for _ in range(int(cfg.parallax.map_scenes)):
        frames, truth = source.new_scene_with_depth(float(tcfg.task.depth_min), rng)
        m = est.depth_map(list(frames), step=step, threshold=threshold)
        scores.append(score_depth_map(m, truth, source.geometry, retina.view_size, source.geometry.background_depth))
        if first is None:
            first = (frames[0], truth[0], m)
    n_single = sum(s["n_single"] for s in scores)
    n_kept = sum(s["n_kept"] for s in scores)
    kept_single = [s["coverage"] * s["n_single"] for s in scores]

    def wmean(key, weights):
        pairs = [(s[key], wt) for s, wt in zip(scores, weights) if wt and np.isfinite(s[key])]
        return sum(v * wt for v, wt in pairs) / sum(wt for _, wt in pairs) if pairs else float("nan")

    metrics = {
        "task": str(tcfg.task.name),
        "objects": OmegaConf.to_container(tcfg.data.objects, resolve=True),
        "depthmap_threshold": threshold,
        "depthmap_step_px": step,
        "depthmap_scenes": len(scores),
        "depthmap_single_points": n_single,
        "depthmap_coverage_single": sum(kept_single) / max(1, n_single),
        "depthmap_mae_single_m": wmean("mae_m", kept_single),
        "depthmap_max_abs_single_m": max((s["max_abs_m"] for s in scores if np.isfinite(s["max_abs_m"])), default=None),
        "depthmap_kept_points": n_kept,
        "depthmap_gross_fraction": wmean("gross_fraction", [s["n_kept"] for s in scores]),
        "depthmap_mixed_kept_fraction": wmean("mixed_kept_fraction", [s["n_kept"] for s in scores]),
        "depthmap_per_scene": scores,
    }
    plot_depth_map(*first, out_dir / "depth_map.png")
    return metrics


def plot_depth_map(frame: np.ndarray, truth: np.ndarray, dmap, path: Path) -> None:
    """Frame 0, the true depth, the kept depth map and the confidence, side by side (Figure API, no pyplot)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 3.2))
    axes = fig.subplots(1, 4)
    near = truth < np.nanmax(truth)  # the objects, not the background
    lo, hi = (float(truth[near].min()), float(truth[near].max())) if near.any() else (1.0, 2.0)
    axes[0].imshow(frame, cmap="gray")
    im = axes[1].imshow(np.where(near, truth, np.nan), vmin=lo, vmax=hi)
    axes[2].imshow(dmap.depth_m, vmin=lo, vmax=hi)
    ic = axes[3].imshow(dmap.confidence, vmin=0, vmax=1)
    for ax, title in zip(
        axes, ("frame 0", "true depth (m, objects)", f"kept depth (≥ {dmap.threshold:g})", "confidence")
    ):
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    fig.colorbar(ic, ax=axes[3], fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _evaluate_sweeps(cfg, ck, tcfg, retina, coder, agent, head, source, out_dir: Path) -> dict:
    """:func:`evaluate_parallax` on an open sweep source: the greedy readings, the depth tables and the PNGs."""
    from motionparallax.apps.plots import plot_depth_table, plot_error_histogram
    from motionparallax.depth.calibration import read_depths
    from motionparallax.depth.readout import fixation_errors
    from motionparallax.depth.sweep_confidence import (
        confidence_from_evidence,
        kept_stats,
        sparsification,
        sweep_threshold,
    )
    from motionparallax.envs.parallax import depth_schedule

    t = tcfg.task
    belief = build_geometry(t)
    rng = np.random.default_rng(int(cfg.seed))
    p = cfg.parallax
    train_depths = depth_schedule(float(t.depth_min), float(t.depth_max), float(t.depth_step)) * int(p.sweeps_per_depth)
    rand = [float(x) for x in p.random_depths] + rng.uniform(
        float(t.depth_min), float(t.depth_max), int(p.random_uniform)
    ).round(3).tolist()
    rand_depths = rand * int(p.sweeps_per_depth)
    out = {}
    for name, depths in (("training", train_depths), ("random", rand_depths)):
        d, reading, ev = read_depths(tcfg, retina, coder, agent, source, depths, rng, evidence=True)
        est = head(reading.shift.unsqueeze(-1)).squeeze(-1)
        signed = fixation_errors(reading, d, source.geometry, signed=True)
        errors = signed.abs()
        conf = confidence_from_evidence(ev, est, belief, reading.clamped)  # the agent's own geometry
        out[name] = {"d": d, "est": est, "first_pair": errors[:, 0], "all_pairs": errors, "conf": conf, "ev": ev}
        out[name]["first_pair_signed"] = signed[:, 0]
        out[name]["clamped"] = reading.clamped.cpu()
    tr, rd = out["training"], out["random"]
    err_tr, err_rd = tr["est"] - tr["d"], rd["est"] - rd["d"]
    table, table_rand = depth_rows(tr["d"], tr["est"]), depth_rows(rd["d"], rd["est"])
    threshold = _threshold(cfg, "confidence_threshold", sweep_threshold(tcfg))
    kept_tr = kept_stats(err_tr, tr["conf"], threshold)
    kept_rd = kept_stats(err_rd, rd["conf"], threshold)
    curve = {
        "training": sparsification(err_tr, tr["conf"]),
        "random": sparsification(err_rd, rd["conf"]),
        "all": sparsification(torch.cat([err_tr, err_rd]), torch.cat([tr["conf"], rd["conf"]])),
    }
    metrics = {
        "task": str(t.name),
        "depth_pairs": str(t.depth.pairs),
        "actions": list(tcfg.agent.actions),
        "readout": agent.readout,
        "fixation_ame_px": torch.cat([tr["first_pair"], rd["first_pair"]]).mean().item(),
        "fixation_ame_all_pairs_px": torch.cat([tr["all_pairs"].reshape(-1), rd["all_pairs"].reshape(-1)])
        .mean()
        .item(),
        "depth_mae_m": err_tr.abs().mean().item(),
        "depth_random_mae_m": err_rd.abs().mean().item(),
        "depth_max_abs_m": torch.cat([err_tr, err_rd]).abs().max().item(),
        "depth_rmse_m": err_tr.pow(2).mean().sqrt().item(),
        "depth_confidence_threshold": threshold,
        "depth_kept_fraction": kept_tr["kept_fraction"],
        "depth_mae_kept_m": kept_tr["mae_kept_m"],
        "depth_max_abs_kept_m": kept_tr["max_abs_kept_m"],
        "depth_random_kept_fraction": kept_rd["kept_fraction"],
        "depth_random_mae_kept_m": kept_rd["mae_kept_m"],
        "depth_random_max_abs_kept_m": kept_rd["max_abs_kept_m"],
        "depth_sparsification": curve,
        "n_sweeps": {"training": len(train_depths), "random": len(rand_depths)},
        "depth_table": table,
        "depth_table_random": table_rand,
        "depth_errors_m": {"training": err_tr.tolist(), "random": err_rd.tolist()},  # per sweep, estimate − truth
        "fixation_errors_px": {  # per sweep, the first pair's q − q* (> 0: past the target); fixation_ame_px: their |·|
            name: out[name]["first_pair_signed"].tolist() for name in ("training", "random")
        },
        "sweep_depths_m": {"training": tr["d"].tolist(), "random": rd["d"].tolist()},  # the true depth of each sweep
        "depth_confidence": {"training": tr["conf"].tolist(), "random": rd["conf"].tolist()},  # per sweep
        "depth_evidence": {  # per sweep; clamped: a window had to be moved to stay in the frames (confidence 0)
            name: {f: getattr(out[name]["ev"], f).float().tolist() for f in out[name]["ev"].FIELDS}
            | {"clamped": out[name]["clamped"].float().tolist()}
            for name in ("training", "random")
        },
    }
    plot_depth_table(table, out_dir / "depth_table.png", "Training depths (table 3.1)")
    plot_depth_table(table_rand, out_dir / "depth_table_random.png", "Random depths (table 3.2)")
    plot_error_histogram(err_tr.tolist() + err_rd.tolist(), out_dir / "depth_error_histogram.png")
    plot_depth_sparsification(curve, threshold, kept_tr, kept_rd, out_dir / "depth_sparsification.png")
    plot_ame_curve(ck.get("history", []), out_dir / "ame_curve.png", "Training fixation AME (fig. 3.8)")
    return metrics


def run_evaluation(cfg: DictConfig, out_dir: str | Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    seed_everything(int(cfg.seed))
    from motionparallax.apps.integrate import evaluate_integrated, is_integrated

    if is_integrated(cfg.checkpoint):  # the cue-conflict evaluation of a task=integrated run
        metrics = evaluate_integrated(cfg, out_dir)
        atomic_write_bytes(out_dir / "metrics.json", lambda f: f.write(json.dumps(metrics, indent=2).encode()))
        return metrics
    ck = load_checkpoint(cfg.checkpoint, map_location=cfg.device)
    overrides = OmegaConf.to_container(cfg.data, resolve=True)
    tcfg, retina, coder, agent = load_trained(ck, cfg.device, overrides)
    if cfg.get("readout") is not None:
        if str(cfg.readout) not in READOUTS:
            raise ConfigError(f"readout={cfg.readout}: choose one of {', '.join(READOUTS)} (or null: the checkpoint's)")
        agent.readout = str(cfg.readout)
    if cfg.get("task") and cfg.task.name != tcfg.task.name:
        raise CheckpointError(
            f"{cfg.checkpoint}: a {tcfg.task.name!r} checkpoint, but task={cfg.task.name} was asked for"
        )
    if tcfg.task.name in SWEEP_TASKS:
        metrics = evaluate_parallax(cfg, ck, tcfg, retina, coder, agent, out_dir)
        metrics.update(
            {
                "checkpoint": str(ck.path),  # the file read (a run directory: best.pt or last.pt)
                "trained_steps": ck["step"],
                "images": data_description(tcfg.data),
            }
        )
        atomic_write_bytes(out_dir / "metrics.json", lambda f: f.write(json.dumps(metrics, indent=2).encode()))
        return metrics
    metrics = greedy_trials(tcfg, retina, coder, agent, trials=int(cfg.trials), seed=int(cfg.seed))
    tr = tracking_test(
        tcfg,
        retina,
        coder,
        agent,
        disparities=list(cfg.tracking.disparities),
        steps_per_disparity=int(cfg.tracking.steps_per_disparity),
        seed=int(cfg.seed),
    )
    after = int(cfg.tracking.settle_after)
    settle = [
        abs(v - d)
        for i, (v, d) in enumerate(zip(tr["vergence"], tr["disparity"]))
        if i % int(cfg.tracking.steps_per_disparity) >= after
    ]
    metrics.update(
        {
            "checkpoint": str(ck.path),  # the file read (a run directory: best.pt or last.pt)
            "trained_steps": ck["step"],
            "images": data_description(tcfg.data),
            "tracking_settled_mae_px": sum(settle) / len(settle) if settle else None,
            "tracking_settled_max_px": max(settle) if settle else None,
            "tracking": tr,  # the input disparity and the vergence after every step (figs. 2.13/2.14)
        }
    )
    plot_ame_curve(ck.get("history", []), out_dir / "ame_curve.png", "Training AME (fig. 2.11)")
    plot_tracking(tr, out_dir / "tracking.png")
    plot_sparsification(metrics["sparsification"], out_dir / "sparsification.png")
    atomic_write_bytes(out_dir / "metrics.json", lambda f: f.write(json.dumps(metrics, indent=2).encode()))
    return metrics


@hydra.main(config_path=CONF_DIR, config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> float:
    run_app(check_overrides, list(HydraConfig.get().overrides.task), "evaluate", "mp-evaluate")
    m = run_app(run_evaluation, cfg, HydraConfig.get().runtime.output_dir)
    long = (
        "mean_abs_error_by_iteration_px",
        "tracking",
        "depth_errors_m",
        "fixation_errors_px",
        "sweep_depths_m",
        "sparsification",
        "confidence",
        "abs_error_px",
        "depth_confidence",
        "depth_evidence",
        "depth_sparsification",
        "depthmap_per_scene",
    )  # in metrics.json, not on the terminal
    print(json.dumps({k: v for k, v in m.items() if k not in long}, indent=2))
    if "cue_depth_mae_m" in m:
        return m["cue_depth_mae_m"]["fused"]
    return m["ame_px"] if "ame_px" in m else m.get("depth_mae_m", m.get("depthmap_mae_single_m"))
