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
    assert steps == [40, 80, 120] and sel["validation"] == "built-in: 3 textures, seed 2"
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
    if sel["step"] != 120:  # ... with a depth head calibrated on it (both branches: the test below)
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
    # ... but on a changed body from its model, the state that was evaluated before the change
    moved = compose([*TINY, "train.steps=160", f"train.resume={tmp_path}", "perturb=focal", "perturb.value=0.8"])
    assert load_resume(moved, tmp_path / "y", "cpu")[1].name == "best.pt"
    # the same run continued with the choice turned off: its old best.pt goes, the directory is its end again
    run_training(compose([*TINY, "train.steps=160", "train.resume=auto", "train.select.after=null"]), tmp_path)
    assert not (tmp_path / "checkpoints" / "best.pt").exists()
    assert resolve_checkpoint_path(tmp_path).name == "last.pt" and load_checkpoint(tmp_path)["step"] == 160


@pytest.mark.parametrize("fixations, chosen", [([0.1, 0.9], 40), ([np.nan, 0.3], 80), ([0.3, 0.3], 80)])
def test_either_an_earlier_step_or_the_end_becomes_best_pt(compose, tmp_path, monkeypatch, fixations, chosen):
    """The candidates, step 40 and the end (80), read the fixations given: the least wins, a tie goes to the later
    step, NaN never wins. An earlier step: its state with the run's config and a depth head of its own, whose fit the
    summary reports (the end's beside it). The end: last.pt's state and head, with the record."""
    import motionparallax.runtime.selection as selection

    values = iter(fixations)
    monkeypatch.setattr(selection, "validation_fixation", lambda *a, **k: float(next(values)))
    summary = run_training(compose([*TINY, "train.steps=80"]), tmp_path)
    best, last = load_checkpoint(tmp_path), load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert summary["selection"]["step"] == best["selection"]["step"] == chosen
    assert best["config"] == last["config"]  # the run's config, whichever state won
    same = chosen == 80
    state = load_checkpoint(tmp_path / "checkpoints" / f"step_{chosen:08d}.pt")
    for k, v in state["agent"]["loss"].items():
        assert torch.equal(best["agent"]["loss"][k], v), k
    assert all(torch.equal(best["depth_head"][k], v) for k, v in last["depth_head"].items()) == same
    assert ("end_depth_fit" in summary) == (not same)
    if not same:  # the summary's depth_fit is the model's: its calibration, not the end's
        assert summary["depth_fit"] != summary["end_depth_fit"]


def test_only_this_runs_checkpoints_of_this_body_compete(selected_run, compose):
    from motionparallax.runtime.selection import of_this_run

    run, _, cfg = selected_run
    ck = load_checkpoint(run / "checkpoints" / "step_00000080.pt")
    history = load_checkpoint(run / "checkpoints" / "last.pt")["history"]
    assert of_this_run(ck, cfg, history)
    assert not of_this_run(ck, compose([*TINY, "train.steps=120", "perturb=focal", "perturb.value=0.8"]), history)
    assert not of_this_run(ck, cfg, [[20, 9.9], *history[1:]])  # another run's file left in the directory
    assert not of_this_run(ck, compose([*TINY, "train.steps=120", "seed=5"]), history)


def test_a_run_from_before_train_select_loads_checks_and_continues_as_it_did(compose):
    """A checkpoint's config from before session 21 has no train.select (nor task.select_after): it gets the section
    with the choice off, so it checks, resumes and continues (self-calibration continues such cues) as before."""
    from omegaconf import OmegaConf

    from motionparallax.runtime.checkpoint import upgrade_config
    from motionparallax.runtime.resume import config_differences
    from motionparallax.runtime.selection import selects

    old = OmegaConf.to_container(compose(["task=looming"]), resolve=True)
    del old["train"]["select"], old["task"]["select_after"]
    cfg = upgrade_config(OmegaConf.create(old))
    check_common(cfg)
    assert not selects(cfg) and cfg.train.select.builtin_seed == 2
    assert config_differences(cfg, compose(["task=looming"])) == []  # resumes under today's config


def test_selection_settings_that_cannot_work_are_refused_before_training(compose, tmp_path):
    with pytest.raises(ConfigError, match="train.select.after=30000: the validation sweeps need data=shift"):
        check_common(compose(["task=parallax", "data=recorded", "data.path=x", "train.select.after=30000"]))
    with pytest.raises(ConfigError, match="train.select.images=.*no such folder"):
        check_common(compose(["task=looming", f"train.select.images={tmp_path / 'none'}"]))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"^train.select.images=\S+empty: no "):
        check_common(compose(["task=looming", f"train.select.images={tmp_path / 'empty'}"]))
    with pytest.raises(ConfigError, match="train.select.builtin_seed=20150101 is the built-in set training uses"):
        check_common(compose(["task=looming", "train.select.builtin_seed=20150101"]))
    with pytest.raises(ConfigError, match="train.select.sweeps"):
        check_common(compose(["task=looming", "train.select.sweeps=0"]))
    assert compose(["task=looming"]).train.select.after == 30000
    assert compose(["task=parallax"]).train.select.after is None
