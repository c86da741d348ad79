"""Write a synthetic room sequence in the Replica-with-semantics layout.

    DIR/results/frame%06d.jpg                  colour, JPEG quality 95, no chroma subsampling
    DIR/results/depth%06d.png                  uint16 depth, metres x 6553.5
    DIR/semantic_class/semantic_class_<i>.png  uint16 class ids (i without zero padding), 0 = void
    DIR/traj.txt                               one row-major 4x4 camera-to-world per line
    DIR/cam_params.json                        {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
    DIR/scene.json                             our own description of the room (loaders never need it)

Every file is written atomically; scene.json comes last, so its presence means a complete scene. The folder
must be new or empty (or --overwrite); its MARKER (slam.paths) says `slam synth` made it, which lets
`slam run` regenerate its own scene but never a folder of other files.
The same configuration gives byte-identical files. The options `path`, `depth_noise` and `exposure`
(see `SynthConfig`) default to the original orbit with exact depth and fixed exposure, whose images,
depth, labels and poses are unchanged by their existence.
"""

from __future__ import annotations

import io
import json
import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from slam import __version__
from slam.paths import claim_folder, has_entries, settings_sha256, write_marker
from slam.synth.room import (
    AMBIENT,
    DIRECTIONAL_LIGHTS,
    PATHS,
    POINT_LIGHT,
    Room,
    build_room,
    camera_poses,
    path_step,
    render_view,
    synth_camera,
)
from slam.synth.sensor import add_depth_noise, apply_exposure, exposure_curve
from treegen.atomic import atomic_write_bytes, atomic_write_text
from treegen.classlist import class_list_sha256, load_class_list
from treegen.errors import TreegenError
from treegen.resources import classes_dir

SYNTH_COMMAND = "slam synth"
DEPTH_SCALE = 6553.5
JPEG_QUALITY = 95
UINT16_MAX = 65535
# Names this generator writes; --overwrite removes exactly these, never other files.
_OWN_FILES = (
    ("results", re.compile(r"(frame|depth)\d{6}\.(jpg|png)")),
    ("semantic_class", re.compile(r"semantic_class_\d+\.png")),
    (".", re.compile(r"traj\.txt|cam_params\.json|scene\.json")),
)


class SynthError(TreegenError):
    """The synthetic scene cannot be written as asked."""


@dataclass(frozen=True)
class SynthConfig:
    """What to render: the room (seed, classes), the camera path and the simulated sensor effects.

    path: "orbit" (`room.camera_path`, an open arc around the table) or "loop" (`room.loop_path`, one
    closed lap whose last frame sees what the first saw). depth_noise: factor on the Kinect axial noise
    std (`sensor.kinect_depth_sigma`), 0 = exact depth. exposure: strength of the drifting per-frame
    gain exp(exposure * s) and bias 0.1 * exposure * s' (`sensor.exposure_curve`), 0 = fixed exposure.
    """

    seed: int = 0
    frames: int = 100
    resolution: tuple[int, int] = (160, 120)  # width, height
    classes: Path | None = None  # class list; None = the shipped Replica list
    path: str = "orbit"
    depth_noise: float = 0.0
    exposure: float = 0.0

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise SynthError(f"frames must be at least 1, got {self.frames}")
        width, height = self.resolution
        if width < 8 or height < 8:
            raise SynthError(f"resolution {width}x{height} is too small (at least 8x8)")
        if self.path not in PATHS:
            raise SynthError(f"unknown camera path {self.path!r}; choose one of {', '.join(PATHS)}")
        for label, value in (("depth noise", self.depth_noise), ("exposure", self.exposure)):
            if not (math.isfinite(value) and value >= 0.0):
                raise SynthError(f"{label} must be a finite number >= 0 (0 = off), got {value}")


@dataclass(frozen=True)
class SynthSummary:
    out: Path
    frames: int
    resolution: tuple[int, int]
    objects: int
    classes: list[tuple[int, str]]  # (id, name) of every class that appears in the room
    seconds: float


def write_scene(
    out: Path, config: SynthConfig, overwrite: bool = False, progress: bool = True
) -> SynthSummary:
    started = time.perf_counter()
    out = Path(out)
    _prepare_output(out, config, overwrite)
    room = build_room(config.seed, config.classes)
    camera = synth_camera(*config.resolution)
    poses = camera_poses(config.path, config.frames, config.seed)
    gains, biases = exposure_curve(config.frames, config.exposure, config.seed)
    for i in tqdm(range(config.frames), desc="slam synth", unit="frame", disable=not progress):
        color, depth, labels = render_view(room, poses[i], camera)
        color = apply_exposure(color, gains[i], biases[i])
        depth = add_depth_noise(depth, config.depth_noise, config.seed, i)
        atomic_write_bytes(out / "results" / f"frame{i:06d}.jpg", encode_jpeg(color))
        atomic_write_bytes(out / "results" / f"depth{i:06d}.png", encode_depth(depth, i))
        atomic_write_bytes(out / "semantic_class" / f"semantic_class_{i}.png", encode_labels(labels))
    atomic_write_text(out / "traj.txt", format_traj(poses))
    cam_params = {
        "camera": {
            "w": camera.width,
            "h": camera.height,
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "scale": DEPTH_SCALE,
        }
    }
    atomic_write_text(out / "cam_params.json", json.dumps(cam_params, indent=4) + "\n")
    atomic_write_text(out / "scene.json", json.dumps(describe(room, config), indent=2) + "\n")
    classes = sorted(
        {(o.class_id, o.class_name) for o in room.objects}
        | {(cid, name) for cid, name, _ in room.structure.values() if cid}
    )
    return SynthSummary(
        out, config.frames, config.resolution, len(room.objects), classes, time.perf_counter() - started
    )


def encode_jpeg(color: np.ndarray) -> bytes:  # [H, W, 3] float in [0, 1]
    buffer = io.BytesIO()
    pixels = np.round(np.clip(color, 0.0, 1.0) * 255.0).astype(np.uint8)
    Image.fromarray(pixels).save(buffer, format="JPEG", quality=JPEG_QUALITY, subsampling=0)
    return buffer.getvalue()


def encode_depth(depth: np.ndarray, index: int) -> bytes:  # [H, W] metres
    raw = np.round(depth * DEPTH_SCALE)
    if raw.max() >= UINT16_MAX or raw.min() <= 0:
        raise SynthError(
            f"frame {index}: depth {depth.min():.3f}..{depth.max():.3f} m does not fit the 16-bit "
            f"range at scale {DEPTH_SCALE}"
        )
    return _png(raw.astype(np.uint16))


def encode_labels(labels: np.ndarray) -> bytes:  # [H, W] int class ids
    if labels.max() > UINT16_MAX:
        raise SynthError(f"class id {labels.max()} does not fit a 16-bit label image")
    return _png(labels.astype(np.uint16))


def _png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def format_traj(poses: np.ndarray) -> str:  # [N, 4, 4]; %.18e keeps every float64 exactly
    return "".join(" ".join(f"{v:.18e}" for v in pose.reshape(-1)) + "\n" for pose in poses)


def describe(room: Room, config: SynthConfig) -> dict:
    """scene.json: everything needed to understand (not to load) the scene."""
    camera = synth_camera(*config.resolution)
    return {
        "generator": f"hierslam slam synth {__version__}",
        "seed": config.seed,
        "frames": config.frames,
        "resolution": list(config.resolution),
        "class_list": _class_list(config),
        "camera": {
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "axes": "OpenCV (x right, y down, z forward)",
        },
        "depth_scale": DEPTH_SCALE,
        "path": config.path,
        "step_m": path_step(config.path, config.frames),
        "sensor": describe_sensor(config),
        "room": {
            "size_m": list(room.size),
            "world": "z up, floor at z = 0",
            "structure": {
                kind: {"class_id": cid, "class_name": name} for kind, (cid, name, _) in room.structure.items()
            },
        },
        "lights": {
            "ambient": AMBIENT,
            "directional": [{"direction": list(d), "intensity": i} for d, i in DIRECTIONAL_LIGHTS],
            "point": {"position": list(POINT_LIGHT[0]), "intensity": POINT_LIGHT[1]},
        },
        "objects": [
            {
                "name": o.name,
                "kind": o.kind,
                "class_id": o.class_id,
                "class_name": o.class_name,
                "parts": [
                    {
                        "shape": p.shape,
                        "center": list(p.center),
                        "size": list(p.size),
                        "rotation": [list(r) for r in p.rotation],
                        "texture": _texture_json(p.texture),
                    }
                    for p in o.parts
                ],
            }
            for o in room.objects
        ],
        "dropped_kinds": list(room.dropped),
    }


def describe_sensor(config: SynthConfig) -> dict:
    """scene.json's "sensor": the depth noise model and the exact per-frame exposure gains and biases."""
    gains, biases = exposure_curve(config.frames, config.exposure, config.seed)
    return {
        "depth_noise": {
            "factor": config.depth_noise,
            "model": "depth + N(0, sigma(z)^2) per pixel, sigma(z) = factor * (0.0012 + 0.0019 (z - 0.4)^2) "
            "m (Nguyen et al. 2012), seeded by (seed, frame); then 16-bit quantisation",
        },
        "exposure": {
            "strength": config.exposure,
            "model": "colour = clip(gain[i] * colour + bias[i], 0, 1), before JPEG encoding",
            "gain": gains.tolist(),
            "bias": biases.tolist(),
        },
    }


def _class_list(config: SynthConfig) -> dict[str, str]:
    path = config.classes if config.classes is not None else classes_dir() / "replica.txt"
    return {"file": Path(path).name, "sha256": class_list_sha256(load_class_list(path))}


def _texture_json(texture: object) -> dict:
    data = asdict(texture)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}


def _prepare_output(out: Path, config: SynthConfig, overwrite: bool) -> None:
    """Claim `out` for this scene: new or empty, else only with `overwrite`, which removes exactly the
    files this generator writes (_OWN_FILES)."""
    claim_folder(out, SYNTH_COMMAND, overwrite=overwrite)
    if has_entries(out) and not overwrite:
        raise SynthError(f"{out}: folder is not empty (a scene); choose another --out or pass --overwrite")
    for sub, pattern in _OWN_FILES:
        folder = out / sub
        if folder.is_dir():
            for path in folder.iterdir():
                if path.is_file() and pattern.fullmatch(path.name):
                    path.unlink()
    settings = {**asdict(config), "classes": None if config.classes is None else str(config.classes)}
    write_marker(
        out,
        {
            "command": SYNTH_COMMAND,
            "settings_sha256": settings_sha256(settings),
            "class_list_sha256": _class_list(config)["sha256"],
        },
    )
