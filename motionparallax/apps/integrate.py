"""The integrated task (``mp-train task=integrated task.cues.stereo=RUN task.cues.parallax=RUN ...``) and its
evaluation (``mp-evaluate checkpoint=RUN`` of such a run).

Training composes cues trained on their own tasks (one run each) on one body, the binocular head of
:class:`~motionparallax.sources.binocular.HeadGeometry`, and calibrates what is new: the stereo cue's depth head
(vergence → metres, chapter 3's network and fit), the sweep cues' heads as ``task.calibration.sweep_heads`` says
(the parallax cue's ``1/Z = a·q + b`` on its own depth data, :func:`calibrate_sweep_heads`) and the fusion
(:func:`~motionparallax.depth.fusion.fit_fusion`, with its depth prior).  The stereo head and the fusion are fitted
on calibration scenes made of the cues' *training* images — ordinary boards and the same boards made blind for
some cues (:data:`CALIBRATION_CLASSES`).  TensorBoard shows the fusion weights per class as the calibration set
grows (``fusion/<class>/<cue>``, the step is the number of calibration scenes).  The run directory gets
``integrated.pt`` (the cue checkpoints embedded, so it is one file to share), ``summary.json`` and the events.

The evaluation renders the cue-conflict set (:func:`~motionparallax.sources.cue_conflict.cue_conflict_set`) from
photographs training never saw (``data.images``) and reports ``cue_depth_mae_m`` (each cue and the fused depth),
``class_depth_mae_m`` (the same per class), ``class_fusion_weights``, a PNG of both and ``scene_readings.csv``
(every scene's class, depth, cues' readings and fusion).
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from motionparallax.depth.disparity import VergenceAgent
from motionparallax.depth.estimator import DepthEstimator
from motionparallax.depth.fusion import CueFusion, fit_fusion
from motionparallax.depth.head import DepthHead, InverseDepthHead, fit_depth_head, fit_inverse_head, head_from_state
from motionparallax.depth.integration import (
    CUES,
    SWEEP_CUES,
    IntegratedEstimator,
    StereoCue,
    background_picks,
    read_cases,
)
from motionparallax.runtime.checkpoint import (
    FORMAT,
    CheckpointError,
    _first_line,
    atomic_write_bytes,
    checkpoint_bytes,
    load_checkpoint,
    resolve_checkpoint_path,
)
from motionparallax.runtime.factory import (
    build_geometry,
    load_textures,
    load_trained,
    perturbation,
    seed_everything,
)
from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.binocular import HeadGeometry
from motionparallax.sources.cue_conflict import CLASSES, cue_conflict_set
from motionparallax.sources.images import BUILTIN_SEED, builtin_images
from motionparallax.sources.perturb import Perturbation
from motionparallax.sources.projection import crop_to_aspect

INTEGRATED_FORMAT = "motionparallax-integrated"
CALIBRATION_CLASSES = ("photo", "horizontal", "bars", "low_contrast", "small")
CUE_TASKS = {"stereo": "vergence", "parallax": "parallax", "looming": "looming"}
KEEP = ("format", "version", "step", "config", "coder", "agent", "depth_head", "depth_data")  # a cue at inference,
# and the depth data its head was fitted on (calibrate_sweep_heads refits on it)


# --- the body and the cues ---------------------------------------------------------------------------------
def _cue_checkpoints(cues_cfg) -> dict[str, dict]:
    """The configured cues' checkpoints (loaded and checked), each of its cue's task."""
    cks = {}
    for name in CUES:
        path = cues_cfg.get(name)
        if path is None:
            continue
        try:
            ck = load_checkpoint(path)
        except CheckpointError as e:
            raise ConfigError(f"task.cues.{name}={path}: {e}") from None
        task = OmegaConf.create(ck["config"]).task.name
        if task != CUE_TASKS[name]:
            raise ConfigError(
                f"task.cues.{name}={path}: a {task!r} run; the {name} cue needs a task={CUE_TASKS[name]} run"
            )
        if name != "stereo" and "depth_head" not in ck:
            raise ConfigError(f"task.cues.{name}={path}: no depth head (the run did not finish its calibration)")
        cks[name] = {k: ck[k] for k in KEEP if k in ck}
    if len(cks) < 2:
        raise ConfigError(
            f"task.cues gives {len(cks)} cue run(s) ({', '.join(cks) or 'none'}): fusion needs at least two of "
            f"{', '.join(CUES)}, e.g. task.cues.stereo=RUN task.cues.parallax=RUN"
        )
    return cks


def head_geometry(task_cfg, cues: dict[str, dict]) -> HeadGeometry:
    """The head the cues were trained for: camera, frames and steps from the sweep cues' tasks (which must agree)."""
    sweep = {n: OmegaConf.create(cues[n]["config"]).task for n in SWEEP_CUES if n in cues}
    if not sweep:
        raise ConfigError("task.cues: the integrated head needs a parallax or looming cue for its camera")
    geoms = {n: build_geometry(t) for n, t in sweep.items()}
    cams = {(g.camera.width, g.camera.height, round(g.camera.focal_px, 6), g.frames) for g in geoms.values()}
    if len(cams) > 1:
        raise ConfigError(f"task.cues: the sweep cues were trained with different cameras or frame counts {cams}")
    g = next(iter(geoms.values()))
    return HeadGeometry(
        g.camera,
        eye_baseline=float(task_cfg.eye_baseline),
        lateral_step=geoms["parallax"].baseline if "parallax" in geoms else g.baseline,
        forward_step=geoms["looming"].baseline if "looming" in geoms else g.baseline,
        frames=g.frames,
        object_size=tuple(max(gg.object_size[i] for gg in geoms.values()) for i in (0, 1)),  # the largest board
        background_depth=g.background_depth,
    )


def _depth_range(task_cfg) -> tuple[float, float]:
    lo, hi = float(task_cfg.depth_min), float(task_cfg.depth_max)
    if not 0 < lo < hi:
        raise ConfigError(f"task.depth_min={lo}, task.depth_max={hi}: need 0 < depth_min < depth_max")
    return lo, hi


def build_estimator(task_cfg, cues: dict[str, dict], device="cpu", fusion: CueFusion | None = None):
    """The :class:`IntegratedEstimator` of embedded cue checkpoints (its stereo head and fusion not yet loaded)."""
    head = head_geometry(task_cfg, cues)
    stereo, sweeps = None, {}
    for name, ck in cues.items():
        cfg, retina, coder, agent = load_trained(ck, device)
        if name == "stereo":
            stereo = StereoCue(VergenceAgent(cfg, retina, coder, agent, device), head, _depth_range(task_cfg))
            stereo.steps = int(task_cfg.stereo_steps)
        else:
            dh = DepthHead(int(cfg.task.depth.hidden))
            dh.load_state_dict(ck["depth_head"])
            sweeps[name] = DepthEstimator(cfg, retina, coder, agent, dh.to(device), device)
    fusion = fusion or CueFusion([c for c in CUES if c in cues])
    stereo_head = DepthHead(int(task_cfg.stereo_hidden)) if stereo is not None else None
    est = IntegratedEstimator(head, stereo, stereo_head, sweeps, fusion)
    est.depth_range = _depth_range(task_cfg)
    est.sweep_configs = {n: cues[n]["config"] for n in sweeps}
    offset = task_cfg.get("looming_window")
    if "looming" in sweeps and offset is not None:  # right of and below the focus of expansion
        est.centers["looming"] = (round(head.camera.cx + float(offset[0])), round(head.camera.cy + float(offset[1])))
    return est


def reload_cue(est: IntegratedEstimator, name: str, ck: dict, device="cpu") -> None:
    """Put a cue's newer coder and policy (a continued training run's ``ck``) into ``est``, keeping its depth head,
    its eye's resting point and the readings a refitted head calibrates."""
    cfg, retina, coder, agent = load_trained(ck, device)
    if name == "stereo":
        est.stereo.agent = VergenceAgent(cfg, retina, coder, agent, device)
        return
    old = est.sweeps[name]
    new = DepthEstimator(cfg, retina, coder, agent, old.head, device)
    new.settings["start_shift"] = old.settings["start_shift"]
    new.refit_q_range = old.refit_q_range
    if new.frames != old.frames:  # a sweep a self-calibration lengthened
        new.set_frames(old.frames)
    est.sweeps[name] = new


def eye_starts(est: IntegratedEstimator) -> dict[str, float]:
    """Where every cue's eye starts (the stereo vergence, a sweep's first shift), px."""
    out = {n: float(e.settings["start_shift"]) for n, e in est.sweeps.items()}
    if est.stereo is not None:
        out["stereo"] = float(est.stereo.start)
    return out


def integrated_checkpoint(est: IntegratedEstimator, cues: dict, cfg: DictConfig, body=None) -> dict:
    """The ``integrated.pt`` payload of ``est`` (its cue checkpoints ``cues``, config ``cfg``, the body's change)."""
    keep = OmegaConf.create(integrated_config(cfg))
    if body is not None:
        keep.perturb = body.as_dict()
    return {
        "format": INTEGRATED_FORMAT,
        "version": 1,
        "config": OmegaConf.to_yaml(keep),
        "cues": cues,
        "stereo_head": est.stereo_head.state_dict() if est.stereo_head is not None else None,
        "fusion": est.fusion.state_dict(),
        "cue_names": list(est.cues),
        "sweep_heads": {n: e.head.state_dict() for n, e in est.sweeps.items()},
        "starts": eye_starts(est),
        "q_ranges": {n: list(e.refit_q_range) for n, e in est.sweeps.items() if e.refit_q_range is not None},
        "sweep_frames": {n: e.frames for n, e in est.sweeps.items() if e.frames != int(e.cfg.task.frames)},
        "eye_match": None if est.stereo is None or est.stereo.match is None else list(est.stereo.match),
    }


SOURCES = ("shift", "pybullet")


def _read(est: IntegratedEstimator, cases, backgrounds, rng, source: str) -> dict:
    """Every cue's readings of the cases' scenes (:func:`read_cases`: a chunk at a time), each before a background
    drawn from ``rng``, rendered by exact projection (``shift``) or in the PyBullet scene (``pybullet``)."""
    if source not in SOURCES:
        raise ConfigError(f"source={source!r}: the integrated head renders with shift or pybullet")
    picks = background_picks(len(cases), backgrounds, rng)
    if source == "shift":
        return read_cases(est, cases, backgrounds, picks)
    from motionparallax.sources.binocular import PyBulletHead

    scene = PyBulletHead(est.world)
    try:
        return read_cases(est, cases, backgrounds, picks, scene=scene)
    finally:
        scene.close()


def integrated_config(cfg: DictConfig) -> str:
    """What an integrated run keeps of its config: the seed, the task and the body's change."""
    keep = {"seed": int(cfg.seed), "task": OmegaConf.to_container(cfg.task, resolve=True)}
    keep["perturb"] = perturbation(cfg).as_dict()
    return OmegaConf.to_yaml(keep)


# --- training: calibrate the stereo head, the sweep heads and the fusion ----------------------------------------------
def _class_weights(est, depth, confidence, classes: list[str]) -> dict[str, dict[str, float]]:
    w = est.fusion(depth, confidence).weights
    out = {}
    for klass in dict.fromkeys(classes):
        rows = torch.tensor([c == klass for c in classes])
        out[klass] = {cue: float(w[rows, i].mean()) for i, cue in enumerate(est.cues)}
    return out


def calibrate_stereo(est: IntegratedEstimator, t, images, rng, seed: int) -> dict:
    """Chapter 3's calibration for the stereo cue: ``t.calibration.stereo_per_depth`` stereo pairs of ordinary boards
    (the training images) at each depth ``depth_min, +0.1, ..., depth_max``, the vergence read greedily, and the
    depth head fitted by Levenberg–Marquardt with its validation stop (:func:`fit_depth_head`)."""
    from motionparallax.envs.parallax import depth_schedule

    lo, hi = _depth_range(t)
    depths = depth_schedule(lo, hi, 0.1) * int(t.calibration.stereo_per_depth)
    lefts, rights = [], []
    for d in depths:
        tex = images[int(rng.integers(len(images)))]
        bg = images[int(rng.integers(len(images)))]
        w, h = est.head.object_size
        views = est.render(est.world.scene(crop_to_aspect(tex, w / h, rng), bg, d))
        lefts.append(views.left)
        rights.append(views.right)
    v, _ = est.stereo.read(np.stack(lefts), np.stack(rights))
    gen = torch.Generator().manual_seed(seed)
    truth = torch.tensor(depths, dtype=torch.float64)
    fit = fit_depth_head(est.stereo_head, v.double(), truth, generator=gen)
    return {"stereo_calibration_pairs": len(depths), "stereo_head_test_mae_m": fit.mae_m.get("test")}


HEAD_KINDS = ("own", "inverse")  # task.calibration.sweep_heads: the cue's network head, or 1/Z = a·q + b refitted


def calibrate_sweep_heads(est: IntegratedEstimator, t, cues: dict[str, dict]) -> dict:
    """Each sweep cue's depth head as ``t.calibration.sweep_heads`` names it: ``own``, the head the cue run fitted
    (chapter 3's network); ``inverse``, an :class:`~motionparallax.depth.head.InverseDepthHead` (``1/Z = a·q + b``)
    fitted by least squares on the same depth data, the cue's sweeps at its training depths.

    The network's 10 sigmoid units are free between the training depths and can bend there by most of a centimetre
    (seed 1's parallax head: −0.78 cm at 1.05 m on ideal readings), a bias no variance model of the fusion sees; the
    geometry's own form has two numbers and no such freedom (docs/integration.md, "Measured, session 20").  Returns,
    per refitted cue, its kind, the samples and the fit's MAE on them."""
    kinds = dict(t.calibration.get("sweep_heads") or {})
    unknown = sorted(set(kinds) - set(SWEEP_CUES))
    if unknown:
        raise ConfigError(
            f"task.calibration.sweep_heads names {unknown}: only the sweep cues {sorted(SWEEP_CUES)} have one"
        )
    out = {}
    for name, sweep in est.sweeps.items():
        kind = str(kinds.get(name) or "own")
        if kind not in HEAD_KINDS:
            raise ConfigError(f"task.calibration.sweep_heads.{name}={kind}: choose from {', '.join(HEAD_KINDS)}")
        if kind == "own":
            continue
        data = cues[name].get("depth_data")
        if data is None:
            raise ConfigError(
                f"task.cues.{name}: the run keeps no depth data to refit its head on: set "
                f"task.calibration.sweep_heads.{name}=own"
            )
        data = torch.as_tensor(data, dtype=torch.float64)
        head = InverseDepthHead()
        fit = fit_inverse_head(head, data[0], data[1])
        sweep.head = head.to(sweep.device)
        out[name] = {"kind": kind, "samples": int(data.shape[1]), "mae_m": fit.mae_m["train"]}
    return out


def calibration_textures(t, images: list[np.ndarray], trained_seeds=(BUILTIN_SEED,)) -> list[np.ndarray]:
    """The textures of the fusion's calibration scenes: the cues' training ``images``, or with
    ``task.calibration.builtin_seed`` a fresh built-in set of 32 that none of the cues trained on (``trained_seeds``:
    the built-in seeds the cues were trained with)."""
    seed = t.calibration.get("builtin_seed")
    if seed is None:
        return images
    if int(seed) in {int(s) for s in trained_seeds}:
        raise ConfigError(
            f"task.calibration.builtin_seed={seed} is the built-in set a cue was trained on: give another seed, or "
            "null for the cues' training images"
        )
    return builtin_images(count=32, size=int(t.builtin_size), seed=int(seed))


def compose_run(cfg: DictConfig, out_dir: str | Path) -> dict:
    """``mp-train task=integrated``: compose the cues, calibrate, write ``integrated.pt``; returns the summary."""
    try:
        return _compose_run(cfg, out_dir)
    except ValueError as e:  # a setting the parts refuse (classes, counts, a depth range the head cannot reach)
        if isinstance(e, (ConfigError, CheckpointError)):
            raise
        raise ConfigError(f"task=integrated: {e}") from None


def _compose_run(cfg: DictConfig, out_dir: str | Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if cfg.train.threads:
        torch.set_num_threads(int(cfg.train.threads))
    seed_everything(int(cfg.seed))
    t = cfg.task
    prior = t.calibration.get("depth_prior", True)
    if not isinstance(prior, bool):
        raise ConfigError(f"task.calibration.depth_prior={prior!r}: give true or false")
    cues = _cue_checkpoints(t.cues)
    est = build_estimator(t, cues, cfg.device)
    est.body = perturbation(cfg)  # a body changed from the cues' config (the eyes' defect): calibrated as it is
    for name, ck in cues.items():  # a cue trained on a changed body belongs on that body
        trained_on = Perturbation.of(OmegaConf.create(ck["config"]))
        if trained_on.active and trained_on != est.body:
            raise ConfigError(
                f"task.cues.{name} was trained with perturb={trained_on} but the head is composed with "
                f"perturb={est.body}: compose on the cue's body, perturb={trained_on.name} "
                f"perturb.value={trained_on.value:g}"
            )
    lo, hi = _depth_range(t)
    sweep_cfg = OmegaConf.create(cues[next(n for n in SWEEP_CUES if n in cues)]["config"])
    images = load_textures(sweep_cfg.data)  # the cues' training images: never the evaluation's photographs
    rng = np.random.default_rng(int(cfg.seed))
    classes = list(t.calibration.classes)
    trained = {int(OmegaConf.create(ck["config"]).data.get("builtin_seed") or BUILTIN_SEED) for ck in cues.values()}
    fusion_images = calibration_textures(t, images, trained)
    cases = cue_conflict_set(
        fusion_images,
        per_class=int(t.calibration.per_class),
        depth_range=(lo, hi),
        object_size=est.head.object_size,
        seed=int(rng.integers(2**31)),
        classes=classes,
    )
    report = calibrate_stereo(est, t, images, rng, int(cfg.seed)) if est.stereo is not None else {}
    report["sweep_heads"] = calibrate_sweep_heads(est, t, cues)
    readings = _read(est, cases, fusion_images, rng, str(t.calibration.source))
    truth = torch.tensor([c.depth for c in cases], dtype=torch.float64)
    labels = [c.klass for c in cases]
    depth, confidence = est.table(readings)
    writer = SummaryWriter(str(out_dir / "tb"))
    n = len(cases)
    order = torch.from_numpy(rng.permutation(n))
    for frac in (0.25, 0.5, 0.75, 1.0):  # the fusion weights as the calibration data grows
        part = order[: max(len(est.cues) * 3, int(round(frac * n)))]
        fit_fusion(est.fusion, depth[part], confidence[part], truth[part], prior=prior)
        for klass, ws in _class_weights(est, depth, confidence, labels).items():
            for cue, w in ws.items():
                writer.add_scalar(f"fusion/{klass}/{cue}", w, len(part))
    report.update(fit_fusion(est.fusion, depth, confidence, truth, prior=prior))
    report["class_fusion_weights"] = _class_weights(est, depth, confidence, labels)
    writer.close()
    payload = integrated_checkpoint(est, cues, cfg)
    payload["calibration"] = {"depth": depth, "confidence": confidence, "truth": truth, "classes": labels}  # to refit
    atomic_write_bytes(out_dir / "integrated.pt", lambda f: f.write(checkpoint_bytes(payload)))
    summary = {
        "task": "integrated",
        "cues": list(est.cues),
        "calibration_scenes": n,
        "calibration": report,
        "checkpoint": str(out_dir / "integrated.pt"),
        "wall_time_s": time.perf_counter() - t0,
        "objective": "fused_mae_m",
        "fused_mae_m": report["fused_mae_m"],
    }
    atomic_write_bytes(out_dir / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return summary


# --- inference and evaluation ------------------------------------------------------------------------------------
def is_integrated(path) -> bool:
    """Whether ``path`` (a file or a run directory) holds an integrated run."""
    p = Path(path)
    return (p / "integrated.pt").is_file() if p.is_dir() else p.name == "integrated.pt" or _format_of(p) == "integrated"


def _format_of(p: Path) -> str | None:
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - not ours; load_checkpoint names the problem
        return None
    return "integrated" if isinstance(ck, dict) and ck.get("format") == INTEGRATED_FORMAT else None


def load_integrated(path, device="cpu") -> tuple[DictConfig, IntegratedEstimator]:
    """The integrated run at ``path`` (its directory or ``integrated.pt``) → ``(config, estimator)``."""
    p = Path(path)
    p = p / "integrated.pt" if p.is_dir() else p
    if not p.is_file():
        p = resolve_checkpoint_path(path)
    try:
        ck = torch.load(p, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{p}: not an integrated run ({_first_line(e)})") from None
    if not isinstance(ck, dict) or ck.get("format") != INTEGRATED_FORMAT:
        raise CheckpointError(f"{p}: not an integrated run (no '{INTEGRATED_FORMAT}' marker)")
    if ck.get("version") != 1:
        raise CheckpointError(f"{p}: integrated run version {ck.get('version')} is not supported (this reads 1)")
    try:
        cfg = OmegaConf.create(ck["config"])
        cues = {n: {**c, "format": c.get("format", FORMAT)} for n, c in ck["cues"].items()}
        fusion = CueFusion(ck["cue_names"])
        fusion.load_state_dict(ck["fusion"])
        est = build_estimator(cfg.task, cues, device, fusion)
        if est.stereo_head is not None:
            est.stereo_head.load_state_dict(ck["stereo_head"])
        for name, state in (ck.get("sweep_heads") or {}).items():  # the composition's or a self-calibration's heads
            head = head_from_state(state, int(OmegaConf.create(cues[name]["config"]).task.depth.hidden))
            est.sweeps[name].head = head.to(device)
        for name, state in (ck.get("starts") or {}).items():  # eyes' resting points a self-calibration moved
            if name == "stereo":
                est.stereo.start = float(state)
            else:
                est.sweeps[name].settings["start_shift"] = float(state)
        for name, (lo, hi) in (ck.get("q_ranges") or {}).items():  # the readings a refitted head calibrates
            est.sweeps[name].refit_q_range = (float(lo), float(hi))
        for name, frames in (ck.get("sweep_frames") or {}).items():  # sweeps a self-calibration lengthened
            est.sweeps[name].set_frames(int(frames))
        if ck.get("eye_match") is not None:  # the eye a self-calibration blurs to match the other
            eye, sigma = ck["eye_match"]
            if eye not in ("left", "right") or not float(sigma) > 0:
                raise ValueError(f"eye_match {ck['eye_match']!r}: need ('left' or 'right', σ > 0)")
            est.stereo.match = (str(eye), float(sigma))
        est.body = Perturbation.of(cfg)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
        msg = " ".join(str(e).split())[:200]
        raise CheckpointError(
            f"{p}: damaged integrated run ({type(e).__name__}: {msg}); compose it again with mp-train task=integrated"
        ) from None
    return cfg, est


def evaluate_integrated(cfg: DictConfig, out_dir: Path) -> dict:
    """The cue-conflict evaluation of an integrated run on ``cfg.data.images`` (photographs training never saw) or
    on a fresh built-in set (``data.builtin_seed``, another seed than the cues were trained with)."""
    try:
        return _evaluate_integrated(cfg, out_dir)
    except ValueError as e:
        if isinstance(e, (ConfigError, CheckpointError)):
            raise
        raise ConfigError(f"integrated evaluation: {e}") from None


def _evaluate_integrated(cfg: DictConfig, out_dir: Path) -> dict:
    from motionparallax.sources.images import load_folder

    tcfg, est = load_integrated(cfg.checkpoint, cfg.device)
    if cfg.data.get("images"):
        photos, described = load_folder(cfg.data.images, 64, 64), str(cfg.data.images)
    elif cfg.data.get("builtin_seed") is not None and int(cfg.data.builtin_seed) != BUILTIN_SEED:
        seed = int(cfg.data.builtin_seed)
        calibrated = tcfg.task.get("calibration", {}).get("builtin_seed")
        if calibrated is not None and int(calibrated) == seed:
            raise ConfigError(
                f"data.builtin_seed={seed} is the built-in set the fusion was calibrated on "
                "(task.calibration.builtin_seed): give another seed, or data.images=DIR"
            )
        count = int(cfg.data.get("builtin_count") or 32)
        photos = builtin_images(count=count, size=int(tcfg.task.builtin_size), seed=seed)
        described = f"built-in: {count} textures, seed {seed}"
    else:
        raise ConfigError(
            "the integrated evaluation needs images training never saw: give data.images=DIR "
            "(scripts/make_photo_testset.py DIR makes one) or a fresh built-in set, data.builtin_seed=1"
        )
    ic = cfg.integrated
    lo, hi = _depth_range(tcfg.task)
    rng = np.random.default_rng(int(cfg.seed))
    cases = cue_conflict_set(
        photos,
        per_class=int(ic.per_class),
        depth_range=(lo, hi),
        object_size=est.head.object_size,
        seed=int(rng.integers(2**31)),  # not the backgrounds' stream
        classes=list(ic.classes),
    )
    t0 = time.perf_counter()
    readings = _read(est, cases, photos, rng, str(ic.source))
    depth, confidence = est.table(readings)
    fused = est.fusion(depth, confidence)
    truth = torch.tensor([c.depth for c in cases])
    labels = [c.klass for c in cases]
    cols = {**{c: depth[:, i] for i, c in enumerate(est.cues)}, "fused": fused.depth_m}

    def mae(x, rows):
        e = (x[rows] - truth[rows]).abs()
        e = e[torch.isfinite(e)]
        return float(e.mean()) if e.numel() else float("nan")

    everything = torch.ones(len(cases), dtype=torch.bool)
    metrics = {
        "task": "integrated",
        "checkpoint": str(cfg.checkpoint),
        "images": described,
        "scenes": len(cases),
        "source": str(ic.source),
        "cue_depth_mae_m": {k: mae(v, everything) for k, v in cols.items()},
        "class_depth_mae_m": {},
        "class_fusion_weights": _class_weights(est, depth, confidence, labels),
        "seconds_per_scene": (time.perf_counter() - t0) / len(cases),
    }
    for klass in dict.fromkeys(labels):
        rows = torch.tensor([k == klass for k in labels])
        metrics["class_depth_mae_m"][klass] = {k: mae(v, rows) for k, v in cols.items()}
    best = min(metrics["cue_depth_mae_m"][c] for c in est.cues)
    metrics["fused_vs_best_cue"] = metrics["cue_depth_mae_m"]["fused"] / best
    metrics["fused_vs_best_cue_per_class"] = {
        k: v["fused"] / min(v[c] for c in est.cues) for k, v in metrics["class_depth_mae_m"].items()
    }
    plot_classes(metrics, out_dir / "cue_integration.png")
    write_scene_readings(out_dir / "scene_readings.csv", est.cues, labels, truth, depth, confidence, fused)
    return metrics


def write_scene_readings(path: Path, cues, labels, truth, depth, confidence, fused) -> None:
    """One row per scene: its class and true depth, each cue's depth and confidence, the fused depth, its std,
    the weights (NaN where the cue, or for the fusion every cue, gave no reading) and the depth prior's share,
    float32 exact (``.9g``).
    With the run's fitted fusion (``integrated.pt``) a fusion can be studied without reading the cues again."""
    import csv

    num = lambda x: f"{float(x):.9g}"  # noqa: E731 - every float32 round-trips
    head = ["class", "depth_m", *(f"{c}_{k}" for c in cues for k in ("depth_m", "confidence"))]
    head += ["fused_depth_m", "fused_std_m", *(f"weight_{c}" for c in cues), "prior_weight"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    for i, klass in enumerate(labels):
        none = not torch.isfinite(fused.depth_m[i])  # no cue read: no weights either
        row = [klass, num(truth[i])]
        for j in range(len(cues)):
            row += [num(depth[i, j]), num(confidence[i, j])]
        row += [num(fused.depth_m[i]), num(fused.std_m[i])]
        row += [num("nan" if none else fused.weights[i, j]) for j in range(len(cues))]
        row.append(num(fused.prior_weight[i]))
        w.writerow(row)
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue().encode()))


def plot_classes(metrics: dict, path: Path) -> None:
    """Bars: each cue's and the fused depth's MAE per class, and the fusion weights per class."""
    from matplotlib.figure import Figure

    classes = list(metrics["class_depth_mae_m"])
    series = list(next(iter(metrics["class_depth_mae_m"].values())))
    fig = Figure(figsize=(12, 4))
    a, b = fig.subplots(1, 2)
    x = np.arange(len(classes))
    wdt = 0.8 / len(series)
    for i, s in enumerate(series):
        a.bar(x + i * wdt, [100 * metrics["class_depth_mae_m"][k][s] for k in classes], wdt, label=s)
    a.set_xticks(x + 0.4 - wdt / 2, classes, rotation=30)
    a.set_ylabel("depth MAE (cm)")
    a.set_yscale("log")
    a.legend()
    cues = [s for s in series if s != "fused"]
    bottom = np.zeros(len(classes))
    for c in cues:
        w = np.array([metrics["class_fusion_weights"][k][c] for k in classes])
        b.bar(x, w, 0.6, bottom=bottom, label=c)
        bottom += w
    b.set_xticks(x, classes, rotation=30)
    b.set_ylabel("mean fusion weight")
    b.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue()))


__all__ = ["CLASSES", "compose_run", "evaluate_integrated", "is_integrated", "load_integrated"]
