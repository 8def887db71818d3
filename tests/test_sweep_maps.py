"""Sweep confidences, sweep depth maps and multi-object scenes (issue 16, the parallax half)."""

import cv2
import numpy as np
import pytest
import torch

from motionparallax.depth.estimator import DepthEstimator, sweep_depth_map
from motionparallax.depth.head import DepthHead
from motionparallax.depth.readout import VERTEX_OFFSETS, SweepReading, parabola_vertex, refine_reading, track_sweeps
from motionparallax.depth.sweep_confidence import (
    SweepEvidence,
    choose_threshold,
    confidence_from_evidence,
    kept_stats,
    sparsification,
)
from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.images import ImageError, builtin_images
from motionparallax.sources.projection import (
    Camera,
    SceneObject,
    ShiftSweeps,
    SweepGeometry,
    parse_objects,
    render_depth,
)

SMALL_CAMERA = ["task.camera.width=320", "task.camera.height=240", "task.object_size=[1.6,1.2]"]
FAST = ["task.ame_iteration=4", "task.depth.average_from=2"]  # a short greedy read: the map, not the eye, is tested


def _boards_geometry():
    return SweepGeometry(Camera.from_fov(640, 480, 60.0), frames=5, baseline=0.1, background_depth=4.0)


def _interior(mask):
    """``mask`` less its one-pixel rim."""
    return cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def test_multi_object_sweep_ground_truth_depth_is_right():
    geom = _boards_geometry()
    objs = [SceneObject((0.4, 0.5), x=-0.1, y=0.05, depth=1.2), SceneObject((0.5, 0.4), x=0.25, y=-0.1, depth=1.7)]
    flat = [np.full((60, 80), v, np.float32) for v in (0.2, 0.8)]
    planes = [geom.background(np.full((60, 80), 0.5, np.float32)), *geom.object_planes(objs, flat, depth=1.5)]
    frames, depth = geom.render_planes(planes)
    assert frames.shape == depth.shape == (5, 480, 640)
    f = geom.camera.focal_px
    for k in range(5):
        # Where the image is a board's pure grey, the truth names that board; and the other way round except on
        # the one-pixel seam that bilinear drawing blends.
        for value, z in ((0.2, 1.2), (0.8, 1.7), (0.5, 4.0)):
            pure = np.abs(frames[k] - value) < 1e-4
            says = depth[k] == np.float32(z)
            assert says[_interior(pure)].all() and pure[_interior(says)].all()
        # A board's columns are its projection: width f·w/Z, left edge at c + f·(X − w/2 − x_cam)/Z (pixel centres).
        cols = np.flatnonzero((depth[k] == np.float32(1.2)).any(0))
        left = geom.camera.cx + f * (geom.object_x - 0.1 - 0.2 - geom.cam_x(k)) / 1.2
        assert cols[0] == int(np.ceil(left)) and cols.size == pytest.approx(f * 0.4 / 1.2, abs=1)
        rows = np.flatnonzero((depth[k] == np.float32(1.2)).any(1))  # y = +0.05 m is above the eye: rows up
        assert rows.mean() == pytest.approx(geom.camera.cy - f * 0.05 / 1.2, abs=1)
    # Between frames the near board moves f·b/Z px to the left, the far one less.
    for z, tol in ((1.2, 1), (1.7, 1)):
        c0 = np.flatnonzero((depth[0] == np.float32(z)).any(0))[0]
        c4 = np.flatnonzero((depth[4] == np.float32(z)).any(0))[0]
        assert c0 - c4 == pytest.approx(4 * f * 0.1 / z, abs=tol)
    # The nearer board occludes the farther one where they overlap.
    assert render_depth(geom.camera, planes[::-1], 0.0).min() == np.float32(1.2)


def test_shift_source_renders_configured_objects(small_images):
    geom = _boards_geometry()
    objs = parse_objects(
        [{"size": [0.5, 0.5], "x": 0.1, "depth": None, "texture": 1}, {"size": [0.3, 0.3], "depth": 1.1}]
    )
    src = ShiftSweeps(small_images, geom, objs)
    frames, depth = src.new_scene_with_depth(1.6, np.random.default_rng(0))
    assert frames.shape == (5, 480, 640) and set(np.unique(depth).tolist()) == {np.float32(1.1), np.float32(1.6), 4.0}
    assert np.array_equal(src.new_scene(1.6, np.random.default_rng(0)), frames)


@pytest.mark.parametrize(
    "spec, match",
    [
        ([{"size": [0.5]}], "size must be"),
        ([{"size": [0.5, 0.5], "depth": -1}], "must be > 0"),
        ([{"size": [0.5, 0.5], "colour": 1}], "unknown keys"),
        ([], "is empty"),
    ],
)
def test_bad_objects(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_objects(spec)


def test_object_texture_index_is_checked(small_images):
    with pytest.raises(ValueError, match="has 3 images"):
        ShiftSweeps(small_images, _boards_geometry(), [SceneObject((0.5, 0.5), texture=3)])


def _evidence(spread, jitter=0.0, in_range=True, vertex=0.0, offset=0.0, worst=0.0, joint=0.0):
    n = len(spread)

    def full(v):
        return torch.full((n,), float(v))

    return SweepEvidence(
        pair_spread_px=torch.tensor(spread),
        jitter_px=full(jitter),
        sharpness=full(0.0),
        offset_px=full(offset),
        ambiguity=full(worst),
        texture=full(0.1),
        in_range=torch.full((n,), in_range, dtype=torch.bool),
        ambiguity_median=full(min(worst, joint)),
        ambiguity_joint=full(joint),
        vertex_px=full(vertex),
    )


def test_confidence_falls_with_disagreement_and_is_zero_off_range():
    geom = _boards_geometry()
    d = torch.tensor([1.0, 1.0, 1.0, 2.0])
    c = confidence_from_evidence(_evidence([0.0, 0.2, 1.0, 0.2]), d, geom)
    assert c[0] == 1.0 and c[0] > c[1] > c[2] and c[3] < c[1]  # the same px spread is 4× the depth spread at 2 m
    assert (confidence_from_evidence(_evidence([0.0, 0.1], in_range=False), d[:2], geom) == 0).all()
    assert confidence_from_evidence(_evidence([0.0]), d[:1], geom, torch.tensor([True]))[0] == 0


def test_confidence_uses_the_pairs_together_and_the_sub_pixel_minimum():
    geom = _boards_geometry()
    d = torch.tensor([1.5])
    # One pair ambiguous on its own (worst 1.05) while the pairs together are unique: kept; together ambiguous: 0.
    assert confidence_from_evidence(_evidence([0.1], worst=1.05, joint=0.8), d, geom)[0] > 0.5
    assert confidence_from_evidence(_evidence([0.1], worst=1.05, joint=1.0), d, geom)[0] == 0
    # Uniqueness falls off over unique_margin below 1: joint 0.95 halves the confidence of joint ≤ 0.9.
    half = confidence_from_evidence(_evidence([0.1], joint=0.95), d, geom)[0]
    assert half == pytest.approx(0.5 * confidence_from_evidence(_evidence([0.1], joint=0.9), d, geom)[0])
    # The distance to the minimum counts to a fraction of a pixel (vertex_px), not on the offsets' grid.
    base = confidence_from_evidence(_evidence([0.0], vertex=0.1, offset=0.5), d, geom)[0]
    assert base == pytest.approx(confidence_from_evidence(_evidence([0.0], vertex=0.1, offset=0.0), d, geom)[0])
    dd_dq = 1.5**2 / (geom.camera.focal_px * geom.baseline)
    assert base == pytest.approx(1 / (1 + dd_dq * 0.1 / 0.01))
    assert confidence_from_evidence(_evidence([0.0], vertex=0.4), d, geom)[0] < base


def test_sweep_evidence_of_a_real_read(small_estimator, small_images):
    est = small_estimator
    res = est.estimate_detail(list(_sweep(est, small_images)))
    ev = res.evidence
    assert set(SweepEvidence.FIELDS) <= set(ev)
    assert 0 <= ev["ambiguity_median"] <= ev["ambiguity"] + 1e-6  # the median pair is no worse than the worst
    # The sub-pixel minimum lies within half a step of the offsets' lowest point (neighbours ≤ 1 px apart there).
    assert 0 <= ev["vertex_px"] <= 3.0 and abs(ev["vertex_px"] - ev["offset_px"]) <= 0.5 + 1e-6
    assert ev["ambiguity_joint"] >= 0


def test_parabola_vertex_finds_the_sub_pixel_minimum():
    off = torch.tensor(VERTEX_OFFSETS)
    e = torch.stack([(off - 0.3) ** 2 + 1.0, (off + 1.6) ** 2, off.abs() * 0 + 2.0 - off])  # in, in, at the end
    v = parabola_vertex(e, off)
    assert v[0].item() == pytest.approx(0.3, abs=1e-5) and v[1].item() == pytest.approx(-1.6, abs=1e-5)
    assert v[2].item() == 3.0  # the lowest sample at an end of the offsets: that end


def _fixating_coder(est):
    """``est``'s coder with binocular atoms (both halves alike): a pair is reconstructed best where its two
    windows show the same, as a coder that learned from a fixating eye does."""
    with torch.no_grad():
        for c in est.coder.coders.values():
            h = c.atom_dim // 2
            c.dictionary[:, h:] = c.dictionary[:, :h]
            c.normalize_atoms()
    return est


def _reading_at(est, frames, q, center):
    """A reading of ``frames`` whose eye tracked the object (true shift ``q*``) but stopped at ``q`` in every pair."""
    p = frames.shape[1] - 1
    q = torch.as_tensor(q, dtype=torch.float32).reshape(1, -1).expand(1, p)
    qstar = est.geometry.target(1.5)
    x = torch.tensor([[center[0] - t * qstar for t in range(p)]])
    y = torch.full((1, p), float(center[1]))
    trace = q.unsqueeze(-1).expand(1, p, 5).clone()
    return SweepReading(q.mean(1), q.clone(), trace, x, torch.zeros(1, dtype=torch.bool), y)


@pytest.mark.parametrize("mode", ["pair", "joint"])
def test_refine_moves_the_reading_to_the_coders_minimum(small_estimator, small_images, mode):
    est = _fixating_coder(small_estimator)
    stack = est._stack(list(_sweep(est, small_images)))
    qstar = float(est.geometry.target(1.5))
    center = est.default_center(320, 240)
    s = est.settings
    kw = {"combine": s["combine"], "max_shift": s["max_shift"], "geometry": est.geometry}
    for stopped in (qstar + 1.3, qstar - 0.7, [qstar + 1.0, qstar - 0.5, qstar + 2.0, qstar]):
        reading = _reading_at(est, stack, stopped, center)
        before = (reading.pair_shift - qstar).abs().max().item()
        out = refine_reading(stack, reading, est.retina, est.coder, mode=mode, **kw)
        assert (out.pair_shift - qstar).abs().max().item() < min(0.25, before)
        assert out.shift.item() == pytest.approx(out.pair_shift.mean().item())
        assert torch.equal(out.trace, reading.trace) and torch.equal(out.pair_x, reading.pair_x)  # where the eye went
    assert refine_reading(stack, reading, est.retina, est.coder, mode="none", **kw) is reading
    with pytest.raises(ValueError, match="task.depth.refine='vertex'"):
        refine_reading(stack, reading, est.retina, est.coder, mode="vertex", **kw)


def test_track_sweeps_refines_as_configured(small_estimator, small_images):
    est = _fixating_coder(small_estimator)
    stack = est._stack(list(_sweep(est, small_images)))
    centers = torch.tensor([est.default_center(320, 240)])
    s = dict(est.settings)
    plain = track_sweeps(stack, centers, est.retina, est.coder, est.agent, **(s | {"refine": "none"}))
    refined = track_sweeps(stack, centers, est.retina, est.coder, est.agent, **(s | {"refine": "pair"}))
    kw = {"combine": s["combine"], "max_shift": s["max_shift"], "geometry": est.geometry}
    again = refine_reading(stack, plain, est.retina, est.coder, mode="pair", **kw)
    assert torch.equal(refined.pair_shift, again.pair_shift) and torch.equal(refined.trace, plain.trace)
    with pytest.raises(ValueError, match="choose one of"):
        track_sweeps(stack, centers, est.retina, est.coder, est.agent, **(s | {"refine": "vertex"}))


def test_sparsification_kept_stats_and_threshold():
    err = torch.tensor([0.01, -0.02, 0.5, 0.005, -0.3])
    conf = torch.tensor([0.9, 0.8, 0.3, 0.95, 0.5])
    rows = sparsification(err, conf, fractions=(0.2, 0.6, 1.0))
    assert [r["n"] for r in rows] == [1, 3, 5]
    assert rows[0]["mae_m"] == pytest.approx(0.005) and rows[1]["max_abs_m"] == pytest.approx(0.02)
    assert rows[2]["mae_m"] == pytest.approx(float(err.abs().mean()))
    thr = choose_threshold(err, conf, gross_m=0.1)
    assert thr == pytest.approx(0.8)
    # The validation protocol: round steps, and a bound on the kept MAE as well.
    assert choose_threshold(err, conf, gross_m=0.1, step=0.05) == pytest.approx(0.55)
    assert choose_threshold(err, conf, gross_m=0.1, mae_m=0.01, step=0.05) == pytest.approx(0.85)
    assert choose_threshold(err, conf, gross_m=0.001, step=0.05) is None
    k = kept_stats(err, conf, thr)
    assert k["kept_fraction"] == pytest.approx(0.6) and k["max_abs_kept_m"] == pytest.approx(0.02)


@pytest.fixture
def small_estimator(build_parts, small_images):
    parts = build_parts(["task=parallax", *SMALL_CAMERA, *FAST], images=small_images, agent=True, env=False)
    return DepthEstimator(parts.cfg, parts.retina, parts.coder, parts.agent, DepthHead())


def _sweep(est, images, depth=1.5):
    return ShiftSweeps(images, est.geometry).new_scene(depth, np.random.default_rng(3))


def test_depth_map_is_one_batched_read_of_the_grid(small_estimator, small_images):
    est = small_estimator
    frames = list(_sweep(est, small_images))
    m = sweep_depth_map(est, frames, step=64, threshold=0.0)
    assert m.depth_m.shape == m.confidence.shape == (240, 320) and m.depth_m.dtype == np.float32
    has = np.isfinite(m.point_depth_m)
    assert 0 < has.sum() < len(m.points)  # the left and top/bottom edge cells have no estimate
    # Each pixel holds its cell's estimate; the estimate of a point is what estimate_detail reads there.
    i = int(np.flatnonzero(has)[0])
    x, y = m.points[i]
    assert m.depth_m[int(y), int(x)] == m.point_depth_m[i]
    assert est.settings["refine"] == "joint"  # task=parallax refines a sweep's reading, a map's it does not:
    est.settings["refine"] = "none"
    single = est.estimate_detail(frames, center=(float(x), float(y)))
    assert single.depth_m == pytest.approx(float(m.point_depth_m[i]), abs=1e-4)
    assert single.confidence == pytest.approx(float(m.point_confidence[i]), abs=1e-4)
    # A threshold above every confidence rejects every pixel, but the confidences stay.
    strict = est.depth_map(frames, step=64, threshold=1.01)
    assert np.isnan(strict.depth_m).all() and np.isfinite(strict.confidence).sum() == np.isfinite(m.confidence).sum()


def test_a_map_keeps_points_at_its_own_threshold(small_estimator, small_images):
    from omegaconf import open_dict

    est = small_estimator
    frames = list(_sweep(est, small_images))
    with open_dict(est.cfg):
        est.cfg.task.depth.map_threshold = None
        assert est.map_threshold == est.threshold == 0.1  # null: the sweeps' threshold
        strict = est.depth_map(frames, step=64)
        est.cfg.task.depth.map_threshold = 0.0
    m = est.depth_map(frames, step=64)
    has = np.isfinite(m.point_depth_m)
    assert m.threshold == 0.0 and strict.threshold == 0.1 and has.any()
    assert np.isfinite(m.depth_m).sum() == 64 * 64 * has.sum()  # every estimate kept at the map's own 0
    below = has & (m.point_confidence < 0.1)
    assert below.any() and np.isfinite(strict.depth_m).sum() == 64 * 64 * (has & ~below).sum()


def test_a_map_codes_only_what_can_reach_its_threshold(small_estimator, small_images):
    """A map's point is probed at the 9 offsets only where the bound from its reading alone (uncoded_bound)
    reaches the threshold, and scanned only where the bound without its uniqueness (confidence_bound) does; a
    point stopped at either step has that bound, below the threshold, flagged in point_bounded.  Every other
    point's confidence, every depth and every keep decision is what the full evidence (threshold 0) gives."""
    est = small_estimator
    frames = list(_sweep(est, small_images))
    full = est.depth_map(frames, step=16, threshold=0.0)
    loose = est.depth_map(frames, step=16, threshold=1.01)  # no point can reach it: none is coded
    has = np.isfinite(full.point_depth_m)
    live = has & (loose.point_confidence > 0)  # the others are gated to 0 (out of the calibrated range)
    assert not full.point_bounded.any() and (loose.point_bounded == live).all() and live.sum() >= 8
    assert (loose.point_confidence[has] >= full.point_confidence[has] - 1e-6).all()
    thr = float(np.quantile(loose.point_confidence[live], 0.3))
    m = est.depth_map(frames, step=16, threshold=thr)
    np.testing.assert_array_equal(m.point_depth_m, full.point_depth_m)
    unprobed = live & (loose.point_confidence < thr)
    assert unprobed.any() and (m.point_bounded[unprobed]).all()
    np.testing.assert_allclose(m.point_confidence[unprobed], loose.point_confidence[unprobed], atol=1e-6)
    # Probed but not scanned: the tighter bound, between the exact confidence and the loose one, below thr.
    unscanned = live & ~unprobed & m.point_bounded
    c = m.point_confidence[unscanned]
    assert (c < thr).all() and (c <= loose.point_confidence[unscanned] + 1e-6).all()
    assert (c >= full.point_confidence[unscanned] - 1e-6).all()
    exact = live & ~m.point_bounded
    assert exact.any()
    np.testing.assert_allclose(m.point_confidence[exact], full.point_confidence[exact], atol=1e-4)
    np.testing.assert_array_equal(m.point_confidence[has] >= thr, full.point_confidence[has] >= thr)
    i = int(np.flatnonzero(m.point_bounded)[0])  # the (H, W) mask: each pixel its cell's flag
    x, y = m.points[i]
    assert m.bounded[int(y), int(x)] and m.bounded.sum() == 16 * 16 * m.point_bounded.sum()


def test_reconstruction_errors_code_only_the_wanted_states(small_estimator, small_images, monkeypatch):
    """``where``: the wanted eye states' errors are those of coding every state (to float rounding), the others
    NaN, and only the wanted second views are coded."""
    from motionparallax.depth import readout

    est = small_estimator
    flat = torch.from_numpy(np.ascontiguousarray(_sweep(est, small_images))).float()
    m, nq = 6, 5
    first = torch.tensor([0, 0, 1, 2, 3, 3])
    cx, cy = torch.full((m,), 200.0), torch.full((m,), 120.0)
    shifts = torch.linspace(2.0, 12.0, m * nq).reshape(m, nq)
    args = (flat, first, cx, cy, shifts, est.retina, est.coder, est.settings["combine"])
    whole = readout.reconstruction_errors(*args)
    where = torch.rand(m, nq, generator=torch.Generator().manual_seed(0)) < 0.5
    where[1] = False  # a window with no wanted state
    coded = []
    encode = readout.encode_shared
    monkeypatch.setattr(
        readout, "encode_shared", lambda r, c, k, f, s, w: coded.append(len(s)) or encode(r, c, k, f, s, w)
    )
    part = readout.reconstruction_errors(*args, chunk=4, where=where)
    assert sum(coded) == int(where.sum()) and max(coded) <= 4 + nq
    assert torch.isnan(part[~where]).all()
    torch.testing.assert_close(part[where], whole[where], atol=1e-5, rtol=1e-5)


def test_the_joint_scan_stops_where_uniqueness_is_decided(small_estimator, small_images, monkeypatch):
    """``joint_floor``: ``ambiguity_joint`` as ``max(ambiguity_joint, floor)`` of the full scan, from fewer
    codings (only shifts ≥ guard px from the readings, each pair only while the sum can still be below the cap)."""
    from motionparallax.depth import readout

    est = small_estimator
    frames = list(_sweep(est, small_images))
    stack = est._stack(frames)
    pts, fits = est.grid_points(stack.shape[-1], stack.shape[-2], 24)
    centers = torch.from_numpy(pts[fits]).float()
    sweep = torch.zeros(len(centers), dtype=torch.long)
    reading = track_sweeps(stack, centers, est.retina, est.coder, est.agent, sweep=sweep, **est.settings)
    coded = []
    errors = readout.reconstruction_errors

    def counting(*a, where=None, **k):
        coded.append(a[4].numel() if where is None else int(where.sum()))
        return errors(*a, where=where, **k)

    monkeypatch.setattr(readout, "reconstruction_errors", counting)
    full = est._evidence(stack, centers, reading, sweep)  # sweep_evidence with the checkpoint's settings
    n_full = sum(coded)
    coded.clear()
    floor = float(full.ambiguity_joint.median())  # an untrained coder: its ambiguities lie near 1, on both sides
    joint = est._evidence(stack, centers, reading, sweep, joint_floor=floor)
    assert sum(coded) < n_full
    assert torch.isnan(joint.ambiguity).all() and torch.isnan(joint.ambiguity_median).all()
    torch.testing.assert_close(joint.ambiguity_joint, full.ambiguity_joint.clamp_min(floor), atol=1e-5, rtol=1e-4)
    assert (full.ambiguity_joint > floor).any() and (full.ambiguity_joint < floor).any()  # both sides are seen
    for f in ("vertex_px", "pair_spread_px", "jitter_px", "in_range"):
        torch.testing.assert_close(getattr(joint, f), getattr(full, f))


def test_a_map_fixates_its_points_in_chunks_as_in_one_batch(small_estimator, small_images, monkeypatch):
    """A large map fixates its grid a chunk of points at a time (each fixation keeps its first views' coding for
    its actions): the same map as one batch, to float rounding."""
    from motionparallax.depth import estimator

    est = small_estimator
    frames = list(_sweep(est, small_images))
    whole = est.depth_map(frames, step=32, threshold=0.0)
    monkeypatch.setattr(estimator, "MAP_CHUNK", 7)
    chunked = est.depth_map(frames, step=32, threshold=0.0)
    assert np.isfinite(whole.point_depth_m).sum() >= 8
    np.testing.assert_allclose(chunked.point_depth_m, whole.point_depth_m, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(chunked.point_confidence, whole.point_confidence, atol=1e-3, equal_nan=True)


def test_depth_map_refuses_bad_input(small_estimator, small_images):
    est = small_estimator
    frames = list(_sweep(est, small_images))
    with pytest.raises(ImageError, match="exactly 5"):
        est.depth_map(frames[:4])
    with pytest.raises(ImageError, match="camera is 320×240"):
        est.depth_map([f[:200] for f in frames])
    with pytest.raises(ConfigError, match="grid would be empty"):
        est.depth_map(frames, step=400)
    with pytest.raises(ConfigError, match="whole number"):
        est.depth_map(frames, step=0)
    with pytest.raises(ConfigError, match="no grid point"):
        est.depth_map(frames, step=200)


def test_pybullet_boards_and_their_ground_truth_match_the_projection(small_images):
    pytest.importorskip("pybullet")
    from motionparallax.sources.scene import PyBulletSweeps

    geom = SweepGeometry(Camera.from_fov(160, 120, 60.0), frames=2, baseline=0.1, background_depth=4.0)
    objs = [SceneObject((0.6, 0.5), x=-0.1, y=0.1, depth=1.2), SceneObject((0.7, 0.6), x=0.3, y=-0.15, depth=None)]
    src = PyBulletSweeps(small_images, geom, objects=objs, eye_height=2.0)  # high: no floor in view
    try:
        frames, truth = src.new_scene_with_depth(1.7, np.random.default_rng(0))
    finally:
        src.close()
    assert frames.shape == truth.shape == (2, 120, 160)
    flat = [np.zeros((10, 10), np.float32)] * 2
    planes = [geom.background(flat[0]), *geom.object_planes(objs, flat, depth=1.7)]
    expected = np.stack([render_depth(geom.camera, planes, geom.cam_x(k)) for k in range(2)])
    assert set(np.unique(truth).tolist()) == {np.float32(1.2), np.float32(1.7), np.float32(4.0)}
    assert (truth == expected).mean() > 0.97  # the renderers agree but for a seam of a pixel at the edges


@pytest.mark.slow
def test_evaluation_reports_kept_metrics_and_maps(tmp_path, compose):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from motionparallax.apps.depthmap import run_depthmap
    from motionparallax.apps.evaluate import run_evaluation
    from motionparallax.apps.train import run_training
    from motionparallax.runtime.cli import CONF_DIR

    cfg = compose(
        [
            "task=parallax",
            "train.steps=40",
            "train.log_every=20",
            "train.progress=false",
            "task.depth.calibration_sweeps=2",
            "data.builtin_count=3",
            "data.builtin_size=200",
        ]
    )
    run_training(cfg, tmp_path / "run")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        ev = hcompose(
            "evaluate",
            [
                f"checkpoint={tmp_path / 'run'}",
                "parallax.sweeps_per_depth=1",
                "parallax.random_uniform=2",
                "parallax.confidence_threshold=0.2",
            ],
        )
        m = run_evaluation(ev, tmp_path / "ev")
        maps = hcompose(
            "evaluate",
            [
                f"checkpoint={tmp_path / 'run'}",
                "parallax.map_scenes=1",
                "parallax.map_step=64",
                "parallax.map_threshold=0.3",
                "data.objects=[{size:[0.6,0.5],x:-0.05,y:0.12,depth:1.2},{size:[0.7,0.6],x:0.35,y:-0.15,depth:1.7}]",
            ],
        )
        mm = run_evaluation(maps, tmp_path / "maps")
        # the app on a sweep's frames: the maps, and where a confidence is only a bound
        est = DepthEstimator.from_checkpoint(tmp_path / "run")
        frames = ShiftSweeps(builtin_images(2, 200, seed=4), est.geometry).new_scene(1.4, np.random.default_rng(0))
        for i, f in enumerate(frames):
            cv2.imwrite(str(tmp_path / f"f{i}.png"), np.clip(np.asarray(f) * 255, 0, 255).astype(np.uint8))
        dm = hcompose(
            "depthmap",
            [f"checkpoint={tmp_path / 'run'}", f"frames={tmp_path / 'f*.png'}", f"out={tmp_path / 'dm'}", "step=64"],
        )
        summary = run_depthmap(dm)
    bounded = np.load(tmp_path / "dm" / "bounded.npy")
    conf = np.load(tmp_path / "dm" / "confidence.npy")
    assert bounded.shape == conf.shape == np.load(tmp_path / "dm" / "depth.npy").shape and bounded.dtype == bool
    assert summary["bounded_points"] * 64 * 64 == bounded.sum()
    assert (conf[bounded] < summary["threshold"]).all()
    assert m["depth_confidence_threshold"] == 0.2 and m["n_sweeps"] == {"training": 11, "random": 6}
    for key in ("depth_kept_fraction", "depth_random_kept_fraction"):
        assert 0.0 <= m[key] <= 1.0
    conf = torch.tensor(m["depth_confidence"]["training"])
    kept = conf >= 0.2
    err = torch.tensor(m["depth_errors_m"]["training"]).abs()
    assert m["depth_kept_fraction"] == pytest.approx(kept.float().mean().item())
    if kept.any():
        assert m["depth_max_abs_kept_m"] == pytest.approx(err[kept].max().item(), abs=1e-6)
    assert [r["fraction"] for r in m["depth_sparsification"]["all"]][-1] == 1.0
    assert (tmp_path / "ev" / "depth_sparsification.png").is_file()
    assert mm["depthmap_scenes"] == 1 and mm["depthmap_single_points"] > 0 and mm["depthmap_threshold"] == 0.3
    assert (tmp_path / "maps" / "depth_map.png").is_file()


def test_track_sweeps_codes_only_the_eyes_still_moving(small_estimator, small_images):
    """An eye whose action left q unchanged would see the same views again and make the same greedy move: it is not
    coded for the rest of the pair, and the traces are those of coding every eye at every action."""
    from motionparallax.envs.parallax import carry, first_view, second_view
    from motionparallax.envs.vergence import encode_views

    est = small_estimator
    stack = est._stack(list(_sweep(est, small_images)))
    x0, y0 = est.default_center(320, 240)
    centers = torch.tensor([[x0 + dx, y0 + dy] for dx in (-6.0, -3.0, 0.0, 3.0, 6.0) for dy in (-4.0, 0.0, 4.0)])
    s = est.settings | {"refine": "none", "start_shift": 4.0}
    rows = []
    move = est.agent.move
    # A greedy move that only turns the eye one way (a function of the views, as the policy's): the eyes reach
    # q = 0 at different actions and rest there.
    est.agent.move = lambda pooled: (rows.append(pooled.shape[0]), -move(pooled).abs())[1]
    one = torch.zeros(len(centers), dtype=torch.long)  # every eye on the one sweep
    frames = stack.reshape(1, *stack.shape[-3:])
    reading = track_sweeps(frames, centers, est.retina, est.coder, est.agent, sweep=one, **s)
    b, pairs, steps = reading.trace.shape[0], reading.trace.shape[1], reading.trace.shape[2] - 1
    assert b * steps * pairs > sum(rows) > 0  # some eyes came to rest, and were not coded again
    assert not reading.clamped.any()
    # The specification: every eye coded at every action.
    flat = stack.reshape(-1, *stack.shape[-2:])
    cx, cy = centers[:, 0].clone(), centers[:, 1].clone()
    q = torch.full((b,), float(s["start_shift"]))
    for t in range(pairs):
        index = torch.full((b,), t, dtype=torch.long)
        first = first_view(est.geometry, est.retina, flat, index, cx, cy)
        for i in range(steps):
            second = second_view(est.geometry, est.retina, flat, index, cx, cy, q)
            pooled, _ = encode_views(est.retina, est.coder, s["combine"], torch.cat([first, second]), None)
            q = (q - move(pooled).abs()).clamp(0.0, s["max_shift"])
            assert torch.allclose(q, reading.trace[:, t, i + 1], atol=1e-5), (t, i)
        cx, cy = carry(est.geometry, cx, cy, q)
    est.agent.move = move


@pytest.mark.parametrize("case", ["random", "near_the_floor", "no_far_shift"])
def test_the_pruned_joint_scan_is_the_full_scans_function_of_the_errors(monkeypatch, case):
    """Given the same errors, ``_scan_joint`` equals ``max(_scan(...)[2], floor)`` to the bit: sums close to where
    a shift is dropped, sweeps with no shift ≥ guard px away; and it codes fewer errors."""
    from motionparallax.depth import sweep_confidence as sc

    gen = torch.Generator().manual_seed({"random": 0, "near_the_floor": 1, "no_far_shift": 2}[case])
    b, p, g, floor = 2000, 4, 18, 0.9
    grid = torch.arange(g, dtype=torch.float32) * 2.0
    pair_q = (torch.rand(b, 1, generator=gen) * 34.0).expand(b, p).contiguous()
    if case == "no_far_shift":
        grid = torch.full((g,), 10.0)
        pair_q = torch.full((b, p), 10.0)
    e0 = torch.rand(b, p, generator=gen) * 0.2 + 0.05
    table = torch.rand(b, p, g, generator=gen) * 0.4 + 0.05
    if case == "near_the_floor":  # every shift's errors sum to the readings' / floor, to a few ulps
        table = (e0.sum(1) / floor / p).view(b, 1, 1).expand(b, p, g) * (1 + 1e-7 * torch.randn(b, p, g, generator=gen))
    asked = []

    def errors(frames, reading, shifts, *a, where=None, **k):
        asked.append(shifts.numel() if where is None else int(where.sum()))
        return table.clone() if where is None else torch.where(where, table, torch.full_like(table, float("nan")))

    monkeypatch.setattr(sc, "pair_errors", errors)
    frames = torch.zeros(1, p + 1, 4, 4)
    args = (frames, None, None, None, pair_q, e0, grid, grid.expand(p, g), None, None, "concat", None, 40.0, 3.0)
    full = sc._scan(*args)[2].clamp_min(floor)
    n_full = sum(asked)
    asked.clear()
    joint = sc._scan_joint(*args, floor=floor)
    assert torch.equal(joint, full)
    assert sum(asked) < n_full
    with pytest.raises(ValueError, match="joint_floor"):
        sc._scan_joint(*args, floor=0.0)


@pytest.mark.parametrize("alias", [True, False])
def test_a_minimum_between_the_scans_grid_points_is_seen_at_the_scans_resolution(
    small_estimator, small_images, monkeypatch, alias
):
    """The scan codes the plausible range 2 px apart and the eye settles to a fraction of a pixel, so the reading is
    set against the scan at the grid's resolution: ``e`` at ±1 px about it.  Errors (given) with a second minimum as
    deep and as sharp as the reading's, halfway between two grid points (bars locked one period off): the sweep is
    ambiguous (``u = 0``).  Set against ``e`` at the reading itself, it looked unique (ratio 1/6).  Without that
    minimum the reading stays unique (``u = 1``)."""
    from motionparallax.depth import sweep_confidence as sc

    est = small_estimator
    stack = est._stack(list(_sweep(est, small_images)))
    centers = torch.tensor([est.default_center(320, 240)], dtype=torch.float32)
    reading = track_sweeps(stack, centers, est.retina, est.coder, est.agent, **est.settings)
    own = torch.stack(
        [est.geometry.from_first(reading.pair_shift[:, t], t) for t in range(reading.pair_shift.shape[1])]
    )
    origin = max(sc.q_range(est.cfg.task, est.geometry)[0] - 4.0, 0.0)  # the scan's first grid point (margin 4 px)

    def errors(frames, rd, shifts, *a, where=None, **k):  # e = 0.1 + 0.5·(px to the nearest minimum)
        q = own.T.unsqueeze(-1).to(shifts.device)  # (B, P, 1): each pair's reading, in its own state
        e = 0.1 + 0.5 * (shifts - q).abs()
        if alias:  # minima halfway between the grid's points, ≥ 4 px from the reading
            a_ = origin + 1.0 + 2.0 * torch.round((shifts - origin - 1.0) / 2.0)
            e_alias = torch.where((a_ - q).abs() >= 4.0, 0.1 + 0.5 * (shifts - a_).abs(), torch.full_like(e, 9.0))
            e = torch.minimum(e, e_alias)
        return e if where is None else torch.where(where, e, torch.full_like(e, float("nan")))

    monkeypatch.setattr(sc, "pair_errors", errors)
    ev = est._evidence(stack, centers, reading)
    depth = torch.full((1,), 1.5)
    conf = sc.confidence_from_evidence(ev, depth, est.geometry)
    bound = sc.confidence_bound(ev, depth, est.geometry)
    assert float(bound) > 0  # the spread term leaves something for u to decide
    if alias:  # the grid sees the second minimum 1 px from its bottom, as it sees the reading: e 0.6 on both sides
        assert float(ev.ambiguity_joint) == pytest.approx(1.0, abs=1e-6)
        assert float(conf) == 0.0
        pruned = est._evidence(stack, centers, reading, joint_floor=0.9)  # the map's scan decides the same
        assert float(pruned.ambiguity_joint) == pytest.approx(1.0, abs=1e-6)
    else:  # the nearest shift ≥ 3 px away: e ≥ 1.6 against the reading's 0.6
        assert float(ev.ambiguity_joint) <= 0.6 / 1.6 + 1e-6
        assert float(conf) == pytest.approx(float(bound))
    with pytest.raises(ValueError, match="scan_step/2"):
        sc.sweep_evidence(
            stack, centers, reading, est.retina, est.coder, combine=est.settings["combine"],
            max_shift=est.settings["max_shift"], q_range=sc.q_range(est.cfg.task, est.geometry),
            average_from=est.settings["average_from"], geometry=est.geometry, offsets=(-2.0, 0.0, 2.0),
        )  # fmt: skip
