"""The config's types and ranges, checked before any work starts.

Hydra already refuses unknown keys (the configs are in struct mode).  :func:`validate_config` checks
that every known value has the right type and a possible value, and raises one :class:`ConfigError`
naming the key, what it got, and what it needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from omegaconf import DictConfig, ListConfig, OmegaConf

from motionparallax.sources.rig.emulator import FAULTS


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key and the fix."""


@dataclass(frozen=True)
class Rule:
    kind: str                                   # int | float | bool | str | floats (a list of numbers) | choice | device
    check: Callable[[Any], bool] | None = None  # extra condition on the value
    need: str = ""                              # what the condition asks, for the message
    nullable: bool = False
    choices: tuple = ()


def _pos(x) -> bool:
    return x > 0


def _nonneg(x) -> bool:
    return x >= 0


POS_INT = Rule("int", _pos, "≥ 1")
NONNEG_INT = Rule("int", _nonneg, "≥ 0")
POS_FLOAT = Rule("float", _pos, "> 0")
NONNEG_FLOAT = Rule("float", _nonneg, "≥ 0")
ANNEAL = Rule("float", _pos, "> 0 (or null for constant step sizes)", nullable=True)

COMMON = {
    "seed": Rule("int"),
    "device": Rule("str", lambda s: s == "cpu" or s.startswith("cuda"), "cpu or cuda[:N]"),
    "train.steps": NONNEG_INT, "train.num_envs": POS_INT, "train.log_every": POS_INT, "train.atoms_every": POS_INT,
    "train.checkpoint_every": POS_INT, "train.threads": NONNEG_INT, "train.progress": Rule("bool"),
    "train.fused": Rule("bool"),
    "train.objective": Rule("choice", choices=("final", "mean", "tail")),
    "train.objective_tail": Rule("float", lambda x: 0 < x <= 1, "in (0, 1]"),
    "coder.n_atoms": POS_INT, "coder.k": POS_INT, "coder.lr": NONNEG_FLOAT, "coder.anneal_steps": ANNEAL,
    "coder.backend": Rule("choice", choices=("auto", "native", "torch")),
    "agent.actions": Rule("floats", lambda a: len(a) > 0, "a non-empty list of px moves, e.g. [-2,-1,0,1,2]"),
    "agent.alpha": POS_FLOAT, "agent.beta": POS_FLOAT, "agent.xi": POS_FLOAT, "agent.weight_decay": NONNEG_FLOAT,
    "agent.feature_transform": Rule("choice", choices=("none", "sqrt")),
    "agent.feature_scaling": Rule("choice", choices=("standardize", "standardize_l2", "rms_l2", "l2", "none")),
    "agent.feature_rate": Rule("float", lambda x: 0 < x <= 1, "in (0, 1]"),
    "agent.feature_stats": Rule("choice", choices=("all", "onset")),
    "agent.feature_gain": POS_FLOAT, "agent.feature_bias": Rule("float"), "agent.anneal_steps": ANNEAL,
    "agent.init_std": NONNEG_FLOAT,
    "task.combine": Rule("choice", choices=("concat", "sum")), "task.ame_iteration": POS_INT,
}
IMAGES = {  # the sources that draw on an image set
    "data.builtin_count": POS_INT, "data.builtin_size": Rule("int", lambda x: x >= 64, "≥ 64"),
    "data.builtin_seed": Rule("int", nullable=True),
    "data.images": Rule("str", nullable=True),
}
VERGENCE = {
    "task.stimulus_period": POS_INT, "data.max_disparity": NONNEG_FLOAT, "data.max_vergence": NONNEG_FLOAT,
    "data.integer_disparity": Rule("bool"), "data.random_center": Rule("bool"),
}
PARALLAX = {
    "task.camera.width": POS_INT, "task.camera.height": POS_INT, "task.frames": Rule("int", lambda x: x >= 2, "≥ 2"),
    "task.baseline": POS_FLOAT, "task.background_depth": POS_FLOAT, "task.depth_min": POS_FLOAT,
    "task.depth_max": POS_FLOAT, "task.depth_step": POS_FLOAT, "task.pairs_per_depth": POS_INT,
    "task.pair_period": POS_INT, "task.start_shift": Rule("float", _nonneg, "≥ 0", nullable=True),
    "task.start_jitter": NONNEG_FLOAT, "task.start_at_random_depth": Rule("bool"),
    "task.max_shift": Rule("float", _pos, "> 0", nullable=True),
    "task.object_size": Rule("floats", lambda a: len(a) == 2 and min(a) > 0, "[width, height] in metres, both > 0"),
    "task.depth.pairs": Rule("choice", choices=("all", "one")), "task.depth.average_from": POS_INT,
    "task.depth.hidden": POS_INT, "task.depth.calibration_sweeps": POS_INT, "task.depth.max_epochs": POS_INT,
    "task.depth.max_fail": POS_INT,
}
SERIAL = {  # data=serial: the rig, online
    "data.url": Rule("str", nullable=True), "data.baudrate": POS_INT, "data.timeout": POS_FLOAT,
    "data.retries": NONNEG_INT, "data.camera": Rule("device"), "data.width": Rule("int", _pos, "≥ 1", nullable=True),
    "data.height": Rule("int", _pos, "≥ 1", nullable=True), "data.exposure": Rule("float", nullable=True),
    "data.start_mm": NONNEG_FLOAT, "data.home": Rule("choice", choices=("sweep", "start")),
    "data.settle_s": NONNEG_FLOAT, "data.discard_frames": NONNEG_INT, "data.interactive": Rule("bool"),
    "data.emulate": Rule("bool"),
    "data.emulator.fault": Rule("choice", choices=FAULTS, nullable=True),
    "data.emulator.fault_after": POS_INT, "data.emulator.limit_mm": POS_FLOAT, "data.emulator.time_scale": NONNEG_FLOAT,
    "data.emulator.textures_seed": Rule("int"), "task.builtin_size": Rule("int", lambda x: x >= 64, "≥ 64"),
}
PYBULLET = {
    "data.eye_height": POS_FLOAT, "data.near": POS_FLOAT, "data.far": POS_FLOAT, "data.object_thickness": NONNEG_FLOAT,
    "data.object_model": Rule("str", nullable=True), "data.object_scale": POS_FLOAT,
    "data.light_ambient": NONNEG_FLOAT, "data.light_diffuse": NONNEG_FLOAT, "data.cache_dir": Rule("str", nullable=True),
}


def _typed(value, rule: Rule):
    """The value converted to the rule's kind, or raise ``TypeError``."""
    if rule.kind == "bool":
        if isinstance(value, bool):
            return value
        raise TypeError("true or false")
    if rule.kind == "int":
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise TypeError("a whole number")
        return int(value)
    if rule.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TypeError("a finite number")
        return float(value)
    if rule.kind == "str":
        if not isinstance(value, str):
            raise TypeError("a string")
        return value
    if rule.kind == "device":  # a camera: a device index, or a video file / image-sequence pattern
        if (isinstance(value, int) and not isinstance(value, bool) and value >= 0) or (isinstance(value, str) and value):
            return value
        raise TypeError("a device index (0, 1, ...), a video file or an image pattern like img_%03d.png")
    if rule.kind == "choice":
        if value not in rule.choices:
            raise TypeError("one of " + ", ".join(map(str, rule.choices)))
        return value
    if rule.kind == "floats":
        if not isinstance(value, (list, tuple, ListConfig)) or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
            raise TypeError("a list of finite numbers")
        return [float(v) for v in value]
    raise AssertionError(rule.kind)


def validate_config(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for the first value of the wrong type or out of range."""
    rules = dict(COMMON)
    task = OmegaConf.select(cfg, "task.name")
    rules.update(VERGENCE if task == "vergence" else PARALLAX if task == "parallax" else {})
    source = OmegaConf.select(cfg, "data.source")
    if source in ("shift", "pybullet"):
        rules.update(IMAGES)
    if source == "pybullet":
        rules.update(PYBULLET)
    if source == "recorded":
        rules["data.path"] = Rule("str")
    if source == "serial":
        rules.update(SERIAL)
    for key, rule in rules.items():
        try:
            value = OmegaConf.select(cfg, key, throw_on_missing=True)
        except Exception as e:  # a missing ??? value or a broken interpolation
            raise ConfigError(f"{key}: {e}") from e
        if value is None:
            if rule.nullable:
                continue
            raise ConfigError(f"{key} is missing or null; it needs a value ({rule.kind}{' ' + rule.need if rule.need else ''})")
        try:
            v = _typed(value, rule)
        except TypeError as e:
            raise ConfigError(f"{key}={value!r}: expected {e}") from None
        if rule.check is not None and not rule.check(v):
            raise ConfigError(f"{key}={value!r}: must be {rule.need}")
    k, n = OmegaConf.select(cfg, "coder.k"), OmegaConf.select(cfg, "coder.n_atoms")
    if k > n:
        raise ConfigError(f"coder.k={k} picks more atoms than the dictionary has (coder.n_atoms={n}): lower coder.k")
