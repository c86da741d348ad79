"""Top-down plot of an aligned estimate against the ground truth (matplotlib Agg, written atomically)."""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from treegen.atomic import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

AXIS_NAMES = ("x", "y", "z")


def top_down_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes (in index order) along which `positions` [N, 3] extend the most: the "floor plane"."""
    extent = np.ptp(np.asarray(positions, dtype=np.float64), axis=0)
    first, second = sorted(np.argsort(-extent, kind="stable")[:2].tolist())
    return first, second


def trajectory_figure(
    gt: np.ndarray | None,  # [N, 3] metres, or None to plot the estimate alone
    est: np.ndarray,  # [N, 3] metres, already aligned to the ground truth
    title: str,
    loops: Sequence[tuple[int, int]] = (),  # pairs of positions in `est` joined by a loop closure
) -> Figure:
    """Both trajectories on the two axes of largest ground-truth extent (of the estimate's without ground
    truth), the loop closures as lines between their two positions."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # matplotlib only when a plot is drawn
    from matplotlib.figure import Figure

    est = np.asarray(est, dtype=np.float64)
    gt = None if gt is None else np.asarray(gt, dtype=np.float64)
    a, b = top_down_axes(est if gt is None else gt)
    figure = Figure(figsize=(6.4, 5.6), dpi=120)
    FigureCanvasAgg(figure)
    ax = figure.subplots()
    label = "estimate" if gt is None else "estimate (aligned)"
    if gt is not None:
        ax.plot(gt[:, a], gt[:, b], "-", color="0.25", lw=1.5, label="ground truth")
    ax.plot(est[:, a], est[:, b], "-", color="tab:red", lw=1.0, label=label)
    start = est if gt is None else gt
    ax.plot(start[:1, a], start[:1, b], "o", color="tab:red" if gt is None else "0.25", ms=5, label="start")
    for k, (match, query) in enumerate(loops):
        pair = est[[match, query]]
        ax.plot(pair[:, a], pair[:, b], "-", color="tab:blue", lw=0.8, alpha=0.7,
                label=f"loop closures ({len(loops)})" if k == 0 else None)  # fmt: skip
    ax.set_xlabel(f"{AXIS_NAMES[a]} (m)")
    ax.set_ylabel(f"{AXIS_NAMES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return figure


def plot_trajectories(
    path: str | os.PathLike[str],
    gt_positions: np.ndarray | None,  # [N, 3] metres, or None to plot the estimate alone
    est_positions: np.ndarray,  # [N, 3] metres, already aligned to the ground truth
    title: str,
) -> None:
    """Write `trajectory_figure` as a PNG."""
    buffer = io.BytesIO()
    trajectory_figure(gt_positions, est_positions, title).savefig(buffer, format="png")
    atomic_write_bytes(path, buffer.getvalue())
