import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from motionparallax.apps.evaluate import run_evaluation
from motionparallax.apps.train import run_training
from motionparallax.depth.disparity import VergenceAgent
from motionparallax.runtime.checkpoint import CheckpointError, load_checkpoint
from motionparallax.runtime.schema import ConfigError


def test_config_composes_with_groups(compose):
    cfg = compose(["seed=3", "train.num_envs=4", "coder.k=5", "agent.actions=[-1,0,1]"])
    assert cfg.task.name == "vergence" and cfg.data.source == "shift"
    assert cfg.coder.n_atoms == 288 and cfg.coder.k == 5 and cfg.seed == 3
    assert cfg.coder.scales.coarse.window == 128 and cfg.coder.scales.fine.stride == 4
    assert list(cfg.agent.actions) == [-1, 0, 1]
    assert cfg.agent.alpha == 0.1 and cfg.agent.beta == 0.01 and cfg.agent.xi == 0.01
    ev = compose(["checkpoint=x.pt", "data.images=/tmp"], name="evaluate")
    assert ev.trials == 100 and ev.data.images == "/tmp"


def test_unknown_key_is_rejected(compose):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="agent.alfa"):
        compose(["agent.alfa=0.2"])


def _train(tmp_path, compose, *over):
    cfg = compose(
        [
            "train.steps=40",
            "train.log_every=10",
            "train.checkpoint_every=20",
            "train.atoms_every=20",
            "train.progress=false",
            "data.builtin_count=3",
            "data.builtin_size=200",
            *over,
        ]
    )
    return cfg, run_training(cfg, tmp_path)


def test_training_is_reproducible_and_checkpoint_loads_safely(tmp_path, compose):
    cfg, s1 = _train(tmp_path / "a", compose, "seed=4")
    _, s2 = _train(tmp_path / "b", compose, "seed=4")
    a = load_checkpoint(tmp_path / "a")
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert a["step"] == 40 and (tmp_path / "a" / "checkpoints" / "step_00000020.pt").exists()
    for k in a["coder"]:
        torch.testing.assert_close(a["coder"][k], b["coder"][k], rtol=0, atol=0)
    for k, v in a["agent"]["loss"].items():
        torch.testing.assert_close(v, b["agent"]["loss"][k], rtol=0, atol=0)
    assert a["history"] == b["history"]
    _, s3 = _train(tmp_path / "c", compose, "seed=5")
    c = load_checkpoint(tmp_path / "c")
    assert not torch.equal(a["coder"]["coders.fine.dictionary"], c["coder"]["coders.fine.dictionary"])


def test_not_a_checkpoint_fails_clearly(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a motionparallax checkpoint"):
        load_checkpoint(bad)
    torch.save({"weights": torch.zeros(2)}, bad)
    with pytest.raises(CheckpointError, match="marker"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing")


@pytest.mark.slow
def test_cli_train_then_evaluate(tmp_path, subprocess_env):
    run = tmp_path / "run"
    exe = shutil.which("mp-train") or None
    cmd = [exe] if exe else [sys.executable, "-m", "motionparallax.apps.train"]
    subprocess.run(
        cmd
        + [
            "train.steps=30",
            "train.log_every=10",
            "train.progress=false",
            "data.builtin_count=3",
            "data.builtin_size=200",
            f"hydra.run.dir={run}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=300,
    )
    assert (run / "checkpoints" / "last.pt").is_file()
    events = list((run / "tb").glob("events.out.tfevents.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    for t in (
        "train/ame_px",
        "train/reward",
        "train/reconstruction_error_coarse",
        "train/policy_entropy",
        "time/steps_per_second",
    ):
        assert t in tags
    ev = tmp_path / "ev"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            f"checkpoint={run}",
            "trials=21",
            "tracking.steps_per_disparity=12",
            f"hydra.run.dir={ev}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=300,
    )
    m = json.loads((ev / "metrics.json").read_text())
    assert m["n_trials"] == 21 and 0 <= m["ame_px"] < 30
    assert len(m["mae_per_disparity_px"]) == 21
    assert (ev / "ame_curve.png").is_file() and (ev / "tracking.png").is_file()


def test_evaluation_on_user_folder_and_inference(tmp_path, compose, small_images):
    _train(tmp_path / "run", compose)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, im in enumerate(small_images):
        cv2.imwrite(str(folder / f"{i}.png"), (im * 255).astype(np.uint8))
    from omegaconf import OmegaConf

    ev = OmegaConf.create(
        {
            "checkpoint": str(tmp_path / "run"),
            "trials": 21,
            "seed": 0,
            "device": "cpu",
            "threads": 1,
            "data": {"images": str(folder), "random_center": False, "max_disparity": None},
            "tracking": {"steps_per_disparity": 11, "settle_after": 10, "disparities": [0, 3]},
        }
    )
    m = run_evaluation(ev, tmp_path / "ev")
    assert m["images"] == str(folder) and m["n_trials"] == 21
    assert m["readout"] == "mean"  # task=vergence: the eye makes the policy's expected move
    ev.readout = "mode"  # the thesis' most probable action, same trials: whole action moves from a vergence of 0
    mode = run_evaluation(ev, tmp_path / "ev_mode")
    assert mode["readout"] == "mode" and mode["abs_error_px"] != m["abs_error_px"]
    on_grid = [abs(4 * v - round(4 * v)) < 1e-4 for v in mode["tracking"]["vergence"]]
    assert all(on_grid)  # sums of the action set's moves, multiples of 0.25 px (the clip at ±16 too)
    assert not all(abs(4 * v - round(4 * v)) < 1e-4 for v in m["tracking"]["vergence"])  # expected moves: between
    ev.readout = "median"
    with pytest.raises(ConfigError, match="readout=median: choose one of mode, mean"):
        run_evaluation(ev, tmp_path / "ev_bad")
    ev.readout = None  # a fresh built-in set of another size than training's (runs trained on different counts)
    ev.data = {"images": None, "builtin_seed": 1, "builtin_count": 2}
    two = run_evaluation(ev, tmp_path / "ev_fresh2")
    ev.data.builtin_count = None  # training's count (3)
    three = run_evaluation(ev, tmp_path / "ev_fresh3")
    assert two["images"] == "built-in: 2 textures, seed 1" and three["images"] == "built-in: 3 textures, seed 1"
    assert two["abs_error_px"] != three["abs_error_px"]  # the same seed's trials over another set of images

    agent = VergenceAgent.from_checkpoint(tmp_path / "run")
    img = (small_images[0] * 255).astype(np.uint8)
    res = agent.converge(img, np.roll(img, -3, axis=1), steps=5)
    assert len(res.trace) == 6 and res.trace[0] == 0 and abs(res.vergence) <= 16
    rgb = np.repeat(img[..., None], 3, -1)
    assert agent.converge(rgb, rgb, steps=2).vergence == agent.converge(img, img, steps=2).vergence
    with pytest.raises(ValueError, match="same size"):
        agent.converge(img, img[:, :-1])
    with pytest.raises(ValueError, match="does not fit"):
        agent.converge(img, img, center=(10, 10))


@pytest.mark.slow
def test_multirun_sweep_over_seeds(tmp_path, subprocess_env):
    sweep = tmp_path / "sweep"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "-m",
            "seed=0,1",
            "train.steps=12",
            "train.log_every=6",
            "train.progress=false",
            "data.builtin_count=2",
            "data.builtin_size=200",
            f"hydra.sweep.dir={sweep}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=300,
    )
    # the jobs' directories are named by their overrides (but train.progress), so TensorBoard shows them side by side
    rest = "data.builtin_count=2,data.builtin_size=200,{},train.log_every=6,train.steps=12"
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir() and p.name[0] != ".") == [
        "0_" + rest.format("seed=0"),
        "1_" + rest.format("seed=1"),
    ]
    a = load_checkpoint(sweep / ("0_" + rest.format("seed=0")))
    b = load_checkpoint(sweep / ("1_" + rest.format("seed=1")))
    assert a["step"] == b["step"] == 12
    assert "seed: 0" in a["config"] and "seed: 1" in b["config"]


@pytest.mark.parametrize(
    "over, match",
    [
        (["coder.k=ten"], r"coder.k='ten': expected a whole number"),
        (["coder.k=400"], r"coder.k=400 picks more atoms than the dictionary has \(coder.n_atoms=288\)"),
        (["agent.alpha=-0.1"], r"agent.alpha=-0.1: must be > 0"),
        (["agent.feature_scaling=zscore"], r"agent.feature_scaling='zscore': expected one of standardize"),
        (["train.num_envs=0"], r"train.num_envs=0: must be ≥ 1"),
        (["train.progress=maybe"], r"train.progress='maybe': expected true or false"),
        (["train.objective=best"], r"train.objective='best': expected one of final, mean, tail"),
        (["train.objective_tail=0"], r"train.objective_tail=0: must be in \(0, 1\]"),
        (["agent.actions=[-1,x,1]"], r"agent.actions=.*expected a list of finite numbers"),
        (["task=parallax", "task.object_size=[1.0]"], r"task.object_size=.*must be \[width, height\]"),
        (["data.max_disparity=null"], r"data.max_disparity is missing or null"),
    ],
)
def test_bad_config_is_one_clear_error_before_any_work(tmp_path, compose, over, match):
    from motionparallax.runtime.factory import ConfigError

    with pytest.raises(ConfigError, match=match):
        run_training(compose(over), tmp_path)
    assert not (tmp_path / "checkpoints").exists()  # refused before anything was written


@pytest.mark.slow
def test_cli_bad_config_prints_one_line(tmp_path, subprocess_env):
    res = subprocess.run(
        [sys.executable, "-m", "motionparallax.apps.train", "coder.k=ten", f"hydra.run.dir={tmp_path}"],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == "error: coder.k='ten': expected a whole number"
