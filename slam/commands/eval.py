"""`slam eval DIR`: recompute metrics.json of a finished `slam run` from its checkpoint.

The checkpoint (`DIR/checkpoint.pt`, written by `slam.runner`) holds the final map, the estimated poses, the
resolved config, where the data was read (path, format, resolution, frame selection), the tree and the codec;
the data is read again from that path. The timing fields of the run are kept from the checkpoint (they
cannot be measured again), but for time_s["evaluation"]: this evaluation's own. `load_run` is shared with
`slam render`.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

from slam.commands import CommandError
from slam.config import MODES, ConfigError, SlamConfig, override
from slam.data import Sequence, open_sequence
from slam.evaluation import evaluate
from slam.render import Camera
from slam.resources import check_backend, check_device
from slam.runner import (
    CHECKPOINT,
    METRICS,
    RunTiming,
    format_summary,
    read_checkpoint,
    restore_refined,
    system_state,
)
from slam.semantics import SemanticCodec, build_codec
from slam.system import SlamError, SlamSystem
from slam.timing import add_sections
from treegen.atomic import atomic_write_text
from treegen.model import load_tree
from treegen.outputs import check_output


@dataclass(frozen=True)
class LoadedRun:
    """A finished (or interrupted) run restored from its checkpoint."""

    directory: Path
    state: dict
    system: SlamSystem
    codec: SemanticCodec
    tree: str | None  # tree file of a semantic run, None for codec none


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="recompute metrics.json of a finished run",
        description=(
            "Render the final map of the run in DIR at the estimated pose of its processed frames, score the "
            "renders against the dataset (read again from the path the run recorded) and write "
            "DIR/metrics.json (or --out). Timing fields are kept from the run."
        ),
    )
    parser.add_argument("run_dir", type=Path, metavar="DIR", help="output folder of `slam run`")
    parser.add_argument(
        "--every", type=int, default=None, metavar="K", help="evaluate every K-th frame (default: the run's)"
    )
    parser.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="ATE alignment: rgbd SE(3), mono Sim(3) (default: the run's mode)",
    )
    add_machine_arguments(parser)
    parser.add_argument("--out", type=Path, metavar="JSON", help="where to write (default DIR/metrics.json)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the --out file if it exists (default: refuse)"
    )
    parser.set_defaults(func=run)


def add_machine_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend", choices=("auto", "torch", "cpu", "gsplat"), help="renderer (default: the run's)"
    )
    parser.add_argument("--device", metavar="DEV", help="torch device, e.g. cpu or cuda (default: the run's)")


def run(args: argparse.Namespace) -> int:
    if args.every is not None and args.every < 1:
        raise CommandError(f"--every must be a positive integer, got {args.every}")
    if args.out is not None:  # a user's path: checked before the evaluation, and again before writing
        check_output(args.out, args.overwrite)
    loaded = load_run(args.run_dir, backend=args.backend, device=args.device)
    state = loaded.state
    every = args.every if args.every is not None else int(state.get("run", {}).get("eval_every", 1))
    sequence = open_recorded_sequence(loaded)
    started = time.perf_counter()
    metrics = evaluate(
        loaded.system, sequence, loaded.codec, every=every, mode=args.mode,
        backend=loaded.system.config.backend, tree=loaded.tree, timing=RunTiming(**state["timing"]).summary(),
    )  # fmt: skip
    metrics["time_s"] = add_sections(metrics["time_s"], {"evaluation": time.perf_counter() - started})
    out = args.out if args.out is not None else loaded.directory / METRICS
    if args.out is not None:
        check_output(args.out, args.overwrite)
    atomic_write_text(out, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    print(format_summary(metrics))
    print(f"wrote {out}")
    return 0


def load_run(run_dir: Path, *, backend: str | None = None, device: str | None = None) -> LoadedRun:
    """The system of `run_dir/checkpoint.pt` with its map, poses and codec (the dataset is not read)."""
    path = run_dir / CHECKPOINT
    if not run_dir.is_dir():
        raise CommandError(f"{run_dir}: no such directory")
    if not path.is_file():
        raise CommandError(f"{path}: no checkpoint; is {run_dir} the output folder of `slam run`?")
    state = read_checkpoint(path, CommandError)
    missing = [key for key in ("camera", "map", "history") if key not in state]
    if missing:
        raise CommandError(f"{path} is not a `slam run` checkpoint (missing {', '.join(missing)})")
    changes = {key: value for key, value in (("backend", backend), ("device", device)) if value is not None}
    try:
        config = override(SlamConfig.from_dict(state["config"]), changes)
    except ConfigError as exc:
        raise CommandError(f"{path}: {exc}") from None
    check_device(config.device)
    check_backend(config.backend, config.device)
    kind = config.semantics.codec
    if state["codec"] != kind:
        raise CommandError(f"{path}: codec {state['codec']!r} differs from its config's {kind!r}")
    tree = None if kind == "none" else str(state["tree"])
    codec = build_codec(None if tree is None else load_tree(tree), kind)
    try:
        system = SlamSystem(config, Camera(**state["camera"]), codec)
        system.load_state_dict(system_state(state, system))
        restore_refined(state, system)
    except (SlamError, ValueError, RuntimeError) as exc:
        raise CommandError(f"{path}: cannot restore the run: {exc}") from None
    if system.frames_processed == 0:
        raise CommandError(f"{path}: the checkpoint holds no processed frame")
    return LoadedRun(run_dir, state, system, codec, tree)


def open_recorded_sequence(loaded: LoadedRun) -> Sequence:
    """The dataset selection the run processed, at its processing resolution."""
    data = loaded.state["data"]
    sequence = open_sequence(data["path"], data["format"], data["resolution"], data["frames"])
    if sequence.camera != loaded.system.camera:
        raise CommandError(
            f"{data['path']} now gives the camera {sequence.camera}, the run used {loaded.system.camera}"
        )
    done = loaded.system.history.frame_indices
    if sequence.frame_indices[: len(done)] != done:
        raise CommandError(
            f"{data['path']}: the selection {data['frames'] or 'all'} no longer starts with the "
            f"{len(done)} frames the run processed"
        )
    return sequence
