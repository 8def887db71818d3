"""Reproduce the thesis' figures and tables in one run, side by side with the thesis' own numbers.

``python scripts/reproduce.py [--quick] [--seeds 0 1 2] [--parts ...] [--jobs N]`` (see :func:`main`) trains
and evaluates every part for every seed in a process pool (one torch thread per job), then writes a report
folder: ``report.md`` (figures as PNGs, tables next to the thesis' values from
:mod:`motionparallax.reference`), ``report.json`` (every number), ``figures/``, ``runs/`` (each run's
directory and its evaluation) and ``logs/``.

Parts:

* ``vergence`` — chapter 2, multi-scale: fig. 2.11 (AME over training), figs. 2.13/2.14 (tracking), the
  greedy AME on a fresh built-in image set;
* ``parallax_thesis`` — chapter 3 in the thesis' setting (``task=parallax_thesis data=pybullet``): fig. 3.8,
  fig. 3.9, tables 3.1/3.2 on fresh textures in the PyBullet scene;
* ``parallax`` — the same with sub-pixel eye steps and whole sweeps (``task=parallax data=pybullet``);
* ``rig`` — section 3.4 on the emulator: capture, ``task=parallax_rig data=recorded``, tables 3.3/3.4;
* ``stereo`` — the default, sub-pixel vergence (``task=vergence``): the stereo cue of ``integrated``;
* ``looming`` — open question 4.3.1 (``task=looming``): tables like 3.1/3.2 for a camera stepping forward;
* ``integrated`` — open question 4.3.2 (``task=integrated``): the seed's stereo, parallax and looming runs
  composed, evaluated on the cue-conflict set; it runs after those (a second wave of the pool).

Every number is the mean ± sample std over the seeds (std 0 with one seed).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from motionparallax.reference import load_thesis_reference

PARTS = ("vergence", "parallax_thesis", "parallax", "rig", "stereo", "looming", "integrated")
CUE_PARTS = {"stereo": "stereo", "parallax": "parallax", "looming": "looming"}  # integrated's cue → the part
RIG_DEPTHS = [0.4, 0.45, 0.5, 0.6, 0.65, 0.7, 0.8, 0.85, 0.9, 1.0]  # captured: training 40-100 cm + table 3.4's

# How each part trains and is evaluated.  Evaluation runs on images the training never saw: a fresh built-in
# image set (vergence) or fresh textures in the same scene (parallax); the rig on its recorded sweeps.
TRAIN = {
    "vergence": ["task=vergence_thesis"],  # the thesis' whole-pixel task (task=vergence is sub-pixel)
    "parallax_thesis": ["task=parallax_thesis", "data=pybullet"],
    "parallax": ["task=parallax", "data=pybullet"],
    "rig": ["task=parallax_rig", "data=recorded"],
    "stereo": ["task=vergence"],
    "looming": ["task=looming"],
    "integrated": ["task=integrated"],  # + the seed's cue runs (plan_jobs)
}
EVALUATE = {
    "vergence": ["data.builtin_seed=1"],
    "parallax_thesis": ["task=parallax", "data.builtin_seed=1"],
    "parallax": ["task=parallax", "data.builtin_seed=1"],
    "rig": [
        "task=parallax",
        "parallax.sweeps_per_depth=1",
        "parallax.random_depths=[0.45,0.65,0.85]",
        "parallax.random_uniform=0",
    ],
    "stereo": ["data.builtin_seed=1"],
    "looming": ["data.builtin_seed=1"],
    "integrated": ["data.builtin_seed=1"],  # the cue-conflict set from a fresh built-in set
}
# --quick: every section, finite numbers, a few minutes on 2 cores (a smoke test, not of the accuracy).
QUICK_TRAIN = {
    "vergence": ["train.steps=300", "train.log_every=50"],
    "parallax_thesis": [
        "train.steps=300",
        "train.log_every=50",
        "data.builtin_count=2",
        "task.depth.calibration_sweeps=4",
    ],
    "parallax": ["train.steps=300", "train.log_every=50", "data.builtin_count=2", "task.depth.calibration_sweeps=4"],
    "rig": ["train.steps=300", "train.log_every=50", "task.depth.calibration_sweeps=4"],
    "stereo": ["train.steps=300", "train.log_every=50"],
    "looming": ["train.steps=300", "train.log_every=50", "data.builtin_count=2", "task.depth.calibration_sweeps=4"],
    "integrated": ["task.calibration.per_class=3", "task.calibration.stereo_per_depth=1"],
}
QUICK_EVALUATE = {
    "vergence": ["trials=22", "tracking.steps_per_disparity=12"],
    "parallax_thesis": ["parallax.sweeps_per_depth=1", "parallax.random_uniform=0"],
    "parallax": ["parallax.sweeps_per_depth=1", "parallax.random_uniform=0"],
    "rig": [],
    "stereo": ["trials=22", "tracking.steps_per_disparity=12"],
    "looming": ["parallax.sweeps_per_depth=1", "parallax.random_uniform=0"],
    "integrated": ["integrated.per_class=2"],
}
COMMON_TRAIN = ["train.progress=false", "train.threads=1"]
# Minutes per job (train, evaluate) on this 2-core machine with two jobs at once, from the measured full run
# of 2026-12-14 (docs/reproduce/report.md: vergence 4 eyes × 40k steps 2.6 min, parallax 60k steps on PyBullet
# incl. rendering and calibration 2.5-3.4 min, its first evaluation rendering the fresh textures 2.5 min, the
# rig 60k steps on recorded sweeps 3.1 min), rounded up; quick: from a measured --quick run.
COST_MIN = {
    "full": {
        "vergence": (3.0, 0.2),
        "parallax_thesis": (3.5, 1.8),
        "parallax": (3.5, 0.5),
        "rig": (3.5, 0.2),
        "stereo": (3.5, 0.3),
        "looming": (5.0, 0.5),
        "integrated": (1.5, 2.5),  # 560 cue-conflict scenes (80 a class): 110-127 s, two jobs (session 17)
    },
    "quick": {
        "vergence": (0.3, 0.2),
        "parallax_thesis": (0.6, 0.4),
        "parallax": (0.7, 0.4),
        "rig": (0.4, 0.2),
        "stereo": (0.3, 0.2),
        "looming": (0.7, 0.4),
        "integrated": (0.5, 0.5),
    },
}
# Longest first: a shorter makespan in the pool; integrated last (its cue runs must exist).
ORDER = ("parallax_thesis", "parallax", "looming", "rig", "vergence", "stereo", "integrated")
TITLES = {
    "vergence": "Vergence (chapter 2, multi-scale)",
    "parallax_thesis": "Motion parallax, thesis setting (task=parallax_thesis data=pybullet)",
    "parallax": "Motion parallax, sub-pixel setting (task=parallax data=pybullet)",
    "rig": "Rig on the emulator (task=parallax_rig data=recorded)",
    "stereo": "Sub-pixel vergence, the stereo cue (task=vergence)",
    "looming": "Looming: a camera stepping forward (task=looming, open question 4.3.1)",
    "integrated": "Cue integration (task=integrated, open question 4.3.2)",
}


# --- numbers and tables (pure functions) ------------------------------------------------------------
def mean_std(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value) of ``values`` (``None`` counts as NaN)."""
    v = np.asarray([float("nan") if x is None else float(x) for x in values], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def fmt_pm(m: tuple[float, float] | float | None, digits: int = 2) -> str:
    """``"1.23 ± 0.45"`` for a ``(mean, std)`` pair, ``"1.23"`` for a number, ``"—"`` for none."""
    if m is None:
        return "—"
    if isinstance(m, (tuple, list)):
        return f"{m[0]:.{digits}f} ± {m[1]:.{digits}f}"
    return f"{m:.{digits}f}"


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def compare_depth_table(ref: dict, seed_tables: list[list[dict]]) -> dict:
    """The thesis' table ``ref`` (rows of ``depth``, ``output``, ``error_cm`` in ``ref["unit"]``) next to ours.

    ``seed_tables`` holds one evaluation depth table per seed (rows ``{depth_m, estimate_m, mae_m}`` as in
    ``metrics.json``).  Per thesis depth: the thesis' output and error, our mean estimate and our mean absolute
    error over the sweeps at that depth (the error of one test, as the thesis' single one), and the difference
    ``ours − thesis`` of the errors — each a ``(mean, std)`` over seeds.  ``mae`` is each error column's mean over
    the rows (per seed, then over seeds).  Depths are matched to 1 mm; a depth missing from a seed's table is a
    :class:`KeyError`.
    """
    scale = {"m": 1.0, "cm": 0.01}[ref["unit"]]  # ref depth unit -> m
    out_scale = 1.0 / scale  # m -> ref unit, for the estimate column
    ours = []
    for table in seed_tables:
        by_depth = {round(float(r["depth_m"]), 3): r for r in table}
        ours.append([by_depth[round(float(row["depth"]) * scale, 3)] for row in ref["rows"]])
    rows = []
    for i, row in enumerate(ref["rows"]):
        est = [o[i]["estimate_m"] * out_scale for o in ours]
        err = [100.0 * o[i]["mae_m"] for o in ours]
        rows.append(
            {
                "depth": float(row["depth"]),
                "thesis_output": float(row["output"]),
                "thesis_error_cm": float(row["error_cm"]),
                "ours_output": mean_std(est),
                "ours_error_cm": mean_std(err),
                "diff_cm": mean_std([e - float(row["error_cm"]) for e in err]),
            }
        )
    thesis_mae = float(np.mean([float(r["error_cm"]) for r in ref["rows"]]))
    seed_mae = [float(np.mean([100.0 * r["mae_m"] for r in o])) for o in ours]
    return {
        "unit": ref["unit"],
        "rows": rows,
        "n_seeds": len(seed_tables),
        "mae": {
            "thesis_cm": thesis_mae,
            "ours_cm": mean_std(seed_mae),
            "diff_cm": mean_std([m - thesis_mae for m in seed_mae]),
        },
    }


def format_depth_table(cmp: dict) -> str:
    """:func:`compare_depth_table`'s result as a markdown table with an MAE row."""
    u = cmp["unit"]
    dd = 2 if u == "m" else 0
    od = 3 if u == "m" else 2
    headers = [
        f"depth ({u})",
        f"thesis output ({u})",
        "thesis error (cm)",
        f"ours output ({u})",
        "ours error (cm)",
        "difference (cm)",
    ]
    rows = [
        [
            f"{r['depth']:.{dd}f}",
            f"{r['thesis_output']:.2f}",
            f"{r['thesis_error_cm']:.2f}",
            fmt_pm(r["ours_output"], od),
            fmt_pm(r["ours_error_cm"]),
            fmt_pm(r["diff_cm"]),
        ]
        for r in cmp["rows"]
    ]
    m = cmp["mae"]
    rows.append(
        ["**MAE**", "", f"**{m['thesis_cm']:.2f}**", "", f"**{fmt_pm(m['ours_cm'])}**", f"**{fmt_pm(m['diff_cm'])}**"]
    )
    return markdown_table(headers, rows)


def all_finite(obj) -> bool:
    """True if every number inside ``obj`` (nested dicts, lists, tuples) is finite."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return True
    if isinstance(obj, (int, float)):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(all_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(all_finite(v) for v in obj)
    return True


# --- the jobs ---------------------------------------------------------------------------------------
def compose(config_name: str, overrides: list[str]):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from motionparallax.runtime.cli import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3", job_name="reproduce"):
        return hcompose(config_name=config_name, overrides=list(overrides))


def plan_jobs(parts, seeds, quick: bool, root: Path, cache_dir: Path, rig_dataset: Path) -> list[dict]:
    """One job per (part, seed): its training and evaluation overrides and directories, longest parts first."""
    jobs = []
    for part in [p for p in ORDER if p in parts]:
        for seed in seeds:
            train = [*TRAIN[part], f"seed={seed}", *COMMON_TRAIN]
            if part.startswith("parallax"):
                train.append(f"data.cache_dir={cache_dir}")
            if part == "rig":
                train.append(f"data.path={rig_dataset}")
            if part == "integrated":
                cues = [c for c, q in CUE_PARTS.items() if q in parts]
                if len(cues) < 2:
                    raise SystemExit("--parts integrated needs two or more of its cue parts: stereo, parallax, looming")
                train += [f"task.cues.{c}={root / 'runs' / CUE_PARTS[c] / f'seed_{seed}'}" for c in cues]
            ev = list(EVALUATE[part])
            if quick:
                train += [*QUICK_TRAIN[part], "train.checkpoint_every=100000", "train.atoms_every=100000"]
                ev += QUICK_EVALUATE[part]
            run = root / "runs" / part / f"seed_{seed}"
            jobs.append(
                {
                    "part": part,
                    "seed": seed,
                    "train": train,
                    "evaluate": ev,
                    "run_dir": str(run),
                    "eval_dir": str(run / "eval"),
                    "log": str(root / "logs" / f"{part}_seed_{seed}.log"),
                }
            )
    return jobs


def run_job(job: dict) -> dict:
    """Train, then evaluate, one (part, seed) in this process (one torch thread); never raises."""
    res = {
        "part": job["part"],
        "seed": job["seed"],
        "run_dir": job["run_dir"],
        "eval_dir": job["eval_dir"],
        "pid": os.getpid(),
        "start": time.time(),
    }
    Path(job["log"]).parent.mkdir(parents=True, exist_ok=True)
    with open(job["log"], "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            import torch

            torch.set_num_threads(1)
            from motionparallax.apps.evaluate import run_evaluation
            from motionparallax.apps.train import run_training
            from motionparallax.runtime.checkpoint import load_checkpoint

            print("train:", " ".join(job["train"]), flush=True)
            t0 = time.perf_counter()
            res["summary"] = run_training(compose("config", job["train"]), job["run_dir"])
            res["train_s"] = time.perf_counter() - t0
            ev = [f"checkpoint={job['run_dir']}", "threads=1", *job["evaluate"]]
            print("evaluate:", " ".join(ev), flush=True)
            t1 = time.perf_counter()
            res["metrics"] = run_evaluation(compose("evaluate", ev), job["eval_dir"])
            res["eval_s"] = time.perf_counter() - t1
            last = Path(job["run_dir"]) / "checkpoints" / "last.pt"
            res["history"] = load_checkpoint(last)["history"] if last.is_file() else []  # integrated: no training
        except BaseException as e:  # noqa: BLE001 - reported in the report, the other jobs go on
            traceback.print_exc()
            res["error"] = f"{type(e).__name__}: {e}"
    res["end"] = time.time()
    return res


def capture_rig_dataset(out: Path, log_path: Path) -> float:
    """The emulated rig's capture of :data:`RIG_DEPTHS` (as ``scripts/check_rig.py``); returns its seconds."""
    from motionparallax.apps.capture import capture

    depths = "[" + ",".join(f"{d:g}" for d in RIG_DEPTHS) + "]"
    cfg = compose("capture", [f"out={out}", "emulate=true", "interactive=false", f"depths={depths}"])
    t0 = time.perf_counter()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        capture(cfg, log=lambda s: print(s, file=log, flush=True))
    return time.perf_counter() - t0


def estimate_minutes(parts, seeds, jobs: int, quick: bool) -> dict:
    """Expected wall time: the jobs' costs (:data:`COST_MIN`) scheduled longest first on ``jobs`` workers."""
    cost = COST_MIN["quick" if quick else "full"]
    durations = [sum(cost[p]) for p in ORDER if p in parts for _ in seeds]
    workers = [0.0] * max(1, jobs)
    for d in sorted(durations, reverse=True):
        workers[workers.index(min(workers))] += d
    return {"makespan_min": max(workers), "job_minutes": sum(durations), "jobs": len(durations), "workers": jobs}


def hardware() -> dict:
    import torch

    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu": cpu,
        "cores": cores,
        "memory_gib": mem,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": "cpu",
        "torch_threads_per_job": 1,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average_at_start": [round(x, 2) for x in load] if load else None,
    }


# --- aggregation -------------------------------------------------------------------------------------
def _last_ame(history) -> float | None:
    vals = [a for _, a in history if a is not None and math.isfinite(a)]
    return vals[-1] if vals else None


def aggregate(results: list[dict], reference: dict) -> dict:
    """Per part: each seed's numbers and their mean ± std; the tables next to the thesis'."""
    tabs = reference["tables"]
    figs = reference["figures"]
    parts = {}
    for part in PARTS:
        rs = sorted((r for r in results if r["part"] == part), key=lambda r: r["seed"])
        if not rs:
            continue
        ok = [r for r in rs if "error" not in r]
        entry = {
            "seeds": [r["seed"] for r in ok],
            "failed": {r["seed"]: r["error"] for r in rs if "error" in r},
            "timing": {
                "train_s": mean_std([r["train_s"] for r in ok]),
                "eval_s": mean_std([r["eval_s"] for r in ok]),
                "job_s_total": sum(r["end"] - r["start"] for r in rs),
                "span_s": max(r["end"] for r in rs) - min(r["start"] for r in rs),
            },
        }
        if not ok:
            parts[part] = entry
            continue
        sm = [r["summary"] for r in ok]
        mt = [r["metrics"] for r in ok]
        if part == "integrated":
            entry.update(aggregate_integrated(ok))
            parts[part] = entry
            continue
        entry["timing"]["agent_steps_per_s"] = mean_std([s["agent_steps_per_s"] for s in sm])
        entry["train_steps"] = sm[0]["steps"]
        entry["final_train_ame_px"] = mean_std([_last_ame(r["history"]) for r in ok])
        per_seed = []
        if part in ("vergence", "stereo"):
            entry["thesis"] = {
                "fig_2_11_ame_px": figs["fig_2_11"]["value_px"],
                "fig_2_14_max_error_px": figs["fig_2_14"]["value_px"],
            }
            for k in ("ame_px", "fixated_fraction", "tracking_settled_mae_px", "tracking_settled_max_px"):
                entry[k] = mean_std([m[k] for m in mt])
            for r in ok:
                per_seed.append(
                    {
                        "seed": r["seed"],
                        "final_train_ame_px": _last_ame(r["history"]),
                        **{
                            k: r["metrics"][k] for k in ("ame_px", "tracking_settled_mae_px", "tracking_settled_max_px")
                        },
                    }
                )
        else:
            for k in (
                "fixation_ame_px",
                "fixation_ame_all_pairs_px",
                "depth_mae_m",
                "depth_random_mae_m",
                "depth_max_abs_m",
            ):
                entry[k] = mean_std([m[k] for m in mt])
            entry["depth_fit_test_mae_m"] = mean_std([s["depth_fit"]["mae_m"]["test"] for s in sm])
            entry["n_random_depths"] = len(mt[0]["depth_table_random"])
            entry["n_random_sweeps"] = mt[0]["n_sweeps"]["random"]
            names = ("table_3_3", "table_3_4") if part == "rig" else ("table_3_1", "table_3_2")
            if part == "looming":  # no thesis numbers: ours alone, at the same depths as tables 3.1/3.2
                entry["tables"] = {
                    n: ours_depth_table(tabs[n], [m[k] for m in mt])
                    for n, k in zip(names, ("depth_table", "depth_table_random"))
                }
            else:
                entry["tables"] = {
                    names[0]: compare_depth_table(tabs[names[0]], [m["depth_table"] for m in mt]),
                    names[1]: compare_depth_table(tabs[names[1]], [m["depth_table_random"] for m in mt]),
                }
            if part in ("parallax_thesis", "parallax"):
                entry["thesis"] = {"fig_3_8_ame_range_px": figs["fig_3_8"]["range_px"]}
            for r in ok:
                m = r["metrics"]
                per_seed.append(
                    {
                        "seed": r["seed"],
                        "final_train_ame_px": _last_ame(r["history"]),
                        "fixation_ame_px": m["fixation_ame_px"],
                        "depth_mae_m": m["depth_mae_m"],
                        "depth_random_mae_m": m["depth_random_mae_m"],
                        "train_s": r["train_s"],
                    }
                )
        entry["per_seed"] = per_seed
        parts[part] = entry
    return parts


def ours_depth_table(ref: dict, seed_tables: list[list[dict]]) -> dict:
    """Our depth table at the depths of the thesis' ``ref`` (mean estimate and error over seeds), no thesis
    column: for the tasks the thesis did not measure (looming)."""
    cmp = compare_depth_table(ref, seed_tables)
    keep = ("depth", "ours_output", "ours_error_cm")
    rows = [{k: r[k] for k in keep} for r in cmp["rows"]]
    return {"unit": cmp["unit"], "rows": rows, "n_seeds": cmp["n_seeds"], "mae": {"ours_cm": cmp["mae"]["ours_cm"]}}


def format_ours_table(tab: dict) -> str:
    u = tab["unit"]
    dd, od = (2, 3) if u == "m" else (0, 2)
    rows = [[f"{r['depth']:.{dd}f}", fmt_pm(r["ours_output"], od), fmt_pm(r["ours_error_cm"])] for r in tab["rows"]]
    rows.append(["**MAE**", "", f"**{fmt_pm(tab['mae']['ours_cm'])}**"])
    return markdown_table([f"depth ({u})", f"ours output ({u})", "ours error (cm)"], rows)


def aggregate_integrated(ok: list[dict]) -> dict:
    """The integrated runs' cue-conflict numbers: per series (each cue, fused) the MAE overall and per class, and
    the fusion's mean weights per class, each a (mean, std) over seeds."""
    mt = [r["metrics"] for r in ok]
    series = list(mt[0]["cue_depth_mae_m"])
    classes = list(mt[0]["class_depth_mae_m"])
    cues = [c for c in series if c != "fused"]
    return {
        "series": series,
        "classes": classes,
        "cue_depth_mae_m": {k: mean_std([m["cue_depth_mae_m"][k] for m in mt]) for k in series},
        "class_depth_mae_m": {
            c: {k: mean_std([m["class_depth_mae_m"][c][k] for m in mt]) for k in series} for c in classes
        },
        "class_fusion_weights": {
            c: {k: mean_std([m["class_fusion_weights"][c][k] for m in mt]) for k in cues} for c in classes
        },
        "fused_vs_best_cue": mean_std([m["fused_vs_best_cue"] for m in mt]),
        "fused_vs_best_cue_per_class": {
            c: mean_std([m["fused_vs_best_cue_per_class"][c] for m in mt]) for c in classes
        },
        "per_seed": [
            {"seed": r["seed"], **{f"{k}_mae_m": r["metrics"]["cue_depth_mae_m"][k] for k in series}} for r in ok
        ],
    }


# --- figures -----------------------------------------------------------------------------------------
def _figure(**kw):
    """A :class:`matplotlib.figure.Figure`: no pyplot, no backend switch (``savefig`` renders PNG with Agg)."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def plot_ame_curves(results, part: str, path: Path, title: str, band=None, level=None, xlabel="training step"):
    fig = _figure(figsize=(6.5, 3.6))
    ax = fig.subplots()
    for r in sorted((r for r in results if r["part"] == part and "error" not in r), key=lambda r: r["seed"]):
        if r["history"]:
            s, a = zip(*r["history"])
            ax.plot(s, a, lw=1.2, label=f"seed {r['seed']}")
    if band:
        ax.axhspan(band[0], band[1], color="C7", alpha=0.2, label=f"thesis: {band[0]:g}–{band[1]:g} px")
    if level is not None:
        ax.axhline(level, color="k", ls="--", lw=0.9, label=f"thesis: ~{level:g} px")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("AME (px)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_tracking_all(results, path: Path, max_error_px: float):
    fig = _figure(figsize=(7, 5.2))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    rs = sorted((r for r in results if r["part"] == "vergence" and "error" not in r), key=lambda r: r["seed"])
    for i, r in enumerate(rs):
        tr = r["metrics"]["tracking"]
        if i == 0:
            a1.step(
                range(len(tr["disparity"])), tr["disparity"], where="post", color="k", lw=1.4, label="input disparity"
            )
        a1.plot(tr["vergence"], lw=1.0, label=f"vergence, seed {r['seed']}")
        a2.plot([v - d for v, d in zip(tr["vergence"], tr["disparity"])], lw=1.0, label=f"seed {r['seed']}")
    a2.axhspan(-max_error_px, max_error_px, color="C7", alpha=0.2, label=f"thesis: ≤ {max_error_px:g} px settled")
    a1.set_ylabel("px")
    a1.set_title("Vergence tracking after training (fig. 2.13)")
    a1.legend(fontsize=7, loc="best")
    a2.set_ylabel("vergence error (px)")
    a2.set_xlabel("iteration")
    a2.set_title("Vergence error (fig. 2.14)")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_depth_histograms(results, parts, path: Path):
    parts = [p for p in parts if any(r["part"] == p and "error" not in r for r in results)]
    fig = _figure(figsize=(5.2 * len(parts), 3.6))
    axes = fig.subplots(1, len(parts), squeeze=False)
    for ax, part in zip(axes[0], parts):
        errs = []
        for r in results:
            if r["part"] == part and "error" not in r:
                e = r["metrics"]["depth_errors_m"]
                errs += e["training"] + e["random"]
        ax.hist([100.0 * e for e in errs], bins=30, color="C0", edgecolor="white")
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel("depth error, estimate − truth (cm)")
        ax.set_ylabel("sweeps")
        ax.yaxis.get_major_locator().set_params(integer=True)
        ax.set_title(f"{part}: {len(errs)} fresh sweeps, all seeds", fontsize=9)
    fig.suptitle("Depth head error histogram (fig. 3.9), evaluation sweeps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def make_figures(results, parts: dict, root: Path, reference: dict) -> dict:
    """The report's PNGs (combined over seeds) plus each seed's own PNGs copied; returns {name: relative path}."""
    figdir = root / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    figs = reference["figures"]
    out = {}
    if "vergence" in parts and parts["vergence"].get("seeds"):
        out["fig_2_11"] = "figures/fig_2_11_vergence_ame.png"
        plot_ame_curves(
            results,
            "vergence",
            root / out["fig_2_11"],
            "Vergence AME over training (fig. 2.11)",
            level=figs["fig_2_11"]["value_px"],
            xlabel="training step (4 eyes each)",
        )
        out["fig_2_13_14"] = "figures/fig_2_13_14_tracking.png"
        plot_tracking_all(results, root / out["fig_2_13_14"], figs["fig_2_14"]["value_px"])
    for part in ("parallax_thesis", "parallax", "looming"):
        if part in parts and parts[part].get("seeds"):
            out[f"fig_3_8_{part}"] = f"figures/fig_3_8_{part}_ame.png"
            plot_ame_curves(
                results,
                part,
                root / out[f"fig_3_8_{part}"],
                f"Fixation AME over training (fig. 3.8), {part}",
                band=figs["fig_3_8"]["range_px"],
            )
    hist_parts = [p for p in ("parallax_thesis", "parallax") if p in parts and parts[p].get("seeds")]
    if hist_parts:
        out["fig_3_9"] = "figures/fig_3_9_depth_error_histogram.png"
        plot_depth_histograms(results, hist_parts, root / out["fig_3_9"])
    if "rig" in parts and parts["rig"].get("seeds"):
        out["fig_3_14"] = "figures/fig_3_14_rig_ame.png"
        plot_ame_curves(
            results, "rig", root / out["fig_3_14"], "Rig (emulator): fixation AME over training (fig. 3.14)"
        )
        out["fig_3_15"] = "figures/fig_3_15_rig_depth_error_histogram.png"
        plot_depth_histograms(results, ["rig"], root / out["fig_3_15"])
    for r in results:  # each seed's own figures, as the apps wrote them
        if "error" in r:
            continue
        for src in [*Path(r["eval_dir"]).glob("*.png"), Path(r["run_dir"]) / "depth_error_histogram.png"]:
            if src.is_file():
                kind = "eval" if src.parent == Path(r["eval_dir"]) else "train"
                shutil.copy(src, figdir / f"{r['part']}_seed_{r['seed']}_{kind}_{src.name}")
    return out


# --- the report --------------------------------------------------------------------------------------
def _cm(ms):
    return (100.0 * ms[0], 100.0 * ms[1])


def headline_rows(parts: dict, reference: dict) -> list[list[str]]:
    """The report's first table: quantity, thesis, ours (mean ± std over seeds)."""
    f, t = reference["figures"], reference["tables"]
    rows = []
    v = parts.get("vergence")
    if v and v.get("seeds"):
        rows += [
            [
                "fig. 2.11 vergence AME at the end of training (px)",
                f"~{f['fig_2_11']['value_px']:g}",
                fmt_pm(v["final_train_ame_px"]),
            ],
            ["vergence AME, greedy, fresh images (px)", "—", fmt_pm(v["ame_px"])],
            [
                "fig. 2.14 settled tracking error, max (px)",
                f"≤ {f['fig_2_14']['value_px']:g}",
                fmt_pm(v["tracking_settled_max_px"]),
            ],
        ]
    for part, label in (("parallax_thesis", "thesis setting"), ("parallax", "sub-pixel")):
        p = parts.get(part)
        if p and p.get("seeds"):
            lo, hi = f["fig_3_8"]["range_px"]
            rows += [
                [
                    f"fig. 3.8 fixation AME at the end of training, {label} (px)",
                    f"{lo:g}–{hi:g}",
                    fmt_pm(p["final_train_ame_px"]),
                ],
                [
                    f"table 3.1 depth MAE, training depths, {label} (cm)",
                    f"{t['table_3_1']['mae_cm']:.2f}",
                    fmt_pm(p["tables"]["table_3_1"]["mae"]["ours_cm"]),
                ],
                [
                    f"table 3.2 depth MAE, random depths, {label} (cm)",
                    f"{t['table_3_2']['mae_cm']:.2f}",
                    fmt_pm(p["tables"]["table_3_2"]["mae"]["ours_cm"]),
                ],
            ]
    lm = parts.get("looming")
    if lm and lm.get("seeds"):
        rows += [
            ["looming fixation AME, greedy (px at the window edge)", "—", fmt_pm(lm["fixation_ame_px"])],
            ["looming depth MAE, training / random depths (cm)", "—",
             f"{fmt_pm(_cm(lm['depth_mae_m']))} / {fmt_pm(_cm(lm['depth_random_mae_m']))}"],
        ]  # fmt: skip
    ig = parts.get("integrated")
    if ig and ig.get("series"):
        rows += [
            [f"cue-conflict depth MAE, {k} (cm)", "—", fmt_pm(_cm(ig["cue_depth_mae_m"][k]))] for k in ig["series"]
        ]
    r = parts.get("rig")
    if r and r.get("seeds"):
        rows += [
            [
                "table 3.3 depth MAE, rig (emulator), training depths (cm)",
                f"{t['table_3_3']['mae_cm']:.2f}",
                fmt_pm(r["tables"]["table_3_3"]["mae"]["ours_cm"]),
            ],
            [
                "table 3.4 depth MAE, rig (emulator), other depths (cm)",
                f"{t['table_3_4']['mae_cm']:.2f}",
                fmt_pm(r["tables"]["table_3_4"]["mae"]["ours_cm"]),
            ],
        ]
    return rows


def write_report(root: Path, report: dict, reference: dict) -> str:
    parts, figs, hw = report["parts"], report["figures"], report["hardware"]
    n = len(report["seeds"])
    L = [
        "# Reproduction report"
        + (" (--quick: a smoke test of the pipeline, not of the accuracy)" if report["quick"] else ""),
        "",
        f"Command: `{report['command']}`  ",
        f"Started {report['started']}, finished {report['finished']}, wall time {report['wall_s'] / 60:.1f} min "
        f"({report['jobs']} jobs at once).  ",
        f"Seeds: {' '.join(map(str, report['seeds']))} — every number of ours is the mean ± sample std over the "
        f"{n} seed{'s' if n != 1 else ''}{' (std 0 with one seed)' if n == 1 else ''}.  ",
        f"Hardware: {hw['cpu']}, {hw['cores']} cores, {hw['memory_gib']} GiB, {hw['platform']}, Python {hw['python']}, "
        f"torch {hw['torch']} on the CPU, one torch thread per job; load average at the start "
        f"{hw['load_average_at_start']}.  ",
        f"Thesis values: `motionparallax/reference/thesis.yaml` ({reference['source'].strip().rstrip('.')}).",
        "",
    ]
    if any(p.get("failed") for p in parts.values()):
        L += [
            "**Failed jobs:** "
            + "; ".join(f"{k} seed {s}: {e}" for k, p in parts.items() for s, e in p.get("failed", {}).items()),
            "",
        ]
    L += ["## Headline", "", markdown_table(["quantity", "thesis", "ours"], headline_rows(parts, reference)), ""]
    L += [
        "## Wall time per part",
        "",
        markdown_table(
            [
                "part",
                "hardware",
                "seeds",
                "train steps",
                "train (s per seed)",
                "evaluate (s per seed)",
                "agent-steps/s",
                "span in the pool (s)",
            ],
            [
                [
                    k,
                    "CPU, 1 thread",
                    len(p.get("seeds", [])),
                    p.get("train_steps", "—"),
                    fmt_pm(p["timing"]["train_s"], 0),
                    fmt_pm(p["timing"]["eval_s"], 0),
                    fmt_pm(p["timing"].get("agent_steps_per_s"), 0),
                    f"{p['timing']['span_s']:.0f}",
                ]
                for k, p in parts.items()
            ],
        ),
    ]
    if report.get("rig_capture_s") is not None:
        L += [
            "",
            f"Rig capture on the emulator ({len(RIG_DEPTHS)} depths × 5 frames): {report['rig_capture_s']:.1f} s.",
        ]
    L += [""]
    v = parts.get("vergence")
    if v and v.get("seeds"):
        f = reference["figures"]
        L += [
            f"## {TITLES['vergence']}",
            "",
            f"Training `mp-train seed=S` ({v['train_steps']} steps × 4 eyes); evaluation greedy on a fresh built-in "
            "image set (`data.builtin_seed=1`, never seen in training).",
            "",
            "### Fig. 2.11: AME over training",
            "",
            f"![fig. 2.11]({figs['fig_2_11']})",
            "",
            f'Thesis: "{f["fig_2_11"]["quote"]}" Ours at the end of training: {fmt_pm(v["final_train_ame_px"])} px; '
            f"greedy after training: {fmt_pm(v['ame_px'])} px "
            f"({fmt_pm(v['fixated_fraction'])} of the trials within 0.5 px).",
            "",
            "### Figs. 2.13/2.14: tracking after training",
            "",
            f"![figs. 2.13/2.14]({figs['fig_2_13_14']})",
            "",
            f'Thesis: "{f["fig_2_14"]["quote"]}" Ours, after each transition\'s first 10 steps: mean '
            f"{fmt_pm(v['tracking_settled_mae_px'])} px, max {fmt_pm(v['tracking_settled_max_px'])} px.",
            "",
            markdown_table(
                ["seed", "final training AME (px)", "greedy AME (px)", "settled tracking MAE (px)", "settled max (px)"],
                [
                    [
                        s["seed"],
                        fmt_pm(s["final_train_ame_px"]),
                        fmt_pm(s["ame_px"]),
                        fmt_pm(s["tracking_settled_mae_px"]),
                        fmt_pm(s["tracking_settled_max_px"]),
                    ]
                    for s in v["per_seed"]
                ],
            ),
            "",
        ]
    for part in ("parallax_thesis", "parallax"):
        p = parts.get(part)
        if not (p and p.get("seeds")):
            continue
        L += [
            f"## {TITLES[part]}",
            "",
            f"Training {p['train_steps']} steps with depth calibration; evaluation greedy on fresh textures in the "
            "same scene (`data.builtin_seed=1`).",
            "",
            "### Fig. 3.8: fixation AME over training",
            "",
            f"![fig. 3.8]({figs[f'fig_3_8_{part}']})",
            "",
            f'Thesis: "{reference["figures"]["fig_3_8"]["quote"]}" Ours at the end of training: '
            f"{fmt_pm(p['final_train_ame_px'])} px; "
            f"greedy after training (first pair): {fmt_pm(p['fixation_ame_px'])} px.",
            "",
            "### Table 3.1: training depths",
            "",
            format_depth_table(p["tables"]["table_3_1"]),
            "",
            "### Table 3.2: random depths",
            "",
            format_depth_table(p["tables"]["table_3_2"]),
            "",
            f"Over all {p['n_random_depths']} evaluated random depths (the thesis' four"
            f"{' plus uniform draws' if p['n_random_depths'] > 4 else ''}, {p['n_random_sweeps']} sweeps): "
            f"MAE {fmt_pm(_cm(p['depth_random_mae_m']))} cm; "
            f"worst sweep of all {fmt_pm(_cm(p['depth_max_abs_m']), 1)} cm; "
            f"the depth head's own test split (calibration): {fmt_pm(_cm(p['depth_fit_test_mae_m']))} cm.",
            "",
            "Per seed:",
            "",
            markdown_table(
                [
                    "seed",
                    "final training AME (px)",
                    "fixation AME (px)",
                    "depth MAE, training depths (cm)",
                    "random depths (cm)",
                    "train wall (s)",
                ],
                [
                    [
                        s["seed"],
                        fmt_pm(s["final_train_ame_px"]),
                        fmt_pm(s["fixation_ame_px"]),
                        fmt_pm(100 * s["depth_mae_m"]),
                        fmt_pm(100 * s["depth_random_mae_m"]),
                        f"{s['train_s']:.0f}",
                    ]
                    for s in p["per_seed"]
                ],
            ),
            "",
        ]
    if figs.get("fig_3_9"):
        L += [
            "## Fig. 3.9: depth error histogram",
            "",
            f"![fig. 3.9]({figs['fig_3_9']})",
            "",
            f'Thesis: "{reference["figures"]["fig_3_9"]["quote"]}" (no number). The histogram pools every '
            "evaluation sweep of every seed; each seed's histogram of the depth head's test split (the thesis' "
            "exact figure) is in `figures/*_train_depth_error_histogram.png`.",
            "",
        ]
    r = parts.get("rig")
    if r and r.get("seeds"):
        L += [
            f"## {TITLES['rig']} (optional)",
            "",
            "The thesis' rig protocol on the emulated XY table and virtual camera (as `scripts/check_rig.py`): one "
            "captured sweep per depth, training on 40–100 cm, evaluation on the recorded sweeps. The emulator's "
            "scene is not the thesis' room, so these tables show the pipeline, not a replication of the hardware.",
            "",
            f"![fig. 3.14]({figs['fig_3_14']})",
            "",
            "### Table 3.3: training depths",
            "",
            format_depth_table(r["tables"]["table_3_3"]),
            "",
            "### Table 3.4: other depths",
            "",
            format_depth_table(r["tables"]["table_3_4"]),
            "",
            f"![fig. 3.15]({figs['fig_3_15']})",
            "",
        ]
    L += _open_question_sections(parts, figs)
    L += [
        "## How to read the tables",
        "",
        "*thesis error* is the thesis' error column (a magnitude, |output − input|); *ours error* is our mean "
        "absolute error over the evaluation sweeps at that depth (the error of one test, like the thesis' single "
        "test), *ours output* our mean estimate; *difference* = ours error − thesis error (negative: smaller than "
        "the thesis'). The MAE row is each error column's mean over the table's depths. Each seed's own depth "
        "tables are `figures/*_eval_depth_table*.png`; every number is in `report.json`.",
        "",
    ]
    text = "\n".join(L)
    (root / "report.md").write_text(text)
    return text


def _open_question_sections(parts: dict, figs: dict) -> list[str]:
    """The report's sections beyond the thesis: the stereo cue, looming (4.3.1) and cue integration (4.3.2)."""
    L = []
    st = parts.get("stereo")
    if st and st.get("seeds"):
        L += [
            f"## {TITLES['stereo']}",
            "",
            f"Training `mp-train task=vergence seed=S` ({st['train_steps']} steps × 4 eyes: sub-pixel actions, "
            "continuous disparities, three coder scales); greedy on a fresh built-in set: AME "
            f"{fmt_pm(st['ame_px'])} px ({fmt_pm(st['fixated_fraction'])} of the trials within 0.5 px), end of "
            f"training {fmt_pm(st['final_train_ame_px'])} px.",
            "",
        ]
    lm = parts.get("looming")
    if lm and lm.get("seeds"):
        L += [
            f"## {TITLES['looming']}",
            "",
            f"Training `mp-train task=looming seed=S` ({lm['train_steps']} steps with depth calibration); "
            "evaluation greedy on fresh textures (`data.builtin_seed=1`). The thesis has no such experiment: "
            "our numbers alone, at the depths of its tables 3.1/3.2 (the physical limit: docs/looming.md).",
            "",
            f"![fixation AME over training]({figs['fig_3_8_looming']})",
            "",
            f"Fixation AME, greedy, first pair: {fmt_pm(lm['fixation_ame_px'])} px at the window edge.",
            "",
            "### Training depths (as table 3.1)",
            "",
            format_ours_table(lm["tables"]["table_3_1"]),
            "",
            "### Random depths (as table 3.2)",
            "",
            format_ours_table(lm["tables"]["table_3_2"]),
            "",
            f"Over all {lm['n_random_depths']} random depths: MAE {fmt_pm(_cm(lm['depth_random_mae_m']))} cm, "
            f"worst sweep {fmt_pm(_cm(lm['depth_max_abs_m']), 1)} cm.",
            "",
        ]
    ig = parts.get("integrated")
    if ig and ig.get("series"):
        cues = [c for c in ig["series"] if c != "fused"]
        L += [
            f"## {TITLES['integrated']}",
            "",
            f"`mp-train task=integrated` composes each seed's {', '.join(cues)} runs, calibrates the stereo depth "
            "head, reads the parallax cue through `1/Z = a·q + b` fitted on its depth data and fits the fusion (with "
            "its depth prior) "
            "on scenes of training images; `mp-evaluate` renders the cue-conflict set "
            "(`sources/cue_conflict.py`) from a fresh built-in set. Depth MAE (cm) per class, and the fusion's mean "
            "weight on each cue:",
            "",
            markdown_table(
                ["class", *ig["series"], "fused / best cue", *(f"weight {c}" for c in cues)],
                [
                    [
                        c,
                        *(fmt_pm(_cm(ig["class_depth_mae_m"][c][k])) for k in ig["series"]),
                        fmt_pm(ig["fused_vs_best_cue_per_class"][c]),
                        *(fmt_pm(ig["class_fusion_weights"][c][k]) for k in cues),
                    ]
                    for c in ig["classes"]
                ]
                + [
                    [
                        "**all**",
                        *(f"**{fmt_pm(_cm(ig['cue_depth_mae_m'][k]))}**" for k in ig["series"]),
                        fmt_pm(ig["fused_vs_best_cue"]),
                        *("" for _ in cues),
                    ]
                ],
            ),
            "",
        ]
    return L


def check_report(report: dict, parts) -> list[str]:
    """What is missing or not finite in a report (empty: every requested section is there)."""
    problems = []
    for part in parts:
        p = report["parts"].get(part)
        if not p or not p.get("seeds"):
            problems.append(f"{part}: no successful run")
            continue
        if not all_finite({k: v for k, v in p.items() if k != "failed"}):
            problems.append(f"{part}: a number is not finite")
    need = {
        "vergence": ["fig_2_11", "fig_2_13_14"],
        "parallax_thesis": ["fig_3_8_parallax_thesis", "fig_3_9"],
        "parallax": ["fig_3_8_parallax", "fig_3_9"],
        "rig": ["fig_3_14", "fig_3_15"],
        "stereo": [],
        "looming": ["fig_3_8_looming"],
        "integrated": [],
    }
    for part in parts:
        for name in need[part]:
            if name not in report["figures"]:
                problems.append(f"{part}: figure {name} missing")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="reproduce.py", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few hundred steps per run: every section in minutes")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="default: 0 1 2 (--quick: 0 1)")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    ap.add_argument("--jobs", type=int, default=cores, help=f"runs at once (default: the cores, {cores})")
    ap.add_argument("--out", type=Path, default=None, help="report folder (default: outputs/reproduce/<time>)")
    ap.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="PyBullet render cache shared by the runs (default: <out>/render_cache)",
    )
    ap.add_argument("--dry-run", action="store_true", help="print the plan and the time estimate, run nothing")
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="rebuild report.md/json from <out>/results.json of an earlier run, train nothing",
    )
    args = ap.parse_args(argv)
    if args.report_only:
        if args.out is None:
            ap.error("--report-only needs --out DIR")
        return build_report(args.out.resolve(), json.loads((args.out / "results.json").read_text()))
    seeds = args.seeds if args.seeds is not None else ([0, 1] if args.quick else [0, 1, 2])
    stamp = _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    root = (args.out or Path("outputs/reproduce") / (stamp + ("_quick" if args.quick else ""))).resolve()
    cache = (args.cache_dir or root / "render_cache").resolve()
    rig_ds = root / "rig_dataset"
    jobs = plan_jobs(args.parts, seeds, args.quick, root, cache, rig_ds)
    est = estimate_minutes(args.parts, seeds, args.jobs, args.quick)
    print(
        f"{len(jobs)} jobs ({', '.join(args.parts)} × seeds {' '.join(map(str, seeds))}), {args.jobs} at once; "
        f"estimated wall time {est['makespan_min']:.0f} min ({est['job_minutes']:.0f} job-minutes; "
        f"{'quick' if args.quick else 'full'} costs of this 2-core machine); report: {root}",
        flush=True,
    )
    if args.dry_run:
        for j in jobs:
            print(
                f"  {j['part']} seed {j['seed']}: mp-train {' '.join(j['train'])} | evaluate {' '.join(j['evaluate'])}"
            )
        return 0
    root.mkdir(parents=True, exist_ok=True)
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the workers
    load_thesis_reference()  # a broken reference file fails now, not after the runs
    hw = hardware()
    started, t0 = _dt.datetime.now().isoformat(timespec="seconds"), time.perf_counter()
    results, capture_s = [], None
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx, max_tasks_per_child=1) as pool:
        futures = [pool.submit(run_job, j) for j in jobs if j["part"] not in ("rig", "integrated")]
        if "rig" in args.parts:  # the dataset first (seconds), while the pool runs the other parts
            try:
                capture_s = capture_rig_dataset(rig_ds, root / "logs" / "rig_capture.log")
                futures += [pool.submit(run_job, j) for j in jobs if j["part"] == "rig"]
            except Exception as e:  # noqa: BLE001
                results += [
                    {
                        "part": "rig",
                        "seed": j["seed"],
                        "error": f"capture failed: {e}",
                        "start": time.time(),
                        "end": time.time(),
                        "run_dir": j["run_dir"],
                        "eval_dir": j["eval_dir"],
                    }
                    for j in jobs
                    if j["part"] == "rig"
                ]
        waves = [futures, [j for j in jobs if j["part"] == "integrated"]]  # integrated composes the others' runs
        for wave in waves:
            for fut in [pool.submit(run_job, j) if isinstance(j, dict) else j for j in wave]:
                r = fut.result()
                results.append(r)
                status = r.get("error") or (f"train {r['train_s']:.0f} s, evaluate {r['eval_s']:.0f} s")
                print(f"  {r['part']} seed {r['seed']}: {status}", flush=True)
    wall = time.perf_counter() - t0
    run = {
        "command": " ".join(["python", "scripts/reproduce.py", *(argv if argv is not None else sys.argv[1:])]),
        "quick": args.quick,
        "seeds": seeds,
        "parts_requested": args.parts,
        "jobs": args.jobs,
        "started": started,
        "finished": _dt.datetime.now().isoformat(timespec="seconds"),
        "wall_s": wall,
        "estimate_min": est,
        "hardware": hw,
        "rig_capture_s": capture_s,
        "results": results,
    }
    (root / "results.json").write_text(json.dumps(run, default=float))  # everything the report is made from
    return build_report(root, run)


def build_report(root: Path, run: dict) -> int:
    """``report.json``, the figures and ``report.md`` from a run's raw results; 1 if a section is missing."""
    reference = load_thesis_reference()
    results = run["results"]
    parts = aggregate(results, reference)
    report = {k: v for k, v in run.items() if k != "results"}
    report["parts"] = parts
    report["runs"] = [
        {k: r.get(k) for k in ("part", "seed", "run_dir", "eval_dir", "train_s", "eval_s", "error")} for r in results
    ]
    report["figures"] = make_figures(results, parts, root, reference)
    report["problems"] = check_report(report, run["parts_requested"])
    (root / "report.json").write_text(json.dumps(report, indent=2, default=float))
    write_report(root, report, reference)
    print(f"wall time {run['wall_s'] / 60:.1f} min; report: {root / 'report.md'}")
    for p in report["problems"]:
        print("problem:", p, file=sys.stderr)
    return 1 if report["problems"] else 0
