"""Cue fusion: one depth from the depths and confidences of several cues (thesis, open question 4.3.2).

Each cue (stereo, motion parallax, looming) gives a depth ``d_c`` and a confidence ``k_c ≥ 0`` (larger: more
trustworthy, on each cue's own scale; :mod:`motionparallax.depth.confidence`,
:mod:`motionparallax.depth.sweep_confidence`).  :class:`CueFusion` turns every reading into a predicted error
variance, ``log σ²_c = a_c + b_c · log(k_c + ε) + g_c · log d_c + h_c · (log d_c − m)²``: the confidence, and the
depth itself.  Every cue here reads an image motion ∝ 1/Z, so a fixed motion error becomes a depth error ∝ Z²
(g ≈ 4); ``h ≥ 0`` lets a cue's error grow toward both ends of the calibrated range, and beyond them, faster than
a power of Z, about ``m``, the mean log depth of the calibration data.  ``h`` is held at 0 or above: a negative one
would make a reading the more trusted the farther it lies outside the depths the cue was calibrated on (a gross
error); fitted free on the calibration readings of the session-16 runs, ``h`` was negative for the looming cue
on every seed.

It returns the inverse-variance weighted mean — the maximum-likelihood combination of independent Gaussian
readings — with its variance ``1 / Σ_c σ_c⁻²``, the weights (which cue it leaned on) and a confidence of its own.
With a **depth prior** (session 20; :func:`fit_fusion` sets it from the calibration scenes' depths, mean ``μ₀`` and
variance ``σ₀²``) it is the posterior mean instead, ``(Σ_c d_c/σ_c² + μ₀/σ₀²) / (Σ_c σ_c⁻² + σ₀⁻²)``, and the variance
``1 / (Σ_c σ_c⁻² + σ₀⁻²)``.  A confident reading (σ ≈ 1 cm against σ₀ ≈ 29 cm for 1–2 m) moves by about 10⁻³ of its
distance from ``μ₀``; where every cue rejects its reading (each rejected reading tens of cm
off) the prior pulls the blend toward the middle of the calibrated range.  ``prior=False`` in
:meth:`CueFusion.forward` leaves it out (a self-calibration's reference depth: the teachers' evidence only).
A missing reading (NaN depth) gets weight 0, and so does a rejected one (confidence exactly 0: the cue's own gates)
while another cue reads with some confidence.  Where every cue rejects its reading, a rejected reading's variance
comes from a **model of its cue's rejected readings** (session 22), ``log σ²_c = a'_c + g'_c · log d_c + h'_c · (log
d_c − m)²``, fitted on all the calibration readings that cue rejected.  Before, the confident model was extrapolated
to ``k = 0``; but a cue's rejected readings err in a way of their own (in the calibration of session 21's runs, by a
median 0.9–1.6 m for looming, most of them small boards, and 32–49 cm for stereo).  The model is fitted on every
rejected reading but asked only where all cues reject, a different mix of scenes (there, in the same calibration,
mostly horizontal structure, looming erred by a median 16–29 cm).  A cue with fewer than :data:`REJECTED_MIN`
rejected calibration readings keeps the extrapolation.  With three or more cues, one that disagrees with the fusion
of the others by more than ``OUTLIER_Z`` of their combined predicted std is left out (a confident gross error: a
vergence that ran off, a sweep locked one texture period off).

:func:`fit_fusion` learns ``(a_c, b_c, g_c, h_c)`` and ``m`` from calibration data (the same sweeps that fit the
cues' depth heads, with their known depths) by maximising a Student-t likelihood of each cue's residuals: the heavy
tails keep a few gross mismatches (a periodic texture locked one period off) from inflating the variance of every
reading.  The fit is a small problem in ``4·C`` numbers (and ``3·C`` for the rejected readings), solved by L-BFGS in
float64 (again with ``h = 0`` where the fit's ``h`` is negative); it is deterministic.  ``h`` came in session 17
(docs/integration.md); a fusion saved without it loads with ``h = 0`` and fuses as it did; one saved without the
prior loads without it, and one saved without the rejected readings' model loads without it (and extrapolates, as it
did).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

CONFIDENCE_EPS = 1e-3  # ε in log(k + ε): a confidence of 0 predicts a large but finite variance
STUDENT_NU = 8.0  # degrees of freedom of the residuals' likelihood in fit_fusion (4 before session 19)
OUTLIER_Z = 4.0  # a cue this many combined stds from the fusion of the others is left out (three or more cues)
DEPTH_CLAMP = (0.05, 20.0)  # m: a reading's depth enters its variance within these bounds
REJECTED_MIN = 30  # a cue's rejected calibration readings needed to fit their own variance model (3 numbers)


@dataclass
class FusedDepth:
    """``depth_m`` ``(N,)``: the fused depth (NaN where no cue read); ``std_m`` ``(N,)``: its predicted error;
    ``confidence`` ``(N,)`` in [0, 1]: ``σ_ref / (σ_ref + std_m)`` with ``σ_ref`` the median fused std of the
    calibration data (0.5 at a typical reading); ``weights`` ``(N, C)``: each cue's share (rows sum to 1);
    ``leaned_on`` ``(N,)``: the index of the cue with the largest weight (−1 where none read); ``prior_weight``
    ``(N,)``: the depth prior's share of the posterior's precision (0 without a prior; the cues share the rest in
    the proportions of ``weights``)."""

    depth_m: torch.Tensor
    std_m: torch.Tensor
    confidence: torch.Tensor
    weights: torch.Tensor
    leaned_on: torch.Tensor
    prior_weight: torch.Tensor


class CueFusion(nn.Module):
    """Inverse-variance fusion of ``C`` cues.  Shapes: depths and confidences ``(N, C)`` → :class:`FusedDepth`.

    Args:
        cues: the cues' names, in the order of the columns (kept with the module: :attr:`cues`).
    """

    def __init__(self, cues: Sequence[str]) -> None:
        super().__init__()
        if len(cues) < 1 or len(set(cues)) != len(cues):
            raise ValueError(f"cues={list(cues)}: need one or more distinct cue names")
        self.cues = tuple(str(c) for c in cues)
        c = len(self.cues)
        # Buffers, not parameters: fit_fusion sets them from calibration data; nothing trains them by gradient.
        self.register_buffer("log_var_bias", torch.full((c,), -8.0, dtype=torch.float64))  # σ ≈ 2 cm before fitting
        self.register_buffer("log_var_slope", torch.full((c,), -1.0, dtype=torch.float64))
        self.register_buffer("log_var_depth", torch.zeros(c, dtype=torch.float64))
        self.register_buffer("log_var_curvature", torch.zeros(c, dtype=torch.float64))  # h
        self.register_buffer("log_depth_center", torch.zeros((), dtype=torch.float64))  # m
        self.register_buffer("reference_std", torch.tensor(0.02, dtype=torch.float64))
        self.register_buffer("prior_mean", torch.zeros((), dtype=torch.float64))  # μ₀, m
        self.register_buffer("prior_var", torch.tensor(float("inf"), dtype=torch.float64))  # σ₀², m²; inf: no prior
        # (a', 0, g', h') of each cue's rejected readings (k = 0); NaN: none fitted, the confident model extrapolates
        self.register_buffer("rejected_log_var", torch.full((c, 4), float("nan"), dtype=torch.float64))
        self.outlier_z = OUTLIER_Z
        self.register_load_state_dict_pre_hook(_older_fusion)

    def log_variance(self, depth: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
        """``(N, C)`` depths (m) and confidences → ``(N, C)`` predicted log error variances (m²): a rejected reading's
        (``k = 0``) from its cue's model of rejected readings where one is fitted."""
        x = _features(depth, confidence, self)
        coef = torch.stack([self.log_var_slope, self.log_var_depth, self.log_var_curvature], -1)  # (C, 3)
        log_var = self.log_var_bias + (x * coef).sum(-1)
        rej = self.rejected_log_var
        fitted = torch.isfinite(rej).all(-1)  # (C,)
        if bool(fitted.any()):
            r = torch.nan_to_num(rej, nan=0.0)
            rejected_var = r[:, 0] + (x * r[:, 1:]).sum(-1)  # r[:, 1] is 0: no confidence term
            log_var = torch.where(rejected(confidence) & fitted, rejected_var, log_var)
        return log_var

    def _check(self, depth: torch.Tensor, confidence: torch.Tensor) -> None:
        if depth.shape != confidence.shape or depth.dim() != 2 or depth.shape[1] != len(self.cues):
            raise ValueError(
                f"depths {tuple(depth.shape)} and confidences {tuple(confidence.shape)}: need both "
                f"(N, {len(self.cues)}) with one column per cue {list(self.cues)}"
            )

    def _drop_outliers(self, d: torch.Tensor, precision: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Where three or more cues read, the one that disagrees most with the fusion of the others, if by more than
        :data:`OUTLIER_Z` of their combined predicted std, is left out — repeatedly while three or more remain.
        (With two, the disagreement says one is wrong but not which: the variance model decides.)"""
        valid = valid.clone()
        for _ in range(d.shape[1] - 2):
            p = precision * valid
            tot = p.sum(-1, keepdim=True)
            rest = (tot - p).clamp_min(1e-300)  # the others' precision, each cue left out in turn
            loo = ((p * d).sum(-1, keepdim=True) - p * d) / rest
            z = (d - loo).abs() / (1.0 / precision.clamp_min(1e-300) + 1.0 / rest).sqrt()
            z = torch.where(valid, z, torch.full_like(z, -1.0))
            worst = z.argmax(-1, keepdim=True)
            drop = (valid.sum(-1, keepdim=True) >= 3) & (z.gather(-1, worst) > self.outlier_z)
            valid = valid & ~(drop & (torch.arange(d.shape[1], device=d.device) == worst))
        return valid

    def forward(self, depth: torch.Tensor, confidence: torch.Tensor, prior: bool = True) -> FusedDepth:
        """``prior``: with the depth prior, where the fusion has one (:attr:`prior_var` finite)."""
        self._check(depth, confidence)
        d = depth.to(torch.float64)
        valid = torch.isfinite(d)
        # A confidence of exactly 0 is a cue's own rejection (an ambiguous match, a reading outside its calibrated
        # range): no weight while another cue reads with some confidence; the variance model only where none does.
        refused = valid & rejected(confidence)
        some = (valid & ~refused).any(-1, keepdim=True)
        valid = valid & ~(refused & some)
        base = torch.exp(-self.log_variance(depth, confidence))
        valid = self._drop_outliers(torch.nan_to_num(d, nan=0.0), base, valid)
        precision = base * valid
        total = precision.sum(-1)
        weights = precision / total.clamp_min(1e-300).unsqueeze(-1)
        fused = (weights * torch.nan_to_num(d, nan=0.0)).sum(-1)
        p0 = torch.zeros_like(total)
        if prior and bool(torch.isfinite(self.prior_var)):
            p0 = torch.full_like(total, 1.0) / self.prior_var
            fused = (total * fused + p0 * self.prior_mean) / (total + p0)
            total = total + p0
        none = ~valid.any(-1)
        fused[none] = float("nan")
        std = total.clamp_min(1e-300).rsqrt()
        std[none] = float("nan")
        conf = self.reference_std / (self.reference_std + std)
        conf[none] = 0.0
        leaned = weights.argmax(-1)
        leaned[none] = -1
        share = p0 / total.clamp_min(1e-300)
        share[none] = 0.0
        return FusedDepth(fused.float(), std.float(), conf.float(), weights.float(), leaned, share.float())


def rejected(confidence: torch.Tensor) -> torch.Tensor:
    """Where a cue rejected its reading: a confidence of 0 (its own gates), or none (NaN)."""
    return ~(torch.nan_to_num(confidence.to(torch.float64), nan=0.0) > 0)


def _older_fusion(module, state_dict, prefix, *args) -> None:
    """A fusion saved before ``h`` existed loads as it was fitted: ``h = 0`` (and ``m = 0``, about which a cue refitted
    later, :func:`~motionparallax.depth.recalibration.refit_variance`, fits its ``h``); one saved before the depth
    prior, without a prior (``σ₀² = inf``); one saved before the model of rejected readings, without it (NaN)."""
    if prefix + "log_var_bias" not in state_dict:
        return
    for name in ("log_var_curvature", "log_depth_center", "prior_mean"):
        if prefix + name not in state_dict:
            state_dict[prefix + name] = torch.zeros_like(getattr(module, name))
    if prefix + "prior_var" not in state_dict:
        state_dict[prefix + "prior_var"] = torch.tensor(float("inf"), dtype=torch.float64)
    if prefix + "rejected_log_var" not in state_dict:  # before session 22: no model of the rejected readings
        state_dict[prefix + "rejected_log_var"] = torch.full_like(module.rejected_log_var, float("nan"))


def _inputs(depth: torch.Tensor, confidence: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The variance model's inputs: ``log(k + ε)`` and ``log d`` (d clamped to [DEPTH_CLAMP]; NaN: 1 m)."""
    k = torch.nan_to_num(confidence.to(torch.float64), nan=0.0).clamp_min(0.0)
    d = torch.nan_to_num(depth.to(torch.float64), nan=1.0, posinf=1.0, neginf=1.0).clamp(*DEPTH_CLAMP)
    return torch.log(k + CONFIDENCE_EPS), torch.log(d)


def _features(depth: torch.Tensor, confidence: torch.Tensor, fusion: CueFusion) -> torch.Tensor:
    """``(..., 3)``: ``log(k + ε)``, ``log d`` and ``(log d − m)²`` of every reading (the terms of b, g and h)."""
    x_conf, x_depth = _inputs(depth, confidence)
    return torch.stack([x_conf, x_depth, (x_depth - fusion.log_depth_center) ** 2], -1)


def _student_nll(residual: torch.Tensor, log_var: torch.Tensor, nu: float) -> torch.Tensor:
    """Negative log-likelihood (up to a constant) of residuals under Student-t with scale² = exp(log_var)."""
    return 0.5 * log_var + 0.5 * (nu + 1.0) * torch.log1p(residual**2 * torch.exp(-log_var) / nu)


def _fit_cue(residual: torch.Tensor, inputs: torch.Tensor, nu: float, max_iter: int) -> torch.Tensor:
    """``(a, b, g, h)`` of one cue: ``log σ² = a + inputs · (b, g, h)`` (``inputs`` ``(n, 3)``, :func:`_features`) by
    L-BFGS on the Student-t likelihood of ``residual``."""
    start = torch.log(residual.pow(2).median().clamp_min(1e-10))
    params = torch.cat([start.reshape(1), torch.zeros(inputs.shape[1], dtype=torch.float64)])
    params.requires_grad_(True)
    opt = torch.optim.LBFGS([params], max_iter=max_iter, line_search_fn="strong_wolfe", tolerance_grad=1e-10)

    def closure():
        opt.zero_grad()
        with torch.enable_grad():
            loss = _student_nll(residual, params[0] + inputs @ params[1:], nu).mean()
            loss.backward()
        return loss

    opt.step(closure)
    return params.detach()


def fit_cue_variance(residual: torch.Tensor, inputs: torch.Tensor, nu: float = STUDENT_NU, max_iter: int = 200):
    """``(a, b, g, h)`` of one cue with ``h ≥ 0``: :func:`_fit_cue`, and where its ``h`` comes out negative, the fit
    again without the curvature (``h = 0``)."""
    params = _fit_cue(residual, inputs, nu, max_iter)
    if params[3] < 0:
        flat = inputs * torch.tensor([1.0, 1.0, 0.0], dtype=inputs.dtype)  # h's input 0: it stays at its start, 0
        params = _fit_cue(residual, flat, nu, max_iter)
    return params


def fit_fusion(
    fusion: CueFusion,
    depth: torch.Tensor,
    confidence: torch.Tensor,
    truth: torch.Tensor,
    *,
    nu: float = STUDENT_NU,
    max_iter: int = 200,
    prior: bool = True,
) -> dict:
    """Fit ``fusion``'s variance model to calibration readings ``depth``, ``confidence`` ``(N, C)`` of known depths
    ``truth`` ``(N,)`` (m).  Each cue is fitted on its own finite readings (its own heteroscedastic Student-t
    likelihood); with ``prior`` the depth prior is the mean and variance of ``truth`` (without, none); then
    :attr:`CueFusion.reference_std` is set to the median fused std.  Returns, per cue, the number of readings, the
    MAE and the fitted ``(a, b, g, h)`` (and of its rejected readings, ``k = 0``: their number, MAE and
    ``(a', 0, g', h')``, :func:`fit_rejected_variance`), and the fused MAE on the same data."""
    fusion._check(depth, confidence)
    truth = truth.reshape(-1).to(torch.float64)
    if truth.shape[0] != depth.shape[0] or not torch.isfinite(truth).all():
        raise ValueError(f"truth {tuple(truth.shape)}: need {depth.shape[0]} finite depths, one per row")
    d = depth.to(torch.float64)
    fusion.log_depth_center.copy_(torch.log(truth.clamp(*DEPTH_CLAMP)).mean())
    fusion.prior_mean.copy_(truth.mean() if prior else torch.zeros((), dtype=torch.float64))
    fusion.prior_var.copy_(truth.var().clamp_min(1e-8) if prior and truth.numel() > 1 else torch.tensor(float("inf")))
    x = _features(depth, confidence, fusion)
    report = {"cues": {}}
    with torch.no_grad():
        for c, name in enumerate(fusion.cues):
            ok = torch.isfinite(d[:, c])
            n = int(ok.sum())
            if n < 3:
                raise ValueError(f"cue {name!r}: {n} finite calibration readings; need at least 3 to fit its variance")
            r = d[ok, c] - truth[ok]
            params = fit_cue_variance(r, x[ok, c], nu, max_iter)
            set_variance(fusion, c, params)
            rej = ok & rejected(confidence[:, c])
            r_rej = d[rej, c] - truth[rej]
            n_rej = fit_rejected_variance(fusion, c, r_rej, d[rej, c], nu, max_iter)
            report["cues"][name] = {
                "readings": n,
                "mae_m": float(r.abs().mean()),
                "log_var_bias": float(params[0]),
                "log_var_slope": float(params[1]),
                "log_var_depth": float(params[2]),
                "log_var_curvature": float(params[3]),
                "rejected_readings": n_rej,
                "rejected_mae_m": float(r_rej.abs().mean()) if n_rej else None,
                "rejected_log_var": [float(v) for v in fusion.rejected_log_var[c]] if n_rej >= REJECTED_MIN else None,
            }
        fused = fusion(depth, confidence)
        finite = torch.isfinite(fused.std_m)
        fusion.reference_std.copy_(fused.std_m[finite].double().median())
        report["fused_mae_m"] = float((fused.depth_m.double() - truth)[finite].abs().mean())
        report["reference_std_m"] = float(fusion.reference_std)
        report["log_depth_center"] = float(fusion.log_depth_center)
        report["prior_mean_m"] = float(fusion.prior_mean) if prior else None
        report["prior_std_m"] = float(fusion.prior_var.sqrt()) if prior else None
    return report


def set_variance(fusion: CueFusion, cue: int, params: torch.Tensor) -> None:
    """Cue ``cue``'s ``(a, b, g, h)`` into ``fusion``."""
    with torch.no_grad():
        fusion.log_var_bias[cue], fusion.log_var_slope[cue], fusion.log_var_depth[cue] = params[:3]
        fusion.log_var_curvature[cue] = params[3]


def fit_rejected_variance(
    fusion: CueFusion, cue: int, residual: torch.Tensor, depth: torch.Tensor, nu: float = STUDENT_NU, max_iter=200
) -> int:
    """Cue ``cue``'s model of its rejected readings, ``log σ² = a' + g'·log d + h'·(log d − m)²`` (``h' ≥ 0``; no
    confidence term: every one has ``k = 0``), fitted on their ``residual`` at ``depth`` (both ``(n,)``) by the
    Student-t likelihood of :func:`fit_cue_variance`; with fewer than :data:`REJECTED_MIN` readings, none (NaN: the
    confident model extrapolates).  Returns ``n``.

    With ``g'`` and ``h'`` free, a few readings can bend the model far outside the depths they lie at (constant 30 cm
    errors over 1–2 m: at ``n = 10`` a fitted ``h' = 36``), hence :data:`REJECTED_MIN` = 30; the composed runs of
    session 22 had 44–68 a cue.  Asking the model only within the fitted depths (a reading beyond them read at the
    nearer bound) was tried and dropped: on the validation photographs it put seed 2's near boards at 1.28× the best
    cue (docs/integration.md, session 22)."""
    residual = residual.reshape(-1).to(torch.float64)
    n = int(residual.numel())
    with torch.no_grad():
        if n < REJECTED_MIN:
            fusion.rejected_log_var[cue] = float("nan")
            return n
        x = _features(depth.reshape(-1), torch.zeros_like(residual), fusion)
        x = x * torch.tensor([0.0, 1.0, 1.0], dtype=x.dtype, device=x.device)  # no confidence input: b' stays 0
        fusion.rejected_log_var[cue] = fit_cue_variance(residual, x, nu, max_iter).to(fusion.rejected_log_var)
    return n
