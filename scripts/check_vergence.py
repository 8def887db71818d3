#!/usr/bin/env python
"""Train the vergence agent for several seeds and evaluate each on photographs it never saw.

    python scripts/check_vergence.py --seeds 0 1 2 --out outputs/check [-- extra mp-train overrides]

Runs `mp-train` once per seed (as many at once as there are CPU cores, one torch thread each), then
`python -m motionparallax.apps.evaluate` on the scikit-image photographs (written by
`make_photo_testset.py`) and on the built-in set, and prints a table of wall time, agent-steps/s and
AME; everything also goes to `<out>/summary.json`.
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


def run(cmd: list[str], log: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT, env=env)


def one_seed(seed: int, out: Path, photos: Path, trials: int, extra: list[str]) -> dict:
    run_dir = out / f"seed_{seed}"
    t0 = time.perf_counter()
    run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            f"seed={seed}",
            "train.progress=false",
            f"hydra.run.dir={run_dir}",
            *extra,
        ],
        out / f"train_{seed}.log",
    )
    wall = time.perf_counter() - t0
    res = {"seed": seed, "wall_s": wall, **json.loads((run_dir / "train_summary.json").read_text())}
    for name, over in (("photos", [f"data.images={photos}"]), ("builtin", [])):
        ev = run_dir / f"eval_{name}"
        run(
            [
                sys.executable,
                "-m",
                "motionparallax.apps.evaluate",
                f"checkpoint={run_dir}",
                f"trials={trials}",
                f"hydra.run.dir={ev}",
                *over,
            ],
            out / f"eval_{name}_{seed}.log",
        )
        res[f"ame_{name}_px"] = json.loads((ev / "metrics.json").read_text())["ame_px"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("outputs/check_vergence"))
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("overrides", nargs="*", help="extra mp-train overrides, e.g. train.steps=40000")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    photos = args.out / "photos"
    subprocess.run([sys.executable, str(HERE / "make_photo_testset.py"), str(photos)], check=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(lambda s: one_seed(s, args.out, photos, args.trials, args.overrides), args.seeds))
    print(f"{'seed':>4} {'wall s':>7} {'steps/s':>8} {'AME photos':>11} {'AME built-in':>13}")
    for r in rows:
        print(
            f"{r['seed']:>4} {r['wall_s']:>7.0f} {r['agent_steps_per_s']:>8.0f} {r['ame_photos_px']:>11.2f} "
            f"{r['ame_builtin_px']:>13.2f}"
        )
    mean = sum(r["ame_photos_px"] for r in rows) / len(rows)
    print(f"mean AME on unseen photographs: {mean:.2f} px")
    tmp = args.out / ".summary.json.tmp"
    tmp.write_text(json.dumps({"overrides": args.overrides, "runs": rows, "mean_ame_photos_px": mean}, indent=2))
    os.replace(tmp, args.out / "summary.json")


if __name__ == "__main__":
    main()
