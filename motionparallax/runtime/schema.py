"""The config's types and ranges, checked before any work starts.

Hydra already refuses unknown keys (the configs are in struct mode), but takes a ``+key=value`` as a new key:
:func:`check_overrides` refuses a command-line key that no config knows, ``+`` or not, in one line with the
closest setting as the fix.  :func:`validate_config` checks that every known value has the right type and a
possible value, and raises one :class:`ConfigError` naming the key, what it got, and what it needs.
"""

from __future__ import annotations

import difflib
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from motionparallax.accel import BACKENDS
from motionparallax.agent.features import SCALINGS, TRANSFORMS
from motionparallax.agent.policy import READOUTS
from motionparallax.depth.readout import REFINES
from motionparallax.envs.parallax import SWEEP_TASKS
from motionparallax.envs.vergence import COMBINE
from motionparallax.sources.projection import MOTIONS
from motionparallax.sources.rig.emulator import FAULTS


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the key and the fix."""


@dataclass(frozen=True)
class Rule:
    kind: str  # int | float | bool | str | floats (a list of numbers) | choice | device
    check: Callable[[Any], bool] | None = None  # extra condition on the value
    need: str = ""  # what the condition asks, for the message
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
    "train.steps": NONNEG_INT,
    "train.num_envs": POS_INT,
    "train.log_every": POS_INT,
    "train.atoms_every": POS_INT,
    "train.checkpoint_every": POS_INT,
    "train.threads": NONNEG_INT,
    "train.progress": Rule("bool"),
    "train.fused": Rule("bool"),
    "train.calibrate": Rule("bool"),
    "train.objective": Rule("choice", choices=("final", "mean", "tail")),
    "train.objective_tail": Rule("float", lambda x: 0 < x <= 1, "in (0, 1]"),
    "train.select.after": Rule("int", _nonneg, "≥ 0 (or null: the run's end is its model)", nullable=True),
    "train.select.builtin_seed": Rule("int"),
    "train.select.builtin_count": POS_INT,
    "train.select.images": Rule("str", nullable=True),
    "train.select.sweeps": POS_INT,
    "coder.n_atoms": POS_INT,
    "coder.k": POS_INT,
    "coder.lr": NONNEG_FLOAT,
    "coder.anneal_steps": ANNEAL,
    "coder.backend": Rule("choice", choices=BACKENDS),
    "agent.actions": Rule("floats", lambda a: len(a) > 0, "a non-empty list of px moves, e.g. [-2,-1,0,1,2]"),
    "agent.alpha": POS_FLOAT,
    "agent.beta": POS_FLOAT,
    "agent.xi": POS_FLOAT,
    "agent.weight_decay": NONNEG_FLOAT,
    "agent.feature_transform": Rule("choice", choices=TRANSFORMS),
    "agent.feature_scaling": Rule("choice", choices=SCALINGS),
    "agent.feature_rate": Rule("float", lambda x: 0 < x <= 1, "in (0, 1]"),
    "agent.feature_stats": Rule("choice", choices=("all", "onset")),
    "agent.feature_gain": POS_FLOAT,
    "agent.feature_bias": Rule("float"),
    "agent.anneal_steps": ANNEAL,
    "agent.init_std": NONNEG_FLOAT,
    "agent.readout": Rule("choice", choices=READOUTS),
    "task.combine": Rule("choice", choices=COMBINE),
    "task.ame_iteration": POS_INT,
}
IMAGES = {  # the sources that draw on an image set
    "data.builtin_count": POS_INT,
    "data.builtin_size": Rule("int", lambda x: x >= 64, "≥ 64"),
    "data.builtin_seed": Rule("int", nullable=True),
    "data.images": Rule("str", nullable=True),
}
VERGENCE = {
    "task.stimulus_period": POS_INT,
    "task.subpixel_phase": Rule("bool"),
    "data.max_disparity": NONNEG_FLOAT,
    "data.max_vergence": NONNEG_FLOAT,
    "data.integer_disparity": Rule("bool"),
    "data.random_center": Rule("bool"),
}
PARALLAX = {
    "task.camera.width": POS_INT,
    "task.camera.height": POS_INT,
    "task.frames": Rule("int", lambda x: x >= 2, "≥ 2"),
    "task.baseline": POS_FLOAT,
    "task.background_depth": POS_FLOAT,
    "task.depth_min": POS_FLOAT,
    "task.depth_max": POS_FLOAT,
    "task.depth_step": POS_FLOAT,
    "task.pairs_per_depth": POS_INT,
    "task.pair_period": POS_INT,
    "task.start_shift": Rule("float", _nonneg, "≥ 0", nullable=True),
    "task.start_jitter": NONNEG_FLOAT,
    "task.start_at_random_depth": Rule("bool"),
    "task.max_shift": Rule("float", _pos, "> 0", nullable=True),
    "task.motion": Rule("choice", choices=MOTIONS, nullable=True),  # null or absent: lateral (parallax)
    "task.edge_radius": Rule("float", _pos, "> 0", nullable=True),
    "task.min_radius": Rule("float", _nonneg, "≥ 0", nullable=True),
    "task.object_size": Rule("floats", lambda a: len(a) == 2 and min(a) > 0, "[width, height] in metres, both > 0"),
    "task.depth.pairs": Rule("choice", choices=("all", "one")),
    "task.depth.refine": Rule("choice", choices=REFINES),
    "task.depth.map_threshold": Rule("float", lambda x: 0 <= x <= 1, "in [0, 1]", nullable=True),
    "task.depth.average_from": POS_INT,
    "task.depth.hidden": POS_INT,
    "task.depth.calibration_sweeps": POS_INT,
    "task.depth.max_epochs": POS_INT,
    "task.depth.max_fail": POS_INT,
}
SERIAL = {  # data=serial: the rig, online
    "data.url": Rule("str", nullable=True),
    "data.baudrate": POS_INT,
    "data.timeout": POS_FLOAT,
    "data.retries": NONNEG_INT,
    "data.camera": Rule("device"),
    "data.camera_timeout": POS_FLOAT,
    "data.width": Rule("int", _pos, "≥ 1", nullable=True),
    "data.height": Rule("int", _pos, "≥ 1", nullable=True),
    "data.exposure": Rule("float", nullable=True),
    "data.start_mm": NONNEG_FLOAT,
    "data.home": Rule("choice", choices=("sweep", "start")),
    "data.settle_s": NONNEG_FLOAT,
    "data.discard_frames": NONNEG_INT,
    "data.interactive": Rule("bool"),
    "data.emulate": Rule("bool"),
    "data.emulator.fault": Rule("choice", choices=FAULTS, nullable=True),
    "data.emulator.fault_after": POS_INT,
    "data.emulator.limit_mm": POS_FLOAT,
    "data.emulator.time_scale": NONNEG_FLOAT,
    "data.emulator.textures_seed": Rule("int"),
    "task.builtin_size": Rule("int", lambda x: x >= 64, "≥ 64"),
}
PYBULLET = {
    "data.eye_height": POS_FLOAT,
    "data.near": POS_FLOAT,
    "data.far": POS_FLOAT,
    "data.object_thickness": NONNEG_FLOAT,
    "data.object_model": Rule("str", nullable=True),
    "data.object_scale": POS_FLOAT,
    "data.light_ambient": NONNEG_FLOAT,
    "data.light_diffuse": NONNEG_FLOAT,
    "data.cache_dir": Rule("str", nullable=True),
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
        if (isinstance(value, int) and not isinstance(value, bool) and value >= 0) or (
            isinstance(value, str) and value
        ):
            return value
        raise TypeError("a device index (0, 1, ...), a video file or an image pattern like img_%03d.png")
    if rule.kind == "choice":
        if value not in rule.choices:
            raise TypeError("one of " + ", ".join(map(str, rule.choices)))
        return value
    if rule.kind == "floats":
        if not isinstance(value, (list, tuple, ListConfig)) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value
        ):
            raise TypeError("a list of finite numbers")
        return [float(v) for v in value]
    raise AssertionError(rule.kind)


def validate_config(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for the first value of the wrong type or out of range."""
    rules = dict(COMMON)
    task = OmegaConf.select(cfg, "task.name")
    rules.update(VERGENCE if task == "vergence" else PARALLAX if task in SWEEP_TASKS else {})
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
            raise ConfigError(
                f"{key} is missing or null; it needs a value ({rule.kind}{' ' + rule.need if rule.need else ''})"
            )
        try:
            v = _typed(value, rule)
        except TypeError as e:
            raise ConfigError(f"{key}={value!r}: expected {e}") from None
        if rule.check is not None and not rule.check(v):
            raise ConfigError(f"{key}={value!r}: must be {rule.need}")
    if task != "vergence" and OmegaConf.select(cfg, "task.subpixel_phase", default=None) is not None:
        raise ConfigError(
            f"task.subpixel_phase is the vergence tasks' (task={task} crops its windows otherwise): leave it out"
        )
    k, n = OmegaConf.select(cfg, "coder.k"), OmegaConf.select(cfg, "coder.n_atoms")
    if k > n:
        raise ConfigError(f"coder.k={k} picks more atoms than the dictionary has (coder.n_atoms={n}): lower coder.k")


# --- the settings a command line may name ------------------------------------------------------------
CONF = Path(__file__).resolve().parent.parent / "conf"  # = motionparallax.runtime.cli.CONF_DIR
OPEN = ("coder.scales.*", "coder.scales.*.window", "coder.scales.*.downsample", "coder.scales.*.stride")  # any name


def _keys(node, prefix: str = "") -> set[str]:
    """Every dotted path of a config node: its dicts and their leaves (a list is a leaf)."""
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=False)
    out = set()
    for k, v in node.items():
        if not prefix and k in ("defaults", "hydra"):
            continue
        path = f"{prefix}.{k}" if prefix else str(k)
        out.add(path)
        if isinstance(v, dict):
            out |= _keys(v, path)
    return out


@functools.cache
def known_keys(config_name: str = "config") -> frozenset[str]:
    """The settings an app's config can hold: the keys of its primary config, of every option of the groups
    that its defaults list names (under the group's name: ``task.depth.hidden`` although ``task=vergence``
    has none), and, for training, every key a rule checks; ``*`` stands for any one name (``coder.scales``)."""
    primary = OmegaConf.load(CONF / f"{config_name}.yaml")
    keys = _keys(primary)
    groups = set()
    for entry in OmegaConf.to_container(primary, resolve=False).get("defaults", []):
        if isinstance(entry, dict):
            groups |= {str(g) for g in entry if not str(g).startswith(("hydra/", "override "))}
    for group in sorted(groups):
        keys.add(group)
        for option in sorted((CONF / group).glob("*.yaml")):
            keys |= _keys(OmegaConf.load(option), group)
    if config_name == "config":
        for table in (COMMON, IMAGES, VERGENCE, PARALLAX, SERIAL, PYBULLET, {"data.path": None}):
            for key in table:
                parts = key.split(".")
                keys |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
    if "coder" in groups:
        keys |= set(OPEN)
    return frozenset(keys)


def is_known(key: str, known) -> bool:
    if key in known:
        return True
    parts = key.split(".")
    return any(
        "*" in k and len(k.split(".")) == len(parts) and all(a in ("*", b) for a, b in zip(k.split("."), parts))
        for k in known
    )


def nearest_key(key: str, known) -> str | None:
    """The setting a typo'd ``key`` most likely meant: a sibling of the same parent if the parent is known."""
    parts = key.split(".")
    cands = {
        ".".join(b if a == "*" else a for a, b in zip(k.split("."), parts))
        for k in known
        if len(k.split(".")) == len(parts)
    }
    parent = ".".join(parts[:-1])
    if parent and is_known(parent, known):
        siblings = {c.rsplit(".", 1)[-1]: c for c in cands if c.rsplit(".", 1)[0] == parent}
        near = difflib.get_close_matches(parts[-1], sorted(siblings), n=1, cutoff=0.6)
        return siblings[near[0]] if near else None
    near = difflib.get_close_matches(key, sorted(cands), n=1, cutoff=0.6)
    return near[0] if near else None


def check_overrides(overrides, config_name: str = "config", prog: str = "mp-train") -> None:
    """Raise :class:`ConfigError` for a command-line override naming no setting of the app's config.

    A typo'd ``key=value`` is what Hydra refuses too (in five lines); a ``+key=value`` Hydra takes as a new key,
    which nothing would read: both are one error here, with the closest setting as the fix.  Config groups
    (``task=parallax``), ``hydra.*``, deletions (``~key``) and lines Hydra cannot parse are left to Hydra."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType

    try:
        parsed = OverridesParser.create().parse_overrides([str(o) for o in overrides])
    except Exception:  # noqa: BLE001 - Hydra reports its own syntax errors
        return
    known = known_keys(config_name)
    for o in parsed:
        key = o.key_or_group
        if (
            o.type == OverrideType.DEL
            or o.package is not None
            or key.split(".")[0] == "hydra"
            or "/" in key
            or (CONF / key).is_dir()
        ):
            continue
        keys = [key]
        if o.type != OverrideType.CHANGE and not o.is_sweep_override() and isinstance(o.value(), dict):
            keys += [f"{key}.{k}" for k in _keys(o.value())]  # +a.b={c: 1}: a.b and a.b.c
        for k in keys:
            if is_known(k, known):
                continue
            plus = "" if o.type == OverrideType.CHANGE else "+" * (1 + (o.type == OverrideType.FORCE_ADD))
            near = nearest_key(k, known)
            fix = (
                f"did you mean {near}{o.input_line[len(plus) + len(key) :] if k == key else ''}"
                f"{' (without the ' + plus + ')' if plus and k == key else ''}?"
                if near
                else f"`{prog} --cfg job` lists the settings"
            )
            raise ConfigError(f"{o.input_line}: {k} is not a setting; {fix}")
