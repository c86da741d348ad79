"""One complete SLAM run into an output folder, with checkpoints, resume and the final outputs.

    config, section = load_run_config("configs/replica.yaml")        # SlamConfig + the `run:` section
    settings = RunSettings.from_section(section, data=Path("data/room0"))
    code = execute_run(config, settings, Path("outputs/room0"), resume=False)

The output folder receives `config.yaml` at the start, `checkpoint.pt` (and a partial `trajectory.txt`)
every `checkpoint_every` frames and on Ctrl-C, and at the end `trajectory.txt`, `map.ply`, `renders/`,
`trajectory.png`, with loop closure on `loops.json` (every verified or rejected loop candidate, see
`loops_document`), the final checkpoint and, last, `metrics.json`: its presence marks a finished run.

A preset or config file is a partial `SlamConfig` (see slam/config.py) plus an optional `run:` section for
what SlamConfig has no place for (RUN_KEYS). `config.yaml` of a run is such a file, so
`slam run --config DIR/config.yaml` repeats a run.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import shutil
import signal
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import yaml
from tqdm import tqdm

from slam.config import ConfigError, SlamConfig, override, read_yaml, to_dict
from slam.data import Sequence, open_sequence, parse_frames, parse_resolution
from slam.evaluation import evaluate
from slam.export.ply import write_ply
from slam.metrics.trajectory import write_tum
from slam.paths import (
    MARKER,
    claim_folder,
    content_sha256,
    data_fingerprint,
    has_entries,
    read_marker,
    settings_sha256,
    write_marker,
)
from slam.pipeline import FramePipeline
from slam.priors import open_depth_prior
from slam.resources import check_backend, check_device, check_resolution, configs_dir, preset_names
from slam.semantics import SemanticCodec, build_codec
from slam.synth import SynthConfig, write_scene
from slam.synth.writer import SYNTH_COMMAND
from slam.system import FrameResult, SlamSystem, progress_text
from slam.timing import Stopwatch, add_sections
from slam.visualize import default_render_frames, write_renders, write_trajectory_plot
from treegen.atomic import atomic_write_bytes, atomic_write_text
from treegen.errors import TreegenError
from treegen.model import Tree, load_tree
from treegen.resources import trees_dir

log = logging.getLogger("slam.runner")

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.json"
CONFIG = "config.yaml"
TRAJECTORY = "trajectory.txt"
LOOPS = "loops.json"
SCENE_DIR = "scene"  # where the synthetic scene goes when no --data is given
EXTENSION_DIR = ".extension"  # an extension of a finished run is written here, then moved into OUT
RUN_COMMAND = "slam run"
SYNTHETIC_PRESET = "synthetic"
# Preset used when --config is absent, by detected dataset format ("folder": the SlamConfig defaults).
PRESET_BY_FORMAT = {"replica": "replica", "tum": "tum", "scannet": "scannet", "7scenes": "7scenes"}
RUN_KEYS = (
    "data", "format", "resolution", "frames", "tree", "synthetic_frames", "checkpoint_every", "eval_every",
    "concurrent",
)  # fmt: skip
# Settings that may change between a run and its resume: they do not change the computed result.
MACHINE_KEYS = ("backend", "device")
# run: keys that make a run the same run (frames may grow; checkpoint_every, eval_every may change).
SAME_RUN_KEYS = ("format", "resolution", "synthetic_frames", "concurrent")
INTERRUPTED_EXIT = 130
CHECKPOINT_KEYS = ("config", "data", "tree", "codec", "frames_done", "timing")
REFINED = "refined"  # checkpoint entry: SlamSystem.refined_state() after the final refinement


class RunError(TreegenError):
    """A run that cannot start or continue (bad settings, a mismatched checkpoint, a diverged frame)."""


@dataclass(frozen=True)
class RunSettings:
    """What a run needs besides the SlamConfig (the `run:` section of a config file)."""

    data: Path | None = None
    """Sequence folder; None: generate the synthetic room into OUT/scene/."""
    format: str = "auto"
    resolution: tuple[int, int] | None = None
    """Processing resolution (width, height); None keeps the dataset's own."""
    frames: str | None = None
    """START:END[:STEP] over the dataset's frame indices (Python slice, END exclusive); None: all."""
    tree: Path = field(default_factory=lambda: trees_dir() / "replica_v2.json")
    synthetic_frames: int = 50
    """Frames of the generated scene when `data` is None."""
    checkpoint_every: int = 10
    eval_every: int = 1
    """Evaluate the final map at every k-th processed frame."""
    concurrent: bool | None = None
    """Track each frame on a second core while the previous one is mapped (slam.pipeline); None: when the
    machine has two or more cores. Reproducible, but not equal to the sequential result."""

    def __post_init__(self) -> None:
        if self.concurrent is not None and not isinstance(self.concurrent, bool):
            raise ConfigError(f"run.concurrent must be true, false or null, got {self.concurrent!r}")
        for name in ("synthetic_frames", "checkpoint_every", "eval_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"run.{name} must be a positive integer, got {value!r}")
        if self.frames is not None:
            parse_frames(self.frames)

    @classmethod
    def from_section(cls, section: dict[str, Any], **changes: Any) -> RunSettings:
        """Settings from a `run:` section (strings as written in YAML), then `changes` (None = keep)."""
        values: dict[str, Any] = {}
        for key, value in section.items():
            if value is None:
                continue
            if key in ("data", "tree"):
                values[key] = Path(value) if key == "data" else resolve_tree(str(value))
            elif key == "resolution":
                values[key] = parse_resolution(str(value))
            elif key in ("format", "frames"):
                values[key] = str(value)
            else:
                values[key] = value
        values.update({key: value for key, value in changes.items() if value is not None})
        return cls(**values)

    def resolved(self) -> RunSettings:
        """`concurrent` decided for this machine."""
        if self.concurrent is not None:
            return self
        return replace(self, concurrent=(os.cpu_count() or 1) >= 2)

    def to_section(self) -> dict[str, Any]:
        """The YAML-safe `run:` section."""
        section = asdict(self)
        section["data"] = None if self.data is None else str(self.data)
        section["tree"] = str(self.tree)
        section["resolution"] = None if self.resolution is None else "{}x{}".format(*self.resolution)
        return section


@dataclass
class RunTiming:
    """Per-frame timings accumulated over all sessions of a run (kept in the checkpoint)."""

    frame_seconds: list[float] = field(default_factory=list)
    tracking_seconds: float = 0.0
    tracking_iterations: int = 0
    mapping_seconds: float = 0.0
    mapping_iterations: int = 0
    refine_seconds: float = 0.0  # the final refinement (slam.system.SlamSystem.refine)
    refine_iterations: int = 0
    sections: dict[str, float] = field(default_factory=dict)  # seconds by slam.timing.SECTIONS
    loop_seconds: float = 0.0  # wall time of the frame loop (below the sum of frames when concurrent)

    def add(self, result: FrameResult) -> None:
        self.frame_seconds.append(result.seconds)
        self.sections = add_sections(self.sections, result.sections)
        if result.tracking is not None:
            self.tracking_seconds += result.tracking.seconds
            self.tracking_iterations += result.tracking.iterations
        if result.mapping is not None:
            self.mapping_seconds += result.mapping.seconds
            self.mapping_iterations += result.mapping.iterations

    def summary(self) -> dict[str, float | None]:
        """Flat timing metrics: ms per tracking/mapping iteration, iterations per frame, median s per frame,
        the final refinement, SLAM wall time (frames + refinement)."""
        frames = len(self.frame_seconds)
        return {
            "tracking_ms_per_iter": _per_iteration(self.tracking_seconds, self.tracking_iterations),
            "mapping_ms_per_iter": _per_iteration(self.mapping_seconds, self.mapping_iterations),
            "tracking_iters_per_frame": self.tracking_iterations / frames if frames else None,
            "mapping_iters_per_frame": self.mapping_iterations / frames if frames else None,
            "s_per_frame": statistics.median(self.frame_seconds) if self.frame_seconds else None,
            "wall_s_per_frame": self.loop_seconds / frames if frames else None,
            "refine_iterations": self.refine_iterations,
            "refine_s": self.refine_seconds,
            "wall_s": self.loop_seconds + self.refine_seconds,
            "time_s": add_sections(self.sections, {"refine": self.refine_seconds}),
        }


def _per_iteration(seconds: float, iterations: int) -> float | None:
    return 1000.0 * seconds / iterations if iterations else None


# ----- config files ----------------------------------------------------------------------------------------
def resolve_preset(name_or_path: str) -> Path:
    """A config file path, or the shipped preset of that name (`replica`, `tum_full`, ...)."""
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    shipped = configs_dir() / f"{name_or_path}.yaml"
    if "/" not in name_or_path and shipped.is_file():
        return shipped
    raise ConfigError(
        f"config {name_or_path!r} is neither a file nor a shipped preset ({', '.join(preset_names())})"
    )


def resolve_tree(name_or_path: str) -> Path:
    """A tree file path, or a file of the shipped trees/ folder (`replica_v2.json`)."""
    path = Path(name_or_path).expanduser()
    if path.exists() or "/" in name_or_path:
        return path.resolve()
    return trees_dir() / name_or_path


def load_run_config(path: Path) -> tuple[SlamConfig, dict[str, Any]]:
    """SlamConfig (defaults overridden by the file) and the file's `run:` section (validated keys)."""
    data = read_yaml(path)
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    section = data.pop("run", None) or {}
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: the run: section must be a mapping, got {type(section).__name__}")
    unknown = sorted(set(section) - set(RUN_KEYS), key=str)
    if unknown:
        raise ConfigError(f"{path}: unknown key run.{unknown[0]} (known keys of run: {', '.join(RUN_KEYS)})")
    try:
        return override(SlamConfig(), data), section
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def save_run_config(path: Path, config: SlamConfig, settings: RunSettings) -> None:
    """The resolved config: every SlamConfig key plus the `run:` section (readable by load_run_config)."""
    document = {**to_dict(config), "run": settings.to_section()}
    atomic_write_text(path, yaml.safe_dump(document, sort_keys=False))


# ----- the run ---------------------------------------------------------------------------------------------
def execute_run(
    config: SlamConfig,
    settings: RunSettings,
    out: Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> int:
    """Run (or continue) SLAM into `out`; returns the exit code (0 done, 130 interrupted by Ctrl-C).

    `out` must be new, empty or a folder of `slam run` (its MARKER); `overwrite` allows any folder. An
    extension of a finished run (--resume with more frames) is written into OUT/.extension and moved into
    `out` only when it is complete. Raises RunError (or another TreegenError from the data, tree or SLAM
    system) for user errors; on a failed frame the last good checkpoint stays in place.
    """
    settings = settings.resolved()
    _preflight(config, settings.resolution)
    marker = _claim_output(out, resume, overwrite)
    if settings.data is None:
        settings = replace(settings, data=_synthetic_scene(out / SCENE_DIR, config, settings, progress))
    sequence = open_sequence(settings.data, settings.format, settings.resolution, settings.frames)
    settings = replace(settings, data=Path(settings.data).resolve(), format=sequence.format)
    check_resolution(sequence.camera.width, sequence.camera.height, config.max_gaussians, config.device)
    tree = None if config.semantics.codec == "none" else load_tree(settings.tree)
    codec = build_codec(tree, config.semantics.codec)
    identity = run_marker(config, settings, tree)
    prior = None
    if config.mode == "mono":
        prior = open_depth_prior(config.mono.prior, sequence, seed=config.seed, device=config.device)
        log.info("monocular run, depth prior: %s", prior.describe())
    system = SlamSystem(config, sequence.camera, codec, depth_prior=prior)
    timing = RunTiming()
    state = _resume_state(out) if resume else None
    if state is None:
        write_marker(out, identity)
    else:
        _check_resumable(state, config, settings, sequence)
        _check_same_run(marker or {}, identity)
        system.load_state_dict(system_state(state, system))
        timing = RunTiming(**state["timing"])
        if (out / METRICS).exists() and system.frames_processed == len(sequence):
            print(f"{out}: the run is already finished ({len(sequence)} frames); nothing to do")
            return 0
    # A finished run stays as it is until its extension is complete.
    work = out / EXTENSION_DIR if (out / METRICS).exists() else out
    try:
        code = _run_into(work, system, sequence, codec, settings, timing, progress)
    except TreegenError as exc:
        if work == out:
            raise
        raise RunError(f"{exc}\nthe finished run in {out} is unchanged") from None
    if code == 0 and work != out:
        _promote(work, out)
    return code


def _run_into(
    work: Path,
    system: SlamSystem,
    sequence: Sequence,
    codec: SemanticCodec,
    settings: RunSettings,
    timing: RunTiming,
    progress: bool,
) -> int:
    """The frames, the refinement and the outputs, all written into `work`."""
    save_run_config(work / CONFIG, system.config, settings)
    if not _process_frames(system, sequence, settings, timing, work, progress):
        return INTERRUPTED_EXIT
    if not _refine(system, sequence, timing, work, progress):
        return INTERRUPTED_EXIT
    metrics = _write_outputs(system, sequence, codec, settings, timing, work)
    print(format_summary(metrics))
    return 0


def _preflight(config: SlamConfig, resolution: tuple[int, int] | None) -> None:
    """What can be checked before any data is read: the device, the renderer and the asked resolution."""
    check_device(config.device)
    check_backend(config.backend, config.device)
    if resolution is not None:
        check_resolution(*resolution, config.max_gaussians, config.device)


def _claim_output(out: Path, resume: bool, overwrite: bool) -> dict[str, Any] | None:
    """Make `out` this run's folder; the marker of the run there when it continues one, else None."""
    marker = claim_folder(out, RUN_COMMAND, overwrite=overwrite)
    if resume:
        return marker
    if marker is not None and ((out / CHECKPOINT).exists() or (out / METRICS).exists()) and not overwrite:
        raise RunError(
            f"{out} already holds a run; pass --resume to continue it, --overwrite to replace it, or choose "
            "another --out"
        )
    if overwrite:  # the outputs that mark a run started or finished go first
        for name in (METRICS, CHECKPOINT):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / EXTENSION_DIR, ignore_errors=True)
    return None


def _resume_state(out: Path) -> dict | None:
    """The checkpoint to continue: an interrupted extension's, else the run's; None (with a warning) when
    there is none."""
    for folder in (out / EXTENSION_DIR, out):
        if (folder / CHECKPOINT).exists():
            return read_checkpoint(folder / CHECKPOINT)
    log.warning("%s: no checkpoint to resume from; starting a fresh run", out)
    return None


def run_marker(config: SlamConfig, settings: RunSettings, tree: Tree | None) -> dict[str, Any]:
    """The MARKER of a run: what a resume must agree on (settings, tree and class list content, data)."""
    section = settings.to_section()
    same = {
        "config": {key: value for key, value in config.to_dict().items() if key not in MACHINE_KEYS},
        "run": {key: section[key] for key in SAME_RUN_KEYS},
    }
    return {
        "command": RUN_COMMAND,
        "settings_sha256": settings_sha256(same),
        "tree": None
        if tree is None
        else {"path": str(settings.tree), "sha256": content_sha256(settings.tree)},
        "class_list_sha256": None if tree is None else tree.provenance.class_list_sha256,
        "data": {"path": str(settings.data), "fingerprint": data_fingerprint(settings.data)},
    }


def _check_same_run(marker: dict[str, Any], identity: dict[str, Any]) -> None:
    """The tree, class list and data have the content the run started with (after _check_resumable)."""
    problems = []
    old_tree, new_tree = marker.get("tree"), identity["tree"]
    if old_tree != new_tree and new_tree is not None:
        problems.append(
            f"the tree file {new_tree['path']} changed since the run started (sha256 "
            f"{(old_tree or {}).get('sha256', 'none')[:12]} then, {new_tree['sha256'][:12]} now): the map's "
            "semantic codes would be read with another codec"
        )
    elif marker.get("class_list_sha256") != identity["class_list_sha256"]:
        problems.append("the tree's class list changed since the run started")
    if marker.get("data") != identity["data"]:
        problems.append(
            f"the data in {identity['data']['path']} changed since the run started (file names or sizes)"
        )
    if marker.get("settings_sha256") != identity["settings_sha256"]:
        problems.append("the settings differ from the run's")
    if problems:
        raise RunError(
            "cannot resume: " + "; ".join(problems) + "; restore them, or start a new run in another --out"
        )


def _promote(stage: Path, out: Path) -> None:
    """Move a complete extension's outputs from `stage` into `out`. The old metrics.json goes first and the
    new one comes last, so that a crash in between leaves an unfinished run that --resume completes."""
    (out / METRICS).unlink(missing_ok=True)
    for path in sorted(p for p in stage.rglob("*") if p.is_file() and p.name != METRICS):
        target = out / path.relative_to(stage)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
    os.replace(stage / METRICS, out / METRICS)
    shutil.rmtree(stage)


def _synthetic_scene(folder: Path, config: SlamConfig, settings: RunSettings, progress: bool) -> Path:
    """Generate the synthetic room; a complete scene with the same seed, frames and size is reused (its
    scene.json is written last), so a resumed run reads the same images."""
    scene = SynthConfig(
        seed=config.seed, frames=settings.synthetic_frames, resolution=settings.resolution or (160, 120)
    )
    if _scene_description(folder / "scene.json") != (scene.seed, scene.frames, list(scene.resolution)):
        _check_own_scene(folder)
        write_scene(folder, scene, overwrite=True, progress=progress)
    return folder.resolve()


def _check_own_scene(folder: Path) -> None:
    """`folder` is new, empty or a scene `slam synth` wrote: never replace other files."""
    marker = read_marker(folder) if folder.is_dir() else None
    if (
        folder.exists()
        and (not folder.is_dir() or has_entries(folder))
        and (marker or {}).get("command") != SYNTH_COMMAND
    ):
        raise RunError(
            f"{folder}: holds files that `slam synth` did not write (no {MARKER} of it); without --data "
            f"`slam run` generates the synthetic room there and never replaces other files: pass --data "
            f"{folder} to run on them, or choose another --out"
        )


def _scene_description(path: Path) -> tuple[Any, Any, Any] | None:
    try:
        described = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(described, dict):
        return None
    return described.get("seed"), described.get("frames"), described.get("resolution")


def _identity(settings: RunSettings, codec_kind: str) -> dict[str, Any]:
    """What a checkpoint must agree on with the run that resumes it."""
    return {
        "data": {
            "path": str(settings.data),
            "format": settings.format,
            "resolution": settings.to_section()["resolution"],
            "frames": settings.frames,
        },
        "tree": str(settings.tree),
        "codec": codec_kind,
    }


def _check_resumable(state: dict, config: SlamConfig, settings: RunSettings, sequence: Sequence) -> None:
    saved, wanted = state, _identity(settings, config.semantics.codec)
    problems = [
        f"{name}: checkpoint {saved['data'][name]!r}, this run {wanted['data'][name]!r}"
        for name in ("path", "format", "resolution")
        if saved["data"][name] != wanted["data"][name]
    ]
    problems += [
        f"{name}: checkpoint {saved[name]!r}, this run {wanted[name]!r}"
        for name in ("tree", "codec")
        if saved[name] != wanted[name]
    ]
    was_concurrent = state.get("run", {}).get("concurrent", False)
    if was_concurrent != settings.concurrent:
        problems.append(f"run.concurrent: checkpoint {was_concurrent!r}, this run {settings.concurrent!r}")
    problems += [
        f"config {key}: checkpoint {old!r}, this run {new!r}"
        for key, old, new in _config_differences(state["config"], config.to_dict())
        if key not in MACHINE_KEYS
    ]
    done = list(state["history"]["frame_indices"])
    if sequence.frame_indices[: len(done)] != done:
        problems.append(
            f"frames: the checkpoint processed dataset frames {_preview(done)}, which do not start the "
            f"selection {settings.frames or 'all'} ({_preview(sequence.frame_indices)})"
        )
    if problems:
        raise RunError(
            "cannot resume: the checkpoint was made with other settings:\n  "
            + "\n  ".join(problems)
            + "\nrun with the original settings or choose another --out"
        )


def _config_differences(old: dict, new: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    differences = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            differences += _config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            differences.append((prefix + key, a, b))
    return differences


def _preview(indices: list[int]) -> str:
    if len(indices) <= 6:
        return ", ".join(map(str, indices)) or "none"
    return f"{indices[0]}, {indices[1]}, ..., {indices[-1]} ({len(indices)} frames)"


def _process_frames(
    system: SlamSystem,
    sequence: Sequence,
    settings: RunSettings,
    timing: RunTiming,
    out: Path,
    progress: bool,
) -> bool:
    """Track and map the remaining frames with periodic checkpoints; False when stopped by Ctrl-C."""
    done = system.frames_processed
    bar = tqdm(
        range(done, len(sequence)), desc="slam", unit="frame", disable=not progress, initial=done,
        total=len(sequence),
    )  # fmt: skip
    io = Stopwatch()
    pipeline = FramePipeline(system, bool(settings.concurrent))
    loop_started = time.perf_counter()
    try:
        with _DeferredInterrupt() as interrupt:
            for i in bar:
                at_boundary = (i + 1) % settings.checkpoint_every == 0 or i + 1 == len(sequence)
                try:
                    with io.timed():
                        frame = sequence.frame(i)
                    results = pipeline.push(frame)
                    if at_boundary or interrupt.requested:
                        results += pipeline.flush()
                except TreegenError as exc:
                    bar.close()
                    raise RunError(
                        f"{exc}\nstopped at frame {sequence.frame_indices[i]} (position {i} of the "
                        f"selection); {_last_checkpoint_note(out)}"
                    ) from None
                for result in results:
                    timing.add(result)
                    bar.set_postfix_str(progress_text(result))
                done = system.frames_processed
                if interrupt.requested or at_boundary:
                    timing.loop_seconds += time.perf_counter() - loop_started
                    with io.timed():
                        save_checkpoint(out, system, settings, timing)
                    timing.sections = add_sections(timing.sections, {"io": io.seconds})
                    io, loop_started = Stopwatch(), time.perf_counter()
                if interrupt.requested:
                    bar.close()
                    print(
                        f"interrupted after frame {frame.index}: checkpoint with {done} of {len(sequence)} "
                        f"frames saved to {out / CHECKPOINT}; continue with --resume"
                    )
                    return False
    finally:
        pipeline.close()
    bar.close()
    return True


def _refine(system: SlamSystem, sequence: Sequence, timing: RunTiming, out: Path, progress: bool) -> bool:
    """The final refinement, once per set of processed frames; False when stopped by Ctrl-C.

    The checkpoint keeps the state after the last frame, so that --resume can still extend the run exactly
    as an uninterrupted longer run, and gains the refined map and decoder under REFINED (which
    `restore_refined` loads for evaluation); a checkpoint that has them is not refined again."""
    if system.config.mapping.final_iterations == 0:
        return True
    path = out / CHECKPOINT
    state = read_checkpoint(path)
    if restore_refined(state, system):
        return True
    try:
        stats = system.refine(sequence, progress)
    except KeyboardInterrupt:
        print(
            f"interrupted during the final refinement: {path} keeps the state after the last frame; "
            "--resume redoes the refinement"
        )
        return False
    except TreegenError as exc:
        raise RunError(f"{exc}\nduring the final refinement; {_last_checkpoint_note(out)}") from None
    timing.refine_seconds, timing.refine_iterations = stats.seconds, stats.iterations
    state.update({REFINED: system.refined_state(), "timing": asdict(timing)})
    _save_state(path, state)
    return True


def restore_refined(checkpoint: dict, system: SlamSystem) -> bool:
    """Load the refined map and decoder of a finished run's checkpoint into `system` (restored from that
    checkpoint); False when the checkpoint has none (refinement off, or not run yet)."""
    if checkpoint.get(REFINED) is None:
        return False
    system.load_refined_state(checkpoint[REFINED])
    return True


def _last_checkpoint_note(out: Path) -> str:
    path = out / CHECKPOINT
    if not path.exists():
        return "no checkpoint was saved yet"
    frames = read_checkpoint(path)["frames_done"]
    return f"the last good checkpoint ({frames} frames) is {path}; fix the cause and continue with --resume"


class _DeferredInterrupt:
    """Ctrl-C sets `requested` so the current frame completes and a checkpoint is saved; a second Ctrl-C
    interrupts at once (the periodic checkpoint remains). Signals can only be handled in the main thread;
    elsewhere Ctrl-C keeps its usual effect."""

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous: Any = signal.default_int_handler

    def __enter__(self) -> _DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            # None: a handler not installed from Python; fall back to the default KeyboardInterrupt.
            self._previous = signal.signal(signal.SIGINT, self._handle) or signal.default_int_handler
            self._installed = True
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, self._previous)

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)


def save_checkpoint(out: Path, system: SlamSystem, settings: RunSettings, timing: RunTiming) -> None:
    """Atomically write `checkpoint.pt` and the trajectory so far."""
    state = system.state_dict()
    state.update(_identity(settings, system.config.semantics.codec))
    state.update(frames_done=system.frames_processed, timing=asdict(timing), run=settings.to_section())
    _save_state(out / CHECKPOINT, state)
    write_tum(out / TRAJECTORY, system.trajectory())


def system_state(checkpoint: dict, system: SlamSystem) -> dict:
    """The SlamSystem part of a checkpoint whose codec kind was checked against the run: the checkpoint's
    top-level "codec" is the kind, SlamSystem's own entry is {"kind", "dim"} (the map checks the size)."""
    codec = None if system.codec is None else {"kind": system.codec.kind, "dim": system.codec.dim}
    return {**checkpoint, "codec": codec}


def _save_state(path: Path, state: dict) -> None:
    """torch.save through memory, so that a full disk is reported as such (torch.save into a file that
    fails says only "unexpected pos")."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getbuffer())


def read_checkpoint(path: Path, error: type[TreegenError] = RunError) -> dict:
    """A `slam run` checkpoint (tensors and plain data only); `error` with the reason when it is not one."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise error(f"cannot read checkpoint {path}: {exc.strerror or exc}") from None
    if size == 0:
        raise error(f"checkpoint {path} is empty (0 bytes): its save did not complete; start a new run")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for truncated or foreign files
        if "Weights only load failed" in str(exc) and _is_zip(path):
            raise error(
                f"checkpoint {path} holds objects other than tensors and plain data; it was not written by "
                "`slam run` and is not loaded"
            ) from None
        raise error(f"checkpoint {path} is damaged or not a PyTorch file ({_first_line(exc)})") from None
    missing = [key for key in CHECKPOINT_KEYS if not isinstance(state, dict) or key not in state]
    if missing:
        raise error(f"{path} is not a `slam run` checkpoint (missing {', '.join(missing)})")
    return state


def _is_zip(path: Path) -> bool:
    """torch.save's format is a zip archive; other bytes are no checkpoint at all."""
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def _first_line(exc: Exception) -> str:
    """The first line of torch's message (the rest is advice on unsafe loading that does not apply)."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def _write_outputs(
    system: SlamSystem,
    sequence: Sequence,
    codec: SemanticCodec,
    settings: RunSettings,
    timing: RunTiming,
    out: Path,
) -> dict[str, Any]:
    """Final outputs; metrics.json last, so its presence marks a finished run."""
    started = time.perf_counter()
    trajectory = system.trajectory()
    write_tum(out / TRAJECTORY, trajectory)
    write_ply(out / "map.ply", system.map, codec.kind)
    backend = system.config.backend
    metrics = evaluate(
        system, sequence, codec, every=settings.eval_every, backend=backend,
        tree=None if codec.kind == "none" else str(settings.tree), timing=timing.summary(),
    )  # fmt: skip
    positions = default_render_frames(system.frames_processed)
    depth_scale = 1.0 if system.config.mode == "rgbd" else metrics["ate_scale"]
    write_renders(
        out / "renders", system, sequence, codec, positions, backend=backend, depth_scale=depth_scale
    )
    alignment = str(metrics["ate_alignment"])
    loops = [d for d in system.loops.decisions if d.accepted]
    write_trajectory_plot(
        out / "trajectory.png", trajectory.poses, sequence.gt_poses(), alignment,
        loops=[(d.match_position, d.query_position) for d in loops],
    )  # fmt: skip
    if system.config.loops.enabled:
        atomic_write_text(out / LOOPS, json.dumps(loops_document(system), indent=2, allow_nan=False) + "\n")
    metrics["time_s"] = add_sections(metrics["time_s"], {"evaluation": time.perf_counter() - started})
    atomic_write_text(out / METRICS, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    return metrics


def loops_document(system: SlamSystem) -> dict[str, Any]:
    """loops.json: every loop candidate of the run in the order examined, each with the dataset frame
    indices and trajectory positions of the current keyframe ("query") and the older one ("match"), the
    descriptor similarity, the relative pose (query camera in the match camera's frame, 4x4 row-major: the
    registration's, or the estimates' for a candidate rejected before registration), the inlier fraction
    and RMSE (null when not registered), accepted or not, and the reason."""
    decisions = [decision.to_json() for decision in system.loops.decisions]
    for decision in decisions:  # JSON has no infinity: an RMSE without inliers is null
        if decision["rmse_m"] is not None and not math.isfinite(decision["rmse_m"]):
            decision["rmse_m"] = None
    return {
        "accepted": sum(decision["accepted"] for decision in decisions),
        "candidates": decisions,
    }


SUMMARY_KEYS = (
    ("frames", "frames", "{}"),
    ("gaussians", "Gaussians", "{}"),
    ("ate_rmse_cm", "ATE RMSE (cm)", "{:.3f}"),
    ("ate_splatam_cm", "ATE SplaTAM-style (cm)", "{:.3f}"),
    ("rpe_trans_cm", "RPE per frame (cm)", "{:.3f}"),
    ("depth_l1_cm", "depth L1 (cm)", "{:.3f}"),
    ("psnr", "PSNR (dB)", "{:.2f}"),
    ("ssim", "SSIM", "{:.4f}"),
    ("miou", "leaf mIoU (%)", "{:.2f}"),
    ("params_mb", "map params (MB)", "{:.3f}"),
    ("tracking_ms_per_iter", "tracking ms/iter", "{:.1f}"),
    ("mapping_ms_per_iter", "mapping ms/iter", "{:.1f}"),
    ("s_per_frame", "s/frame (median)", "{:.2f}"),
    ("wall_s_per_frame", "s/frame (wall, mean)", "{:.2f}"),
    ("refine_s", "final refinement (s)", "{:.1f}"),
    ("wall_s", "SLAM wall time (s)", "{:.1f}"),
)


def format_summary(metrics: dict[str, Any]) -> str:
    """A two-column table of the main metrics ("n/a" where not applicable)."""
    rows = [
        (label, "n/a" if metrics.get(key) is None else template.format(metrics[key]))
        for key, label, template in SUMMARY_KEYS
        if key in metrics
    ]
    sections = metrics.get("time_s") or {}
    total = sum(sections.values())
    if total > 0:
        shares = sorted(sections.items(), key=lambda item: -item[1])
        split = ", ".join(f"{name} {100 * sec / total:.0f}%" for name, sec in shares if sec > 0)
        rows.append(("time split", split))
    width = max(len(label) for label, _ in rows) if rows else 0
    return "\n".join(f"{label:<{width}}  {value}" for label, value in rows)


def ensure_not_upsampled(resolution: tuple[int, int], native: tuple[int, int]) -> tuple[int, int]:
    """A preset's resolution, capped at the dataset's own size (presets never upsample)."""
    if resolution[0] > native[0] or resolution[1] > native[1]:
        log.warning(
            "the preset resolution %dx%d exceeds the data's %dx%d; keeping the data's", *resolution, *native
        )
        return native
    return resolution


__all__ = [
    "CHECKPOINT",
    "CONFIG",
    "EXTENSION_DIR",
    "LOOPS",
    "METRICS",
    "PRESET_BY_FORMAT",
    "RUN_COMMAND",
    "REFINED",
    "SYNTHETIC_PRESET",
    "TRAJECTORY",
    "RunError",
    "RunSettings",
    "RunTiming",
    "ensure_not_upsampled",
    "execute_run",
    "format_summary",
    "load_run_config",
    "loops_document",
    "restore_refined",
    "resolve_preset",
    "resolve_tree",
    "save_checkpoint",
    "read_checkpoint",
    "run_marker",
    "save_run_config",
    "system_state",
]
