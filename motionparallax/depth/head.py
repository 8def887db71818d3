"""Depth head: eye rotation ``q`` (px) → depth (m), a 1–10–1 network fitted by Levenberg–Marquardt (fig. 3.6).

``DepthHead`` is one input, ``hidden`` sigmoid units and one linear output, as the thesis' MATLAB network;
inputs and targets are standardised with statistics of the training split (buffers, so they are in
``state_dict``).  :func:`fit_depth_head` splits the depth data ``D`` (eq. 3.1) 70/15/15 into training,
validation and test sets and runs Levenberg–Marquardt on the training squared error, stopping when the
validation error has not improved for ``max_fail`` epochs and keeping the best-validation weights (the
behaviour of MATLAB's ``trainlm``).  The network is tiny (31 weights), so each epoch solves the damped
normal equations ``(JᵀJ + μI) δ = −Jᵀr`` exactly, with the network's Jacobian written out in closed form
(:func:`jacobian`, checked against autograd in the tests).

:class:`InverseDepthHead` is the geometry's own form instead, ``1/Z = a·q + b`` (two numbers, least squares): the
integrated task reads the parallax cue through it (docs/integration.md, session 20).  :func:`fit_head` fits either
kind, :func:`head_from_state` rebuilds either from its ``state_dict``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn


class DepthHead(nn.Module):
    """Shape: ``(..., 1)`` eye rotations in px → ``(..., 1)`` depths in m."""

    def __init__(self, hidden: int = 10, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.hidden_layer = nn.Linear(1, hidden)
        self.output_layer = nn.Linear(hidden, 1)
        self.register_buffer("input_mean", torch.zeros(()))
        self.register_buffer("input_std", torch.ones(()))
        self.register_buffer("target_mean", torch.zeros(()))
        self.register_buffer("target_std", torch.ones(()))
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        h = self.hidden_layer.out_features
        with torch.no_grad():
            # Hidden units spread over the standardised input range (in the spirit of Nguyen–Widrow).
            self.hidden_layer.weight.copy_(
                torch.randn(h, 1, generator=generator).sign() * (0.5 + torch.rand(h, 1, generator=generator)) * 2.0
            )
            self.hidden_layer.bias.copy_(torch.linspace(-2.0, 2.0, h) * self.hidden_layer.weight.abs().squeeze(-1))
            self.output_layer.weight.copy_(0.1 * torch.randn(1, h, generator=generator))
            self.output_layer.bias.zero_()

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        x = (q - self.input_mean) / self.input_std
        y = self.output_layer(torch.sigmoid(self.hidden_layer(x)))
        return y * self.target_std + self.target_mean


@dataclass
class DepthFit:
    """The outcome of :func:`fit_depth_head`: errors in metres per split, epochs run, why it stopped."""

    epochs: int
    best_epoch: int
    stop_reason: str
    rmse_m: dict[str, float]
    mae_m: dict[str, float]
    test_errors_m: list[float] = field(default_factory=list)
    split_sizes: dict[str, int] = field(default_factory=dict)


def flat_parameters(head: DepthHead) -> torch.Tensor:
    """The weights as one vector: hidden weights (H), hidden biases (H), output weights (H), output bias (1)."""
    return torch.cat(
        [
            head.hidden_layer.weight.detach().reshape(-1),
            head.hidden_layer.bias.detach(),
            head.output_layer.weight.detach().reshape(-1),
            head.output_layer.bias.detach(),
        ]
    ).double()


def _unpack(w: torch.Tensor, n_hidden: int):
    h = n_hidden
    return w[:h], w[h : 2 * h], w[2 * h : 3 * h], w[3 * h]


def _forward_flat(w: torch.Tensor, x: torch.Tensor, n_hidden: int) -> torch.Tensor:
    """The network in standardised units: ``(n,)`` inputs → ``(n,)`` outputs, weights as one vector."""
    w1, b1, w2, b2 = _unpack(w, n_hidden)
    return torch.sigmoid(x[:, None] * w1 + b1) @ w2 + b2


def jacobian(w: torch.Tensor, x: torch.Tensor, n_hidden: int) -> torch.Tensor:
    """``∂ output / ∂ w`` in closed form, ``(n, 3H + 1)`` in the order of :func:`flat_parameters`."""
    w1, b1, w2, _ = _unpack(w, n_hidden)
    h = torch.sigmoid(x[:, None] * w1 + b1)
    dz = h * (1 - h) * w2  # ∂y/∂(pre-activation)
    return torch.cat([dz * x[:, None], dz, h, torch.ones_like(x)[:, None]], 1)


def split_indices(
    n: int, fractions=(0.70, 0.15, 0.15), generator: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    """A random 70/15/15 partition of ``range(n)``; every split gets at least one sample when ``n ≥ 3``."""
    if n < 3:
        raise ValueError(f"the depth data has {n} samples; fitting the depth head needs at least 3")
    perm = torch.randperm(n, generator=generator)
    n_val = max(1, int(round(fractions[1] * n)))
    n_test = max(1, int(round(fractions[2] * n)))
    n_train = n - n_val - n_test
    return {"train": perm[:n_train], "val": perm[n_train : n_train + n_val], "test": perm[n_train + n_val :]}


def fit_depth_head(
    head: DepthHead,
    q: torch.Tensor,
    d: torch.Tensor,
    *,
    max_epochs: int = 1000,
    max_fail: int = 6,
    mu: float = 1e-3,
    mu_up: float = 10.0,
    mu_down: float = 0.1,
    mu_max: float = 1e10,
    min_grad: float = 1e-9,
    generator: torch.Generator | None = None,
) -> DepthFit:
    """Fit ``head`` in place on depth data ``q`` (px) → ``d`` (m), both ``(n,)``; returns a :class:`DepthFit`."""
    q = torch.as_tensor(q, dtype=torch.float64).reshape(-1)
    d = torch.as_tensor(d, dtype=torch.float64).reshape(-1)
    if q.shape != d.shape:
        raise ValueError(f"depth data: {q.numel()} eye rotations but {d.numel()} depths")
    if not (torch.isfinite(q).all() and torch.isfinite(d).all()):
        raise ValueError("depth data contains NaN or inf")
    split = split_indices(q.numel(), generator=generator)
    tr = split["train"]
    head.to(torch.float64)
    with torch.no_grad():
        head.input_mean.fill_(q[tr].mean())
        head.input_std.fill_(q[tr].std().clamp_min(1e-6) if tr.numel() > 1 else 1.0)
        head.target_mean.fill_(d[tr].mean())
        head.target_std.fill_(d[tr].std().clamp_min(1e-6) if tr.numel() > 1 else 1.0)
    x = (q - head.input_mean) / head.input_std
    t = (d - head.target_mean) / head.target_std  # standardised units: well-conditioned for any depth range
    n_hidden = head.hidden_layer.out_features

    def residual(w: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return _forward_flat(w, x[idx], n_hidden) - t[idx]

    w = flat_parameters(head)
    sse = lambda w, idx: float((residual(w, idx) ** 2).sum())  # noqa: E731
    best_w, best_val, best_epoch, fails = w.clone(), sse(w, split["val"]), 0, 0
    cur = sse(w, tr)
    eye = torch.eye(w.numel(), dtype=torch.float64)
    reason, epoch = "max_epochs", 0
    for epoch in range(1, max_epochs + 1):
        r = residual(w, tr)
        jac = jacobian(w, x[tr], n_hidden)  # (n_train, P)
        g = jac.T @ r
        if float(g.norm()) < min_grad:
            reason = "min_grad"
            break
        jtj = jac.T @ jac
        while True:
            step = torch.linalg.solve(jtj + mu * eye, -g)
            new = sse(w + step, tr)
            if new < cur:
                w, cur, mu = w + step, new, max(mu * mu_down, 1e-20)
                break
            mu *= mu_up
            if mu > mu_max:
                break
        if mu > mu_max:
            reason = "mu_max"
            break
        val = sse(w, split["val"])
        if val < best_val:
            best_w, best_val, best_epoch, fails = w.clone(), val, epoch, 0
        else:
            fails += 1
            if fails >= max_fail:
                reason = "validation"
                break
    w1, b1, w2, b2 = _unpack(best_w, n_hidden)
    with torch.no_grad():
        head.hidden_layer.weight.copy_(w1.view(-1, 1))
        head.hidden_layer.bias.copy_(b1)
        head.output_layer.weight.copy_(w2.view(1, -1))
        head.output_layer.bias.copy_(b2.view(1))
    head.to(torch.float32)
    rmse, mae = {}, {}
    with torch.no_grad():
        pred = head(q.float().unsqueeze(-1)).squeeze(-1).double()
    for name, idx in split.items():
        e = pred[idx] - d[idx]
        rmse[name] = float(e.pow(2).mean().sqrt())
        mae[name] = float(e.abs().mean())
    return DepthFit(
        epochs=epoch,
        best_epoch=best_epoch,
        stop_reason=reason,
        rmse_m=rmse,
        mae_m=mae,
        test_errors_m=(pred[split["test"]] - d[split["test"]]).tolist(),
        split_sizes={k: int(v.numel()) for k, v in split.items()},
    )


class InverseDepthHead(nn.Module):
    """Shape as :class:`DepthHead`: ``(..., 1)`` eye readings in px → ``(..., 1)`` depths in m, by ``1/Z = a·q + b``.

    A sideways step moves the image of a plane at depth ``Z`` by ``f·b/Z``, so the eye's reading of that motion is
    linear in ``1/Z``; ``a`` and ``b`` take up the focal length, the step and a constant offset of the eye.  With two
    numbers, fitted by least squares on ``1/Z`` (:func:`fit_inverse_head`), nothing bends between the depths it was
    fitted at.  The 1–10–1 network, fitted at the training depths 1.0, 1.1, …, 2.0 m only, can: seed 1's parallax head
    was off by −0.78 cm at 1.05 m on the ideal readings ``f·b/Z``, and on sweeps at depths spread evenly over 1–2 m
    this form read 0.43 / 0.40 / 0.36 cm against the network's 0.43 / 0.43 / 0.37 (seeds 0–2), though fitted on the
    same data.  Depths are kept within half the nearest and twice the farthest depth fitted (``depth_bounds``): a
    reading beyond the eye's reach (a blind texture) reads as a bound, not as infinity."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("slope", torch.zeros((), dtype=torch.float64))  # a, 1/(m·px)
        self.register_buffer("intercept", torch.ones((), dtype=torch.float64))  # b, 1/m
        self.register_buffer("depth_bounds", torch.tensor([0.05, 20.0], dtype=torch.float64))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        lo, hi = self.depth_bounds.double()
        inv = (self.slope.double() * q.double() + self.intercept.double()).clamp(1.0 / hi, 1.0 / lo)
        return (1.0 / inv).to(q.dtype)


def fit_inverse_head(head: InverseDepthHead, q: torch.Tensor, d: torch.Tensor) -> DepthFit:
    """Fit ``head`` in place: ``(a, b)`` by least squares of ``a·q + b`` on ``1/d`` over all the depth data ``q`` (px),
    ``d`` (m), both ``(n,)`` (deterministic: no split is needed to stop it); the errors are reported as the network's
    are, every sample in the ``train`` split."""
    q = torch.as_tensor(q, dtype=torch.float64).reshape(-1)
    d = torch.as_tensor(d, dtype=torch.float64).reshape(-1)
    if q.shape != d.shape or q.numel() < 2:
        raise ValueError(f"depth data: {q.numel()} eye rotations and {d.numel()} depths; need as many, at least 2")
    if not (torch.isfinite(q).all() and torch.isfinite(d).all()) or bool((d <= 0).any()):
        raise ValueError("depth data contains NaN, inf or a depth ≤ 0")
    a = torch.stack([q, torch.ones_like(q)], 1)
    sol = torch.linalg.lstsq(a, (1.0 / d).unsqueeze(1), driver="gelsd").solution.reshape(-1)
    with torch.no_grad():
        head.slope.copy_(sol[0])
        head.intercept.copy_(sol[1])
        head.depth_bounds.copy_(torch.stack([0.5 * d.min(), 2.0 * d.max()]))
        e = head(q.unsqueeze(-1)).squeeze(-1).double() - d
    mae, rmse = float(e.abs().mean()), float(e.pow(2).mean().sqrt())
    return DepthFit(0, 0, "least_squares", {"train": rmse}, {"train": mae}, split_sizes={"train": int(q.numel())})


def fit_head(head: nn.Module, q: torch.Tensor, d: torch.Tensor, **kw) -> DepthFit:
    """Fit a depth head of either kind on ``q`` (px) → ``d`` (m): :func:`fit_inverse_head` for an
    :class:`InverseDepthHead`, else :func:`fit_depth_head` with ``kw``."""
    if isinstance(head, InverseDepthHead):
        return fit_inverse_head(head, q, d)
    return fit_depth_head(head, q, d, **kw)


def head_from_state(state: dict, hidden: int) -> nn.Module:
    """The depth head a ``state_dict`` is of: an :class:`InverseDepthHead` (it has ``slope``) or a
    :class:`DepthHead` of ``hidden`` units, loaded (float32 as a network is used)."""
    head = InverseDepthHead() if "slope" in state else DepthHead(int(hidden))
    head.load_state_dict({k: v if "slope" in state else v.float() for k, v in state.items()})
    return head


@torch.no_grad()
def head_q_range(
    head: nn.Module,
    depth_min: float,
    depth_max: float,
    max_shift: float,
    step: float = 0.05,
    fitted: tuple[float, float] | None = None,
) -> tuple[float, float] | None:
    """The least and the greatest eye reading ``q`` in ``[0, max_shift]`` px (on a grid ``step`` px apart) that
    ``head`` reads as a depth within ``[depth_min, depth_max]`` m: the readings it is calibrated for, whatever the
    body that produced its data.  ``fitted``: the least and greatest reading a network head was fitted on, beyond
    which its grid is not asked (the chapter-3 network goes flat outside its data, and a flat stretch inside the
    depths would stretch the range to the grid's end); an :class:`InverseDepthHead`'s line, ``1/Z`` linear in ``q``
    as the geometry is, holds beyond its data and is asked everywhere.  ``None`` where no reading of the grid maps
    into the range."""
    q = torch.arange(0.0, float(max_shift) + 1e-9, float(step), dtype=torch.float64)
    if fitted is not None and not isinstance(head, InverseDepthHead):
        q = q[(q >= float(fitted[0])) & (q <= float(fitted[1]))]
    d = head(q.to(input_dtype(head)).reshape(-1, 1)).reshape(-1).double()
    inside = q[torch.isfinite(d) & (d >= depth_min) & (d <= depth_max)]
    if inside.numel() == 0:
        return None
    return float(inside.min()), float(inside.max())


def input_dtype(head: nn.Module) -> torch.dtype:
    """The dtype a head's readings are given in (its buffers')."""
    return next(head.buffers()).dtype
