"""Inference on a user's own stereo pair: ``VergenceAgent.from_checkpoint(path).converge(left, right)`` fixates one
point, :meth:`VergenceAgent.disparity_map` a whole grid of them in one batched call.

The map goes coarse to fine.  A **scan** first codes the pair at every whole-pixel vergence of the range: the
pyramids of the whole left image and of the right image shifted by ``v`` are cut into the retina's patches once
(a grid point's window holds a 9 × 9 block of them at each scale, neighbouring points share most of them), the
coder gives every patch its reconstruction error, and a box mean gives every grid point its error ``e(v)``.  Its
minimum (refined by a parabola through its neighbours) starts each eye; the greedy **policy** then converges from
there for ``steps`` actions, as it was trained to, on the retina's own windows.  The estimate is the mean
vergence over the last :data:`~motionparallax.depth.confidence.SETTLE_STEPS` steps; its confidence
(:func:`~motionparallax.depth.confidence.map_confidence`) is how unique the scan's minimum is, lowered when the eye
kept moving or settled away from where the scan started it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from motionparallax.coding.retina import normalize_patches, pyr_down
from motionparallax.depth import confidence as conf
from motionparallax.envs.vergence import encode_views
from motionparallax.runtime.factory import load_trained_task
from motionparallax.sources.images import ImageError, to_grey_float

ALIGN = 8  # px: grid points on multiples of this share the scan's patch lattice exactly (coarse ×8, fine stride 8)
PATCH_PENALTIES = (0.015, 0.05)  # (P1, P2) of the semi-global aggregation, in units of the coder's error
PATCH_THRESHOLD = 0.02  # uniqueness below this is rejected (chosen on synthetic pairs: stereo_benchmark --calibrate)
LR_TOLERANCE = 1.0  # px: the left- and right-referenced maps must agree this well
EDGE_JUMP = 3.0  # px: a cell with a neighbour (within one step) this much nearer or farther straddles a depth edge
INTERP_TOLERANCE = 1.0  # px: pixels are interpolated between four kept cells that agree this well, else nearest
PATCH_SCALES = ("coarse", "fine", "finest")  # the patch volume codes full-resolution patches with the first of these


@dataclass
class VergenceResult:
    """``vergence``: final vergence in px (for a rectified pair: the disparity ``x_left − x_right`` of
    what lies in the window); ``trace``: the vergence after each step, starting with the initial one;
    ``confidence``: :func:`~motionparallax.depth.confidence.fixation_confidence` (larger: more trustworthy);
    ``curvature`` and ``spread``: what it is made of (error per px², px)."""

    vergence: float
    trace: list[float]
    confidence: float = float("nan")
    curvature: float = float("nan")
    spread: float = float("nan")


@dataclass
class DisparityMap:
    """A dense disparity map in the left image's pixels.

    ``disparity``, ``confidence``: ``(H, W)`` float32, each pixel its grid cell's estimate (``method="patch"``: the
    bilinear interpolation of the four cells around it where they are kept and agree), NaN where there is none
    or it was rejected (``confidence < threshold``; ``confidence`` stays set where only the threshold rejected).
    ``grid_x``, ``grid_y``: the grid points (px; ``method="patch"``: the cell centres, every ``info["lattice"]``
    px); ``grid_disparity``, ``grid_confidence``, ``grid_scan``:
    ``(len(grid_y), len(grid_x))`` per point (all of them, before rejection; ``grid_scan``: where the scan
    started the eye).  ``seconds``: the wall time of the map; ``info``: its settings."""

    disparity: np.ndarray
    confidence: np.ndarray
    grid_x: np.ndarray
    grid_y: np.ndarray
    grid_disparity: np.ndarray
    grid_confidence: np.ndarray
    grid_scan: np.ndarray
    threshold: float
    seconds: float
    info: dict = field(default_factory=dict)


def _pair(left, right) -> tuple[np.ndarray, np.ndarray]:
    lg, rg = to_grey_float(left, "left"), to_grey_float(right, "right")
    if lg.shape != rg.shape:
        raise ImageError(
            f"left image is {lg.shape[1]}×{lg.shape[0]} px, right is {rg.shape[1]}×{rg.shape[0]}: "
            "give a pair of the same size"
        )
    return lg, rg


class VergenceAgent:
    """A trained vergence agent, run with no learning and no exploration (its ``agent.readout``)."""

    def __init__(self, cfg, retina, coder, agent, device="cpu") -> None:
        self.cfg, self.retina, self.coder, self.agent, self.device = cfg, retina, coder, agent, torch.device(device)
        self.max_vergence = float(cfg.data.max_vergence)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> VergenceAgent:
        _, cfg, retina, coder, agent = load_trained_task(
            path, "vergence", "load it with DepthEstimator.from_checkpoint", device
        )
        return cls(cfg, retina, coder, agent, device)

    # --- batched cores: B eyes at once ---------------------------------------------------------------
    def errors_at(self, bank, lidx, lx, ridx, rx, y) -> torch.Tensor:
        """Reconstruction error summed over the scales (``(B,)``) of left windows at ``lx`` and right ones at
        ``rx`` (float, sub-pixel) of the bank's images ``lidx``/``ridx``, rows from ``y``."""
        views = self.retina.crop(bank, torch.cat([lidx, ridx]), torch.cat([lx, rx]), torch.cat([y, y]))
        _, err = encode_views(self.retina, self.coder, self.cfg.task.combine, views.contiguous(), None)
        return err.sum(-1)

    def curvature_at(self, bank, lidx, lx, ridx, rx, y, delta: float = conf.CURVATURE_DELTA) -> torch.Tensor:
        """:func:`~motionparallax.depth.confidence.curvature` of ``e`` when the right windows (at ``rx``) move by
        ``±delta``: three codings of every eye in one call."""
        e = self.errors_at(
            bank, lidx.repeat(3), lx.repeat(3), ridx.repeat(3), torch.cat([rx + delta, rx, rx - delta]), y.repeat(3)
        ).view(3, -1)
        return conf.curvature(e[0], e[1], e[2], delta)

    def fixate(self, bank, lidx, lx, ridx, rx, y, v0, steps: int, lo: float, hi: float) -> torch.Tensor:
        """``steps`` moves of ``B`` eyes that do not explore (``agent.readout``); the right window sits at ``rx − v``.
        Returns the ``(steps + 1, B)`` vergence traces, starting with ``v0``, clipped to ``[lo, hi]``."""
        v = v0.to(torch.float32).clone()
        lview = self.retina.crop(bank, lidx, lx, y).contiguous()
        trace = [v.clone()]
        for _ in range(steps):
            rview = self.retina.crop(bank, ridx, rx - v, y).contiguous()
            pooled, _ = encode_views(self.retina, self.coder, self.cfg.task.combine, lview, rview)
            v = (v + self.agent.move(pooled)).clamp(lo, hi)
            trace.append(v.clone())
        return torch.stack(trace)

    # --- one point -----------------------------------------------------------------------------------
    @torch.no_grad()
    def converge(
        self, left: np.ndarray, right: np.ndarray, steps: int = 10, center=None, start: float = 0.0
    ) -> VergenceResult:
        """Run ``steps`` greedy vergence steps on two images (numpy uint8/uint16/float, grey or RGB, same size).

        ``center``: ``(x, y)`` of the windows' centre in the left image (default: the image centre).
        ``start``: the vergence (px) the eye starts at — e.g. the disparity of the middle of a known depth range —
        and the middle of the ``±data.max_vergence`` it may move over.
        """
        lg, rg = _pair(left, right)
        h, w = lg.shape
        s = self.retina.view_size
        cx, cy = (w / 2.0, h / 2.0) if center is None else (float(center[0]), float(center[1]))
        x0, y0 = int(round(cx - s / 2)), int(round(cy - s / 2))
        m = int(np.ceil(self.max_vergence + conf.CURVATURE_DELTA))
        lo_x, hi_x = min(x0, x0 - start - m), max(x0 + s, x0 - start + s + m + 1)
        if y0 < 0 or y0 + s > h or lo_x < 0 or hi_x > w:
            raise ImageError(
                f"a {s} px window at centre ({cx:.0f}, {cy:.0f}) with vergences {start:g} ± {m} px does not fit "
                f"in a {w}×{h} px image: move center away from the border or use a larger image"
            )
        bank = torch.from_numpy(np.stack([lg, rg])).to(self.device)
        zero = torch.zeros(1, dtype=torch.long, device=self.device)
        y = torch.tensor([y0], device=self.device)
        x = torch.tensor([float(x0)], device=self.device)
        # The right window sits at x_left − v: vergence v = d brings a point of disparity d into register.
        trace = self.fixate(
            bank,
            zero,
            x,
            zero + 1,
            x,
            y,
            torch.full((1,), float(start), device=self.device),
            steps,
            start - self.max_vergence,
            start + self.max_vergence,
        )
        v = trace[-1]
        curv = self.curvature_at(bank, zero, x, zero + 1, x - v, y)
        spread = conf.settle_spread(trace)
        c = conf.fixation_confidence(curv, spread)
        return VergenceResult(
            float(v.item()),
            [float(t) for t in trace[:, 0].tolist()],
            float(c.item()),
            float(curv.item()),
            float(spread.item()),
        )

    # --- a grid of points ----------------------------------------------------------------------------
    def grid(self, shape: tuple[int, int], step: int, disparity_range: tuple[float, float]):
        """The grid points ``(xs, ys)`` of a map: every ``step`` px (on multiples of ``step``), wherever the left
        window fits in the image; raises :class:`ImageError` when the range does not fit or no point does."""
        h, w = shape
        s = self.retina.view_size
        lo, hi = float(disparity_range[0]), float(disparity_range[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ImageError(f"disparity_range=({lo:g}, {hi:g}): give (min, max) with min ≤ max")
        if int(step) < 1:
            raise ImageError(f"step={step}: the grid step must be ≥ 1 px")
        if hi - lo + s > w:
            raise ImageError(
                f"disparity_range=({lo:g}, {hi:g}) spans {hi - lo:g} px: with the {s} px window it does "
                f"not fit in a {w} px wide image"
            )
        half = s // 2
        step = int(step)
        first = lambda a: -(-a // step) * step  # noqa: E731  the first multiple of step ≥ a
        xs = np.arange(first(half), w - half + 1, step)
        ys = np.arange(first(half), h - half + 1, step)
        if xs.size == 0 or ys.size == 0:
            raise ImageError(
                f"no grid point fits: a {w}×{h} px image has no room for a {s} px window every {step} px; "
                f"use a larger image"
            )
        return xs, ys

    @torch.no_grad()
    def scan(
        self, lg: np.ndarray, rg: np.ndarray, xs: np.ndarray, ys: np.ndarray, vs: np.ndarray, chunk: int = 8
    ) -> torch.Tensor:
        """Reconstruction error ``(len(vs), len(ys), len(xs))`` of every grid point at every vergence ``vs``
        (whole px), summed over the scales, from patches shared between the points' windows."""
        dev = self.device
        lt = torch.from_numpy(lg).to(dev)
        rt = torch.from_numpy(rg).to(dev)
        w = lt.shape[1]
        total = torch.zeros(len(vs), len(ys), len(xs), device=dev)
        for name, spec in self.retina.scales.items():
            coder = self.coder.coders[name]
            lp, hp, wp = self._patch_map(lt[None], spec)  # (1, P, 64) normalised left patches
            # a grid point's window of this scale starts at centre − window/2; its patches on the lattice:
            unit = spec.downsample * spec.stride
            ix = np.clip(np.round((xs - spec.window / 2) / unit).astype(int), 0, wp - spec.per_side)
            iy = np.clip(np.round((ys - spec.window / 2) / unit).astype(int), 0, hp - spec.per_side)
            ix_t, iy_t = torch.from_numpy(ix).to(dev), torch.from_numpy(iy).to(dev)
            for c0 in range(0, len(vs), chunk):
                vv = vs[c0 : c0 + chunk]
                cols = torch.arange(w, device=dev)[None] - torch.as_tensor(vv, device=dev)[:, None].long()
                shifted = rt[:, cols.clamp(0, w - 1)].permute(1, 0, 2)  # (V, H, W): R_v(x) = R(x − v)
                rp, _, _ = self._patch_map(shifted, spec)
                x = torch.cat([lp.expand(len(vv), -1, -1), rp], -1)  # (V, P, 128)
                err = coder(x.reshape(-1, 1, x.shape[-1])).error.view(len(vv), 1, hp, wp)
                box = F.avg_pool2d(err, spec.per_side, stride=1)[:, 0]  # (V, hp − 8, wp − 8): window means
                total[c0 : c0 + len(vv)] += box[:, iy_t][:, :, ix_t]
        return total

    def _patch_map(self, img: torch.Tensor, spec) -> tuple[torch.Tensor, int, int]:
        """``(V, H, W)`` whole images → their normalised monocular patches of one scale on the image's own lattice
        ``(V, hp·wp, patch²)``, and ``hp``, ``wp``."""
        red = img
        for _ in range(spec.levels):
            red = pyr_down(red)
        cols = F.unfold(red.unsqueeze(1), kernel_size=spec.patch, stride=spec.stride)  # (V, patch², P)
        hp = (red.shape[1] - spec.patch) // spec.stride + 1
        wp = (red.shape[2] - spec.patch) // spec.stride + 1
        return normalize_patches(cols.transpose(1, 2)), hp, wp

    @torch.no_grad()
    def patch_volume(
        self, lg: np.ndarray, rg: np.ndarray, vs: np.ndarray, reference: str = "left", stride: int = ALIGN, chunk=8192
    ) -> torch.Tensor:
        """The reconstruction error ``(len(vs), h, w)`` of every 8 × 8 patch of the full-resolution reference image
        (every ``stride`` px) paired with the other image shifted by each whole-px ``v`` (edge-padded): the
        dictionary of the first scale of :data:`PATCH_SCALES` the checkpoint has (the coarse one: its atoms, learnt on
        ×8-reduced patches, are smooth, and its error varies smoothly with the shift) on unreduced patches.
        ``reference="left"``: left patch at ``x`` with the right one at ``x − v``; ``"right"``: right patch at ``x``
        with the left one at ``x + v`` (left first, as trained).  ``chunk``: patches coded a call."""
        dev = self.device
        coders = self.coder.coders
        coder = coders[next((s for s in PATCH_SCALES if s in coders), next(iter(coders)))]
        ref, oth = (lg, rg) if reference == "left" else (rg, lg)
        sign = 1 if reference == "left" else -1
        ref_t, oth_t = torch.from_numpy(ref).to(dev), torch.from_numpy(oth).to(dev)
        p = self.retina.patch

        def cut(img, sx):  # (H, W) → (rows, cols, p²) normalised patches every `stride` rows, `sx` columns
            cols = F.unfold(img[None, None], kernel_size=p, stride=(stride, sx))[0]
            return normalize_patches(cols.T).view((img.shape[0] - p) // stride + 1, -1, p * p)

        rp = cut(ref_t, stride)  # (hp, wp, p²)
        hp, wp = rp.shape[:2]
        # The other image's patches at every column, cut once: edge-padded by the range, so that the patch at
        # lattice column x − sign·v is the one the shifted, edge-padded image has at x.
        pad = int(np.abs(vs).max()) if len(vs) else 0
        other = cut(F.pad(oth_t[None], (pad, pad), mode="replicate")[0], 1)  # (hp, w + 2·pad − p + 1, p²)
        # A patch's correlations with the atoms are the sums of its halves' with the atoms' halves: the reference
        # half's once, the other image's once at every column; a shift then only selects columns — the lattice
        # column j sees the other image's column stride·j + pad − sign·v, a strided view (no GEMM, no gather).
        half = p * p
        atoms = coder.dictionary
        n_atoms = atoms.shape[0]
        ref_atoms, oth_atoms = (atoms[:, :half], atoms[:, half:]) if sign > 0 else (atoms[:, half:], atoms[:, :half])
        c_ref = (rp.reshape(-1, half) @ ref_atoms.T).view(hp, wp, n_atoms)
        c_oth = (other.reshape(-1, half) @ oth_atoms.T).view(hp, other.shape[1], n_atoms)
        parts = (slice(0, half), slice(half, 2 * half))
        ref_part, oth_part = parts if sign > 0 else parts[::-1]
        # One shift and a band of lattice rows (≈ chunk patches) a call: its correlations stay in cache for the picks.
        band = max(1, chunk // wp)
        out = torch.empty(len(vs), hp, wp, device=dev)
        x = torch.empty(band, wp, 2 * half, device=dev)
        corr = torch.empty(band, wp, n_atoms, device=dev)
        for i, v in enumerate(int(v) for v in vs):
            first = pad - sign * v
            cols = slice(first, first + stride * (wp - 1) + 1, stride)
            for r0 in range(0, hp, band):
                r1 = min(hp, r0 + band)
                xb, cb = x[: r1 - r0], corr[: r1 - r0]
                xb[..., ref_part] = rp[r0:r1]
                xb[..., oth_part] = other[r0:r1, cols]
                torch.add(c_oth[r0:r1, cols], c_ref[r0:r1], out=cb)
                code = coder(xb.view(-1, 1, 2 * half), corr=cb.view(-1, 1, n_atoms))
                out[i, r0:r1] = code.error.view(r1 - r0, wp)
        return out

    @torch.no_grad()
    def patch_map(
        self,
        left: np.ndarray,
        right: np.ndarray,
        step: int = ALIGN,
        disparity_range=(0, 64),
        threshold: float | None = None,
        penalties=PATCH_PENALTIES,
        lr_tolerance: float = LR_TOLERANCE,
        edge_jump: float | None = EDGE_JUMP,
        interpolate: bool = True,
    ) -> DisparityMap:
        """A disparity map from the coder's patch cost volume (see :meth:`disparity_map`, ``method="patch"``).

        The cells lie on a lattice of ``step / 2`` px (``step`` when it is odd), each with a ``patch + step`` px
        support; ``edge_jump``: a cell whose estimate differs by more than this (px) from one within ``step`` px is
        rejected (confidence 0; None: no such test); ``interpolate``: pixels between four kept cells that agree
        within :data:`INTERP_TOLERANCE` take their bilinear interpolation, the others their nearest cell's estimate."""
        t0 = time.perf_counter()
        lg, rg = _pair(left, right)
        h, w = lg.shape
        lo, hi = float(disparity_range[0]), float(disparity_range[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ImageError(f"disparity_range=({lo:g}, {hi:g}): give (min, max) with min ≤ max")
        step = int(step)
        p = self.retina.patch
        if step < 1:
            raise ImageError(f"step={step}: the grid step must be ≥ 1 px")
        if min(h, w) < p + step:
            raise ImageError(
                f"no grid point fits: a {w}×{h} px image has no room for {p + step} px cells; "
                f"use step < {min(h, w) - p}"
            )
        if hi - lo + p + step > w:
            raise ImageError(
                f"disparity_range=({lo:g}, {hi:g}) spans {hi - lo:g} px: with {p + step} px cells it does not fit "
                f"in a {w} px wide image"
            )
        lattice = step // 2 if step % 2 == 0 else step
        n_box = step // lattice + 1  # patches per side of a cell's support: p + step px
        vs = np.arange(math.floor(lo), math.ceil(hi) + 1)
        p1, p2 = (float(x) for x in penalties)
        maps = {}
        for ref in ("left", "right"):
            cost = box(self.patch_volume(lg, rg, vs, ref, lattice), n_box)
            if p2 > 0:
                cost = semi_global(cost, p1, p2)
            maps[ref] = winner(cost, vs)
        d_left, uniq = (t.cpu().numpy().astype(np.float32) for t in maps["left"])
        d_right = maps["right"][0].cpu().numpy()
        centre = (lattice * (n_box - 1) + p - 1) / 2.0  # of an n_box × n_box block of patches
        xs = lattice * np.arange(d_left.shape[1]) + centre
        ys = lattice * np.arange(d_left.shape[0]) + centre
        agree = left_right_agree(d_left, d_right, xs, lattice, lr_tolerance)
        keep = agree.copy()
        if edge_jump is not None:
            keep &= ~depth_edges(d_left, n_box - 1, float(edge_jump))
        gc = np.where(keep, uniq, 0.0).astype(np.float32)
        if threshold is None:
            threshold = PATCH_THRESHOLD
        disp, cmap = _dense(d_left, gc, xs, ys, (h, w), lattice, float(threshold), extend=True)
        if interpolate:
            disp = _interpolate(d_left, gc >= threshold, xs, ys, disp, INTERP_TOLERANCE)
        return DisparityMap(
            disp,
            cmap,
            xs,
            ys,
            d_left,
            gc,
            d_left.copy(),
            float(threshold),
            time.perf_counter() - t0,
            {
                "method": "patch",
                "step": step,
                "lattice": lattice,
                "support": p + lattice * (n_box - 1),
                "disparity_range": [lo, hi],
                "points": int(d_left.size),
                "scan_vergences": int(len(vs)),
                "penalties": [p1, p2],
                "left_right_agree": float(agree.mean()),
                "edge_jump": None if edge_jump is None else float(edge_jump),
                "not_edge": float(keep.sum() / max(agree.sum(), 1)),
                "interpolate": bool(interpolate),
            },
        )

    @torch.no_grad()
    def disparity_map(
        self,
        left: np.ndarray,
        right: np.ndarray,
        step: int = 8,
        disparity_range=(0, 64),
        steps: int = 6,
        threshold: float | None = None,
        batch: int = 512,
        progress=None,
        method: str = "patch",
    ) -> DisparityMap:
        """Fixate a grid of points (every ``step`` px) of a rectified pair and return a dense disparity map.

        ``disparity_range``: ``(min, max)`` px of ``d = x_left − x_right`` that the scan covers (the eyes may
        end up to 2 px beyond).  ``steps``: greedy policy actions after the scan.  ``threshold``: estimates with
        a lower confidence become NaN (default: the checkpoint's ``depthmap_threshold`` if it has one, else
        :data:`DEFAULT_THRESHOLD`; 0 keeps all).  ``batch``: eyes per coding call.  ``progress``: a callable
        ``(done, total)`` called after each batch (e.g. a progress bar's update).
        """
        if method == "patch":
            m = self.patch_map(left, right, step, disparity_range, threshold)
            if progress is not None:
                progress(1, 1)
            return m
        if method != "vergence":
            raise ValueError(f"method={method!r}: give 'patch' or 'vergence'")
        t0 = time.perf_counter()
        lg, rg = _pair(left, right)
        h, w = lg.shape
        xs, ys = self.grid((h, w), step, disparity_range)
        lo, hi = float(disparity_range[0]), float(disparity_range[1])
        vs = np.arange(math.floor(lo), math.ceil(hi) + 1)
        energy = self.scan(lg, rg, xs, ys, vs)  # (V, gy, gx)
        n_v = len(vs)
        k = energy.argmin(0)  # (gy, gx)
        km, kp = (k - 1).clamp(0, n_v - 1), (k + 1).clamp(0, n_v - 1)
        e0, em, ep = (energy.gather(0, i[None])[0] for i in (k, km, kp))
        den = em + ep - 2 * e0
        off = torch.where(
            (den > 0) & (k > 0) & (k < n_v - 1), 0.5 * (em - ep) / den.clamp_min(1e-12), torch.zeros_like(den)
        ).clamp(-0.5, 0.5)
        v_scan = (torch.as_tensor(vs, dtype=torch.float32, device=self.device)[k] + off).reshape(-1)

        # the policy, from the scan's minimum, on the retina's own windows of an edge-padded pair
        half = self.retina.view_size // 2
        margin = int(math.ceil(max(abs(lo), abs(hi)))) + 4
        bank = torch.from_numpy(
            np.stack(
                [
                    np.pad(lg, ((0, 0), (margin, margin)), mode="edge"),
                    np.pad(rg, ((0, 0), (margin, margin)), mode="edge"),
                ]
            )
        ).to(self.device)
        gx, gy = np.meshgrid(xs, ys)
        lx = torch.as_tensor((gx.reshape(-1) - half + margin).astype(np.float32), device=self.device)
        yy = torch.as_tensor((gy.reshape(-1) - half).astype(np.int64), device=self.device)
        n = lx.numel()
        traces = []
        for b0 in range(0, n, batch):
            sl = slice(b0, b0 + batch)
            m = lx[sl].numel()
            zero = torch.zeros(m, dtype=torch.long, device=self.device)
            traces.append(self.fixate(bank, zero, lx[sl], zero + 1, lx[sl], yy[sl], v_scan[sl], steps, lo - 2, hi + 2))
            if progress is not None:
                progress(min(b0 + batch, n), n)
        trace = torch.cat(traces, 1)  # (steps + 1, n)
        tail = trace[-min(conf.SETTLE_STEPS, trace.shape[0]) :]
        est = tail.mean(0)
        spread = conf.settle_spread(trace)
        uniq = conf.scan_uniqueness(energy.reshape(n_v, -1))
        c = conf.map_confidence(uniq, spread, (est - v_scan).abs())
        # no estimate where the right window at the estimate leaves the real image
        inside = (torch.as_tensor(gx.reshape(-1), device=self.device) - half - est >= 0) & (
            torch.as_tensor(gx.reshape(-1), device=self.device) + half - est <= w
        )
        est = torch.where(inside, est, torch.full_like(est, float("nan")))
        c = torch.where(inside, c, torch.full_like(c, float("nan")))
        if threshold is None:
            threshold = float(self.cfg.get("depthmap_threshold", DEFAULT_THRESHOLD) or DEFAULT_THRESHOLD)
        gd = est.view(len(ys), len(xs)).cpu().numpy().astype(np.float32)
        gc = c.view(len(ys), len(xs)).cpu().numpy().astype(np.float32)
        disp, cmap = _dense(gd, gc, xs, ys, (h, w), step, float(threshold))
        return DisparityMap(
            disp,
            cmap,
            xs,
            ys,
            gd,
            gc,
            v_scan.view(len(ys), len(xs)).cpu().numpy(),
            float(threshold),
            time.perf_counter() - t0,
            {
                "step": int(step),
                "disparity_range": [lo, hi],
                "steps": int(steps),
                "points": int(n),
                "scan_vergences": int(n_v),
                "method": "vergence",
            },
        )


# --- the patch cost volume (method="patch") ------------------------------------------------------------


def box(cost: torch.Tensor, n: int) -> torch.Tensor:
    """``(V, h, w)`` → the mean of each ``n × n`` block of neighbouring lattice cells (the last rows/columns
    edge-padded): 8 px patches every 4 px, ``n = 3``, become a 16 px support every 4 px."""
    if n <= 1:
        return cost
    return F.avg_pool2d(F.pad(cost[None], (0, n - 1, 0, n - 1), mode="replicate"), n, stride=1)[0]


def depth_edges(d: np.ndarray, radius: int, jump: float) -> np.ndarray:
    """Where a ``(h, w)`` map of cell estimates has a cell within ``radius`` cells (a square; the border
    edge-padded) whose estimate differs by more than ``jump``: the cell's support may straddle a depth edge."""
    h, w = d.shape
    pad = np.pad(d, radius, mode="edge")
    out = np.zeros((h, w), bool)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            out |= np.abs(pad[dy : dy + h, dx : dx + w] - d) > jump
    return out


def semi_global(cost: torch.Tensor, p1: float, p2: float) -> torch.Tensor:
    """Semi-global aggregation of a ``(V, h, w)`` cost volume along the lattice's 4 directions (rows both ways,
    columns both ways): ``L(p, d) = C(p, d) + min(L(p−r, d), L(p−r, d ± 1) + p1, min_k L(p−r, k) + p2) − min_k
    L(p−r, k)``, summed over the directions."""

    def run(c: torch.Tensor) -> torch.Tensor:  # (V, lines, length): the recursion along the last dim
        prev = c[:, :, 0]
        out = [prev]
        inf = torch.full_like(prev[:1], float("inf"))
        for t in range(1, c.shape[2]):
            m = prev.min(0, keepdim=True).values
            near = torch.minimum(torch.cat([prev[1:], inf]), torch.cat([inf, prev[:-1]])) + p1
            prev = c[:, :, t] + torch.minimum(torch.minimum(prev, near), m + p2) - m
            out.append(prev)
        return torch.stack(out, -1)

    ct = cost.transpose(1, 2)
    return run(cost) + run(cost.flip(2)).flip(2) + run(ct).transpose(1, 2) + run(ct.flip(2)).flip(2).transpose(1, 2)


def winner(cost: torch.Tensor, vs: np.ndarray, exclude: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``(V, ...)`` costs at whole-px vergences ``vs`` → the minimum refined by a parabola through its neighbours
    (px) and its uniqueness ``(e₂ − e₁) / e₁`` (``e₂``: the lowest cost more than ``exclude`` samples away)."""
    n = cost.shape[0]
    k = cost.argmin(0)
    e0, em, ep = (cost.gather(0, i[None])[0] for i in (k, (k - 1).clamp(0, n - 1), (k + 1).clamp(0, n - 1)))
    den = em + ep - 2 * e0
    inner = (den > 0) & (k > 0) & (k < n - 1)
    off = torch.where(inner, 0.5 * (em - ep) / den.clamp_min(1e-12), torch.zeros_like(den)).clamp(-0.5, 0.5)
    d = torch.as_tensor(vs, dtype=torch.float32, device=cost.device)[k] + off
    idx = torch.arange(n, device=cost.device).view(-1, *([1] * k.dim()))
    e2 = torch.where((idx - k[None]).abs() > exclude, cost, torch.full_like(cost, float("inf"))).min(0).values
    uniq = torch.nan_to_num((e2 - e0) / e0.clamp_min(1e-12), posinf=0.0)
    return d, uniq


def left_right_agree(d_left: np.ndarray, d_right: np.ndarray, centers: np.ndarray, step: int, tol: float) -> np.ndarray:
    """Where a left-referenced estimate ``d`` at ``x`` agrees within ``tol`` px with the right-referenced one at
    ``x − d`` (its nearest lattice cell; both maps on the same lattice of cell centres ``centers``), and ``x − d``
    lies in the right image (a cell that the right eye does not see is rejected)."""
    xr = centers[None, :] - d_left
    j = np.clip(np.round((xr - centers[0]) / step).astype(int), 0, d_right.shape[1] - 1)
    return (np.abs(d_left - np.take_along_axis(d_right, j, 1)) <= tol) & (xr >= 0)


DEFAULT_THRESHOLD = 0.03  # keeps about half of the motorcycle pair's grid points (docs/depthmaps.md)


def _dense(
    gd: np.ndarray,
    gc: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    shape,
    step: int,
    threshold: float,
    extend: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Grid estimates → ``(H, W)`` maps: each pixel takes its nearest grid point within half a step (its cell);
    NaN beyond the outer cells (``extend``: the outer cells reach to the border) and, in the disparity, where the
    confidence is below ``threshold``."""
    h, w = shape
    half = step / 2.0

    def nearest(grid, n):
        px = np.arange(n)
        i = np.clip(np.round((px - grid[0]) / step).astype(int), 0, len(grid) - 1)
        ok = np.abs(px - grid[i]) <= half
        return i, ok | extend

    ix, okx = nearest(xs, w)
    iy, oky = nearest(ys, h)
    d = gd[iy][:, ix].copy()
    c = gc[iy][:, ix].copy()
    out = ~(oky[:, None] & okx[None, :])
    d[out], c[out] = np.nan, np.nan
    d[~(c >= threshold)] = np.nan
    return d.astype(np.float32), c.astype(np.float32)


def _interpolate(
    gd: np.ndarray, kept: np.ndarray, xs: np.ndarray, ys: np.ndarray, nearest: np.ndarray, tol: float
) -> np.ndarray:
    """Bilinear interpolation of the cell estimates ``gd`` (on the lattice of cell centres ``xs``, ``ys``) to the
    pixels lying between four ``kept`` cells that agree within ``tol`` px; the other pixels keep ``nearest`` (the
    nearest cell's estimate, NaN where rejected).  Never across a rejected cell or a depth edge."""
    h, w = nearest.shape

    def frac(grid, n):
        if len(grid) < 2:
            return np.zeros(n, int), np.zeros(n, np.float32)
        f = np.clip((np.arange(n) - grid[0]) / (grid[1] - grid[0]), 0.0, len(grid) - 1 - 1e-6)
        i = np.floor(f).astype(int)
        return i, (f - i).astype(np.float32)

    (ix, ax), (iy, ay) = frac(xs, w), frac(ys, h)
    if len(xs) < 2 or len(ys) < 2:
        return nearest
    g = np.where(kept, gd, np.nan).astype(np.float32)
    c00, c01 = g[iy][:, ix], g[iy][:, ix + 1]
    c10, c11 = g[iy + 1][:, ix], g[iy + 1][:, ix + 1]
    corners = np.stack([c00, c01, c10, c11])
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(corners).all(0) & (corners.max(0) - corners.min(0) <= tol)
    top = c00 * (1 - ax)[None] + c01 * ax[None]
    bottom = c10 * (1 - ax)[None] + c11 * ax[None]
    inter = top * (1 - ay)[:, None] + bottom * ay[:, None]
    return np.where(ok & np.isfinite(nearest), inter, nearest).astype(np.float32)
