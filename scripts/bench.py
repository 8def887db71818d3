#!/usr/bin/env python
"""Training speed: agent-steps/s of the real training loop for B eyes in one batch, next to a plain
single-agent NumPy implementation of the same step and the machine's own fp32 GEMM rate.

    python scripts/bench.py                         # B in 1 16 64 256 1024 on the CPU
    python scripts/bench.py --device cuda --B 1 1024 16384 65536
    python scripts/bench.py --B 256 --threads 1 --out bench.json
    python scripts/bench.py --task parallax --B 1 4 16   # or --task looming: the sweep tasks' training loop
    python scripts/bench.py --profile               # also each native part's µs per agent-step, and the Python
    python scripts/bench.py --growth                # the cost over B, atoms, patches a scale and image size
    python scripts/bench.py --maps                  # the stereo map and the sweep map, seconds each

Threads (``--threads auto``, the default): every core, for every B — at B ≤ 4 the native step runs the
coarse and the fine scale side by side on two threads (``train.threads=2``), above that every thread
works on each scale in turn.  The training default, ``train.threads=1``, leaves the other core to a
parallel sweep's next job (README "Sweeps").

"Ours" is ``motionparallax.apps.train.run_training`` itself on the vergence task (``train.num_envs=B``, the
default config otherwise), timed by its own loop clock (policy, env step with the coder's learning,
natural actor-critic step, feature statistics, TensorBoard logging every 250 steps; set-up and the final
checkpoint excluded).  The NumPy loop below is one agent stepping exactly the same algorithm, written the
way a MATLAB-style implementation would be (whole-array ops over a view's patches, one agent, one step
at a time).  FLOPs per agent-step are counted from the algorithm (see ``flops_per_agent_step``), so the
achieved GFLOP/s can be set against the GEMM rate.  Writes a JSON file and prints a Markdown table.
"""

from __future__ import annotations

from motionparallax.apps.launch import before_torch_training

before_torch_training()  # first: the training app's OpenMP spinning, set before torch loads

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, UTC
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from motionparallax.accel import kernel as native
from motionparallax.accel import operators
from motionparallax.runtime.factory import build_coder, build_retina
from motionparallax.sources.image_bank import ImageBank
from motionparallax.sources.images import builtin_images
from motionparallax.coding.retina import pyramid_matrix
from motionparallax.apps.train import run_training
from motionparallax.runtime.cli import CONF_DIR

SCALES = ((128, 8, 1), (80, 2, 4))  # window, downsample, stride: the default coarse and fine scales
N_ATOMS, K, PATCH = 288, 10, 8


def gemm_rate(threads: int, device: str, n: int = 2048, reps: int = 10) -> float:
    """Best-of-3 fp32 GEMM rate (GFLOP/s) of an n×n product with torch on ``device``."""
    torch.set_num_threads(threads)
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    best = 0.0
    for _ in range(3):
        a @ b
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t) / 1e9)
    return best


def flops_per_agent_step(batch: int = 1, stimulus_period: int = 10) -> dict:
    """Floating-point operations per agent-step of the algorithm with ``batch`` eyes (a multiply-add is 2),
    counted as the native path does the work: the NumPy loop and ``coder.backend=torch`` form the
    residual and the gradient as dense GEMMs, ~24 MFLOP more per eye-step, which this count leaves out.

    Per eye and scale, with ``P`` patches of ``D = 2·8²`` and ``N`` atoms: the Gaussian pyramid of both
    views (two matmuls each), the correlations ``XΦᵀ`` (``2PDN``), ``k`` picks that each update ``N``
    correlations and ``D`` residual entries (``2kP(N + D)``) and the dictionary's gradient over the picks
    (``4kPD``); the first view of each stimulus is encoded once more (``1/stimulus_period``).  Once per
    step, shared by the batch: the Gram matrix of the updated atoms (``2N²D`` a scale).  The agent's few
    thousand operations per eye are counted too.  These are the algorithm's FLOPs: at B ≤ 4 the native step
    does less than this — the pyramids as banded passes (~1/5 of the dense products) and only the Gram rows
    of the atoms that moved (~60 % at B = 1) — so there "GFLOP/s" is the algorithm's rate, not the GEMMs'.
    """
    enc = grad = gram = 0.0
    d = 2 * PATCH * PATCH
    for window, down, stride in SCALES:
        r = window // down
        per_side = (r - PATCH) // stride + 1
        p = per_side**2
        enc += 2 * (2 * r * window * window + 2 * r * window * r) + 2 * p * d * N_ATOMS + 2 * K * p * (N_ATOMS + d)
        grad += 4 * K * p * d
        gram += 2 * N_ATOMS * N_ATOMS * d
    f, a = 2 * N_ATOMS, 5
    agent = 2 * a * f * 4 + 10 * f
    per_eye = enc * (1 + 1 / stimulus_period) + grad + agent
    return {"per_eye": per_eye, "per_step_shared": gram, "total": per_eye + gram / batch}


# ----------------------------------------------------------------------------------------------------
# The reference: one agent, one step at a time, in NumPy.
# ----------------------------------------------------------------------------------------------------


class NumpyVergenceAgent:
    """The whole training step of the vergence task for a single eye, in NumPy (float32).

    Same algorithm as the package: views cropped with sub-pixel interpolation, a Gaussian pyramid per
    scale, 8×8 patches normalised per eye, matching pursuit in the Gram form, one gradient step on the
    dictionary and renormalisation, z-scored features, a Gibbs policy and the natural actor-critic's
    recurrences, with the same step-size annealing.
    """

    def __init__(self, images: list[np.ndarray], seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.images = [im.astype(np.float32) for im in images]
        self.pyr = [pyramid_matrix(w, int(np.log2(dn))).numpy() for w, dn, _ in SCALES]
        self.dicts, self.grams = [], []
        for _ in SCALES:
            phi = self.rng.standard_normal((N_ATOMS, 2 * PATCH * PATCH)).astype(np.float32)
            phi /= np.linalg.norm(phi, axis=1, keepdims=True)
            self.dicts.append(phi)
            self.grams.append(phi @ phi.T)
        f = N_ATOMS * len(SCALES)
        self.actions = np.array([-2, -1, 0, 1, 2], np.float32)
        self.theta = (0.01 * self.rng.standard_normal((5, f))).astype(np.float32)
        self.v = (0.01 * self.rng.standard_normal(f)).astype(np.float32)
        self.w = np.zeros((5, f), np.float32)
        self.j = 0.0
        self.mean, self.var, self.count = np.zeros(f, np.float32), np.ones(f, np.float32), 0
        self.t = 0
        self._new_stimulus()
        self.pooled, _ = self._observe(learn=False)
        self._update_stats(self.pooled)

    def _new_stimulus(self) -> None:
        self.img = self.images[self.rng.integers(len(self.images))]
        h, w = self.img.shape
        self.x0 = int(self.rng.integers(27, w - 128 - 27))
        self.y0 = int(self.rng.integers(0, h - 128 + 1))
        self.disparity = float(self.rng.integers(-10, 11))
        self.vergence, self.iteration = 0.0, 0

    def _views(self) -> tuple[np.ndarray, np.ndarray]:
        y, x = self.y0, self.x0
        left = self.img[y : y + 128, x : x + 128]
        xr = x + self.disparity - self.vergence
        xi = int(np.floor(xr))
        fr = np.float32(xr - xi)
        block = self.img[y : y + 128, xi : xi + 129]
        right = block[:, :128] + fr * (block[:, 1:] - block[:, :128])
        return left, right

    @staticmethod
    def _patches(reduced: np.ndarray, stride: int) -> np.ndarray:
        win = np.lib.stride_tricks.sliding_window_view(reduced, (PATCH, PATCH))[::stride, ::stride]
        p = win.reshape(-1, PATCH * PATCH)
        p = p - p.mean(1, keepdims=True)
        return p / (np.linalg.norm(p, axis=1, keepdims=True) + 1e-8)

    def _observe(self, learn: bool) -> tuple[np.ndarray, float]:
        left, right = self._views()
        pooled, err = [], 0.0
        eta = 0.5 / (1.0 + self.t / 300.0)
        for s, (window, _, stride) in enumerate(SCALES):
            off = (128 - window) // 2
            a = self.pyr[s]
            vecs = [self._patches(a @ v[off : off + window, off : off + window] @ a.T, stride) for v in (left, right)]
            x = np.concatenate(vecs, 1)
            phi, gram = self.dicts[s], self.grams[s]
            corr = x @ phi.T
            coef = np.zeros_like(corr)
            rows = np.arange(x.shape[0])
            for _ in range(K):
                idx = np.abs(corr).argmax(1)
                c = corr[rows, idx]
                coef[rows, idx] += c
                corr -= c[:, None] * gram[idx]
            resid = x - coef @ phi
            xsq = (x * x).sum(1) + 1e-8
            err += float(((resid * resid).sum(1) / xsq).mean())
            pooled.append((coef * coef).sum(0))
            if learn:
                grad = -2.0 * (coef.T @ (resid / xsq[:, None])) / x.shape[0]
                phi -= eta * grad
                phi /= np.maximum(np.linalg.norm(phi, axis=1, keepdims=True), 1e-8)
                self.grams[s] = phi @ phi.T
        return np.concatenate(pooled), err

    def _features(self, pooled: np.ndarray) -> np.ndarray:
        return (pooled - self.mean) / np.sqrt(self.var + 1e-6) * (0.5 / np.sqrt(pooled.shape[0]))

    def _update_stats(self, pooled: np.ndarray) -> None:
        self.count += 1
        rho = max(1.0 / self.count, 1e-3)
        self.mean += rho * (pooled - self.mean)
        if self.count > 1:
            self.var = (1 - rho) * self.var + rho * (pooled - self.mean) ** 2

    def step(self) -> None:
        c = 1.0 / (1.0 + self.t / 10000.0)
        alpha, beta, xi = 0.1 * c, 0.01 * c, 0.01 * c
        f = self._features(self.pooled)
        logits = self.theta @ f
        pi = np.exp(logits - logits.max())
        pi /= pi.sum()
        act = int(self.rng.choice(5, p=pi))
        self.vergence = float(np.clip(self.vergence + self.actions[act], -16, 16))
        self.iteration += 1
        pooled_next, err = self._observe(learn=True)
        r = -err
        f_next = self._features(pooled_next)
        self.j = (1 - xi) * self.j + xi * r
        delta = r - self.j + self.v @ f_next - self.v @ f
        self.v += alpha * delta * f
        psi = (np.eye(5, dtype=np.float32)[act] - pi)[:, None] * f[None, :]
        self.w += -alpha * psi * (psi * self.w).sum() + alpha * delta * psi
        self.theta = self.theta * (1 - beta * 0.01) + beta * self.w
        if self.iteration >= 10:
            self._new_stimulus()
            pooled_next, _ = self._observe(learn=False)
        self.pooled = pooled_next
        self._update_stats(self.pooled)
        self.t += 1


def bench_numpy(steps: int) -> dict:
    """The NumPy loop's agent-steps/s (its BLAS uses the threads it starts with, normally all cores)."""
    agent = NumpyVergenceAgent(builtin_images(32, 320), seed=0)
    for _ in range(20):
        agent.step()
    t = time.perf_counter()
    for _ in range(steps):
        agent.step()
    wall = time.perf_counter() - t
    return {"steps": steps, "wall_s": wall, "agent_steps_per_s": steps / wall}


def compute_floor_us(threads: int, steps: int = 2000) -> float | None:
    """µs per B = 1 step of the coder's compute alone, on ``threads`` threads: the native operator that crops the two
    views and, per scale, runs the pyramid, the patch pass, the correlation GEMM, matching pursuit, the
    learning step and the Gram rows of the moved atoms (``operators.code_shifted_pairs``),
    called back to back (no policy, NAC, env bookkeeping or logging).  It bounds what a B = 1 training step
    on as many threads can cost.  None without the native step."""
    if not operators.load():
        return None
    torch.set_num_threads(threads)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["train.num_envs=1"])
    retina = build_retina(cfg.coder)
    coder = build_coder(cfg.coder, retina, torch.Generator().manual_seed(0))
    bank = ImageBank(builtin_images(32, 320), retina.view_size, margin=26.0)
    index, x0, y0 = torch.tensor([3]), torch.tensor([60]), torch.tensor([40])
    shift = torch.tensor([2.5])
    coding = operators.CodingArgs.of(retina, coder, "concat")

    def step() -> None:
        operators.code_shifted_pairs(bank, index, x0, y0, shift, coding, True)

    for _ in range(100):
        step()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t) / steps * 1e6


def profiled_training(cfg, out: str) -> tuple[dict, dict]:
    """``run_training`` with the native operators' clocks on (``operators.profile``) from the start to the end of
    its loop (the run's summary is made right after the loop, before any depth calibration): its summary and
    the seconds of each part.  The set-up's first views (one coding call) are in the parts too."""
    import motionparallax.apps.train as train_app

    parts: dict = {}
    made = train_app.run_summary

    def summary_after_loop(*args, **kwargs):
        parts.update(operators.profile(False))
        return made(*args, **kwargs)

    operators.profile(True)
    train_app.run_summary = summary_after_loop
    try:
        summary = run_training(cfg, out)
    finally:
        train_app.run_summary = made
        operators.profile(False)
    return summary, parts


def breakdown(r: dict) -> dict:
    """µs per agent-step of each native part (thread time), of the operator calls (wall) and of the rest of the
    loop (Python: the env's and agent's argument lists, bookkeeping, logging), from a profiled run ``r``."""
    n = r["steps"] * r["B"]
    us = {k: v / n * 1e6 for k, v in r["parts"].items()}
    us["python"] = max(r["wall_s"] - r["parts"]["operators"], 0.0) / n * 1e6
    us["loop"] = r["wall_s"] / n * 1e6
    return us


def bench_ours(
    batch: int,
    steps: int,
    threads: int,
    device: str,
    backend: str,
    fused: bool = True,
    task: str = "vergence",
    profile: bool = False,
    extra: tuple[str, ...] = (),
) -> dict:
    overrides = [
        f"task={task}",
        f"train.num_envs={batch}",
        f"train.steps={steps}",
        "train.progress=false",
        f"train.threads={threads}",
        "train.checkpoint_every=1000000000",
        "train.atoms_every=1000000000",
        f"device={device}",
        f"coder.backend={backend}",
        f"train.fused={str(fused).lower()}",
    ]
    if task != "vergence":  # the depth calibration after the loop is not timed; keep it short
        overrides += ["task.depth.calibration_sweeps=1", "task.depth.max_epochs=5"]
    overrides += list(extra)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    parts = None
    with tempfile.TemporaryDirectory() as out:
        if profile and device == "cpu" and operators.load():
            summary, parts = profiled_training(cfg, out)
        else:
            summary = run_training(cfg, out)
    return {
        "B": batch,
        "fused": fused,
        "steps": steps,
        "wall_s": summary["wall_time_s"],
        "agent_steps_per_s": summary["agent_steps_per_s"],
        "steps_per_s": summary["agent_steps_per_s"] / batch,
        **({"parts": parts} if parts is not None else {}),
    }


# How the cost grows: each axis varied from the default vergence step at one B (the others as the default).
# Patches: both scales' windows 1, 1.25 and 1.5 times as large, so 81, 169 and 289 patches a scale.
GROWTH = {
    "B": [(f"{b}", b, ()) for b in (1, 4, 16, 64, 256, 1024)],
    "atoms": [(f"{n}", 64, (f"coder.n_atoms={n}",)) for n in (288, 576)],
    "patches": [
        (f"{p}", 64, (f"coder.scales.coarse.window={w}", f"coder.scales.fine.window={f}"))
        for p, w, f in ((81, 128, 80), (169, 160, 112), (289, 192, 144))
    ],
    "image px": [(f"{n}²", 64, (f"data.builtin_size={n}",)) for n in (320, 640, 1280)],
}


def bench_growth(args, threads: int) -> list[dict]:
    """The training loop's cost along each axis of :data:`GROWTH`, profiled (µs per agent-step per part)."""
    rows = []
    for axis, cases in GROWTH.items():
        for label, b, extra in cases:
            steps = int(min(args.max_steps, max(args.min_steps, args.agent_steps // b)))
            r = bench_ours(b, steps, threads, "cpu", args.backend, profile=True, extra=extra)
            r.update(axis=axis, value=label, threads=threads, overrides=list(extra))
            if "parts" in r:
                r["us_per_agent_step"] = breakdown(r)
            rows.append(r)
            print(f"{axis} = {label} (B = {b}): {r['agent_steps_per_s']:.0f} agent-steps/s", flush=True)
    print("\n| axis | value | B | agent-steps/s | µs per agent-step | × the first | coder µs (picks, correlations) |")
    print("|---|---|---|---|---|---|---|")
    first = {}
    for r in rows:
        us = 1e6 / r["agent_steps_per_s"]
        base = first.setdefault(r["axis"], us)
        parts = r.get("us_per_agent_step", {})
        coder = f"{parts['picks']:.0f}, {parts['correlations']:.0f}" if parts else ""
        print(
            f"| {r['axis']} | {r['value']} | {r['B']} | {r['agent_steps_per_s']:.0f} | {us:.0f} | {us / base:.2f} | "
            f"{coder} |"
        )
    return rows


def quick_checkpoint(task: str, out: Path, threads: int) -> Path:
    """A short training run of ``task`` (the map's time does not depend on how well it learned)."""
    over = [f"task={task}", "train.steps=300", "train.progress=false", f"train.threads={threads}"]
    if task != "vergence":
        over += ["task.depth.calibration_sweeps=1", "task.depth.max_epochs=5"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=over)
    run_training(cfg, out)
    return out


def bench_maps(args, threads: int) -> dict:
    """Seconds for the stereo disparity map of the motorcycle pair (741 × 500 after the dataset's crop is
    loaded, step 8, range 0–64) and the depth map of a 640 × 480 five-frame sweep (step 16), each once after a
    warm-up call, with the checkpoints given or short runs trained here."""
    from skimage import data as skdata

    from motionparallax.depth.disparity import VergenceAgent
    from motionparallax.depth.estimator import DepthEstimator
    from motionparallax.sources.projection import ShiftSweeps

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        verg = args.vergence_checkpoint or quick_checkpoint("vergence", Path(tmp) / "v", threads)
        par = args.parallax_checkpoint or quick_checkpoint("parallax", Path(tmp) / "p", threads)
        agent = VergenceAgent.from_checkpoint(verg)
        est = DepthEstimator.from_checkpoint(par)
    left, right, _ = skdata.stereo_motorcycle()
    out = {"threads": threads, "stereo_shape": list(left.shape[:2])}
    agent.disparity_map(left[:200, :200], right[:200, :200], step=32, disparity_range=(0, 16))  # warm-up
    t = time.perf_counter()
    m = agent.disparity_map(left, right, step=8, disparity_range=(0, 64))
    out["stereo_map_s"] = time.perf_counter() - t
    out["stereo_points"] = int(m.grid_disparity.size)
    frames = list(ShiftSweeps(builtin_images(8, 640), est.geometry).new_scene(1.5, np.random.default_rng(0)))
    est.depth_map(frames, step=64)  # warm-up
    t = time.perf_counter()
    sm = est.depth_map(frames, step=16)
    out["sweep_map_s"] = time.perf_counter() - t
    out["sweep_shape"] = list(frames[0].shape[:2])
    out["sweep_points"] = int(len(sm.points))
    print(
        f"stereo map {out['stereo_shape'][1]}×{out['stereo_shape'][0]}, step 8, range 0–64: "
        f"{out['stereo_map_s']:.2f} s ({out['stereo_points']} points); sweep map {out['sweep_shape'][1]}×"
        f"{out['sweep_shape'][0]}, 5 frames, step 16: {out['sweep_map_s']:.2f} s ({out['sweep_points']} points); "
        f"{threads} thread(s)",
        flush=True,
    )
    return out


def print_breakdown(rows: list[dict], task: str) -> None:
    """The profiled rows as a table: µs per agent-step of each part, and for vergence the correlations' GFLOP/s
    against the count (``2PDN`` per patch set, the first view of a stimulus once more) and ns per pick."""
    parts = [p for p in operators.PROFILE_PARTS if p != "operators"]
    print("\nµs per agent-step (native parts: thread time, two threads' parts add up; Python: the loop's wall")
    print("time outside the operator calls)\n")
    extra = " corr. GFLOP/s | ns a pick |" if task == "vergence" else ""
    print("| B | loop | " + " | ".join(parts) + " | Python |" + extra)
    print("|---" * (len(parts) + 3 + (2 if extra else 0)) + "|")
    patches = sum(((w // d - PATCH) // s + 1) ** 2 for w, d, s in SCALES)  # patches per view pair, all scales
    for r in rows:
        us = r.get("us_per_agent_step")
        if us is None:
            continue
        cells = [f"{us[p]:.1f}" for p in parts]
        tail = ""
        if extra:
            corr = 2 * patches * 2 * PATCH * PATCH * N_ATOMS * 1.1  # per agent-step, the 10th-step first views
            picks = patches * K * 1.1
            gflops = corr / (us["correlations"] * 1e3) if us["correlations"] else float("nan")
            tail = f" {gflops:.0f} | {us['picks'] * 1e3 / picks:.0f} |"
        print(f"| {r['B']} | {us['loop']:.1f} | " + " | ".join(cells) + f" | {us['python']:.1f} |" + tail)


def write_json(result: dict, path: str | None) -> Path:
    """``result`` to ``path`` (default ``outputs/bench/bench-<time>.json``), atomically."""
    out = Path(path or f"outputs/bench/bench-{datetime.now():%Y%m%d-%H%M%S}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--B", type=int, nargs="+", default=[1, 16, 64, 256, 1024], help="batch sizes (eyes per env batch)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N] for ours (the NumPy loop is always CPU)")
    ap.add_argument("--threads", default="auto", help="torch intra-op threads for ours: a number, or auto (every core)")
    ap.add_argument("--agent-steps", type=int, default=12000, help="agent-steps to time per B (≥ --min-steps steps)")
    ap.add_argument("--min-steps", type=int, default=30)
    ap.add_argument("--max-steps", type=int, default=2000)
    ap.add_argument("--numpy-steps", type=int, default=1000, help="steps of the NumPy loop (0 skips it)")
    ap.add_argument(
        "--torchrl-B",
        type=int,
        nargs="*",
        default=[1],
        help="also time these B with train.fused=false (TorchRL's env.step, the loss and backward)",
    )
    ap.add_argument("--backend", default="auto", choices=("auto", "native", "torch"), help="coder.backend for ours")
    ap.add_argument(
        "--task",
        default="vergence",
        choices=("vergence", "parallax", "looming"),
        help="the training task timed (the FLOP count and the NumPy loop are vergence's)",
    )
    ap.add_argument(
        "--profile",
        action="store_true",
        help="also time the native step's parts (crop, pyramid, patches, GEMMs, picks, learning, Gram rows, "
        "agent) and the Python between them, per B",
    )
    ap.add_argument(
        "--growth",
        action="store_true",
        help="only the cost-growth table: B, atoms (288, 576), patches a scale (81, 169, 289) and image size",
    )
    ap.add_argument("--maps", action="store_true", help="only the depth maps' time (stereo and sweep)")
    ap.add_argument("--vergence-checkpoint", default=None, help="--maps: a vergence run (default: 300 steps here)")
    ap.add_argument("--parallax-checkpoint", default=None, help="--maps: a parallax run (default: 300 steps here)")
    ap.add_argument("--out", default=None, help="JSON file (default outputs/bench/bench-<time>.json)")
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("error: --device cuda but torch sees no CUDA device", file=sys.stderr)
        return 2

    cores = os.cpu_count() or 1
    if args.threads != "auto" and not args.threads.isdigit():
        print(f"error: --threads {args.threads}: give a number or auto", file=sys.stderr)
        return 2

    def threads_for(b: int) -> int:
        return cores if args.threads == "auto" else max(1, int(args.threads))

    hw = {
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": cores,
        "threads": args.threads,
        "torch": torch.__version__,
        "native_kernel": native.load() is not None,
        "native_unavailable": native.unavailable_reason(),
    }
    if args.device.startswith("cuda"):
        hw["gpu"] = torch.cuda.get_device_name(args.device)
    if args.growth or args.maps:
        result = {
            "time": datetime.now(UTC).isoformat(timespec="seconds"),
            "hardware": hw,
            "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        }
        if args.growth:
            result["growth"] = bench_growth(args, threads_for(1))
        if args.maps:
            result["maps"] = bench_maps(args, threads_for(1))
        write_json(result, args.out)
        return 0
    gemm = {"cpu": gemm_rate(cores, "cpu")}
    if args.device.startswith("cuda"):
        gemm["cuda"] = gemm_rate(cores, args.device, n=8192, reps=20)
    rows = []
    for b in args.B:
        steps = int(min(args.max_steps, max(args.min_steps, args.agent_steps // b)))
        r = bench_ours(b, steps, threads_for(b), args.device, args.backend, task=args.task, profile=args.profile)
        r["threads"] = threads_for(b)
        if "parts" in r:
            r["us_per_agent_step"] = breakdown(r)
        r["task"] = args.task
        counted = args.task == "vergence"  # the FLOP count is of vergence's step
        r["flops_per_agent_step"] = flops_per_agent_step(b)["total"] if counted else None
        r["gflops"] = r["agent_steps_per_s"] * r["flops_per_agent_step"] / 1e9 if counted else None
        rows.append(r)
        print(
            f"B={b:6d}: {r['agent_steps_per_s']:10.0f} agent-steps/s ({steps} steps, {r['wall_s']:.1f} s)", flush=True
        )
    torchrl_rows = []
    for b in args.torchrl_B:
        steps = int(min(args.max_steps, max(args.min_steps, args.agent_steps // b)))
        r = bench_ours(b, steps, threads_for(b), args.device, args.backend, fused=False, task=args.task)
        r["threads"] = threads_for(b)
        torchrl_rows.append(r)
        print(f"B={b:6d}, train.fused=false: {r['agent_steps_per_s']:10.0f} agent-steps/s", flush=True)
    ref = None
    if args.numpy_steps:
        ref = bench_numpy(args.numpy_steps)
        ref["gflops"] = ref["agent_steps_per_s"] * flops_per_agent_step(1)["total"] / 1e9
        print(f"NumPy single agent: {ref['agent_steps_per_s']:.0f} agent-steps/s", flush=True)

    floor = compute_floor_us(threads_for(1)) if args.device == "cpu" and args.numpy_steps else None
    if floor:
        print(
            f"B = 1 compute floor ({threads_for(1)} thread(s), the coder's operator alone): {floor:.0f} µs a step",
            flush=True,
        )
    peak = gemm.get("cuda", gemm["cpu"]) if args.device.startswith("cuda") else gemm["cpu"]
    result = {
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
        "task": args.task,
        "device": args.device,
        "hardware": hw,
        "gemm_gflops": gemm,
        "ours": rows,
        "ours_torchrl_step": torchrl_rows,
        "numpy": ref,
        "b1_compute_floor_us": floor,
        "b1_compute_floor_threads": threads_for(1),
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
    }
    best = max(rows, key=lambda r: r["agent_steps_per_s"])
    result["best"] = {"B": best["B"], "agent_steps_per_s": best["agent_steps_per_s"]}
    b1 = next((r for r in rows if r["B"] == 1), None)
    if ref and b1:
        result["speedup_B1_vs_numpy"] = b1["agent_steps_per_s"] / ref["agent_steps_per_s"]
    out = write_json(result, args.out)

    print(f"\n{args.device}, {cores} cores; fp32 GEMM {peak:.0f} GFLOP/s on all of them\n")
    print("| B | threads | agent-steps/s | steps/s | MFLOP/agent-step | GFLOP/s | % of GEMM rate |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        flops = "" if r["gflops"] is None else f"{r['flops_per_agent_step'] / 1e6:.1f}"
        rate = "" if r["gflops"] is None else f"{r['gflops']:.1f}"
        share = "" if r["gflops"] is None else f"{100 * r['gflops'] / peak:.1f} %"
        print(
            f"| {r['B']} | {r['threads']} | {r['agent_steps_per_s']:.0f} | {r['steps_per_s']:.1f} | "
            f"{flops} | {rate} | {share} |"
        )
    for r in torchrl_rows:
        print(
            f"| {r['B']}, `train.fused=false` | {r['threads']} | {r['agent_steps_per_s']:.0f} | "
            f"{r['steps_per_s']:.1f} | | | |"
        )
    if ref:
        print(
            f"| NumPy, 1 agent | its BLAS's | {ref['agent_steps_per_s']:.0f} | {ref['agent_steps_per_s']:.1f} | "
            f"{flops_per_agent_step(1)['total'] / 1e6:.1f} | {ref['gflops']:.1f} | "
            f"{100 * ref['gflops'] / gemm['cpu']:.1f} % |"
        )
    if "speedup_B1_vs_numpy" in result:
        print(f"\nB = 1 vs the NumPy loop: {result['speedup_B1_vs_numpy']:.2f}×")
    if floor and ref:
        print(
            f"B = 1 compute floor {floor:.0f} µs a step = at most {1e6 / floor:.0f} steps/s, "
            f"{1e6 / floor / ref['agent_steps_per_s']:.2f}× the NumPy loop"
        )
    if any("us_per_agent_step" in r for r in rows):
        print_breakdown(rows, args.task)
    print(f"best: B = {best['B']}, {best['agent_steps_per_s']:.0f} agent-steps/s; JSON: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
