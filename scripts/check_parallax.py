#!/usr/bin/env python
"""Train the parallax agent for several seeds and evaluate each on photographs it never saw.

    python scripts/check_parallax.py --seeds 0 1 2 --out outputs/check_parallax [task=parallax_thesis ...]

Runs `mp-train task=parallax` (or the task given among the overrides) once per seed, as many at once as
``--jobs``, one torch thread each, then `python -m motionparallax.apps.evaluate` on the scikit-image
photographs (written by `make_photo_testset.py`) and on a fresh built-in set (``data.builtin_seed=1``:
procedural images of the training kind that training never saw), and prints a table of wall time,
fixation AME and depth errors; everything also goes to `<out>/summary.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
KEYS = ("fixation_ame_px", "depth_mae_m", "depth_random_mae_m", "depth_max_abs_m")


def run(cmd: list[str], log: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT, env=env)


def one_seed(seed: int, out: Path, photos: Path, extra: list[str]) -> dict:
    run_dir = out / f"seed_{seed}"
    task = [] if any(o.startswith("task=") for o in extra) else ["task=parallax"]
    t0 = time.perf_counter()
    run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            *task,
            f"seed={seed}",
            "train.progress=false",
            f"hydra.run.dir={run_dir}",
            *extra,
        ],
        out / f"train_{seed}.log",
    )
    wall = time.perf_counter() - t0
    summary = json.loads((run_dir / "train_summary.json").read_text())
    res = {
        "seed": seed,
        "wall_s": wall,
        "steps": summary["steps"],
        "agent_steps_per_s": summary["agent_steps_per_s"],
        "calibration_s": summary["calibration_s"],
    }
    for name, over in (("photos", [f"data.images={photos}"]), ("fresh", ["data.builtin_seed=1"])):
        ev = run_dir / f"eval_{name}"
        run(
            [
                sys.executable,
                "-m",
                "motionparallax.apps.evaluate",
                f"checkpoint={run_dir}",
                f"hydra.run.dir={ev}",
                *over,
            ],
            out / f"eval_{name}_{seed}.log",
        )
        m = json.loads((ev / "metrics.json").read_text())
        res[name] = {k: m[k] for k in KEYS}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("outputs/check_parallax"))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("overrides", nargs="*", help="extra mp-train overrides, e.g. task=parallax_thesis")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    photos = args.out / "photos"
    subprocess.run([sys.executable, str(HERE / "make_photo_testset.py"), str(photos)], check=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(lambda s: one_seed(s, args.out, photos, args.overrides), args.seeds))
    print(
        f"{'seed':>4} {'wall s':>7} | {'photos: AME px':>14} {'MAE cm':>7} {'rand cm':>8} {'max cm':>7} | "
        f"{'fresh: AME px':>13} {'MAE cm':>7} {'rand cm':>8} {'max cm':>7}"
    )
    for r in rows:
        p, b = r["photos"], r["fresh"]
        print(
            f"{r['seed']:>4} {r['wall_s']:>7.0f} | {p['fixation_ame_px']:>14.2f} {100 * p['depth_mae_m']:>7.1f} "
            f"{100 * p['depth_random_mae_m']:>8.1f} {100 * p['depth_max_abs_m']:>7.1f} | "
            f"{b['fixation_ame_px']:>13.2f} {100 * b['depth_mae_m']:>7.1f} {100 * b['depth_random_mae_m']:>8.1f} "
            f"{100 * b['depth_max_abs_m']:>7.1f}"
        )
    tmp = args.out / ".summary.json.tmp"
    tmp.write_text(json.dumps({"overrides": args.overrides, "runs": rows}, indent=2))
    os.replace(tmp, args.out / "summary.json")


if __name__ == "__main__":
    main()
