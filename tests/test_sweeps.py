"""Sweeps beyond one process: the joblib launcher (parallel jobs on this machine), the SLURM and Ray
launcher configs, the Optuna sweeper config, and what the app returns to a sweeper."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from motionparallax.runtime.cli import CONF_DIR

CONF = Path(CONF_DIR)

TINY = ["train.progress=false", "train.threads=1", "data.builtin_count=2", "data.builtin_size=200"]
TRAIN = [sys.executable, "-m", "motionparallax.apps.train", "-m"]
SEARCHED = {"agent.alpha", "agent.beta", "agent.xi", "agent.feature_gain", "agent.feature_scaling"}


def _plugin(module: str, dist: str, extra: str):
    """Skip unless the Hydra plugin is installed."""
    present = importlib.util.find_spec(module) is not None
    return pytest.mark.skipif(not present, reason=f"{dist} is not installed (pip install -e '.[{extra}]')")


needs_joblib = _plugin("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher", "sweep")
needs_submitit = _plugin("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "cluster")
needs_optuna = _plugin("hydra_plugins.hydra_optuna_sweeper", "hydra-optuna-sweeper", "sweep")
needs_ray = _plugin("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher", "ray")


def _hydra_compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def _job(sweep, i) -> Path:
    """Job ``i``'s directory: ``{num}_{its overrides}`` (``hydra.sweep.subdir``), so TensorBoard names the runs."""
    (d,) = sweep.glob(f"{i}_*")
    return d


def _summaries(sweep, n):
    return [json.loads((_job(sweep, i) / "train_summary.json").read_text()) for i in range(n)]


@needs_joblib
@pytest.mark.slow
def test_joblib_launcher_runs_the_jobs_in_parallel(tmp_path, subprocess_env):
    sweep = tmp_path / "sweep"
    proc = subprocess.Popen(
        TRAIN
        + [
            "seed=0,1",
            "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2",
            "train.steps=1500",
            "train.log_every=50",
            "train.num_envs=2",
            *TINY,
            f"hydra.sweep.dir={sweep}",
        ],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    s = _summaries(sweep, 2)
    assert [x["steps"] for x in s] == [1500, 1500]  # long enough that the jobs overlap however fast a step is
    assert [OmegaConf.load(_job(sweep, i) / ".hydra" / "config.yaml").seed for i in (0, 1)] == [0, 1]
    pids = {x["pid"] for x in s}
    assert len(pids) == 2 and proc.pid not in pids  # two worker processes, neither of them the launcher
    # at the same time: each job started before the other one finished
    assert max(x["started_at"] for x in s) < min(x["finished_at"] for x in s), s


@pytest.mark.slow
def test_a_diverging_job_does_not_end_the_sweep(tmp_path, subprocess_env):
    sweep = tmp_path / "sweep"
    res = subprocess.run(
        TRAIN
        + [
            "agent.alpha=1e30,0.1",
            "agent.anneal_steps=null",
            "train.steps=20",
            "train.num_envs=1",
            *TINY,
            f"hydra.sweep.dir={sweep}",
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode != 0  # the multirun reports the failed job at the end
    assert (
        "became NaN or inf" in res.stderr and "Error executing job with overrides: ['agent.alpha=1e+30'" in res.stderr
    )
    assert not (_job(sweep, 0) / "train_summary.json").exists()
    # the next job ran all the same
    assert json.loads((_job(sweep, 1) / "train_summary.json").read_text())["steps"] == 20


@needs_submitit
def test_slurm_launcher_config():
    cfg = _hydra_compose(["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.signal_delay_s=300"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher.partition == "gpu" and launcher.timeout_min == 120 and launcher.cpus_per_task == 2
    assert launcher.gpus_per_node is None and launcher.tasks_per_node == 1 and launcher.max_num_timeout == 0
    assert launcher.submitit_folder.endswith("/.submitit/%j")
    # SIGTERM before the time limit (training stops gracefully on it), instead of submitit's own signal
    assert launcher.additional_parameters == {"signal": "TERM@300"}
    from hydra.utils import instantiate

    built = instantiate(launcher)  # what Hydra builds for the sweep
    assert type(built).__name__ == "SlurmLauncher" and built.params["additional_parameters"] == {"signal": "TERM@300"}


def test_ray_cluster_launcher_config_composes_without_the_plugin():
    cfg = _hydra_compose(["hydra/launcher=ray_cluster", "hydra.launcher.ray.init.address=ray://head:10001"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert launcher.ray.init == {"address": "ray://head:10001", "object_store_memory": None}
    assert launcher.ray.remote == {"num_cpus": 1, "num_gpus": 0}
    assert _hydra_compose(["hydra/launcher=ray_cluster"]).hydra.launcher.ray.init.address == "auto"


@needs_ray
def test_ray_cluster_config_fits_the_plugins_schema():
    from hydra_plugins.hydra_ray_launcher._config import RayLauncherConf

    ours = _hydra_compose(["hydra/launcher=ray_cluster"]).hydra.launcher
    merged = OmegaConf.merge(OmegaConf.structured(RayLauncherConf), ours)
    assert merged._target_ == ours._target_ and set(merged) == set(ours) and set(merged.ray) == set(ours.ray)


@needs_optuna
def test_optuna_sweeper_config_searches_values_the_app_accepts():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from motionparallax.runtime.schema import validate_config

    cfg = _hydra_compose(["hydra/sweeper=optuna_nac"])
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_ == "hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper"
    assert str(sweeper.direction) == "minimize" and sweeper.sampler._target_ == "optuna.samplers.TPESampler"
    assert sweeper.sampler.seed == 0 and sweeper.max_failure_rate == 1.0
    assert set(sweeper.params) == SEARCHED | {"train.objective"} and sweeper.params["train.objective"] == "mean"
    # every end of every searched range and every choice is a value training accepts
    parsed = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in sweeper.params.items() if k in SEARCHED])
    values = []
    for o in parsed:
        v = o.value()
        if o.is_interval_sweep():
            assert "log" in v.tags and 0 < v.start < v.end
            values += [(o.key_or_group, v.start), (o.key_or_group, v.end)]
        else:
            assert o.is_choice_sweep() and "none" not in v.list
            values += [(o.key_or_group, c) for c in v.list]
    for key, value in values:
        validate_config(_hydra_compose([f"{key}={value}", "train.objective=mean"]))


@needs_optuna
@pytest.mark.slow
def test_optuna_study_runs_trials_and_keeps_the_best(tmp_path, subprocess_env):
    sweep = tmp_path / "sweep"
    res = subprocess.run(
        TRAIN
        + [
            "hydra/sweeper=optuna_nac",
            "hydra.sweeper.n_trials=2",
            "train.steps=60",
            "train.log_every=10",
            "train.num_envs=2",
            *TINY,
            f"hydra.sweep.dir={sweep}",
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    s = _summaries(sweep, 2)
    assert {x["objective"] for x in s} == {"train_ame_mean_px"}  # train.objective=mean, from the sweeper's params
    best = OmegaConf.load(sweep / "optimization_results.yaml")
    assert best.best_value == pytest.approx(min(x["train_ame_mean_px"] for x in s))
    assert set(best.best_params) == SEARCHED
    assert 0.02 <= best.best_params["agent.alpha"] <= 0.5 and 0.1 <= best.best_params["agent.feature_gain"] <= 2.0
    job = OmegaConf.load(_job(sweep, 0) / ".hydra" / "config.yaml")
    assert job.train.objective == "mean" and job.agent.feature_scaling in (
        "standardize",
        "standardize_l2",
        "rms_l2",
        "l2",
    )


def test_learning_curve_objectives():
    from motionparallax.apps.train import OBJECTIVES, learning_curve_summary

    nan = float("nan")
    history = [[10, nan], [20, 6.0], [30, 4.0], [40, 2.0], [50, 1.0]]
    c = learning_curve_summary(history, tail=0.4)
    assert c["train_ame_px"] == 1.0  # the last logged value: what main() returned before, and still by default
    assert c["train_ame_mean_px"] == pytest.approx(13.0 / 4)  # NaN before the first trial is skipped
    assert c["train_ame_tail_px"] == pytest.approx(1.5)  # the last 40 % = 2 of 5 points
    assert math.isnan(learning_curve_summary([[5, nan]])["train_ame_mean_px"])  # nothing but NaN: NaN
    assert learning_curve_summary([]) == {"train_ame_px": None, "train_ame_mean_px": None, "train_ame_tail_px": None}
    # a converging run that stays beats one that gets as low at the end only
    fast, late = [[i, 5.0 if i < 2 else 1.0] for i in range(10)], [[i, 5.0 if i < 9 else 1.0] for i in range(10)]
    assert learning_curve_summary(fast)["train_ame_px"] == learning_curve_summary(late)["train_ame_px"]
    assert learning_curve_summary(fast)["train_ame_mean_px"] < learning_curve_summary(late)["train_ame_mean_px"]
    assert OBJECTIVES == {"final": "train_ame_px", "mean": "train_ame_mean_px", "tail": "train_ame_tail_px"}


def test_objective_keys_default_and_resume(compose):
    from motionparallax.runtime.resume import config_differences

    cfg = compose()
    assert cfg.train.objective == "final" and cfg.train.objective_tail == 0.5
    old = OmegaConf.to_container(cfg, resolve=True)  # a checkpoint of a version without these keys
    del old["train"]["objective"], old["train"]["objective_tail"]
    assert config_differences(OmegaConf.create(old), compose(["train.objective=tail"])) == []
