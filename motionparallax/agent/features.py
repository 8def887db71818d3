"""Feature scaling of the pooled activity before it reaches the actor and the critic.

Why it matters: the natural-gradient recurrence ``w ← (I − αψψᵀ)w + αδψ`` of algorithm 3 is a
contraction only while ``α‖ψ‖² < 2``, and ``‖ψ‖ ≤ √2‖f‖``.  Raw pooled activity (eq. 2.2) is large and
all-positive, so at the thesis' α = 0.1 the recurrence explodes; plain z-scores have ``‖f‖² ≈ F``
(576) and explode too.  The default, ``standardize``, z-scores every feature against running
statistics and multiplies by ``gain/√F``, so ``‖f‖ ≈ gain`` on average.  ``standardize_l2`` (z-scores
scaled to exactly length ``gain``), ``rms_l2`` (no centring), ``l2`` and ``none`` are kept to compare.

The statistics are an exponential moving average (rate 1e-3 by default; a plain running average for the
first 1/rate updates, so early estimates are not biased toward the initial values), kept as buffers, so
they live in ``state_dict`` and in every checkpoint.  The update in one native call is
:class:`~motionparallax.accel.modules.NativeFeatureScaler` (:mod:`motionparallax.accel`).
"""

from __future__ import annotations

import torch
from torch import nn

TRANSFORMS = ("none", "sqrt")
SCALINGS = ("standardize_l2", "standardize", "rms_l2", "l2", "none")  # the native operators' enum takes this order


class FeatureScaler(nn.Module):
    """``(*B, F)`` pooled activity → ``(*B, F)`` features.

    Args:
        n_features: ``F``.
        transform: ``"none"`` or ``"sqrt"`` (element-wise square root of the pooled activity first).
        scaling: ``"standardize"`` (z-scores times ``gain/√F``, so ``‖f‖ ≈ gain`` on average; the default),
            ``"standardize_l2"`` (z-scores, then length ``gain``), ``"rms_l2"`` (divided by the running RMS,
            no centring, then length ``gain``), ``"l2"`` (length ``gain``) or ``"none"``.
        rate: EMA rate of the running statistics.
        gain: the features' length.
        bias: if non-zero, a constant feature of this value is appended (``F + 1`` outputs), so that the
            linear actor has a per-action bias and the critic a constant term.  Standardised features
            are ≈ 0 in the most frequent state — fixation — where without it every action's logit is ≈ 0.
        eps: added to variances and norms.
    """

    def __init__(
        self,
        n_features: int,
        *,
        transform: str = "none",
        scaling: str = "standardize",
        rate: float = 1e-3,
        gain: float = 1.0,
        bias: float = 0.0,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if transform not in TRANSFORMS:
            raise ValueError(f"agent.feature_transform={transform!r}: choose one of {TRANSFORMS}")
        if scaling not in SCALINGS:
            raise ValueError(f"agent.feature_scaling={scaling!r}: choose one of {SCALINGS}")
        if not 0.0 < rate <= 1.0:
            raise ValueError(f"agent.feature_rate={rate} must lie in (0, 1]")
        if not gain > 0:
            raise ValueError(f"agent.feature_gain={gain} must be > 0")
        self.transform, self.scaling, self.rate, self.gain, self.eps = (
            transform,
            scaling,
            float(rate),
            float(gain),
            float(eps),
        )
        self.standardizes = scaling.startswith("standardize")
        self.tracks_stats = self.standardizes or scaling == "rms_l2"
        self.bias = float(bias)
        self.out_features = n_features + (1 if self.bias else 0)
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("var", torch.ones(n_features))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def _pre(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp_min(0).sqrt() if self.transform == "sqrt" else x

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        f = self._scale(self._pre(pooled))
        if self.bias:
            f = torch.cat([f, f.new_full((*f.shape[:-1], 1), self.bias)], -1)
        return f

    def _scale(self, x: torch.Tensor) -> torch.Tensor:
        if self.standardizes:
            x = (x - self.mean) * torch.rsqrt(self.var + self.eps)
        elif self.scaling == "rms_l2":  # per-feature running RMS: scales equalised, no centring
            x = x * torch.rsqrt(self.var + self.mean**2 + self.eps)
        if self.scaling in ("standardize_l2", "rms_l2", "l2"):
            return x * (self.gain / (x.norm(dim=-1, keepdim=True) + self.eps))
        if self.scaling == "standardize":
            return x * (self.gain / x.shape[-1] ** 0.5)
        return x

    @torch.no_grad()
    def update(self, pooled: torch.Tensor) -> None:
        """Fold a batch ``(*B, F)`` of new pooled activity into the running statistics."""
        if not self.tracks_stats:
            return
        x = self._pre(pooled).reshape(-1, self.mean.shape[0])
        n = int(self.count.add_(1))
        rho = max(1.0 / n, self.rate)
        self.mean.add_(x.mean(0) - self.mean, alpha=rho)
        # Variance about the updated mean; the first batch (rho = 1) replaces the initial ones, unless
        # it is a single sample (no spread to measure yet: keep the unit variances).
        if x.shape[0] == 1:  # one eye, the hot case: no batch mean (fewer ops, the same update)
            if n > 1:
                d = x[0] - self.mean
                self.var.mul_(1 - rho).addcmul_(d, d, value=rho)
        else:
            self.var.mul_(1 - rho).add_(((x - self.mean) ** 2).mean(0), alpha=rho)
