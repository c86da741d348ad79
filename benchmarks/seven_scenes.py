"""7-Scenes trajectory benchmark: our SLAM next to Open3D's frame-to-frame RGB-D odometry on the same frames.

    python -m benchmarks.seven_scenes                         # redkitchen frames 0:400 at 320x240 (~1 h)
    python -m benchmarks.seven_scenes --frames 0:6            # a quick check
    python -m benchmarks.seven_scenes --skip-ours             # the Open3D baseline alone (~1 min)
    python -m benchmarks.seven_scenes --segments 100          # also 0:100, 100:200, ... each on its own
    python -m benchmarks.seven_scenes --set tracking.lm_iterations=4   # our run with a config override

Both methods see the same frames through `slam.data.open_sequence` (same resizing, same invalid-depth
handling, same intrinsics). Ours: `slam run` with the `7scenes` preset (codec none, renderer backend cpu)
into OUT/ours/; that folder is reused when it already holds the finished run of these frames and config
(metrics.json), and resumed from its checkpoint otherwise. `--set KEY=VALUE` (repeatable) overrides one
dotted SlamConfig key of our run after the preset (`slam.config.override`; VALUE is read as JSON when it
parses, e.g. 4, 1e-4, true, null, else taken as a string); a bad key fails before any work. Open3D:
`benchmarks.baselines.open3d_odometry` (optional: `pip install -e '.[baselines]'`, plus Debian's
libusb-1.0-0); without it that row is skipped with a note.

Both trajectories are scored by the project's own metrics (`slam.metrics.evaluate_trajectory`): camera
centres aligned onto the ground truth by SE(3) Umeyama, RMSE and mean of the remaining distances, in cm;
and the relative pose error between consecutive frames (`slam.metrics.rpe`, no alignment), in cm and
degrees per frame, which separates the error each frame adds from the drift it accumulates.
s/frame is the wall time of the method's own work per frame (ours: tracking + mapping; Open3D: building
the RGB-D image + odometry), without reading the images from disk.

`--segments N` also splits the selected frames into consecutive segments of N frames (0:400 with 100:
0:100, 100:200, 200:300, 300:400; a last segment shorter than 3 frames, the least the alignment takes,
joins the one before it) and runs both methods on each segment on its own, as a fresh run from the
segment's first frame: ours into OUT/seg_<start>_<stop>/ours/ (reused or resumed like OUT/ours/), Open3D
chained from the segment's first ground-truth pose. The whole selection still runs as without it.

OUT/seven_scenes.json (written atomically) holds the rows of the whole selection and their "ratios" (ours /
Open3D ATE RMSE and s/frame, null unless both rows exist), "segments" (a list, empty without --segments, of
{"frames", "frame_count", "frame_indices", "rows", "ratios"} like the whole selection's), "segment_frames"
(N or null), "overrides" (the --set keys and values), the frames, the resolution, the thread settings, the
machine, the library versions, the date and the commit (`benchmarks.machine`). stdout gets a markdown table
of the rows side by side, then, with segments or with both rows, one line per segment and one for the whole
selection: ATE RMSE and s/frame of each method and the ratios ours / Open3D.

Threads: OMP_NUM_THREADS is set to 1 when unset (before torch is imported), so our run uses one thread.
Open3D 0.20 parallelises with TBB, which ignores OMP_NUM_THREADS; its row reports CPU time / wall time,
which shows how many cores it actually kept busy (about 1 for this pipeline).
"""

# ruff: noqa: E402  (the thread setting must precede the imports that load torch)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported by slam.*

import argparse
import functools
import json
import platform
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.baselines.open3d_odometry import METHOD as OPEN3D_METHOD
from benchmarks.baselines.open3d_odometry import (
    BaselineUnavailable,
    load_open3d,
    run_open3d_odometry,
)
from benchmarks.machine import git_commit, machine_name, utc_now
from slam.config import SlamConfig, override, to_dict
from slam.data import Sequence, open_sequence, parse_frames, parse_resolution
from slam.metrics import Trajectory, evaluate_trajectory, read_tum, rpe
from slam.paths import data_root
from slam.runner import (
    CHECKPOINT,
    CONFIG,
    METRICS,
    TRAJECTORY,
    RunSettings,
    execute_run,
    load_run_config,
    resolve_preset,
)
from treegen.atomic import atomic_write_text
from treegen.errors import TreegenError

REPO = Path(__file__).resolve().parents[1]
SEQUENCE = "7scenes-redkitchen"
DEFAULT_OUT = REPO / "outputs" / "benchmarks" / "seven_scenes"
RESULT_FILE = "seven_scenes.json"
OURS_DIR = "ours"
SEGMENT_PREFIX = "seg_"
MIN_SEGMENT_FRAMES = 3  # the SE(3) alignment of the ATE needs three camera centres
PRESET = "7scenes"
OUR_CONFIG_CHANGES = {"backend": "cpu", "device": "cpu", "semantics": {"codec": "none"}}
OURS_METHOD = "ours (Hier-SLAM++ CPU, 7scenes preset, codec none)"
ALIGNMENT = "se3"
# Our trajectory.txt and the ground truth carry the same timestamps (index / 30 s); a tiny tolerance suffices.
MAX_TIME_DIFFERENCE_S = 1e-3
_CONFIG_KEY = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


class BenchmarkError(TreegenError):
    """The benchmark cannot run as asked (e.g. a reused output folder holds another run)."""


# ---------------------------------------------------------------- rows


def trajectory_row(
    method: str,
    estimate: Trajectory,
    ground_truth: Trajectory,
    s_per_frame_mean: float,
    s_per_frame_median: float,
    **extra: Any,
) -> dict[str, Any]:
    """One table row: the ATE of `estimate` against `ground_truth` (cm) and the method's timing."""
    evaluation = evaluate_trajectory(estimate, ground_truth, ALIGNMENT, MAX_TIME_DIFFERENCE_S)
    if evaluation.ate.pairs != len(ground_truth):
        raise BenchmarkError(
            f"{method}: only {evaluation.ate.pairs} of {len(ground_truth)} frames have an estimated pose"
        )
    stats = evaluation.to_dict()
    steps = rpe(estimate.poses[evaluation.est_index], ground_truth.poses[evaluation.gt_index])
    return {
        "method": method,
        "frames": evaluation.ate.pairs,
        "ate_rmse_cm": stats["ate_rmse_cm"],
        "ate_mean_cm": stats["ate_mean_cm"],
        "ate_median_cm": stats["ate_median_cm"],
        "ate_max_cm": stats["ate_max_cm"],
        "ate_splatam_cm": stats["ate_splatam_cm"],
        "alignment": ALIGNMENT,
        "rpe_trans_cm": 100.0 * steps.trans_rmse_m,
        "rpe_trans_median_cm": 100.0 * steps.trans_median_m,
        "rpe_rot_deg": steps.rot_rmse_deg,
        "s_per_frame_mean": float(s_per_frame_mean),
        "s_per_frame_median": float(s_per_frame_median),
        **extra,
    }


def ground_truth(sequence: Sequence) -> Trajectory:
    poses = sequence.gt_poses()
    if poses is None:
        raise BenchmarkError(f"{sequence.root}: the sequence has no ground-truth poses; ATE needs them")
    return Trajectory(np.asarray(sequence.timestamps), poses)


def open3d_row(sequence: Sequence) -> dict[str, Any]:
    result = run_open3d_odometry(sequence)
    wall = float(result.frame_seconds.sum())
    return trajectory_row(
        OPEN3D_METHOD,
        Trajectory(result.timestamps, result.poses),
        ground_truth(sequence),
        float(result.frame_seconds.mean()),
        float(np.median(result.frame_seconds)),
        wall_s=wall,
        cpu_per_wall=result.cpu_seconds / wall if wall > 0 else None,
        failures=result.failures,
        failed_frames=result.failed_frames,
        version=load_open3d().__version__,
    )


# ---------------------------------------------------------------- segments and overrides


def segment_selections(indices: list[int], size: int, step: int) -> list[str]:
    """START:END[:STEP] selections of consecutive segments of `size` frames over the selected dataset frame
    `indices` (sorted, every `step`-th index of a range); a last segment shorter than MIN_SEGMENT_FRAMES joins
    the one before it. Each selection keeps exactly its segment's frames."""
    if size < MIN_SEGMENT_FRAMES:
        raise BenchmarkError(f"--segments {size}: a segment needs at least {MIN_SEGMENT_FRAMES} frames")
    chunks = [indices[i : i + size] for i in range(0, len(indices), size)]
    if len(chunks) > 1 and len(chunks[-1]) < MIN_SEGMENT_FRAMES:
        chunks[-2:] = [chunks[-2] + chunks[-1]]
    if len(chunks) == 1:
        raise BenchmarkError(
            f"--segments {size}: the {len(indices)} selected frames make a single segment, the whole "
            f"selection; choose N <= {len(indices) - MIN_SEGMENT_FRAMES}"
        )
    suffix = "" if step == 1 else f":{step}"
    return [f"{chunk[0]}:{chunk[-1] + 1}{suffix}" for chunk in chunks]


def segment_folder(frames: str) -> str:
    """Output subfolder of segment `frames`: "100:200" -> "seg_100_200", "0:200:2" -> "seg_0_200_2"."""
    return SEGMENT_PREFIX + frames.replace(":", "_")


def config_setting(text: str) -> tuple[str, Any]:
    """--set "KEY=VALUE" -> (dotted key, value); VALUE is read as JSON when it parses, else kept as text."""
    key, equals, value = text.partition("=")
    key = key.strip()
    if not equals or _CONFIG_KEY.fullmatch(key) is None:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. tracking.lm_iterations=4")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def nested_changes(settings: dict[str, Any]) -> dict[str, Any]:
    """{"tracking.lm_iterations": 4} -> {"tracking": {"lm_iterations": 4}}, for `slam.config.override`."""
    for key in settings:
        inner = next((other for other in settings if other.startswith(key + ".")), None)
        if inner is not None:
            raise BenchmarkError(f"--set {key} and --set {inner}: one key sets a value inside the other")
    changes: dict[str, Any] = {}
    for key, value in settings.items():
        *parents, leaf = key.split(".")
        node = changes
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return changes


# ---------------------------------------------------------------- our SLAM


def our_settings(
    data: Path, resolution: tuple[int, int], frames: str, changes: dict[str, Any] | None = None
) -> tuple[SlamConfig, RunSettings]:
    """The SlamConfig and RunSettings `slam run --config 7scenes --backend cpu --codec none` would use, with
    the nested SlamConfig `changes` (from --set) applied last."""
    config, section = load_run_config(resolve_preset(PRESET))
    config = override(override(config, OUR_CONFIG_CHANGES), changes or {})
    settings = RunSettings.from_section(section, data=data, resolution=resolution, frames=frames)
    return config, settings


def finished_run_matches(out: Path, sequence: Sequence, config: SlamConfig) -> bool:
    """True when `out` holds a finished run (metrics.json) of exactly these frames, data, resolution and
    SlamConfig (a changed preset must not reuse an old result; code changes are not detected)."""
    if not all((out / name).is_file() for name in (METRICS, TRAJECTORY, CONFIG)):
        return False
    saved_config, run = load_run_config(out / CONFIG)
    camera = sequence.camera
    if (
        to_dict(saved_config) != to_dict(config)
        or run.get("data") != str(Path(sequence.root).resolve())
        or run.get("resolution") != f"{camera.width}x{camera.height}"
    ):
        return False
    stamps = read_tum(out / TRAJECTORY).timestamps
    wanted = np.asarray(sequence.timestamps)
    return stamps.shape == wanted.shape and bool(np.allclose(stamps, wanted, atol=MAX_TIME_DIFFERENCE_S))


def our_row(
    sequence: Sequence, frames: str, out: Path, changes: dict[str, Any], progress: bool
) -> dict[str, Any]:
    """Run (or resume, or reuse) our SLAM with the SlamConfig `changes` into `out` and score its
    trajectory.txt."""
    camera = sequence.camera
    config, settings = our_settings(Path(sequence.root), (camera.width, camera.height), frames, changes)
    reused = finished_run_matches(out, sequence, config)
    if not reused:
        code = execute_run(config, settings, out, resume=(out / CHECKPOINT).exists(), progress=progress)
        if code != 0:
            raise BenchmarkError(f"our run into {out} stopped (exit {code}); rerun to resume it")
    metrics = json.loads((out / METRICS).read_text(encoding="utf-8"))
    frames_done = int(metrics["frames"])
    return trajectory_row(
        OURS_METHOD,
        read_tum(out / TRAJECTORY),
        ground_truth(sequence),
        float(metrics["wall_s"]) / frames_done,
        float(metrics["s_per_frame"]),
        wall_s=float(metrics["wall_s"]),
        gaussians=metrics.get("gaussians"),
        output=str(out),
        reused=reused,
    )


# ---------------------------------------------------------------- report


def run_environment() -> dict[str, Any]:
    """Machine, library versions, thread settings, commit and date recorded with the rows."""
    try:
        open3d_version = load_open3d().__version__
    except BaselineUnavailable:
        open3d_version = None
    return {
        "machine": machine_name(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "open3d": open3d_version,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "torch_threads": torch.get_num_threads(),
        **git_commit(),
        "date": utc_now(),
    }


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| method | ATE RMSE (cm) | ATE mean (cm) | RPE (cm/frame) | RPE (deg/frame) | s/frame | frames |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['method']} | {_cell(row['ate_rmse_cm'], 2)} | {_cell(row['ate_mean_cm'], 2)} | "
            f"{_cell(row['rpe_trans_cm'], 3)} | {_cell(row['rpe_rot_deg'], 3)} | "
            f"{_cell(row['s_per_frame_mean'], 3)} | {row['frames']} |"
        )
    return "\n".join(lines)


def ratios(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """Ours / Open3D ATE RMSE and mean s/frame; None unless both rows exist (or when Open3D's is 0)."""
    by_method = {row["method"]: row for row in rows}
    ours, theirs = by_method.get(OURS_METHOD), by_method.get(OPEN3D_METHOD)
    return {
        f"{name}_ours_over_open3d": (
            None if ours is None or theirs is None or theirs[key] == 0 else ours[key] / theirs[key]
        )
        for name, key in (("ate_rmse", "ate_rmse_cm"), ("s_per_frame", "s_per_frame_mean"))
    }


def comparison_table(document: dict[str, Any]) -> str:
    """One line per segment, then one for the whole selection: each method's ATE RMSE and s/frame, and the
    ratios ours / Open3D ("-" where a row is missing)."""
    lines = [
        "| frames | ours ATE RMSE (cm) | Open3D ATE RMSE (cm) | ATE ours/Open3D | ours s/frame | "
        "Open3D s/frame | s/frame ours/Open3D |",
        "|---|---|---|---|---|---|---|",
    ]
    parts = [(part["frames"], part) for part in document["segments"]]
    for label, part in [*parts, (f"{document['frames']} (all)", document)]:
        by_method = {row["method"]: row for row in part["rows"]}
        ours, theirs = by_method.get(OURS_METHOD, {}), by_method.get(OPEN3D_METHOD, {})
        ate_ratio, time_ratio = (
            part["ratios"]["ate_rmse_ours_over_open3d"],
            part["ratios"]["s_per_frame_ours_over_open3d"],
        )
        lines.append(
            f"| {label} | {_cell(ours.get('ate_rmse_cm'), 2)} | {_cell(theirs.get('ate_rmse_cm'), 2)} | "
            f"{_cell(ate_ratio, 3)} | {_cell(ours.get('s_per_frame_mean'), 3)} | "
            f"{_cell(theirs.get('s_per_frame_mean'), 3)} | {_cell(time_ratio, 2)} |"
        )
    return "\n".join(lines)


def notes(document: dict[str, Any]) -> list[str]:
    lines = [
        f"{document['sequence']} frames {document['frames']} ({document['frame_count']} frames) at "
        f"{document['resolution']}; ATE after {ALIGNMENT.upper()} Umeyama alignment of camera centres; RPE: "
        "RMSE over consecutive frames (no alignment); "
        f"s/frame = mean wall time per frame; OMP_NUM_THREADS={document['omp_num_threads']}."
    ]
    if document["segments"]:
        lines.append(
            f"segments of {document['segment_frames']} frames (the last may hold up to "
            f"{MIN_SEGMENT_FRAMES - 1} more), each a fresh run from its first frame "
            f"(ours in {SEGMENT_PREFIX}<start>_<stop>/{OURS_DIR}/ of the output folder)."
        )
    if document["overrides"]:
        settings = ", ".join(f"{key}={json.dumps(value)}" for key, value in document["overrides"].items())
        lines.append(f"our config overrides (--set): {settings}.")
    for part in [document, *document["segments"]]:
        for row in part["rows"]:
            if "failures" in row:
                lines.append(
                    f"{part['frames']} {row['method']}: {row['failures']} failed pair(s); "
                    f"CPU/wall {_cell(row['cpu_per_wall'], 2)} (Open3D uses TBB threads, not OpenMP)."
                )
    lines += [f"skipped {name}: {why}" for name, why in document["skipped"].items()]
    return lines


# ---------------------------------------------------------------- driver


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--data",
        type=Path,
        default=data_root() / SEQUENCE,
        help=f"7-Scenes sequence folder (default $HIERSLAM_DATA/{SEQUENCE}, now {data_root() / SEQUENCE})",
    )
    parser.add_argument("--frames", default="0:400", help="START:END[:STEP] dataset frames (default 0:400)")
    parser.add_argument("--resolution", default="320x240", help="processing WxH (default 320x240)")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    parser.add_argument("--skip-ours", action="store_true", help="do not run our SLAM")
    parser.add_argument("--skip-open3d", action="store_true", help="do not run the Open3D baseline")
    parser.add_argument(
        "--segments",
        type=int,
        default=None,
        metavar="N",
        help="also run both methods on each segment of N consecutive frames on its own",
    )
    parser.add_argument(
        "--set",
        type=config_setting,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a SlamConfig key of our run, e.g. tracking.lm_iterations=4 (repeatable)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def compare(
    sequence: Sequence,
    frames: str,
    out: Path,
    *,
    ours: bool,
    open3d: bool,
    changes: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    """The rows of the selected methods on `sequence` (ours with the SlamConfig `changes`, into
    `out`/ours/) and their ratios."""
    rows: list[dict[str, Any]] = []
    if ours:
        rows.append(our_row(sequence, frames, out / OURS_DIR, changes, progress))
    if open3d:
        rows.append(open3d_row(sequence))
    return {
        "frames": frames,
        "frame_count": len(sequence),
        "frame_indices": [sequence.frame_indices[0], sequence.frame_indices[-1]],
        "rows": rows,
        "ratios": ratios(rows),
    }


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Run the selected methods on the whole selection and on each segment, write OUT/seven_scenes.json, and
    return its document."""
    step = parse_frames(args.frames).step or 1  # a malformed selection fails before any work
    resolution = parse_resolution(args.resolution)
    sequence = open_sequence(args.data, "7scenes", resolution, args.frames)
    ground_truth(sequence)  # no ground truth: fail before running anything
    settings = dict(args.set)
    changes = nested_changes(settings)
    our_settings(Path(sequence.root), resolution, args.frames, changes)  # a bad --set key fails here
    segments = (
        [] if args.segments is None else segment_selections(sequence.frame_indices, args.segments, step)
    )
    skipped: dict[str, str] = {}
    if args.skip_ours:
        skipped["ours"] = "--skip-ours"
    if args.skip_open3d:
        skipped["open3d"] = "--skip-open3d"
    else:
        try:
            load_open3d()
        except BaselineUnavailable as exc:
            print(f"note: Open3D baseline skipped: {exc}", file=sys.stderr)
            skipped["open3d"] = str(exc)
    run_methods = functools.partial(
        compare,
        ours=not args.skip_ours,
        open3d="open3d" not in skipped,
        changes=changes,
        progress=not args.quiet,
    )
    whole = run_methods(sequence, args.frames, args.out)
    parts = [
        run_methods(
            open_sequence(args.data, "7scenes", resolution, frames), frames, args.out / segment_folder(frames)
        )
        for frames in segments
    ]
    document = {
        "benchmark": "seven_scenes",
        "data": str(Path(args.data).resolve()),
        "sequence": sequence.name,
        "frames": args.frames,
        "frame_count": whole["frame_count"],
        "frame_indices": whole["frame_indices"],
        "resolution": f"{resolution[0]}x{resolution[1]}",
        "overrides": settings,
        **run_environment(),
        "rows": whole["rows"],
        "ratios": whole["ratios"],
        "skipped": skipped,
        "segment_frames": args.segments,
        "segments": parts,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / RESULT_FILE, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return document


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        document = run_benchmark(args)
    except TreegenError as exc:
        print(f"benchmarks.seven_scenes: error: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(document["rows"]))
    print()
    if document["segments"] or len(document["rows"]) == 2:  # segments, or both methods' rows
        print(comparison_table(document))
        print()
    print("\n".join(notes(document)))
    print(f"\nwritten: {args.out / RESULT_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
