"""The looming task: forward projection, the scaled window, the env, calibration and DepthEstimator."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from motionparallax import DepthEstimator
from motionparallax.apps.train import run_training
from motionparallax.runtime.checkpoint import CheckpointError
from motionparallax.runtime.cli import CONF_DIR
from motionparallax.runtime.factory import ConfigError, build_geometry, check_common
from motionparallax.sources.image_bank import crop_scaled_views, crop_views
from motionparallax.sources.images import ImageError
from motionparallax.sources.projection import Camera, Plane, ShiftSweeps, SweepGeometry

SMALL = ["data.builtin_count=3", "data.builtin_size=200"]


def blob_texture(n=7, size=700, sigma=8.0):
    """A texture of n × n Gaussian blobs on a grid; returns it and the blobs' texel centres."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    centres = [(size * (i + 0.5) / n, size * (j + 0.5) / n) for i in range(n) for j in range(n)]
    tex = np.zeros((size, size))
    for cx, cy in centres:
        tex += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2))
    return tex.astype(np.float32), centres


def blob_positions(frame, guesses, radius=14):
    """Intensity centroids of the blobs near ``guesses`` (x, y) in ``frame`` (the window re-centred twice)."""
    out = []
    for gx, gy in guesses:
        for _ in range(3):
            x0, y0 = int(round(gx)) - radius, int(round(gy)) - radius
            patch = frame[y0 : y0 + 2 * radius + 1, x0 : x0 + 2 * radius + 1].astype(np.float64)
            ys, xs = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
            gx, gy = x0 + (patch * xs).sum() / patch.sum(), y0 + (patch * ys).sum() / patch.sum()
        out.append((gx, gy))
    return np.array(out)


@pytest.mark.parametrize("depth", [1.0, 1.55, 2.0])
def test_forward_projection_scales_a_plane_by_z_over_z_minus_b(depth):
    """A fronto-parallel plane rendered from frames k and k+1 (the camera 10 cm forward) is the same image scaled by
    Z_k/(Z_k − b) about the principal point: measured from 49 blob centroids, within 0.1 % (and no drift)."""
    cam = Camera.from_fov(640, 480, 60)
    geom = SweepGeometry(cam, frames=5, baseline=0.1, object_size=(1.0, 1.0), motion="forward")
    tex, centres = blob_texture()
    plane = Plane(tex, (1.0, 1.0), (0.0, 0.0), depth)
    frames = geom.render_frames([plane])
    a = np.array(geom.focus)
    for k in (0, 3):
        zk = depth - k * geom.baseline
        ppm = cam.focal_px / zk
        # texel u (centre) of the 700-texel, 1 m plane lies at X = (u + ½)/700 − ½ m
        guess = [a + ppm * ((np.array(c) + 0.5) / 700 - 0.5) for c in centres]
        guess = [g for g in guess if 30 < g[0] < 610 and 30 < g[1] < 450]
        s_true = zk / (zk - geom.baseline)
        p0 = blob_positions(frames[k], guess)
        p1 = blob_positions(frames[k + 1], [a + s_true * (g - a) for g in guess])
        r0, r1 = (p0 - a).ravel(), (p1 - a).ravel()
        s = float(r0 @ r1 / (r0 @ r0))  # least squares p1 − a = s·(p0 − a)
        assert len(guess) >= 15
        assert abs(s / s_true - 1) < 1e-3, (depth, k, s, s_true)
        # a pure scaling about the focus: what is left is the resampling's error (measured ≤ 0.12 px, at 0.7 m where
        # the texture is enlarged; mean ≤ 0.05 px there), no drift of the focus
        assert np.abs(r1 - s * r0).max() < 0.2 and abs((p1 - a - s * (p0 - a)).mean(0)).max() < 0.08


def test_forward_sweep_needs_the_object_ahead_of_the_camera(compose):
    with pytest.raises(ConfigError, match="more than one step"):
        check_common(compose(["task=looming", "task.depth_min=0.45"]))
    with pytest.raises(ConfigError, match="task.motion"):
        check_common(compose(["task=looming", "task.motion=sideways"]))
    with pytest.raises(ConfigError, match="data=shift or data=pybullet"):
        check_common(compose(["task=looming", "data=recorded"]))
    with pytest.raises(ConfigError, match="below the floor"):  # the 1.5 m board at the default 0.6 m eye height
        check_common(compose(["task=looming", "data=pybullet"]))
    check_common(compose(["task=looming", "data=pybullet", "data.eye_height=1.0"]))


def test_scaled_crop_is_the_plain_crop_at_scale_one_and_matches_the_expanded_frame():
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.random((2, 120, 160)).astype(np.float32))
    idx = torch.tensor([0, 1])
    cx, cy = torch.tensor([50.0, 90.0]), torch.tensor([40.0, 70.0])
    plain = crop_views(img, idx, cx - 16, (cy - 16).long(), 32)
    torch.testing.assert_close(crop_scaled_views(img, idx, cx, cy, torch.ones(2), (79.5, 59.5), 32), plain)
    # A frame expanded by s about a (cv2, independently) and read at s: the first frame's window again.
    import cv2

    s, a = 1.1, (79.5, 59.5)
    smooth = cv2.GaussianBlur(img[0].numpy(), (0, 0), 2.0)
    m = np.array([[s, 0, a[0] * (1 - s)], [0, s, a[1] * (1 - s)]])
    grown = cv2.warpAffine(smooth, m, (160, 120), flags=cv2.INTER_CUBIC)
    bank = torch.from_numpy(np.stack([smooth, grown]))
    w0 = crop_views(bank, torch.tensor([0]), torch.tensor([34.0]), torch.tensor([24]), 32)
    w1 = crop_scaled_views(
        bank, torch.tensor([1]), torch.tensor([50.0]), torch.tensor([40.0]), torch.tensor([s]), a, 32
    )
    wrong = crop_scaled_views(
        bank, torch.tensor([1]), torch.tensor([50.0]), torch.tensor([40.0]), torch.tensor([1.0]), a, 32
    )
    assert (w1 - w0).abs().mean() < 0.2 * (wrong - w0).abs().mean()


def make_env(build_parts, small_images, batch=1, *over):
    parts = build_parts(["task=looming", *over], batch=batch, images=small_images)
    return parts.cfg, parts.env


@pytest.mark.parametrize("batch", [1, 3])
def test_check_env_specs(build_parts, small_images, batch):
    cfg, env = make_env(build_parts, small_images, batch)
    assert env.geometry.forward and cfg.task.name == "looming"
    check_env_specs(env)
    td = env.reset()
    assert td["pooled_activity"].shape == (batch, len(cfg.coder.scales) * 288)


def test_targets_windows_and_fixation(build_parts, small_images):
    """q* = R·b/(Z_t − b) per pair; windows lie off the focus, on both sides; at q* both windows see the same
    content, 2 px off they do not."""
    cfg, env = make_env(build_parts, small_images, 32)
    g = env.geometry
    assert g.target(1.0, 0) == pytest.approx(256 * 0.1 / 0.9) and g.target(2.0, 3) == pytest.approx(256 * 0.1 / 1.6)
    env.reset()
    for _ in range(3):
        expect = torch.tensor([g.target(float(d), int(t)) for d, t in zip(env._depth, env._pair)])
        torch.testing.assert_close(env._target, expect)
        assert ((env._u.float() - g.focus[0]).abs() >= cfg.task.min_radius).all()
        env._shift = env._target.clone()
        a, b = env.views()
        env._shift = env._target + 2.0
        a2, b2 = env.views()
        assert ((a - b).abs().mean((1, 2)) < 0.5 * (a2 - b2).abs().mean((1, 2))).all()
        env._begin(torch.ones(32, dtype=torch.bool))
    left = (env._u.float() < g.focus[0]).float().mean()
    assert 0.15 < left < 0.85


def test_views_face_outward_from_the_focus(build_parts, small_images):
    """Windows mirrored about the focus see mirrored content; turned outward, their views are the same, at every
    eye state, so one policy serves both sides (without the flip, content moving right means "scale up" on the
    right of the focus and "scale down" on its left)."""
    from motionparallax.envs.parallax import first_view, second_view

    _, env = make_env(build_parts, small_images, 1)
    g = env.geometry
    frames = torch.from_numpy(ShiftSweeps(small_images, g).new_scene(1.3, np.random.default_rng(1)))
    sym = (frames + frames.flip(-1) + frames.flip(-2) + frames.flip(-1).flip(-2)) / 4  # mirror-symmetric about a
    w, h = g.camera.width, g.camera.height
    cx = torch.tensor([430.0, w - 430.0, 430.0, w - 430.0])
    cy = torch.tensor([300.0, 300.0, h - 300.0, h - 300.0])
    idx = torch.zeros(4, dtype=torch.long)
    first = first_view(g, env.retina, sym, idx, cx, cy)
    for q in (10.0, 25.0):
        second = second_view(g, env.retina, sym, idx, cx, cy, torch.full((4,), q))
        for i in range(1, 4):
            torch.testing.assert_close(first[i], first[0], atol=1e-5, rtol=0)
            torch.testing.assert_close(second[i], second[0], atol=1e-5, rtol=0)
    raw = crop_scaled_views(sym, idx, cx, cy, torch.ones(4), g.focus, 128)  # as cropped: mirror images
    assert (raw[1] - raw[0]).abs().max() > 0.05 and (raw[1].flip(-1) - raw[0]).abs().max() < 1e-5


def test_pair_readings_turn_into_the_first_pairs():
    g = SweepGeometry(Camera.from_fov(640, 480, 60), motion="forward", edge_radius=256.0)
    for d in (1.0, 1.37, 2.0):
        for t in range(4):
            assert g.to_first(g.target(d, t), t) == pytest.approx(g.target(d, 0), rel=1e-9)
            assert g.from_first(g.target(d, 0), t) == pytest.approx(g.target(d, t), rel=1e-9)
    lateral = SweepGeometry(Camera.from_fov(640, 480, 60))
    assert lateral.to_first(41.0, 3) == 41.0 and lateral.target(1.0) == pytest.approx(55.4256, abs=1e-3)


@pytest.fixture(scope="module")
def looming_run(tmp_path_factory):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    out = tmp_path_factory.mktemp("loom")
    with initialize_config_dir(config_dir=str(Path(CONF_DIR)), version_base="1.3"):
        cfg = hcompose(
            "config",
            [
                "task=looming",
                "train.steps=60",
                "train.log_every=20",
                "train.progress=false",
                "task.depth.calibration_sweeps=2",
                *SMALL,
            ],
        )
    summary = run_training(cfg, out)
    return out, summary


def test_checkpoint_round_trip_through_depth_estimator(looming_run, small_images):
    from motionparallax.depth.head import DepthHead
    from motionparallax.depth.readout import render_sweeps
    from motionparallax.runtime.checkpoint import load_checkpoint

    run, summary = looming_run
    ck = load_checkpoint(run)
    assert ck["depth_data"].shape == (2, 22) and "calibration_fixation_ame_px" in summary["depth_fit"]
    est = DepthEstimator.from_checkpoint(run)
    assert est.geometry.forward
    source, rng = ShiftSweeps(small_images, est.geometry), np.random.default_rng(0)
    frames, centers = render_sweeps(source, [1.4], 128, est.settings["max_shift"], rng, est.cfg.task.min_radius)
    sweep = [(f.numpy() * 255).round().astype(np.uint8) for f in frames[0]]
    res = est.estimate_detail(sweep, center=centers[0].tolist())
    assert len(res.pair_shifts_px) == 4 and len(res.trace_px[0]) == 15
    head = DepthHead()
    head.load_state_dict(ck["depth_head"])
    assert res.shift_px == pytest.approx(float(np.mean(res.pair_shifts_px)), abs=1e-4)
    assert res.depth_m == pytest.approx(head(torch.tensor([[res.shift_px]])).item(), abs=1e-5)
    g = est.geometry
    assert est.settings["refine"] == "joint"  # the task's default: one refined scale for the sweep, in pair 0's px
    eye = np.mean([g.to_first(float(np.mean(trace[10:])), t) for t, trace in enumerate(res.trace_px)])
    assert np.ptp(res.pair_shifts_px) < 1e-4 and abs(res.shift_px - eye) <= 3.0 + 1e-4  # within the probed offsets
    est.settings["refine"] = "none"  # unrefined, each pair reads its mean q over actions 10–14, as pair 0's
    raw = est.estimate_detail(sweep, center=centers[0].tolist())
    for t, (trace, q0) in enumerate(zip(raw.trace_px, raw.pair_shifts_px)):
        assert q0 == pytest.approx(g.to_first(float(np.mean(trace[10:])), t), abs=1e-4)
    assert 0.0 <= res.confidence <= 1.0 and set(res.evidence) >= {"pair_spread_px", "ambiguity"}
    u, v = est.default_center(640, 480)  # right of the focus, where the nearest depth's sweep stays in the frames
    assert u - g.focus[0] >= est.cfg.task.min_radius and abs(v - g.focus[1]) <= 1 and np.isfinite(est.estimate(sweep))
    with pytest.raises(ImageError, match="exactly 5"):
        est.estimate(sweep[:4])
    with pytest.raises(ImageError, match="camera is 640×480"):
        est.estimate([f[:240, :320] for f in sweep])


@pytest.mark.parametrize("mode", ["pair", "joint"])
def test_refine_of_a_looming_sweep_finds_each_pairs_scale(looming_run, small_images, mode):
    """Forward, each pair is probed in its own state and its vertex turned back into pair 0's q: with binocular
    atoms (a coder that saw fixated pairs) the refined readings of an eye stopped 1 px off land on q*."""
    from motionparallax.depth.readout import SweepReading, refine_reading, render_sweeps
    from motionparallax.envs.parallax import carry

    est = DepthEstimator.from_checkpoint(looming_run[0])
    with torch.no_grad():
        for c in est.coder.coders.values():
            c.dictionary[:, c.atom_dim // 2 :] = c.dictionary[:, : c.atom_dim // 2]
            c.normalize_atoms()
    g, s = est.geometry, est.settings
    source, rng = ShiftSweeps(small_images, g), np.random.default_rng(0)
    frames, centers = render_sweeps(source, [1.4], 128, s["max_shift"], rng, est.cfg.task.min_radius)
    cx, cy = (float(v) for v in centers[0])
    xs, ys, own = [], [], []
    for t in range(4):  # the windows of an eye that tracks at the true scale
        xs.append(cx)
        ys.append(cy)
        own.append(g.target(1.4, t) + (1.0 if t % 2 else -1.0))  # but stops 1 px off, alternately
        cx, cy = carry(g, cx, cy, g.target(1.4, t))
    q0 = torch.tensor([[g.to_first(q, t) for t, q in enumerate(own)]], dtype=torch.float32)
    reading = SweepReading(
        q0.mean(1),
        q0,
        q0.unsqueeze(-1).expand(1, 4, 15),
        torch.tensor([xs]),
        torch.zeros(1, dtype=torch.bool),
        torch.tensor([ys]),
    )
    out = refine_reading(
        frames, reading, est.retina, est.coder, combine=s["combine"], max_shift=s["max_shift"], mode=mode, geometry=g
    )
    target = g.target(1.4, 0)
    assert (q0 - target).abs().min().item() > 0.5
    assert (out.pair_shift - target).abs().max().item() < 0.12


@pytest.mark.slow
def test_depth_map_of_a_looming_sweep(looming_run, small_images):
    from motionparallax.depth.readout import render_sweeps

    est = DepthEstimator.from_checkpoint(looming_run[0])
    source, rng = ShiftSweeps(small_images, est.geometry), np.random.default_rng(0)
    frames, _ = render_sweeps(source, [1.4], 128, est.settings["max_shift"], rng, est.cfg.task.min_radius)
    sweep = [f.numpy() for f in frames[0]]
    m = est.depth_map(sweep, step=48, threshold=0.0)  # every grid point whose windows stay in the frames
    assert m.depth_m.shape == (480, 640) and 0.1 < np.isfinite(m.depth_m).mean() < 0.9
    inside = np.isfinite(m.point_depth_m)
    off = np.abs(m.points - np.array(est.geometry.focus))
    near_focus = (off[:, 0] < 100) & (off[:, 1] < 80)
    assert inside[near_focus].all() and not inside.all()


def test_a_looming_checkpoint_is_not_a_vergence_one(looming_run):
    from motionparallax.depth.disparity import VergenceAgent

    with pytest.raises(CheckpointError, match="'looming' checkpoint"):
        VergenceAgent.from_checkpoint(looming_run[0])


@pytest.mark.slow
def test_evaluate_reports_the_parallax_keys(looming_run, tmp_path, compose):
    from motionparallax.apps.evaluate import run_evaluation

    run, _ = looming_run
    cfg = compose([f"checkpoint={run}", "parallax.sweeps_per_depth=1", "parallax.random_uniform=0"], name="evaluate")
    metrics = run_evaluation(cfg, tmp_path)
    assert metrics["task"] == "looming"
    for key in ("fixation_ame_px", "depth_mae_m", "depth_random_mae_m", "depth_max_abs_m", "depth_kept_fraction"):
        assert np.isfinite(metrics[key]), key
    assert len(metrics["depth_table"]) == 11 and len(metrics["depth_table_random"]) == 4
    assert json.loads((tmp_path / "metrics.json").read_text())["task"] == "looming"
    # per sweep: the first pair's signed fixation error (the AME is their mean size) and the depth it was rendered at
    fix, depths = metrics["fixation_errors_px"], metrics["sweep_depths_m"]
    every = np.array(fix["training"] + fix["random"])
    assert len(fix["training"]) == len(depths["training"]) == 11 and len(fix["random"]) == len(depths["random"]) == 4
    assert np.abs(every).mean() == pytest.approx(metrics["fixation_ame_px"], rel=1e-6)
    assert sorted(depths["random"]) == pytest.approx([1.25, 1.53, 1.77, 1.92])
    errors = np.array(metrics["depth_errors_m"]["training"])
    assert errors.tolist() == pytest.approx([r["error_m"] for r in metrics["depth_table"]], abs=1e-6)


def test_geometry_from_config(compose):
    cfg = compose(["task=looming"])
    # the textures and features chosen in session 15 (docs/looming.md), as task=vergence's
    assert (cfg.data.builtin_count, cfg.agent.feature_transform) == (128, "sqrt")
    g = build_geometry(cfg.task)
    assert (g.motion, g.edge_radius, g.object_size) == ("forward", 256.0, (2.0, 1.5))
    assert build_geometry(compose(["task=parallax"]).task).motion == "lateral"


def test_pybullet_camera_moving_forward_expands_the_image_about_the_principal_point():
    """The PyBullet scene, camera stepping 10 cm forward: its board grows by Z/(Z − b) (0.1 %) about the principal
    point (0.15 px; TinyRenderer's own axis lies half a pixel off, which the scene's frustum corrects)."""
    from motionparallax.sources.scene import PyBulletSweeps

    tex, centres = blob_texture()
    cam = Camera.from_fov(640, 480, 60)
    geom = SweepGeometry(cam, frames=2, baseline=0.1, object_size=(1.0, 1.0), motion="forward")
    src = PyBulletSweeps([tex, np.full((64, 64), 0.3, np.float32)], geom)
    try:
        depth = 1.5
        frames = src.sweep(0, depth)
    finally:
        src.close()
    a, ppm = np.array(geom.focus), cam.focal_px / depth
    guess = [a + ppm * ((np.array(c) + 0.5) / 700 - 0.5) for c in centres]
    guess = [g for g in guess if 30 < g[0] < 610 and 30 < g[1] < 450]
    s_true = depth / (depth - 0.1)
    p0 = blob_positions(frames[0], guess)
    p1 = blob_positions(frames[1], [a + s_true * (g - a) for g in guess])
    n = len(p0)
    design = np.concatenate([np.c_[p0[:, 0], np.ones(n), np.zeros(n)], np.c_[p0[:, 1], np.zeros(n), np.ones(n)]])
    s, tx, ty = np.linalg.lstsq(design, np.r_[p1[:, 0], p1[:, 1]], rcond=None)[0]  # p1 = s·p0 + t
    assert n >= 25 and abs(s / s_true - 1) < 1e-3
    np.testing.assert_allclose([tx / (1 - s), ty / (1 - s)], a, atol=0.15)  # the fixed point of the expansion


def test_the_readings_error_at_the_scan_grids_resolution_follows_each_pairs_state():
    """The scan's grid is 2 px apart in pair 0's ``q``; forward, a later pair's own states near its reading lie
    farther apart (``from_first``), so its reading is taken at that pair's half step, read off the coded offsets by
    linear interpolation; sideways it is ``e`` at ±1 px itself."""
    from motionparallax.depth.readout import VERTEX_OFFSETS
    from motionparallax.depth.sweep_confidence import grid_resolution_error

    off = torch.tensor(VERTEX_OFFSETS)
    forward = SweepGeometry(Camera.from_fov(640, 480, 60), motion="forward", edge_radius=256.0)
    pair_q = torch.tensor([[20.0, 20.0, 20.0, 20.0]])
    own_q = torch.stack([forward.from_first(pair_q[:, t], t) for t in range(4)], 1)
    local = (1.0 + 0.25 * off.abs()).expand(1, 4, -1).clone()  # e = 1 + |δ|/4 about every reading
    got = grid_resolution_error(local, off, pair_q, own_q, 1.0, forward)
    lo = torch.stack([forward.from_first(pair_q[:, t] - 1.0, t) for t in range(4)], 1) - own_q
    hi = torch.stack([forward.from_first(pair_q[:, t] + 1.0, t) for t in range(4)], 1) - own_q
    torch.testing.assert_close(got, 1.0 + 0.125 * (hi - lo))  # linear between the offsets: exact here
    assert got[0, 0] == 1.25 and bool((got[0, 1:] > got[0, :-1]).all())  # later pairs: a wider half step
    assert float(hi[0, 3]) > 1.5  # so e at ±1 px would have set the last pair against too fine a grid
    lateral = SweepGeometry(Camera.from_fov(640, 480, 60))
    bumpy = torch.rand(1, 4, off.numel(), generator=torch.Generator().manual_seed(0))
    at = [VERTEX_OFFSETS.index(-1.0), VERTEX_OFFSETS.index(1.0)]
    assert torch.equal(
        grid_resolution_error(bumpy, off, pair_q, pair_q, 1.0, lateral), 0.5 * (bumpy[..., at[0]] + bumpy[..., at[1]])
    )
