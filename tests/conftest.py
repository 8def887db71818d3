import os
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import torch
from omegaconf import DictConfig

from motionparallax.runtime.cli import CONF_DIR

ROOT = Path(__file__).resolve().parent.parent
CONF = Path(CONF_DIR)

torch.set_num_threads(1)


@pytest.fixture
def small_images():
    """A few procedural textures, large enough for the default windows and ±26 px of shift."""
    from motionparallax.sources.images import builtin_images

    return builtin_images(count=3, size=200, seed=7)


@pytest.fixture
def compose():
    """compose(overrides) -> DictConfig of conf/config.yaml through Hydra's compose API."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    def _compose(overrides=(), name="config"):
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            return hcompose(config_name=name, overrides=list(overrides))

    return _compose


class Parts(NamedTuple):
    """What an app builds from a config: retina, coder, the task's env and the agent."""

    cfg: DictConfig
    retina: Any
    coder: Any
    env: Any
    agent: Any
    generator: torch.Generator


@pytest.fixture
def build_parts(compose):
    """build_parts(cfg or overrides, batch=, seed=, ...) -> Parts, built as the training builds them.

    The coder (and the agent, with ``agent=True``) draw from one generator (``generator``, else one seeded 0);
    the env is the task's (vergence, parallax or looming), on ``images`` where given, else on the config's data
    (``env=False``: none).
    """
    from motionparallax.envs.parallax import SWEEP_TASKS
    from motionparallax.envs.vergence import feature_count
    from motionparallax.runtime.factory import (
        build_agent,
        build_coder,
        build_parallax_env,
        build_retina,
        build_vergence_env,
    )

    def _build(
        cfg: DictConfig | Sequence[str] = (),
        *,
        batch: int = 1,
        seed: int = 0,
        images=None,
        generator: torch.Generator | None = None,
        env: bool = True,
        agent: bool = False,
    ) -> Parts:
        if not isinstance(cfg, DictConfig):
            cfg = compose(list(cfg))
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        retina = build_retina(cfg.coder)
        coder = build_coder(cfg.coder, retina, gen)
        the_env = None
        if env:
            build = build_parallax_env if cfg.task.name in SWEEP_TASKS else build_vergence_env
            the_env = build(cfg, retina, coder, batch=batch, seed=seed, images=images)
        n_features = feature_count(coder, cfg.task.combine)
        the_agent = build_agent(cfg.agent, n_features, "cpu", gen, backend=cfg.coder.backend) if agent else None
        return Parts(cfg, retina, coder, the_env, the_agent, gen)

    return _build


@pytest.fixture
def subprocess_env():
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    return env


def default_signals() -> None:
    """``preexec_fn`` of an app started to receive signals: SIGINT back to its default. A shell's background job
    (``cmd &``, CI runners, nohup) starts its children with SIGINT ignored, and Python keeps an inherited
    SIG_IGN, so a test's SIGINT would never reach the app."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
