"""How far to trust one fixation, from what the coder and the policy already give.

A fixation ends at a vergence ``v*``.  Three signals say whether ``v*`` is the disparity of what the window
sees:

* **curvature** of the coder's reconstruction error ``e(v)`` around ``v*``:
  ``(e(v* − δ) + e(v* + δ) − 2 e(v*)) / δ²`` (``e`` summed over the scales, as the reward).  A textured window
  in register has a sharp minimum there; a flat window, or one that mixes two depths, a shallow one;
* **settling**: the spread (max − min) of the vergence over the last steps of the greedy policy; an eye that
  keeps moving has not found a minimum;
* **texture**: the standard deviation of the left window (grey levels in [0, 1]); a flat window has nothing to
  match.

For a disparity map the scan over the whole range gives a fourth, **uniqueness**: how much the second-best
minimum of ``e(v)`` (more than :data:`UNIQUE_EXCLUDE` px away) lies above the best, relative to it; a window
that mixes two depths has two minima.  :func:`map_confidence` uses it.

:func:`fixation_confidence` folds the first ones into one number in ``[0, ∞)``, larger = more trustworthy;
:func:`sparsification` is the curve that tests it is calibrated (the error of the most confident x %).
"""

from __future__ import annotations

import numpy as np
import torch

CURVATURE_DELTA = 1.0  # δ in px: e(v* ± δ) for the curvature
SETTLE_STEPS = 4  # the settling spread looks at this many last vergences
SETTLE_SCALE = 1.0  # px: a spread of this much halves the confidence
FRACTIONS = tuple(round(0.1 * i, 1) for i in range(1, 11))  # 10 %, 20 %, ..., 100 %


def curvature(
    e_minus: torch.Tensor, e_zero: torch.Tensor, e_plus: torch.Tensor, delta: float = CURVATURE_DELTA
) -> torch.Tensor:
    """Second difference of the reconstruction error around the settled vergence, per px²."""
    return (e_minus + e_plus - 2.0 * e_zero) / (delta * delta)


def settle_spread(trace: torch.Tensor, last: int = SETTLE_STEPS) -> torch.Tensor:
    """``(T, B)`` vergence traces → ``(B,)`` max − min over the last ``last`` of them (0: settled)."""
    tail = trace[-min(last, trace.shape[0]) :]
    return tail.max(0).values - tail.min(0).values


def fixation_confidence(curv: torch.Tensor, spread: torch.Tensor, settle_scale: float = SETTLE_SCALE) -> torch.Tensor:
    """One confidence per fixation: the curvature (clipped at 0), divided by ``1 + spread / settle_scale``.

    The curvature carries the texture too: the normalised patches of a flat window code as well at any
    vergence, so ``e(v)`` stays flat there."""
    return curv.clamp_min(0.0) / (1.0 + spread / settle_scale)


UNIQUE_EXCLUDE = 3  # px around the scan's minimum that the second minimum must lie beyond


def scan_uniqueness(energy: torch.Tensor, exclude: int = UNIQUE_EXCLUDE) -> torch.Tensor:
    """``(V, n)`` errors at successive whole-px vergences → ``(n,)`` ``(e₂ − e₁) / e₁``: the best minimum ``e₁``
    against the lowest error ``e₂`` more than ``exclude`` samples from it (0: ambiguous)."""
    k = energy.argmin(0)
    e1 = energy.gather(0, k[None])[0]
    far = (torch.arange(energy.shape[0], device=energy.device)[:, None] - k[None]).abs() > exclude
    if not far.any():
        return torch.zeros_like(e1)
    e2 = torch.where(far, energy, torch.full_like(energy, float("inf"))).min(0).values
    return torch.nan_to_num((e2 - e1) / e1.clamp_min(1e-12), posinf=0.0)


def map_confidence(
    uniqueness: torch.Tensor, spread: torch.Tensor, disagreement: torch.Tensor, settle_scale: float = SETTLE_SCALE
) -> torch.Tensor:
    """A map point's confidence: the scan's uniqueness, divided by ``1 + (spread + disagreement) / settle_scale``
    (``disagreement``: how far the policy settled from where the scan started it, px)."""
    return uniqueness.clamp_min(0.0) / (1.0 + (spread + disagreement) / settle_scale)


def sparsification(error: np.ndarray, confidence: np.ndarray, fractions=FRACTIONS) -> list[dict]:
    """The mean absolute error of the most confident ``x`` of the estimates, for each fraction ``x``.

    Calibrated confidence makes it fall as ``x`` shrinks (fewer, more confident estimates); each row also holds
    the confidence threshold that keeps that fraction.  NaN errors and confidences are left out."""
    err, conf = np.abs(np.asarray(error, float)).ravel(), np.asarray(confidence, float).ravel()
    ok = np.isfinite(err) & np.isfinite(conf)
    err, conf = err[ok], conf[ok]
    order = np.argsort(-conf, kind="stable")
    rows = []
    for f in fractions:
        n = max(1, int(round(f * err.size))) if err.size else 0
        kept = order[:n]
        rows.append(
            {
                "fraction": float(f),
                "n": int(n),
                "mean_abs_error_px": float(err[kept].mean()) if n else float("nan"),
                "threshold": float(conf[kept].min()) if n else float("nan"),
            }
        )
    return rows


def default_threshold(rows: list[dict], fraction: float = 0.5) -> float:
    """The confidence threshold that keeps ``fraction`` of the estimates on a sparsification curve."""
    best = min(rows, key=lambda r: abs(r["fraction"] - fraction))
    return best["threshold"]
