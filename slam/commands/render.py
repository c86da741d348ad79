"""`slam render DIR`: render the saved map of a run at a processed frame's estimated pose or at any pose.

    slam render out/room0                         # colour at the last processed frame -> PNG
    slam render out/room0 --level 0 --frame 40    # root-level semantics at frame 40, with a legend
    slam render out/room0 --what depth --pose "1.2 0.1 1.5 0 0 0 1"   # TUM pose (timestamp optional)

Colour is written pixel for pixel at the run's processing resolution; depth and semantics as a figure with a
colorbar / legend of the classes shown. Only the checkpoint is read, not the dataset.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from slam.commands import CommandError
from slam.commands.eval import add_machine_arguments, load_run
from slam.evaluation import FrameRender, estimated_world_to_camera, render_at
from slam.metrics.trajectory import TrajectoryError, poses_from_tum_rows, read_tum
from slam.pose import invert_pose
from slam.semantics import SemanticCodec
from slam.semantics.palette import hierarchy_palettes, write_png
from slam.visualize import depth_figure, save_figure, semantic_figure
from treegen.outputs import check_output

WHAT = ("color", "depth", "semantic")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render",
        help="render the saved map of a run (colour, depth or a semantic level)",
        description=(
            "Render the final map of the run in DIR at the estimated pose of a processed frame (--frame, "
            "default the last) or at a given camera-to-world pose (--pose) and write a PNG."
        ),
    )
    parser.add_argument("run_dir", type=Path, metavar="DIR", help="output folder of `slam run`")
    parser.add_argument(
        "--what", choices=WHAT, help="what to render (default: semantic with --level, else color)"
    )
    parser.add_argument(
        "--level",
        type=int,
        metavar="L",
        help="tree level of a semantic render: 0 = root level, -1 = leaves (default -1)",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--frame", type=int, metavar="I", help="dataset index of a processed frame")
    where.add_argument(
        "--pose",
        metavar="TUM",
        help="camera-to-world pose 'tx ty tz qx qy qz qw' (a leading timestamp is allowed) or a TUM file "
        "with one pose",
    )
    parser.add_argument(
        "-o", "--output", type=Path, metavar="PNG", help="output file (default DIR/renders/...)"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the -o file if it exists (default: refuse)"
    )
    add_machine_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.output is not None:  # a user's path: checked before loading, and again before writing
        check_output(args.output, args.overwrite)
    what = args.what or ("semantic" if args.level is not None else "color")
    if args.level is not None and what != "semantic":
        raise CommandError(f"--level is for semantic renders, not --what {what}")
    loaded = load_run(args.run_dir, backend=args.backend, device=args.device)
    system, codec = loaded.system, loaded.codec
    if what == "semantic" and codec.hierarchy is None:
        raise CommandError(
            f"{args.run_dir}: the run has no semantics (codec {codec.kind}); render color or depth"
        )
    if args.pose is not None:
        world_to_camera = invert_pose(torch.from_numpy(parse_pose(args.pose)))
        label = "pose"
    else:
        frame = args.frame if args.frame is not None else system.history.frame_indices[-1]
        world_to_camera = estimated_world_to_camera(system, frame)  # SlamError if not processed
        label = f"frame_{frame:06d}"
    level = None
    if what == "semantic":
        level = _level_index(args.level if args.level is not None else -1, codec.hierarchy.num_levels)
    suffix = what if level is None else f"semantic_level{level}"
    out = args.output or loaded.directory / "renders" / f"render_{label}_{suffix}.png"
    with torch.no_grad():
        rendered = render_at(
            system,
            world_to_camera,
            system.camera,
            codec if level is not None else None,
            system.config.backend,
        )
    if args.output is not None:
        check_output(args.output, args.overwrite)
    _write(out, rendered, codec, level, what)
    print(f"wrote {out}")
    return 0


def _write(out: Path, rendered: FrameRender, codec: SemanticCodec, level: int | None, what: str) -> None:
    if what == "color":
        rgb = rendered.color.clamp(0.0, 1.0).permute(1, 2, 0).cpu().numpy()
        write_png(out, np.round(rgb * 255.0).astype(np.uint8))
    elif what == "depth":
        save_figure(out, depth_figure(rendered.depth[0].cpu().numpy(), None))
    else:
        palette = hierarchy_palettes(codec.hierarchy)[level]
        pred = rendered.levels[level].cpu().numpy()
        save_figure(out, semantic_figure(pred, None, codec.hierarchy, level, palette))


def parse_pose(text: str) -> np.ndarray:  # -> [4, 4] float64 camera-to-world
    """A TUM pose line ('[timestamp] tx ty tz qx qy qz qw') or a TUM file holding exactly one pose."""
    path = Path(text).expanduser()
    try:
        if path.is_file():
            trajectory = read_tum(path)
            if len(trajectory) != 1:
                raise CommandError(f"--pose {path}: the file holds {len(trajectory)} poses; give one")
            return trajectory.poses[0]
        fields = text.replace(",", " ").split()
        if len(fields) not in (7, 8):
            raise CommandError(
                f"--pose {text!r}: expected 7 numbers 'tx ty tz qx qy qz qw' (or 8 with a leading "
                f"timestamp) or an existing TUM file; got {len(fields)} fields"
            )
        try:
            values = np.array([float(v) for v in fields[-7:]])
        except ValueError:
            raise CommandError(f"--pose {text!r}: not a number") from None
        if not np.isfinite(values).all():
            raise CommandError(f"--pose {text!r}: NaN or infinite value")
        return poses_from_tum_rows(values[None])[0]
    except TrajectoryError as exc:
        raise CommandError(f"--pose: {exc}") from None


def _level_index(level: int, count: int) -> int:
    if not -count <= level < count:
        raise CommandError(
            f"--level {level}: the tree has {count} levels (0..{count - 1}, or -1 for the leaves)"
        )
    return level % count
