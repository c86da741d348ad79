"""7-Scenes trajectory benchmark: our SLAM next to Open3D's frame-to-frame RGB-D odometry on the same frames.

    python -m benchmarks.seven_scenes                         # redkitchen frames 0:400 at 320x240 (~1 h)
    python -m benchmarks.seven_scenes --frames 0:6            # a quick check
    python -m benchmarks.seven_scenes --skip-ours             # the Open3D baseline alone (~1 min)

Both methods see the same frames through `slam.data.open_sequence` (same resizing, same invalid-depth
handling, same intrinsics). Ours: `slam run` with the `7scenes` preset (codec none, renderer backend cpu)
into OUT/ours/; that folder is reused when it already holds the finished run of these frames
(metrics.json), and resumed from its checkpoint otherwise. Open3D: `benchmarks.baselines.open3d_odometry`
(optional: `pip install -e '.[baselines]'`, plus Debian's libusb-1.0-0); without it that row is skipped
with a note.

Both trajectories are scored by the project's own metrics (`slam.metrics.evaluate_trajectory`): camera
centres aligned onto the ground truth by SE(3) Umeyama, RMSE and mean of the remaining distances, in cm;
and the relative pose error between consecutive frames (`slam.metrics.rpe`, no alignment), in cm and
degrees per frame, which separates the error each frame adds from the drift it accumulates.
s/frame is the wall time of the method's own work per frame (ours: tracking + mapping; Open3D: building
the RGB-D image + odometry), without reading the images from disk.

OUT/seven_scenes.json (written atomically) holds the rows, the frames, the resolution, the thread settings,
the machine, the library versions, the date and the commit (`benchmarks.machine`); stdout gets a markdown
table of the rows side by side.

Threads: OMP_NUM_THREADS is set to 1 when unset (before torch is imported), so our run uses one thread.
Open3D 0.20 parallelises with TBB, which ignores OMP_NUM_THREADS; its row reports CPU time / wall time,
which shows how many cores it actually kept busy (about 1 for this pipeline).
"""

# ruff: noqa: E402  (the thread setting must precede the imports that load torch)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported by slam.*

import argparse
import json
import platform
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
PRESET = "7scenes"
OUR_CONFIG_CHANGES = {"backend": "cpu", "device": "cpu", "semantics": {"codec": "none"}}
OURS_METHOD = "ours (Hier-SLAM++ CPU, 7scenes preset, codec none)"
ALIGNMENT = "se3"
# Our trajectory.txt and the ground truth carry the same timestamps (index / 30 s); a tiny tolerance suffices.
MAX_TIME_DIFFERENCE_S = 1e-3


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


# ---------------------------------------------------------------- our SLAM


def our_settings(data: Path, resolution: tuple[int, int], frames: str) -> tuple[SlamConfig, RunSettings]:
    """The SlamConfig and RunSettings `slam run --config 7scenes --backend cpu --codec none` would use."""
    config, section = load_run_config(resolve_preset(PRESET))
    config = override(config, OUR_CONFIG_CHANGES)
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


def our_row(sequence: Sequence, frames: str, out: Path, progress: bool) -> dict[str, Any]:
    """Run (or resume, or reuse) our SLAM into `out` and score its trajectory.txt."""
    camera = sequence.camera
    config, settings = our_settings(Path(sequence.root), (camera.width, camera.height), frames)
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


def notes(document: dict[str, Any]) -> list[str]:
    lines = [
        f"{document['sequence']} frames {document['frames']} ({document['frame_count']} frames) at "
        f"{document['resolution']}; ATE after {ALIGNMENT.upper()} Umeyama alignment of camera centres; RPE: "
        "RMSE over consecutive frames (no alignment); "
        f"s/frame = mean wall time per frame; OMP_NUM_THREADS={document['omp_num_threads']}."
    ]
    for row in document["rows"]:
        if "failures" in row:
            lines.append(
                f"{row['method']}: {row['failures']} failed pair(s); "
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
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Run the selected methods, write OUT/seven_scenes.json, and return its document."""
    parse_frames(args.frames)  # a malformed selection fails before any work
    resolution = parse_resolution(args.resolution)
    sequence = open_sequence(args.data, "7scenes", resolution, args.frames)
    ground_truth(sequence)  # no ground truth: fail before running anything
    rows: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    if args.skip_ours:
        skipped["ours"] = "--skip-ours"
    else:
        rows.append(our_row(sequence, args.frames, args.out / OURS_DIR, progress=not args.quiet))
    if args.skip_open3d:
        skipped["open3d"] = "--skip-open3d"
    else:
        try:
            rows.append(open3d_row(sequence))
        except BaselineUnavailable as exc:
            print(f"note: Open3D baseline skipped: {exc}", file=sys.stderr)
            skipped["open3d"] = str(exc)
    document = {
        "benchmark": "seven_scenes",
        "data": str(Path(args.data).resolve()),
        "sequence": sequence.name,
        "frames": args.frames,
        "frame_count": len(sequence),
        "frame_indices": [sequence.frame_indices[0], sequence.frame_indices[-1]],
        "resolution": f"{resolution[0]}x{resolution[1]}",
        **run_environment(),
        "rows": rows,
        "skipped": skipped,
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
    print("\n".join(notes(document)))
    print(f"\nwritten: {args.out / RESULT_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
