"""The agent's networks: a linear Gibbs (softmax) policy (eq. 2.10) and a linear critic ``V(s) = vᵀf``,
wrapped as TorchRL modules that read the pooled activity from a tensordict.

``make_agent`` returns ``(scaler, gibbs, policy, critic)``: ``policy`` is a ``ProbabilisticActor`` that turns
``"pooled_activity"`` into ``"features"``, ``"logits"``, a sampled ``"action"`` (an index into the
action set) and its log-probability; ``critic`` is a ``ValueOperator`` writing ``"state_value"``.
"""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator

from motionparallax.agent.features import FeatureScaler


class GibbsPolicy(nn.Module):
    """Logits ``θ f`` of the softmax policy of eq. 2.10, with ``φ_{s,a} = e_a ⊗ f_s``.

    Shape: ``(*B, F)`` features → ``(*B, A)`` logits; ``weight`` is ``θ`` as an ``(A, F)`` matrix.
    """

    def __init__(
        self, n_features: int, n_actions: int, *, init_std: float = 0.01, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(init_std * torch.randn(n_actions, n_features, generator=generator))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features @ self.weight.T


READOUTS = ("mode", "mean")


def greedy_move(logits: torch.Tensor, moves: torch.Tensor, readout: str = "mode") -> torch.Tensor:
    """The eye's move (px) when it acts without exploring: ``(*B, A)`` logits and the ``(A,)`` moves of the action
    set → ``(*B,)``.

    ``mode``: the most probable action's move (the thesis' greedy policy).  ``mean``: the policy's expected move
    ``Σ_a π(a|s) m_a``, a sub-pixel move between the action set's.  Where the pooled activity cannot tell on which
    side of fixation the eye is (within ~0.5 px), the mode moves a whole action one way and the next step back,
    and the eye oscillates about the target; the mean of a nearly even π there stays put.
    """
    if readout == "mode":
        return moves[logits.argmax(-1)]
    if readout == "mean":
        return torch.softmax(logits, -1) @ moves.to(logits.dtype)
    raise ValueError(f"agent.readout={readout!r}: choose one of {', '.join(READOUTS)}")


class LinearCritic(nn.Module):
    """``V(s) = vᵀ f_s``. Shape: ``(*B, F)`` → ``(*B, 1)``; ``weight`` is ``v`` as a ``(1, F)`` matrix."""

    def __init__(self, n_features: int, *, init_std: float = 0.01, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.weight = nn.Parameter(init_std * torch.randn(1, n_features, generator=generator))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features @ self.weight.T


def make_agent(
    n_features: int,
    n_actions: int,
    *,
    feature_transform: str = "none",
    feature_scaling: str = "standardize",
    feature_rate: float = 1e-3,
    feature_gain: float = 1.0,
    feature_bias: float = 0.0,
    init_std: float = 0.01,
    generator: torch.Generator | None = None,
):
    """Build ``(scaler, gibbs, policy, critic)``: the :class:`FeatureScaler`, the :class:`GibbsPolicy`
    (θ), and the TorchRL policy and critic modules that use them; see the module docstring."""
    scaler = FeatureScaler(
        n_features,
        transform=feature_transform,
        scaling=feature_scaling,
        rate=feature_rate,
        gain=feature_gain,
        bias=feature_bias,
    )
    gibbs = GibbsPolicy(scaler.out_features, n_actions, init_std=init_std, generator=generator)
    scale_td = TensorDictModule(scaler, in_keys=["pooled_activity"], out_keys=["features"])
    logits_td = TensorDictModule(gibbs, in_keys=["features"], out_keys=["logits"])
    policy = ProbabilisticActor(
        TensorDictSequential(scale_td, logits_td),
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=torch.distributions.Categorical,
        distribution_kwargs={"validate_args": False},  # the logits are finite by construction (guard.py checks)
        return_log_prob=True,
        # Sample from π by default (training); evaluation asks for the mode explicitly. Without this the
        # installed tensordict defaults to the deterministic (argmax) action and the agent never explores.
        default_interaction_type=InteractionType.RANDOM,
    )
    critic = ValueOperator(
        LinearCritic(scaler.out_features, init_std=init_std, generator=generator), in_keys=["features"]
    )
    return scaler, gibbs, policy, critic
