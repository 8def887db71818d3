"""The coding cost around fixation: where is a vergence run's reconstruction error lowest?

    python scripts/fixation_cost.py RUN [RUN ...] --images DIR [--phase run|on|off|both] [--trials 420] [--json OUT]

For each run (a ``task=vergence`` run directory or checkpoint) and each rendering of the views, the mean
reconstruction error (eq. 2.3, summed over the scales: the agent's cost, −reward) of ``--trials`` stimuli of the
photographs in DIR with the eyes held at retinal disparity δ (the eye's error, px) for δ in ``--offsets``.  The
policy does not act; no depth is read.  An agent learns to fixate where this cost is lowest, so its minimum
should lie at δ = 0.

``--phase``: how the two windows are cropped. ``off``: the left window at whole pixels and only the right one
interpolated (the default before ``task.subpixel_phase``); ``on``: both moved by one random sub-pixel phase a
stimulus; ``run``: as the run was trained; ``both``: each in turn.  Without the phase the right window's
interpolation blur depends on δ, and a blurred window codes more cheaply (docs/vergence.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch
from omegaconf import open_dict

OFFSETS = (-2.0, -1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0)


@torch.no_grad()
def cost_curve(path: str, images: str, phase: str, trials: int, offsets, seed: int) -> dict:
    """The run's mean coding cost at each retinal disparity in ``offsets`` (``phase``: on, off or run)."""
    from motionparallax.runtime.checkpoint import load_checkpoint
    from motionparallax.runtime.factory import build_vergence_env, load_trained

    ck = load_checkpoint(path, map_location="cpu")
    cfg, retina, coder, _ = load_trained(ck, "cpu", {"images": images})
    if cfg.task.name != "vergence":
        raise ValueError(f"{path}: a {cfg.task.name!r} run; this script reads vergence runs (task=vergence)")
    reach = float(cfg.data.max_vergence)
    if any(abs(d) > reach for d in offsets):
        raise ValueError(f"--offsets beyond the eye's reach: this run's vergence stays within ±{reach:g} px")
    trained = bool(cfg.task.get("subpixel_phase", False))
    used = trained if phase == "run" else phase == "on"
    with open_dict(cfg):
        cfg.task.subpixel_phase = used
    env = build_vergence_env(cfg, retina, coder, batch=trials, seed=seed, learn_coder=False)
    env.override_disparity = torch.zeros(trials)  # drawn as no disparity, so the phases are the seed's
    env.reset()  # the stimuli (and phases) of the seed, the eyes at vergence 0
    rows = []
    for delta in offsets:  # the stimuli's disparity set to δ: the eyes δ off fixation
        cost = env.set_disparity(delta)["reconstruction_error"].sum(-1)
        rows.append({"offset_px": float(delta), "mean": cost.mean().item(), "median": cost.median().item()})
    best = min(rows, key=lambda r: r["mean"])
    return {
        "run": str(ck.path),
        "trained_steps": ck["step"],
        "trained_with_phase": trained,
        "phase": used,
        "images": images,
        "trials": trials,
        "rows": rows,
        "lowest_at_px": best["offset_px"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="task=vergence run directories or checkpoints")
    ap.add_argument("--images", required=True, help="a folder of photographs (make_photo_testset.py)")
    ap.add_argument("--phase", default="both", choices=("run", "on", "off", "both"))
    ap.add_argument("--trials", type=int, default=420)
    ap.add_argument("--offsets", type=float, nargs="+", default=list(OFFSETS), help="retinal disparities, px")
    ap.add_argument("--seed", type=int, default=0, help="the stimuli's seed")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="write the curves here")
    args = ap.parse_args(argv)
    if not Path(args.images).is_dir():
        print(
            f"error: --images {args.images}: no such folder (make one with scripts/make_photo_testset.py)",
            file=sys.stderr,
        )
        return 2
    if args.trials < 1:
        print(f"error: --trials {args.trials}: give at least 1", file=sys.stderr)
        return 2
    if not all(math.isfinite(d) for d in args.offsets):
        print(f"error: --offsets {args.offsets}: give finite retinal disparities in px", file=sys.stderr)
        return 2
    if args.json and not Path(args.json).resolve().parent.is_dir():
        print(f"error: --json {args.json}: its folder does not exist", file=sys.stderr)
        return 2
    torch.set_num_threads(max(1, args.threads))
    phases = ("off", "on") if args.phase == "both" else (args.phase,)
    from motionparallax.runtime.checkpoint import CheckpointError

    curves = []
    for run in args.runs:
        for phase in phases:
            try:
                c = cost_curve(run, args.images, phase, args.trials, args.offsets, args.seed)
            except (CheckpointError, ValueError) as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            curves.append(c)
    print(
        "| run | trained with phase | views cropped with phase | " + " | ".join(f"{d:+g}" for d in args.offsets) + " |"
    )
    print("|---" * (3 + len(args.offsets)) + "|")
    for c in curves:
        low = min(r["mean"] for r in c["rows"])
        cells = [f"**{r['mean']:.4f}**" if r["mean"] == low else f"{r['mean']:.4f}" for r in c["rows"]]
        print(f"| {c['run']} | {c['trained_with_phase']} | {c['phase']} | " + " | ".join(cells) + " |")
    if args.json:
        from motionparallax.runtime.checkpoint import atomic_write_bytes

        atomic_write_bytes(args.json, lambda f: f.write(json.dumps(curves, indent=2).encode()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
