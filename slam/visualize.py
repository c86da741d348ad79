"""Images of a finished run: renders next to ground truth, per-level semantics with legends, trajectory plot.

    paths = write_renders(run_dir / "renders", system, sequence, codec, default_render_frames(len(sequence)))
    write_trajectory_plot(run_dir / "trajectory.png", est_c2w, gt_c2w)

Per rendered frame (file names use the dataset's frame index, e.g. frame_000123):
    frame_000123_color.png             rendered colour | ground truth (PSNR in the title)
    frame_000123_depth.png             rendered depth | ground truth on one colour scale, and |error|
    frame_000123_semantic_level{l}.png rendered level-l nodes | ground truth, legend of the classes shown
and once per tree level `legend_level{l}.png` with every node of the level (the same colours,
`slam.semantics.palette`). The trajectory plot marks accepted loop closures with a line between the two
positions. All PNGs are written atomically with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import matplotlib
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Colormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from slam.evaluation import FrameRender, FrameSource, frame_renders, ground_truth_labels, has_semantics
from slam.metrics.alignment import AlignmentError
from slam.metrics.ate import ate
from slam.metrics.image import psnr
from slam.metrics.plot import trajectory_figure
from slam.semantics import Hierarchy, SemanticCodec
from slam.semantics.palette import colorize, hierarchy_palettes, legend_image, write_png
from slam.system import SlamSystem
from treegen.atomic import atomic_write_bytes

PANEL_INCHES = 3.2  # width of one image panel
DPI = 110
INVALID_DEPTH_COLOR = "0.6"
LEGEND_ROWS = 18  # entries per legend column in a frame's semantic figure
LEGEND_COLUMN_INCHES = 1.9


def default_render_frames(count: int) -> list[int]:
    """Positions of the first, middle and last processed frames (fewer when there are fewer frames)."""
    if count < 1:
        return []
    return sorted({0, (count - 1) // 2, count - 1})


def write_renders(
    out_dir: str | os.PathLike[str],
    system: SlamSystem,
    sequence: FrameSource,
    codec: SemanticCodec | None,
    frame_positions: Iterable[int],
    backend: str = "auto",
    depth_scale: float | None = 1.0,
) -> list[Path]:
    """Write the render PNGs (see the module docstring) into `out_dir` for the given positions in the
    sequence (`sequence.frame(i)`, each processed by `system`); returns the paths written. `depth_scale`
    turns rendered depth into metres (a monocular map: its Sim(3) scale; None: unknown, drawn in map units
    without the error panel)."""
    out = Path(out_dir)
    written: list[Path] = []
    semantic = has_semantics(codec)
    palettes = hierarchy_palettes(codec.hierarchy) if semantic else []
    for position in frame_positions:
        frame = sequence.frame(position)
        with torch.no_grad():
            rendered = frame_renders(system, frame, system.camera, codec, backend)
        stem = out / f"frame_{frame.index:06d}"
        color, gt_color = _rgb(rendered.color), _rgb(frame.color)
        title = f"rendered, PSNR {float(psnr(rendered.color, frame.color.to(rendered.color))):.2f} dB"
        written.append(save_figure(Path(f"{stem}_color.png"), image_figure(color, gt_color, title)))
        written.append(
            save_figure(
                Path(f"{stem}_depth.png"),
                _depth_panels(rendered.depth[0].cpu().numpy(), frame.depth[0].cpu().numpy(), depth_scale),
            )
        )
        if semantic:
            written += _write_semantics(stem, rendered, frame.semantics, codec, palettes)
    for level, palette in enumerate(palettes):
        names = codec.hierarchy.node_names[level]
        title = f"level {level}: {codec.hierarchy.level_names[level]}"
        path = out / f"legend_level{level}.png"
        write_png(path, legend_image(names, palette, title))
        written.append(path)
    return written


def _write_semantics(
    stem: Path,
    rendered: FrameRender,
    labels: torch.Tensor | None,  # [H, W] dataset class ids, None when the frame has none
    codec: SemanticCodec,
    palettes: list[np.ndarray],
) -> list[Path]:
    gt_levels = None
    if labels is not None:
        gt_levels = ground_truth_labels(codec, labels.to(rendered.levels.device)).levels - 1  # void -1
    written = []
    for level, palette in enumerate(palettes):
        pred = rendered.levels[level].cpu().numpy()
        gt = None if gt_levels is None else gt_levels[level].cpu().numpy()
        figure = semantic_figure(pred, gt, codec.hierarchy, level, palette)
        written.append(save_figure(Path(f"{stem}_semantic_level{level}.png"), figure))
    return written


def semantic_figure(
    pred: np.ndarray,  # [H, W] global node ids of `level`
    gt: np.ndarray | None,  # [H, W] global node ids, -1 = void; None: no ground truth panel
    hierarchy: Hierarchy,
    level: int,
    palette: np.ndarray,  # [num_nodes(level), 3] uint8
) -> Figure:
    """Rendered level-`level` nodes (and the ground truth), with a legend of the nodes shown."""
    shown = np.unique(pred if gt is None else np.concatenate([pred.ravel(), gt.ravel()]))
    legend = [(hierarchy.node_names[level][n], palette[n]) for n in shown.tolist() if n >= 0]
    title = f"level {level} ({hierarchy.level_names[level]}): rendered"
    return image_figure(colorize(pred, palette), None if gt is None else colorize(gt, palette), title, legend)


def _rgb(image: torch.Tensor) -> np.ndarray:  # [3, H, W] float -> [H, W, 3] float in [0, 1]
    return image.detach().clamp(0.0, 1.0).permute(1, 2, 0).cpu().numpy()


def _figure(panels: int, aspect: float, extra_width: float = 0.0) -> Figure:
    """A figure for `panels` images of height/width `aspect`, plus `extra_width` inches (legends)."""
    width = panels * PANEL_INCHES + extra_width
    figure = Figure(figsize=(width, PANEL_INCHES * aspect + 0.7), dpi=DPI)
    FigureCanvasAgg(figure)
    return figure


def image_figure(
    rendered: np.ndarray,  # [H, W, 3]
    ground_truth: np.ndarray | None,  # [H, W, 3]; None: the rendered image alone
    title: str,
    legend: list[tuple[str, np.ndarray]] | None = None,  # (name, uint8 RGB) swatches on the right
) -> Figure:
    """The rendered image next to the ground truth, titled, optionally with a colour legend."""
    panels = 1 if ground_truth is None else 2
    columns = 0 if not legend else -(-len(legend) // LEGEND_ROWS)
    figure = _figure(
        panels, rendered.shape[0] / rendered.shape[1], extra_width=LEGEND_COLUMN_INCHES * columns
    )
    images = [(rendered, title)] + ([] if ground_truth is None else [(ground_truth, "ground truth")])
    axes = figure.subplots(1, panels, squeeze=False)[0]
    for ax, (image, name) in zip(axes, images, strict=True):
        ax.imshow(image, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    if legend:
        handles = [Patch(color=np.asarray(color) / 255.0, label=name) for name, color in legend]
        right = 1.0 - LEGEND_COLUMN_INCHES * columns / figure.get_figwidth()
        figure.subplots_adjust(left=0.01, right=right, wspace=0.04)
        figure.legend(handles=handles, loc="center left", bbox_to_anchor=(right + 0.01, 0.5), fontsize=7,
                      ncols=columns, frameon=False)  # fmt: skip
    else:
        figure.subplots_adjust(left=0.01, right=0.99, wspace=0.04)
    return figure


def _depth_panels(depth: np.ndarray, gt: np.ndarray, scale: float | None) -> Figure:
    if scale is None:
        return depth_figure(depth, None, unit="map units")
    unit = "m" if scale == 1.0 else f"m, map x {scale:.4g}"
    return depth_figure(depth * scale, gt, unit=unit)


def depth_figure(
    depth: np.ndarray,  # [H, W] rendered depth, metres (or `unit`)
    gt: np.ndarray | None,  # [H, W] ground truth, metres, <= 0 or NaN invalid; None: rendered depth alone
    unit: str = "m",
) -> Figure:
    """Rendered and GT depth on the GT's colour scale with one colorbar, and the absolute error in cm."""
    reference = depth if gt is None else gt
    valid = np.isfinite(reference) & (reference > 0)
    low, high = (float(reference[valid].min()), float(reference[valid].max())) if valid.any() else (0.0, 1.0)
    panels = [(depth, f"rendered depth ({unit})")]
    if gt is not None:
        panels.append((np.ma.masked_where(~valid, gt), "ground truth (m)"))
    figure = _figure(len(panels) + (gt is not None), depth.shape[0] / depth.shape[1], extra_width=0.8)
    axes = figure.subplots(1, len(panels) + (gt is not None), squeeze=False)[0]
    for ax, (image, name) in zip(axes[: len(panels)], panels, strict=True):
        shown = ax.imshow(image, cmap=_cmap("viridis"), vmin=low, vmax=high, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    figure.colorbar(shown, ax=list(axes[: len(panels)]), fraction=0.04, pad=0.02)
    if gt is not None:
        error = np.ma.masked_where(~valid, np.abs(depth - gt) * 100.0)
        mean = float(error.mean()) if valid.any() else float("nan")
        shown = axes[-1].imshow(error, cmap=_cmap("magma"), vmin=0.0, interpolation="nearest")
        axes[-1].set_title(f"|error| (cm), mean {mean:.2f}", fontsize=8)
        axes[-1].axis("off")
        figure.colorbar(shown, ax=axes[-1], fraction=0.04, pad=0.02)
    return figure


def _cmap(name: str) -> Colormap:
    """A matplotlib colour map that shows masked (invalid ground truth) pixels in grey."""
    return matplotlib.colormaps[name].with_extremes(bad=INVALID_DEPTH_COLOR)


def save_figure(path: Path, figure: Figure) -> Path:
    """Write `figure` as a PNG, atomically; returns `path`."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    atomic_write_bytes(path, buffer.getvalue())
    return path


def write_trajectory_plot(
    path: str | os.PathLike[str],
    est_c2w: np.ndarray,  # [N, 4, 4] estimated camera-to-world
    gt_c2w: np.ndarray | None,  # [N, 4, 4] ground truth of the same frames, None without GT
    alignment: str = "se3",
    loops: Sequence[tuple[int, int]] = (),  # (match, query) trajectory positions of accepted loops
) -> None:
    """Top-down PNG of the estimate against the ground truth, the estimate aligned onto it as ATE is computed
    (`alignment` "se3" for RGB-D, "sim3" for monocular runs); without ground truth (or with too few poses to
    align) the estimate as it is. Each loop is a line between its two estimated positions."""
    est = np.asarray(est_c2w, dtype=np.float64)[:, :3, 3]
    if gt_c2w is None:
        save_figure(Path(path), trajectory_figure(None, est, f"{len(est)} poses (no ground truth)", loops))
        return
    gt = np.asarray(gt_c2w, dtype=np.float64)[:, :3, 3]
    if gt.shape != est.shape:
        raise ValueError(
            f"write_trajectory_plot: {len(est)} estimated poses but {len(gt)} ground-truth poses"
        )
    try:
        result = ate(est, gt, alignment)
        aligned = result.transform.apply(est)
        name = {"se3": "SE(3)", "sim3": "Sim(3)"}[alignment]
        title = f"{len(est)} poses, {name}-aligned, ATE RMSE {100 * result.rmse_m:.2f} cm"
    except AlignmentError as exc:
        aligned = est
        title = f"{len(est)} poses, not aligned ({exc})"
    save_figure(Path(path), trajectory_figure(gt, aligned, title, loops))
