"""`slam synth`: write a procedural room sequence (Replica-with-semantics layout) for tests and demos."""

from __future__ import annotations

import argparse
from pathlib import Path

from slam.commands import CommandError
from slam.config import MAX_SEED
from slam.data import parse_resolution
from slam.resources import available_memory
from slam.synth import SynthConfig, write_scene
from slam.synth.room import PATHS

SYNTH_BYTES_PER_PIXEL = 64
"""Lower bound of the renderer's memory per pixel: eight float64 images (rays, depth, colour, labels)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="generate a synthetic RGB-D room with exact depth, class labels and poses",
        description=(
            "Render a procedural textured room with labelled objects along a smooth camera path and write it "
            "in the Replica-with-semantics layout (results/frame%06d.jpg, results/depth%06d.png, traj.txt, "
            "cam_params.json, semantic_class/semantic_class_<i>.png, scene.json). Open it with "
            "`slam run --data DIR`."
        ),
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="output folder (created; must be empty)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="N", help="scene and trajectory seed (default 0)"
    )
    parser.add_argument(
        "--frames", type=int, default=100, metavar="N", help="number of frames, ~2 cm apart (default 100)"
    )
    parser.add_argument(
        "--path",
        choices=PATHS,
        default="orbit",
        help="camera path: 'orbit', an open arc around the table (default); 'loop', one closed lap of a "
        "small circle looking outwards, so the last frames see what the first saw (loop closure)",
    )
    parser.add_argument(
        "--depth-noise",
        type=float,
        default=0.0,
        metavar="F",
        help="Kinect-like depth noise: per-pixel Gaussian of std F * (0.0012 + 0.0019 (z - 0.4)^2) m "
        "(default 0 = exact depth)",
    )
    parser.add_argument(
        "--exposure",
        type=float,
        default=0.0,
        metavar="E",
        help="auto-exposure drift: colour = clip(gain * colour + bias), gain = exp(E * s) and bias = "
        "0.1 E * s' with s, s' smooth in [-1, 1] over tens of frames; recorded per frame in scene.json "
        "(default 0 = fixed exposure)",
    )
    parser.add_argument(
        "--resolution", default="160x120", metavar="WxH", help="WIDTHxHEIGHT (default 160x120)"
    )
    parser.add_argument(
        "--classes",
        type=Path,
        default=None,
        metavar="FILE",
        help="class list (id<TAB>name lines) whose ids label the objects, matched by name "
        "(default: the shipped Replica list)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a scene already in --out (only files this command writes are removed)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.seed <= MAX_SEED:
        raise CommandError(f"--seed must be in 0..{MAX_SEED} (2^32 - 1), got {args.seed}")
    resolution = parse_resolution(args.resolution)
    _check_memory(*resolution)
    config = SynthConfig(
        seed=args.seed,
        frames=args.frames,
        resolution=resolution,
        classes=args.classes,
        path=args.path,
        depth_noise=args.depth_noise,
        exposure=args.exposure,
    )
    summary = write_scene(args.out, config, overwrite=args.overwrite, progress=not args.quiet)
    width, height = summary.resolution
    print(
        f"wrote {summary.frames} frames ({width}x{height}, {summary.objects} objects, "
        f"{len(summary.classes)} classes) to {summary.out} in {summary.seconds:.1f} s"
    )
    return 0


def _check_memory(width: int, height: int) -> None:
    needed, available = width * height * SYNTH_BYTES_PER_PIXEL, available_memory("cpu")
    if available is not None and needed > available:
        raise CommandError(
            f"--resolution {width}x{height} needs about {needed / 1e9:.1f} GB ({width * height} pixels x "
            f"{SYNTH_BYTES_PER_PIXEL} B), this machine has {available / 1e9:.1f} GB available"
        )
