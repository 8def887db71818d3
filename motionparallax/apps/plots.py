"""Figures written by the apps (PNG, headless): AME curves, tracking, depth-error histograms and depth tables.

Built with :class:`matplotlib.figure.Figure`, not pyplot: no global figure manager and no backend switch
(``savefig`` renders a PNG with Agg whatever the process' backend is), so importing an app leaves the
caller's matplotlib as it was.
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_ame_curve(history, path: Path, title: str) -> None:
    """The training AME ``[[step, ame_px], ...]`` (figs. 2.11 and 3.8)."""
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    if history:
        s, a = zip(*history)
        ax.plot(s, a)
    ax.set_xlabel("training step")
    ax.set_ylabel("AME (px)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _save(fig, path)


def error_histogram_figure(errors_m, bins: int = 20) -> Figure:
    """Histogram of depth errors (estimate − truth) in cm (fig. 3.9)."""
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    ax.hist([100.0 * e for e in errors_m], bins=bins, color="C0", edgecolor="white")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("depth error (cm)")
    ax.set_ylabel("instances")
    ax.set_title("Depth head error histogram, test split (fig. 3.9)")
    fig.tight_layout()
    return fig


def plot_error_histogram(errors_m, path: Path) -> None:
    _save(error_histogram_figure(errors_m), path)


def plot_depth_table(rows: list[dict], path: Path, title: str) -> None:
    """Tables 3.1/3.2: input depth, estimated depth and error (cm), as a figure."""
    fig = Figure(figsize=(5.5, 0.45 * len(rows) + 1.2))
    ax = fig.subplots()
    ax.axis("off")
    cells = [[f"{r['depth_m']:.2f}", f"{r['estimate_m']:.3f}", f"{100 * r['error_m']:+.1f}"] for r in rows]
    table = ax.table(cellText=cells, colLabels=["input depth (m)", "estimate (m)", "error (cm)"], loc="center")
    table.scale(1.0, 1.3)
    ax.set_title(title)
    _save(fig, path)


def plot_tracking(tr: dict, path: Path) -> None:
    """The input disparity stepping and the vergence following it, and the vergence error (figs. 2.13/2.14)."""
    fig = Figure(figsize=(7, 5))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    a1.step(range(len(tr["disparity"])), tr["disparity"], where="post", label="input disparity")
    a1.plot(tr["vergence"], label="vergence")
    a1.set_ylabel("px")
    a1.legend(loc="best")
    a1.set_title("Vergence tracking (fig. 2.13)")
    a2.plot([v - d for v, d in zip(tr["vergence"], tr["disparity"])], color="C3")
    a2.set_ylabel("vergence error (px)")
    a2.set_xlabel("iteration")
    a2.grid(alpha=0.3)
    _save(fig, path)


def plot_sparsification(rows: list[dict], path: Path, title: str = "Vergence: error of the most confident") -> None:
    """The sparsification curve: mean absolute error of the most confident x % of the estimates against x."""
    fig = Figure(figsize=(5, 3.5))
    ax = fig.subplots()
    ax.plot([100 * r["fraction"] for r in rows], [r["mean_abs_error_px"] for r in rows], "o-")
    ax.set_xlabel("most confident estimates kept (%)")
    ax.set_ylabel("mean absolute error (px)")
    ax.set_title(title)
    ax.set_xlim(0, 105)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_depth_sparsification(curve: dict, threshold: float, kept_tr: dict, kept_rd: dict, path: Path) -> None:
    """The depth sparsification curves (MAE and worst error of the most confident x % of the sweeps), with the
    kept fractions at ``threshold`` marked."""
    fig = Figure(figsize=(7, 3.5))
    a1, a2 = fig.subplots(1, 2)
    for name, rows in curve.items():
        x = [100 * r["fraction"] for r in rows]
        a1.plot(x, [100 * r["mae_m"] for r in rows], marker="o", label=name)
        a2.plot(x, [100 * r["max_abs_m"] for r in rows], marker="o", label=name)
    for k, ax in ((kept_tr, a1), (kept_rd, a1)):
        ax.axvline(100 * k["kept_fraction"], color="grey", lw=0.6, ls="--")
    a1.set_title(f"MAE of the most confident (threshold {threshold:g})", fontsize=9)
    a2.set_title("worst error of the most confident", fontsize=9)
    a2.set_yscale("log")
    for ax in (a1, a2):
        ax.set_xlabel("sweeps kept, most confident first (%)")
        ax.set_ylabel("depth error (cm)")
        ax.grid(alpha=0.3)
    a1.legend(loc="best", fontsize=8)
    fig.tight_layout()
    _save(fig, path)
