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
    ap.add_argument("--out", type=Path, default=Path("outputs/stereo_benchmark"))
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    left, right, gt = skdata.stereo_motorcycle()
    gt = gt.astype(np.float32).copy()
    gt[~np.isfinite(gt)] = np.nan
    agent = VergenceAgent.from_checkpoint(args.checkpoint)
    m = agent.disparity_map(
        left, right, step=args.step, disparity_range=tuple(args.range), steps=args.steps, threshold=args.threshold
    )
    maps = {"vergence": (m.disparity, m.seconds)}
    # the same map with every estimate kept, for the coverage the confidence trades away
    allc = m.grid_disparity  # reuse the grid: no second run
    from motionparallax.depth.disparity import _dense

    keep_all, _ = _dense(allc, m.grid_confidence, m.grid_x, m.grid_y, gt.shape, args.step, -np.inf)
    maps["vergence, no rejection"] = (keep_all, m.seconds)
    maps.update(opencv_maps(left, right, int(np.ceil(args.range[1] / 16.0)) * 16))
    rows = {}
    print(f"{'method':<24} {'coverage':>9} {'bad-1.0':>8} {'bad-2.0':>8} {'avg px':>7} {'time s':>7}")
    for name, (d, dt) in maps.items():
        r = {**stereo_metrics(d, gt), "seconds": dt}
        rows[name] = r
        print(
            f"{name:<24} {r['coverage']:>9.3f} {r['bad_1']:>8.3f} {r['bad_2']:>8.3f} {r['avg_error_px']:>7.2f} "
            f"{dt:>7.2f}"
        )
    gg = gt[m.grid_y][:, m.grid_x]
    curve = sparsification(np.abs(m.grid_disparity - gg), m.grid_confidence)
    print(
        "vergence, error of the most confident x % of grid points:",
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
            ("vergence (ours)", m.disparity),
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
                "methods": rows,
                "sparsification": curve,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}/maps.png and benchmark.json")


if __name__ == "__main__":
    main()
