"""Cue fusion (depth/fusion.py) on synthetic readings whose noise is known."""

import math

import pytest
import torch

from motionparallax.depth.fusion import REJECTED_MIN, CueFusion, _features, _fit_cue, fit_fusion


def readings(n, sigmas, seed, conf_of_sigma=None):
    """``n`` depths in 1–2 m read by cues with noise ``sigmas`` (each a float or an (n,) tensor)."""
    g = torch.Generator().manual_seed(seed)
    truth = 1.0 + torch.rand(n, generator=g, dtype=torch.float64)
    cols, confs = [], []
    for s in sigmas:
        s = torch.as_tensor(s, dtype=torch.float64).expand(n)
        cols.append(truth + s * torch.randn(n, generator=g, dtype=torch.float64))
        confs.append(conf_of_sigma(s) if conf_of_sigma else torch.full((n,), 0.5, dtype=torch.float64))
    return torch.stack(cols, 1), torch.stack(confs, 1), truth


def test_fusion_recovers_the_better_cue_and_beats_both():
    depth, conf, truth = readings(4000, [0.01, 0.04], seed=0)
    fusion = CueFusion(["stereo", "parallax"])
    report = fit_fusion(fusion, depth, conf, truth)
    # The fitted variances are the known ones (a Student-t scale of Gaussian data is a fixed fraction of σ): their ratio
    # is what the weights use, and it is 1/16.
    w = fusion(depth, conf).weights.mean(0)
    assert w[0] == pytest.approx(16 / 17, abs=0.02)
    depth2, conf2, truth2 = readings(4000, [0.01, 0.04], seed=1)  # new readings, the fit's weights
    fused = fusion(depth2, conf2)
    mae = lambda d: float((d.double() - truth2).abs().mean())  # noqa: E731
    assert mae(fused.depth_m) < mae(depth2[:, 0]) < mae(depth2[:, 1])
    assert mae(fused.depth_m) == pytest.approx(0.01 * 4 / math.sqrt(17) * math.sqrt(2 / math.pi), rel=0.06)
    assert (fused.leaned_on == 0).all()
    assert report["cues"]["stereo"]["mae_m"] < report["cues"]["parallax"]["mae_m"]


def test_fusion_follows_confidence_when_a_cue_goes_blind():
    # Cue 0's noise depends on the scene: 5 mm where its confidence is high, 20 cm where it is ~0 (a texture that
    # cue cannot see); cue 1 always reads with 2 cm.  Fitted on one set, judged on another.
    def noise(seed):
        g = torch.Generator().manual_seed(seed)
        blind = torch.rand(3000, generator=g) < 0.3
        return torch.where(blind, 0.2, 0.005).double(), blind

    s0, _ = noise(0)
    conf = lambda s: torch.where(s > 0.1, 0.01, 0.9).double()  # noqa: E731
    fusion = CueFusion(["looming", "parallax"])
    g = torch.Generator().manual_seed(5)
    truth = 1 + torch.rand(3000, generator=g, dtype=torch.float64)
    depth = torch.stack([truth + s0 * torch.randn(3000, generator=g), truth + 0.02 * torch.randn(3000, generator=g)], 1)
    fit_fusion(fusion, depth, torch.stack([conf(s0), torch.full_like(s0, 0.5)], 1), truth)

    s1, blind = noise(1)
    truth = 1 + torch.rand(3000, generator=g, dtype=torch.float64)
    depth = torch.stack([truth + s1 * torch.randn(3000, generator=g), truth + 0.02 * torch.randn(3000, generator=g)], 1)
    out = fusion(depth, torch.stack([conf(s1), torch.full_like(s1, 0.5)], 1))
    assert (out.leaned_on[blind] == 1).float().mean() > 0.99
    assert (out.leaned_on[~blind] == 0).float().mean() > 0.99
    err = (out.depth_m.double() - truth).abs()
    for cls in (blind, ~blind):  # within 10 % of the best single cue in each class, never worse overall
        best = min(float((depth[cls, c] - truth[cls]).abs().mean()) for c in range(2))
        assert float(err[cls].mean()) <= 1.1 * best
    # The fused confidence is calibrated: the confident half errs less than the rest.
    hi = out.confidence >= out.confidence.median()
    assert err[hi].mean() < err[~hi].mean()


def test_missing_readings_get_no_weight():
    fusion = CueFusion(["stereo", "parallax", "looming"])
    depth = torch.tensor([[1.0, float("nan"), 1.2], [float("nan")] * 3])
    conf = torch.tensor([[0.5, 0.9, 0.5], [0.5, 0.5, 0.5]])
    out = fusion(depth, conf)
    assert out.weights[0, 1] == 0 and out.depth_m[0] == pytest.approx(1.1)
    assert math.isnan(out.depth_m[1]) and out.leaned_on[1] == -1 and out.confidence[1] == 0


def test_bad_shapes_and_too_few_readings_name_the_problem():
    fusion = CueFusion(["stereo", "parallax"])
    with pytest.raises(ValueError, match=r"need both \(N, 2\)"):
        fusion(torch.zeros(4, 3), torch.zeros(4, 3))
    depth = torch.tensor([[1.0, float("nan")]] * 5)
    with pytest.raises(ValueError, match="cue 'parallax': 0 finite calibration readings"):
        fit_fusion(fusion, depth, torch.ones(5, 2), torch.ones(5))
    with pytest.raises(ValueError, match="distinct cue names"):
        CueFusion(["stereo", "stereo"])


def test_cue_conflict_set_is_reproducible_and_blinds_the_lateral_cues():
    import numpy as np

    from motionparallax.sources.cue_conflict import CLASSES, cue_conflict_set
    from motionparallax.sources.images import builtin_images

    photos = builtin_images(count=3, size=96)
    kw = dict(per_class=2, depth_range=(1.0, 2.0), object_size=(1.0, 0.75), seed=3)
    a, b = cue_conflict_set(photos, **kw), cue_conflict_set(photos, **kw)
    assert [c.klass for c in a] == [k for k in CLASSES for _ in range(2)]
    assert all(np.array_equal(x.texture, y.texture) and x.depth == y.depth for x, y in zip(a, b))
    by = {c.klass: c for c in a}
    hz = by["horizontal"].texture
    assert np.abs(np.diff(hz, axis=1)).max() == 0 and hz.std(axis=0).max() > 0.05  # varies along y only
    bars = by["bars"].texture
    assert np.abs(np.diff(bars, axis=0)).max() == 0 and set(np.unique(bars)) == {np.float32(0.2), np.float32(0.8)}
    assert by["low_contrast"].texture.std() < 0.12 * by["photo"].texture.std() + 0.02
    assert by["small"].object_size[0] < 0.3
    assert all(c.depth <= 1.1 for c in a if c.klass == "near") and all(c.depth >= 1.9 for c in a if c.klass == "far")
    with pytest.raises(ValueError, match="unknown: choose from"):
        cue_conflict_set(photos, **{**kw, "classes": ["stripes"]})


def test_fusion_learns_that_a_cue_errs_more_far_away():
    # Cue 0 reads an image motion ∝ 1/Z with a fixed error: its depth error grows as Z²; cue 1 errs 1.5 cm anywhere.
    def make(seed):
        g = torch.Generator().manual_seed(seed)
        truth = 1.0 + torch.rand(4000, generator=g, dtype=torch.float64)
        d0 = truth + 0.004 * truth**2 * torch.randn(4000, generator=g, dtype=torch.float64)
        d1 = truth + 0.015 * torch.randn(4000, generator=g, dtype=torch.float64)
        return torch.stack([d0, d1], 1), torch.full((4000, 2), 0.5, dtype=torch.float64), truth

    fusion = CueFusion(["stereo", "parallax"])
    report = fit_fusion(fusion, *make(0))
    assert report["cues"]["stereo"]["log_var_depth"] == pytest.approx(4.0, abs=0.4)
    assert abs(report["cues"]["parallax"]["log_var_depth"]) < 0.4
    depth, conf, truth = make(1)
    out = fusion(depth, conf)
    near, far = truth < 1.2, truth > 1.9
    assert out.weights[near, 0].mean() > 0.85 and out.weights[far, 0].mean() < 0.6  # σ₀: 4–5 mm near, 14–16 mm far


def test_a_rejected_reading_has_no_weight_while_another_cue_reads():
    fusion = CueFusion(["stereo", "looming"])
    depth = torch.tensor([[3.0, 1.5], [3.0, 1.5]])
    conf = torch.tensor([[0.0, 0.2], [0.0, 0.0]])  # row 0: stereo rejected itself; row 1: both did
    out = fusion(depth, conf)
    assert out.weights[0].tolist() == [0.0, 1.0] and out.depth_m[0] == pytest.approx(1.5)
    assert out.weights[1].sum() == pytest.approx(1.0) and 1.5 < out.depth_m[1] < 3.0  # the variance model decides


def test_a_confident_gross_error_is_outvoted_by_two_agreeing_cues():
    fusion = CueFusion(["stereo", "parallax", "looming"])
    fusion.log_var_bias.fill_(2 * math.log(0.01))  # every reading predicted to err by 1 cm
    fusion.log_var_slope.zero_()
    depth = torch.tensor([[1.40, 1.50, 1.51], [1.50, 1.49, 1.51], [1.40, 1.50, float("nan")]])
    out = fusion(depth, torch.full((3, 3), 0.5))
    assert out.weights[0, 0] == 0 and out.depth_m[0] == pytest.approx(1.505, abs=1e-4)  # stereo 10 σ off: out
    assert (out.weights[1] > 0.3).all()  # agreement: all three kept
    assert out.weights[2, :2].tolist() == pytest.approx([0.5, 0.5])  # two cues: no vote, the variances decide


def test_fusion_learns_that_a_cue_errs_more_at_both_ends_of_the_range(monkeypatch):
    # Cue 0 errs 3 mm in the middle of 1–2 m and ~15 mm at both ends (log σ² quadratic in log Z); cue 1 errs 8 mm
    # anywhere.  A power of Z cannot say that; the curvature term can, and the fusion follows it.
    import motionparallax.depth.fusion as fusion_module

    def make(seed):
        g = torch.Generator().manual_seed(seed)
        truth = 1.0 + torch.rand(6000, generator=g, dtype=torch.float64)
        u = (torch.log(truth) - math.log(math.sqrt(2.0))) / math.log(math.sqrt(2.0))  # −1 at 1 m, 0, +1 at 2 m
        s0 = 0.003 * torch.exp(1.6 * u**2)
        d0 = truth + s0 * torch.randn(6000, generator=g, dtype=torch.float64)
        d1 = truth + 0.008 * torch.randn(6000, generator=g, dtype=torch.float64)
        return torch.stack([d0, d1], 1), torch.full((6000, 2), 0.5, dtype=torch.float64), truth, u

    fusion = CueFusion(["stereo", "parallax"])
    report = fit_fusion(fusion, *make(0)[:3])
    assert report["log_depth_center"] == pytest.approx(2 * math.log(2) - 1, abs=0.01)  # the mean log Z over 1–2 m
    h = {c: report["cues"][c]["log_var_curvature"] for c in ("stereo", "parallax")}
    assert h["stereo"] == pytest.approx(3.2 / math.log(math.sqrt(2.0)) ** 2, rel=0.15) and abs(h["parallax"]) < 5
    depth, conf, truth, u = make(1)
    out = fusion(depth, conf)
    middle, ends = u.abs() < 0.3, u.abs() > 0.8
    assert out.weights[middle, 0].mean() > 0.8 and out.weights[ends, 0].mean() < 0.45
    # The same fit with a power of Z only (the curvature's input held at 0, so h stays 0) fuses worse.
    full = fusion_module._features
    monkeypatch.setattr(fusion_module, "_features", lambda d, k, f: full(d, k, f) * torch.tensor([1.0, 1.0, 0.0]))
    flat = CueFusion(["stereo", "parallax"])
    fit_fusion(flat, *make(0)[:3])
    assert flat.log_var_curvature.abs().sum() == 0
    mae = lambda d: float((d.double() - truth).abs().mean())  # noqa: E731
    assert mae(out.depth_m) < 0.97 * mae(flat(depth, conf).depth_m)
    monkeypatch.undo()
    # A reading far outside the calibrated depths (a gross error) is trusted less than the power of Z alone says.
    lv = lambda d: fusion.log_variance(torch.tensor([[d, 1.5]]), torch.full((1, 2), 0.5))[0, 0]  # noqa: E731
    assert float(lv(6.0) - lv(2.0)) > float(fusion.log_var_depth[0]) * math.log(3.0) + 20


def test_the_curvature_is_never_negative():
    # Cue 0 errs 15 mm in the middle and less toward both ends: a negative h would trust its readings the more the
    # farther outside the calibrated depths they lie; the fit holds h at 0 instead.
    g = torch.Generator().manual_seed(4)
    truth = 1.0 + torch.rand(4000, generator=g, dtype=torch.float64)
    u = (torch.log(truth) - math.log(math.sqrt(2.0))) / math.log(math.sqrt(2.0))
    d0 = truth + 0.015 * torch.exp(-1.2 * u**2) * torch.randn(4000, generator=g, dtype=torch.float64)
    d1 = truth + 0.01 * torch.randn(4000, generator=g, dtype=torch.float64)
    fusion = CueFusion(["stereo", "parallax"])
    report = fit_fusion(fusion, torch.stack([d0, d1], 1), torch.full((4000, 2), 0.5, dtype=torch.float64), truth)
    assert report["cues"]["stereo"]["log_var_curvature"] == 0.0 and fusion.log_var_curvature[0] == 0
    x = _features(torch.stack([d0, d1], 1), torch.full((4000, 2), 0.5, dtype=torch.float64), fusion)[:, 0]
    assert _fit_cue(d0 - truth, x, 4.0, 200)[3] < -3  # what a free fit would have made of it


def test_a_fusion_saved_before_the_curvature_term_loads_as_it_was():
    fusion = CueFusion(["stereo", "parallax", "looming"])
    with torch.no_grad():
        fusion.log_var_bias.copy_(torch.tensor([-9.0, -8.0, -10.0], dtype=torch.float64))
        fusion.log_var_depth.copy_(torch.tensor([4.0, 3.0, 2.0], dtype=torch.float64))
    new_keys = ("log_var_curvature", "log_depth_center", "prior_mean", "prior_var", "rejected_log_var")
    old = {k: v for k, v in fusion.state_dict().items() if k not in new_keys}
    loaded = CueFusion(["stereo", "parallax", "looming"])
    with torch.no_grad():
        loaded.log_var_curvature.fill_(7.0)  # whatever was there: an old fusion has none
    loaded.load_state_dict(old)
    assert loaded.log_var_curvature.abs().sum() == 0 and torch.isinf(loaded.prior_var)  # and no depth prior
    assert torch.isnan(loaded.rejected_log_var).all()  # and no model of rejected readings
    depth = torch.tensor([[1.2, 1.25, 1.21], [1.9, 1.8, 1.95]])
    conf = torch.full((2, 3), 0.4)
    out = loaded(depth, conf)
    assert torch.equal(out.depth_m, fusion(depth, conf).depth_m) and out.prior_weight.abs().sum() == 0
    # and as the code before the depth prior fused it (eb73043's fusion.py on this state, bit for bit), rejected
    # readings and a missing one included
    depth = torch.tensor([[1.2, 1.25, 1.21], [1.9, 1.8, 1.95], [1.4, 1.5, float("nan")], [1.3, 1.6, 1.1]])
    conf = torch.tensor([[0.4, 0.4, 0.4], [0.4, 0.4, 0.4], [0.0, 0.0, 0.2], [0.0, 0.0, 0.0]])
    out = loaded(depth, conf)
    before = [float.fromhex(h) for h in ("0x1.3608e2p+0", "0x1.ef377ap+0", "0x1.6df4b0p+0", "0x1.248d62p+0")]
    before_std = [float.fromhex(h) for h in ("0x1.6999fap-7", "0x1.36e66ap-6", "0x1.27f8a4p-1", "0x1.b6f32ap-3")]
    assert out.depth_m.tolist() == before and out.std_m.tolist() == before_std


def test_the_depth_prior_pulls_only_where_every_cue_rejects_its_reading():
    # Two cues read 1–2 m to 1 and 1.5 cm with confidence 0.8; on a quarter of the scenes both reject their reading
    # (confidence 0) and err by ~40 cm.  The calibration depths' mean and variance make the prior (μ₀ 1.5 m, σ₀ 29 cm).
    def make(seed, n=4000):
        g = torch.Generator().manual_seed(seed)
        truth = 1.0 + torch.rand(n, generator=g, dtype=torch.float64)
        blind = torch.rand(n, generator=g) < 0.25
        sig = torch.where(blind.unsqueeze(1), 0.4, torch.tensor([[0.01, 0.015]], dtype=torch.float64))
        depth = truth.unsqueeze(1) + sig * torch.randn(n, 2, generator=g, dtype=torch.float64)
        conf = torch.where(blind.unsqueeze(1), 0.0, 0.8).expand(n, 2).double()
        return depth, conf, truth, blind

    fusion, without = CueFusion(["stereo", "parallax"]), CueFusion(["stereo", "parallax"])
    report = fit_fusion(fusion, *make(0)[:3])
    fit_fusion(without, *make(0)[:3], prior=False)
    assert report["prior_mean_m"] == pytest.approx(1.5, abs=0.02) and report["prior_std_m"] == pytest.approx(
        1 / math.sqrt(12), abs=0.01
    )
    assert torch.isinf(without.prior_var)
    depth, conf, truth, blind = make(1)
    out, plain = fusion(depth, conf), without(depth, conf)
    assert torch.equal(fusion(depth, conf, prior=False).depth_m, plain.depth_m)  # the same variances, no prior
    assert torch.allclose(out.weights, plain.weights)  # the cues' shares are the cues' alone
    # Confident scenes: moved by about 10⁻³ of the distance to μ₀ (≤ 0.5 mm here), the prior's share as small.
    moved = (out.depth_m - plain.depth_m).double().abs()[~blind]
    assert float(moved.max()) < 5e-4 and float(out.prior_weight[~blind].max()) < 2e-3
    # Where both rejected: the posterior mean errs far less than the blend of the two rejected readings.
    mae = lambda d, rows: float((d.double() - truth)[rows].abs().mean())  # noqa: E731
    assert mae(out.depth_m, blind) < 0.9 * mae(plain.depth_m, blind)  # 0.17 against 0.21 m
    assert float(out.prior_weight[blind].median()) > 0.3
    assert mae(out.depth_m, ~blind) < mae(plain.depth_m, ~blind) + 1e-5


def test_rejected_readings_get_a_variance_model_of_their_own():
    # Two cues read confidently with σ = 1 cm / k (k in 0.05–1).  Where both reject (5 % of the scenes, k = 0) cue 0
    # still reads within 5 cm, cue 1 by 50 cm: populations the confident model's trend in log k does not reach (it
    # extrapolates both to the same large σ, and the blend errs by ~20 cm).
    def make(seed, n=3000):
        g = torch.Generator().manual_seed(seed)
        truth = 1.0 + torch.rand(n, generator=g, dtype=torch.float64)
        blind = torch.rand(n, generator=g) < 0.05
        k = 0.05 + 0.95 * torch.rand(n, 2, generator=g, dtype=torch.float64)
        sig = torch.where(blind.unsqueeze(1), torch.tensor([[0.05, 0.5]], dtype=torch.float64), 0.01 / k)
        depth = truth.unsqueeze(1) + sig * torch.randn(n, 2, generator=g, dtype=torch.float64)
        return depth, torch.where(blind.unsqueeze(1), 0.0, k), truth, blind

    fusion = CueFusion(["stereo", "looming"])
    report = fit_fusion(fusion, *make(0)[:3])
    assert [report["cues"][c]["rejected_readings"] for c in fusion.cues] == [int(make(0)[3].sum())] * 2
    # the two rejected populations' own spreads: σ' at 1.5 m within 25 % of 5 and 50 cm (the Student-t scale of
    # Gaussian data is a little below σ)
    x = _features(torch.full((1, 2), 1.5), torch.zeros(1, 2), fusion)[0]
    sig = [float(torch.exp(0.5 * (r[0] + (x[i] * r[1:]).sum()))) for i, r in enumerate(fusion.rejected_log_var)]
    assert sig[0] == pytest.approx(0.05, rel=0.25) and sig[1] == pytest.approx(0.5, rel=0.25)
    assert (fusion.rejected_log_var[:, 1] == 0).all()  # no confidence term: every one of them has k = 0
    depth, conf, truth, blind = make(1)
    out = fusion(depth, conf)
    extrapolated = CueFusion(["stereo", "looming"])
    extrapolated.load_state_dict(fusion.state_dict())
    extrapolated.rejected_log_var.fill_(float("nan"))  # what a fusion of before session 22 does
    old = extrapolated(depth, conf)
    mae = lambda d, rows: float((d.double() - truth)[rows].abs().mean())  # noqa: E731
    assert mae(out.depth_m, blind) < 1.1 * mae(depth[:, 0], blind)  # it leans on the cue that still reads
    assert float(out.weights[blind, 0].mean()) > 0.9
    assert mae(out.depth_m, blind) < 0.3 * mae(old.depth_m, blind)  # 3.8 against 20.8 cm
    assert torch.equal(out.depth_m[~blind], old.depth_m[~blind])  # confident readings: the model is not asked
    # too few rejected readings in calibration: no model, the confident one extrapolates
    few = make(0)
    keep = ~few[3] | (torch.arange(3000) < 30)
    sparse = CueFusion(["stereo", "looming"])
    fit_fusion(sparse, few[0][keep], few[1][keep], few[2][keep])
    assert int((few[3] & keep).sum()) < REJECTED_MIN and torch.isnan(sparse.rejected_log_var).all()
    # one cue with a model, one without: each of its rejected readings asks its own cue's
    mixed = CueFusion(["stereo", "looming"])
    mixed.load_state_dict(fusion.state_dict())
    mixed.rejected_log_var[1] = float("nan")
    d, k = torch.tensor([[1.4, 1.6]]), torch.zeros(1, 2)
    assert mixed.log_variance(d, k)[0, 0] == fusion.log_variance(d, k)[0, 0]
    assert mixed.log_variance(d, k)[0, 1] == extrapolated.log_variance(d, k)[0, 1]
