"""The stop chosen on validation (train.select): which checkpoint of a sweep run becomes its model."""

import json

import numpy as np
import pytest
import torch

from motionparallax import DepthEstimator
from motionparallax.apps.train import run_training
from motionparallax.runtime.checkpoint import load_checkpoint, resolve_checkpoint_path
from motionparallax.runtime.factory import ConfigError, build_sweep_source, check_common, load_trained
from motionparallax.runtime.selection import validation_config, validation_fixation

TINY = [
    "task=looming",
    "train.log_every=20",
    "train.checkpoint_every=40",
    "train.progress=false",
    "train.select.after=40",
    "train.select.sweeps=1",
    "train.select.builtin_count=3",
    "task.depth.calibration_sweeps=2",
    "data.builtin_count=3",
    "data.builtin_size=200",
]


@pytest.fixture(scope="module")
def selected_run(tmp_path_factory):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from motionparallax.runtime.cli import CONF_DIR

    out = tmp_path_factory.mktemp("select")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = hcompose("config", [*TINY, "train.steps=120"])
    return out, run_training(cfg, out), cfg


def test_the_checkpoint_that_fixates_the_validation_set_best_becomes_the_runs_model(selected_run):
    run, summary, cfg = selected_run
    sel = summary["selection"]
    steps = [s for s, _ in sel["curve"]]
    assert steps == [40, 80, 120] and sel["validation"] == "built-in: 3 textures, seed 1"
    ames = [a for _, a in sel["curve"]]
    assert sel["ame_px"] == min(ames) and sel["step"] == max(s for s, a in sel["curve"] if a == min(ames))
    assert resolve_checkpoint_path(run).name == "best.pt" and summary["checkpoint"].endswith("best.pt")
    best, last = load_checkpoint(run), load_checkpoint(run / "checkpoints" / "last.pt")
    assert best["selection"] == sel and last["step"] == 120 and "selection" not in last
    # each value of the curve is what that checkpoint fixates: read again here, from the files, with the run's seed
    vcfg = validation_config(cfg)
    source = build_sweep_source(vcfg)
    seed = [int(np.random.SeedSequence(0).generate_state(3)[2]), 1]
    for step, ame in sel["curve"]:
        ck = load_checkpoint(run / "checkpoints" / f"step_{step:08d}.pt")
        _, retina, coder, agent = load_trained(ck)
        assert validation_fixation(vcfg, retina, coder, agent, source, seed) == pytest.approx(ame, abs=1e-6)
    chosen = load_checkpoint(run / "checkpoints" / f"step_{sel['step']:08d}.pt")
    for k, v in chosen["agent"]["loss"].items():  # best.pt holds the chosen state ...
        assert torch.equal(best["agent"]["loss"][k], v), k
    if sel["step"] != 120:  # ... with a depth head calibrated on it, not the end's
        assert "selected_depth_fit" in summary
        assert not torch.equal(best["depth_data"], last["depth_data"])
    est = DepthEstimator.from_checkpoint(run)  # inference reads the chosen stop
    assert est.geometry.forward
    on_disk = json.loads((run / "train_summary.json").read_text())
    assert on_disk["selection"]["step"] == sel["step"]


def test_a_run_extended_later_selects_as_one_that_never_stopped(selected_run, tmp_path, compose):
    """80 steps, then train.resume=auto to 120 in the same directory: the same candidates, the same curve, the same
    best.pt as the 120 straight steps (the end of the first part is kept as a step checkpoint)."""
    run, summary, _ = selected_run
    run_training(compose([*TINY, "train.steps=80"]), tmp_path)
    assert (tmp_path / "checkpoints" / "step_00000080.pt").is_file()
    again = run_training(compose([*TINY, "train.steps=120", "train.resume=auto"]), tmp_path)
    assert again["selection"] == summary["selection"]
    a, b = load_checkpoint(run), load_checkpoint(tmp_path)
    for k in a["depth_head"]:
        assert torch.equal(a["depth_head"][k], b["depth_head"][k]), k
    # train.resume=<run dir> continues from the end (last.pt), not from the chosen stop
    from motionparallax.apps.train import load_resume

    ck, path = load_resume(compose([*TINY, "train.steps=160", f"train.resume={tmp_path}"]), tmp_path / "x", "cpu")
    assert path.name == "last.pt" and ck["step"] == 120
    # the same run continued with the choice turned off: its old best.pt goes, the directory is its end again
    run_training(compose([*TINY, "train.steps=160", "train.resume=auto", "train.select.after=null"]), tmp_path)
    assert not (tmp_path / "checkpoints" / "best.pt").exists()
    assert resolve_checkpoint_path(tmp_path).name == "last.pt" and load_checkpoint(tmp_path)["step"] == 160


def test_selection_settings_that_cannot_work_are_refused_before_training(compose, tmp_path):
    with pytest.raises(ConfigError, match="train.select.after=30000: the validation sweeps need data=shift"):
        check_common(compose(["task=parallax", "data=recorded", "data.path=x", "train.select.after=30000"]))
    with pytest.raises(ConfigError, match="train.select.images=.*no such folder"):
        check_common(compose(["task=looming", f"train.select.images={tmp_path / 'none'}"]))
    with pytest.raises(ConfigError, match="train.select.sweeps"):
        check_common(compose(["task=looming", "train.select.sweeps=0"]))
    assert compose(["task=looming"]).train.select.after == 30000
    assert compose(["task=parallax"]).train.select.after is None
