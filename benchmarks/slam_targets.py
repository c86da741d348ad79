"""Check the RGB-D SLAM targets of issue 4 and print PASS/FAIL per target.

    python -m benchmarks.slam_targets --out outputs/targets                 # every target (hours)
    python -m benchmarks.slam_targets --out outputs/targets --only memory mapping max_gaussians

Targets (name: what is measured; every run is a cell of `benchmarks.cells`, so a report folder shares them):
- synthetic: our synthetic room, 160x120, 100 frames, one-hot: ATE RMSE <= 1 cm, leaf mIoU >= 85 %,
  PSNR >= 28 dB, depth L1 <= 1 cm.
- room0: Replica room0 (20 frames) at 600x340 (preset replica): PSNR >= 30 dB, depth L1 <= 1 cm, ATE <= 1 cm.
- seven_scenes: 7-Scenes redkitchen frames 0-399 at 320x240, codec none (a cell), vs Open3D RGB-D odometry
  on the same frames (benchmarks.seven_scenes, optional): our ATE RMSE < Open3D's.
- speed: the synthetic run: median s/frame <= 3, with tracking/mapping ms per iteration and iterations/frame.
- memory: Replica tree, synthetic room (12 frames): bytes per Gaussian one-hot <= 0.35x flat, binary <= 0.22x.
- mapping: the same runs: one-hot mapping ms/iter <= 0.5x flat (one invocation, runs interleaved by codec).
- budgets: s/frame, single thread: 160x120 <= 3 (the synthetic run), 7-Scenes 320x240 <= 20 (frames 0-19),
  Replica 600x340 <= 100 (the room0 run). TUM: no TUM sequence in the data folder (skipped).
- max_gaussians: a 5-frame synthetic run with max_gaussians 5000: final Gaussians <= 5000.
Monocular targets (issue 5; `simulated` depth prior, one-hot, 160x120):
- mono_synthetic: our synthetic room, 100 frames: ATE RMSE after Sim(3) <= 3 cm, PSNR >= 25 dB, leaf mIoU
  >= 75 %, median s/frame <= 3.
- mono_uncorrected: the same run with the scale/shift correction off; its ATE must exceed the corrected
  run's (what the correction buys); ATE, PSNR and mIoU are reported.
- mono_seven_scenes: 7-Scenes redkitchen frames 0-199: ATE (Sim(3)) and PSNR reported, next to the paper's
  TUM monocular numbers for orientation (fr1/desk 6.20 cm / 21.91 dB, fr2/xyz 3.22 cm / 24.67 dB).

stdout: one JSON object {"targets": [...], "machine", "commit", "date", "threads"}, then a table
target | measured | threshold | verdict. The JSON also goes to OUT/targets.json and each check to
OUT/results.jsonl ("kind": "target"). A target whose data or optional baseline is absent is SKIP with the
reason; a number with no threshold is INFO. Exit status 0 whatever the verdicts (they are recorded); 2 for
bad arguments, 130 on Ctrl-C.
"""

# ruff: noqa: E402  (the thread setting must precede the imports that load torch)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported by slam.*

import argparse
import json
import operator
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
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
from benchmarks.report import open3d_baseline
from slam.evaluation import BYTES_PER_MB
from treegen.atomic import atomic_write_text
from treegen.errors import TreegenError

RESULT_FILE = "targets.json"
INTERRUPTED_EXIT = 130
COMPARISONS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le,
    ">=": operator.ge,
    "<": operator.lt,
    ">": operator.gt,
}


@dataclass(frozen=True)
class TargetPlan:
    """The runs the targets are measured on (tests shrink them with `scale="tiny"`; thresholds stay)."""

    synthetic: SynthScene
    memory: SynthScene
    room0: tuple[tuple[int, int], str]
    seven_scenes: tuple[tuple[int, int], str]
    seven_budget: tuple[tuple[int, int], str]
    cap_scene: SynthScene
    cap: int
    mono: SynthScene
    mono_seven_scenes: tuple[tuple[int, int], str]


PLANS = {
    "issue": TargetPlan(
        synthetic=SynthScene(0, 100, (160, 120)),
        memory=SynthScene(0, 12, (160, 120)),  # the quick report's seed-0 runs: shared
        room0=((600, 340), "0:20"),
        seven_scenes=((320, 240), "0:400"),
        seven_budget=((320, 240), "0:20"),
        cap_scene=SynthScene(0, 5, (160, 120)),
        cap=5000,
        mono=SynthScene(0, 100, (160, 120)),
        mono_seven_scenes=((160, 120), "0:200"),
    ),
    "tiny": TargetPlan(
        synthetic=SynthScene(0, 3, (64, 48)),
        memory=SynthScene(0, 3, (64, 48)),
        room0=((64, 48), "0:3"),
        seven_scenes=((64, 48), "0:3"),
        seven_budget=((64, 48), "0:3"),
        cap_scene=SynthScene(0, 2, (64, 48)),
        cap=500,
        mono=SynthScene(0, 3, (64, 48)),
        mono_seven_scenes=((64, 48), "0:3"),
    ),
}


@dataclass(frozen=True)
class Check:
    """One measured number against its threshold; verdict PASS, FAIL or SKIP (with the reason)."""

    target: str
    quantity: str
    measured: float | None
    comparison: str
    threshold: float
    verdict: str
    detail: str = ""

    @classmethod
    def of(
        cls,
        target: str,
        quantity: str,
        measured: float | None,
        comparison: str,
        threshold: float,
        detail: str = "",
    ) -> Check:
        if measured is None:
            return cls(target, quantity, None, comparison, threshold, "FAIL", detail or "not measured")
        passed = COMPARISONS[comparison](measured, threshold)
        return cls(target, quantity, measured, comparison, threshold, "PASS" if passed else "FAIL", detail)

    @classmethod
    def skipped(cls, target: str, quantity: str, comparison: str, threshold: float, reason: str) -> Check:
        return cls(target, quantity, None, comparison, threshold, "SKIP", reason)

    @classmethod
    def reported(cls, target: str, quantity: str, measured: float | None, detail: str = "") -> Check:
        """A number the issue asks to report, with no threshold."""
        return cls(target, quantity, measured, "", 0.0, "INFO", detail)


def synthetic_target_cell(plan: TargetPlan) -> Cell:
    return synthetic_cell(plan.synthetic, "onehot")


def room0_cell(plan: TargetPlan) -> Cell:
    resolution, frames = plan.room0
    return dataset_cell("replica-room0", "replica", resolution, frames, "onehot")


def memory_cell(plan: TargetPlan, codec: str) -> Cell:
    return synthetic_cell(plan.memory, codec)


def seven_scenes_cell(resolution: tuple[int, int], frames: str) -> Cell:
    return dataset_cell("7scenes-redkitchen", "7scenes", resolution, frames, "none")


def mono_synthetic_cell(plan: TargetPlan, correction: bool) -> Cell:
    return synthetic_cell(plan.mono, "onehot", tag=mono_tag(correction), overrides=mono_overrides(correction))


def mono_seven_scenes_cell(plan: TargetPlan) -> Cell:
    resolution, frames = plan.mono_seven_scenes
    return dataset_cell(
        "7scenes-redkitchen", "7scenes", resolution, frames, "none", tag=mono_tag(True),
        overrides=mono_overrides(True),
    )  # fmt: skip


class Targets:
    """Runs the cells behind the targets (each at most once per invocation) and produces the checks."""

    def __init__(self, runner: CellRunner, plan: TargetPlan) -> None:
        self.runner = runner
        self.plan = plan
        self._results: dict[str, CellResult | CellSkipped] = {}

    def result(self, cell: Cell) -> CellResult:
        """The cell's result; raises CellSkipped (remembered) when its inputs are absent."""
        if cell.name not in self._results:
            try:
                self._results[cell.name] = self.runner.run(cell)
            except CellSkipped as exc:
                self._results[cell.name] = exc
        outcome = self._results[cell.name]
        if isinstance(outcome, CellSkipped):
            raise outcome
        return outcome

    # ----- targets -------------------------------------------------------------------------------------
    def synthetic(self) -> list[Check]:
        m = self.result(synthetic_target_cell(self.plan)).metrics
        return [
            Check.of("synthetic", "ATE RMSE cm", m.get("ate_rmse_cm"), "<=", 1.0),
            Check.of("synthetic", "leaf mIoU %", m.get("miou"), ">=", 85.0),
            Check.of("synthetic", "PSNR dB", m.get("psnr"), ">=", 28.0),
            Check.of("synthetic", "depth L1 cm", m.get("depth_l1_cm"), "<=", 1.0),
        ]

    def room0(self) -> list[Check]:
        m = self.result(room0_cell(self.plan)).metrics
        return [
            Check.of("room0", "PSNR dB", m.get("psnr"), ">=", 30.0),
            Check.of("room0", "depth L1 cm", m.get("depth_l1_cm"), "<=", 1.0),
            Check.of("room0", "ATE RMSE cm", m.get("ate_rmse_cm"), "<=", 1.0),
        ]

    def seven_scenes(self) -> list[Check]:
        quantity = "ours ATE RMSE cm vs Open3D's"
        resolution, frames = self.plan.seven_scenes
        ours = self.result(seven_scenes_cell(resolution, frames)).metrics
        rows, notes = open3d_baseline(self.runner, resolution, frames)
        if not rows:
            return [Check.skipped("seven_scenes", quantity, "<", 0.0, " ".join(notes))]
        (theirs,) = rows
        detail = (
            f"{ours['frames']} frames at {ours['resolution']}; Open3D {theirs['ate_rmse_cm']:.3f} cm; RPE "
            f"ours {_num(ours.get('rpe_trans_cm'))} cm / {_num(ours.get('rpe_rot_deg'))} deg per frame, "
            f"Open3D {_num(theirs.get('rpe_trans_cm'))} cm / {_num(theirs.get('rpe_rot_deg'))} deg"
        )
        return [
            Check.of("seven_scenes", quantity, ours.get("ate_rmse_cm"), "<", theirs["ate_rmse_cm"], detail)
        ]

    def speed(self) -> list[Check]:
        result = self.result(synthetic_target_cell(self.plan))
        m, b = result.metrics, result.breakdown
        detail = (
            f"tracking {_num(m.get('tracking_ms_per_iter'), 1)} ms/iter x "
            f"{_num(b.get('tracking_iters_per_frame'), 1)} iter/frame, mapping "
            f"{_num(m.get('mapping_ms_per_iter'), 1)} ms/iter x "
            f"{_num(b.get('mapping_iters_per_frame'), 1)} iter/frame; {m['frames']} frames at "
            f"{m['resolution']}, backend {self.runner.environment['backend']}"
        )
        quantity = f"median s/frame, one-hot, {m['resolution']}"
        return [Check.of("speed", quantity, m.get("s_per_frame"), "<=", 3.0, detail)]

    def memory(self) -> list[Check]:
        per_gaussian = {
            codec: _bytes_per_gaussian(self.result(memory_cell(self.plan, codec)).metrics)
            for codec in ("flat", "onehot", "binary")
        }
        flat = per_gaussian["flat"]
        detail = ", ".join(f"{codec} {value:.1f} B" for codec, value in per_gaussian.items())
        return [
            Check.of(
                "memory", "bytes/Gaussian one-hot / flat", per_gaussian["onehot"] / flat, "<=", 0.35, detail
            ),
            Check.of(
                "memory", "bytes/Gaussian binary / flat", per_gaussian["binary"] / flat, "<=", 0.22, detail
            ),
        ]

    def mapping(self) -> list[Check]:
        flat = self.result(memory_cell(self.plan, "flat")).metrics.get("mapping_ms_per_iter")
        onehot = self.result(memory_cell(self.plan, "onehot")).metrics.get("mapping_ms_per_iter")
        ratio = None if flat is None or onehot is None else onehot / flat
        detail = f"one-hot {_num(onehot, 1)} ms/iter, flat {_num(flat, 1)} ms/iter"
        return [Check.of("mapping", "mapping ms/iter one-hot / flat", ratio, "<=", 0.5, detail)]

    def budgets(self) -> list[Check]:
        checks = []
        runs = (
            ("synthetic", synthetic_target_cell(self.plan), 3.0),
            ("7-Scenes", seven_scenes_cell(*self.plan.seven_budget), 20.0),
            ("Replica", room0_cell(self.plan), 100.0),
        )
        for label, cell, budget in runs:
            width, height = cell.resolution
            quantity = f"s/frame {label} {width}x{height}"
            try:
                m = self.result(cell).metrics
            except CellSkipped as exc:
                checks.append(Check.skipped("budgets", quantity, "<=", budget, exc.reason))
                continue
            checks.append(
                Check.of("budgets", quantity, m.get("s_per_frame"), "<=", budget, f"{m['frames']} frames")
            )
        checks.append(
            Check.skipped("budgets", "s/frame TUM 320x240", "<=", 20.0, "no TUM sequence in the data folder")
        )
        return checks

    def max_gaussians(self) -> list[Check]:
        cap = self.plan.cap
        cell = synthetic_cell(
            self.plan.cap_scene, "onehot", tag=f"max-gaussians-{cap}", overrides={"max_gaussians": cap}
        )
        m = self.result(cell).metrics
        return [
            Check.of("max_gaussians", f"final Gaussians (cap {cap})", m.get("gaussians"), "<=", float(cap))
        ]

    def mono_synthetic(self) -> list[Check]:
        result = self.result(mono_synthetic_cell(self.plan, correction=True))
        m, b = result.metrics, result.breakdown
        detail = (
            f"Sim(3) scale {_num(m.get('ate_scale'))}; tracking {_num(m.get('tracking_ms_per_iter'), 1)} "
            f"ms/iter x {_num(b.get('tracking_iters_per_frame'), 1)}, mapping "
            f"{_num(m.get('mapping_ms_per_iter'), 1)} ms/iter x {_num(b.get('mapping_iters_per_frame'), 1)}"
        )
        return [
            Check.of("mono_synthetic", "ATE RMSE cm (Sim(3))", m.get("ate_rmse_cm"), "<=", 3.0, detail),
            Check.of("mono_synthetic", "PSNR dB", m.get("psnr"), ">=", 25.0),
            Check.of("mono_synthetic", "leaf mIoU %", m.get("miou"), ">=", 75.0),
            Check.of("mono_synthetic", "median s/frame", m.get("s_per_frame"), "<=", 3.0),
            Check.reported("mono_synthetic", "depth L1 cm (x Sim(3) scale)", m.get("depth_l1_cm")),
        ]

    def mono_uncorrected(self) -> list[Check]:
        corrected = self.result(mono_synthetic_cell(self.plan, correction=True)).metrics
        raw = self.result(mono_synthetic_cell(self.plan, correction=False)).metrics
        quantity = "ATE RMSE cm without correction vs with"
        reference = corrected.get("ate_rmse_cm")
        measured = raw.get("ate_rmse_cm")
        if reference is None:
            missing = "corrected ATE not measured"
            versus = Check("mono_uncorrected", quantity, measured, ">", 0.0, "FAIL", missing)
        else:
            detail = f"corrected {_num(reference)} cm"
            versus = Check.of("mono_uncorrected", quantity, measured, ">", reference, detail)
        return [
            versus,
            Check.reported("mono_uncorrected", "PSNR dB", raw.get("psnr")),
            Check.reported("mono_uncorrected", "leaf mIoU %", raw.get("miou")),
            Check.reported("mono_uncorrected", "Gaussians", raw.get("gaussians")),
        ]

    def mono_seven_scenes(self) -> list[Check]:
        m = self.result(mono_seven_scenes_cell(self.plan)).metrics
        paper = "paper, TUM mono: fr1/desk 6.20 cm, 21.91 dB; fr2/xyz 3.22 cm, 24.67 dB"
        where = f"{m['frames']} frames at {m['resolution']}"
        return [
            Check.reported("mono_seven_scenes", "ATE RMSE cm (Sim(3))", m.get("ate_rmse_cm"), where),
            Check.reported("mono_seven_scenes", "PSNR dB", m.get("psnr"), paper),
            Check.reported("mono_seven_scenes", "median s/frame", m.get("s_per_frame")),
        ]


TARGET_NAMES = (
    "synthetic",
    "room0",
    "seven_scenes",
    "speed",
    "memory",
    "mapping",
    "budgets",
    "max_gaussians",
    "mono_synthetic",
    "mono_uncorrected",
    "mono_seven_scenes",
)


def run_targets(targets: Targets, names: list[str]) -> list[Check]:
    checks: list[Check] = []
    for name in names:
        print(f"benchmarks.slam_targets: {name}", file=sys.stderr)
        try:
            produced = getattr(targets, name)()
        except CellSkipped as exc:
            produced = [Check.skipped(name, "all", "", 0.0, exc.reason)]
        except TreegenError as exc:
            produced = [Check(name, "all", None, "", 0.0, "FAIL", f"run failed: {exc}")]
        for check in produced:
            targets.runner.record("target", **asdict(check))
        checks += produced
    return checks


def _bytes_per_gaussian(metrics: dict[str, Any]) -> float:
    return metrics["params_mb"] * BYTES_PER_MB / metrics["gaussians"]


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(checks: list[Check]) -> str:
    lines = ["| target | measured | threshold | verdict | detail |", "|---|---|---|---|---|"]
    for c in checks:
        threshold = f"{c.comparison} {c.threshold:g}" if c.comparison else "-"
        lines.append(
            f"| {c.target}: {c.quantity} | {_num(c.measured)} | {threshold} | {c.verdict} | {c.detail} |"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.slam_targets", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("outputs/targets"),
        metavar="DIR",
        help="folder of the runs and targets.json (default outputs/targets; reuses finished runs)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        choices=TARGET_NAMES,
        metavar="NAME",
        help=f"check only these targets: {', '.join(TARGET_NAMES)}",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--progress", action="store_true", help="progress bars of the SLAM runs")
    parser.add_argument("--scale", choices=tuple(PLANS), default="issue", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    runner = CellRunner(args.out, progress=args.progress)
    targets = Targets(runner, PLANS[args.scale])
    try:
        checks = run_targets(targets, list(args.only or TARGET_NAMES))
    except KeyboardInterrupt:
        print("benchmarks.slam_targets: interrupted; re-run the same command to continue", file=sys.stderr)
        return INTERRUPTED_EXIT
    env = runner.environment
    document = {
        "targets": [asdict(check) for check in checks],
        "machine": env["machine"],
        "backend": env["backend"],
        "threads": torch.get_num_threads(),
        "commit": env["commit"],
        "dirty": env["dirty"],
        "date": env["date"],
    }
    text = json.dumps(document, indent=2, allow_nan=False)
    atomic_write_text(args.out / RESULT_FILE, text + "\n")
    print(text)
    print()
    print(format_table(checks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
