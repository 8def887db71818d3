"""Natural actor-critic loss: Bhatnagar et al. (2009), algorithm 3, as in table 2.1 of the thesis.

The recurrences of one step ``(s_t, a_t, r_{t+1}, s_{t+1})`` are

    Ĵ_{t+1} = (1 − ξ) Ĵ_t + ξ r_{t+1}                                   average reward
    δ_t     = r_{t+1} − Ĵ_{t+1} + vᵀ f_{t+1} − vᵀ f_t                      TD error
    v_{t+1} = v_t + α δ_t f_t                                              critic
    w_{t+1} = (I − α ψ ψᵀ) w_t + α δ_t ψ                                   natural-gradient estimate
    θ_{t+1} = θ_t (1 − βλ) + β w_{t+1}                                     actor (λ = 0: the thesis)

with the compatible features of the Gibbs policy ``ψ = ∇_θ log π(a_t|s_t) = (e_{a_t} − π(·|s_t)) ⊗ f_t``
(eq. 2.11).  Each ``loss_*`` term returned by :meth:`NaturalActorCriticLoss.forward` is built so that
its gradient is exactly minus the update above: one step of ``torch.optim.SGD(loss.parameters(),
lr=1.0)`` on ``sum(loss_*)`` applies the recurrences.  With a batch of ``B`` transitions the updates are
averaged over the batch (one agent learning from ``B`` eyes at once); ``B = 1`` is the thesis.
:meth:`NaturalActorCriticLoss.update` in native loops is
:class:`~motionparallax.accel.modules.NativeNaturalActorCriticLoss` (:mod:`motionparallax.accel`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import LossModule

from motionparallax.agent.features import FeatureScaler
from motionparallax.agent.policy import GibbsPolicy


class NaturalActorCriticLoss(LossModule):
    """Algorithm 3 of Bhatnagar et al. (2009) as a TorchRL loss.

    Args:
        scaler: the :class:`FeatureScaler` that maps ``"pooled_activity"`` to features ``f``.
        actor: the :class:`GibbsPolicy` (its ``weight`` is ``θ``).
        critic: the critic ``TensorDictModule`` (``ValueOperator``) reading ``"features"``.

    Keyword Args:
        alpha: critic and natural-gradient step size ``α`` (thesis 0.1).
        beta: actor step size ``β`` (thesis 0.01).
        xi: average-reward step size ``ξ`` (thesis 0.01).
        weight_decay: ``λ`` in ``θ ← θ(1 − βλ) + βw`` (thesis 0; the field's MATLAB code uses 0.01).

    Input keys: ``"pooled_activity"``, ``"action"``, ``("next", "pooled_activity")``, ``("next", "reward")``.
    Returns a TensorDict with ``loss_avg_reward``, ``loss_critic``, ``loss_natural``, ``loss_actor`` and the
    detached diagnostics ``td_error``, ``avg_reward``, ``entropy``, ``natural_gradient_norm``.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``set_keys``.

        Attributes:
            pooled_activity: the state's pooled activity. Defaults to ``"pooled_activity"``.
            action: the index of the action taken. Defaults to ``"action"``.
            reward: the reward, read under ``"next"``. Defaults to ``"reward"``.
        """

        pooled_activity: str = "pooled_activity"
        action: str = "action"
        reward: str = "reward"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        scaler: FeatureScaler,
        actor: GibbsPolicy,
        critic: TensorDictModule,
        *,
        alpha: float = 0.1,
        beta: float = 0.01,
        xi: float = 0.01,
        weight_decay: float = 0.0,
    ) -> None:
        super().__init__()
        for name, val in (("alpha", alpha), ("beta", beta), ("xi", xi)):
            if not val > 0:
                raise ValueError(f"agent.{name}={val} must be > 0")
        if weight_decay < 0:
            raise ValueError(f"agent.weight_decay={weight_decay} must be ≥ 0")
        self.scaler, self.actor, self.critic = scaler, actor, critic
        self.alpha, self.beta, self.xi, self.weight_decay = float(alpha), float(beta), float(xi), float(weight_decay)
        self.step_scale = 1.0  # multiplies α, β and ξ: a step-size schedule sets it (see set_step_scale)
        self.natural_gradient = nn.Parameter(torch.zeros_like(actor.weight))  # w
        self.avg_reward = nn.Parameter(torch.zeros(()))  # Ĵ

    def set_step_scale(self, scale: float) -> None:
        """Scale α, β and ξ together, for diminishing step sizes ``α_t = α·c_t`` (as algorithm 3 allows)."""
        if not scale > 0:
            raise ValueError(f"step scale must be > 0, got {scale}")
        self.step_scale = float(scale)

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator: nothing to refresh
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.pooled_activity, k.action, ("next", k.pooled_activity), ("next", k.reward)]

    @property
    def out_keys(self):
        return [
            "loss_avg_reward",
            "loss_critic",
            "loss_natural",
            "loss_actor",
            "td_error",
            "avg_reward",
            "entropy",
            "natural_gradient_norm",
        ]

    def compatible_features(self, features: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``ψ = (e_a − π) ⊗ f`` (eq. 2.11): ``(B, F)``, ``(B,)`` → ``ψ (B, A, F)``, ``π (B, A)``."""
        with torch.no_grad():
            pi = torch.softmax(self.actor(features), -1)
            onehot = torch.nn.functional.one_hot(action.long(), pi.shape[-1]).to(pi.dtype)
        return (onehot - pi).unsqueeze(-1) * features.unsqueeze(-2), pi

    def _value(self, features: torch.Tensor) -> torch.Tensor:
        return self.critic.module(features).squeeze(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        alpha, beta, xi = (c * self.step_scale for c in (self.alpha, self.beta, self.xi))
        with torch.no_grad():
            f = self.scaler(tensordict.get(k.pooled_activity))
            f_next = self.scaler(tensordict.get(("next", k.pooled_activity)))
            f = f.reshape(-1, f.shape[-1])
            f_next = f_next.reshape(-1, f_next.shape[-1])
            action = tensordict.get(k.action).reshape(-1)
            r = tensordict.get(("next", k.reward)).reshape(-1).to(f.dtype)
            j_new = (1 - xi) * self.avg_reward + xi * r.mean()
            v_next = self._value(f_next)
        v_t = self._value(f)
        delta = (r - j_new + v_next - v_t).detach()
        psi, pi = self.compatible_features(f, action)
        w = self.natural_gradient
        w_psi = (psi * w).sum((-2, -1))  # (B,)
        with torch.no_grad():
            w_new = w - alpha * (psi * w_psi.view(-1, 1, 1)).mean(0) + alpha * (psi * delta.view(-1, 1, 1)).mean(0)
        theta = self.actor.weight
        out = TensorDict(
            {
                "loss_avg_reward": 0.5 * xi * (self.avg_reward - r.mean()).pow(2),
                "loss_critic": -alpha * (delta * v_t).mean(),
                "loss_natural": alpha * (0.5 * w_psi.pow(2) - delta * w_psi).mean(),
                "loss_actor": -beta * (theta * w_new).sum() + 0.5 * beta * self.weight_decay * theta.pow(2).sum(),
                "td_error": delta.mean().detach(),
                "avg_reward": j_new.detach(),
                "entropy": -(pi * torch.log(pi.clamp_min(1e-12))).sum(-1).mean(),
                "natural_gradient_norm": w_new.norm(),
            },
            batch_size=[],
        )
        return out

    @torch.no_grad()
    def update(
        self,
        pooled: torch.Tensor,
        action: torch.Tensor,
        next_pooled: torch.Tensor,
        reward: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Apply the recurrences of one step directly, without autograd: the same update as one
        ``SGD(lr=1)`` step on ``sum(loss_*)`` of :meth:`forward` (equal to float rounding; the fused
        training step uses it).  Arguments as :attr:`in_keys` (``(B, F)``, ``(B,)``, ``(B, F)``,
        ``(B, 1)``; ``features``: ``scaler(pooled)`` if the caller has it already); returns the detached
        diagnostics ``td_error``, ``avg_reward``, ``entropy`` and ``natural_gradient_norm``.

        Without forming ``ψ`` (``B × A × F``): ``ψ·w = Σ_a (e_a − π)_a (w_a·f)`` and
        ``mean_b(ψ s_b) = ((e_a − π) s)ᵀ f / B``."""
        alpha, beta, xi = (c * self.step_scale for c in (self.alpha, self.beta, self.xi))
        theta, w = self.actor.weight, self.natural_gradient  # (A, F)
        f = self.scaler(pooled) if features is None else features
        f = f.reshape(-1, f.shape[-1])
        f_next = self.scaler(next_pooled).reshape(-1, f.shape[-1])
        r = reward.reshape(-1).to(f.dtype)
        b = f.shape[0]
        v = self.critic.module.weight[0]  # (F,), a view: updated in place
        j = self.avg_reward.mul_(1 - xi).add_(r.mean(), alpha=xi)  # Ĵ_{t+1}
        delta = r - j + (f_next @ v - f @ v)
        pi = torch.softmax(f @ theta.T, -1)
        e = torch.nn.functional.one_hot(action.reshape(-1).long(), pi.shape[-1]).to(f.dtype) - pi  # (B, A)
        w_psi = (e * (f @ w.T)).sum(-1)  # ψ·w, (B,)
        w.addmm_((e * (delta - w_psi).unsqueeze(-1)).T, f, alpha=alpha / b)  # w_{t+1}
        v.addmv_(f.T, delta, alpha=alpha / b)
        theta.mul_(1 - beta * self.weight_decay).add_(w, alpha=beta)
        return {
            "td_error": delta.mean(),
            "avg_reward": j.clone(),
            "entropy": -(pi * pi.clamp_min(1e-12).log()).sum(-1).mean(),
            "natural_gradient_norm": w.norm(),
        }
