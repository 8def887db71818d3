"""The fused training step (train.fused=true, the default) against the TorchRL path it replaces."""

import pytest
import torch

from motionparallax import accel
from motionparallax.accel.fused import FusedStep
from motionparallax.apps.train import run_training
from motionparallax.runtime.checkpoint import load_checkpoint

SMALL = [
    "train.progress=false",
    "data.builtin_count=3",
    "data.builtin_size=200",
    "train.log_every=20",
    "train.checkpoint_every=1000",
    "train.atoms_every=1000",
]


def _close(a: dict, b: dict, atol: float) -> None:
    for part in ("coder", "agent"):
        flat_a = {k: v for k, v in _flatten(a[part])}
        flat_b = {k: v for k, v in _flatten(b[part])}
        assert flat_a.keys() == flat_b.keys()
        for k in flat_a:
            if torch.is_tensor(flat_a[k]) and flat_a[k].is_floating_point():
                torch.testing.assert_close(flat_a[k], flat_b[k], atol=atol, rtol=0, msg=f"{part}.{k}")
            else:
                assert torch.equal(torch.as_tensor(flat_a[k]), torch.as_tensor(flat_b[k])), f"{part}.{k}"


def _flatten(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.mark.parametrize("task,envs", [("vergence", 1), ("vergence", 3), ("parallax", 2)])
@pytest.mark.slow
def test_fused_training_equals_the_torchrl_loop(tmp_path, compose, task, envs):
    """Same seed, same config: the fused loop and the TorchRL loop (env.step_and_maybe_reset, the
    ProbabilisticActor, the loss's backward and SGD) take the same actions and end with the same weights,
    to float rounding; their learning curves agree."""
    over = [f"task={task}", f"train.num_envs={envs}", "train.steps=120", "seed=5", *SMALL]
    if task == "parallax":
        over += ["train.steps=60", "task.depth.calibration_sweeps=1", "task.depth.max_epochs=5"]
    runs = {}
    for fused in (True, False):
        runs[fused] = run_training(compose([*over, f"train.fused={str(fused).lower()}"]), tmp_path / str(fused))
    a, b = (load_checkpoint(tmp_path / str(f)) for f in (True, False))
    _close(a, b, atol=2e-5)
    assert [h[0] for h in a["history"]] == [h[0] for h in b["history"]]
    for (_, x), (_, y) in zip(a["history"], b["history"]):
        assert x == pytest.approx(y, abs=1e-4, nan_ok=True)  # the same trials: the same actions were taken
    assert a["run_state"]["td"].keys() <= b["run_state"]["td"].keys()


def test_fused_step_merges_a_partial_reset_as_torchrl_does(build_parts):
    """Eyes whose stimulus ends get a new stimulus' first view, the others their next view — as TorchRL's
    ``maybe_reset`` does — and both paths leave the env, the coder and the agent in the same state."""
    cfg, _, coder, env, agent, _ = build_parts(
        ["train.num_envs=3", "data.builtin_count=3", "data.builtin_size=200"], batch=3, seed=1, agent=True
    )
    td = env.reset()
    agent.scaler.update(td["pooled_activity"])
    env._iteration = torch.tensor([cfg.task.stimulus_period - 1, 0, 3])  # only eye 0 ends its stimulus next
    start = {
        "env": env.get_state(),
        "coder": {k: v.clone() for k, v in coder.state_dict().items()},
        "agent": {k: v.clone() for k, v in agent.loss.state_dict().items()},
        "torch": torch.get_rng_state(),
    }

    step = accel.select_step(cfg, env, agent)  # the native step where it runs, else the fused one
    out_f, obs_f, _ = step.step({"pooled_activity": td["pooled_activity"]})
    after_f = env.get_state(), {k: v.clone() for k, v in agent.loss.state_dict().items()}

    env.set_state(start["env"])
    coder.load_state_dict(start["coder"])
    agent.loss.load_state_dict(start["agent"])
    torch.set_rng_state(start["torch"])
    optim = torch.optim.SGD(agent.loss.parameters(), lr=1.0)
    with torch.no_grad():
        agent.policy(td)
    out_t, td_t = env.step_and_maybe_reset(td)
    total = sum(v for k, v in agent.loss(out_t).items() if k.startswith("loss_"))
    total.backward()
    optim.step()

    assert torch.equal(out_f["action"], out_t["action"])
    assert out_f["next"]["done"].reshape(-1).tolist() == [True, False, False]
    for key in ("pooled_activity", "vergence", "disparity", "iteration", "done"):
        torch.testing.assert_close(obs_f[key], td_t[key], atol=1e-5, rtol=0, msg=key)
    assert obs_f["iteration"].reshape(-1).tolist() == [0, 1, 4]
    env_f, agent_f = after_f
    for k, v in env.get_state().items():
        if torch.is_tensor(v) and k != "rng":
            torch.testing.assert_close(env_f[k], v, msg=k)
    for k, v in agent.loss.state_dict().items():
        torch.testing.assert_close(agent_f[k], v, atol=1e-6, rtol=0, msg=k)


def test_fused_refuses_an_env_without_the_array_step():
    with pytest.raises(TypeError, match="train.fused=false"):
        FusedStep(object(), None)


@pytest.mark.slow
def test_bench_script_runs_and_writes_its_table(tmp_path, subprocess_env):
    """scripts/bench.py end to end on a tiny budget: the real loop per B, the NumPy loop, the JSON."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "bench.json"
    script = Path(__file__).resolve().parent.parent / "scripts" / "bench.py"
    res = subprocess.run(
        [
            sys.executable,
            str(script),
            "--B",
            "1",
            "8",
            "--agent-steps",
            "16",
            "--min-steps",
            "8",
            "--numpy-steps",
            "5",
            "--torchrl-B",
            "1",
            "--out",
            str(out),
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert [r["B"] for r in data["ours"]] == [1, 8]
    assert [r["threads"] for r in data["ours"]] == [data["hardware"]["cpu_count"]] * 2  # --threads auto: every core
    assert all(r["agent_steps_per_s"] > 0 and r["gflops"] > 0 for r in data["ours"])
    assert data["numpy"]["agent_steps_per_s"] > 0 and data["speedup_B1_vs_numpy"] > 0
    assert data["b1_compute_floor_us"] is None or data["b1_compute_floor_us"] > 0
    assert data["b1_compute_floor_threads"] == data["hardware"]["cpu_count"]
    assert [r["fused"] for r in data["ours"]] == [True, True] and data["ours_torchrl_step"][0]["fused"] is False
    assert "| NumPy, 1 agent |" in res.stdout and "`train.fused=false`" in res.stdout


@pytest.mark.slow
def test_bench_script_times_a_sweep_task(tmp_path, subprocess_env):
    """``--task parallax``: the same JSON layout, the parallax loop at each B (no FLOP count: vergence's only)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "bench.json"
    script = Path(__file__).resolve().parent.parent / "scripts" / "bench.py"
    cmd = [sys.executable, str(script), "--task", "parallax", "--B", "2", "--agent-steps", "8", "--min-steps", "4"]
    cmd += ["--numpy-steps", "0", "--torchrl-B", "--out", str(out)]
    res = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["task"] == "parallax" and [(r["B"], r["task"]) for r in data["ours"]] == [(2, "parallax")]
    assert data["ours"][0]["agent_steps_per_s"] > 0 and data["ours"][0]["gflops"] is None
