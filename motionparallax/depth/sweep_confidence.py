"""How far to trust a sweep's depth: evidence the framework already computes, and one calibrated confidence.

After the greedy eye has read a sweep (:func:`motionparallax.depth.readout.track_sweeps`) the coder is asked
once more, with no learning, how well it reconstructs each pair at and around the reading.  A good reading sits
in a sharp, unique minimum of the reconstruction error ``e(q)`` that every pair of the sweep agrees on; the
readings that fail (a textureless window, a periodic texture, a window that mixes objects at different depths,
an eye that ran to the end of its range) break one of these.  :func:`sweep_evidence` measures, per sweep:

* ``pair_spread_px``: the standard deviation of the pairs' readings of ``q`` (one rigid object: they agree);
* ``jitter_px``: how much ``q`` still moves over a pair's averaging actions (mean over pairs; a policy that
  settled holds still);
* ``sharpness``: the curvature of ``e`` around the reading (a parabola fitted to ``e`` at ``±offsets`` px),
  relative to ``e`` at the reading (the median pair);
* ``offset_px``: how far the lowest ``e`` of those offsets lies from the reading (the median pair);
* ``vertex_px``: the same to a fraction of a pixel: the vertex of the parabola through the lowest ``e`` of the
  offsets and its two neighbours (the median pair);
* ``ambiguity``: ``e`` at the reading, as the scan's grid sees a shift (below), over the lowest ``e`` at least
  ``guard`` px away, over the scanned range of plausible ``q`` (≥ 1: another shift explains the pair as well — an
  aliased or flat texture; the worst pair);
* ``ambiguity_median``: the same, the median over the pairs;
* ``ambiguity_joint``: the same for the pairs together: ``e`` summed over the pairs at their readings (at the
  grid's resolution) over the lowest sum at one shift at least ``guard`` px from their mean reading (one rigid object
  shifts by the same ``q`` between every two successive frames, so a wrong shift has to explain every pair);
* ``texture``: the standard deviation of grey levels in frame 0's window;
* ``in_range``: whether ``q`` lies within the calibrated range of the depth head (plus a margin).

The scan codes the plausible range on a grid ``scan_step`` px apart, so it sees any other minimum at most
``scan_step/2`` px from its bottom, while the eye settles to a fraction of a pixel.  So the ambiguities take the
reading at the grid's resolution too: its ``e`` is the mean of ``e`` at ``±scan_step/2`` about it — in each pair's
own state, where forward (looming) a later pair's grid points lie farther apart (:func:`grid_resolution_error`).
Set against ``e`` at the reading itself, a sharp minimum between the grid's points looked worse than it is: bars
locked one period off kept a uniqueness of 1 (docs/integration.md, session 19).

:func:`confidence_from_evidence` folds them into one number in ``[0, 1]``: an expected depth uncertainty
``σ_d`` (the pairs' disagreement, the policy's unrest and the reading's distance to the minimum of ``e``, in px,
turned into metres through ``∂d/∂q = −d²/(f·b)``; looming: ``−(d − b)²/(R·b)``) times the uniqueness of the
sweep's minimum, ``confidence = u / (1 + σ_d / σ₀)``, times gates for ``in_range`` and a window left inside the
frames.  Its form has no fitted parameters; the threshold that decides which estimates to keep
(``task.depth.confidence_threshold``) was chosen on photographs that neither training nor the test set uses (see
``docs/sweep_maps.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from motionparallax.depth.readout import LATERAL, VERTEX_OFFSETS, eyes_of, pair_errors, parabola_vertex
from motionparallax.envs.parallax import first_view

UNIQUE_MARGIN = 0.1  # u = 1 once the readings' e is this far below any other plausible shift's
DEFAULT_THRESHOLD = 0.15  # the keep threshold of checkpoints whose config predates task.depth.confidence_threshold


def sweep_threshold(cfg) -> float:
    """The confidence a sweep's estimate needs to be kept: ``task.depth.confidence_threshold`` of ``cfg``."""
    value = cfg.task.depth.get("confidence_threshold")
    return DEFAULT_THRESHOLD if value is None else float(value)


@dataclass
class SweepEvidence:
    """Per sweep, ``(B,)`` each: see the module docstring."""

    pair_spread_px: torch.Tensor
    jitter_px: torch.Tensor
    sharpness: torch.Tensor
    offset_px: torch.Tensor
    ambiguity: torch.Tensor
    texture: torch.Tensor
    in_range: torch.Tensor
    ambiguity_median: torch.Tensor
    ambiguity_joint: torch.Tensor
    vertex_px: torch.Tensor

    FIELDS = (
        "pair_spread_px",
        "jitter_px",
        "sharpness",
        "offset_px",
        "ambiguity",
        "texture",
        "in_range",
        "ambiguity_median",
        "ambiguity_joint",
        "vertex_px",
    )

    def as_dict(self, i: int) -> dict:
        return {f: float(getattr(self, f)[i]) for f in self.FIELDS}

    @classmethod
    def cat(cls, parts: list[SweepEvidence]) -> SweepEvidence:
        return cls(*(torch.cat([getattr(p, f) for p in parts]).cpu() for f in cls.FIELDS))


@torch.no_grad()
def sweep_evidence(
    frames: torch.Tensor,
    centers: torch.Tensor,
    reading,
    retina,
    coder,
    *,
    combine: str,
    max_shift: float,
    q_range: tuple[float, float],
    average_from: int,
    sweep: torch.Tensor | None = None,
    geometry=None,
    offsets=VERTEX_OFFSETS,
    guard: float = 3.0,
    scan_step: float = 2.0,
    margin: float = 4.0,
    scan_where=None,
    joint_floor: float | None = None,
) -> SweepEvidence:
    """The evidence of :class:`SweepEvidence` for ``reading`` (a :class:`SweepReading` of ``frames``/``centers`` as
    :func:`track_sweeps` was given them, with the same ``geometry``); ``q_range``: the ``q`` of the depth head's
    farthest and nearest calibrated depths (px; forward, of the first pair: a pair ``t``'s offsets and scan are taken
    about its own state, :meth:`~motionparallax.sources.projection.SweepGeometry.from_first`). ``offsets`` (px,
    ascending) must hold 0 and ``±scan_step/2`` (the reading, and the reading at the grid's resolution: ValueError
    otherwise).  ``scan_where``: ``None`` (every sweep's plausible range is scanned), or a function of the evidence
    without the scan (its ``ambiguity`` fields NaN; on the frames' device) → ``(B,)`` bool, the sweeps to scan; the
    others keep NaN ambiguities (a depth map skips the scan of points whose confidence cannot reach its threshold,
    :func:`confidence_bound`).  ``joint_floor``: ``None`` (every field), or the scan measures ``ambiguity_joint`` only,
    as ``max(ambiguity_joint, joint_floor)`` (``ambiguity`` and ``ambiguity_median`` NaN): it codes the shifts at least
    ``guard`` px from the readings, pair after pair, and stops at a shift whose sum so far already shows the readings
    ``1 − joint_floor`` below it (a depth map: what :func:`confidence_from_evidence` cannot tell from ``u = 1``)."""
    geom = geometry if geometry is not None else LATERAL
    n, k, h, w = frames.shape
    dev = frames.device
    sweep, b = eyes_of(frames, sweep)
    pair_q = reading.pair_shift.to(dev)  # (B, P), pair 0's equivalents
    p = pair_q.shape[1]
    own_q = torch.stack([geom.from_first(pair_q[:, t], t) for t in range(p)], 1)  # each pair's own state
    flat = frames.reshape(n * k, h, w)
    cx = reading.pair_x.to(dev)  # (B, P)
    if reading.pair_y is not None:
        cy = reading.pair_y.to(dev)
    else:
        cy = centers[:, 1:2].to(dev, torch.float32).expand(-1, p)
    lo, hi = float(q_range[0]) - margin, float(q_range[1]) + margin
    grid = torch.arange(max(lo, 0.0), min(hi, max_shift) + 1e-6, scan_step, device=dev)  # pair 0's q
    scan_t = torch.stack([geom.from_first(grid, t) for t in range(p)], 0)  # (P, G): the grid as pair t's q
    q = own_q.reshape(-1, 1)
    off = torch.as_tensor(list(offsets), dtype=torch.float32, device=dev)
    if not bool((off[1:] > off[:-1]).all()):
        raise ValueError(f"offsets must ascend, got {list(offsets)}")
    if not (off == 0).any():
        raise ValueError("offsets must contain 0 (the reading itself)")
    no = off.numel()
    half = scan_step / 2.0
    if not ((off == half).any() and (off == -half).any()):
        raise ValueError(f"offsets must contain ±scan_step/2 = ±{half:g} px: the reading's e at the scan's resolution")
    shifts = (q + off).clamp(0, max_shift).reshape(b, p, -1)
    local = pair_errors(frames, reading, shifts, retina, coder, combine, geometry=geom, sweep=sweep, centers=centers)
    e0 = local[..., int((off == 0).nonzero()[0])].clamp_min(1e-8)
    # The reading as the scan's grid would see it (the module docstring): what the ambiguities set against the scan.
    e_grid = grid_resolution_error(local, off, pair_q, own_q, half, geom).clamp_min(1e-8)
    # Least-squares parabola e ≈ a·δ² + c·δ + e_c over the offsets: a/e0 is the sharpness of the minimum.
    basis = torch.stack([off.pow(2), off, torch.ones_like(off)], 1)  # (O, 3)
    coef = torch.linalg.lstsq(basis, local.reshape(-1, no).T).solution  # (3, B·P)
    sharp = (coef[0].reshape(b, p) / e0).median(1).values
    best = local.argmin(-1)  # (B, P)
    offset = off[best].abs().median(1).values
    # The minimum to a fraction of a pixel: the vertex of the parabola through the lowest e and its neighbours.
    vertex = parabola_vertex(local, off).abs().median(1).values
    spread, jitter = reading_unrest(reading, average_from)
    spread, jitter = spread.to(dev), jitter.to(dev)
    win = first_view(geom, retina, flat, sweep * k, cx[:, 0], cy[:, 0])
    texture = win.reshape(b, -1).std(-1)
    qs = reading.shift.to(dev)
    in_range = in_calibrated_range(qs, q_range, margin)
    nan = torch.full((b,), float("nan"), device=dev)
    ambiguity, amb_median, amb_joint = nan.clone(), nan.clone(), nan.clone()
    evidence = SweepEvidence(spread, jitter, sharp, offset, ambiguity, texture, in_range, amb_median, amb_joint, vertex)
    todo = torch.ones(b, dtype=torch.bool, device=dev) if scan_where is None else scan_where(evidence).to(dev)
    if bool(todo.any()):
        sel = todo.nonzero().reshape(-1)
        args = (
            frames,
            None if centers is None else centers[sel.to(centers.device)],
            reading.select(sel.cpu()),
            sweep[sel],
            pair_q[sel],
            e_grid[sel],
            grid,
            scan_t,
            retina,
            coder,
            combine,
            geom,
            max_shift,
            guard,
        )
        if joint_floor is None:
            ambiguity[sel], amb_median[sel], amb_joint[sel] = _scan(*args)
        else:
            amb_joint[sel] = _scan_joint(*args, floor=float(joint_floor))
    return SweepEvidence(*(getattr(evidence, f).cpu() for f in SweepEvidence.FIELDS))


def grid_resolution_error(local, off, pair_q, own_q, half: float, geom) -> torch.Tensor:
    """Each pair's ``e`` at its reading as the scan's grid sees a shift ``(B, P)``: the mean of ``e`` at the grid's
    half step either side of it.  The grid is ``2·half`` px apart in pair 0's ``q``; in pair ``t``'s own state its
    points near the reading lie at ``from_first(q₀ ± half, t)`` — ``±half`` sideways, wider apart forward (the
    later pairs' scale grows faster).  ``e`` there is read off ``local`` (``e`` at the reading ``+ off``, ``off``
    sorted) by linear interpolation, within the offsets' span: exactly ``e(±half)`` sideways, nothing more coded."""
    if not geom.forward:  # every pair's own q is pair 0's: e at ±half itself, among the offsets
        at = [int((off == v).nonzero()[0]) for v in (-half, half)]
        return 0.5 * (local[..., at[0]] + local[..., at[1]])
    steps = pair_q.new_tensor([-half, half])
    near = torch.stack([geom.from_first(pair_q[:, t : t + 1] + steps, t) for t in range(pair_q.shape[1])], 1)
    return 0.5 * (_interpolate(local, off, near[..., 0] - own_q) + _interpolate(local, off, near[..., 1] - own_q))


def _interpolate(values: torch.Tensor, at: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``values`` ``(B, P, O)`` given at the ascending ``at`` ``(O,)``, linearly interpolated at ``x`` ``(B, P)``
    (clamped to ``at``'s span; NaN: its middle).  Exactly ``values`` where ``x`` is one of ``at``."""
    x = torch.nan_to_num(x, nan=0.0).clamp(float(at[0]), float(at[-1])).contiguous()
    i = torch.searchsorted(at, x, right=True).clamp(1, at.numel() - 1)
    x0, x1 = at[i - 1], at[i]
    y0 = values.gather(-1, (i - 1).unsqueeze(-1)).squeeze(-1)
    y1 = values.gather(-1, i.unsqueeze(-1)).squeeze(-1)
    return y0 + (x - x0) / (x1 - x0) * (y1 - y0)


def reading_unrest(reading, average_from: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``pair_spread_px`` and ``jitter_px`` of :class:`SweepEvidence`, ``(B,)`` each: what the reading alone
    tells, before any coding."""
    pair_q = reading.pair_shift
    spread = pair_q.std(1, unbiased=False) if pair_q.shape[1] > 1 else pair_q.new_zeros(pair_q.shape[0])
    jitter = reading.trace[..., average_from:].std(-1, unbiased=False).mean(1)
    return spread, jitter


def in_calibrated_range(shift: torch.Tensor, q_range: tuple[float, float], margin: float = 4.0) -> torch.Tensor:
    """Whether each reading ``shift`` (px, of the first pair) lies within the depth head's calibrated ``q_range``,
    ± ``margin`` px: :attr:`SweepEvidence.in_range`."""
    return (shift >= float(q_range[0]) - margin) & (shift <= float(q_range[1]) + margin)


def _scan(frames, centers, reading, sweep, pair_q, e0, grid, scan_t, retina, coder, combine, geom, max_shift, guard):
    """The ambiguities of :class:`SweepEvidence` (worst pair, median pair, the pairs together) of the sweeps of
    ``reading``: ``e`` over the plausible range ``grid`` (pair 0's q; ``scan_t``: as each pair's own), against
    ``e0`` ``(B, P)``, each pair's ``e`` at its reading as the grid sees a shift (:func:`sweep_evidence`)."""
    b, p = pair_q.shape
    scan_q = scan_t.unsqueeze(0).expand(b, -1, -1).clamp(0, max_shift)
    scan = pair_errors(
        frames, reading, scan_q.contiguous(), retina, coder, combine, geometry=geom, sweep=sweep, centers=centers
    )
    far = (grid.view(1, 1, -1) - pair_q.unsqueeze(-1)).abs() >= guard
    e_far = torch.where(far, scan, torch.full_like(scan, float("inf"))).min(-1).values
    pair_amb = e0 / e_far.clamp_min(1e-8)  # (B, P)
    pair_amb = torch.where(torch.isfinite(pair_amb), pair_amb, torch.zeros_like(pair_amb))
    ambiguity = pair_amb.max(1).values
    amb_median = pair_amb.quantile(0.5, dim=1)
    # The pairs together: one rigid object moves by the same q between every pair of frames, so e summed over the
    # pairs at one shift scores that shift for the whole sweep; the readings against the best shift ≥ guard px away.
    far_joint = (grid.view(1, -1) - pair_q.mean(1, keepdim=True)).abs() >= guard  # (B, G)
    scan_joint = scan.sum(1)
    e_far_joint = torch.where(far_joint, scan_joint, torch.full_like(scan_joint, float("inf"))).min(-1).values
    amb_joint = e0.sum(1) / e_far_joint.clamp_min(1e-8)
    amb_joint = torch.where(torch.isfinite(amb_joint), amb_joint, torch.zeros_like(amb_joint))
    return ambiguity, amb_median, amb_joint


def _scan_joint(
    frames, centers, reading, sweep, pair_q, e0, grid, scan_t, retina, coder, combine, geom, max_shift, guard, floor
):
    """``max(ambiguity_joint, floor)`` of the sweeps of ``reading``: :func:`_scan`'s third value, the same function of
    the errors, from less coding.  Only the shifts at least ``guard`` px from the pairs' mean reading are coded, pair
    after pair, and a shift is dropped once the readings' sum over its sum so far is at most ``floor`` (``e ≥ 0``:
    the whole sum is no smaller, so its ratio is no larger; float sums of non-negative terms and float division are
    monotone too).  The shifts that stay are summed and divided as :func:`_scan` does, and a non-finite ratio is 0,
    as there.  The errors of checked frames are finite (images with NaN or inf are refused); a NaN error, which makes
    :func:`_scan`'s ratio NaN and so 0, may here fall on a shift already dropped."""
    if not (floor > 0.0 and math.isfinite(floor)):
        raise ValueError(f"joint_floor must be a finite number > 0, got {floor}")
    b, p = pair_q.shape
    g = grid.numel()
    dev = frames.device
    scan_q = scan_t.unsqueeze(0).expand(b, -1, -1).clamp(0, max_shift).contiguous()
    far = (grid.view(1, -1) - pair_q.mean(1, keepdim=True)).abs() >= guard  # (B, G)
    total = e0.sum(1).unsqueeze(1)
    scan = torch.full((b, p, g), float("nan"), device=dev)
    partial = torch.zeros(b, g, device=dev)
    alive = far.clone()
    for t in range(p):
        where = torch.zeros(b, p, g, dtype=torch.bool, device=dev)
        where[:, t] = alive
        scan[:, t] = pair_errors(
            frames, reading, scan_q, retina, coder, combine, geometry=geom, sweep=sweep, centers=centers, where=where
        )[:, t]
        partial = partial + torch.where(alive, scan[:, t], torch.zeros_like(partial))
        alive = alive & ~(total / partial.clamp_min(1e-8) <= floor)  # NaN compares False: such a shift stays
    scan_joint = torch.where(alive, scan.sum(1), torch.full_like(partial, float("inf")))
    amb_joint = total.squeeze(1) / scan_joint.min(-1).values.clamp_min(1e-8)
    amb_joint = torch.where(torch.isfinite(amb_joint), amb_joint, torch.zeros_like(amb_joint))
    return amb_joint.clamp_min(floor)


def q_range(task_cfg, geom) -> tuple[float, float]:
    """The first pair's ``q*`` (``f·b/d``; forward ``R·b/(d − b)``) at the task's farthest and nearest training
    depths: the range the depth head was calibrated on."""
    return float(geom.target(float(task_cfg.depth_max))), float(geom.target(float(task_cfg.depth_min)))


def confidence_from_evidence(
    ev: SweepEvidence,
    depth: torch.Tensor,
    geom,
    clamped: torch.Tensor | None = None,
    sigma0_m: float = 0.01,
    unique_margin: float = UNIQUE_MARGIN,
) -> torch.Tensor:
    """One confidence in ``[0, 1]`` per sweep from its :class:`SweepEvidence` and depth estimate (m):
    ``u / (1 + σ_d/σ₀)``.  ``u = clamp((1 − ambiguity_joint)/unique_margin, 0, 1)``: 1 when ``e`` of the pairs
    together at their readings (at the scan's resolution: the module docstring) is ``unique_margin`` (10 %) below
    its value at any other plausible shift, 0 when some other shift explains the pairs as well (one pair that is
    ambiguous on its own, a flat stretch of its window, lowers ``u`` only as far as it lowers the pairs' sum).
    ``σ_d = |∂d/∂q|·σ_q`` with ``σ_q = √(spread² + jitter² + vertex²)`` px and ``|∂d/∂q| = d²/(f·b)`` (forward:
    ``(d − b)²/(R·b)``): the disagreement of the pairs, the policy's unrest and the sub-pixel distance from the
    reading to the minimum of ``e``, in metres at the estimated depth; ``σ₀`` = 1 cm.  0 for a reading outside the
    calibrated range or of windows that had to be moved to stay in the frames."""
    unique = ((1.0 - ev.ambiguity_joint.cpu()) / unique_margin).clamp(0.0, 1.0)
    return _gated(unique / _spread_term(ev, depth, geom, sigma0_m), ev, clamped)


def confidence_bound(
    ev: SweepEvidence, depth: torch.Tensor, geom, clamped: torch.Tensor | None = None, sigma0_m: float = 0.01
) -> torch.Tensor:
    """The confidence of :func:`confidence_from_evidence` without its uniqueness ``u ≤ 1`` — ``1 / (1 + σ_d/σ₀)``
    with the same gates: an upper bound that needs no scan of the plausible range (NaN ambiguities are fine)."""
    return _gated(1.0 / _spread_term(ev, depth, geom, sigma0_m), ev, clamped)


def uncoded_bound(
    reading, depth: torch.Tensor, geom, q_range, average_from: int, clamped=None, sigma0_m: float = 0.01
) -> torch.Tensor:
    """A looser upper bound than :func:`confidence_bound`, before any coding: ``vertex_px ≥ 0`` and ``u ≤ 1``
    leave ``1 / (1 + σ_d/σ₀)`` with ``σ_q = √(spread² + jitter²)`` (:func:`reading_unrest`), with the same gates.
    A depth map probes the coder's error only where this reaches its threshold."""
    spread, jitter = reading_unrest(reading, average_from)
    term = _spread_term_px(torch.sqrt(spread.pow(2) + jitter.pow(2)), depth, geom, sigma0_m)
    return _gate(1.0 / term, in_calibrated_range(reading.shift.cpu(), q_range), clamped)


def _spread_term(ev: SweepEvidence, depth: torch.Tensor, geom, sigma0_m: float) -> torch.Tensor:
    """``1 + σ_d/σ₀`` of :func:`confidence_from_evidence`."""
    sigma_q = torch.sqrt(ev.pair_spread_px.pow(2) + ev.jitter_px.pow(2) + ev.vertex_px.pow(2)).cpu()
    return _spread_term_px(sigma_q, depth, geom, sigma0_m)


def _spread_term_px(sigma_q: torch.Tensor, depth: torch.Tensor, geom, sigma0_m: float) -> torch.Tensor:
    d = depth.detach().cpu().clamp_min(1e-3)
    dd_dq = geom.depth_per_px(d)  # |∂d/∂q|, m per px
    return 1.0 + dd_dq * sigma_q.cpu() / sigma0_m


def _gated(conf: torch.Tensor, ev: SweepEvidence, clamped: torch.Tensor | None) -> torch.Tensor:
    """0 for a reading outside the calibrated range or of windows that had to be moved."""
    return _gate(conf, ev.in_range, clamped)


def _gate(conf: torch.Tensor, in_range: torch.Tensor, clamped: torch.Tensor | None) -> torch.Tensor:
    conf = torch.where(in_range.cpu(), conf, torch.zeros_like(conf))
    if clamped is not None:
        conf = torch.where(clamped.cpu(), torch.zeros_like(conf), conf)
    return conf


FRACTIONS = tuple(round(0.1 * i, 1) for i in range(1, 11))


def sparsification(errors, confidence, fractions=FRACTIONS) -> list[dict]:
    """The sparsification curve: for each fraction ``x``, the error of the ``x`` most confident estimates
    (``{fraction, n, mae_m, max_abs_m, min_confidence}``); a calibrated confidence makes the error fall as ``x``
    does."""
    err = torch.as_tensor(errors, dtype=torch.float64).abs().reshape(-1)
    conf = torch.as_tensor(confidence, dtype=torch.float64).reshape(-1)
    order = torch.argsort(conf, descending=True, stable=True)
    rows = []
    for x in fractions:
        n = max(1, int(round(float(x) * err.numel())))
        sel = order[:n]
        rows.append(
            {
                "fraction": float(x),
                "n": n,
                "mae_m": err[sel].mean().item(),
                "max_abs_m": err[sel].max().item(),
                "min_confidence": conf[sel].min().item(),
            }
        )
    return rows


def kept_stats(errors, confidence, threshold: float) -> dict:
    """``{kept_fraction, mae_kept_m, max_abs_kept_m, n_kept}`` of the estimates whose confidence reaches
    ``threshold`` (the errors of none kept are NaN)."""
    err = torch.as_tensor(errors, dtype=torch.float64).abs().reshape(-1)
    keep = torch.as_tensor(confidence, dtype=torch.float64).reshape(-1) >= threshold
    n = int(keep.sum())
    nan = float("nan")
    return {
        "kept_fraction": n / max(1, err.numel()),
        "mae_kept_m": err[keep].mean().item() if n else nan,
        "max_abs_kept_m": err[keep].max().item() if n else nan,
        "n_kept": n,
    }


def choose_threshold(errors, confidence, gross_m: float = 0.10, mae_m: float | None = None, step: float | None = None):
    """The lowest threshold at which no kept estimate is off by more than ``gross_m`` (and, with ``mae_m``, the
    kept MAE is at most ``mae_m``); with ``step``, the lowest multiple of ``step`` above 0 that does (None if none
    does).  ``task.depth.confidence_threshold`` is ``choose_threshold(err, conf, 0.10, mae_m=0.01, step=0.05)`` of
    the validation sweeps (docs/sweep_maps.md), never of test data."""
    err = torch.as_tensor(errors, dtype=torch.float64).abs().reshape(-1)
    conf = torch.as_tensor(confidence, dtype=torch.float64).reshape(-1)
    if step is not None:
        for i in range(1, int(round(1.0 / step)) + 1):
            t = round(i * step, 6)
            keep = conf >= t
            if keep.any() and err[keep].max() <= gross_m and (mae_m is None or err[keep].mean() <= mae_m):
                return t
        return None
    if mae_m is not None:
        raise ValueError("mae_m needs step (the thresholds to try)")
    bad = conf[err > gross_m]
    if bad.numel() == 0:
        return float(conf.min()) if conf.numel() else 0.0
    above = conf[conf > bad.max()]
    return float(above.min()) if above.numel() else float(bad.max()) + 1e-6
