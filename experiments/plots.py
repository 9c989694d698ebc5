"""Figures people look at instead of reading numbers (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from core.run.trace import Trace  # noqa: E402


def save_figure(fig, path: str | Path, *, title: str = "", dpi: int = 100) -> Path:
    """Title, tight layout, write ``path`` (its folder made), close the figure; returns the path."""
    path = Path(path)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_run(trace: Trace, path: str | Path, *, title: str | None = None) -> Path:
    """XY path against the reference (left) and x / y tracking errors over time with the phases marked."""
    path = Path(path)
    meta = trace.meta
    fig = plt.figure(figsize=(11, 4.8), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.6))
    ax_xy = fig.add_subplot(grid[:, 0])
    ref_mm = trace.reference[:, :2] * 1e3
    pose_mm = trace.pose[:, :2] * 1e3
    ax_xy.plot(ref_mm[:, 0], ref_mm[:, 1], "k--", lw=1, label="reference")
    ax_xy.plot(pose_mm[:, 0], pose_mm[:, 1], lw=1, label="measured")
    ax_xy.set_xlabel("x [mm]")
    ax_xy.set_ylabel("y [mm]")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.legend(loc="upper right", fontsize=8)
    err_mm = (trace.pose - trace.reference)[:, :2] * 1e3
    t_end = float(meta.get("transient_end_s", 22.3))
    for i, name in enumerate(("x", "y")):
        ax = fig.add_subplot(grid[i, 1])
        ax.plot(trace.t_s, err_mm[:, i], lw=0.8)
        ax.axvline(t_end, color="grey", ls=":", lw=1)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{name} error [mm]")
        if i == 0:
            ax.text(t_end / 2, 0.9, "transient", transform=ax.get_xaxis_transform(), ha="center", fontsize=8)
            ax.text((t_end + trace.t_s[-1]) / 2, 0.9, "stable", transform=ax.get_xaxis_transform(),
                    ha="center", fontsize=8)
        else:
            ax.set_xlabel("time [s]")
    fig.suptitle(title or f"{meta.get('method')} / {meta.get('gain')} gain / seed {meta.get('seed')}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(traces: dict[str, Trace], path: str | Path, *, title: str = "") -> Path:
    """Several runs of the same protocol: XY paths side by side and the XY error magnitude over time."""
    path = Path(path)
    fig, (ax_xy, ax_e) = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True,
                                      gridspec_kw={"width_ratios": (1, 1.6)})
    first = next(iter(traces.values()))
    ax_xy.plot(first.reference[:, 0] * 1e3, first.reference[:, 1] * 1e3, "k--", lw=1, label="reference")
    for name, tr in traces.items():
        ax_xy.plot(tr.pose[:, 0] * 1e3, tr.pose[:, 1] * 1e3, lw=0.9, label=name)
        err = np.linalg.norm((tr.pose - tr.reference)[:, :2], axis=1) * 1e3
        ax_e.plot(tr.t_s, err, lw=0.8, label=name)
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [mm]")
    ax_xy.set_ylabel("y [mm]")
    ax_xy.legend(fontsize=8)
    ax_e.axvline(float(first.meta.get("transient_end_s", 22.3)), color="grey", ls=":")
    ax_e.set_xlabel("time [s]")
    ax_e.set_ylabel("XY tracking error [mm]")
    ax_e.legend(fontsize=8)
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
