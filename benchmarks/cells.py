"""Cells: named, resumable SLAM runs shared by the report and the target checks.

    runner = CellRunner(Path("outputs/report"))
    cell = synthetic_cell(SynthScene(seed=0, frames=20), codec="onehot")
    result = runner.run(cell)        # runs into outputs/report/cells/<cell.name>/, or reuses a finished run
    result.metrics["ate_rmse_cm"], result.breakdown["mapping_s_per_frame"]

A cell is a preset plus config overrides plus run settings (data, resolution, frames, tree). Its run goes to
`DIR/cells/<name>/` through `slam.runner.execute_run`:
- a finished cell (metrics.json present and config.yaml equal to what the cell resolves to) is not re-run;
- a cell with a checkpoint but no metrics.json is resumed;
- a cell folder made with other settings is an error listing the differences (a name means one run).
Synthetic scenes are generated once into `DIR/scenes/<scene.name>/` and shared by every cell on them. Real
data is looked up in `slam.paths.data_root()` (`$HIERSLAM_DATA`); a missing dataset raises `CellSkipped`.

Every completed run appends one JSON line to `DIR/results.jsonl`: {"kind": "cell", "cell", "preset",
"settings", "overrides", "metrics", "breakdown", "elapsed_s", "machine", "threads", "backend", "commit",
"dirty", "date", ...} (see `benchmarks.machine.environment`). Other raw results (renderer rows, baselines,
codec sizes) go to the same file with their own "kind" through `CellRunner.record`.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from benchmarks.machine import environment
from slam.config import SlamConfig, override, read_yaml, to_dict
from slam.data import detect_format
from slam.paths import data_root
from slam.runner import (
    CHECKPOINT,
    CONFIG,
    INTERRUPTED_EXIT,
    MACHINE_KEYS,
    METRICS,
    RunSettings,
    execute_run,
    load_run_config,
    resolve_preset,
    resolve_tree,
)
from slam.synth import SynthConfig, write_scene
from treegen.errors import TreegenError
from treegen.resources import classes_dir

RESULTS = "results.jsonl"
CELLS_DIR = "cells"
SCENES_DIR = "scenes"
SYNTHETIC_PRESET = "synthetic"
# run: keys that change what a run computes (checkpoint_every only changes how often it is saved).
IDENTITY_RUN_KEYS = ("data", "format", "resolution", "frames", "tree", "eval_every")


class CellError(TreegenError):
    """A cell that cannot run as described (a folder from other settings, an interrupted run)."""


class CellInterrupted(KeyboardInterrupt):
    """Ctrl-C during a cell: its checkpoint is saved and the next invocation resumes it."""


class CellSkipped(Exception):
    """A cell whose inputs are not on this machine (real data, an optional feature); `reason` says which."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SynthScene:
    """A generated room (`slam.synth`): seed, frame count, size and class list (None: Replica's)."""

    seed: int = 0
    frames: int = 20
    resolution: tuple[int, int] = (160, 120)
    classes: str | None = None
    """Class list file name in classes/ (e.g. "scannet.txt") or a path; None: the shipped Replica list."""

    @property
    def name(self) -> str:
        width, height = self.resolution
        tag = "" if self.classes is None else f"-{Path(self.classes).stem}"
        return f"synth{tag}-s{self.seed}-{width}x{height}-{self.frames}f"

    def class_list(self) -> Path | None:
        if self.classes is None:
            return None
        path = Path(self.classes)
        return path if path.is_file() else classes_dir() / self.classes

    def ensure(self, root: Path, progress: bool = False) -> Path:
        """The scene folder under `root`, generated unless a complete one (scene.json) is already there."""
        folder = root / self.name
        if not (folder / "scene.json").is_file():
            config = SynthConfig(self.seed, self.frames, self.resolution, self.class_list())
            write_scene(folder, config, overwrite=True, progress=progress)
        return folder.resolve()


@dataclass(frozen=True)
class Cell:
    """One named SLAM run: a preset, SlamConfig overrides and the run settings that differ from it."""

    name: str
    preset: str
    scene: SynthScene | None = None
    """A generated scene (then `dataset` is None)."""
    dataset: str | None = None
    """A folder of the real-data root, e.g. "replica-room0"."""
    resolution: tuple[int, int] | None = None
    frames: str | None = None
    tree: str | None = None
    """Tree file or shipped tree name; None: the preset's."""
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.scene is None) == (self.dataset is None):
            raise ValueError(f"cell {self.name!r}: give exactly one of scene and dataset")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"cell name {self.name!r} must be a plain folder name")


def synthetic_cell(
    scene: SynthScene,
    codec: str,
    *,
    tree: str | None = None,
    tag: str | None = None,
    overrides: dict[str, Any] | None = None,
) -> Cell:
    """A cell on a generated scene with the `synthetic` preset (which the Replica-layout scene would not
    auto-select). `tag` names what `tree`/`overrides` change, so different settings get different names."""
    changes = {"semantics": {"codec": codec}, **(overrides or {})}
    name = f"{scene.name}-{codec}" + (f"-{tag}" if tag else "")
    return Cell(
        name, SYNTHETIC_PRESET, scene=scene, resolution=scene.resolution, tree=tree, overrides=changes
    )


def mono_overrides(correction: bool = True, source: str = "simulated") -> dict[str, Any]:
    """SlamConfig overrides of a monocular run with a depth prior (scale/shift correction on or off)."""
    return {"mode": "mono", "mono": {"prior": {"source": source}, "correction": correction}}


def mono_tag(correction: bool) -> str:
    return "mono-corrected" if correction else "mono-uncorrected"


def dataset_cell(
    dataset: str,
    preset: str,
    resolution: tuple[int, int],
    frames: str,
    codec: str,
    *,
    tag: str | None = None,
    overrides: dict[str, Any] | None = None,
) -> Cell:
    """A cell on a real sequence of the data root, `frames` as START:END[:STEP]."""
    width, height = resolution
    span = frames.replace(":", "-")
    name = f"{dataset}-{width}x{height}-{span}-{codec}" + (f"-{tag}" if tag else "")
    changes = {"semantics": {"codec": codec}, **(overrides or {})}
    return Cell(name, preset, dataset=dataset, resolution=resolution, frames=frames, overrides=changes)


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    metrics: dict[str, Any]
    breakdown: dict[str, float | None]
    """Tracking/mapping seconds and iterations per frame (`timing_breakdown`)."""
    reused: bool
    folder: Path


def timing_breakdown(metrics: dict[str, Any]) -> dict[str, float | None]:
    """Tracking and mapping seconds per processed frame (the first frame has no tracking), from a run's
    ms per iteration and iterations per frame; None where the run did not report them."""
    out: dict[str, float | None] = {}
    for stage in ("tracking", "mapping"):
        per_iteration = metrics.get(f"{stage}_ms_per_iter")
        iterations = metrics.get(f"{stage}_iters_per_frame")
        out[f"{stage}_iters_per_frame"] = iterations
        out[f"{stage}_s_per_frame"] = (
            None if per_iteration is None or iterations is None else per_iteration * iterations / 1000.0
        )
    return out


class CellRunner:
    """Runs cells into `out/cells/`, reusing finished ones, and records raw results in `out/results.jsonl`."""

    def __init__(self, out: Path, *, progress: bool = False, data: Path | None = None) -> None:
        self.out = Path(out)
        self.progress = progress
        self.data = data_root() if data is None else Path(data)
        self.environment = environment()

    @property
    def results_path(self) -> Path:
        return self.out / RESULTS

    def folder(self, cell: Cell) -> Path:
        return self.out / CELLS_DIR / cell.name

    def resolve(self, cell: Cell) -> tuple[SlamConfig, RunSettings]:
        """The config and settings the cell runs with (the scene is generated if needed)."""
        config, section = load_run_config(resolve_preset(cell.preset))
        config = override(config, cell.overrides)
        if cell.scene is not None:
            data = cell.scene.ensure(self.out / SCENES_DIR, self.progress)
        else:
            data = (self.data / cell.dataset).resolve()
            if not data.is_dir():
                raise CellSkipped(f"dataset {cell.dataset} not found in {self.data} (set HIERSLAM_DATA)")
        settings = RunSettings.from_section(
            section,
            data=data,
            resolution=cell.resolution,
            frames=cell.frames,
            tree=None if cell.tree is None else resolve_tree(cell.tree),
        )
        if settings.format == "auto":
            settings = replace(settings, format=detect_format(data))
        return config, settings

    def run(self, cell: Cell) -> CellResult:
        """Run the cell, resume it, or reuse its finished run; raises CellSkipped when inputs are absent."""
        config, settings = self.resolve(cell)
        folder = self.folder(cell)
        problems = _mismatches(folder / CONFIG, config, settings)
        if problems:
            raise CellError(
                f"{folder} holds a run with other settings than cell {cell.name!r}:\n  "
                + "\n  ".join(problems)
                + "\nremove that folder or use another --out"
            )
        if (folder / METRICS).is_file() and (folder / CONFIG).is_file():
            metrics = _read_json(folder / METRICS)
            return CellResult(cell, metrics, timing_breakdown(metrics), True, folder)
        started = time.perf_counter()
        resume = (folder / CHECKPOINT).is_file()
        with contextlib.redirect_stdout(sys.stderr):  # the run's summary is progress; stdout is the caller's
            code = execute_run(config, settings, folder, resume=resume, progress=self.progress)
        if code == INTERRUPTED_EXIT:
            raise CellInterrupted(f"cell {cell.name} was interrupted; its checkpoint resumes on the next run")
        metrics = _read_json(folder / METRICS)
        result = CellResult(cell, metrics, timing_breakdown(metrics), False, folder)
        self.record(
            "cell",
            cell=cell.name,
            preset=cell.preset,
            settings=settings.to_section(),
            overrides=cell.overrides,
            metrics=result.metrics,
            breakdown=result.breakdown,
            resumed=resume,
            elapsed_s=time.perf_counter() - started,
        )
        return result

    def record(self, kind: str, **values: Any) -> dict[str, Any]:
        """Append one raw result line {"kind", ...values, ...machine/commit/date} to results.jsonl; a value
        named like an environment key (a renderer row's own "backend" and "threads") keeps its value."""
        environment = {**self.environment, "threads": torch.get_num_threads()}
        line = {"kind": kind, **values, **{k: v for k, v in environment.items() if k not in values}}
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.results_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(line, allow_nan=False, sort_keys=False) + "\n")
        return line


def read_results(path: Path) -> list[dict[str, Any]]:
    """The lines of a results.jsonl; a broken line is an error naming file and line."""
    records = []
    for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not text.strip():
            continue
        try:
            records.append(json.loads(text))
        except ValueError as exc:
            raise CellError(f"{path}:{number}: not a JSON line ({exc})") from None
    return records


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CellError(f"cannot read {path}: {exc}") from None


def _mismatches(saved_path: Path, config: SlamConfig, settings: RunSettings) -> list[str]:
    """How the run in a cell folder (its config.yaml) differs from what the cell resolves to."""
    if not saved_path.is_file():
        return []
    saved = read_yaml(saved_path)
    if not isinstance(saved, dict):
        return [f"{saved_path} is not a run config"]
    saved_run = saved.pop("run", None) or {}
    wanted_run = settings.to_section()
    problems = [
        f"run.{key}: folder {saved_run.get(key)!r}, cell {wanted_run[key]!r}"
        for key in IDENTITY_RUN_KEYS
        if saved_run.get(key) != wanted_run[key]
    ]
    problems += [
        f"{key}: folder {old!r}, cell {new!r}"
        for key, old, new in _differences(saved, to_dict(config))
        if key not in MACHINE_KEYS
    ]
    return problems


def _differences(old: dict, new: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """Differing key paths (a key only one side has differs too: a folder written by code without a config
    key cannot be assumed to have behaved as today's default)."""
    out = []
    for key in sorted(set(old) | set(new), key=str):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif key not in old or key not in new or a != b:
            out.append((prefix + str(key), a, b))
    return out
