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
