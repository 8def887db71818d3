"""The PyBullet scene as a parallax sweep source (DIRECT mode, TinyRenderer)."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from motionparallax.runtime.factory import ConfigError, build_sweep_source, check_common

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_projection import measure_shift  # noqa: E402

FAST = ["task=parallax", "data=pybullet", "data.builtin_count=2", "data.builtin_size=256"]


@pytest.fixture
def texture_dir(tmp_path, small_images):
    d = tmp_path / "textures"
    d.mkdir()
    for i, im in enumerate(small_images):
        cv2.imwrite(str(d / f"t{i}.png"), (im * 255).astype(np.uint8))
    return d


def test_compose_pybullet_from_command_line_and_render(compose, texture_dir):
    cfg = compose(
        [
            "task=parallax",
            "data=pybullet",
            f"data.images={texture_dir}",
            "task.depth_min=1.2",
            "task.depth_max=1.8",
            "task.depth_step=0.3",
            "task.camera.hfov_deg=50",
        ]
    )
    check_common(cfg)
    src = build_sweep_source(cfg)
    assert src.n_scenes == 3  # one scene per texture in the folder
    frames = src.new_scene(1.5, np.random.default_rng(0))
    assert frames.shape == (5, 480, 640) and frames.dtype == np.float32
    assert 0.0 <= frames.min() and frames.max() <= 1.0 and frames.std() > 0.05
    assert src.renders == 5
    again = src.new_scene(1.5, np.random.default_rng(0))  # the same scene and depth: from the cache
    np.testing.assert_array_equal(frames, again)
    assert src.renders == 5


@pytest.mark.parametrize("depth", [1.0, 1.45, 2.0])
def test_object_shift_between_camera_positions_is_f_b_over_d(compose, depth):
    cfg = compose(FAST)
    src = build_sweep_source(cfg)
    geom = src.geometry
    frames = src.sweep(0, depth).astype(np.float64)
    expected = geom.camera.shift_px(geom.baseline, depth)  # f from the configured 60° field of view
    assert geom.camera.focal_px == pytest.approx(554.256, abs=1e-3)
    lo, _ = geom.object_span_x(depth, 2)
    _, hi = geom.object_span_x(depth, 1)
    c0 = int(lo) + 90
    measured = measure_shift(frames[1], frames[2], slice(200, 280), slice(c0, min(c0 + 120, int(hi) - 10)))
    assert measured == pytest.approx(expected, abs=0.5)


def test_parallax_env_on_pybullet(build_parts):
    env = build_parts([*FAST, "task.depth_min=1.4", "task.depth_max=1.6", "task.depth_step=0.2"], batch=2).env
    check_env_specs(env)


def test_looming_env_on_pybullet(build_parts):
    """The camera moving forward in the scene: the looming env's specs hold on rendered frames too."""
    over = ["task=looming", "data=pybullet", "data.eye_height=1.0", "data.builtin_count=2", "data.builtin_size=256"]
    env = build_parts([*over, "task.depth_min=1.4", "task.depth_max=1.6", "task.depth_step=0.2"], batch=2).env
    assert env.source.geometry.forward
    check_env_specs(env)
    env._shift = env._target.clone()
    a, b = env.views()
    assert (a - b).abs().mean() < 0.03  # fixated: both windows see the same part of the rendered object


def test_user_obj_model(compose, tmp_path):
    obj = tmp_path / "board.obj"
    obj.write_text(
        "v -0.4 0 -0.3\nv 0.4 0 -0.3\nv 0.4 0 0.3\nv -0.4 0 0.3\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "vn 0 -1 0\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
    )
    cfg = compose([*FAST, f"data.object_model={obj}", "task.object_size=[0.8,0.6]"])
    src = build_sweep_source(cfg)
    near = src.sweep(0, 1.2)[2]
    far = src.sweep(0, 2.0)[2]
    # The board is 0.8 m wide: at 1.2 m it covers ~370 px around the centre, at 2 m ~220 px.
    cam = src.geometry.camera
    x = int(cam.project_x(src.geometry.object_x + 0.3, 1.2, src.geometry.cam_x(2)))
    assert np.abs(near[200:280, x - 5 : x + 5] - far[200:280, x - 5 : x + 5]).mean() > 0.02
    with pytest.raises(ValueError, match="object_model"):
        build_sweep_source(compose([*FAST, f"data.object_model={tmp_path / 'missing.obj'}"]))


def test_vergence_needs_the_shift_source(compose):
    with pytest.raises(ConfigError, match="task=vergence needs data=shift"):
        check_common(compose(["data=pybullet"]))


@pytest.mark.slow
def test_parallax_pipeline_on_pybullet(tmp_path, compose, subprocess_env):
    """Training (with calibration), the evaluation app and inference all run on the rendered scene."""
    import json
    import subprocess

    from motionparallax import DepthEstimator
    from motionparallax.apps.train import run_training

    cfg = compose(
        [
            *FAST,
            "task.depth_min=1.4",
            "task.depth_max=1.6",
            "task.depth_step=0.2",
            "train.steps=30",
            "train.log_every=10",
            "train.progress=false",
            "task.depth.calibration_sweeps=2",
        ]
    )
    summary = run_training(cfg, tmp_path / "run")
    assert summary["renders"] > 0 and summary["renders_per_s"] > 0
    ev = tmp_path / "ev"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            "task=parallax",
            f"checkpoint={tmp_path / 'run'}",
            "parallax.sweeps_per_depth=1",
            "parallax.random_uniform=0",
            "parallax.random_depths=[1.5]",
            f"hydra.run.dir={ev}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=600,
    )
    m = json.loads((ev / "metrics.json").read_text())
    assert [r["depth_m"] for r in m["depth_table"]] == pytest.approx([1.4, 1.6])
    assert [r["depth_m"] for r in m["depth_table_random"]] == pytest.approx([1.5])
    est = DepthEstimator.from_checkpoint(tmp_path / "run")
    frames = build_sweep_source(cfg).sweep(1, 1.5)
    depth = est.estimate([(f * 255).round().astype(np.uint8) for f in frames])
    assert np.isfinite(depth)


def test_disk_cache_is_shared_between_sources(compose, tmp_path):
    cfg = compose([*FAST, f"data.cache_dir={tmp_path / 'cache'}"])
    first = build_sweep_source(cfg)
    a = first.sweep(1, 1.3)
    assert first.renders == 5 and len(list((tmp_path / "cache").glob("*.npy"))) == 1
    second = build_sweep_source(cfg)  # a later run: same textures and scene, nothing rendered
    np.testing.assert_array_equal(second.sweep(1, 1.3), a)
    assert second.renders == 0 and second.disk_hits == 1
    other = build_sweep_source(compose([*FAST, f"data.cache_dir={tmp_path / 'cache'}", "data.eye_height=0.7"]))
    other.sweep(1, 1.3)
    assert other.renders == 5  # another scene setting: another file
