"""Feature scaling of the pooled activity before it reaches the actor and the critic.

Raw pooled activity (eq. 2.2) spans orders of magnitude between atoms, and with the thesis' fixed step
sizes (α = 0.1, β = 0.01) a linear actor-critic on it wanders instead of converging.  The default is
online standardisation: every feature is shifted by a running mean and divided by a running standard
deviation, the statistics kept as an exponential moving average (rate 1e-3 by default; a plain running
average for the first 1/rate samples, so early estimates are not biased toward the initial values).
The statistics are buffers, so they live in ``state_dict`` and in every checkpoint.
"""

from __future__ import annotations

import torch
from torch import nn

TRANSFORMS = ("none", "sqrt")
SCALINGS = ("standardize", "l2", "none")


class FeatureScaler(nn.Module):
    """``(*B, F)`` pooled activity → ``(*B, F)`` features.

    Args:
        n_features: ``F``.
        transform: ``"none"`` or ``"sqrt"`` (element-wise square root of the pooled activity first).
        scaling: ``"standardize"`` (running mean/variance), ``"l2"`` (unit norm per sample) or ``"none"``.
        rate: EMA rate of the running statistics.
        eps: added to the variance.
    """

    def __init__(self, n_features: int, *, transform: str = "none", scaling: str = "standardize",
                 rate: float = 1e-3, eps: float = 1e-6, gain: float = 1.0) -> None:
        super().__init__()
        if transform not in TRANSFORMS:
            raise ValueError(f"agent.feature_transform={transform!r}: choose one of {TRANSFORMS}")
        if scaling not in SCALINGS:
            raise ValueError(f"agent.feature_scaling={scaling!r}: choose one of {SCALINGS}")
        if not 0.0 < rate <= 1.0:
            raise ValueError(f"agent.feature_rate={rate} must lie in (0, 1]")
        self.transform, self.scaling, self.rate, self.eps = transform, scaling, float(rate), float(eps)
        # z-scores of F features have squared norm ≈ F; dividing by √F keeps ‖f‖ ≈ 1 so that the
        # natural-gradient recurrence w ← (I − αψψᵀ)w stays a contraction (α‖ψ‖² < 2) at α = 0.1.
        self.gain = float(gain) / float(n_features) ** 0.5
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("var", torch.ones(n_features))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def _pre(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp_min(0).sqrt() if self.transform == "sqrt" else x

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        x = self._pre(pooled)
        if self.scaling == "standardize":
            return (x - self.mean) * torch.rsqrt(self.var + self.eps) * self.gain
        if self.scaling == "l2":
            return x / (x.norm(dim=-1, keepdim=True) + self.eps)
        return x

    @torch.no_grad()
    def update(self, pooled: torch.Tensor) -> None:
        """Fold a batch ``(*B, F)`` of new pooled activity into the running statistics."""
        if self.scaling != "standardize":
            return
        x = self._pre(pooled).reshape(-1, self.mean.shape[0])
        self.count += 1
        rho = torch.clamp(1.0 / self.count.to(x.dtype), min=self.rate)
        if self.count == 1:
            self.mean.copy_(x.mean(0))
            self.var.copy_(x.var(0, unbiased=False) if x.shape[0] > 1 else torch.ones_like(self.var))
            return
        delta = x.mean(0) - self.mean
        self.mean.add_(rho * delta)
        self.var.mul_(1 - rho).add_(rho * ((x - self.mean) ** 2).mean(0))
