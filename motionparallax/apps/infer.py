"""Inference app: ``python -m motionparallax.apps.infer checkpoint=PATH frames=GLOB`` prints the depth as JSON.

``frames`` is a glob (quote it in the shell) of the ``K`` frames of one sweep, sorted by file name; the
camera must be the one the checkpoint was trained with (``task.camera``, ``task.baseline``).
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m motionparallax.apps.infer`: imported and run by launch, signals guarded
    from motionparallax.apps.launch import run_module

    run_module("infer")

import glob
import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from motionparallax.depth.estimator import DepthEstimator
from motionparallax.runtime.checkpoint import resolve_checkpoint_path
from motionparallax.runtime.cli import CONF_DIR, run_app
from motionparallax.runtime.schema import check_overrides
from motionparallax.sources.images import ImageError, read_image


def run_inference(cfg: DictConfig) -> dict:
    paths = sorted(glob.glob(str(Path(str(cfg.frames)).expanduser())))
    if not paths:
        raise ImageError(f"frames={cfg.frames}: no file matches; give a glob of the sweep's frames, e.g. 'sweep/*.png'")
    est = DepthEstimator.from_checkpoint(cfg.checkpoint, device=cfg.device)
    res = est.estimate_detail([read_image(p) for p in paths], center=None if cfg.center is None else list(cfg.center))
    return {
        "depth_m": res.depth_m,
        "shift_px": res.shift_px,
        "pair_shifts_px": res.pair_shifts_px,
        "frames": paths,
        "checkpoint": str(resolve_checkpoint_path(cfg.checkpoint)),  # the file read
    }


@hydra.main(config_path=CONF_DIR, config_name="infer", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_app(check_overrides, list(HydraConfig.get().overrides.task), "infer", "mp-infer")
    out = run_app(run_inference, cfg)
    print(json.dumps(out, indent=2))
