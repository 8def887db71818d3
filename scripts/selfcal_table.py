"""The self-calibration table: for each change and seed, every cue's fixation error and depth MAE before the change,
right after it (the stale heads), and after the run (recalibrated, and the stale heads beside), with — where given —
a run trained on the new body from the start, evaluated on the same scenes.

    python scripts/selfcal_table.py RUN [RUN ...] [--from-start CHANGE:SEED=INTEGRATED_RUN ...] [--json OUT]

RUN: ``mp-train train.resume=<integrated run> perturb=...`` directories (docs/selfcal.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _row(summary: dict) -> dict:
    b, a, f = summary["before"], summary["after_change"], summary["final"]
    cues = list(b["fixation_px"])
    out = {"change": summary["body_change"]["after"], "seed": summary["seed"], "steps": summary["steps_after_change"]}
    for c in cues:
        out[c] = {
            "fixation_px": [b["fixation_px"][c], a["fixation_px"][c], f["fixation_px"][c]],
            "mae_cm": [
                100 * b["depth_mae_m"][c],
                100 * a["depth_mae_m"][c],
                100 * f["depth_mae_m"][c],
                100 * f["depth_mae_m"][f"{c}_stale"],
            ],  # fmt: skip
        }
    if "accepted" in b and "accepted" in f:  # runs since session 23: the looks each cue does not reject
        for c in cues:
            out[c]["accepted"] = {
                "fraction": [b["accepted"][c]["fraction"], f["accepted"][c]["fraction"]],
                "fixation_px": [b["accepted"][c]["fixation_px"], f["accepted"][c]["fixation_px"]],
                "mae_cm": [100 * b["accepted"][c]["depth_mae_m"], 100 * f["accepted"][c]["depth_mae_m"]],
            }
    out["fused"] = {"mae_cm": [100 * b["depth_mae_m"]["fused"], 100 * a["depth_mae_m"]["fused"],
                               100 * f["depth_mae_m"]["fused"], 100 * f["depth_mae_m"]["fused_stale"]]}  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--from-start", action="append", default=[], metavar="CHANGE:SEED=RUN")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        path = run / "summary.json"
        if not path.is_file():
            print(f"error: {run}: no summary.json (not a finished self-calibration run)", file=sys.stderr)
            return 2
        s = json.loads(path.read_text())
        if not s.get("selfcal"):
            print(f"error: {run}: not a self-calibration run (mp-train train.resume=RUN perturb=...)", file=sys.stderr)
            return 2
        row = _row(s)
        row["settings"] = json.loads((run / "recovery.json").read_text())["settings"]
        rows.append(row)
    starts = {}
    for spec in args.from_start:
        key, _, path = spec.partition("=")
        change, _, seed = key.partition(":")
        if not path or not seed.isdigit():
            print(
                f"error: --from-start {spec}: give CHANGE:SEED=RUN, e.g. lateral_step:0=outputs/i_lat0", file=sys.stderr
            )
            return 2
        starts[(change, int(seed))] = Path(path)
    from motionparallax.apps.selfcal import evaluate_run

    for row in rows:
        ref = starts.get((row["change"]["name"], row["seed"]))
        if ref is not None:
            try:
                m = evaluate_run(ref, row["settings"], row["seed"])
            except ValueError as e:  # CheckpointError, ConfigError: one line
                print(f"error: --from-start {ref}: {e}", file=sys.stderr)
                return 2
            row["from_start"] = {"run": str(ref), "fixation_px": m["fixation_px"],
                                 "mae_cm": {k: 100 * v for k, v in m["depth_mae_m"].items()}}  # fmt: skip
    print("| change | seed | cue | fixation px: before → changed → after | MAE cm: before → changed → after "
          "(stale) | trained on the new body |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for row in rows:
        ch = f"{row['change']['name']} {row['change']['value']:g}"
        for c in [k for k in row if k not in ("change", "seed", "steps", "settings", "from_start")]:
            fx = " → ".join(f"{v:.2f}" for v in row[c]["fixation_px"]) if "fixation_px" in row[c] else ""
            m = row[c]["mae_cm"]
            fs = row.get("from_start")
            ref = ""
            if fs is not None:
                ref = f"{fs['mae_cm'][c]:.2f} cm" + (
                    f", {fs['fixation_px'][c]:.2f} px" if c in fs["fixation_px"] else ""
                )
            print(
                f"| {ch} | {row['seed']} | {c} | {fx} | {m[0]:.2f} → {m[1]:.2f} → **{m[2]:.2f}** ({m[3]:.2f}) | {ref} |"
            )
    accepted = [r for r in rows if any("accepted" in v for v in r.values() if isinstance(v, dict))]
    if accepted:
        print("\nOn the looks each cue accepts (its confidence does not reject its reading), before → after:\n")
        print("| change | seed | cue | looks accepted, % | fixation px | MAE cm |")
        print("|---|---|---|---|---|---|")
        for row in accepted:
            ch = f"{row['change']['name']} {row['change']['value']:g}"
            for c, v in row.items():
                if isinstance(v, dict) and "accepted" in v:
                    a = v["accepted"]
                    print(
                        f"| {ch} | {row['seed']} | {c} | {100 * a['fraction'][0]:.0f} → {100 * a['fraction'][1]:.0f} | "
                        f"{a['fixation_px'][0]:.2f} → {a['fixation_px'][1]:.2f} | "
                        f"{a['mae_cm'][0]:.2f} → **{a['mae_cm'][1]:.2f}** |"
                    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
