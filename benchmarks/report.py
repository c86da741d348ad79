"""The paper-table report: run a suite of SLAM cells and render DIR/REPORT.md with tables and PNG plots.

    python -m benchmarks.report --suite quick --out outputs/report      # <= 20 minutes, one thread
    python -m benchmarks.report --suite full --out outputs/report_full  # hours; resumable (re-run the same)
    python -m benchmarks.report --suite quick --out DIR --only runtime,semantics

Sections (paper tables in brackets): Runtime ["Runtime on Replica/R0"], Semantics and storage ["Semantic
performance ... Parameter usage"], Scaling with the number of classes, Tracking and reconstruction [ATE,
depth L1, PSNR tables], Tree ablation ["Performance of different trees"], Renderer (benchmarks/render.py).
The frame counts, resolutions and seeds of each suite are the `Plan` below and are printed in the report.

Every SLAM run is a cell (`benchmarks.cells`) in DIR/cells/<name>/: finished cells are reused, interrupted
ones resumed, so re-running the same command continues a suite. Every raw result is one line of
DIR/results.jsonl. Numbers from the paper sit in separate columns or tables labelled "paper", never mixed
with ours. Real data (`$HIERSLAM_DATA`) and the Open3D baseline are skipped with a note when absent.
Exit status: 0 when every cell ran or was skipped for a stated reason, 1 when a cell failed (the others
still run and the report is still written), 2 for bad arguments, 130 on Ctrl-C.
"""

# ruff: noqa: E402  (the thread setting must precede the imports that load torch)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported by slam.*

import argparse
import contextlib
import importlib
import importlib.util
import json
import math
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from benchmarks.cells import (
    Cell,
    CellResult,
    CellRunner,
    CellSkipped,
    SynthScene,
    dataset_cell,
    mono_overrides,
    mono_tag,
    synthetic_cell,
)
from benchmarks.machine import caption, short_commit
from slam.gaussians import GaussianMap, LearningRates
from slam.semantics import build_codec
from treegen.atomic import atomic_write_text
from treegen.classlist import load_class_list
from treegen.errors import TreegenError
from treegen.model import Tree, load_tree
from treegen.resources import classes_dir, trees_dir
from treegen.stats import tree_stats

REPO = Path(__file__).resolve().parents[1]
REPORT = "REPORT.md"
SEMANTIC_CODECS = ("flat", "onehot", "binary")
RUNTIME_CODECS = ("none", *SEMANTIC_CODECS)
ROOM0 = "replica-room0"
SEVEN_SCENES = "7scenes-redkitchen"
REPLICA_TREE = "replica_v2.json"
SCANNET_TREE = "scannet_v2.json"
INTERRUPTED_EXIT = 130


# ----- suites --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TreeVariant:
    """A tree for the Replica classes built by the offline backend with other settings (tree ablation)."""

    label: str
    levels: str
    seed: int


@dataclass(frozen=True)
class Plan:
    """Frame counts, resolutions and seeds of a suite (a test shrinks them with `scale="tiny"`)."""

    name: str
    synth_resolution: tuple[int, int]
    synth_frames: int
    seeds: tuple[int, ...]
    """Scenes of the semantics section; the first also serves runtime, trees and mono."""
    runtime_repeats: int
    """Interleaved repetitions of the runtime cells (codecs alternate within each repetition)."""
    room0_frames: str
    """Frames of Replica room0 in the runtime section (at synth_resolution: same resolution)."""
    room0_resolution: tuple[int, int]
    room0_tracking_frames: str
    """Tracking section: room0 at room0_resolution (equal to the runtime cell when the settings agree)."""
    seven_resolution: tuple[int, int]
    seven_frames: str
    scaling_frames: int
    mono_frames: int
    tree_variants: tuple[TreeVariant, ...]
    tree_seeds: tuple[int, ...]
    """Scenes of the tree ablation (a subset of `seeds`, so the shipped-tree and flat runs are shared)."""
    class_counts: tuple[int, ...]
    """Sizes of the ScanNet class subsets whose offline trees give the cost-vs-classes points."""
    render_cells: tuple[str, ...]
    """benchmarks/render.py cells (WxH/N/C); empty: its whole grid."""
    render_budget_s: float


PLANS = {
    "quick": Plan(
        name="quick",
        synth_resolution=(160, 120),
        synth_frames=12,
        seeds=(0, 1, 2),
        runtime_repeats=1,
        room0_frames="0:6",
        room0_resolution=(160, 120),
        room0_tracking_frames="0:6",
        seven_resolution=(160, 120),
        seven_frames="0:20",
        scaling_frames=3,
        mono_frames=8,
        tree_variants=(TreeVariant("offline-4-levels", "size,function,geometry", 0),),
        tree_seeds=(0,),
        class_counts=(25, 50, 100, 200, 400),
        render_cells=("160x120/50000/16", "320x240/200000/16"),
        render_budget_s=3.0,
    ),
    "full": Plan(
        name="full",
        synth_resolution=(160, 120),
        synth_frames=100,
        seeds=(0, 1, 2),
        runtime_repeats=3,
        room0_frames="0:20",
        room0_resolution=(600, 340),
        room0_tracking_frames="0:20",
        seven_resolution=(320, 240),
        seven_frames="0:400",
        scaling_frames=20,
        mono_frames=100,
        tree_variants=(
            TreeVariant("offline-5-levels", "size,function,function,geometry", 0),
            TreeVariant("offline-5-levels-seed1", "size,function,function,geometry", 1),
            TreeVariant("offline-4-levels", "size,function,geometry", 0),
        ),
        tree_seeds=(0, 1, 2),
        class_counts=(25, 50, 100, 200, 300, 400, 549),
        render_cells=(),
        render_budget_s=16.0,
    ),
    "tiny": Plan(
        name="tiny",
        synth_resolution=(64, 48),
        synth_frames=3,
        seeds=(0,),
        runtime_repeats=1,
        room0_frames="0:3",
        room0_resolution=(64, 48),
        room0_tracking_frames="0:3",
        seven_resolution=(64, 48),
        seven_frames="0:3",
        scaling_frames=2,
        mono_frames=3,
        tree_variants=(TreeVariant("offline-4-levels", "size,function,geometry", 0),),
        tree_seeds=(0,),
        class_counts=(25,),
        render_cells=("64x48/2000/4",),
        render_budget_s=0.2,
    ),
}


def synth_scene(
    plan: Plan, seed: int = 0, frames: int | None = None, classes: str | None = None
) -> SynthScene:
    return SynthScene(seed, frames or plan.synth_frames, plan.synth_resolution, classes)


def semantic_cell(plan: Plan, seed: int, codec: str) -> Cell:
    """The synthetic cell with the shipped Replica tree (shared by runtime, semantics, trees, targets)."""
    return synthetic_cell(synth_scene(plan, seed), codec)


# Cells that measure time, trajectories or storage skip the final map refinement: it changes none of
# their numbers but the renders and was most of each quick cell's time.
UNREFINED = {"mapping": {"final_iterations": 0}}
UNREFINED_TAG = "unrefined"


def room0_runtime_cell(plan: Plan, codec: str) -> Cell:
    return dataset_cell(
        ROOM0, "replica", plan.synth_resolution, plan.room0_frames, codec,
        tag=UNREFINED_TAG, overrides=UNREFINED,
    )  # fmt: skip


# ----- paper numbers (DESIGN.md section 4 and paper/hier-slam-pp.tex tables), never mixed with ours -------
# Table "Runtime on Replica/R0": tracking ms/iter, mapping ms/iter, tracking s/frame, mapping s/frame.
PAPER_RUNTIME = {
    "none": ("RTX 4090, w/o sem", 18.71, 22.93, 0.75, 1.38),
    "flat": ("L40S", 168.94, 204.25, 6.75, 12.26),
    "onehot": ("RTX 4090", 37.63, 194.78, 1.50, 11.69),
    "binary": ("RTX 4090", 31.22, 92.63, 1.25, 5.56),
}
# Table "Semantic performance mIoU (%) and Parameter usage (MB) on Replica" (average of 4 sequences).
PAPER_SEMANTICS = {"flat": (90.35, 2662.25), "onehot": (89.41, 927.50), "binary": (81.27, 591.75)}
# Code sizes the paper states: Hier-SLAM's Replica tree (102 classes) and the ScanNet tree (550 classes).
PAPER_ONEHOT_DIMS = {REPLICA_TREE: 26, SCANNET_TREE: 73}
# Table "Performance of different trees on Replica": mIoU, ATE RMSE, depth L1, PSNR, MS-SSIM, LPIPS.
PAPER_TREES = (
    ("Baseline (tree0)", 75.517, 0.292, 0.416, 35.885, 0.982, 0.057),
    ("Baseline (tree1)", 75.061, 0.280, 0.413, 35.792, 0.982, 0.057),
    ("Baseline (tree2)", 76.754, 0.302, 0.408, 35.825, 0.982, 0.058),
)
# Replica room0 (R0), Hier-SLAM++ one-hot: ATE (SplaTAM's mean-based definition), depth L1, PSNR, SSIM.
PAPER_ROOM0 = (0.24, 0.56, 32.76, 0.978)


# ----- running -------------------------------------------------------------------------------------------
@dataclass
class Section:
    title: str
    body: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    failed: int = 0


class Context:
    """What every section needs: the plan, the cell runner, the output folder and the machine info."""

    def __init__(self, plan: Plan, runner: CellRunner, render_json: Path | None = None) -> None:
        self.plan = plan
        self.runner = runner
        self.out = runner.out
        self.env = runner.environment
        self.render_json = render_json
        self.ran: list[str] = []
        self.reused: list[str] = []

    def run(self, cell: Cell, section: Section) -> CellResult | None:
        """The cell's result; None (with a note in the section) when it is skipped or fails."""
        try:
            result = self.runner.run(cell)
        except CellSkipped as exc:
            _note_once(section, f"{cell.name}: skipped ({exc.reason}).")
            return None
        except TreegenError as exc:
            section.failed += 1
            _note_once(section, f"{cell.name}: FAILED: {exc}")
            return None
        (self.reused if result.reused else self.ran).append(cell.name)
        return result

    def caption(self, resolution: str) -> str:
        return "_" + caption(self.env, resolution) + "_"


def _note_once(section: Section, note: str) -> None:
    if note not in section.notes:
        section.notes.append(note)


def fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def table(header: Iterable[str], rows: Iterable[Iterable[Any]]) -> list[str]:
    header = list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [str(cell) for cell in row]
        if len(cells) != len(header):  # a shifted row would put our numbers under a paper column
            raise ValueError(f"table row has {len(cells)} cells for {len(header)} columns: {cells}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def median_of(values: Iterable[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def mean_sd(values: Iterable[float | None], digits: int = 2) -> str:
    present = [v for v in values if v is not None]
    if not present:
        return "-"
    if len(present) == 1:
        return fmt(present[0], digits)
    return f"{fmt(statistics.fmean(present), digits)} ± {fmt(statistics.stdev(present), digits)}"


def bytes_per_gaussian(dim: int) -> int:
    """Parameter bytes of one Gaussian with a `dim`-channel embedding, as the map stores it."""
    return GaussianMap(dim, LearningRates(1.0, 1.0, 1.0, 1.0, 1.0)).bytes_per_gaussian()[0]


def codec_dims(tree: Tree) -> dict[str, int]:
    return {kind: build_codec(tree, kind).dim for kind in SEMANTIC_CODECS}


def save_plot(figure: Any, path: Path) -> str:
    """Save a matplotlib figure as PNG (atomically) and return the markdown image line."""
    temporary = path.with_name(f".{path.name}.tmp")
    figure.savefig(temporary, format="png", dpi=110, bbox_inches="tight")
    temporary.replace(path)
    return f"![{path.stem}]({path.name})"


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ----- 1. Runtime ----------------------------------------------------------------------------------------
def runtime_section(ctx: Context) -> Section:
    section = Section("Runtime")
    plan = ctx.plan
    scenes = {
        "synthetic": lambda codec: semantic_cell(plan, plan.seeds[0], codec),
        "Replica room0": lambda codec: room0_runtime_cell(plan, codec),
    }
    results: dict[tuple[str, str], list[CellResult]] = {}
    for scene, make in scenes.items():
        for repeat in range(plan.runtime_repeats):  # codecs alternate inside each repetition
            for codec in RUNTIME_CODECS:
                cell = make(codec)
                if repeat:
                    cell = _repeat(cell, repeat)
                result = ctx.run(cell, section)
                if result is not None:
                    results.setdefault((scene, codec), []).append(result)
    width, height = plan.synth_resolution
    section.body.append(ctx.caption(f"{width}x{height} (both scenes)"))
    section.body.append("")
    header = [
        "scene",
        "codec",
        "frames",
        "runs",
        "tracking ms/iter",
        "mapping ms/iter",
        "tracking s/frame",
        "mapping s/frame",
        "s/frame (median)",
        "iterations/frame (track/map)",
        "paper GPU",
        "paper tracking ms/iter",
        "paper mapping ms/iter",
        "paper tracking s/frame",
        "paper mapping s/frame",
    ]
    rows = []
    for (scene, codec), runs in results.items():
        metric = _median_metric(runs)
        breakdown = _median_breakdown(runs)
        paper = PAPER_RUNTIME[codec]
        rows.append(
            [
                scene,
                codec,
                runs[0].metrics["frames"],
                len(runs),
                fmt(metric("tracking_ms_per_iter"), 1),
                fmt(metric("mapping_ms_per_iter"), 1),
                fmt(breakdown("tracking_s_per_frame")),
                fmt(breakdown("mapping_s_per_frame")),
                fmt(metric("s_per_frame")),
                f"{fmt(breakdown('tracking_iters_per_frame'), 1)} / "
                f"{fmt(breakdown('mapping_iters_per_frame'), 1)}",
                paper[0],
                *(fmt(v) for v in paper[1:]),
            ]
        )
    section.body += table(header, rows)
    section.body += [
        "",
        "Medians over the runs; s/frame is the median wall time of one SLAM frame, tracking and mapping "
        "s/frame are their mean shares (per processed frame, the first frame included: it has no tracking "
        "and "
        f"{_first_frame_iterations()} mapping iterations). Paper: Hier-SLAM++ on Replica R0 at 1200x680 on "
        "the GPU named (its flat run did not fit an RTX 4090). Our tracking renders no semantic channels, so "
        "its cost is the same for every codec; the paper's one-hot tracking renders them.",
    ]
    if any(scene == "Replica room0" for scene, _ in results):
        section.body.append(
            "The room0 copy in the data folder has no semantic labels: its mapping optimises no semantic "
            "term, so its codec rows differ only in map size. room0 (1200x680) is resized to the same "
            "resolution as the synthetic room, anisotropically when the aspect ratios differ (fx != fy)."
        )
    if results:
        section.body += ["", _runtime_plot(results, ctx.out / "runtime.png")]
    return section


def _repeat(cell: Cell, repeat: int) -> Cell:
    return replace(cell, name=f"{cell.name}-rep{repeat}")


def _first_frame_iterations() -> int:
    from slam.config import SlamConfig

    return SlamConfig().mapping.first_frame_iterations


def _median_metric(runs: list[CellResult]) -> Callable[[str], float | None]:
    return lambda key: median_of(run.metrics.get(key) for run in runs)


def _median_breakdown(runs: list[CellResult]) -> Callable[[str], float | None]:
    return lambda key: median_of(run.breakdown.get(key) for run in runs)


def _runtime_plot(results: dict[tuple[str, str], list[CellResult]], path: Path) -> str:
    plt = pyplot()
    scenes = sorted({scene for scene, _ in results}, key=lambda s: s != "synthetic")
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for axis, key, label in zip(
        axes, ("tracking_ms_per_iter", "mapping_ms_per_iter"), ("tracking", "mapping"), strict=True
    ):
        for offset, scene in enumerate(scenes):
            values = [
                median_of(r.metrics.get(key) for r in results.get((scene, c), [])) for c in RUNTIME_CODECS
            ]
            positions = [i + 0.4 * offset for i in range(len(RUNTIME_CODECS))]
            axis.bar(positions, [v or 0.0 for v in values], width=0.4, label=scene)
        axis.set_xticks([i + 0.2 for i in range(len(RUNTIME_CODECS))], RUNTIME_CODECS)
        axis.set_ylabel(f"{label} ms / iteration")
        axis.legend()
    figure.suptitle("Runtime per iteration by semantic codec (ours, CPU)")
    line = save_plot(figure, path)
    plt.close(figure)
    return line


# ----- 2. Semantics and storage --------------------------------------------------------------------------
def semantics_section(ctx: Context) -> Section:
    section = Section("Semantics and storage")
    plan = ctx.plan
    results: dict[str, list[CellResult]] = {}
    for seed in plan.seeds:
        for codec in SEMANTIC_CODECS:
            result = ctx.run(semantic_cell(plan, seed, codec), section)
            if result is not None:
                results.setdefault(codec, []).append(result)
    width, height = plan.synth_resolution
    section.body.append(ctx.caption(f"{width}x{height}"))
    section.body.append("")
    tree = load_tree(trees_dir() / REPLICA_TREE)
    dims = codec_dims(tree)
    flat_mb = median_of(r.metrics["params_mb"] for r in results.get("flat", []))
    header = [
        "codec",
        "dims",
        "scenes (seeds)",
        "leaf mIoU %",
        "mIoU per level % (root first)",
        "map params MB",
        "MB / flat",
        "bytes/Gaussian",
        "Gaussians",
        "paper mIoU % (102 cls)",
        "paper Param MB",
        "paper MB / flat",
    ]
    rows = []
    for codec, runs in results.items():
        mb = median_of(r.metrics["params_mb"] for r in runs)
        levels = _level_means(runs)
        paper_miou, paper_mb = PAPER_SEMANTICS[codec]
        rows.append(
            [
                codec,
                dims[codec],
                ", ".join(str(r.cell.scene.seed) for r in runs),
                mean_sd(r.metrics.get("miou") for r in runs),
                " / ".join(fmt(v, 1) for v in levels),
                fmt(mb, 3),
                fmt(None if flat_mb is None or mb is None else mb / flat_mb, 3),
                bytes_per_gaussian(dims[codec]),
                int(median_of(r.metrics["gaussians"] for r in runs)),
                fmt(paper_miou),
                fmt(paper_mb),
                fmt(paper_mb / PAPER_SEMANTICS["flat"][1], 3),
            ]
        )
    section.body += table(header, rows)
    section.body += [
        "",
        f"Synthetic rooms (seeds {', '.join(map(str, plan.seeds))}, {plan.synth_frames} frames each) with "
        f"the shipped Replica tree ({len(tree.leaves())} classes, {tree_stats(tree).num_levels} levels). "
        "mIoU is Hier-SLAM's per-frame protocol (classes present in GT or prediction, mean over frames), "
        "mean ± standard deviation over the seeds. Decoding (`semantics.decode`, default path+decoder): "
        "one-hot and binary leaves are the arg-max of the tree-path log-likelihood plus the inter-level "
        "decoder's log-probabilities; flat has no decoder (arg-max of its logits). "
        "MB = 2**20 bytes of float32 map parameters. Paper: "
        "Replica average over 4 sequences, 1200x680, GPU, Hier-SLAM's tree of 102 classes.",
    ]
    if results:
        section.body += ["", _semantics_plot(results, ctx.out / "semantics.png")]
    return section


def _level_means(runs: list[CellResult]) -> list[float | None]:
    """Mean over the runs of each level's mIoU (root first); None for a level no run scored."""
    per_run = [r.metrics.get("miou_levels") or [] for r in runs]
    means = []
    for level in range(max((len(levels) for levels in per_run), default=0)):
        values = [levels[level] for levels in per_run if len(levels) > level and levels[level] is not None]
        means.append(statistics.fmean(values) if values else None)
    return means


def _semantics_plot(results: dict[str, list[CellResult]], path: Path) -> str:
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(6, 3.6))
    for codec, runs in results.items():
        levels = _level_means(runs)
        axis.plot(range(len(levels)), [v if v is not None else math.nan for v in levels], "o-", label=codec)
    axis.set_xlabel("tree level (0 = root, last = classes)")
    axis.set_ylabel("mIoU %")
    axis.set_title("Per-level mIoU on the synthetic rooms (ours)")
    axis.legend()
    line = save_plot(figure, path)
    plt.close(figure)
    return line


# ----- 3. Scaling with the number of classes -------------------------------------------------------------
def scaling_section(ctx: Context) -> Section:
    section = Section("Scaling with the number of classes")
    plan = ctx.plan
    trees = {
        REPLICA_TREE: load_tree(trees_dir() / REPLICA_TREE),
        SCANNET_TREE: load_tree(trees_dir() / SCANNET_TREE),
    }
    scannet_scene = synth_scene(plan, 0, plan.scaling_frames, classes="scannet.txt")
    measured: dict[tuple[str, str], CellResult] = {}
    for codec in SEMANTIC_CODECS:
        cells = {
            REPLICA_TREE: synthetic_cell(
                synth_scene(plan, 0, plan.scaling_frames), codec, tag=UNREFINED_TAG, overrides=UNREFINED
            ),
            SCANNET_TREE: synthetic_cell(
                scannet_scene, codec, tree=SCANNET_TREE, tag=f"scannet-tree-{UNREFINED_TAG}",
                overrides=UNREFINED,
            ),  # fmt: skip
        }
        for name, cell in cells.items():
            result = ctx.run(cell, section)
            if result is not None:
                measured[(name, codec)] = result
    points = _class_count_points(ctx, trees, section)
    width, height = plan.synth_resolution
    section.body.append(ctx.caption(f"{width}x{height}"))
    section.body.append("")
    header = [
        "tree",
        "classes",
        "codec",
        "semantic dims",
        "bytes/Gaussian",
        "map params MB",
        "mapping ms/iter",
        "Gaussians",
        "paper one-hot dims",
    ]
    rows = []
    for name, tree in trees.items():
        dims = codec_dims(tree)
        for codec in SEMANTIC_CODECS:
            result = measured.get((name, codec))
            metrics = result.metrics if result is not None else {}
            rows.append(
                [
                    name,
                    len(tree.leaves()),
                    codec,
                    dims[codec],
                    bytes_per_gaussian(dims[codec]),
                    fmt(metrics.get("params_mb"), 3),
                    fmt(metrics.get("mapping_ms_per_iter"), 1),
                    metrics.get("gaussians", "-"),
                    PAPER_ONEHOT_DIMS[name] if codec == "onehot" else "-",
                ]
            )
    section.body += table(header, rows)
    section.body += [
        "",
        f"Measured rows: {plan.scaling_frames}-frame synthetic rooms; the Replica tree on the Replica-class "
        "room, the ScanNet tree on a room generated with classes/scannet.txt (the two class lists use "
        "different label ids, so each tree is run on its own scene). Paper one-hot dims: Hier-SLAM's Replica "
        "tree (102 classes) and the paper's ScanNet tree (550); the paper could not run flat on ScanNet.",
        "",
        _scaling_plot(points, measured, trees, ctx.out / "scaling.png"),
        "",
        "Plot points: the codec sizes of offline-backend trees (`treegen build --llm offline`) for the first "
        f"{', '.join(map(str, plan.class_counts))} ScanNet classes plus the two shipped trees; dashed: a "
        "balanced 5-level tree (n_l = ceil(C^(1/5)) per level). Flat grows linearly with the classes, the "
        "hierarchical codes with the number of levels times a root of C (logarithmically for binary).",
    ]
    return section


def _class_count_points(ctx: Context, trees: dict[str, Tree], section: Section) -> list[dict[str, Any]]:
    """Codec sizes for trees of many sizes (no SLAM runs); each point is also a raw result line."""
    from treegen.llm.offline import OfflineBackend
    from treegen.pipeline import BuildOptions, build_tree
    from treegen.shapes import ProxyMeshEmbedder

    scannet = load_class_list(classes_dir() / "scannet.txt")
    sources: list[tuple[str, Tree]] = [(name, tree) for name, tree in trees.items()]
    for count in ctx.plan.class_counts:
        if count > len(scannet):
            section.notes.append(f"class count {count} exceeds the {len(scannet)} ScanNet classes; skipped")
            continue
        options = BuildOptions(name=f"scannet-first-{count}")
        tree, _ = build_tree(
            scannet[:count], OfflineBackend(), ProxyMeshEmbedder(), options, progress=lambda message: None
        )
        sources.append((f"offline, first {count} ScanNet classes", tree))
    points = []
    for source, tree in sources:
        dims = codec_dims(tree)
        point = {
            "source": source,
            "classes": len(tree.leaves()),
            "levels": tree_stats(tree).level_sizes,
            **dims,
        }
        ctx.runner.record("codec_size", **point)
        points.append(point)
    return points


def balanced_dims(classes: int, levels: int = 5) -> tuple[int, int]:
    """(one-hot dims, binary bits) of a balanced `levels`-level tree over `classes` classes."""
    branching = math.ceil(classes ** (1.0 / levels) - 1e-9)
    return levels * branching, levels * math.ceil(math.log2(branching)) if branching > 1 else 0


def _scaling_plot(
    points: list[dict[str, Any]],
    measured: dict[tuple[str, str], CellResult],
    trees: dict[str, Tree],
    path: Path,
) -> str:
    plt = pyplot()
    figure, (sizes, costs) = plt.subplots(1, 2, figsize=(11, 4))
    sweep = sorted({p["classes"] for p in points} | set(range(25, 3001, 25)))
    sizes.plot(sweep, sweep, "-", color="C0", label="flat (= classes)")
    sizes.plot(
        sweep, [balanced_dims(c)[0] for c in sweep], "--", color="C1", label="one-hot, balanced 5 levels"
    )
    sizes.plot(
        sweep, [balanced_dims(c)[1] for c in sweep], "--", color="C2", label="binary, balanced 5 levels"
    )
    ordered = sorted(points, key=lambda p: p["classes"])
    for codec, color in (("onehot", "C1"), ("binary", "C2")):
        sizes.plot(
            [p["classes"] for p in ordered],
            [p[codec] for p in ordered],
            "o",
            color=color,
            label=f"{codec}, offline/shipped trees",
        )
    sizes.set_xscale("log")
    sizes.set_yscale("log")
    sizes.set_xlabel("number of classes")
    sizes.set_ylabel("semantic channels per Gaussian")
    sizes.set_title("Code size vs classes")
    sizes.legend(fontsize=8)
    for codec, color in zip(SEMANTIC_CODECS, ("C0", "C1", "C2"), strict=True):
        xs, ys = [], []
        for name, tree in trees.items():
            result = measured.get((name, codec))
            if result is not None and result.metrics.get("mapping_ms_per_iter") is not None:
                xs.append(len(tree.leaves()))
                ys.append(result.metrics["mapping_ms_per_iter"])
        if xs:
            costs.plot(xs, ys, "o-", color=color, label=codec)
    costs.set_xlabel("number of classes (Replica tree, ScanNet tree)")
    costs.set_ylabel("mapping ms / iteration (measured)")
    costs.set_title("Mapping cost vs classes (ours, CPU)")
    if costs.get_legend_handles_labels()[0]:
        costs.legend()
    line = save_plot(figure, path)
    plt.close(figure)
    return line


# ----- 4. Tracking and reconstruction --------------------------------------------------------------------
TRACKING_HEADER = [
    "data",
    "method",
    "frames",
    "resolution",
    "ATE RMSE cm",
    "ATE mean cm",
    "ATE SplaTAM-style cm",
    "Sim(3) scale",
    "depth L1 cm",
    "PSNR dB",
    "SSIM",
    "s/frame",
    "paper ATE cm (SplaTAM-style)",
    "paper depth L1 cm",
    "paper PSNR dB",
    "paper SSIM",
]


def _our_tracking_row(data: str, method: str, result: CellResult, paper: tuple | None = None) -> list[str]:
    m = result.metrics
    return [
        data,
        method,
        m["frames"],
        m["resolution"],
        fmt(m.get("ate_rmse_cm"), 3),
        fmt(m.get("ate_mean_cm"), 3),
        fmt(m.get("ate_splatam_cm"), 3),
        fmt(m.get("ate_scale"), 3) if m.get("ate_alignment") == "sim3" else "-",
        fmt(m.get("depth_l1_cm"), 3),
        fmt(m.get("psnr")),
        fmt(m.get("ssim"), 3),
        fmt(m.get("s_per_frame")),
        *(("-",) * 4 if paper is None else (fmt(paper[0]), fmt(paper[1]), fmt(paper[2]), fmt(paper[3], 3))),
    ]


PAPER_TUM_MONO = (("fr1/desk", "6.20", "21.91"), ("fr2/xyz", "3.22", "24.67"))


def tracking_section(ctx: Context) -> Section:
    section = Section("Tracking and reconstruction")
    plan = ctx.plan
    rows = []
    seven = ctx.run(
        dataset_cell(
            SEVEN_SCENES, "7scenes", plan.seven_resolution, plan.seven_frames, "none",
            tag=UNREFINED_TAG, overrides=UNREFINED,
        ),
        section,
    )  # fmt: skip
    if seven is not None:
        rows.append(_our_tracking_row("7-Scenes redkitchen", "ours, codec none (RGB-D)", seven))
        rows += _open3d_rows(ctx, section)
    room0 = ctx.run(
        dataset_cell(
            ROOM0, "replica", plan.room0_resolution, plan.room0_tracking_frames, "onehot",
            tag=UNREFINED_TAG, overrides=UNREFINED,
        ),
        section,
    )  # fmt: skip
    if room0 is not None:
        rows.append(_our_tracking_row("Replica room0", "ours, codec onehot (RGB-D)", room0, PAPER_ROOM0))
    rows += _mono_rows(ctx, section)
    section.body.append(ctx.caption("per row"))
    section.body.append("")
    section.body += table(TRACKING_HEADER, rows)
    section.body += [
        "",
        "ATE RMSE and mean: camera centres after Umeyama alignment (SE(3) for RGB-D, Sim(3) for monocular). "
        'ATE SplaTAM-style: the mean-based number SplaTAM and Hier-SLAM print as "ATE RMSE", the one the '
        "paper's tables hold. Depth L1, PSNR and SSIM: the map after the last frame (no final refinement) "
        "rendered at every processed frame. "
        "Paper columns: Hier-SLAM++ one-hot on the whole room0 sequence at 1200x680 on a GPU (not the same "
        "frames).",
        "",
        "For orientation only, the paper's monocular Hier-SLAM++ (DUSt3R prior, GPU) on TUM RGB-D, which is "
        "not in the data folder here (our monocular rows use a simulated prior on other scenes):",
        "",
        *table(("paper: sequence", "paper: ATE RMSE cm", "paper: PSNR dB"), PAPER_TUM_MONO),
    ]
    return section


def open3d_baseline(
    runner: CellRunner, resolution: tuple[int, int], frames: str
) -> tuple[list[dict], list[str]]:
    """Open3D RGB-D odometry on 7-Scenes frames (benchmarks.seven_scenes, our run skipped: our side is a
    cell); returns its rows ({method, ate_rmse_cm, ate_mean_cm, s_per_frame_median, ...}) and notes saying
    why it did not run. Each row is recorded in results.jsonl ("kind": "baseline")."""
    if importlib.util.find_spec("benchmarks.seven_scenes") is None:
        return [], ["Open3D baseline: benchmarks.seven_scenes is not in this build; skipped."]
    if importlib.util.find_spec("open3d") is None:
        return [], [
            "Open3D baseline: open3d is not installed (`pip install open3d`; Debian also needs "
            "libusb-1.0-0); skipped."
        ]
    seven_scenes = importlib.import_module("benchmarks.seven_scenes")
    width, height = resolution
    out = runner.out / "open3d" / f"{SEVEN_SCENES}-{width}x{height}-{frames.replace(':', '-')}"
    args = seven_scenes.parse_args(
        ["--data", str(runner.data / SEVEN_SCENES), "--frames", frames, "--resolution", f"{width}x{height}",
         "--out", str(out), "--skip-ours", "--quiet"]
    )  # fmt: skip
    with contextlib.redirect_stdout(sys.stderr):
        document = seven_scenes.run_benchmark(args)
    notes = [
        f"Open3D baseline skipped: {why}" for who, why in document.get("skipped", {}).items() if who != "ours"
    ]
    for row in document["rows"]:
        runner.record(
            "baseline", data=SEVEN_SCENES, selection=frames, resolution=document["resolution"], **row
        )
    return document["rows"], notes


def _open3d_rows(ctx: Context, section: Section) -> list[list[str]]:
    try:
        rows, notes = open3d_baseline(ctx.runner, ctx.plan.seven_resolution, ctx.plan.seven_frames)
    except TreegenError as exc:
        section.failed += 1
        section.notes.append(f"Open3D baseline: FAILED: {exc}")
        return []
    section.notes += notes
    width, height = ctx.plan.seven_resolution
    return [
        [
            "7-Scenes redkitchen",
            row["method"],
            row["frames"],
            f"{width}x{height}",
            fmt(row.get("ate_rmse_cm"), 3),
            fmt(row.get("ate_mean_cm"), 3),
            fmt(row.get("ate_splatam_cm"), 3),
            *("-",) * 4,  # no Sim(3) scale, no map to render: no depth L1, PSNR, SSIM
            fmt(row.get("s_per_frame_median")),
            *("-",) * 4,
        ]
        for row in rows
    ]


def mono_cell(plan: Plan, correction: bool) -> Cell:
    scene = synth_scene(plan, 0, plan.mono_frames)
    tag = f"{mono_tag(correction)}-{UNREFINED_TAG}"
    return synthetic_cell(scene, "onehot", tag=tag, overrides={**mono_overrides(correction), **UNREFINED})


def _mono_rows(ctx: Context, section: Section) -> list[list[str]]:
    rows = []
    for correction in (True, False):
        result = ctx.run(mono_cell(ctx.plan, correction), section)
        if result is not None:
            method = f"ours mono, simulated prior, scale/shift correction {'on' if correction else 'off'}"
            rows.append(_our_tracking_row("synthetic room", method, result))
    return rows


# ----- 5. Tree ablation ----------------------------------------------------------------------------------
def trees_section(ctx: Context) -> Section:
    section = Section("Tree ablation")
    plan = ctx.plan
    tree_dir = ctx.out / "trees"
    variants: list[tuple[str, str | None, str, Tree]] = [
        ("shipped replica_v2 (curated)", None, "onehot", load_tree(trees_dir() / REPLICA_TREE))
    ]
    for variant in plan.tree_variants:
        path = _offline_replica_tree(tree_dir, variant)
        variants.append(
            (
                f"{variant.label} (offline, levels {variant.levels}, seed {variant.seed})",
                str(path),
                "onehot",
                load_tree(path),
            )
        )
    variants.append(("flat (degenerate one-level tree)", None, "flat", variants[0][3]))
    header = [
        "tree",
        "n_l",
        "codec dims",
        "leaf mIoU %",
        "ATE RMSE cm",
        "ATE SplaTAM-style cm",
        "depth L1 cm",
        "PSNR dB",
        "MS-SSIM",
        "runs",
    ]
    rows = []
    for label, tree_path, codec, tree in variants:
        runs = []
        for seed in plan.tree_seeds:
            tag = None if tree_path is None else Path(tree_path).stem
            cell = synthetic_cell(synth_scene(plan, seed), codec, tree=tree_path, tag=tag)
            result = ctx.run(cell, section)
            if result is not None:
                runs.append(result)
        if not runs:
            continue
        sizes = (
            "+".join(map(str, tree_stats(tree).level_sizes)) if codec != "flat" else str(len(tree.leaves()))
        )
        rows.append(
            [
                label,
                sizes,
                build_codec(tree, codec).dim,
                mean_sd(r.metrics.get("miou") for r in runs),
                *(
                    mean_sd((r.metrics.get(key) for r in runs), 3)
                    for key in ("ate_rmse_cm", "ate_splatam_cm", "depth_l1_cm")
                ),
                mean_sd(r.metrics.get("psnr") for r in runs),
                mean_sd((r.metrics.get("ms_ssim") for r in runs), 3),
                len(runs),
            ]
        )
    width, height = plan.synth_resolution
    section.body.append(ctx.caption(f"{width}x{height}"))
    section.body.append("")
    section.body += table(header, rows)
    section.body += [
        "",
        f"Same Replica classes, synthetic rooms of seeds {', '.join(map(str, plan.tree_seeds))} "
        f"({plan.synth_frames} frames); mean ± sd over the seeds. Offline trees are written to trees/ in "
        "this "
        "folder (rebuild: `treegen build --classes classes/replica.txt --llm offline --levels L --seed S`).",
        "",
        "Paper (separate table: other trees, Replica R0/R1/R2/Of0 at 1200x680 on a GPU, mean of two runs; "
        "LPIPS needs backbone weights, not run here):",
        "",
    ]
    section.body += table(
        ["paper tree", "mIoU %", "ATE RMSE cm", "depth L1 cm", "PSNR dB", "MS-SSIM", "LPIPS"],
        [[name, *(fmt(v, 3) for v in values)] for name, *values in PAPER_TREES],
    )
    return section


def _offline_replica_tree(folder: Path, variant: TreeVariant) -> Path:
    """Build (once) the offline-backend tree of the Replica classes for a variant; returns its path."""
    from treegen.llm.offline import OfflineBackend
    from treegen.pipeline import BuildOptions, build_tree, parse_levels
    from treegen.shapes import ProxyMeshEmbedder

    path = folder / f"{variant.label}.json"
    if path.is_file():
        return path.resolve()
    options = BuildOptions(levels=parse_levels(variant.levels), seed=variant.seed, name=variant.label)
    tree, _ = build_tree(
        load_class_list(classes_dir() / "replica.txt"),
        OfflineBackend(),
        ProxyMeshEmbedder(),
        options,
        progress=lambda message: None,
    )
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, tree.to_json())
    return path.resolve()


# ----- 6. Renderer ---------------------------------------------------------------------------------------
def renderer_section(ctx: Context) -> Section:
    from benchmarks import render

    section = Section("Renderer")
    plan = ctx.plan
    if ctx.render_json is not None:
        rows = [
            json.loads(line)
            for line in ctx.render_json.read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
        source = f"rows read from {ctx.render_json}"
    else:
        rows, source = _run_render_grid(plan, section)
    for row in rows:
        ctx.runner.record("render", **row)
    cells = sorted(
        {render.Cell(r["W"], r["H"], r["N"], r["C"]) for r in rows},
        key=lambda c: (c.width * c.height, c.n, c.features),
    )
    backends = [b for b in ("torch", "cpu", "gsplat") if any(r["backend"] == b for r in rows)]
    threads = sorted({r["threads"] for r in rows})
    section.body.append("_" + caption({**ctx.env, "threads": threads[0] if threads else 1}, "per row") + "_")
    section.body.append("")
    if rows:
        section.body += render.summary(rows, cells, backends).splitlines()
    section.body += [
        "",
        f"Forward and forward+backward medians per backend, each (cell, backend) in a fresh process "
        f"({source}). "
        "The whole grid: `python benchmarks/render.py` (docs/benchmarks.md).",
    ]
    return section


def _run_render_grid(plan: Plan, section: Section) -> tuple[list[dict[str, Any]], str]:
    command = [
        sys.executable,
        str(REPO / "benchmarks" / "render.py"),
        "--threads",
        str(torch.get_num_threads()),
        "--budget-s",
        str(plan.render_budget_s),
    ]
    if plan.render_cells:
        command += ["--cells", ",".join(plan.render_cells)]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    rows = [json.loads(line) for line in completed.stdout.splitlines() if line.startswith("{")]
    if completed.returncode != 0 or not rows:
        section.failed += 1
        tail = "\n".join(completed.stderr.strip().splitlines()[-5:])
        section.notes.append(f"benchmarks/render.py failed (exit {completed.returncode}): {tail}")
    return rows, "`" + " ".join(
        shlex.quote(Path(c).name if i == 1 else c) for i, c in enumerate(command[1:], 1)
    ) + "`"


# ----- the report ----------------------------------------------------------------------------------------
SECTIONS: dict[str, Callable[[Context], Section]] = {
    "runtime": runtime_section,
    "semantics": semantics_section,
    "scaling": scaling_section,
    "tracking": tracking_section,
    "trees": trees_section,
    "renderer": renderer_section,
}


def not_run_here() -> list[str]:
    """What the paper reports that this report cannot run on this machine, each with the reason."""
    items = []
    if importlib.util.find_spec("lpips") is None:
        items.append(
            "LPIPS: the optional `lpips` package and its backbone weights are not installed (never "
            "downloaded); every LPIPS value is omitted."
        )
    else:
        items.append(
            "LPIPS: computed only where its backbone weights are already present (metrics.json null "
            "otherwise); not in these tables."
        )
    if not torch.cuda.is_available():
        items.append("GPU runtimes (RTX 4090 / L40S in the paper): no CUDA device here; our numbers are CPU.")
    items += [
        "Full ScanNet (6 scenes, 550 classes) and the paper's ScanNet ATE table: no ScanNet sequences here; "
        "the "
        "ScanNet tree runs on a synthetic room with ScanNet classes instead.",
        "Replica at 1200x680 over all 8 sequences (2000 frames each) with semantic labels: the data folder "
        "holds room0, 20 frames, without labels; Replica mIoU is measured on synthetic rooms.",
        "TUM RGB-D sequences (ATE tables, monocular table with a DUSt3R prior): only TUM trajectories are "
        "here, "
        "not images; monocular rows use a simulated depth prior on the synthetic room when available.",
        "The paper's subset-class mIoU protocol (SGS-SLAM's) is not reported; all mIoU here is over all "
        "classes.",
    ]
    return items


def render_report(ctx: Context, sections: list[Section], command: str, elapsed_s: float) -> str:
    plan, env = ctx.plan, ctx.env
    lines = [
        f"# Hier-SLAM++ benchmark report ({plan.name} suite)",
        "",
        f"- Command: `{command}`",
        f"- Commit: {env.get('commit') or 'unknown'}{' (with local changes)' if env.get('dirty') else ''}",
        f"- Date: {env['date']}; machine: {env['machine']}; torch {env['torch']}; Python {env['python']}",
        f"- Threads: {torch.get_num_threads()}; renderer backend: {env['backend']}",
        f"- Plan: synthetic rooms {plan.synth_resolution[0]}x{plan.synth_resolution[1]}, {plan.synth_frames} "
        f"frames, seeds {', '.join(map(str, plan.seeds))}; room0 frames {plan.room0_frames} (runtime) / "
        f"{plan.room0_tracking_frames} at {plan.room0_resolution[0]}x{plan.room0_resolution[1]} (tracking); "
        f"7-Scenes frames {plan.seven_frames} at {plan.seven_resolution[0]}x{plan.seven_resolution[1]}; "
        f"scaling {plan.scaling_frames} frames; monocular {plan.mono_frames} frames; runtime repetitions "
        f"{plan.runtime_repeats}",
        f"- Cells: {len(ctx.ran)} run now, {len(set(ctx.reused))} reused (finished earlier in this folder "
        "or in this invocation); "
        f"wall time of this invocation {elapsed_s / 60:.1f} min",
        "- Raw results: results.jsonl (one JSON object per line); runs: cells/<name>/ (config.yaml repeats "
        "a run with `slam run --config cells/<name>/config.yaml`)",
        "",
    ]
    for section in sections:
        lines += [f"## {section.title}", "", *section.body]
        if section.notes:
            lines += ["", "Notes:", "", *(f"- {note}" for note in section.notes)]
        lines.append("")
    lines += ["## Not run here", "", *(f"- {item}" for item in not_run_here()), ""]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__.split("\n")[0])
    parser.add_argument("--suite", choices=("quick", "full"), required=True, help="quick (<= 20 min) or full")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="report folder (resumable)")
    parser.add_argument(
        "--only",
        type=lambda s: s.split(","),
        default=None,
        metavar="SECTION,...",
        help=f"run only these sections: {', '.join(SECTIONS)}",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument(
        "--render-json",
        type=Path,
        default=None,
        metavar="FILE",
        help="summarise these benchmarks/render.py JSON lines instead of running its grid",
    )
    parser.add_argument("--progress", action="store_true", help="progress bars of the SLAM runs")
    parser.add_argument("--scale", choices=tuple(PLANS), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    unknown = sorted(set(args.only or ()) - set(SECTIONS))
    if unknown:
        parser.error(f"--only: unknown section(s) {', '.join(unknown)} (known: {', '.join(SECTIONS)})")
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    if args.render_json is not None and not args.render_json.is_file():
        parser.error(f"--render-json {args.render_json}: no such file")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # the renderer grid's subprocesses
    plan = PLANS[args.scale or args.suite]
    started = time.perf_counter()
    runner = CellRunner(args.out, progress=args.progress)
    ctx = Context(plan, runner, args.render_json)
    command = "python -m benchmarks.report " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    sections = []
    try:
        for key, build in SECTIONS.items():
            if args.only is None or key in args.only:
                print(
                    f"benchmarks.report: section {key} ({time.perf_counter() - started:.0f} s)",
                    file=sys.stderr,
                )
                sections.append(build(ctx))
    except KeyboardInterrupt:
        print("benchmarks.report: interrupted; re-run the same command to continue", file=sys.stderr)
        return INTERRUPTED_EXIT
    text = render_report(ctx, sections, command, time.perf_counter() - started)
    atomic_write_text(args.out / REPORT, text)
    failed = sum(section.failed for section in sections)
    print(f"benchmarks.report: wrote {args.out / REPORT} ({short_commit(ctx.env)}; {failed} failure(s))")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
