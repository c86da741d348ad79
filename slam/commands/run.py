"""`slam run`: semantic Gaussian-splatting SLAM on a dataset (or the generated synthetic room) into --out."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from slam.commands import CommandError
from slam.config import BACKEND_NAMES, MODES, SPEEDS, SlamConfig, override
from slam.data import FORMAT_NAMES, detect_format, open_sequence, parse_resolution
from slam.runner import (
    CONFIG,
    EXTENSION_DIR,
    PRESET_BY_FORMAT,
    SYNTHETIC_PRESET,
    RunSettings,
    ensure_not_upsampled,
    execute_run,
    load_run_config,
    resolve_preset,
    resolve_tree,
)
from slam.semantics import CODEC_KINDS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run RGB-D or monocular semantic SLAM on a sequence; write trajectory, map, renders, metrics",
        description=(
            "Track and map an RGB-D (or, with --mode mono, a colour-only) sequence with semantic Gaussians. "
            "Without --data the synthetic room is "
            "generated into OUT/scene/ and processed. OUT receives trajectory.txt (TUM), map.ply (3DGS "
            "layout plus the semantic embedding), metrics.json (written last: it marks a finished run), "
            "config.yaml "
            "(the resolved config), renders/, trajectory.png and checkpoint.pt. Options not given come from "
            "the preset (--config, else the one of the detected dataset format); --resume without --config "
            "starts from the run's own config.yaml."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        metavar="PATH",
        help="sequence folder (default: the synthetic room)",
    )
    parser.add_argument(
        "--format", choices=("auto", *FORMAT_NAMES), default=None, help="dataset layout (default auto)"
    )
    parser.add_argument(
        "--tree",
        default=None,
        metavar="TREE",
        help="tree file or shipped tree name (default: the preset's, else replica_v2.json)",
    )
    parser.add_argument("--codec", choices=CODEC_KINDS, default=None, help="semantic code (default: preset)")
    parser.add_argument(
        "--config",
        default=None,
        metavar="FILE|PRESET",
        help="YAML config (partial SlamConfig plus a run: section, e.g. a previous run's config.yaml) or a "
        "shipped preset name: synthetic, replica, replica_full, tum, tum_full, scannet, scannet_full, "
        "7scenes, 7scenes_full (default: the preset of the detected format)",
    )
    parser.add_argument(
        "--resolution", default=None, metavar="WxH", help="processing resolution; inputs are resized"
    )
    parser.add_argument(
        "--frames",
        default=None,
        metavar="START:END[:STEP]",
        help="dataset frame indices to process, Python slice semantics, END exclusive (default all)",
    )
    parser.add_argument("--backend", choices=BACKEND_NAMES, default=None, help="renderer (default auto)")
    parser.add_argument("--device", default=None, help="torch device: cpu, cuda, cuda:1, ... (default cpu)")
    parser.add_argument("--seed", type=int, default=None, metavar="N", help="random seed (default 0)")
    parser.add_argument(
        "--max-gaussians", type=int, default=None, metavar="N", help="upper bound on the map size"
    )
    parser.add_argument(
        "--mode", choices=MODES, default=None,
        help="rgbd: sensor depth; mono: colour only, depth from --depth-prior (default: preset, rgbd)",
    )  # fmt: skip
    parser.add_argument(
        "--depth-prior", default=None, metavar="SOURCE",
        help="mono: none (constant-depth start), simulated (distorted GT depth, for benchmarks), dir:PATH "
        "(pre-computed depth maps, one per frame) or dust3r (a local checkpoint, see "
        "docs/slam.md#depth-priors); default none",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last checkpoint"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="write into an --out that holds other files or another run (files of the same names are "
        "replaced; OUT/scene/ is never replaced unless `slam synth` made it)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="N",
        help="checkpoint every N frames (default 10)",
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="K",
        help="evaluate the final map at every K-th processed frame (default 1)",
    )
    parser.add_argument(
        "--speed",
        choices=tuple(SPEEDS),
        default=None,
        help="fast: map every 5th frame, subsampled tracking Jacobian, short refinement; balanced: the "
        "preset as it is (default); accurate: map every frame, longer refinement (docs/results.md)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config, section = _base_config(args)
    if args.speed is not None:
        config = override(config, SPEEDS[args.speed])
    config = override(config, _config_changes(args))
    if args.depth_prior is not None and config.mode != "mono":
        raise CommandError("--depth-prior is for monocular runs: add --mode mono (or mode: mono in --config)")
    settings = RunSettings.from_section(
        section,
        data=args.data,
        format=args.format,
        resolution=None if args.resolution is None else parse_resolution(args.resolution),
        frames=args.frames,
        tree=None if args.tree is None else resolve_tree(args.tree),
        checkpoint_every=args.checkpoint_every,
        eval_every=args.eval_every,
    )
    if args.resolution is None and settings.data is not None and settings.resolution is not None:
        native = open_sequence(settings.data, settings.format).native_camera
        capped = ensure_not_upsampled(settings.resolution, (native.width, native.height))
        settings = replace(settings, resolution=capped)
    if args.resume and args.overwrite:
        raise CommandError("--resume continues the run in --out, --overwrite replaces it: pass one of them")
    return execute_run(
        config, settings, args.out, resume=args.resume, overwrite=args.overwrite, progress=not args.quiet
    )


def _base_config(args: argparse.Namespace) -> tuple[SlamConfig, dict[str, Any]]:
    """The --config file; on --resume the run's own config.yaml (an interrupted extension's first); else
    the preset of the data's format (synthetic without --data)."""
    if args.config is not None:
        return load_run_config(resolve_preset(args.config))
    for folder in (args.out / EXTENSION_DIR, args.out):
        if args.resume and (folder / CONFIG).is_file():
            return load_run_config(folder / CONFIG)
    if args.data is None:
        preset: str | None = SYNTHETIC_PRESET
    else:
        name = detect_format(args.data) if args.format in (None, "auto") else args.format
        preset = PRESET_BY_FORMAT.get(name)
    if preset is None:
        return SlamConfig(), {}
    return load_run_config(resolve_preset(preset))


def _config_changes(args: argparse.Namespace) -> dict[str, Any]:
    changes: dict[str, Any] = {
        key: value
        for key, value in (
            ("backend", args.backend),
            ("device", args.device),
            ("seed", args.seed),
            ("max_gaussians", args.max_gaussians),
        )
        if value is not None
    }
    if args.codec is not None:
        changes["semantics"] = {"codec": args.codec}
    if args.mode is not None:
        changes["mode"] = args.mode
    if args.depth_prior is not None:
        changes["mono"] = {"prior": {"source": args.depth_prior}}
    return changes
