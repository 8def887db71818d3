"""The NAC loss stepped with plain SGD (lr = 1) must reproduce algorithm 3's recurrences exactly."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from motionparallax.agent.nac import NaturalActorCriticLoss
from motionparallax.agent.policy import make_agent


def direct_algorithm3(f, f_next, a, r, theta, v, w, J, alpha, beta, xi, lam):
    """Table 2.1, one step, written out in NumPy (float64), batch averaged."""
    logits = f @ theta.T
    pi = np.exp(logits - logits.max(-1, keepdims=True))
    pi /= pi.sum(-1, keepdims=True)
    J_new = (1 - xi) * J + xi * r.mean()
    delta = r - J_new + f_next @ v - f @ v
    v_new = v + alpha * (delta[:, None] * f).mean(0)
    psi = (np.eye(theta.shape[0])[a] - pi)[:, :, None] * f[:, None, :]  # (B, A, F)
    psi_w = (psi * w).sum((1, 2))
    w_new = w - alpha * (psi * psi_w[:, None, None]).mean(0) + alpha * (psi * delta[:, None, None]).mean(0)
    theta_new = theta * (1 - beta * lam) + beta * w_new
    return theta_new, v_new, w_new, J_new


@pytest.mark.parametrize("how", ["sgd", "update"])
@pytest.mark.parametrize("batch,lam", [(1, 0.0), (4, 0.01)])
def test_sgd_steps_reproduce_algorithm_3(batch, lam, how):
    """Both ways of stepping the loss — SGD on forward's loss terms, and the closed-form ``update`` the
    fused training step uses — give table 2.1's recurrences."""
    torch.manual_seed(0)
    n_feat, n_act = 6, 3
    scaler, gibbs, policy, critic = make_agent(n_feat, n_act, feature_scaling="none", init_std=0.3)
    loss = NaturalActorCriticLoss(scaler, gibbs, critic, alpha=0.1, beta=0.01, xi=0.01, weight_decay=lam).double()
    with torch.no_grad():
        loss.natural_gradient.normal_()
        loss.avg_reward.fill_(-0.3)
    opt = torch.optim.SGD(loss.parameters(), lr=1.0)
    theta = gibbs.weight.detach().numpy().copy()
    v = critic.module.weight.detach().numpy()[0].copy()
    w = loss.natural_gradient.detach().numpy().copy()
    J = loss.avg_reward.item()
    rng = np.random.default_rng(1)
    for _ in range(25):
        f, f_next = rng.normal(size=(batch, n_feat)), rng.normal(size=(batch, n_feat))
        a, r = rng.integers(n_act, size=batch), -rng.random(batch)
        td = TensorDict(
            {
                "pooled_activity": torch.from_numpy(f),
                "action": torch.from_numpy(a),
                "next": {"pooled_activity": torch.from_numpy(f_next), "reward": torch.from_numpy(r).unsqueeze(-1)},
            },
            batch_size=[batch],
        )
        if how == "sgd":
            out = loss(td)
            total = sum(v_ for k, v_ in out.items() if k.startswith("loss_"))
            opt.zero_grad()
            total.backward()
            opt.step()
        else:
            diag = loss.update(td["pooled_activity"], td["action"], td["next", "pooled_activity"], td["next", "reward"])
        theta, v, w, J = direct_algorithm3(f, f_next, a, r, theta, v, w, J, 0.1, 0.01, 0.01, lam)
        np.testing.assert_allclose(gibbs.weight.detach().numpy(), theta, atol=1e-6)
        np.testing.assert_allclose(critic.module.weight.detach().numpy()[0], v, atol=1e-6)
        np.testing.assert_allclose(loss.natural_gradient.detach().numpy(), w, atol=1e-6)
        assert abs(loss.avg_reward.item() - J) < 1e-6
    if how == "update":
        assert set(diag) == {"td_error", "avg_reward", "entropy", "natural_gradient_norm"}
        assert abs(diag["avg_reward"].item() - J) < 1e-6
        return
    assert set(out.keys()) >= {"loss_actor", "loss_critic", "loss_natural", "loss_avg_reward", "td_error", "entropy"}
    assert not out["td_error"].requires_grad and not out["entropy"].requires_grad


def test_compatible_features_are_grad_log_pi():
    torch.manual_seed(3)
    scaler, gibbs, policy, critic = make_agent(5, 4, feature_scaling="none", init_std=0.5)
    loss = NaturalActorCriticLoss(scaler, gibbs, critic)
    f = torch.randn(1, 5)
    a = torch.tensor([2])
    psi, _ = loss.compatible_features(f, a)
    logp = torch.log_softmax(gibbs(f), -1)[0, 2]
    (g,) = torch.autograd.grad(logp, gibbs.weight)
    torch.testing.assert_close(psi[0], g)


def test_bad_coefficients_fail_clearly():
    scaler, gibbs, policy, critic = make_agent(3, 2)
    with pytest.raises(ValueError, match="agent.alpha=0"):
        NaturalActorCriticLoss(scaler, gibbs, critic, alpha=0.0)
    with pytest.raises(ValueError, match="weight_decay"):
        NaturalActorCriticLoss(scaler, gibbs, critic, weight_decay=-1.0)


def test_policy_samples_by_default_and_is_greedy_only_when_asked():
    # Training calls the policy with no exploration context: it must sample from π (the NAC's compatible
    # features assume it), while evaluation asks for the mode.
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(0)
    scaler, gibbs, policy, critic = make_agent(4, 5, feature_scaling="none", init_std=0.0)
    td = TensorDict({"pooled_activity": torch.zeros(2000, 4)}, batch_size=[2000])
    counts = torch.bincount(policy(td)["action"], minlength=5)
    assert (counts > 300).all(), counts  # uniform π: about 400 each
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert policy(td)["action"].unique().numel() == 1


def test_the_mode_readout_is_the_most_probable_move_and_the_mean_the_expected_one():
    from motionparallax.agent.policy import greedy_move

    moves = torch.tensor([-0.5, 0.0, 0.5, 2.0])
    # π = (0.4, 0.2, 0.4 − ε, ε): the mode jumps a half pixel, the mean stays nearly put (the near-fixation case)
    p = torch.tensor([[0.4, 0.2, 0.39, 0.01], [0.0, 0.0, 0.0, 1.0]]).clamp_min(1e-12)
    logits = p.log() + 3.0  # any offset: π is the softmax
    assert greedy_move(logits, moves, "mode").tolist() == [-0.5, 2.0]
    mean = greedy_move(logits, moves, "mean")
    torch.testing.assert_close(mean, (p / p.sum(-1, keepdim=True)) @ moves)
    assert abs(mean[0].item()) < 0.03 and mean[1].item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="agent.readout='median'"):
        greedy_move(logits, moves, "median")
