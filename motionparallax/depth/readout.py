"""Greedy fixation through whole sweeps: the eye states ``q`` that a trained parallax or looming agent settles on.

Used alike by the calibration after training (the depth data ``D``, eq. 3.1), the evaluation app and
:class:`~motionparallax.depth.estimator.DepthEstimator`, so that the depth head always reads ``q`` measured the
same way.  For each pair of successive frames ``(t, t+1)`` the window of frame ``t`` is centred at
``c_t`` and that of frame ``t+1`` at ``c_t − q``; the agent runs ``iterations`` moves without exploring
(``agent.readout``: the most probable action's, or the policy's expected move), and
the pair's reading is the mean of ``q`` over actions ``average_from..iterations`` (``average_from =
iterations`` is the thesis' single reading at the 14th iteration).  With ``pairs="all"`` the eye
tracks the object through the sweep — pair ``t+1`` starts where pair ``t`` ended, ``c_{t+1} = c_t − q_t``
— and the sweep's reading is the mean over its ``K − 1`` pairs; with ``pairs="one"`` only the first pair
is used.  ``task.depth.refine`` (``pair`` or ``joint``) then moves each reading to the minimum of the coder's
reconstruction error next to it (:func:`refine_reading`); the trace keeps where the eye itself went.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from motionparallax.coding.coder import MultiScaleCoder
from motionparallax.coding.retina import Retina
from motionparallax.envs.parallax import carry, first_view, pair_buffer, scaled_reach, second_view, window_range
from motionparallax.envs.vergence import encode_shared
from motionparallax.sources.projection import Camera, SweepGeometry

PAIRS = ("all", "one")
LATERAL = SweepGeometry(Camera(1, 1, 1.0))  # what a sweep without a geometry is read as: sideways shifts


REFINES = ("none", "pair", "joint")
VERTEX_OFFSETS = (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0)  # px about a reading where e(q) is probed


def parabola_vertex(e: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """The minimum of ``e`` ``(..., O)`` sampled at ``offsets`` ``(O,)`` (ascending, px) to a fraction of a pixel:
    the vertex of the parabola through the lowest sample and its two neighbours; the lowest sample itself where it
    is an end of the offsets or the three do not open upwards.  Returns the signed offset ``(...)``."""
    no = offsets.numel()
    best = e.argmin(-1)
    lo_i, hi_i = (best - 1).clamp_min(0), (best + 1).clamp_max(no - 1)
    inner = (best > 0) & (best < no - 1)
    u0 = torch.where(inner, offsets[lo_i] - offsets[best], -torch.ones_like(offsets[best]))
    u2 = torch.where(inner, offsets[hi_i] - offsets[best], torch.ones_like(offsets[best]))
    e_at = [e.gather(-1, i.unsqueeze(-1)).squeeze(-1) for i in (lo_i, best, hi_i)]
    g0, g2 = (e_at[0] - e_at[1]) / u0, (e_at[2] - e_at[1]) / u2
    a = (g2 - g0) / (u2 - u0)
    step = torch.where(inner & (a > 0), -(g0 - a * u0) / (2 * a.clamp_min(1e-12)), torch.zeros_like(a))
    return offsets[best] + step


def eyes_of(frames: torch.Tensor, sweep: torch.Tensor | None) -> tuple[torch.Tensor, int]:
    """Which sweep of ``frames`` ``(N, K, H, W)`` each eye reads, as a long tensor on the frames' device (``None``:
    eye ``i`` reads sweep ``i``), and the number of eyes."""
    if sweep is None:
        sweep = torch.arange(frames.shape[0], device=frames.device)
    sweep = sweep.to(frames.device, torch.long)
    return sweep, int(sweep.numel())


@dataclass
class SweepReading:
    """``shift``: ``(B,)`` the sweep's reading of ``q`` (px); ``pair_shift``: ``(B, n_pairs)`` each pair's
    reading; ``trace``: ``(B, n_pairs, iterations + 1)`` q before and after each action; ``pair_x``:
    ``(B, n_pairs)`` the centre column of frame ``t``'s window in pair ``t``; ``clamped``: ``(B,)`` whether a
    window had to be moved to stay inside the frames (its reading is then not of the point asked for);
    ``pair_y``: ``(B, n_pairs)`` the centre row (forward motion moves it too).  Forward, ``pair_shift`` and
    ``shift`` are pair 0's equivalents (:meth:`SweepGeometry.to_first`), ``trace`` the eye's own states."""

    shift: torch.Tensor
    pair_shift: torch.Tensor
    trace: torch.Tensor
    pair_x: torch.Tensor | None = None
    clamped: torch.Tensor | None = None
    pair_y: torch.Tensor | None = None

    FIELDS = ("shift", "pair_shift", "trace", "pair_x", "clamped", "pair_y")

    def select(self, index: torch.Tensor) -> SweepReading:
        """The readings of the eyes ``index`` (a long or bool tensor)."""
        return SweepReading(*(None if (v := getattr(self, f)) is None else v[index] for f in self.FIELDS))

    @classmethod
    def cat(cls, parts: list[SweepReading]) -> SweepReading:
        """The readings of several batches as one (on the CPU)."""

        def field(f):
            return None if getattr(parts[0], f) is None else torch.cat([getattr(p, f) for p in parts]).cpu()

        return cls(*(field(f) for f in cls.FIELDS))


@torch.no_grad()
def track_sweeps(
    frames: torch.Tensor,
    centers: torch.Tensor,
    retina: Retina,
    coder: MultiScaleCoder,
    agent,
    *,
    combine: str,
    start_shift: float,
    max_shift: float,
    iterations: int,
    average_from: int,
    pairs: str = "all",
    geometry: SweepGeometry | None = None,
    sweep: torch.Tensor | None = None,
    refine: str = "none",
) -> SweepReading:
    """Run the greedy agent on ``frames`` ``(B, K, H, W)`` (grey float) with frame 0's windows centred at
    ``centers`` ``(B, 2)`` = (x, y) px; returns a :class:`SweepReading`.  With ``sweep`` (``(B,)`` long), the
    frames are ``(N, K, H, W)`` and eye ``i`` reads sweep ``sweep[i]``: many points of one sweep share its frames
    (a depth map) instead of each holding a copy.  ``geometry``: the sweep's (``None``: sideways); forward, the
    second window is scaled (:func:`~motionparallax.envs.parallax.second_view`), the windows follow the expansion
    from pair to pair, and each pair's reading is turned into pair 0's (:meth:`SweepGeometry.to_first`) before
    they are averaged, so that the sweep's reading is of its first pair whichever pairs it came from.  ``refine``:
    the readings moved to the minimum of the coder's error near them (:func:`refine_reading`)."""
    if pairs not in PAIRS:
        raise ValueError(f"task.depth.pairs={pairs!r}: choose one of {PAIRS}")
    if refine not in REFINES:
        raise ValueError(f"task.depth.refine={refine!r}: choose one of {REFINES}")
    if not 1 <= average_from <= iterations:
        raise ValueError(f"task.depth.average_from={average_from} must lie in [1, ame_iteration={iterations}]")
    n, k, h, w = frames.shape
    dev = frames.device
    sweep, b = eyes_of(frames, sweep)
    if centers.shape[0] != b:
        raise ValueError(f"{centers.shape[0]} window centres for {b} eyes")
    geom = geometry if geometry is not None else LATERAL
    s = retina.view_size
    half = s // 2
    flat = frames.reshape(n * k, h, w)
    base = sweep * k
    cx = centers[:, 0].to(dev, torch.float32).clone()
    cy = centers[:, 1].to(dev, torch.float32).clone()
    if geom.forward:
        (ax, ay), (rx, ry) = geom.focus, scaled_reach(geom, s, max_shift)
        lo_x, hi_x, lo_y, hi_y = ax - rx, ax + rx, ay - ry, ay + ry
        if not (rx >= 0 and ry >= 0):
            raise ValueError(
                f"{w}×{h} px frames leave no room for {s} px windows scaled up to {geom.scale(max_shift):.3f}"
            )
        if (cy < lo_y).any() or (cy > hi_y).any():
            raise ValueError(
                f"window centre rows must lie within {ry:.0f} px of the focus of expansion (row {ay:g}) in a {h} px "
                "high frame, so that the scaled windows stay inside it"
            )
    else:
        lo_x, hi_x = half + max_shift, w - half - 1
        y0 = cy.round() - half
        if (y0 < 0).any() or (y0 + s > h).any():
            raise ValueError(f"window centre rows must leave {half} px above and below in a {h} px high frame")
    n_pairs = k - 1 if pairs == "all" else 1
    q = torch.full((b,), float(start_shift), device=dev)
    readings, traces, xs, ys = [], [], [], []
    clamped = torch.zeros(b, dtype=torch.bool, device=dev)
    pair = pair_buffer(retina, b, flat)  # room for the first views, then the second views of the moving eyes
    eyes = torch.arange(b, device=dev)  # each second view's first view: its own eye's
    for t in range(n_pairs):
        # Keep both windows inside the frames (the reading of a window that left the frame is meaningless).
        inside = cx.clamp(lo_x, hi_x)
        clamped |= (inside - cx).abs() > 1e-3
        cx = inside
        if geom.forward:
            inside = cy.clamp(lo_y, hi_y)
            clamped |= (inside - cy).abs() > 1e-3
            cy = inside
        xs.append(cx.clone())
        ys.append(cy.clone())
        first = first_view(geom, retina, flat, base + t, cx, cy, out=pair[:b])
        prepared = coder.prepare_shared(retina, first, combine)  # the first views' part, once for the pair's actions
        tr = [q.clone()]
        # An eye whose action left q where it was sees the same views again, and the greedy move is a function of
        # them: it would stand still for the rest of the pair.  So only the eyes still moving are coded (with the
        # most probable action, about half of a sweep map's actions are of eyes that have come to rest).
        moving = torch.ones(b, dtype=torch.bool, device=dev)
        for _ in range(iterations):
            act = eyes if bool(moving.all()) else moving.nonzero().reshape(-1)
            moved = q
            if act.numel():
                second = second_view(geom, retina, flat, (base + t)[act], cx[act], cy[act], q[act],
                                     out=pair[b : b + act.numel()])  # fmt: skip
                pooled, _ = encode_shared(retina, coder, combine, first, second, act, prepared)
                moved = q.clone()
                moved[act] = (q[act] + agent.move(pooled)).clamp(0.0, max_shift)
            moving &= moved != q
            q = moved
            tr.append(q.clone())
        tr = torch.stack(tr, -1)
        traces.append(tr)
        readings.append(geom.to_first(tr[:, average_from:].mean(-1), t))
        cx, cy = carry(geom, cx, cy, q)  # the eye carries its fixation into the next pair
    pair_shift = torch.stack(readings, 1)
    reading = SweepReading(
        pair_shift.mean(1), pair_shift, torch.stack(traces, 1), torch.stack(xs, 1), clamped, torch.stack(ys, 1)
    )
    kw = {"combine": combine, "max_shift": max_shift, "mode": refine, "geometry": geom, "sweep": sweep}
    return refine_reading(frames, reading, retina, coder, **kw)


@torch.no_grad()
def refine_reading(
    frames: torch.Tensor,
    reading: SweepReading,
    retina: Retina,
    coder: MultiScaleCoder,
    *,
    combine: str,
    max_shift: float,
    mode: str = "pair",
    geometry: SweepGeometry | None = None,
    sweep: torch.Tensor | None = None,
    offsets=VERTEX_OFFSETS,
) -> SweepReading:
    """``reading`` with each pair's ``q`` moved to the nearest minimum of the coder's reconstruction error: ``e(q)``
    probed at ``q + offsets`` (no learning), the vertex of the parabola through its lowest value and their
    neighbours (:func:`parabola_vertex`).  ``mode="pair"``: each pair on its own; ``"joint"``: one shift for the
    sweep, the vertex of ``e`` summed over its pairs about their mean reading (a rigid object shifts alike in every
    pair; forward, pair 0's equivalents).  The eye's trace and windows are unchanged: this refines what the depth
    head reads, not where the eye went; ``mode="none"`` returns ``reading`` itself.

    Why: the greedy eye stops where the policy no longer prefers a side, which on textures unlike the training
    set's can be 0.5–1 px off the minimum of ``e`` (the sweep evidence's ``vertex_px``); at 2 m a pixel is 7 cm
    of depth.  The minimum of the cost the agent itself was trained on is the better reading; the head is fitted on
    refined readings too (calibration goes through :func:`track_sweeps` with the same ``refine``).  Depth maps do
    not refine (:meth:`~motionparallax.depth.estimator.DepthEstimator.depth_map`)."""
    if mode not in REFINES:
        raise ValueError(f"task.depth.refine={mode!r}: choose one of {REFINES}")
    if mode == "none":
        return reading
    geom = geometry if geometry is not None else LATERAL
    dev = frames.device
    pair_q = reading.pair_shift.to(dev)  # (B, P), pair 0's equivalents
    p = pair_q.shape[1]
    off = torch.as_tensor(list(offsets), dtype=torch.float32, device=dev)
    base = pair_q if mode == "pair" else pair_q.mean(1, keepdim=True).expand(-1, p)
    # probe each pair in its own state: pair t's q for pair 0's base + offset (forward: not a constant offset)
    shifts = torch.stack([geom.from_first(base[:, t : t + 1] + off, t) for t in range(p)], 1)  # (B, P, O)
    e = pair_errors(frames, reading, shifts.clamp(0.0, max_shift), retina, coder, combine, geometry=geom, sweep=sweep)
    if mode == "pair":  # the offsets, and so the vertex, are in pair 0's px (each pair probed at its equivalents)
        refined = base + parabola_vertex(e, off)
    else:
        refined = (base[:, 0] + parabola_vertex(e.sum(1), off)).unsqueeze(1).expand(-1, p)
    refined = refined.clamp(0.0, max_shift).to(reading.pair_shift.device, reading.pair_shift.dtype).contiguous()
    return SweepReading(refined.mean(1), refined, reading.trace, reading.pair_x, reading.clamped, reading.pair_y)


@torch.no_grad()
def pair_errors(
    frames: torch.Tensor,
    reading: SweepReading,
    shifts: torch.Tensor,
    retina,
    coder,
    combine: str,
    *,
    geometry=None,
    sweep: torch.Tensor | None = None,
    centers: torch.Tensor | None = None,
    where: torch.Tensor | None = None,
) -> torch.Tensor:
    """``e(q)`` of every pair of every sweep ``(B, P, Q)``: pair ``t``'s window of frame ``t`` where ``reading`` put
    it (``pair_x``, ``pair_y``; a reading without ``pair_y``: the rows of ``centers``) against frame ``t+1`` at
    each of the pair's own eye states ``shifts`` ``(B, P, Q)`` (:func:`reconstruction_errors`); ``where``
    ``(B, P, Q)`` bool: only those are coded, the others are NaN."""
    n, k, h, w = frames.shape
    dev = frames.device
    sweep, b = eyes_of(frames, sweep)
    p = shifts.shape[1]
    cy = reading.pair_y if reading.pair_y is not None else centers[:, 1:2].to(torch.float32).expand(-1, p)
    first_index = (sweep.unsqueeze(1) * k + torch.arange(p, device=dev)).reshape(-1)
    return reconstruction_errors(
        frames.reshape(n * k, h, w),
        first_index,
        reading.pair_x.to(dev).reshape(-1),
        cy.to(dev).reshape(-1),
        shifts.reshape(b * p, -1),
        retina,
        coder,
        combine,
        geometry=geometry,
        where=None if where is None else where.reshape(b * p, -1),
    ).reshape(b, p, -1)


@torch.no_grad()
def reconstruction_errors(
    flat: torch.Tensor,
    first_index: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    shifts: torch.Tensor,
    retina,
    coder,
    combine: str,
    chunk: int = 2048,
    geometry=None,
    where: torch.Tensor | None = None,
) -> torch.Tensor:
    """``e(q)`` summed over scales for windows ``(M,)`` of frames ``first_index`` (centred at ``cx``, ``cy``) against
    frame ``first_index + 1`` at each eye state of ``shifts`` ``(M, Q)`` (shifted; scaled about the focus of
    expansion when ``geometry`` moves forward); returns ``(M, Q)``.  ``where`` ``(M, Q)`` bool: only those eye
    states are coded (a window with none is not cut either), the others are NaN."""
    geom = geometry if geometry is not None else LATERAL
    m, nq = shifts.shape
    dev = flat.device
    wanted = torch.ones(m, nq, dtype=torch.bool, device=dev) if where is None else where.to(dev)
    out = torch.full((m, nq), float("nan"), device=dev)
    rows, cols = wanted.nonzero(as_tuple=True)  # row-major: each window's eye states together, windows in order
    if len(rows) == 0:
        return out
    windows, counts = torch.unique_consecutive(rows, return_counts=True)
    # A chunk of whole windows with all their wanted eye states: each window's first view is cut (and, where the
    # coder shares it, coded) once for its second views (encode_shared).
    ends = torch.cumsum(counts, 0).tolist()
    firsts = flat.new_empty(min(len(windows), max(1, chunk // max(1, nq))), retina.view_size, retina.view_size)
    seconds = flat.new_empty(max(min(chunk, len(rows)), max(counts.tolist())), retina.view_size, retina.view_size)
    i, start = 0, 0
    while i < len(windows):
        j = i + 1  # the chunk's windows: as many as fit in `chunk` eye states, at least one
        while j < len(windows) and ends[j] - start <= chunk and j - i < len(firsts):
            j += 1
        stop = ends[j - 1]
        win = windows[i:j]
        first = first_view(geom, retina, flat, first_index[win], cx[win], cy[win], out=firsts[: j - i])
        r = rows[start:stop]
        second = second_view(
            geom, retina, flat, first_index[r], cx[r], cy[r], shifts[r, cols[start:stop]], out=seconds[: stop - start]
        )
        which = torch.repeat_interleave(torch.arange(j - i, device=dev), counts[i:j])
        _, err = encode_shared(retina, coder, combine, first, second, which)
        out[r, cols[start:stop]] = err.sum(-1)
        i, start = j, stop
    return out


def fixation_errors(
    reading: SweepReading, depths: torch.Tensor, geom: SweepGeometry, signed: bool = False
) -> torch.Tensor:
    """``|q − q*|`` after the last action of every pair (eq. 2.16), ``(B, n_pairs)``, with ``q*`` the pair's target
    (:meth:`SweepGeometry.target`: ``f·b/d`` sideways, px at the window's reference edge forward); ``signed``:
    ``q − q*`` (> 0: the eye went past the target)."""
    p = reading.trace.shape[1]
    target = torch.tensor([[float(geom.target(float(d), t)) for t in range(p)] for d in depths.tolist()])
    error = reading.trace[..., -1] - target.reshape(-1, p)
    return error if signed else error.abs()


def sweep_center_range(
    geom: SweepGeometry, depth: float, view: int, max_shift: float, min_radius: float = 0.0
) -> tuple[tuple[int, int], tuple[int, int]]:
    """Ranges of frame 0's window centre from which ideal tracking keeps every window of the sweep on the object
    and inside the frames: sideways ``c_t = c_0 − t·f·b/d``; forward ``c_t − a = (c_0 − a)·d/(d − t·b)`` about the
    focus ``a``, the right side at least ``min_radius`` px from it (mirror for the left)."""
    u_lo, u_hi, v_lo, v_hi = -np.inf, np.inf, -np.inf, np.inf
    ax, ay = geom.focus
    for t in range(geom.frames - 1):
        (ul, uh), (vl, vh) = window_range(geom, depth, t, view, 0.0, max_shift, min_radius if t == 0 else 0.0)
        if geom.forward:  # c_0 − a = (c_t − a)·(d − t·b)/d
            g = (depth - t * geom.baseline) / depth
            u_lo, u_hi = max(u_lo, ax + (ul - ax) * g), min(u_hi, ax + (uh - ax) * g)
            v_lo, v_hi = max(v_lo, ay + (vl - ay) * g), min(v_hi, ay + (vh - ay) * g)
        else:
            q = geom.target(depth)
            u_lo, u_hi = max(u_lo, ul + t * q), min(u_hi, uh + t * q)
            v_lo, v_hi = vl, vh
    u_lo, u_hi, v_lo, v_hi = int(np.ceil(u_lo)), int(np.floor(u_hi)), int(np.ceil(v_lo)), int(np.floor(v_hi))
    if u_lo > u_hi or v_lo > v_hi:
        raise ValueError(
            f"at depth {depth} m no window position keeps the {view} px windows on the object through "
            f"the sweep: enlarge task.object_size or narrow the depths"
        )
    return (u_lo, u_hi), (v_lo, v_hi)


def render_sweeps(
    source, depths, view: int, max_shift: float, rng: np.random.Generator, min_radius: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """One sweep per depth, each a new scene of ``source``: frames ``(B, K, H, W)`` and frame-0 window centres
    ``(B, 2)`` drawn where the whole sweep stays on the object (forward: left or right of the focus, at random)."""
    frames, centers = [], []
    geom = source.geometry
    for d in depths:
        frames.append(torch.from_numpy(np.ascontiguousarray(source.new_scene(float(d), rng))))
        (ul, uh), (vl, vh) = sweep_center_range(geom, float(d), view, max_shift, min_radius)
        u = int(rng.integers(ul, uh + 1))
        if geom.forward and rng.integers(2):
            u = geom.camera.width - u
        centers.append([u, int(rng.integers(vl, vh + 1))])
    return torch.stack(frames), torch.tensor(centers, dtype=torch.float32)
