"""The paper's figures, as PNG (matplotlib, headless Agg backend).

- ``snapshots.png``: five snapshots (t = 0, 25, 50, 75, 100 s for the paper's run; evenly spaced
  otherwise), red velocity arrows scaled by speed, green trails of the last 3 s;
- ``gamma.png``: the alignment metric over time;
- ``separation.png``: minimum separation and neighbourhood size (mean, min-max band) over time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
import numpy as np  # noqa: E402

TRAIL_S = 3.0


def snapshot_times(duration_s: float) -> list[float]:
    if abs(duration_s - 100.0) < 1e-9:
        return [0.0, 25.0, 50.0, 75.0, 100.0]
    return [duration_s * k / 4 for k in range(5)]


def paper_figures(
    t: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    metrics: Mapping[str, np.ndarray],
    out_dir: Path,
    *,
    title: str = "",
) -> list[Path]:
    out = Path(out_dir)
    paths = [
        snapshots(t, pos, vel, out / "snapshots.png", title=title),
        gamma_history(t, metrics, out / "gamma.png", title=title),
        separation_history(t, metrics, out / "separation.png", title=title),
    ]
    return paths


def snapshots(t, pos, vel, path: Path, *, title: str = "") -> Path:
    times = snapshot_times(float(t[-1]))
    fig, axes = plt.subplots(1, 5, figsize=(20, 4.4))
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.1
    trail = max(1, int(round(TRAIL_S / dt)))
    for ax, ts, letter in zip(axes, times, "abcde"):
        s = int(np.argmin(np.abs(t - ts)))
        lo = max(0, s - trail)
        # every trail in one LineCollection: one artist, not one per agent (n = 10,000 plots fast)
        trails = np.swapaxes(pos[lo : s + 1, :, :2], 0, 1)  # (n, points, 2)
        ax.add_collection(LineCollection(trails, colors="green", linewidths=0.8))
        p, v = pos[s], vel[s]
        ax.scatter(p[:, 0], p[:, 1], s=8, color="black", zorder=3)
        ax.quiver(p[:, 0], p[:, 1], v[:, 0], v[:, 1], color="red", angles="xy",
                  scale_units="xy", scale=1.0, width=0.004, zorder=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"({letter}) t = {t[s]:.0f} s")
        ax.set_xlabel("x (m)")
        ax.margins(0.15)
    axes[0].set_ylabel("y (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def gamma_history(t, metrics, path: Path, *, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(t, metrics["gamma"], color="tab:blue")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"alignment $\gamma$")
    ax.set_ylim(-1.05, 1.05)
    ax.grid(alpha=0.3)
    ax.set_title(f"(a) alignment: {title}" if title else "(a) alignment")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def separation_history(t, metrics, path: Path, *, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(t, metrics["min_separation"], color="tab:red", label="min separation")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("minimum separation (m)", color="tab:red")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(t, metrics["neighbors_mean"], color="tab:green", label=r"mean $|N_i|$")
    ax2.fill_between(t, metrics["neighbors_min"], metrics["neighbors_max"], color="tab:green",
                     alpha=0.15, label=r"min-max $|N_i|$")
    ax2.set_ylabel(r"neighbourhood size $|N_i|$", color="tab:green")
    ax.set_title(f"(b) separation and neighbourhood: {title}" if title else "(b) separation and neighbourhood")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def overlay(
    series: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]],
    path: Path,
    *,
    ylabel: str,
    title: str = "",
) -> Path:
    """One line per label: the median over seeds, with the min-max band."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, runs in series.items():
        t = runs[0][0]
        ys = np.vstack([y for _, y in runs])
        ax.plot(t, np.nanmedian(ys, axis=0), label=label)
        ax.fill_between(t, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), alpha=0.15)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def overlay_panels(
    panels: Mapping[str, Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]]],
    path: Path,
    *,
    ylabel: str,
    title: str = "",
) -> Path:
    """Side-by-side panels (e.g. one per plant), each with one line per label (median, min-max band)."""
    k = max(1, len(panels))
    fig, axes = plt.subplots(1, k, figsize=(7 * k, 4), sharey=True, squeeze=False)
    for ax, (name, series) in zip(axes[0], panels.items()):
        for label, runs in series.items():
            t = runs[0][0]
            ys = np.vstack([y for _, y in runs])
            ax.plot(t, np.nanmedian(ys, axis=0), label=label)
            ax.fill_between(t, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), alpha=0.15)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        ax.legend()
        if name:
            ax.set_title(name)
    axes[0][0].set_ylabel(ylabel)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
