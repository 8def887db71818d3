#!/usr/bin/env python
"""The thesis' rig protocol end to end on the emulator: capture, train, evaluate (section 3.4).

    python scripts/check_rig.py --out outputs/check_rig [--seed 0] [extra mp-train overrides]

Captures 40–100 cm in 10 cm steps plus 45, 65 and 85 cm (4 × 3 cm lateral steps) with the emulated XY
table and its virtual camera, trains `task=parallax_rig data=recorded` on the 40–100 cm sweeps, and
evaluates on the training depths (table 3.3) and at 45, 65, 85 cm (table 3.4); prints both tables and
writes `<out>/summary.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the checkout's package, without installing
from motionparallax.apps.reproduce import EVALUATE, RIG_DEPTHS  # noqa: E402  (the protocol, shared with reproduce.py)


def run(cmd: list[str], log: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT, env=env)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/check_rig"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    ds, run_dir, ev = args.out / "dataset", args.out / f"seed_{args.seed}", args.out / f"eval_{args.seed}"
    t0 = time.perf_counter()
    run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.capture",
            f"out={ds}",
            "emulate=true",
            "interactive=false",
            "depths=[" + ",".join(f"{d:g}" for d in RIG_DEPTHS) + "]",
        ],
        args.out / "capture.log",
    )
    t1 = time.perf_counter()
    run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "task=parallax_rig",
            "data=recorded",
            f"data.path={ds}",
            f"seed={args.seed}",
            "train.progress=false",
            f"hydra.run.dir={run_dir}",
            *args.overrides,
        ],
        args.out / f"train_{args.seed}.log",
    )
    t2 = time.perf_counter()
    run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            *EVALUATE["rig"],
            f"checkpoint={run_dir}",
            f"hydra.run.dir={ev}",
        ],
        args.out / f"eval_{args.seed}.log",
    )
    m = json.loads((ev / "metrics.json").read_text())
    for name, rows in (
        ("training depths (table 3.3)", m["depth_table"]),
        ("other depths (table 3.4)", m["depth_table_random"]),
    ):
        print(name)
        for r in rows:
            print(f"  {r['depth_m']:.2f} m -> {r['estimate_m']:.3f} m  ({100 * r['error_m']:+.1f} cm)")
    print(
        f"fixation AME {m['fixation_ame_px']:.2f} px; depth MAE {100 * m['depth_mae_m']:.2f} cm (training depths), "
        f"{100 * m['depth_random_mae_m']:.2f} cm (45/65/85 cm)"
    )
    summary = {
        "seed": args.seed,
        "capture_s": t1 - t0,
        "train_s": t2 - t1,
        "overrides": args.overrides,
        **{
            k: m[k]
            for k in (
                "fixation_ame_px",
                "depth_mae_m",
                "depth_random_mae_m",
                "depth_max_abs_m",
                "depth_table",
                "depth_table_random",
            )
        },
    }
    tmp = args.out / ".summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, args.out / "summary.json")


if __name__ == "__main__":
    main()
