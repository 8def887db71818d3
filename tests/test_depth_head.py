"""The depth head (1–10–1 sigmoid network) and its Levenberg–Marquardt fit."""

import pytest
import torch

from motionparallax.depth.head import DepthHead, _forward_flat, fit_depth_head, flat_parameters, jacobian

F_B = 554.256 * 0.10  # f·b in px·m: q = f·b/d


def test_closed_form_jacobian_matches_autograd():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(31, generator=g, dtype=torch.float64)
    x = torch.randn(17, generator=g, dtype=torch.float64)
    auto = torch.autograd.functional.jacobian(lambda w: _forward_flat(w, x, 10), w)
    torch.testing.assert_close(jacobian(w, x, 10), auto)
    head = DepthHead(10)
    assert flat_parameters(head).numel() == 31


def test_lm_recovers_a_smooth_q_to_depth_curve():
    g = torch.Generator().manual_seed(1)
    d = 1.0 + torch.rand(200, generator=g)
    head = DepthHead(10, generator=g)
    fit = fit_depth_head(head, F_B / d, d, generator=g)
    assert fit.mae_m["test"] < 1e-3 and fit.mae_m["val"] < 1e-3
    probe = torch.linspace(1.05, 1.95, 10)
    est = head((F_B / probe).unsqueeze(-1)).squeeze(-1)
    assert (est - probe).abs().max() < 2e-3
    assert fit.split_sizes == {"train": 140, "val": 30, "test": 30}


def test_early_stopping_on_noisy_data_keeps_the_best_validation_weights():
    g = torch.Generator().manual_seed(2)
    d = 1.0 + torch.rand(150, generator=g)
    q = F_B / d + 0.5 * torch.randn(150, generator=g)
    fit = fit_depth_head(DepthHead(10, generator=g), q, d, max_fail=6, generator=g)
    assert fit.stop_reason in ("validation", "mu_max", "min_grad")
    assert fit.epochs < 1000 and fit.best_epoch <= fit.epochs
    assert fit.mae_m["test"] < 0.05  # noise of 0.5 px ≈ 1–4 cm over 1–2 m


def test_bad_depth_data():
    with pytest.raises(ValueError, match="at least 3"):
        fit_depth_head(DepthHead(), torch.tensor([30.0, 40.0]), torch.tensor([1.0, 1.5]))
    with pytest.raises(ValueError, match="NaN"):
        fit_depth_head(DepthHead(), torch.tensor([30.0, float("nan"), 40, 50]), torch.ones(4))
    with pytest.raises(ValueError, match="4 eye rotations but 3"):
        fit_depth_head(DepthHead(), torch.ones(4), torch.ones(3))


def test_the_inverse_head_recovers_the_geometry_and_keeps_its_bounds():
    from motionparallax.depth.head import InverseDepthHead, fit_head, fit_inverse_head, head_from_state, input_dtype

    # A sideways step of 10 cm seen with f = 554 px: q = f·b/Z, plus an eye that reads 0.3 px short, plus noise.
    g = torch.Generator().manual_seed(0)
    z = (torch.arange(1.0, 2.01, 0.1, dtype=torch.float64)).repeat(20)
    q = 55.4 / z - 0.3 + 0.05 * torch.randn(z.numel(), generator=g, dtype=torch.float64)
    head = InverseDepthHead()
    fit = fit_inverse_head(head, q, z)
    assert float(head.slope) == pytest.approx(1 / 55.4, rel=0.01) and float(head.intercept) == pytest.approx(
        0.3 / 55.4, abs=0.002
    )
    assert fit.mae_m["train"] < 0.002 and fit.stop_reason == "least_squares"
    # Between the fitted depths it reads the geometry: no bend.
    zs = torch.linspace(1.0, 2.0, 41, dtype=torch.float64)
    read = head((55.4 / zs - 0.3).unsqueeze(-1)).squeeze(-1)
    assert float((read - zs).abs().max()) < 0.003
    # A reading beyond the eye's reach reads as a bound (half the nearest, twice the farthest depth fitted).
    assert head(torch.tensor([[0.0], [-5.0], [500.0]], dtype=torch.float64)).reshape(-1).tolist() == pytest.approx(
        [4.0, 4.0, 0.5]
    )
    # Rebuilt from its state; float32 readings in, float32 depths out; fit_head picks the least squares.
    again = head_from_state(head.state_dict(), hidden=10)
    assert isinstance(again, InverseDepthHead) and input_dtype(again) == torch.float64
    assert again(torch.tensor([[30.0]])).dtype == torch.float32
    other = InverseDepthHead()
    fit_head(other, q, z, max_epochs=3)
    assert torch.equal(other.slope, head.slope)
    net = head_from_state(DepthHead(10).state_dict(), hidden=10)
    assert isinstance(net, DepthHead) and input_dtype(net) == torch.float32
    with pytest.raises(ValueError, match="depth ≤ 0"):
        fit_inverse_head(InverseDepthHead(), q, -z)


def test_the_readings_a_head_calibrates_stay_within_those_it_was_fitted_on():
    """``head_q_range``: the readings a head maps into the training depths.  A network fitted on the 7 cm step's
    shifts at 1–2 m calibrates 19.4–38.8 px; asked only where it was fitted, it never stretches to the grid's end
    where it goes flat; a head that reads no training depth anywhere calibrates nothing."""
    from motionparallax.depth.head import InverseDepthHead, head_q_range

    g = torch.Generator().manual_seed(0)
    fb = 554.256 * 0.07
    d = torch.arange(1.0, 2.001, 0.05, dtype=torch.float64).repeat(4)
    q = fb / d + 0.05 * torch.randn(d.numel(), generator=g, dtype=torch.float64)
    head = DepthHead(10, generator=g)
    fit_depth_head(head, q, d, generator=g)
    lo, hi = head_q_range(head, 1.0, 2.0, 80.0, fitted=(float(q.min()), float(q.max())))
    assert float(q.min()) <= lo and hi <= float(q.max())
    assert lo == pytest.approx(fb / 2.0, abs=0.5) and hi == pytest.approx(fb / 1.0, abs=0.5)
    line = InverseDepthHead()  # 1/Z = q/(f·b): its line holds beyond the readings it was fitted on
    line.slope.fill_(1 / fb)
    line.intercept.fill_(0.0)
    assert head_q_range(line, 1.0, 2.0, 80.0, fitted=(25.0, 30.0)) == pytest.approx((fb / 2.0, fb / 1.0), abs=0.05)
    far = InverseDepthHead()
    far.intercept.fill_(1 / 5.0)  # reads 5 m whatever the eye
    assert head_q_range(far, 1.0, 2.0, 80.0) is None
