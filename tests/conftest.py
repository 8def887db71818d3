import os
from pathlib import Path

from motionparallax.runtime.cli import CONF_DIR

import pytest
import torch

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


@pytest.fixture
def subprocess_env():
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    return env
