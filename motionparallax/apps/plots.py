"""Figures written by the apps (PNG, headless): AME curves, tracking, depth-error histograms and depth tables."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_ame_curve(history, path: Path, title: str) -> None:
    """The training AME ``[[step, ame_px], ...]`` (figs. 2.11 and 3.8)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if history:
        s, a = zip(*history)
        ax.plot(s, a)
    ax.set_xlabel("training step")
    ax.set_ylabel("AME (px)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _save(fig, path)


def error_histogram_figure(errors_m, bins: int = 20):
    """Histogram of depth errors (estimate − truth) in cm (fig. 3.9)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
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
    fig, ax = plt.subplots(figsize=(5.5, 0.45 * len(rows) + 1.2))
    ax.axis("off")
    cells = [[f"{r['depth_m']:.2f}", f"{r['estimate_m']:.3f}", f"{100 * r['error_m']:+.1f}"] for r in rows]
    table = ax.table(cellText=cells, colLabels=["input depth (m)", "estimate (m)", "error (cm)"], loc="center")
    table.scale(1.0, 1.3)
    ax.set_title(title)
    _save(fig, path)
