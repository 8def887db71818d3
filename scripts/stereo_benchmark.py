#!/usr/bin/env python
"""The vergence disparity map against OpenCV's StereoSGBM and StereoBM on scikit-image's motorcycle pair.

    python scripts/stereo_benchmark.py CHECKPOINT [--step 8] [--range 0 64] [--out outputs/stereo_benchmark]

Runs the three on the same pair in one call and prints Middlebury's measures over the pixels with ground
truth (coverage, bad-1.0, bad-2.0, average error) and the time per map; writes the maps side by side as
``<out>/maps.png`` and every number as ``<out>/benchmark.json``.  The motorcycle's ground truth uses
``d = x_left − x_right`` (positive), the map's convention; OpenCV's maps are in 1/16 px, negative = none.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from skimage import data as skdata

from motionparallax.apps.depthmap import stereo_metrics
from motionparallax.depth.confidence import sparsification
from motionparallax.depth.disparity import VergenceAgent


def synthetic_pair(image: np.ndarray, seed: int = 0, n_rects: int = 8, d_range=(4, 56)):
    """A rectified pair with known disparity from one photograph (grey or RGB): a piecewise-constant disparity
    field (a background plane and ``n_rects`` fronto-parallel rectangles, nearer = larger ``d``, drawn in
    order of depth) and the right image ``R(x − d) = L(x)``, nearest surface winning, holes filled from the
    left.  Returns ``(left, right, gt)`` with ``gt = NaN`` on pixels the right eye does not see."""
    rng = np.random.default_rng(seed)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    d = np.full((h, w), float(rng.uniform(*d_range)) * 0.3, np.float32)
    for dv in np.sort(rng.uniform(*d_range, n_rects)):
        rh, rw = int(rng.uniform(0.15, 0.4) * h), int(rng.uniform(0.1, 0.3) * w)
        y0, x0 = int(rng.uniform(0, h - rh)), int(rng.uniform(0, w - rw))
        d[y0 : y0 + rh, x0 : x0 + rw] = np.round(dv)
    right = np.zeros_like(grey)
    zbuf = np.full((h, w), -1.0, np.float32)
    seen = np.zeros((h, w), bool)
    xs = np.arange(w)
    for y in range(h):
        xr = xs - np.round(d[y]).astype(int)
        for x in np.argsort(d[y], kind="stable"):  # far first: nearer surfaces overwrite
            if 0 <= xr[x] < w and d[y, x] >= zbuf[y, xr[x]]:
                right[y, xr[x]], zbuf[y, xr[x]] = grey[y, x], d[y, x]
        filled = zbuf[y] >= 0
        idx = np.maximum.accumulate(np.where(filled, xs, 0))
        right[y] = right[y][idx]
        # a left pixel is seen when it won its right pixel
        ok = (xr >= 0) & (xr < w)
        seen[y, ok] = np.abs(zbuf[y, xr[ok]] - d[y, ok]) < 0.5
    gt = np.where(seen, np.round(d), np.nan).astype(np.float32)
    return grey, right, gt


def calibrate(agent, step: int, rng_range, target_bad2: float = 0.05, target_avg: float = 0.5, seeds=(0, 1)) -> dict:
    """The lowest uniqueness threshold whose bad-2.0 on synthetic pairs (:func:`synthetic_pair` of scikit-image's
    ``astronaut`` and ``coffee``, never the benchmark pair) is at most ``target_bad2`` and whose average error is at
    most ``target_avg`` px (the issue's targets; threshold 0 keeps every estimate, the left-right failures too)."""
    pairs = [synthetic_pair(img, s) for s in seeds for img in (skdata.astronaut(), skdata.coffee())]
    maps = [
        (agent.disparity_map(lft, rgt, step=step, disparity_range=rng_range, threshold=0.0), gt)
        for lft, rgt, gt in pairs
    ]
    rows = []
    for th in (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3):
        ms = []
        for m, gt in maps:
            d = m.disparity.copy()
            d[~(m.confidence >= th)] = np.nan
            ms.append(stereo_metrics(d, gt))
        rows.append(
            {
                "threshold": th,
                "coverage": float(np.mean([x["coverage"] for x in ms])),
                "bad_2": float(np.mean([x["bad_2"] for x in ms])),
                "avg_error_px": float(np.mean([x["avg_error_px"] for x in ms])),
            }
        )
        print(
            f"calibration threshold {th:<5} "
            + " ".join(f"{k} {rows[-1][k]:.3f}" for k in ("coverage", "bad_2", "avg_error_px"))
        )
    good = [r for r in rows if r["bad_2"] <= target_bad2 and r["avg_error_px"] <= target_avg]
    return {"rows": rows, "threshold": (good[0] if good else rows[-1])["threshold"]}


def opencv_maps(left: np.ndarray, right: np.ndarray, num_disp: int) -> dict:
    lg, rg = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    out = {}
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        disp12MaxDiff=1,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    bm = cv2.StereoBM_create(numDisparities=num_disp, blockSize=15)
    for name, matcher in (("StereoSGBM", sgbm), ("StereoBM", bm)):
        t0 = time.perf_counter()
        d = matcher.compute(lg, rg).astype(np.float32) / 16.0
        dt = time.perf_counter() - t0
        d[d < 0] = np.nan
        out[name] = (d, dt)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--step", type=int, default=8)
    ap.add_argument("--range", type=float, nargs=2, default=[0.0, 64.0])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--threshold", type=float, default=None)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--method", default="patch", choices=["patch", "vergence"])
    ap.add_argument("--calibrate", action="store_true", help="choose the threshold on synthetic pairs first")
    ap.add_argument("--out", type=Path, default=Path("outputs/stereo_benchmark"))
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    left, right, gt = skdata.stereo_motorcycle()
    gt = gt.astype(np.float32).copy()
    gt[~np.isfinite(gt)] = np.nan
    agent = VergenceAgent.from_checkpoint(args.checkpoint)
    calibration = None
    if args.calibrate:
        calibration = calibrate(agent, args.step, tuple(args.range))
        args.threshold = calibration["threshold"]
        print(f"threshold {args.threshold} (synthetic pairs)")
    m = agent.disparity_map(
        left,
        right,
        step=args.step,
        disparity_range=tuple(args.range),
        steps=args.steps,
        threshold=args.threshold,
        method=args.method,
    )
    ours = f"ours ({args.method})"
    maps = {ours: (m.disparity, m.seconds)}
    # the same map with every estimate kept, for the coverage the confidence trades away
    allc = m.grid_disparity  # reuse the grid: no second run
    from motionparallax.depth.disparity import _dense

    spacing = int(m.info.get("lattice", args.step))  # the patch method's cells lie every step / 2 px
    keep_all, _ = _dense(
        allc, m.grid_confidence, m.grid_x, m.grid_y, gt.shape, spacing, -np.inf, extend=args.method == "patch"
    )
    maps[f"{ours}, no rejection"] = (keep_all, m.seconds)
    maps.update(opencv_maps(left, right, int(np.ceil(args.range[1] / 16.0)) * 16))
    rows = {}
    print(f"{'method':<28} {'coverage':>9} {'bad-1.0':>8} {'bad-2.0':>8} {'avg px':>7} {'time s':>7}")
    for name, (d, dt) in maps.items():
        r = {**stereo_metrics(d, gt), "seconds": dt}
        rows[name] = r
        print(
            f"{name:<28} {r['coverage']:>9.3f} {r['bad_1']:>8.3f} {r['bad_2']:>8.3f} {r['avg_error_px']:>7.2f} "
            f"{dt:>7.2f}"
        )
    gg = gt[np.floor(m.grid_y).astype(int)][:, np.floor(m.grid_x).astype(int)]
    curve = sparsification(np.abs(m.grid_disparity - gg), m.grid_confidence)
    print(
        f"{ours}, error of the most confident x % of grid points:",
        " ".join(f"{int(100 * c['fraction'])}%:{c['mean_abs_error_px']:.2f}" for c in curve),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 3.6))
    axes = fig.subplots(1, 4)
    import matplotlib

    cm = matplotlib.colormaps["viridis"].with_extremes(bad="0.6")
    for ax, (name, d) in zip(
        axes,
        [
            ("ground truth", gt),
            (ours, m.disparity),
            ("StereoSGBM", maps["StereoSGBM"][0]),
            ("StereoBM", maps["StereoBM"][0]),
        ],
    ):
        im = ax.imshow(np.ma.masked_invalid(d), cmap=cm, vmin=args.range[0], vmax=args.range[1])
        ax.set_title(name)
        ax.set_axis_off()
    fig.colorbar(im, ax=axes, label="disparity (px); grey: none", fraction=0.02)
    fig.savefig(args.out / "maps.png", dpi=100)
    (args.out / "benchmark.json").write_text(
        json.dumps(
            {
                "checkpoint": args.checkpoint,
                "step": args.step,
                "range": args.range,
                "threshold": m.threshold,
                "method": args.method,
                "calibration": calibration,
                "methods": rows,
                "sparsification": curve,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}/maps.png and benchmark.json")


if __name__ == "__main__":
    main()
