"""Depth-map app: ``mp-depthmap checkpoint=PATH left=L right=R out=DIR [gt=FILE]`` (vergence) or
``mp-depthmap checkpoint=PATH frames=GLOB out=DIR [gt=FILE]`` (parallax: a lateral sweep of frames).

The sweep mode runs :meth:`motionparallax.depth.estimator.DepthEstimator.depth_map` and writes ``depth.npy``,
``confidence.npy``, ``depth.png``, ``confidence.png`` and ``summary.json``; with ``gt`` (a ``.npy`` of depths in
metres in the first frame's pixels, NaN or ≤ 0 = unknown) it scores the map (:func:`depth_metrics`).  Below the
map's ``threshold`` a confidence may be an upper bound (``SweepDepthMap.point_bounded``; ``bounded.npy``, ``H × W``
bool, and ``summary.json``'s ``bounded_points``): for another cut, run it again with that ``threshold``.
The stereo mode:

Runs :meth:`motionparallax.depth.disparity.VergenceAgent.disparity_map` on a rectified pair and writes
``disparity.npy``, ``confidence.npy`` (``H × W`` float32, NaN where there is no estimate or it was rejected),
``disparity.png`` and ``confidence.png`` (a colour bar; NaN in grey) and ``summary.json``; with ``gt`` it also
scores the map (:func:`stereo_metrics`: Middlebury's coverage, bad-1.0, bad-2.0, average error).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from motionparallax.runtime.checkpoint import CheckpointError, atomic_write_bytes, resolve_checkpoint_path
from motionparallax.runtime.cli import CONF_DIR, run_app
from motionparallax.runtime.schema import ConfigError, check_overrides
from motionparallax.sources.images import ImageError, read_image


def read_pfm(path: Path) -> np.ndarray:
    """A PFM file (Middlebury's disparity format: rows bottom to top, inf = unknown) → ``(H, W)`` float32."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ImageError(f"{path}: not a PFM file (header {kind[:8]!r})")
        try:
            w, h = (int(x) for x in f.readline().split())
            scale = float(f.readline())
        except ValueError as e:
            raise ImageError(f"{path}: a broken PFM header") from e
        ch = 3 if kind == b"PF" else 1
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    if data.size != w * h * ch:
        raise ImageError(f"{path}: PFM of {w}×{h}×{ch} holds {data.size} values")
    a = data.reshape(h, w, ch)[..., 0] if ch == 3 else data.reshape(h, w)
    return np.ascontiguousarray(a[::-1], dtype=np.float32)


def read_disparity(path) -> np.ndarray:
    """Ground truth: ``.npy``, ``.pfm`` or a PNG (16-bit: value / 256, 8-bit: the value; 0 = unknown) → float32
    with NaN where unknown (inf and ≤ 0 too)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"gt={path}: no such file")
    if path.suffix.lower() == ".npy":
        try:
            a = np.load(path, allow_pickle=False).astype(np.float32)
        except ValueError as e:
            raise ImageError(f"gt={path}: not a numeric .npy array ({e})") from e
    elif path.suffix.lower() == ".pfm":
        a = read_pfm(path)
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise ImageError(f"gt={path}: cannot be read as a one-channel disparity image")
        a = img.astype(np.float32) / (256.0 if img.dtype == np.uint16 else 1.0)
        a[img == 0] = np.nan
    if a.ndim != 2:
        raise ImageError(f"gt={path}: a disparity map must be 2-D, got shape {a.shape}")
    a = a.copy()
    a[~np.isfinite(a)] = np.nan
    return a


def stereo_metrics(disparity: np.ndarray, gt: np.ndarray) -> dict:
    """Middlebury's measures over the pixels with ground truth: ``coverage`` (the fraction with an estimate), and
    over those covered ``bad_1`` and ``bad_2`` (the fraction off by more than 1 / 2 px) and ``avg_error_px``."""
    if disparity.shape != gt.shape:
        raise ImageError(f"gt is {gt.shape[1]}×{gt.shape[0]} px, the map {disparity.shape[1]}×{disparity.shape[0]}")
    known = np.isfinite(gt)
    have = known & np.isfinite(disparity)
    e = np.abs(disparity[have] - gt[have])
    n = int(known.sum())
    return {
        "gt_pixels": n,
        "coverage": float(have.sum() / max(n, 1)),
        "bad_1": float((e > 1.0).mean()) if e.size else float("nan"),
        "bad_2": float((e > 2.0).mean()) if e.size else float("nan"),
        "avg_error_px": float(e.mean()) if e.size else float("nan"),
    }


def plot_map(a: np.ndarray, path: Path, title: str, label: str, cmap: str = "viridis") -> None:
    """An ``(H, W)`` map as a PNG with a colour bar; NaN pixels in grey."""
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    cm = matplotlib.colormaps[cmap].with_extremes(bad="0.6")
    h, w = a.shape
    fig = Figure(figsize=(6.5, 6.5 * h / w + 0.8))
    ax = fig.subplots()
    finite = a[np.isfinite(a)]
    vmin, vmax = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    im = ax.imshow(np.ma.masked_invalid(a), cmap=cm, vmin=vmin, vmax=max(vmax, vmin + 1e-6), interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label, fraction=0.046, pad=0.04)
    ax.legend(handles=[Patch(color="0.6", label="NaN: no estimate")], loc="lower right", fontsize=7)
    ax.set_title(title)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _save_npy(path: Path, a: np.ndarray) -> None:
    atomic_write_bytes(path, lambda f: np.save(f, a, allow_pickle=False))


def depth_metrics(depth_m: np.ndarray, gt: np.ndarray) -> dict:
    """Over the pixels with a ground-truth depth: ``coverage``, and over those covered the ``mae_m`` and the
    fraction of gross errors (``gross_10cm``: off by more than 10 cm)."""
    if depth_m.shape != gt.shape:
        raise ImageError(f"gt is {gt.shape[1]}×{gt.shape[0]} px, the map {depth_m.shape[1]}×{depth_m.shape[0]}")
    known = np.isfinite(gt) & (gt > 0)
    have = known & np.isfinite(depth_m)
    e = np.abs(depth_m[have] - gt[have])
    n = int(known.sum())
    return {
        "gt_pixels": n,
        "coverage": float(have.sum() / max(n, 1)),
        "mae_m": float(e.mean()) if e.size else float("nan"),
        "gross_10cm": float((e > 0.10).mean()) if e.size else float("nan"),
    }


def run_sweep_depthmap(cfg: DictConfig) -> dict:
    """The parallax mode: ``frames`` (a glob of the sweep's K frames, in sweep order by name) → a depth map."""
    import glob
    import time

    import torch

    from motionparallax.depth.estimator import DepthEstimator

    if cfg.left or cfg.right:
        raise ConfigError("give either frames=GLOB (a parallax sweep) or left=L right=R (a stereo pair), not both")
    files = sorted(glob.glob(str(cfg.frames)))
    if not files:
        raise ImageError(f"frames={cfg.frames}: no file matches; quote the glob, e.g. frames='sweep/*.png'")
    step = 16 if cfg.step is None else int(cfg.step)
    if step < 1:
        raise ConfigError(f"step={cfg.step}: the grid step must be ≥ 1 px")
    gt = None
    if cfg.gt:
        gp = Path(str(cfg.gt))
        if gp.suffix.lower() != ".npy" or not gp.is_file():
            raise ImageError(f"gt={cfg.gt}: give a .npy of depths in metres (the first frame's pixels)")
        gt = np.load(gp, allow_pickle=False).astype(np.float32)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    frames = [read_image(f) for f in files]
    est = DepthEstimator.from_checkpoint(cfg.checkpoint, device=cfg.device)
    t0 = time.perf_counter()
    m = est.depth_map(frames, step=step, threshold=None if cfg.threshold is None else float(cfg.threshold))
    seconds = time.perf_counter() - t0
    out = Path(str(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    _save_npy(out / "depth.npy", m.depth_m)
    _save_npy(out / "confidence.npy", m.confidence)
    _save_npy(out / "bounded.npy", m.bounded)
    plot_map(m.depth_m, out / "depth.png", "depth (m)", "m", "viridis_r")
    plot_map(m.confidence, out / "confidence.png", "confidence", "confidence", "magma")
    summary = {
        "checkpoint": str(resolve_checkpoint_path(cfg.checkpoint)),  # the file read
        "frames": files,
        "size": [int(m.depth_m.shape[1]), int(m.depth_m.shape[0])],
        "step": m.step,
        "points": int(len(m.points)),
        "threshold": m.threshold,
        "bounded_points": int(m.point_bounded.sum()),
        "seconds": seconds,
        "coverage": m.coverage,
    }
    if gt is not None:
        summary["gt"] = str(cfg.gt)
        summary["metrics"] = depth_metrics(m.depth_m, gt)
    atomic_write_bytes(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return summary


def run_depthmap(cfg: DictConfig) -> dict:
    if cfg.get("frames"):
        return run_sweep_depthmap(cfg)
    if not (cfg.left and cfg.right):
        raise ConfigError("give left=L right=R (a stereo pair) or frames=GLOB (a parallax sweep)")
    return run_stereo_depthmap(cfg)


def run_stereo_depthmap(cfg: DictConfig) -> dict:
    import torch

    from motionparallax.depth.disparity import VergenceAgent

    rng = list(cfg.disparity_range) if cfg.disparity_range is not None else []
    if len(rng) != 2:
        raise ConfigError(f"disparity_range={cfg.disparity_range}: give [min, max] in px, e.g. [0,64]")
    step = 8 if cfg.step is None else int(cfg.step)
    if step < 1:
        raise ConfigError(f"step={cfg.step}: the grid step must be ≥ 1 px")
    if int(cfg.steps) < 1 or int(cfg.batch) < 1:
        raise ConfigError(f"steps={cfg.steps}, batch={cfg.batch}: both must be ≥ 1")
    for key in ("left", "right"):
        if not Path(str(cfg[key])).is_file():
            raise ImageError(f"{key}={cfg[key]}: no such file")
    gt = read_disparity(cfg.gt) if cfg.gt else None  # bad ground truth: fail before the work
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    left, right = read_image(cfg.left), read_image(cfg.right)
    try:
        agent = VergenceAgent.from_checkpoint(cfg.checkpoint, device=cfg.device)
    except ValueError as e:  # a checkpoint of another task
        raise CheckpointError(str(e)) from e
    if left.shape != right.shape:
        raise ImageError(
            f"left image is {left.shape[1]}×{left.shape[0]} px, right is {right.shape[1]}×{right.shape[0]}: "
            "give a pair of the same size"
        )
    if cfg.method not in ("patch", "vergence"):
        raise ConfigError(f"method={cfg.method}: give patch or vergence")
    if cfg.method == "vergence":  # a range or grid that does not fit: now (the patch method checks at once)
        agent.grid(left.shape, step, (float(rng[0]), float(rng[1])))
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="eye", desc="fixating", file=sys.stderr)

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)

    try:
        m = agent.disparity_map(
            left,
            right,
            step=step,
            disparity_range=(float(rng[0]), float(rng[1])),
            steps=int(cfg.steps),
            threshold=None if cfg.threshold is None else float(cfg.threshold),
            batch=int(cfg.batch),
            progress=progress if bar is not None else None,
            method=str(cfg.method),
        )
    finally:
        if bar is not None:
            bar.close()
    out = Path(str(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    _save_npy(out / "disparity.npy", m.disparity)
    _save_npy(out / "confidence.npy", m.confidence)
    plot_map(m.disparity, out / "disparity.png", "disparity (px, x_left − x_right)", "px")
    plot_map(m.confidence, out / "confidence.png", "confidence", "confidence", "magma")
    summary = {
        "checkpoint": str(resolve_checkpoint_path(cfg.checkpoint)),  # the file read
        "left": str(cfg.left),
        "right": str(cfg.right),
        "size": [int(m.disparity.shape[1]), int(m.disparity.shape[0])],
        **m.info,
        "threshold": m.threshold,
        "seconds": m.seconds,
        "estimated_fraction": float(np.isfinite(m.disparity).mean()),
    }
    if gt is not None:
        summary["gt"] = str(cfg.gt)
        summary["metrics"] = stereo_metrics(m.disparity, gt)
    atomic_write_bytes(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return summary


@hydra.main(config_path=CONF_DIR, config_name="depthmap", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_app(check_overrides, list(HydraConfig.get().overrides.task), "depthmap", "mp-depthmap")
    s = run_app(run_depthmap, cfg)
    print(f"{s['points']} points in {s['seconds']:.1f} s; wrote {cfg.out}")
    if "metrics" in s:
        print(json.dumps(s["metrics"], indent=2))


if __name__ == "__main__":
    from motionparallax.apps.launch import run

    run("depthmap", main)
