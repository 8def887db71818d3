"""The integrated task: the binocular head's views, composing cue runs, the cue-conflict evaluation."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from motionparallax.apps.integrate import load_integrated
from motionparallax.apps.train import run_training
from motionparallax.depth.integration import SceneViews
from motionparallax.runtime.factory import ConfigError
from motionparallax.sources.binocular import HeadGeometry
from motionparallax.sources.projection import Camera

SMALL = ["data.builtin_count=3", "data.builtin_size=200"]


def _lines_texture(w=400, h=300):
    """Two thin dark vertical lines on white, symmetric about the texture's centre."""
    tex = np.ones((h, w), np.float32)
    for x in (w // 4, w - 1 - w // 4):
        tex[:, x - 1 : x + 2] = 0.0
    return tex


def _line_columns(img, row):
    """Sub-pixel centres (intensity-weighted) of the dark lines along ``row``, left to right."""
    dark = 1.0 - img[row]
    cols = np.flatnonzero(dark > 0.05)
    groups = np.split(cols, np.flatnonzero(np.diff(cols) > 3) + 1)
    return [float((g * dark[g]).sum() / dark[g].sum()) for g in groups if g.size]


def test_head_views_are_exact_projections():
    head = HeadGeometry(Camera.from_fov(640, 480, 60.0))
    f, z = head.camera.focal_px, 1.3
    planes = head.scene(_lines_texture(), np.ones((100, 100), np.float32), z)
    views = SceneViews.render(head, planes)
    row = 240
    # (tolerances: a line's centroid after resampling is good to ±0.03 px)
    # Stereo: each line is f·B/Z further right in the left eye than in the right eye.
    left, right = _line_columns(views.left, row), _line_columns(views.right, row)
    assert len(left) == len(right) == 2
    for a, b in zip(left, right):
        assert a - b == pytest.approx(f * head.eye_baseline / z, abs=0.05)
    # Lateral sweep: the lines move f·b/Z per frame.
    x0, x1 = _line_columns(views.lateral[0], row), _line_columns(views.lateral[1], row)
    assert x0[0] - x1[0] == pytest.approx(f * head.lateral_step / z, abs=0.05)
    # Forward: the board grows by Z/(Z − b) between successive frames about the focus of expansion.
    for k in range(head.frames - 1):
        a, b = _line_columns(views.forward[k], row), _line_columns(views.forward[k + 1], row)
        zk = z - k * head.forward_step
        assert (b[1] - b[0]) / (a[1] - a[0]) == pytest.approx(zk / (zk - head.forward_step), rel=1e-3)
        assert (a[0] + a[1]) / 2 == pytest.approx(head.camera.cx, abs=0.05)  # centred on the FOE
    with pytest.raises(ValueError, match="reaches a plane"):
        head.nearer(head.scene(_lines_texture(), np.ones((9, 9), np.float32), 0.3), 4)


@pytest.fixture(scope="module")
def cue_runs(tmp_path_factory):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from motionparallax.runtime.cli import CONF_DIR

    runs = {}
    specs = {
        "stereo": ["train.steps=20", "train.log_every=10"],
        "parallax": ["task=parallax", "train.steps=40", "train.log_every=20", "task.depth.calibration_sweeps=2"],
    }
    for name, over in specs.items():
        out = tmp_path_factory.mktemp(name)
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = hcompose("config", [*over, "train.progress=false", *SMALL])
        run_training(cfg, out)
        runs[name] = out
    return runs


@pytest.mark.slow
def test_compose_evaluate_and_reload(cue_runs, tmp_path, small_images, subprocess_env):
    out = tmp_path / "integ"
    cmd = [sys.executable, "-m", "motionparallax.apps.train", "task=integrated", f"hydra.run.dir={out}"]
    cues = [f"task.cues.stereo={cue_runs['stereo']}", f"task.cues.parallax={cue_runs['parallax']}"]
    small = ["task.calibration.per_class=3", "task.calibration.classes=[photo,horizontal]", *SMALL]
    r = subprocess.run([*cmd, *cues, *small], capture_output=True, text=True, env=subprocess_env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cues"] == ["stereo", "parallax"] and summary["calibration_scenes"] == 6
    refit = summary["calibration"]["sweep_heads"]["parallax"]
    assert refit["kind"] == "inverse" and refit["samples"] == 22 and np.isfinite(refit["mae_m"])
    assert set(summary["calibration"]["class_fusion_weights"]) == {"photo", "horizontal"}
    assert any(p.name.startswith("events") for p in (out / "tb").iterdir())

    # The run is one file: the cues are embedded; it loads and estimates.
    cfg, est = load_integrated(out / "integrated.pt")
    assert est.cues == ("stereo", "parallax") and est.stereo_head is not None
    planes = est.head.scene(small_images[0], small_images[1], 1.4)
    res = est.estimate(SceneViews.render(est.head, planes))
    assert np.isfinite(res.depth_m) and sum(res.weights.values()) == pytest.approx(1.0, abs=1e-5)
    assert res.leaned_on in ("stereo", "parallax") and set(res.cues) == {"stereo", "parallax"}
    # Sweeps read in chunks read as in one batch.
    import torch

    from motionparallax.depth.integration import read_sweeps

    sweeps = [SceneViews.render(est.head, est.head.scene(small_images[i], small_images[2], d)).lateral
              for i, d in ((0, 1.2), (1, 1.5), (0, 1.8))]  # fmt: skip
    frames = torch.from_numpy(np.stack(sweeps))
    one, chunked = read_sweeps(est.sweeps["parallax"], frames), read_sweeps(est.sweeps["parallax"], frames, chunk=2)
    assert torch.allclose(one[0], chunked[0], atol=1e-5) and torch.allclose(one[1], chunked[1], atol=1e-5)
    # Scenes rendered and read a chunk at a time (the evaluation, the calibration) read as all at once, each before
    # the background drawn for it.
    from motionparallax.depth.integration import background_picks, read_cases, render_case
    from motionparallax.sources.cue_conflict import cue_conflict_set

    cases = cue_conflict_set(small_images, per_class=2, depth_range=(1.0, 2.0), object_size=est.head.object_size,
                             seed=5, classes=["photo", "bars"])  # fmt: skip
    picks = background_picks(len(cases), small_images, np.random.default_rng(3))
    whole = est.read_cues([render_case(est.world, c, small_images[i], body=est.body) for c, i in zip(cases, picks)])
    assert picks != [picks[0]] * len(picks)  # the scenes stand before different backgrounds
    parts = read_cases(est, cases, small_images, picks, chunk=3)
    assert set(parts) == set(whole) and parts["parallax_reading"].trace.shape == whole["parallax_reading"].trace.shape
    for key in ("stereo", "parallax", "stereo_vergence"):
        for a, b in zip(parts[key], whole[key], strict=True):
            assert a.shape == (len(cases),) and torch.allclose(a, b, atol=1e-4, equal_nan=True), key

    photos = tmp_path / "photos"
    photos.mkdir()
    for i, img in enumerate(small_images):
        cv2.imwrite(str(photos / f"p{i}.png"), (img * 255).astype(np.uint8))
    ev = tmp_path / "ev"
    eval_cmd = [sys.executable, "-m", "motionparallax.apps.evaluate", f"checkpoint={out}", f"data.images={photos}"]
    eval_cmd += ["integrated.per_class=2", "integrated.classes=[photo,bars,near]", f"hydra.run.dir={ev}"]
    r = subprocess.run(eval_cmd, capture_output=True, text=True, env=subprocess_env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((ev / "metrics.json").read_text())
    assert set(m["cue_depth_mae_m"]) == {"stereo", "parallax", "fused"}
    assert set(m["class_depth_mae_m"]) == {"photo", "bars", "near"} and m["scenes"] == 6
    assert all(np.isfinite(v) for v in m["cue_depth_mae_m"].values())
    assert (ev / "cue_integration.png").stat().st_size > 1000
    # Every scene's readings are kept: the per-class MAE recomputed from them is the reported one.
    import csv

    rows = list(csv.DictReader((ev / "scene_readings.csv").open()))
    assert len(rows) == 6 and [r["class"] for r in rows].count("bars") == 2
    for klass, cols in m["class_depth_mae_m"].items():
        for col, reported in cols.items():
            key = "fused_depth_m" if col == "fused" else f"{col}_depth_m"
            err = [abs(float(r[key]) - float(r["depth_m"])) for r in rows if r["class"] == klass]
            err = [e for e in err if np.isfinite(e)]
            assert (np.mean(err) if err else float("nan")) == pytest.approx(reported, rel=1e-5, abs=1e-7, nan_ok=True)
        read = [r for r in rows if r["class"] == klass and np.isfinite(float(r["fused_depth_m"]))]
        ws = [sum(float(r[f"weight_{c}"]) for c in ("stereo", "parallax")) for r in read]
        assert ws == pytest.approx([1.0] * len(ws), abs=1e-5)

    # Without photographs the evaluation says what to give, in one line.
    r = subprocess.run(
        [sys.executable, "-m", "motionparallax.apps.evaluate", f"checkpoint={out}", f"hydra.run.dir={tmp_path / 'e2'}"],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert r.returncode == 2 and "data.images=DIR" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_compose_refuses_bad_cue_runs(cue_runs, tmp_path, compose):
    from motionparallax.apps.integrate import compose_run

    one = compose(["task=integrated", f"task.cues.stereo={cue_runs['stereo']}"])
    with pytest.raises(ConfigError, match="fusion needs at least two"):
        compose_run(one, tmp_path / "a")
    swapped = compose(
        ["task=integrated", f"task.cues.stereo={cue_runs['parallax']}", f"task.cues.parallax={cue_runs['stereo']}"]
    )
    with pytest.raises(ConfigError, match="the stereo cue needs a task=vergence run"):
        compose_run(swapped, tmp_path / "b")
    missing = compose(["task=integrated", f"task.cues.stereo={tmp_path / 'nope'}"])
    with pytest.raises(ConfigError, match=r"^task.cues.stereo=.*nope"):
        compose_run(missing, tmp_path / "c")
    both = [f"task.cues.stereo={cue_runs['stereo']}", f"task.cues.parallax={cue_runs['parallax']}"]
    stripes = compose(["task=integrated", *both, "task.calibration.classes=[stripes]", *SMALL])
    with pytest.raises(ConfigError, match="stripes.*unknown: choose from"):
        compose_run(stripes, tmp_path / "d")
    maybe = compose(["task=integrated", *both, "task.calibration.depth_prior=maybe", *SMALL])
    with pytest.raises(ConfigError, match="depth_prior='maybe': give true or false"):
        compose_run(maybe, tmp_path / "e")


def test_pybullet_head_expands_about_the_principal_point_and_refuses_a_board_behind_the_wall():
    from motionparallax.sources.binocular import PyBulletHead

    head = HeadGeometry(Camera.from_fov(320, 240, 60.0), object_size=(1.0, 0.75))
    scene = PyBulletHead(head)
    try:
        with pytest.raises(ValueError, match="board depth 5"):
            scene.views(_lines_texture(), np.ones((9, 9), np.float32), 5.0)  # behind the 4 m wall
        with pytest.raises(ValueError, match="board depth 0.3"):
            scene.views(_lines_texture(), np.ones((9, 9), np.float32), 0.3)  # the forward motion would reach it
        v = scene.views(_lines_texture(), np.ones((64, 64), np.float32), 1.2)
        row = 120
        for k in (0, 2):  # the two lines stay symmetric about the principal point as the camera moves forward
            a = _line_columns(v.forward[k], row)
            assert len(a) == 2 and (a[0] + a[1]) / 2 == pytest.approx(head.camera.cx, abs=0.3)
        left, right = _line_columns(v.left, row), _line_columns(v.right, row)
        assert left[0] - right[0] == pytest.approx(head.disparity_px(1.2), abs=0.3)
    finally:
        scene.close()


def test_a_damaged_integrated_run_is_one_clear_error(tmp_path):
    import torch

    from motionparallax.apps.integrate import INTEGRATED_FORMAT
    from motionparallax.runtime.checkpoint import CheckpointError

    path = tmp_path / "integrated.pt"
    torch.save({"format": INTEGRATED_FORMAT, "version": 1, "config": "task: {}"}, path)
    with pytest.raises(CheckpointError, match="damaged integrated run .*compose it again"):
        load_integrated(tmp_path)
    torch.save({"format": "something else"}, path)
    with pytest.raises(CheckpointError, match="not an integrated run"):
        load_integrated(path)


def test_the_default_looming_window_keeps_its_sweep_in_the_frames_at_the_nearest_depth(compose):
    """The integrated head's looming window (``task.looming_window``) follows the expansion through the sweep; at the
    nearest depth its last pair must stay where the scaled windows fit in the frame, or every reading there is a
    clamped one that the cue rejects (at 96 px below the focus it reached 137 px at 1.0 m against a limit of 136)."""
    from motionparallax.depth.calibration import sweep_settings
    from motionparallax.envs.parallax import scaled_reach
    from motionparallax.runtime.factory import build_geometry, build_retina

    head = compose(["task=integrated"]).task
    looming = compose(["task=looming"])
    geom = build_geometry(looming.task)
    view = build_retina(looming.coder).view_size
    rx, ry = scaled_reach(geom, view, sweep_settings(looming, geom)["max_shift"])
    d = float(head.depth_min)
    grow = d / (d - (geom.frames - 2) * geom.baseline)  # the last pair's window: c − a grows as Z₀/Z_t
    dx, dy = (float(v) for v in head.looming_window)
    assert dx * grow <= rx and dy * grow <= ry - 10  # 10 px to spare for the eye's own error in carrying it


def test_the_fusion_can_calibrate_on_textures_no_cue_trained_on(compose):
    from motionparallax.apps.integrate import calibration_textures
    from motionparallax.sources.images import BUILTIN_SEED, builtin_images

    t = compose(["task=integrated", "task.builtin_size=96"]).task
    training = builtin_images(count=4, size=96)
    assert calibration_textures(t, training) is training  # the default: the cues' own training images
    t.calibration.builtin_seed = 3
    fresh = calibration_textures(t, training)
    assert len(fresh) == 32 and fresh[0].shape == (96, 96)
    assert not any(np.array_equal(f, g) for f in fresh for g in builtin_images(count=32, size=96))
    assert np.array_equal(fresh[5], calibration_textures(t, training)[5])  # one seed, one set
    with pytest.raises(ConfigError, match="builtin_seed=3 is the built-in set a cue was trained on"):
        calibration_textures(t, training, trained_seeds=(BUILTIN_SEED, 3))
    t.calibration.builtin_seed = BUILTIN_SEED
    with pytest.raises(ConfigError, match="a cue was trained on"):
        calibration_textures(t, training)


@pytest.mark.slow
def test_composition_draws_the_fusion_scenes_from_the_fresh_set_and_the_stereo_pairs_from_training(
    cue_runs, tmp_path, compose, monkeypatch
):
    """With task.calibration.builtin_seed the fusion's scenes (their boards and their backgrounds) come from the fresh
    set; the stereo head is still calibrated on the cues' training images."""
    import motionparallax.apps.integrate as integ
    from motionparallax.sources.images import builtin_images

    seen = {}

    class Stop(Exception):
        pass

    def cases(images, **kw):
        seen["cases"] = images
        return real_cases(images, **kw)

    def stereo(est, t, images, rng, seed):
        seen["stereo"] = images
        return {}

    def render(est, cases, backgrounds, rng, source):
        seen["backgrounds"] = backgrounds
        raise Stop

    real_cases = integ.cue_conflict_set
    monkeypatch.setattr(integ, "cue_conflict_set", cases)
    monkeypatch.setattr(integ, "calibrate_stereo", stereo)
    monkeypatch.setattr(integ, "_read", render)
    both = [f"task.cues.stereo={cue_runs['stereo']}", f"task.cues.parallax={cue_runs['parallax']}"]
    over = ["task=integrated", *both, "task.calibration.per_class=1", "task.calibration.classes=[photo]", *SMALL]
    with pytest.raises(Stop):
        integ.compose_run(compose([*over, "task.calibration.builtin_seed=3", "task.builtin_size=200"]), tmp_path)
    fresh = builtin_images(count=32, size=200, seed=3)
    assert seen["cases"] is seen["backgrounds"] and len(seen["cases"]) == 32
    assert all(np.array_equal(a, b) for a, b in zip(seen["cases"], fresh))
    assert len(seen["stereo"]) == 3  # the cues' training set (data.builtin_count=3)
    with pytest.raises(Stop):
        integ.compose_run(compose(over), tmp_path / "default")
    assert seen["cases"] is seen["stereo"] is seen["backgrounds"]


@pytest.mark.parametrize("alias", [True, False])
def test_stereo_uniqueness_sees_the_settled_vergence_at_the_grids_resolution(alias):
    """The reach is scanned at whole px and the vergence settles between them, so the settled vergence's error is
    taken at ±0.5 px (the sweep confidence's rule).  Errors (given) with a second minimum as deep and as sharp,
    halfway between two grid points: uniqueness 0 (set against ``e`` at the vergence itself it was 1); without that
    minimum, 1."""
    from types import SimpleNamespace

    from motionparallax.depth.integration import StereoCue

    start, settled = 27.7, torch.tensor([30.2, 25.05])
    half_points = start + 0.5 + torch.arange(-20.0, 20.0)  # halfway between the reach's whole-px grid points

    def errors_at(bank, lidx, lx, ridx, rx, y):  # e = 0.1 + 0.5·(px to the nearest minimum)
        v = lx - rx
        e = 0.1 + 0.5 * (v - settled).abs()
        if alias:
            d = (v.unsqueeze(1) - half_points).abs()
            d = torch.where((half_points - settled.unsqueeze(1)).abs() >= 4.0, d, torch.full_like(d, 99.0))
            e = torch.minimum(e, 0.1 + 0.5 * d.min(1).values)
        return e

    cue = StereoCue.__new__(StereoCue)
    cue.agent, cue.start = SimpleNamespace(max_vergence=16.0, errors_at=errors_at), start
    x = torch.full((2,), 100.0)
    u = cue.uniqueness(None, torch.zeros(2, dtype=torch.long), x, torch.zeros(2, dtype=torch.long), settled)
    torch.testing.assert_close(u, torch.full((2,), 0.0 if alias else 1.0), atol=1e-5, rtol=0)


@pytest.mark.slow
def test_composition_reads_the_parallax_cue_through_the_inverse_head_fitted_on_its_depth_data(
    cue_runs, tmp_path, compose
):
    """``task.calibration.sweep_heads.parallax=inverse`` (the default): the integrated run's parallax head is
    ``1/Z = a·q + b``, least squares on the cue's own depth data; ``own`` keeps the cue's network head, bit for bit."""
    from motionparallax.apps.integrate import compose_run
    from motionparallax.depth.head import InverseDepthHead

    both = [f"task.cues.stereo={cue_runs['stereo']}", f"task.cues.parallax={cue_runs['parallax']}"]
    base = ["task=integrated", *both, "task.calibration.per_class=3", "task.calibration.classes=[photo]", *SMALL]
    cue = torch.load(cue_runs["parallax"] / "checkpoints" / "last.pt", weights_only=True)

    compose_run(compose([*base, "task.calibration.sweep_heads.parallax=own"]), tmp_path / "own")
    kept = torch.load(tmp_path / "own" / "integrated.pt", weights_only=True)["sweep_heads"]["parallax"]
    assert set(kept) == set(cue["depth_head"]) and all(torch.equal(kept[k], cue["depth_head"][k]) for k in kept)

    summary = compose_run(compose(base), tmp_path / "inverse")
    q, d = cue["depth_data"].double()
    assert summary["calibration"]["sweep_heads"]["parallax"]["samples"] == q.numel() == 22
    saved = torch.load(tmp_path / "inverse" / "integrated.pt", weights_only=True)["sweep_heads"]["parallax"]
    a, b = float(saved["slope"]), float(saved["intercept"])
    # The least-squares line of 1/Z on q: its normal equations hold.
    r = 1.0 / d - (a * q + b)
    assert float(r.sum()) == pytest.approx(0.0, abs=1e-9) and float((r * q).sum()) == pytest.approx(0.0, abs=1e-7)
    assert a > 0  # a nearer board moves more
    # It is what the run reads with once loaded.
    _, est = load_integrated(tmp_path / "inverse")
    head = est.sweeps["parallax"].head
    assert isinstance(head, InverseDepthHead) and float(head.slope) == a
    d_read = head(torch.tensor([[float(q[0])]], dtype=torch.float32))
    assert float(d_read) == pytest.approx(1.0 / (a * float(q[0]) + b), rel=1e-6)

    with pytest.raises(ConfigError, match=r"sweep_heads names \['stereo'\]: only the sweep cues"):
        compose_run(compose([*base, "+task.calibration.sweep_heads.stereo=own"]), tmp_path / "bad")
    with pytest.raises(ConfigError, match=r"sweep_heads.parallax=spline: choose from own, inverse"):
        compose_run(compose([*base, "task.calibration.sweep_heads.parallax=spline"]), tmp_path / "bad2")
