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

import json
import logging
import math
import os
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
from slam.pipeline import FramePipeline
from slam.priors import open_depth_prior
from slam.resources import configs_dir, preset_names
from slam.semantics import SemanticCodec, build_codec
from slam.synth import SynthConfig, write_scene
from slam.system import FrameResult, SlamSystem, progress_text
from slam.timing import Stopwatch, add_sections
from slam.visualize import default_render_frames, write_renders, write_trajectory_plot
from treegen.atomic import atomic_open, atomic_write_text
from treegen.errors import TreegenError
from treegen.model import load_tree
from treegen.resources import trees_dir

log = logging.getLogger("slam.runner")

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.json"
CONFIG = "config.yaml"
TRAJECTORY = "trajectory.txt"
LOOPS = "loops.json"
SCENE_DIR = "scene"  # where the synthetic scene goes when no --data is given
SYNTHETIC_PRESET = "synthetic"
# Preset used when --config is absent, by detected dataset format ("folder": the SlamConfig defaults).
PRESET_BY_FORMAT = {"replica": "replica", "tum": "tum", "scannet": "scannet", "7scenes": "7scenes"}
RUN_KEYS = (
    "data", "format", "resolution", "frames", "tree", "synthetic_frames", "checkpoint_every", "eval_every",
    "concurrent",
)  # fmt: skip
# Settings that may change between a run and its resume: they do not change the computed result.
MACHINE_KEYS = ("backend", "device")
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
    config: SlamConfig, settings: RunSettings, out: Path, *, resume: bool = False, progress: bool = True
) -> int:
    """Run (or continue) SLAM into `out`; returns the exit code (0 done, 130 interrupted by Ctrl-C).

    Raises RunError (or another TreegenError from the data, tree or SLAM system) for user errors; on a
    failed frame the last good checkpoint stays in place.
    """
    settings = settings.resolved()
    out.mkdir(parents=True, exist_ok=True)
    checkpoint_path = out / CHECKPOINT
    state = _read_checkpoint(checkpoint_path) if resume and checkpoint_path.exists() else None
    if resume and state is None:
        log.warning("%s: no checkpoint to resume from; starting a fresh run", out)
    if not resume and (checkpoint_path.exists() or (out / METRICS).exists()):
        raise RunError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if settings.data is None:
        settings = replace(settings, data=_synthetic_scene(out / SCENE_DIR, config, settings, progress))
    sequence = open_sequence(settings.data, settings.format, settings.resolution, settings.frames)
    settings = replace(settings, data=Path(settings.data).resolve(), format=sequence.format)
    codec = _build_codec(config.semantics.codec, settings.tree)
    prior = None
    if config.mode == "mono":
        prior = open_depth_prior(config.mono.prior, sequence, seed=config.seed, device=config.device)
        log.info("monocular run, depth prior: %s", prior.describe())
    system = SlamSystem(config, sequence.camera, codec, depth_prior=prior)
    timing = RunTiming()
    if state is not None:
        _check_resumable(state, config, settings, sequence)
        system.load_state_dict(system_state(state, system))
        timing = RunTiming(**state["timing"])
        if (out / METRICS).exists() and system.frames_processed == len(sequence):
            print(f"{out}: the run is already finished ({len(sequence)} frames); nothing to do")
            return 0
    # A run being extended or redone is not finished until its new metrics exist.
    (out / METRICS).unlink(missing_ok=True)
    save_run_config(out / CONFIG, config, settings)
    if not _process_frames(system, sequence, settings, timing, out, progress):
        return INTERRUPTED_EXIT
    if not _refine(system, sequence, timing, out, progress):
        return INTERRUPTED_EXIT
    metrics = _write_outputs(system, sequence, codec, settings, timing, out)
    print(format_summary(metrics))
    return 0


def _synthetic_scene(folder: Path, config: SlamConfig, settings: RunSettings, progress: bool) -> Path:
    """Generate the synthetic room; a complete scene with the same seed, frames and size is reused (its
    scene.json is written last), so a resumed run reads the same images."""
    scene = SynthConfig(
        seed=config.seed, frames=settings.synthetic_frames, resolution=settings.resolution or (160, 120)
    )
    if _scene_description(folder / "scene.json") != (scene.seed, scene.frames, list(scene.resolution)):
        write_scene(folder, scene, overwrite=True, progress=progress)
    return folder.resolve()


def _scene_description(path: Path) -> tuple[Any, Any, Any] | None:
    try:
        described = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(described, dict):
        return None
    return described.get("seed"), described.get("frames"), described.get("resolution")


def _build_codec(kind: str, tree_path: Path) -> SemanticCodec:
    return build_codec(None if kind == "none" else load_tree(tree_path), kind)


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
    state = _read_checkpoint(path)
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
    with atomic_open(path, "wb") as f:
        torch.save(state, f)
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
    frames = _read_checkpoint(path)["frames_done"]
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
    with atomic_open(out / CHECKPOINT, "wb") as f:
        torch.save(state, f)
    write_tum(out / TRAJECTORY, system.trajectory())


def system_state(checkpoint: dict, system: SlamSystem) -> dict:
    """The SlamSystem part of a checkpoint whose codec kind was checked against the run: the checkpoint's
    top-level "codec" is the kind, SlamSystem's own entry is {"kind", "dim"} (the map checks the size)."""
    codec = None if system.codec is None else {"kind": system.codec.kind, "dim": system.codec.dim}
    return {**checkpoint, "codec": codec}


def _read_checkpoint(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        raise RunError(f"cannot read checkpoint {path}: {exc}") from None
    missing = [key for key in CHECKPOINT_KEYS if key not in state]
    if missing:
        raise RunError(f"{path} is not a `slam run` checkpoint (missing {', '.join(missing)})")
    return state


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
    with atomic_open(out / METRICS, "w") as f:
        json.dump(metrics, f, indent=2, allow_nan=False)
        f.write("\n")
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
    "LOOPS",
    "METRICS",
    "PRESET_BY_FORMAT",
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
    "save_run_config",
    "system_state",
]
