"""Tracking benchmark: what one Levenberg-Marquardt iteration costs, in forward renders of the same map.

    python -m benchmarks.tracking                    # 160x120/50k and 320x240/200k Gaussians, cpu backend
    python -m benchmarks.tracking --cells 320x240/200000 --backend torch --out outputs/bench

Per cell: a map of Gaussians on the surfaces of a room (`tests/render_scenes.plausible_scene`, ~20 per
pixel), the frame it renders at the identity pose as the target, and a start 1 cm / 0.5 degree away. In one
process, interleaved: a forward render of colour and depth (what tracking composites), and tracking with
each Jacobian (analytic at pixel strides 1 and 2, and finite differences), each the median of repeats.
An LM iteration's cost is the tracking time divided by its iterations; the ratio to the forward render is
the number the speed target reads (<= 2.5). The pose error after tracking is printed beside it.

OUT/tracking.json (atomic) holds the rows with `benchmarks.machine.environment()`; stdout a markdown table.
"""

# ruff: noqa: E402  (the thread setting must precede the imports that load torch)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.machine import REPO, environment
from slam.config import TrackingConfig
from slam.pose import invert_pose, pose_distance, se3_exp
from slam.tracking import FrozenMap, TrackingTarget, track
from treegen.atomic import atomic_write_text

DEFAULT_CELLS = ("160x120/50000", "320x240/200000")
VARIANTS = {  # label -> TrackingConfig changes
    "analytic": {"jacobian": "analytic", "jacobian_stride": 1},
    "analytic, stride 2": {"jacobian": "analytic", "jacobian_stride": 2},
    "finite differences": {"jacobian": "fd"},
}
REPEATS = 5
START_OFFSET = (0.006, -0.005, 0.006, 0.004, -0.005, 0.003)  # twist: ~1 cm, ~0.5 degrees


def parse_cell(text: str) -> tuple[int, int, int]:
    try:
        size, count = text.split("/")
        width, height = (int(v) for v in size.lower().split("x"))
        return width, height, int(count)
    except ValueError:
        raise argparse.ArgumentTypeError(f"cell {text!r} is not WxH/N, e.g. 320x240/200000") from None


def scene(width: int, height: int, count: int):  # noqa: ANN201 - (FrozenMap, TrackingTarget, Camera)
    sys.path.insert(0, str(REPO / "tests"))
    from render_scenes import plausible_scene

    gaussians = plausible_scene(width, height, count, 0)
    frozen = FrozenMap(gaussians.means_cam, gaussians.radii, gaussians.opacities, gaussians.values[:, :3])
    image, alpha = frozen.render(torch.eye(4, dtype=torch.float64), gaussians.camera, "torch")
    covered = alpha > 0.5
    target = TrackingTarget(
        (image[:3] / alpha.clamp(min=1e-6)).clamp(0, 1),
        torch.where(covered, image[3] / alpha.clamp(min=1e-6), 0.0)[None],
    )
    return frozen, target, gaussians.camera


def measure_cell(width: int, height: int, count: int, backend: str) -> list[dict]:
    frozen, target, camera = scene(width, height, count)
    truth = torch.eye(4, dtype=torch.float64)
    start = se3_exp(torch.tensor(START_OFFSET, dtype=torch.float64)) @ truth
    forward, runs = [], {label: [] for label in VARIANTS}
    results = {}
    for _ in range(REPEATS):  # interleaved, so a busy moment of the machine hits every variant alike
        started = time.perf_counter()
        frozen.render(start, camera, backend)
        forward.append(time.perf_counter() - started)
        for label, changes in VARIANTS.items():
            result = track(frozen, target, camera, start, TrackingConfig(**changes), backend)
            runs[label].append(result.seconds / max(result.iterations, 1))
            results[label] = result
    forward_ms = 1000.0 * statistics.median(forward)
    rows = []
    for label, per_iteration in runs.items():
        result = results[label]
        metres, radians = pose_distance(invert_pose(result.world_to_camera), invert_pose(truth))
        iteration_ms = 1000.0 * statistics.median(per_iteration)
        rows.append({
            "cell": f"{width}x{height}/{count}", "jacobian": label, "backend": backend,
            "forward_ms": forward_ms, "iteration_ms": iteration_ms,
            "renders_per_iteration": iteration_ms / forward_ms, "iterations": result.iterations,
            "render_passes": result.renders, "error_cm": 100.0 * metres, "error_deg": math.degrees(radians),
        })  # fmt: skip
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| cell | Jacobian | forward (ms) | LM iteration (ms) | forward renders per iteration | iterations | "
        "error after (cm / deg) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['cell']} | {r['jacobian']} | {r['forward_ms']:.1f} | {r['iteration_ms']:.1f} | "
            f"{r['renders_per_iteration']:.2f} | {r['iterations']} | "
            f"{r['error_cm']:.3f} / {r['error_deg']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    default_cells = [parse_cell(cell) for cell in DEFAULT_CELLS]
    parser.add_argument("--cells", nargs="+", type=parse_cell, default=default_cells, help="WxH/N")
    parser.add_argument("--backend", default="cpu", choices=("cpu", "torch"))
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks"))
    args = parser.parse_args(argv)
    rows = [row for cell in args.cells for row in measure_cell(*cell, args.backend)]
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"environment": environment(), "repeats": REPEATS, "rows": rows}
    atomic_write_text(args.out / "tracking.json", json.dumps(record, indent=2) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
