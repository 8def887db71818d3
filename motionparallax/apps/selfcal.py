"""Self-calibration (``mp-train train.resume=<integrated run> perturb=<change> perturb.value=V train.steps=N``): the
body changes, the agent keeps learning and recalibrates its depth heads without ground truth.

The run continues an integrated run (``task=integrated``) on the changed body
(:class:`~motionparallax.sources.perturb.Perturbation`): every ``selfcal.every`` agent steps,

1. **learning as always**: each cue's coder and policy continue their own training run (``train.resume`` of the cue,
   with the changed body: :func:`continue_cue`) for ``every`` steps — ``N`` steps after the change in all;
2. **recalibration**: a round of :class:`~motionparallax.depth.recalibration.Recalibrator` on unlabelled scenes of the
   cues' training images, each seen from both ends of the head's forward travel; the cues that fail the motion test
   have their depth heads refitted on the fused depth of those that pass;
3. **the recovery, measured**: on scenes of photographs training never saw (``selfcal.eval_images``, or a
   built-in set of another seed), the fixation error of every cue and every cue's depth MAE — with the recalibrated
   heads and with the heads as they were at the change (the stale heads) — to TensorBoard (``recovery/…``),
   ``recovery.json`` and ``recovery.png`` (the change marked at step 0, the level before it dashed).

Ground truth is read only by step 3, which reports and never feeds back.  The run directory gets ``integrated.pt``
(the continued cues, the recalibrated heads and fusion, the changed body and the eyes' new resting points: it loads
and evaluates as any integrated run), ``cues/<cue>/`` (each cue's continued training run) and ``summary.json``.
"""

from __future__ import annotations

import copy
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from torch.utils.tensorboard import SummaryWriter

from motionparallax.depth.fusion import rejected
from motionparallax.depth.head import input_dtype
from motionparallax.depth.readout import fixation_errors
from motionparallax.depth.recalibration import Recalibrator, cue_head, raw_reading
from motionparallax.depth.sweep_confidence import in_calibrated_range
from motionparallax.runtime.checkpoint import atomic_write_bytes, checkpoint_bytes, save_checkpoint
from motionparallax.runtime.factory import load_textures, perturbation, seed_everything
from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.cue_conflict import cue_conflict_set
from motionparallax.sources.perturb import Perturbation

DEFAULTS = {
    "every": 5000,
    "recalibrate": True,
    "lengthen": True,
    "match_eyes": True,
    "scenes": 60,
    "tolerance": 0.1,
    "eval_scenes": 240,
    "eval_images": None,
}


@dataclass
class Looks:
    """Boards seen from both ends of the forward travel (``travel_steps`` forward steps apart): ``cases`` before
    ``backgrounds[picks[i]]``, rendered when read, a chunk at a time (:func:`read_cases`), by the body as it is at
    that moment; ``depth_m`` the boards' depths at the start, known to the renderer and to the report, never to the
    recalibration."""

    cases: list
    backgrounds: list
    picks: list
    travel_steps: int
    depth_m: np.ndarray

    def read(self, est, end: bool = False) -> dict:
        """Every cue's readings of the boards from the start (``end``: the end) of the travel."""
        from motionparallax.depth.integration import read_cases

        return read_cases(est, self.cases, self.backgrounds, self.picks, nearer=self.travel_steps if end else 0)

    def stereo_pairs(self, est) -> tuple[np.ndarray, np.ndarray]:
        """The boards' ``(N, H, W)`` left and right frames from the start of the travel, as the eyes now see them
        (the right eye's defect included; before the stereo cue's own matching of the eyes)."""
        world, lefts, rights = est.world, [], []
        for case, b in zip(self.cases, self.picks, strict=True):
            left, right = world.stereo(world.scene(case.texture, self.backgrounds[b], case.depth, case.object_size))
            lefts.append(left)
            rights.append(est.body.right_eye(right))
        return np.stack(lefts), np.stack(rights)


def selfcal_settings(cfg: DictConfig) -> dict:
    """``selfcal`` of the config (:data:`DEFAULTS` for a key it lacks), checked."""
    out = dict(DEFAULTS)
    if cfg.get("selfcal") is not None:
        out.update(OmegaConf.to_container(cfg.selfcal, resolve=True))
    for key in ("every", "scenes", "eval_scenes"):
        if isinstance(out[key], bool) or not isinstance(out[key], int) or out[key] < 1:
            raise ConfigError(f"selfcal.{key}={out[key]!r}: must be an integer ≥ 1")
    tol = out["tolerance"]
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not 0 < tol < 1:
        raise ConfigError(f"selfcal.tolerance={tol!r}: must be a number in (0, 1)")
    for key in ("recalibrate", "lengthen", "match_eyes"):
        if not isinstance(out[key], bool):
            raise ConfigError(f"selfcal.{key}={out[key]!r}: must be true or false")
    return out


# --- the cues keep learning ------------------------------------------------------------------------------------
def continue_cue(ck_path: Path, body: Perturbation, steps: int, out_dir: Path) -> tuple[dict, str | None]:
    """Continue the cue checkpoint at ``ck_path`` on ``body`` until step ``steps`` (its coder and policy learning as
    on its own task, with its own threads and device; its depth head kept, not refitted on known depths); returns
    the new checkpoint and the signal that interrupted the chunk (None: it ran to the end)."""
    from motionparallax.apps.train import run_training
    from motionparallax.runtime.checkpoint import checkpoint_config, load_checkpoint

    ck = load_checkpoint(ck_path)
    cfg = checkpoint_config(ck)
    with open_dict(cfg):
        cfg.perturb = body.as_dict()
        cfg.train.resume = str(ck_path)
        cfg.train.steps = int(steps)
        cfg.train.calibrate = False
        cfg.train.progress = False
        cfg.train.checkpoint_every = max(int(steps), 1)
        cfg.train.select.after = None  # the rounds judge the heads; the state goes on as it learns
    summary = run_training(cfg, out_dir)
    return load_checkpoint(out_dir / "checkpoints" / "last.pt"), summary.get("interrupted")


# --- scenes ------------------------------------------------------------------------------------------------------
def make_looks(est, images, count: int, travel_steps: int, rng, labelled: bool = True) -> Looks:
    """``count`` ordinary boards of ``images`` at random depths, to be seen from the start and the end of a forward
    travel of ``travel_steps`` steps; ``labelled=False`` leaves ``depth_m`` NaN."""
    from motionparallax.depth.integration import background_picks

    lo, hi = est.depth_range
    travel = travel_steps * est.head.forward_step
    cases = cue_conflict_set(
        images,
        per_class=count,
        depth_range=(lo + travel, hi),
        object_size=est.head.object_size,
        seed=int(rng.integers(2**31)),
        classes=["photo"],
    )
    picks = background_picks(len(cases), images, rng)  # the same backgrounds at both ends of the travel
    depth = np.array([c.depth for c in cases]) if labelled else np.full(len(cases), np.nan)
    return Looks(cases, images, picks, int(travel_steps), depth)


def recalibration_round(recal: Recalibrator, looks: Looks):
    """One round of ``recal`` on ``looks`` (their ``depth_m`` is not read)."""
    est = recal.est
    return recal.round(lambda: (looks.read(est), looks.read(est, end=True)), lambda: looks.stereo_pairs(est))


# --- the report ----------------------------------------------------------------------------------------------------
@torch.no_grad()
def recovery_metrics(est, looks: Looks, stale: dict | None = None) -> dict:
    """Fixation errors (px) and depth MAE (m) of every cue and of the fusion on the labelled ``looks`` (from the
    start of the travel); with ``stale`` (cue → depth head, ``"fusion"``, and ``"ranges"``: sweep → the readings its
    head calibrated then), the same depths read by the stale heads (``<cue>_stale``), each sweep's confidence gated
    on its stale range too — an approximation: it stays gated on today's range as well, and the coder's scan of the
    plausible shifts is today's (not coded again).  ``accepted``: each cue's share of the looks whose reading it
    does not reject (its confidence), and the fixation error and depth MAE over those looks alone."""
    readings, depth_m = looks.read(est), looks.depth_m
    truth = torch.as_tensor(depth_m, dtype=torch.float64)
    out = {"fixation_px": {}, "depth_mae_m": {}, "accepted": {}}

    def mae(d, keep=None):
        e = (d.double() - truth).abs()
        e = e[torch.isfinite(e) & (True if keep is None else keep)]
        return float(e.mean()) if e.numel() else float("nan")

    world = est.world
    for c in est.cues:
        if c == "stereo":
            target = torch.tensor([world.disparity_px(float(z)) for z in depth_m], dtype=torch.float64)
            errors = (readings["stereo_vergence"][0].double() - target).abs()  # (looks,)
        else:
            geom = est.body.sweep(est.sweeps[c].geometry)
            errors = fixation_errors(readings[f"{c}_reading"], truth, geom)  # (looks, pairs)
        out["fixation_px"][c] = float(errors.mean())
        out["depth_mae_m"][c] = mae(readings[c][0])
        keep = ~rejected(readings[c][1]).reshape(-1).cpu()
        per_look = errors.double().reshape(errors.shape[0], -1).mean(-1)
        fixed = per_look[keep & torch.isfinite(per_look)]
        out["accepted"][c] = {
            "fraction": float(keep.double().mean()),
            "fixation_px": float(fixed.mean()) if fixed.numel() else float("nan"),
            "depth_mae_m": mae(readings[c][0], keep),
        }
    out["depth_mae_m"]["fused"] = mae(est.fuse(readings).depth_m)
    if stale is not None:
        staled = dict(readings)
        for c in est.cues:
            head = stale[c]
            raw, conf = raw_reading(readings, c), readings[c][1]
            if c in stale.get("ranges", {}):  # a refitted sweep's range gate moved with its head; the stale one's not
                inside = in_calibrated_range(raw.cpu(), stale["ranges"][c])
                conf = torch.where(inside.to(conf.device), conf, torch.zeros_like(conf))
            staled[c] = (head(raw.to(input_dtype(head)).reshape(-1, 1)).reshape(-1).float(), conf)
            out["depth_mae_m"][f"{c}_stale"] = mae(staled[c][0])
        out["depth_mae_m"]["fused_stale"] = mae(stale["fusion"](*est.table(staled)).depth_m)
    return out


def plot_recovery(rows: list[dict], before: dict, path: Path, title: str) -> None:
    """Recovery curves: fixation error and depth MAE per cue over the steps after the change (step 0, marked)."""
    from matplotlib.figure import Figure

    steps = [r["step"] for r in rows]
    fig = Figure(figsize=(12, 4))
    a, b = fig.subplots(1, 2)
    for i, c in enumerate(before["fixation_px"]):
        color = f"C{i}"
        a.plot(steps, [r["fixation_px"][c] for r in rows], "o-", color=color, label=c)
        a.axhline(before["fixation_px"][c], color=color, ls=":", lw=1)
    for i, c in enumerate(before["depth_mae_m"]):
        if c.endswith("_stale"):
            continue
        color = f"C{i}"
        b.plot(steps, [100 * r["depth_mae_m"][c] for r in rows], "o-", color=color, label=c)
        if f"{c}_stale" in rows[0]["depth_mae_m"]:
            b.plot(steps, [100 * r["depth_mae_m"][f"{c}_stale"] for r in rows], "x--", color=color, lw=1,
                   label=f"{c} (stale head)")  # fmt: skip
        b.axhline(100 * before["depth_mae_m"][c], color=color, ls=":", lw=1)
    for ax, label in ((a, "fixation error (px)"), (b, "depth MAE (cm)")):
        values = np.concatenate([np.asarray(line.get_ydata(), float).ravel() for line in ax.get_lines()])
        if np.isfinite(values).all() and (values > 0).all():  # (a run without labels has nothing to draw)
            ax.set_yscale("log")
        ax.axvline(0, color="k", lw=1)
        ax.set_xlabel("agent steps after the change (each cue)")
        ax.set_ylabel(label)
    a.legend(fontsize=8)
    b.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{title}  (dotted: before the change)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue()))


def _eval_images(settings: dict):
    from motionparallax.sources.images import builtin_images, load_folder

    if settings.get("eval_images"):
        return load_folder(settings["eval_images"], 64, 64), str(settings["eval_images"])
    return builtin_images(count=32, size=640, seed=1), "built-in set, seed 1"


def evaluation_looks(est, settings: dict, seed: int, photos=None) -> Looks:
    """The recovery curves' labelled scenes: ``eval_scenes`` boards of the evaluation photographs (``photos``, default
    :func:`_eval_images`), drawn from ``seed`` alone, so that runs of one seed — before, after the change, trained on
    the new body — see the same boards."""
    photos = _eval_images(settings)[0] if photos is None else photos
    return make_looks(est, photos, int(settings["eval_scenes"]), 0, np.random.default_rng([seed, 11]))


def evaluate_run(path, settings: dict, seed: int | None = None, device="cpu") -> dict:
    """:func:`recovery_metrics` of the integrated run at ``path`` (on the body it carries) on the evaluation scenes
    of ``seed`` (default: the run's): how a run trained on the new body from the start compares."""
    from motionparallax.apps.integrate import load_integrated

    cfg, est = load_integrated(path, device)
    looks = evaluation_looks(est, {**DEFAULTS, **settings}, int(cfg.seed if seed is None else seed))
    return recovery_metrics(est, looks)


# --- the run -------------------------------------------------------------------------------------------------------
def selfcal_run(cfg: DictConfig, out_dir: str | Path) -> dict:
    """See the module's docstring; returns the summary."""
    try:
        return _selfcal_run(cfg, Path(out_dir))
    except ValueError as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"self-calibration: {e}") from None


def _selfcal_run(cfg: DictConfig, out_dir: Path) -> dict:
    from motionparallax.apps.integrate import (
        INTEGRATED_FORMAT,
        KEEP,
        integrated_checkpoint,
        load_integrated,
        reload_cue,
    )

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.train.threads or 1))  # the readings; each cue trains with its own threads
    run = Path(str(cfg.train.resume))
    run_cfg, est = load_integrated(run, cfg.device)
    body = perturbation(cfg)
    before_body = Perturbation.of(run_cfg)
    if not body.active or body == before_body:
        raise ConfigError(
            f"perturb={body}: a self-calibration continues {run} on a changed body; name the change, e.g. "
            "perturb=lateral_step perturb.value=0.07 (perturb= lateral_step, focal, eye_baseline, blur, misalign)"
        )
    if before_body.active:
        raise ConfigError(f"train.resume={run}: already changed ({before_body}); continue from the run before it")
    steps_after = int(cfg.train.steps)
    settings = selfcal_settings(cfg)
    every = int(settings["every"])
    if steps_after < every:
        raise ConfigError(
            f"train.steps={steps_after}: a self-calibration runs that many agent steps of every cue after the change, "
            f"in rounds of selfcal.every={every}; give train.steps ≥ {every}"
        )
    seed = int(run_cfg.seed)
    seed_everything(seed)
    rng = np.random.default_rng([seed, 7])
    gen = torch.Generator().manual_seed(seed)
    sweep_cfg = OmegaConf.create(est.sweep_configs[next(iter(est.sweeps))])
    images = load_textures(sweep_cfg.data)  # the cues' training images: unlabelled recalibration scenes
    photos, described = _eval_images(settings)  # read once: the boards before and after the change
    ck = torch.load(run / "integrated.pt" if run.is_dir() else run, map_location="cpu", weights_only=True)
    if ck.get("format") != INTEGRATED_FORMAT:
        raise ConfigError(f"train.resume={run}: not an integrated run")
    cues = {n: dict(c) for n, c in ck["cues"].items()}

    # The level before the change, on the unchanged body; then the body changes.
    eval_looks = evaluation_looks(est, settings, seed, photos)
    before = recovery_metrics(est, eval_looks)
    est.body = body  # from here on the same boards are rendered as the changed body sees them
    stale = {c: copy.deepcopy(cue_head(est, c)) for c in est.cues}
    stale["fusion"] = copy.deepcopy(est.fusion)
    stale["ranges"] = {n: sweep.calibrated_range for n, sweep in est.sweeps.items()}
    writer = SummaryWriter(str(out_dir / "tb"))
    writer.add_text("body_change", json.dumps({"before": before_body.as_dict(), "after": body.as_dict()}), 0)
    for c, v in before["fixation_px"].items():  # the level before the change, as flat lines beside the curves
        writer.add_scalar(f"before/fixation_px/{c}", v, 0)
        writer.add_scalar(f"before/fixation_px/{c}", v, steps_after)
    for c, v in before["depth_mae_m"].items():
        writer.add_scalar(f"before/depth_mae_m/{c}", v, 0)
        writer.add_scalar(f"before/depth_mae_m/{c}", v, steps_after)
    rows = [{"step": 0, **recovery_metrics(est, eval_looks, stale), "round": None}]
    _log(writer, rows[-1], 0)

    travel = (est.head.frames - 1) * est.head.forward_step  # the forward sweep's: known to the head, unchanged
    recal = Recalibrator(
        est,
        travel,
        tolerance=float(settings["tolerance"]),
        generator=gen,
        lengthen=bool(settings["lengthen"]),
        match=bool(settings["match_eyes"]),
    )
    cue_paths = {}
    for name, c in cues.items():  # each cue's continued run starts from its embedded checkpoint
        d = out_dir / "cues" / name
        d.mkdir(parents=True, exist_ok=True)
        cue_paths[name] = d / "before_change.pt"
        save_checkpoint(cue_paths[name], c)
    step0 = {n: int(c["step"]) for n, c in cues.items()}
    done, interrupted = 0, None
    while done < steps_after and interrupted is None:
        done = min(done + every, steps_after)
        for name in cues:
            new, interrupted = continue_cue(cue_paths[name], body, step0[name] + done, out_dir / "cues" / name)
            if interrupted:  # SIGINT/SIGTERM: the cue saved its state; stop here, report what was done
                break
            cue_paths[name] = out_dir / "cues" / name / "checkpoints" / "last.pt"
            cues[name] = {k: new[k] for k in KEEP if k in new}  # what the integrated run embeds of a cue
            reload_cue(est, name, cues[name], cfg.device)
        if interrupted:
            break
        report = None
        if settings["recalibrate"]:
            looks = make_looks(est, images, int(settings["scenes"]), est.head.frames - 1, rng, labelled=False)
            report = recalibration_round(recal, looks).as_dict()
        rows.append({"step": done, **recovery_metrics(est, eval_looks, stale),
                     "round": report})  # fmt: skip
        _log(writer, rows[-1], done)
    writer.close()

    title = f"{body} after {run.name}"
    plot_recovery(rows, before, out_dir / "recovery.png", title)
    payload = integrated_checkpoint(est, cues, run_cfg, body)
    payload["body_changes"] = [
        {"before": before_body.as_dict(), "after": body.as_dict(), "steps_after": rows[-1]["step"]}
    ]
    atomic_write_bytes(out_dir / "integrated.pt", lambda f: f.write(checkpoint_bytes(payload)))
    recovery = {"before": before, "rows": rows, "eval_images": described, "settings": settings}
    atomic_write_bytes(out_dir / "recovery.json", lambda f: f.write(json.dumps(recovery, indent=2).encode()))
    final = rows[-1]
    summary = {
        "task": "integrated",
        "selfcal": True,
        "resumed_from": str(run),
        "seed": seed,
        "body_change": {"before": before_body.as_dict(), "after": body.as_dict()},
        "steps_after_change": rows[-1]["step"],
        "recalibrate": bool(settings["recalibrate"]),
        "before": before,
        "after_change": {k: rows[0][k] for k in ("fixation_px", "depth_mae_m", "accepted")},
        "final": {k: final[k] for k in ("fixation_px", "depth_mae_m", "accepted")},
        "last_round": final["round"],
        "checkpoint": str(out_dir / "integrated.pt"),
        "wall_time_s": time.perf_counter() - t0,
        "objective": "fused_mae_m",
        "fused_mae_m": final["depth_mae_m"]["fused"],
    }
    if interrupted:
        summary.update({"interrupted": interrupted, "planned_steps_after_change": steps_after})
    atomic_write_bytes(out_dir / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return summary


def _log(writer: SummaryWriter, row: dict, step: int) -> None:
    for c, v in row["fixation_px"].items():
        writer.add_scalar(f"recovery/fixation_px/{c}", v, step)
    for c, v in row["depth_mae_m"].items():
        writer.add_scalar(f"recovery/depth_mae_m/{c}", v, step)
    rnd = row.get("round")
    if rnd:
        for c, g in rnd["gains"].items():
            writer.add_scalar(f"recalibration/motion_gain/{c}", g, step)
        writer.add_scalar("recalibration/refit", len(rnd["refit"]), step)
