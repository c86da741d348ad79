"""A plain folder of your own RGB-D data (format name `folder`).

    my_scene/
      rgb/<name>.png|jpg          colour images (8-bit RGB)
      depth/<name>.png|npy        optional; depth with the SAME file stem as its colour image:
                                  16-bit PNG holding metres x depth_scale, or a float .npy in metres
      intrinsics.txt              `fx fy cx cy` or `fx fy cx cy width height` on one line,
                                  or a 3x3 camera matrix on three lines
        (or intrinsics.json)      {"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..}
                                  (width/height optional; `w`/`h` also accepted)
      poses.txt                   optional, one line per frame in frame order, camera-to-world, either
                                  TUM `timestamp tx ty tz qx qy qz qw` (quaternion scalar last),
                                  16 numbers (row-major 4x4) or 12 numbers (row-major 3x4)
      folder.yaml (or meta.json)  optional: {depth_scale: 1000, fps: 30}

Frames are the colour images in natural sort order (`2.png` before `10.png`); frame i is the i-th.
Every colour image needs a depth image with the same stem and vice versa; a sequence without a depth/
folder is colour-only (depth reads as invalid everywhere: monocular runs, `slam run --mode mono`).
Timestamps come from the TUM-style poses.txt when it has them, else i / fps. Without poses.txt the sequence
has no ground-truth poses (`has_poses` is False) and everything else works the same. Lines starting with
`#` are comments. Values in intrinsics.txt and poses.txt may be separated by spaces, tabs or commas.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import yaml

from slam.data import images
from slam.data.frames import (
    DatasetError,
    FrameRecord,
    Sequence,
    make_camera,
    numbered_rows,
    positive_number,
    preview,
    read_numbers,
)
from slam.metrics.trajectory import TrajectoryError, poses_from_tum_rows
from slam.render.camera import Camera

DEFAULT_DEPTH_SCALE = 1000.0
DEFAULT_FPS = 30.0
META_FILES = ("folder.yaml", "meta.json")
META_KEYS = {"depth_scale": DEFAULT_DEPTH_SCALE, "fps": DEFAULT_FPS}

_COLOR_SUFFIXES = {".png", ".jpg", ".jpeg"}
_DEPTH_SUFFIXES = {".png", ".npy"}
_DIGITS = re.compile(r"(\d+)")


def looks_like_folder(root: Path) -> bool:
    intrinsics = any((root / name).is_file() for name in ("intrinsics.txt", "intrinsics.json"))
    return (root / "rgb").is_dir() and ((root / "depth").is_dir() or intrinsics)


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers by value: frame2 < frame10."""
    return [int(part) if part.isdigit() else part.lower() for part in _DIGITS.split(name)]


def read_intrinsics(path: Path, image_size: tuple[int, int]) -> Camera:
    """A camera from intrinsics.txt / intrinsics.json; a width/height in the file must match `image_size`."""
    if path.suffix == ".json":
        fx, fy, cx, cy, size = _intrinsics_from_json(path)
    else:
        fx, fy, cx, cy, size = _intrinsics_from_text(path)
    if size is not None and size != image_size:
        raise DatasetError(
            f"{path}: intrinsics are for {size[0]}x{size[1]} images, "
            f"the depth images are {image_size[0]}x{image_size[1]}"
        )
    return make_camera(fx, fy, cx, cy, image_size[0], image_size[1], path)


def _intrinsics_from_text(path: Path) -> tuple[float, float, float, float, tuple[int, int] | None]:
    rows = read_numbers(path)
    if len(rows) == 1 and len(rows[0]) in (4, 6):
        fx, fy, cx, cy = rows[0][:4]
        size = (int(rows[0][4]), int(rows[0][5])) if len(rows[0]) == 6 else None
        return fx, fy, cx, cy, size
    if len(rows) == 3 and all(len(row) == 3 for row in rows):
        k = np.asarray(rows)
        if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0.0:
            raise DatasetError(f"{path}: a 3x3 camera matrix must look like [[fx 0 cx] [0 fy cy] [0 0 1]]")
        return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), None
    raise DatasetError(
        f"{path}: expected `fx fy cx cy [width height]` on one line or a 3x3 matrix "
        f"on three lines, got {len(rows)} rows of {[len(r) for r in rows]} numbers"
    )


def _intrinsics_from_json(path: Path) -> tuple[float, float, float, float, tuple[int, int] | None]:
    data = _load_mapping(path)
    values = {}
    for key in ("fx", "fy", "cx", "cy"):
        if key not in data:
            raise DatasetError(f"{path}: missing key '{key}' (needs fx, fy, cx, cy; width, height optional)")
        values[key] = _number(data[key], path, key)
    width = data.get("width", data.get("w"))
    height = data.get("height", data.get("h"))
    size = None
    if width is not None or height is not None:
        if width is None or height is None:
            raise DatasetError(f"{path}: give both width and height or neither")
        size = (int(_number(width, path, "width")), int(_number(height, path, "height")))
    return values["fx"], values["fy"], values["cx"], values["cy"], size


def _number(value: object, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasetError(f"{path}: '{key}' must be a number, got {value!r}")
    return float(value)


def _load_mapping(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, yaml.YAMLError) as exc:
        raise DatasetError(f"{path}: cannot parse: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping of keys to values")
    return data


def read_meta(root: Path) -> dict[str, float]:
    present = [root / name for name in META_FILES if (root / name).is_file()]
    if len(present) > 1:
        raise DatasetError(f"{root}: both {present[0].name} and {present[1].name}; keep one")
    settings = dict(META_KEYS)
    if not present:
        return settings
    data = _load_mapping(present[0])
    unknown = sorted(set(data) - set(META_KEYS))
    if unknown:
        raise DatasetError(f"{present[0]}: unknown keys {unknown} (known: {sorted(META_KEYS)})")
    for key, value in data.items():
        settings[key] = positive_number(_number(value, present[0], key), f"{present[0]}: '{key}'")
    return settings


def read_poses(path: Path, count: int) -> tuple[list[np.ndarray], list[float] | None]:
    """poses.txt: (one 4x4 camera-to-world per frame, the TUM timestamps or None)."""
    numbered = numbered_rows(path)
    rows = [row for _, row in numbered]
    for line_no, row in numbered:
        if len(row) not in (8, 12, 16) or len(row) != len(rows[0]):
            raise DatasetError(
                f"{path}, line {line_no}: {len(row)} numbers; each line needs 8 (TUM), 12 (3x4) or 16 (4x4) "
                f"numbers, all lines alike (line {numbered[0][0]} has {len(rows[0])})"
            )
    if len(rows) != count:
        raise DatasetError(
            f"{path}: {len(rows)} poses for {count} frames (one line per frame, in frame order)"
        )
    array = np.asarray(rows, dtype=np.float64)
    if array.shape[1] == 8:
        finite = np.isfinite(array).all(axis=1)
        poses = np.full((count, 4, 4), np.nan)
        try:
            poses[finite] = poses_from_tum_rows(array[finite, 1:])
        except TrajectoryError as exc:
            raise DatasetError(f"{path}: {exc}") from exc
        return list(poses), array[:, 0].tolist()
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, : array.shape[1] // 4] = array.reshape(count, -1, 4)
    return list(poses), None


def open_folder(
    root: Path, resolution: tuple[int, int] | None = None, frames: slice | None = None
) -> Sequence:
    if not looks_like_folder(root):
        raise DatasetError(
            f"{root}: not a folder sequence (expected rgb/, depth/ with matching file names (optional for "
            "colour-only sequences), and intrinsics.txt or intrinsics.json)"
        )
    colors = _files_by_stem(root / "rgb", _COLOR_SUFFIXES)
    has_depth = (root / "depth").is_dir()
    depths = _files_by_stem(root / "depth", _DEPTH_SUFFIXES) if has_depth else {}
    pairs = (("depth", depths, colors), ("colour", colors, depths)) if has_depth else ()
    for what, have, need in pairs:
        missing = sorted(set(need) - set(have), key=natural_key)
        if missing:
            raise DatasetError(
                f"{root}: {len(missing)} files have no {what} image with the same name ({preview(missing)})"
            )
    if not colors:
        raise DatasetError(f"{root / 'rgb'}: no colour images (.png or .jpg)")
    stems = sorted(colors, key=natural_key)
    meta = read_meta(root)
    sized_by = depths[stems[0]] if has_depth else colors[stems[0]]
    camera = read_intrinsics(_intrinsics_file(root), images.image_size(sized_by))

    poses: list[np.ndarray | None] = [None] * len(stems)
    stamps = [i / meta["fps"] for i in range(len(stems))]
    if (root / "poses.txt").is_file():
        poses, tum_stamps = read_poses(root / "poses.txt", len(stems))
        stamps = tum_stamps or stamps
    records = [
        FrameRecord(
            index=i,
            timestamp=stamps[i],
            color_path=colors[stem],
            depth_path=depths.get(stem),
            pose=poses[i],
            pose_source=f"poses.txt, line {i + 1} of the poses",
        )
        for i, stem in enumerate(stems)
    ]
    return Sequence(
        name=root.resolve().name,
        format="folder",
        root=root,
        native_camera=camera,
        depth_scale=meta["depth_scale"],
        records=records,
        resolution=resolution,
        frames=frames,
    )


def _intrinsics_file(root: Path) -> Path:
    present = [root / name for name in ("intrinsics.txt", "intrinsics.json") if (root / name).is_file()]
    if not present:
        raise DatasetError(
            f"{root}: no intrinsics.txt or intrinsics.json (give `fx fy cx cy` of the depth images)"
        )
    if len(present) > 1:
        raise DatasetError(f"{root}: both intrinsics.txt and intrinsics.json; keep one")
    return present[0]


def _files_by_stem(folder: Path, suffixes: set[str]) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in suffixes or not path.is_file():
            continue
        if path.stem in found:
            raise DatasetError(
                f"{folder}: two files named {path.stem}.*: {found[path.stem].name} and {path.name}"
            )
        found[path.stem] = path
    return found
