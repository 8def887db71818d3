"""Interruption and numerical faults: nothing lost, one clear message."""

import json
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import default_signals
from omegaconf import OmegaConf

from motionparallax.accel import operators as native_step
from motionparallax.apps.train import run_training
from motionparallax.envs.vergence import VergenceEnv
from motionparallax.runtime.checkpoint import load_checkpoint
from motionparallax.runtime.guard import NumericalFault

SMALL = ["train.progress=false", "data.builtin_count=3", "data.builtin_size=200", "train.num_envs=1"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.slow
def test_signal_finishes_the_step_writes_a_checkpoint_and_exits_cleanly(tmp_path, subprocess_env, sig):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "train.steps=1000000",
            "train.log_every=20",
            *SMALL,
            f"hydra.run.dir={run}",
        ],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    deadline = time.time() + 120
    while not list((run / "tb").glob("events.*")) and time.time() < deadline:  # training has started
        time.sleep(0.2)
    time.sleep(1.5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    ck = load_checkpoint(run)
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["interrupted"] == sig.name and 0 < ck["step"] == summary["steps"] < 1000000


EXPLODE = ["agent.alpha=1e30", "agent.beta=1e30", "agent.anneal_steps=null"]  # step sizes far too large


def test_exploding_weights_stop_with_the_step_and_quantity(tmp_path, compose):
    cfg = compose(["train.steps=20", *EXPLODE, *SMALL])
    with pytest.raises(NumericalFault, match=r"step 3: the agent's actor.weight became NaN or inf.*no checkpoint"):
        run_training(cfg, tmp_path)


@pytest.mark.parametrize("path", ["native", "fused", "torchrl"])
def test_fault_mid_run_keeps_the_last_good_checkpoint(tmp_path, compose, monkeypatch, path):
    """A NaN reward at step 12 stops the run with the last good checkpoint named and intact, whichever step
    ran: the native operator, the fused step on the Python modules, or TorchRL's."""
    calls = {"n": 0}

    def poison(reward):
        calls["n"] += 1
        return torch.full_like(reward, float("nan")) if calls["n"] == 12 else reward

    if path == "native":
        real_native = native_step.pair_step

        def poisoned_native(*args):
            out = real_native(*args)
            out[3] = poison(out[3])  # the reward
            return out

        monkeypatch.setattr(native_step, "pair_step", poisoned_native)
    else:  # a subclass or patch of step_arrays takes the Python step (the native one would not call it)
        real_step = VergenceEnv.step_arrays

        def poisoned(self, action):
            out = real_step(self, action)
            out["reward"] = poison(out["reward"])
            return out

        monkeypatch.setattr(VergenceEnv, "step_arrays", poisoned)
    fused = "false" if path == "torchrl" else "true"
    cfg = compose(["train.steps=30", "train.checkpoint_every=5", "train.log_every=5", f"train.fused={fused}", *SMALL])
    with pytest.raises(NumericalFault, match=r"step 12: the reward became NaN or inf.*last\.pt") as e:
        run_training(cfg, tmp_path)
    assert calls["n"] == 12  # the poisoned step is the one that ran
    assert str(tmp_path / "checkpoints" / "last.pt") in str(e.value)
    ck = load_checkpoint(tmp_path)
    assert ck["step"] == 10  # the last good state, intact


@pytest.mark.slow
def test_cli_reports_a_numerical_fault(tmp_path, subprocess_env):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "train.steps=20",
            *EXPLODE,
            *SMALL,
            f"hydra.run.dir={tmp_path}",
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 3 and "error: step 3: the agent's actor.weight became NaN or inf" in res.stderr


def _same_state(a: dict, b: dict) -> None:
    for k in a["coder"]:
        assert torch.equal(a["coder"][k], b["coder"][k]), k
    for k in a["agent"]["loss"]:
        assert torch.equal(a["agent"]["loss"][k], b["agent"]["loss"][k]), k
    assert str(a["history"]) == str(b["history"])  # NaN-safe: the AME is NaN before the first trial


@pytest.mark.parametrize("task", ["vergence", "parallax"])
@pytest.mark.slow
def test_resume_is_bit_exact(tmp_path, compose, task):
    base = [
        f"task={task}",
        "train.steps=40",
        "train.log_every=7",
        "train.checkpoint_every=10",
        "train.num_envs=2",
        "task.depth.calibration_sweeps=1" if task == "parallax" else "seed=3",
        *SMALL[:3],
    ]
    run_training(compose(base), tmp_path / "full")
    run_training(
        compose([*base, f"train.resume={tmp_path / 'full' / 'checkpoints' / 'step_00000020.pt'}"]), tmp_path / "resumed"
    )
    a, b = load_checkpoint(tmp_path / "full"), load_checkpoint(tmp_path / "resumed")
    _same_state(a, b)
    if task == "parallax":
        for k in a["depth_head"]:
            assert torch.equal(a["depth_head"][k], b["depth_head"][k])


def test_resume_refuses_another_config(tmp_path, compose):
    from motionparallax.runtime.factory import ConfigError

    run_training(compose(["train.steps=10", "train.checkpoint_every=5", *SMALL]), tmp_path / "a")
    with pytest.raises(ConfigError, match=r"another config.*coder.k: 10 → 5"):
        run_training(compose(["train.steps=20", "coder.k=5", f"train.resume={tmp_path / 'a'}", *SMALL]), tmp_path / "b")


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run(tmp_path, subprocess_env):
    import random

    args = ["train.steps=1500", "train.log_every=25", "train.checkpoint_every=20", "seed=7", *SMALL]
    train = [sys.executable, "-m", "motionparallax.apps.train"]
    subprocess.run(
        [*train, *args, f"hydra.run.dir={tmp_path / 'full'}"],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=600,
    )
    rng = random.Random(0)
    latest, kills = None, 0
    for attempt in range(8):
        run = tmp_path / f"part{attempt}"
        resume = [f"train.resume={latest}"] if latest else []
        proc = subprocess.Popen(
            [*train, *args, *resume, f"hydra.run.dir={run}"],
            env=subprocess_env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=default_signals,
        )
        if kills < 3:
            # Once this run has written a checkpoint of its own, SIGKILL it at a random moment soon after
            # (mid-step, mid-write or between): no handler runs.
            deadline = time.time() + 120
            while not (run / "checkpoints" / "last.pt").exists() and proc.poll() is None and time.time() < deadline:
                time.sleep(0.05)
            time.sleep(rng.uniform(0.0, 0.6))
            proc.kill()
            kills += proc.wait() == -signal.SIGKILL
        else:
            assert proc.wait(timeout=600) == 0
        if (run / "checkpoints" / "last.pt").exists():
            load_checkpoint(run)  # every checkpoint left behind loads
            latest = run
        if proc.returncode == 0:
            break
    assert kills == 3
    _same_state(load_checkpoint(tmp_path / "full"), load_checkpoint(latest))
    assert load_checkpoint(latest)["step"] == 1500


def test_a_checkpoint_from_before_agent_readout_loads_as_it_did_and_resumes_under_todays_config(tmp_path, compose):
    """A run written before ``agent.readout`` and ``task.readout`` existed (its config lacks both) evaluates with the
    most probable action, as it did, and resumes under today's config (vergence now defaults to the expected
    move), which the resumed run then carries."""
    from motionparallax.runtime.checkpoint import checkpoint_config
    from motionparallax.runtime.factory import load_trained

    run_training(compose(["train.steps=10", "train.checkpoint_every=5", *SMALL]), tmp_path / "a")
    ck = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=True)
    old = OmegaConf.create(ck["config"])
    assert old.agent.readout == "mean"
    del old.agent["readout"]
    del old.task["readout"]
    ck["config"] = OmegaConf.to_container(old)
    torch.save(ck, tmp_path / "old.pt")
    loaded = load_checkpoint(tmp_path / "old.pt")
    assert checkpoint_config(loaded).agent.readout == "mode"
    assert load_trained(loaded)[3].readout == "mode"
    run_training(compose(["train.steps=20", f"train.resume={tmp_path / 'old.pt'}", *SMALL]), tmp_path / "b")
    assert load_checkpoint(tmp_path / "b").get("step") == 20
    assert load_trained(load_checkpoint(tmp_path / "b"))[3].readout == "mean"  # today's config: the resumed run's


def test_a_sweep_checkpoint_from_before_depth_refine_reads_where_the_eye_stopped(compose):
    """A parallax run's config from before ``task.depth.refine`` gets ``none`` (its head was fitted on unrefined
    readings); a vergence config, which has no ``task.depth``, gains nothing."""
    from motionparallax.depth.calibration import sweep_settings
    from motionparallax.runtime.checkpoint import upgrade_config
    from motionparallax.runtime.factory import build_geometry

    cfg = OmegaConf.create(OmegaConf.to_container(compose(["task=parallax"]), resolve=True))  # as a checkpoint holds it
    assert cfg.task.depth.refine == "joint"
    del cfg.task.depth["refine"]
    old = upgrade_config(cfg)
    assert old.task.depth.refine == "none"
    assert sweep_settings(old, build_geometry(old.task))["refine"] == "none"
    # and it resumes under today's config: how the head reads and keeps is not what the run learns
    from motionparallax.runtime.resume import config_differences

    del old.task.depth["map_threshold"]
    old.task.depth.confidence_threshold = 0.15
    assert config_differences(upgrade_config(old), compose(["task=parallax"])) == []
    vergence = upgrade_config(OmegaConf.create(OmegaConf.to_container(compose([]), resolve=True)))
    assert "depth" not in vergence.task and vergence.agent.readout == "mean"


def test_a_vergence_run_from_before_the_subpixel_phase_resumes_without_it(compose):
    """Session 23 gave the vergence tasks ``task.subpixel_phase`` (false). A vergence config written before lacks it:
    it gets false and resumes under today's config; a parallax config, which has no such key, gains nothing."""
    from motionparallax.runtime.checkpoint import upgrade_config
    from motionparallax.runtime.resume import config_differences

    for task in ("vergence", "vergence_thesis"):
        old = OmegaConf.create(OmegaConf.to_container(compose([f"task={task}"]), resolve=True))
        del old.task["subpixel_phase"]
        assert upgrade_config(old).task.subpixel_phase is False
        assert config_differences(upgrade_config(old), compose([f"task={task}"])) == []
        fresh = OmegaConf.create(OmegaConf.to_container(compose([f"task={task}"]), resolve=True))
        del fresh.task["subpixel_phase"]
        assert config_differences(upgrade_config(fresh), compose([f"task={task}", "task.subpixel_phase=true"])) == [
            "task.subpixel_phase: False → True"
        ]
    parallax = upgrade_config(OmegaConf.create(OmegaConf.to_container(compose(["task=parallax"]), resolve=True)))
    assert "subpixel_phase" not in parallax.task
    # and a task that crops its windows otherwise refuses the key in one line
    from motionparallax.runtime.schema import ConfigError, validate_config

    with pytest.raises(ConfigError, match="task.subpixel_phase is the vergence tasks'"):
        validate_config(compose(["task=parallax", "+task.subpixel_phase=true"]))


def test_a_looming_run_from_before_its_texture_defaults_resumes_with_them_given(compose):
    """Session 15 gave task=looming task.builtin_count and task.feature_transform (128, sqrt). A run written before
    lacks both keys and holds 32 and none where they lead (data.builtin_count, agent.feature_transform): it resumes
    when those are given back, and today's defaults are named as the differences."""
    from motionparallax.runtime.resume import config_differences

    old = OmegaConf.create(OmegaConf.to_container(compose(["task=looming"]), resolve=True))
    del old.task["builtin_count"], old.task["feature_transform"]
    old.data.builtin_count, old.agent.feature_transform = 32, "none"
    assert (
        config_differences(old, compose(["task=looming", "task.builtin_count=32", "task.feature_transform=none"])) == []
    )
    diffs = config_differences(old, compose(["task=looming"]))
    assert diffs == ["agent.feature_transform: 'none' → 'sqrt'", "data.builtin_count: 32 → 128"]
