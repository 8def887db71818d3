"""Builders: a composed config → the retina, coder, image bank, env and agent (used by every app).

Each builder gives what it builds the implementation ``coder.backend`` names (``auto``: the native classes of
:mod:`motionparallax.accel` where they run; ``torch``: the reference modules) through
:func:`motionparallax.accel.accelerate`, so apps and ``from_checkpoint`` loaders get the accelerated modules, with
the reference ones' ``state_dict``.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from motionparallax import accel
from motionparallax.agent.nac import NaturalActorCriticLoss
from motionparallax.agent.policy import READOUTS, GibbsPolicy, greedy_move, make_agent
from motionparallax.coding.coder import MultiScaleCoder
from motionparallax.coding.retina import Retina, ScaleSpec
from motionparallax.envs.parallax import SWEEP_TASKS, ParallaxEnv, depth_schedule
from motionparallax.envs.vergence import PHASE_MARGIN, VergenceEnv, feature_count
from motionparallax.runtime.checkpoint import CheckpointError, checkpoint_config, load_checkpoint, load_state
from motionparallax.runtime.schema import ConfigError, validate_config
from motionparallax.runtime.selection import selects
from motionparallax.sources.image_bank import ImageBank, min_width
from motionparallax.sources.images import BUILTIN_SEED, ImageError, builtin_images, load_folder
from motionparallax.sources.perturb import Perturbation, PerturbationError
from motionparallax.sources.projection import Camera, ShiftSweeps, SweepGeometry


def seed_everything(seed: int) -> None:
    """One seed for Python, NumPy and torch (envs take it too, through their own generators)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def backend_of(cfg) -> str:
    """``coder.backend`` of a whole config or of its ``coder`` node: auto, native or torch (see accel)."""
    node = cfg.coder if "coder" in cfg else cfg
    return accel.check_backend(str(node.get("backend", "auto")))


def build_retina(coder_cfg) -> Retina:
    scales = coder_cfg.scales
    if not scales:
        raise ConfigError(
            "coder.scales is empty: give at least one scale, e.g. coarse: {window: 128, downsample: 8, stride: 1}"
        )
    try:
        retina = Retina({name: ScaleSpec(**dict(spec)) for name, spec in scales.items()})
    except (TypeError, ValueError) as e:
        raise ConfigError(f"coder.scales: {e}") from e
    return accel.accelerate(retina, backend_of(coder_cfg))


def build_coder(coder_cfg, retina: Retina, generator: torch.Generator | None = None) -> MultiScaleCoder:
    coder = MultiScaleCoder(
        list(retina.scales),
        n_atoms=int(coder_cfg.n_atoms),
        atom_dim=retina.vector_dim,
        k=int(coder_cfg.k),
        lr=float(coder_cfg.lr),
        generator=generator,
    )
    return accel.accelerate(coder, backend_of(coder_cfg))


def shift_margin(data_cfg) -> float:
    return float(data_cfg.max_disparity) + float(data_cfg.max_vergence)


def builtin_set(data_cfg) -> list[np.ndarray]:
    """The built-in images, from their own seed (``data.builtin_seed``; another value gives a fresh set)."""
    seed = data_cfg.get("builtin_seed")
    return builtin_images(
        int(data_cfg.builtin_count), int(data_cfg.builtin_size), **({} if seed is None else {"seed": int(seed)})
    )


def load_images(data_cfg, view: int, margin: float | None = None) -> list[np.ndarray]:
    """The vergence stimuli: the folder's images, each wide enough for a window of ``view`` px and ``margin`` px of
    shifts on either side (default :func:`shift_margin`), or the built-in set."""
    margin = shift_margin(data_cfg) if margin is None else margin
    if data_cfg.get("images"):
        return load_folder(data_cfg.images, view, min_width(view, margin))
    return builtin_set(data_cfg)


TASKS = ("vergence", *SWEEP_TASKS, "integrated")
SOURCES = ("shift", "pybullet", "recorded", "serial")
MIN_TEXTURE = 64  # px: the smallest image that may texture a parallax plane


def perturbation(cfg) -> Perturbation:
    """``cfg.perturb`` as a :class:`~motionparallax.sources.perturb.Perturbation` (a config without one: none)."""
    try:
        p = Perturbation.of(cfg)
    except (PerturbationError, TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None
    source = OmegaConf.select(cfg, "data.source")
    if p.active and cfg.task.name != "vergence" and source in ("serial", "recorded"):
        raise ConfigError(
            f"perturb={p.name}: data={source} is a real camera and table, whose body cannot be changed in "
            "software; perturb a simulated one (data=shift or data=pybullet)"
        )
    return p


def check_common(cfg: DictConfig) -> None:
    """Every check of a config that can be made before any work starts; raises one :class:`ConfigError`."""
    if cfg.task.name not in TASKS:
        raise ConfigError(
            f"task.name={cfg.task.name!r}: choose task=vergence, task=parallax, task=parallax_thesis, task=looming or "
            "task=integrated"
        )
    perturbation(cfg)  # a change of the body that names no change or an impossible size
    if cfg.task.name == "integrated":  # composes trained cue runs: apps/integrate.py checks them when it loads them
        for key in ("eye_baseline", "depth_min", "depth_max"):
            v = cfg.task[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"task.{key}={v!r}: must be a number > 0 (metres)")
        if not cfg.task.depth_min < cfg.task.depth_max:
            raise ConfigError(f"task.depth_min={cfg.task.depth_min} must be below task.depth_max={cfg.task.depth_max}")
        if int(cfg.task.calibration.per_class) < 3:
            raise ConfigError(f"task.calibration.per_class={cfg.task.calibration.per_class}: need at least 3 scenes")
        return
    if not cfg.agent.actions:
        raise ConfigError("task.actions is empty: give the eye's moves in px, e.g. [-2,-1,0,1,2]")
    if cfg.task.name == "vergence" and cfg.data.source != "shift":
        raise ConfigError(
            f"task=vergence needs data=shift (data.source={cfg.data.source!r} renders parallax sweeps): "
            "use task=parallax with it"
        )
    if cfg.task.name == "looming" and cfg.data.source not in ("shift", "pybullet"):
        raise ConfigError(
            f"task=looming needs data=shift or data=pybullet (data.source={cfg.data.source!r} has sideways sweeps "
            "only): use task=parallax with it"
        )
    validate_config(cfg)  # types and ranges of every key; what follows relates keys to each other
    if cfg.data.source not in SOURCES:
        raise ConfigError(
            f"data.source={cfg.data.source!r}: choose data=shift, data=pybullet, data=recorded or data=serial"
        )
    if cfg.data.source == "serial":
        if not cfg.data.emulate and not cfg.data.url:
            raise ConfigError(
                "data.url is missing: give the XY table's port, data.url=/dev/ttyACM0 (or a pyserial URL "
                "such as socket://host:port), or data.emulate=true to train on the emulator"
            )
        if int(cfg.train.num_envs) != 1:
            raise ConfigError(
                f"train.num_envs={cfg.train.num_envs}: data=serial has one table and one object, so one "
                "eye; set train.num_envs=1"
            )
    period_key = "stimulus_period" if cfg.task.name == "vergence" else "pair_period"
    if not 1 <= cfg.task.ame_iteration <= cfg.task[period_key]:
        raise ConfigError(
            f"task.ame_iteration={cfg.task.ame_iteration} must lie in [1, task.{period_key}={cfg.task[period_key]}]"
        )
    if cfg.task.name in SWEEP_TASKS:
        if not 1 <= cfg.task.depth.average_from <= cfg.task.ame_iteration:
            raise ConfigError(
                f"task.depth.average_from={cfg.task.depth.average_from} must lie in "
                f"[1, task.ame_iteration={cfg.task.ame_iteration}]"
            )
        try:
            geom = build_geometry(cfg.task)
            depth_schedule(float(cfg.task.depth_min), float(cfg.task.depth_max), float(cfg.task.depth_step))
            geom.check_depth(float(cfg.task.depth_min))
        except ValueError as e:
            raise ConfigError(str(e)) from e
        half_height = geom.object_size[1] / 2
        if cfg.data.source == "pybullet" and not cfg.data.get("objects") and float(cfg.data.eye_height) < half_height:
            raise ConfigError(
                f"data.eye_height={cfg.data.eye_height}: the {geom.object_size[1]:g} m high object, centred at the "
                f"eye's height, would reach below the floor; give data.eye_height ≥ {half_height:g}"
            )
        check_selection(cfg)
        if not cfg.task.depth_max < geom.background_depth:
            raise ConfigError(
                f"task.depth_max={cfg.task.depth_max} must be nearer than task.background_depth={geom.background_depth}"
            )
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device} but no CUDA device is available: use device=cpu")


@dataclass
class Agent:
    """The learning agent: feature scaler, Gibbs policy (θ), critic (v) and the NAC loss (w, Ĵ)."""

    scaler: torch.nn.Module
    gibbs: GibbsPolicy
    policy: torch.nn.Module
    critic: torch.nn.Module
    loss: NaturalActorCriticLoss
    moves: torch.Tensor  # (A,) px: the action set's moves (``agent.actions``)
    readout: str = "mode"  # how the eye acts without exploring: ``agent.readout`` (:func:`greedy_move`)

    def move(self, pooled: torch.Tensor) -> torch.Tensor:
        """The eye's move (px) from the pooled activity ``(*B, F)`` without exploring: ``(*B,)``."""
        return greedy_move(self.gibbs(self.scaler(pooled)), self.moves, self.readout)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict()}  # holds scaler, actor and critic as submodules

    def load_state_dict(self, sd: dict) -> None:
        self.loss.load_state_dict(sd["loss"])


def check_selection(cfg: DictConfig) -> None:
    """``train.select`` (the stop chosen on validation, read after training): a source with fresh sweeps, a
    validation set that is not the training set, and its folder readable now rather than after the run."""
    if not selects(cfg):
        return
    sel = cfg.train.select
    if cfg.data.source not in ("shift", "pybullet"):
        raise ConfigError(
            f"train.select.after={sel.after}: the validation sweeps need data=shift or data=pybullet "
            f"(data.source={cfg.data.source!r}); set train.select.after=null"
        )
    if sel.get("images"):
        if (
            cfg.data.get("images")
            and Path(str(sel.images)).expanduser().resolve() == Path(str(cfg.data.images)).expanduser().resolve()
        ):
            raise ConfigError(
                f"train.select.images={sel.images} is the training folder (data.images): give a folder of other images"
            )
        try:
            load_folder(sel.images, MIN_TEXTURE, MIN_TEXTURE)
        except (ImageError, OSError) as e:
            why = str(e).split(": ", 1)[1] if str(e).startswith("data.images=") else str(e)  # the folder's own words
            why = why.replace("data.images", "train.select.images")
            raise ConfigError(f"train.select.images={sel.images}: {why}") from None
    elif not cfg.data.get("images") and int(sel.builtin_seed) == int(cfg.data.get("builtin_seed") or BUILTIN_SEED):
        raise ConfigError(
            f"train.select.builtin_seed={sel.builtin_seed} is the built-in set training uses (data.builtin_seed): "
            "give another seed"
        )


def build_agent(
    agent_cfg, n_features: int, device, generator: torch.Generator | None = None, backend: str = "auto"
) -> Agent:
    """The agent of ``agent_cfg`` with the implementation ``backend`` (``coder.backend``) names; the training
    app's :func:`motionparallax.accel.select_step` fits it to the config again."""
    scaler, gibbs, policy, critic = make_agent(
        n_features,
        len(agent_cfg.actions),
        feature_transform=agent_cfg.feature_transform,
        feature_scaling=agent_cfg.feature_scaling,
        feature_rate=float(agent_cfg.feature_rate),
        feature_gain=float(agent_cfg.feature_gain),
        feature_bias=float(agent_cfg.feature_bias),
        init_std=float(agent_cfg.init_std),
        generator=generator,
    )
    loss = NaturalActorCriticLoss(
        scaler,
        gibbs,
        critic,
        alpha=float(agent_cfg.alpha),
        beta=float(agent_cfg.beta),
        xi=float(agent_cfg.xi),
        weight_decay=float(agent_cfg.weight_decay),
    )
    loss.to(device)
    readout = str(agent_cfg.readout)  # a checkpoint from before the key: checkpoint.ADDED_KEYS fills in mode
    if readout not in READOUTS:
        raise ConfigError(f"agent.readout={readout!r}: choose one of {', '.join(READOUTS)}")
    moves = torch.tensor([float(a) for a in agent_cfg.actions], dtype=torch.float32, device=device)
    return accel.accelerate(Agent(scaler, gibbs, policy.to(device), critic, loss, moves, readout), backend)


def load_trained(ck: dict, device="cpu", data_overrides: dict | None = None):
    """Rebuild ``(cfg, retina, coder, agent)`` from a loaded checkpoint, with optional ``data`` overrides
    (``None`` values keep the trained setting)."""
    cfg = checkpoint_config(ck)
    where = getattr(ck, "path", "checkpoint")
    with open_dict(cfg):
        cfg.device = str(device)
        for k, v in (data_overrides or {}).items():
            if v is not None:
                cfg.data[k] = v
    try:
        retina = build_retina(cfg.coder).to(device)
        coder = build_coder(cfg.coder, retina).to(device)
    except CheckpointError:
        raise
    except Exception as e:  # noqa: BLE001 - a hand-edited config: missing keys, wrong types, impossible values
        raise CheckpointError(
            f"{where}: damaged checkpoint: its coder config cannot be built ({type(e).__name__}: "
            f"{' '.join(str(e).split())[:200]})"
        ) from None
    load_state(coder, ck["coder"], ck, "coder")
    try:
        agent = build_agent(cfg.agent, feature_count(coder, cfg.task.combine), device, backend=backend_of(cfg))
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(
            f"{where}: damaged checkpoint: its agent config cannot be built ({type(e).__name__}: "
            f"{' '.join(str(e).split())[:200]})"
        ) from None
    load_state(agent, ck["agent"], ck, "agent")
    return cfg, retina, coder, agent


def load_trained_task(path, task, hint: str, device="cpu"):
    """``load_checkpoint(path)`` and :func:`load_trained`, refusing a checkpoint of another task than ``task`` (a
    name or a tuple of names) with one :class:`CheckpointError` line that ends in ``hint``; returns
    ``(ck, cfg, retina, coder, agent)``."""
    ck = load_checkpoint(path, map_location=device)
    cfg, retina, coder, agent = load_trained(ck, device)
    tasks = (task,) if isinstance(task, str) else tuple(task)
    if cfg.task.name not in tasks:
        raise CheckpointError(f"{ck.path}: a {cfg.task.name!r} checkpoint, not a {' or '.join(tasks)} one; {hint}")
    return ck, cfg, retina, coder, agent


def build_vergence_env(
    cfg: DictConfig,
    retina: Retina,
    coder: MultiScaleCoder,
    *,
    batch: int,
    seed: int,
    learn_coder: bool = True,
    images: list[np.ndarray] | None = None,
    stimulus_period: int | None = None,
) -> VergenceEnv:
    d = cfg.data
    phase = bool(cfg.task.get("subpixel_phase", False))
    margin = shift_margin(d) + (PHASE_MARGIN if phase else 0.0)  # the right window up to a pixel further right
    if images is None:
        images = load_images(d, retina.view_size, margin)
    body = perturbation(cfg)
    right_offset = 0
    if body.eye_defect:  # the right eye sees its own copy of every image (blurred, moved down): index + n
        right_offset = len(images)
        images = list(images) + [body.right_eye(im) for im in images]
    bank = ImageBank(images, retina.view_size, margin, device=cfg.device)
    env = VergenceEnv(
        bank,
        retina,
        coder,
        actions=list(cfg.agent.actions),
        max_disparity=float(d.max_disparity),
        integer_disparity=bool(d.integer_disparity),
        max_vergence=float(d.max_vergence),
        stimulus_period=int(stimulus_period or cfg.task.stimulus_period),
        random_center=bool(d.random_center),
        combine=cfg.task.combine,
        learn_coder=learn_coder,
        batch_size=[batch],
        device=cfg.device,
        seed=seed,
        right_offset=right_offset,
        subpixel_phase=phase,
    )
    return accel.accelerate(env, backend_of(cfg))


# --- parallax -------------------------------------------------------------------------------------
def build_geometry(task_cfg) -> SweepGeometry:
    """The camera and sweep of ``task=parallax`` and ``task=looming``: ``task.camera`` (width, height, focal_px or
    hfov_deg), frames, baseline, object size, background depth and (looming) ``motion`` and ``edge_radius``."""
    c = task_cfg.camera
    cam = (
        Camera(int(c.width), int(c.height), float(c.focal_px))
        if c.get("focal_px")
        else Camera.from_fov(int(c.width), int(c.height), float(c.hfov_deg))
    )
    return SweepGeometry(
        cam,
        frames=int(task_cfg.frames),
        baseline=float(task_cfg.baseline),
        object_size=tuple(float(x) for x in task_cfg.object_size),
        background_depth=float(task_cfg.background_depth),
        motion=str(task_cfg.get("motion") or "lateral"),
        edge_radius=float(task_cfg.get("edge_radius") or 256.0),
    )


def parallax_shifts(task_cfg, geom: SweepGeometry) -> tuple[float, float]:
    """``(start_shift, max_shift)`` in px: from the config, or (null) the middle of the range of the first pair's
    target ``q*`` (``f·b/d``; forward ``R·b/(d − b)``) over the training depths and the largest target of any pair
    (at ``depth_min``; forward in the sweep's last pair) ``+ 8``."""
    near = geom.target(float(task_cfg.depth_min))
    far = geom.target(float(task_cfg.depth_max))
    reach = geom.target(float(task_cfg.depth_min), geom.frames - 2)
    start = float(task_cfg.start_shift) if task_cfg.start_shift is not None else (near + far) / 2.0
    max_shift = float(task_cfg.max_shift) if task_cfg.max_shift is not None else reach + 8.0
    if not 0 <= start <= max_shift:
        raise ConfigError(f"task.start_shift={start:.1f} px must lie in [0, task.max_shift={max_shift:.1f}]")
    if max_shift < reach:
        raise ConfigError(f"task.max_shift={max_shift:.1f} px cannot reach q* = {reach:.1f} px at depth_min: raise it")
    return start, max_shift


def load_textures(data_cfg) -> list[np.ndarray]:
    """Images for the parallax planes: a folder (each at least 64 px a side) or the built-in set."""
    if data_cfg.get("images"):
        return load_folder(data_cfg.images, MIN_TEXTURE, MIN_TEXTURE)
    return builtin_set(data_cfg)


def build_sweep_source(cfg: DictConfig, images: list[np.ndarray] | None = None):
    """The parallax sweep source of ``cfg.data.source``: ``shift`` (exact projection of image planes),
    ``pybullet`` (a rendered 3-D scene), ``recorded`` (a captured dataset) or ``serial`` (the rig, live: the
    table moves; give it back with :func:`close_source`)."""
    geom = perturbation(cfg).sweep(build_geometry(cfg.task))  # the world's camera and step (perturb=)
    if cfg.data.source == "serial":
        from motionparallax.sources.rig.online import open_serial_source

        return open_serial_source(cfg, geom)
    if cfg.data.source == "pybullet":
        from motionparallax.sources.scene import build_pybullet_source

        return build_pybullet_source(cfg, geom, load_textures(cfg.data))
    if cfg.data.source == "recorded":
        from motionparallax.sources.rig.dataset import RecordedSweeps, SweepDataset

        data = SweepDataset(cfg.data.path)
        if abs(data.manifest["lateral_step_m"] - geom.baseline) > 1e-9:
            raise ConfigError(
                f"data.path={cfg.data.path}: captured with {data.manifest['lateral_step_m'] * 100:g} cm steps "
                f"but task.baseline={geom.baseline}: use task=parallax_rig or set task.baseline"
            )
        return RecordedSweeps(data, geom)
    if cfg.data.source != "shift":
        raise ConfigError(
            f"data.source={cfg.data.source!r} has no parallax sweeps: use data=shift, pybullet, recorded or serial"
        )
    return ShiftSweeps(load_textures(cfg.data) if images is None else images, geom)


def build_parallax_env(
    cfg: DictConfig,
    retina: Retina,
    coder: MultiScaleCoder,
    *,
    batch: int,
    seed: int,
    learn_coder: bool = True,
    images: list[np.ndarray] | None = None,
    source=None,
) -> ParallaxEnv:
    t = cfg.task
    own = source is None
    if own:
        source = build_sweep_source(cfg, images)
    try:
        start, max_shift = parallax_shifts(t, build_geometry(t))  # the agent's: the body it was built for
        return ParallaxEnv(
            source,
            retina,
            coder,
            actions=list(cfg.agent.actions),
            depths=depth_schedule(float(t.depth_min), float(t.depth_max), float(t.depth_step)),
            pairs_per_depth=int(t.pairs_per_depth),
            pair_period=int(t.pair_period),
            start_shift=start,
            start_jitter=float(t.start_jitter),
            max_shift=max_shift,
            start_at_random_depth=bool(t.get("start_at_random_depth", False)),
            min_radius=float(t.get("min_radius") or 0.0),
            combine=t.combine,
            learn_coder=learn_coder,
            batch_size=[batch],
            device=cfg.device,
            seed=seed,
        )
    except BaseException:
        if own:  # the env never came to be: give back what its source holds (the rig's port and table)
            close_source(source)
        raise


def close_source(source) -> None:
    """Give back what a sweep source holds — the rig's table (stopped) and port, PyBullet's client; a no-op for
    the sources that hold nothing."""
    close = getattr(source, "close", None)
    if close is not None:
        close()


def build_env(
    cfg: DictConfig, retina: Retina, coder: MultiScaleCoder, *, batch: int, seed: int, learn_coder: bool = True
):
    """The training env of ``cfg.task``."""
    if cfg.task.name in SWEEP_TASKS:
        return build_parallax_env(cfg, retina, coder, batch=batch, seed=seed, learn_coder=learn_coder)
    return build_vergence_env(cfg, retina, coder, batch=batch, seed=seed, learn_coder=learn_coder)
