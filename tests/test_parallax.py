"""The parallax task: env, schedule, calibration into a depth head, DepthEstimator and the infer/evaluate apps."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from motionparallax import DepthEstimator
from motionparallax.apps.train import run_training
from motionparallax.runtime.checkpoint import CheckpointError
from motionparallax.runtime.cli import CONF_DIR
from motionparallax.runtime.factory import ConfigError, build_geometry, check_common
from motionparallax.sources.images import ImageError
from motionparallax.sources.projection import ShiftSweeps

SMALL = ["data.builtin_count=3", "data.builtin_size=200"]


def make_env(build_parts, small_images, batch=1, *over):
    parts = build_parts(["task=parallax", *over], batch=batch, images=small_images)
    return parts.cfg, parts.env


def test_thesis_and_subpixel_settings_compose(compose):
    sub = compose(["task=parallax"])
    thesis = compose(["task=parallax_thesis"])
    assert sub.task.name == thesis.task.name == "parallax"
    assert list(sub.agent.actions) == [-2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2]
    assert list(thesis.agent.actions) == [-2, -1, 0, 1, 2]
    assert (sub.task.depth.pairs, thesis.task.depth.pairs) == ("all", "one")
    assert thesis.task.pair_period == 15 and thesis.task.pairs_per_depth == 5 and thesis.task.ame_iteration == 14
    assert build_geometry(sub.task).camera.focal_px == pytest.approx(554.256, abs=1e-3)
    check_common(sub)
    check_common(thesis)


@pytest.mark.parametrize(
    "over, match",
    [
        (["task.depth.pairs=some"], "task.depth.pairs"),
        (["task.depth.average_from=20"], "average_from"),
        (["task.depth_max=5.0"], "background"),
        (["task.frames=1"], r"task.frames=1: must be ≥ 2"),
        (["task.actions=[]"], "actions is empty"),
    ],
)
def test_bad_parallax_config(compose, over, match):
    with pytest.raises(ConfigError, match=match):
        check_common(compose(["task=parallax", *over]))


def cfg_scales(compose):
    return list(compose(["task=parallax"]).coder.scales)


def test_parallax_task_adds_a_full_resolution_scale_and_the_thesis_setting_keeps_two(compose):
    assert cfg_scales(compose) == ["coarse", "fine", "finest"]
    assert list(compose(["task=parallax_thesis"]).coder.scales) == ["coarse", "fine"]
    assert list(compose(["task=parallax", "coder=mp"]).coder.scales) == ["coarse", "fine"]


@pytest.mark.parametrize("batch", [1, 3])
def test_check_env_specs(build_parts, small_images, batch):
    cfg, env = make_env(build_parts, small_images, batch)
    check_env_specs(env)
    td = env.reset()
    assert td["pooled_activity"].shape == (batch, len(cfg.coder.scales) * 288)


def test_schedule_target_and_shift(build_parts, small_images):
    cfg, env = make_env(build_parts, small_images, 2, "task.start_at_random_depth=false")
    cam = env.geometry.camera
    td = env.reset()
    depths = [td["depth"][:, 0].clone()]
    zero = cfg.agent.actions.index(0)
    for _ in range(11):
        for i in range(1, 16):
            td["action"] = torch.tensor([zero, list(cfg.agent.actions).index(1)])  # keep, +1 px
            nxt = env.step(td)["next"]
            torch.testing.assert_close(nxt["retinal_disparity"], nxt["target_shift"] - nxt["shift"])
            torch.testing.assert_close(
                nxt["target_shift"][:, 0], torch.tensor([cam.shift_px(0.1, d) for d in nxt["depth"][:, 0].tolist()])
            )
            assert bool(nxt["truncated"].all()) == (i == 15)
            td = nxt
        start = td["shift"][:, 0] - torch.tensor([0.0, 15.0])
        assert (start - env.start_shift).abs().max() <= env.start_jitter + 1e-5  # started at start_shift ± jitter
        td = env.reset(td.set("_reset", td["done"]))
        depths.append(td["depth"][:, 0].clone())
    d = torch.stack(depths)  # (12, 2): 5 pairs per depth, then 10 cm farther, wrapping 2.0 → 1.0
    for j in range(2):
        steps = (d[1:, j] - d[:-1, j]).round(decimals=4)
        changes = steps != 0
        assert changes.nonzero().squeeze(-1).tolist() == [4, 9]
        for s in steps[changes].tolist():
            assert s == pytest.approx(0.1, abs=1e-4) or s == pytest.approx(-1.0, abs=1e-4)


def test_start_at_random_depth_makes_the_starting_error_symmetric(build_parts, small_images):
    """task.start_at_random_depth=true: each training pair starts at f·b/d′ of a random training depth d′ (here
    without jitter), so the starting error q − q* takes each value and its negative equally often."""
    cfg, env = make_env(build_parts, small_images, 64, "task.start_at_random_depth=true", "task.start_jitter=0")
    cam = env.geometry.camera
    allowed = torch.tensor([cam.shift_px(0.1, d) for d in env.depths])
    errors = []
    td = env.reset()
    for _ in range(6):
        q, target = td["shift"][:, 0], td["target_shift"][:, 0]
        assert (q.unsqueeze(-1) - allowed).abs().min(-1).values.max() < 1e-4  # one of the training depths' f·b/d
        errors.append(q - target)
        td = env.reset(td.set("_reset", torch.ones_like(td["done"])))
    err = torch.cat(errors)
    assert len(set(err.round(decimals=3).tolist())) > 20
    assert abs(err.mean().item()) < 2.0 and abs(err.median().item()) < 2.0  # about zero (a fixed start: +2.8 px)
    _, fixed = make_env(build_parts, small_images, 2, "task.start_jitter=0", "task.start_at_random_depth=false")
    assert fixed.reset()["shift"][:, 0].tolist() == pytest.approx([fixed.start_shift] * 2)


def test_fixating_makes_both_windows_see_the_same_content(build_parts, small_images):
    _, env = make_env(build_parts, small_images, 4)
    env.reset()
    env._shift = env._target.clone()  # eye turned by exactly f·b/d
    a, b = env.views()
    assert (a - b).abs().mean() < 0.02
    env._shift = env._target + 3.0
    a3, b3 = env.views()
    assert (a3 - b3).abs().mean() > 3 * (a - b).abs().mean()


@pytest.fixture(scope="module")
def parallax_run(tmp_path_factory):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    CONF = Path(CONF_DIR)

    out = tmp_path_factory.mktemp("px")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = hcompose(
            "config",
            [
                "task=parallax",
                "train.steps=60",
                "train.log_every=20",
                "train.progress=false",
                "task.depth.calibration_sweeps=2",
                *SMALL,
            ],
        )
    summary = run_training(cfg, out)
    return out, summary


@pytest.mark.slow
def test_training_calibrates_a_depth_head(parallax_run):
    from motionparallax.runtime.checkpoint import load_checkpoint

    run, summary = parallax_run
    ck = load_checkpoint(run)
    assert "depth_head" in ck and ck["depth_data"].shape == (2, 22)  # 11 depths × 2 sweeps
    assert set(ck["depth_data"][1].tolist()) == {round(1.0 + 0.1 * i, 10) for i in range(11)} or torch.allclose(
        torch.unique(ck["depth_data"][1]), torch.linspace(1.0, 2.0, 11)
    )
    assert summary["depth_fit"]["split_sizes"] == {"train": 16, "val": 3, "test": 3}
    assert (run / "depth_error_histogram.png").is_file()


@pytest.mark.slow
def test_depth_estimator_round_trip_and_errors(parallax_run, small_images):
    from motionparallax.depth.head import DepthHead
    from motionparallax.depth.readout import render_sweeps
    from motionparallax.runtime.checkpoint import load_checkpoint

    run, _ = parallax_run
    est = DepthEstimator.from_checkpoint(run)
    frames, centers = render_sweeps(
        ShiftSweeps(small_images, est.geometry), [1.4], 128, est.settings["max_shift"], np.random.default_rng(0)
    )
    sweep = [(f.numpy() * 255).round().astype(np.uint8) for f in frames[0]]
    res = est.estimate_detail(sweep, center=centers[0].tolist())
    assert len(res.pair_shifts_px) == 4 and len(res.trace_px[0]) == 15  # q before and after each of the 14 actions
    # The estimate is the checkpoint's depth head applied to the sweep's mean reading.
    head = DepthHead()
    head.load_state_dict(load_checkpoint(run)["depth_head"])
    assert res.shift_px == pytest.approx(float(np.mean(res.pair_shifts_px)), abs=1e-4)
    assert res.depth_m == pytest.approx(head(torch.tensor([[res.shift_px]])).item(), abs=1e-5)
    rgb = [np.repeat(f[..., None], 3, -1) for f in sweep]
    assert est.estimate(rgb, center=centers[0].tolist()) == pytest.approx(res.depth_m, abs=1e-4)
    with pytest.raises(ImageError, match="exactly 5"):
        est.estimate(sweep[:3])
    with pytest.raises(ImageError, match="differ in size"):
        est.estimate(sweep[:4] + [sweep[4][:, :-2]])
    with pytest.raises(ImageError, match="camera is 640×480"):
        est.estimate([f[:240, :320] for f in sweep])


def test_vergence_checkpoint_has_no_depth_head(tmp_path, compose):
    cfg = compose(["train.steps=5", "train.log_every=5", "train.progress=false", *SMALL])
    run_training(cfg, tmp_path)
    with pytest.raises(CheckpointError, match="no depth head"):
        DepthEstimator.from_checkpoint(tmp_path)


@pytest.mark.slow
def test_infer_and_evaluate_clis(parallax_run, small_images, tmp_path, subprocess_env):
    from motionparallax.depth.readout import render_sweeps

    run, _ = parallax_run
    est = DepthEstimator.from_checkpoint(run)
    frames, _ = render_sweeps(
        ShiftSweeps(small_images, est.geometry), [1.6], 128, est.settings["max_shift"], np.random.default_rng(1)
    )
    for k, f in enumerate(frames[0]):
        cv2.imwrite(str(tmp_path / f"frame_{k}.png"), (f.numpy() * 255).round().astype(np.uint8))
    out = subprocess.run(
        [sys.executable, "-m", "motionparallax.apps.infer", f"checkpoint={run}", f"frames={tmp_path}/frame_*.png"],
        check=True,
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    res = json.loads(out.stdout)
    assert len(res["frames"]) == 5 and np.isfinite(res["depth_m"]) and len(res["pair_shifts_px"]) == 4
    bad = subprocess.run(
        [sys.executable, "-m", "motionparallax.apps.infer", f"checkpoint={run}", f"frames={tmp_path}/nothing_*.png"],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "no file matches" in bad.stderr

    ev = tmp_path / "ev"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            "task=parallax",
            f"checkpoint={run}",
            "parallax.sweeps_per_depth=1",
            "parallax.random_uniform=2",
            f"hydra.run.dir={ev}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=300,
    )
    m = json.loads((ev / "metrics.json").read_text())
    for k in ("fixation_ame_px", "depth_mae_m", "depth_max_abs_m", "depth_random_mae_m"):
        assert np.isfinite(m[k])
    assert [r["depth_m"] for r in m["depth_table"]] == pytest.approx([1.0 + 0.1 * i for i in range(11)])
    assert len(m["depth_table_random"]) == 6 and m["n_sweeps"] == {"training": 11, "random": 6}
    for png in ("ame_curve.png", "depth_table.png", "depth_table_random.png", "depth_error_histogram.png"):
        assert (ev / png).is_file()
    wrong = subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            "task=vergence",
            f"checkpoint={run}",
            f"hydra.run.dir={tmp_path / 'ev2'}",
        ],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert wrong.returncode != 0 and "'parallax' checkpoint, but task=vergence" in wrong.stderr
