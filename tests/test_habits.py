"""The apps' ecosystem habits: their own --help, unknown keys refused in one line, train.resume=auto, mp-infer
leaving nothing behind, HParams and step sizes in TensorBoard, and importing the package changing nothing."""

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from motionparallax.apps.train import run_training, step_size_scale
from motionparallax.runtime.checkpoint import load_checkpoint
from motionparallax.runtime.schema import ConfigError, check_overrides

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["train.progress=false", "data.builtin_count=3", "data.builtin_size=200"]
APP = [sys.executable, "-m"]


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    return {**env, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), **extra}


@pytest.mark.slow
@pytest.mark.parametrize(
    "app, words",
    [
        ("train", ["mp-train: learn active depth perception", "train.resume=PATH|auto", "parallax_thesis", "Examples"]),
        ("evaluate", ["mp-evaluate: how well a trained checkpoint", "checkpoint=PATH", "Examples"]),
        ("infer", ["mp-infer: the depth of the object", "frames='DIR/*.png'", "Example"]),
        ("capture", ["capture: record sweeps on the rig", "emulate=true", "Examples"]),
    ],
)
def test_each_app_has_its_own_help(tmp_path, app, words):
    res = subprocess.run(
        [*APP, f"motionparallax.apps.{app}", "--help"],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    for w in words:
        assert w in res.stdout, (w, res.stdout)
    assert "powered by Hydra" not in res.stdout and "${" not in res.stdout
    assert list(tmp_path.iterdir()) == []  # --help runs nothing and writes nothing


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv, line",
    [
        (
            ["+agent.alpah=0.5"],
            "error: +agent.alpah=0.5: agent.alpah is not a setting; did you mean agent.alpha=0.5 (without the +)?",
        ),
        (["coder.kk=3"], "error: coder.kk=3: coder.kk is not a setting; did you mean coder.k=3?"),
        (
            ["-m", "seed=0,1", "++trian.steps=5"],
            "error: ++trian.steps=5: trian.steps is not a setting; did you mean train.steps=5 (without the ++)?",
        ),
    ],
)
def test_an_unknown_key_is_one_line_and_exit_2(tmp_path, argv, line):
    res = subprocess.run(
        [
            *APP,
            "motionparallax.apps.train",
            *argv,
            f"hydra.run.dir={tmp_path / 'run'}",
            f"hydra.sweep.dir={tmp_path / 'sweep'}",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and res.stderr.strip() == line, res.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "sweep").exists()  # refused before Hydra started


@pytest.mark.slow
def test_the_app_itself_refuses_a_plus_key(tmp_path):
    """The Hydra ``main`` (the console scripts' target until they point at the launcher) checks its job's
    overrides too: a ``+key`` that no setting has never trains with the default."""
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            "from motionparallax.apps.train import main; main()",
            "+agent.alpah=0.5",
            "train.steps=3",
            f"hydra.run.dir={tmp_path}",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        "error: +agent.alpah=0.5: agent.alpah is not a setting; did you mean agent.alpha=0.5 (without the +)?"
    ]
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.parametrize(
    "overrides",
    [
        ["seed=1", "agent.alpha=0.2", "task=parallax", "data=pybullet", "hydra/launcher=joblib", "hydra.run.dir=x"],
        ["+coder.scales.finest={window: 40, downsample: 1, stride: 4}"],  # a scale of any name
        ["+task.depth.hidden=5"],  # a setting of another task option: known
        ["seed=0,1,2", "agent.alpha=interval(0.02, 0.5)", "~train.resume", "train.resume=auto"],
        ["'agent.actions=[-1,0,1]'"],  # a line Hydra cannot parse: its own error
    ],
)
def test_known_keys_pass(overrides):
    check_overrides(overrides)


@pytest.mark.parametrize(
    "overrides, config, match",
    [
        (["+agent.foo=1"], "config", r"agent.foo is not a setting; `mp-train --cfg job` lists the settings$"),
        (
            ["+coder.scales.finest={window: 40, dowsample: 1}"],
            "config",
            r"coder.scales.finest.dowsample is not a setting; did you mean coder.scales.finest.downsample\?",
        ),
        (["+trals=5"], "evaluate", r"trals is not a setting; did you mean trials=5 \(without the \+\)\?"),
        (["centre=[1,2]"], "infer", r"centre is not a setting; did you mean center=\[1,2\]\?"),
    ],
)
def test_unknown_keys_fail(overrides, config, match):
    with pytest.raises(ConfigError, match=match):
        check_overrides(overrides, config)


@pytest.mark.slow
def test_resume_auto_starts_fresh_then_continues(tmp_path, compose):
    base = ["train.log_every=10", "train.checkpoint_every=10", "train.num_envs=2", "seed=2", *SMALL]
    first = run_training(compose(["train.steps=20", "train.resume=auto", *base]), tmp_path / "run")
    assert "resumed_from" not in first and first["steps"] == 20  # nothing to resume: a fresh start
    again = run_training(compose(["train.steps=40", "train.resume=auto", *base]), tmp_path / "run")  # the requeue
    assert again["resumed_from"] == {"checkpoint": str(tmp_path / "run" / "checkpoints" / "last.pt"), "step": 20}
    run_training(compose(["train.steps=40", *base]), tmp_path / "full")
    a, b = load_checkpoint(tmp_path / "run"), load_checkpoint(tmp_path / "full")
    assert a["step"] == b["step"] == 40
    for k in a["coder"]:
        assert torch.equal(a["coder"][k], b["coder"][k]), k
    for k in a["agent"]["loss"]:
        assert torch.equal(a["agent"]["loss"][k], b["agent"]["loss"][k]), k
    assert str(a["history"]) == str(b["history"])


def _events(run: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


@pytest.mark.slow
def test_tensorboard_hparams_and_step_sizes_against_agent_steps(tmp_path, compose):
    from tensorboard.plugins.hparams import plugin_data_pb2

    B = 2
    s = run_training(
        compose(["train.steps=40", "train.log_every=10", f"train.num_envs={B}", "agent.alpha=0.2", *SMALL]), tmp_path
    )
    acc = _events(tmp_path)
    content = acc.PluginTagToContent("hparams")
    assert set(content) == {"_hparams_/experiment", "_hparams_/session_start_info", "_hparams_/session_end_info"}
    exp = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    ssi = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert ssi.hparams["agent.alpha"].number_value == pytest.approx(0.2)
    assert ssi.hparams["task.name"].string_value == "vergence" and ssi.hparams["seed"].number_value == 0
    assert ssi.hparams["agent.actions"].string_value == "[-2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2]"
    assert "train.progress" not in ssi.hparams and {h.name for h in exp.hparam_infos} == set(ssi.hparams)
    metrics = {m.name.tag for m in exp.metric_infos}
    assert metrics == {"summary/train_ame_px", "summary/train_ame_mean_px", "summary/train_ame_tail_px"}
    for tag in metrics:  # the metric values: scalars of the same run, at the last agent step
        (ev,) = acc.Scalars(tag)
        assert ev.step == 40 * B and ev.value == pytest.approx(s[tag.split("/")[1]], nan_ok=True)
    # scalars against agent steps (step × B), the tags as before
    assert [e.step for e in acc.Scalars("train/ame_px")] == [10 * B, 20 * B, 30 * B, 40 * B]
    scale = acc.Scalars("schedule/agent_step_scale")
    assert [e.step for e in scale] == [10 * B, 20 * B, 30 * B, 40 * B]
    assert scale[0].value == pytest.approx(step_size_scale(9, 10000)) and scale[-1].value < scale[0].value
    lr = acc.Scalars("schedule/coder_lr_coarse")
    assert lr[0].value == pytest.approx(0.5 * step_size_scale(9, 300)) and lr[-1].value == pytest.approx(
        0.5 * step_size_scale(39, 300)
    )
    assert "schedule/coder_lr_fine" in acc.Tags()["scalars"]


@pytest.mark.slow
def test_infer_leaves_nothing_behind(tmp_path, compose, small_images):
    from motionparallax.depth.estimator import DepthEstimator
    from motionparallax.depth.readout import render_sweeps
    from motionparallax.sources.projection import ShiftSweeps

    run = tmp_path / "run"
    run_training(
        compose(["task=parallax", "train.steps=20", "train.log_every=10", "task.depth.calibration_sweeps=2", *SMALL]),
        run,
    )
    est = DepthEstimator.from_checkpoint(run)
    frames, _ = render_sweeps(
        ShiftSweeps(small_images, est.geometry), [1.5], 128, est.settings["max_shift"], np.random.default_rng(0)
    )
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    for k, f in enumerate(frames[0]):
        cv2.imwrite(str(sweep / f"frame_{k}.png"), (f.numpy() * 255).round().astype(np.uint8))
    cwd = tmp_path / "empty"
    cwd.mkdir()
    res = subprocess.run(
        [*APP, "motionparallax.apps.infer", f"checkpoint={run}", f"frames={sweep}/frame_*.png"],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert math.isfinite(json.loads(res.stdout)["depth_m"])
    assert list(cwd.iterdir()) == []  # no outputs/, no .hydra/, no infer.log
    bad = subprocess.run(
        [*APP, "motionparallax.apps.infer", f"checkpoint={run}", "frames=nothing_*.png"],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and bad.stderr.strip().startswith("error: frames=nothing_*.png: no file matches")
    assert list(cwd.iterdir()) == []


@pytest.mark.slow
def test_importing_the_package_changes_no_process_setting():
    code = (
        "import motionparallax, motionparallax.apps.train, motionparallax.apps.evaluate, "
        "motionparallax.apps.infer, motionparallax.apps.capture, motionparallax.apps.reproduce, "
        "motionparallax.apps.plots; "
        "import os, matplotlib; assert 'GOMP_SPINCOUNT' not in os.environ; "
        "assert matplotlib.get_backend().lower() == 'svg', matplotlib.get_backend()"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], env=_env(MPLBACKEND="svg"), capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    lazy = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, motionparallax as m; assert 'torch' not in sys.modules; "
            "m.SparseCoder, m.DepthEstimator; assert 'torch' in sys.modules; print(len(m.__all__))",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert lazy.returncode == 0 and int(lazy.stdout) == 18, lazy.stderr


SPY = textwrap.dedent("""
    import os, runpy, sys
    seen = []

    class Spy:  # records GOMP_SPINCOUNT when torch is first imported
        def find_spec(self, name, path=None, target=None):
            if name == "torch" and not seen:
                seen.append(os.environ.get("GOMP_SPINCOUNT"))

    sys.meta_path.insert(0, Spy())
    sys.argv = ["train", "--cfg", "job"]
    {run}
    print("at torch import:", seen[0])
""")


@pytest.mark.slow
@pytest.mark.parametrize(
    "run",
    [
        "runpy.run_module('motionparallax.apps.train', run_name='__main__')",  # python -m motionparallax.apps.train
        "from motionparallax.apps.launch import train; train()",  # the mp-train entry point
    ],
)
def test_the_training_entry_points_set_the_spin_count_before_torch(run):
    res = subprocess.run(
        [sys.executable, "-c", SPY.format(run=run)], env=_env(), capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith("at torch import: 10000")
    mine = subprocess.run(
        [sys.executable, "-c", SPY.format(run=run)],
        env=_env(GOMP_SPINCOUNT="5"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert mine.stdout.strip().endswith("at torch import: 5")  # an explicit setting wins
