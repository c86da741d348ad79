"""Frame and Sequence: the one data model every loader produces.

A loader only finds files and poses (a list of `FrameRecord`) and the native camera; `Sequence` does
the rest the same way for every format: frame selection, lazy image reading, invalid-depth handling,
undistortion, colour-to-depth registration, resizing to the processing resolution and the size checks.

Conventions: colour float32 [3, H, W] in [0, 1]; depth float32 [1, H, W] in metres with 0 where
invalid; labels int64 [H, W] with the dataset's own class ids (0 = void); poses camera-to-world
float64 [4, 4] with OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import copy
import logging
import math
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from slam.data import images
from slam.data.images import DatasetError
from slam.render.camera import Camera

log = logging.getLogger("slam.data")


@dataclass(frozen=True)
class Frame:
    index: int  # the dataset's own frame index
    timestamp: float  # seconds
    color: Tensor  # [3, H, W] float32 in [0, 1]
    depth: Tensor  # [1, H, W] float32 metres, 0 = invalid
    semantics: Tensor | None  # [H, W] int64 class ids, 0 = void; None when the frame has no labels
    pose: Tensor | None  # [4, 4] float64 camera-to-world; None when the dataset has no GT poses


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's data lives; nothing is read until the frame is requested."""

    index: int
    timestamp: float
    color_path: Path
    depth_path: Path | None  # None: a colour-only sequence (monocular runs); depth reads as all invalid
    label_path: Path | None = None
    pose: np.ndarray | None = None  # [4, 4] float64 camera-to-world
    pose_source: str = ""  # where the pose was read, for messages ("traj.txt, row 6", "pose/12.txt")


class Sequence:
    """A lazily loaded RGB-D sequence at a processing resolution.

    `frame(i)` returns the i-th *selected* frame (0 <= i < len(seq)); `frame_indices[i]` is its index
    in the dataset. With `resize_inputs`, colour and label images may have any size and are resized
    to the processing resolution (ScanNet's 1296x968 colour next to 640x480 depth); otherwise every
    image must have the native camera's size.
    """

    def __init__(
        self,
        *,
        name: str,
        format: str,
        root: Path,
        native_camera: Camera,
        depth_scale: float,
        records: list[FrameRecord],
        resolution: tuple[int, int] | None = None,
        frames: slice | None = None,
        resize_inputs: bool = False,
        distortion: tuple[float, ...] | None = None,
        color_registration: images.ColorRegistration | None = None,
    ) -> None:
        self.name = name
        self.format = format
        self.root = root
        self.native_camera = native_camera
        self.depth_scale = float(depth_scale)
        self.distortion = distortion
        self.color_registration = color_registration
        self._resize_inputs = resize_inputs
        self._resolution = None if resolution is None else check_resolution(resolution)
        self.camera = native_camera if self._resolution is None else native_camera.resized(*self._resolution)
        self._records = drop_unusable_poses(select_frames(records, frames, root), root)
        self._check_image_sizes(self._records[0])
        labelled = [r for r in self._records if r.label_path is not None]
        if labelled and len(labelled) < len(self._records):
            missing = [r.index for r in self._records if r.label_path is None]
            log.warning(
                "%s: %d of %d selected frames have no label image (frames %s); their semantics are None",
                root,
                len(missing),
                len(self._records),
                preview(missing),
            )
        self.has_semantics = bool(labelled)
        self.has_poses = all(r.pose is not None for r in self._records)

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self._records)):
            yield self.frame(i)

    def __repr__(self) -> str:
        cam = self.camera
        return (
            f"Sequence({self.name!r}, format={self.format!r}, frames={len(self)}, "
            f"resolution={cam.width}x{cam.height}, poses={self.has_poses}, semantics={self.has_semantics})"
        )

    def with_intrinsics(self, native_camera: Camera) -> Sequence:
        """The same frames seen through other native intrinsics (e.g. a user's calibration file).

        The images are then taken as undistorted pinhole images with colour registered to depth: any built-in
        distortion model and colour registration are dropped.
        """
        other = copy.copy(self)
        other.native_camera = native_camera
        other.distortion = None
        other.color_registration = None
        other.camera = native_camera if self._resolution is None else native_camera.resized(*self._resolution)
        other._check_image_sizes(other._records[0])
        return other

    @property
    def frame_indices(self) -> list[int]:
        return [r.index for r in self._records]

    @property
    def timestamps(self) -> list[float]:
        return [r.timestamp for r in self._records]

    def gt_poses(self) -> np.ndarray | None:  # [N, 4, 4] float64 camera-to-world, None without GT
        """Ground-truth poses of the selected frames without reading any image."""
        if not self.has_poses:
            return None
        return np.stack([r.pose for r in self._records])

    def frame(self, i: int) -> Frame:
        if not -len(self._records) <= i < len(self._records):
            raise IndexError(f"frame {i} out of range: the sequence has {len(self._records)} selected frames")
        record = self._records[i]
        self._check_image_sizes(record)
        color = images.read_color(record.color_path)  # [H, W, 3] uint8
        if record.depth_path is None:
            depth = np.zeros((self.native_camera.height, self.native_camera.width), dtype=np.float32)
        else:
            depth = images.read_depth(record.depth_path, self.depth_scale)  # [H, W] float32 metres
            if not np.any(depth > 0):
                log.warning("frame %d (%s): depth has no valid pixel", record.index, record.depth_path)
        labels = None if record.label_path is None else images.read_labels(record.label_path)
        if self.distortion is not None:
            color, depth = images.undistort(color, depth, self.native_camera, self.distortion)
        if self.color_registration is not None:
            color = images.register_color_to_depth(color, depth, self.native_camera, self.color_registration)
        cam = self.camera
        color_t = images.resize_color(images.color_to_tensor(color), cam.width, cam.height)
        depth_t = torch.from_numpy(images.resize_nearest(depth, cam.width, cam.height))[None]
        labels_t = None
        if labels is not None:
            labels_t = torch.from_numpy(images.resize_nearest(labels, cam.width, cam.height).astype(np.int64))
        pose = None if record.pose is None else torch.from_numpy(record.pose.astype(np.float64))
        return Frame(record.index, record.timestamp, color_t, depth_t.contiguous(), labels_t, pose)

    def _check_image_sizes(self, record: FrameRecord) -> None:
        """Size mismatches are errors that name the file: silently stretching would misregister."""
        expected = (self.native_camera.width, self.native_camera.height)
        if record.depth_path is not None:
            depth_size = images.image_size(record.depth_path)
            if depth_size != expected:
                raise DatasetError(
                    f"frame {record.index}: depth image {record.depth_path} is {_wxh(depth_size)}, "
                    f"the camera of this sequence is {_wxh(expected)}"
                )
        if self._resize_inputs:
            return
        reference = "camera" if record.depth_path is None else f"depth image {record.depth_path.name}"
        for kind, path in (("colour", record.color_path), ("label", record.label_path)):
            if path is not None and (size := images.image_size(path)) != expected:
                raise DatasetError(
                    f"frame {record.index}: {kind} image {path} is {_wxh(size)} but the {reference} "
                    f"is {_wxh(expected)}"
                )


def select_frames(records: list[FrameRecord], frames: slice | None, root: Path) -> list[FrameRecord]:
    """Keep the records whose dataset index lies in range(START, END, STEP) of `frames`.

    Negative START/END count from one past the last dataset index, as Python slices do.
    """
    if not records:
        raise DatasetError(f"{root}: no frames found")
    records = sorted(records, key=lambda r: r.index)
    if frames is None:
        return records
    if frames.step is not None and frames.step <= 0:
        raise DatasetError(f"frame selection {_slice_text(frames)}: STEP must be positive")
    wanted = range(*frames.indices(records[-1].index + 1))
    selected = [r for r in records if r.index in wanted]
    if not selected:
        raise DatasetError(
            f"frame selection {_slice_text(frames)} keeps no frame of {root} "
            f"(dataset frame indices {records[0].index}..{records[-1].index}, {len(records)} frames)"
        )
    return selected


def indexed_files(folder: Path, pattern: re.Pattern[str]) -> dict[int, Path]:
    """Files of `folder` whose whole name matches `pattern` (group 1 = frame index), by index."""
    found: dict[int, Path] = {}
    if not folder.is_dir():
        return found
    for path in sorted(folder.iterdir()):
        match = pattern.fullmatch(path.name)
        if match is None:
            continue
        index = int(match.group(1))
        if index in found:
            raise DatasetError(f"{folder}: two files for frame {index}: {found[index].name} and {path.name}")
        found[index] = path
    return found


def require_frames(where: Path, wanted: Iterable[int], found: Mapping[int, Path], what: str) -> None:
    """Raise `<where>: N <what> (frames i, j, ...)` when frame indices of `wanted` have no file in `found`."""
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise DatasetError(f"{where}: {len(missing)} {what} (frames {preview(missing)})")


def file_here_or_in_parent(root: Path, name: str) -> Path | None:
    """`root/name`, else `root.parent/name` (a file shared by all sequences of a scene), else None."""
    for path in (root / name, root.parent / name):
        if path.is_file():
            return path
    return None


def check_resolution(resolution: tuple[int, int]) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in resolution)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"resolution must be (width, height), got {resolution!r}") from exc
    if width <= 0 or height <= 0:
        raise DatasetError(f"resolution must be positive, got {width}x{height}")
    return width, height


def drop_unusable_poses(records: list[FrameRecord], root: Path) -> list[FrameRecord]:
    """Skip frames whose GT pose has NaN/inf entries (ScanNet marks lost tracking so) with a warning;
    a finite pose that is not a rigid transform is an error."""
    invalid = [r for r in records if r.pose is not None and not np.isfinite(r.pose).all()]
    if invalid:
        log.warning(
            "%s: skipping %d frames whose ground-truth pose has NaN/inf entries: %s",
            root,
            len(invalid),
            preview([f"{r.index} ({r.pose_source})" for r in invalid]),
        )
        skipped = {r.index for r in invalid}
        records = [r for r in records if r.index not in skipped]
        if not records:
            raise DatasetError(f"{root}: every selected frame has a NaN/inf ground-truth pose")
    for record in records:
        if record.pose is not None and (problem := rigid_transform_problem(record.pose)):
            raise DatasetError(f"frame {record.index} ({record.pose_source}): {problem}")
    # Datasets store rotations with a few 1e-4 of drift from orthonormal (7-Scenes: 1-2e-4); project them onto
    # SO(3) so every later consumer (pose maths, TUM export) sees exact rotations.
    return [r if r.pose is None else replace(r, pose=nearest_rigid_transform(r.pose)) for r in records]


def nearest_rigid_transform(pose: np.ndarray) -> np.ndarray:
    """`pose` [4, 4] with its rotation block replaced by the nearest rotation (Frobenius norm, via SVD)."""
    u, _, vt = np.linalg.svd(pose[:3, :3])
    fixed = pose.astype(np.float64, copy=True)
    fixed[:3, :3] = u @ vt
    return fixed


def rigid_transform_problem(pose: np.ndarray) -> str | None:
    """Why a finite `pose` is not a 4x4 rigid camera-to-world transform, or None when it is."""
    if pose.shape != (4, 4):
        return f"expected a 4x4 pose matrix, got shape {pose.shape}"
    rotation = pose[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3) or np.linalg.det(rotation) < 0:
        return "the pose's 3x3 block is not a rotation"
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        return f"the pose's last row is {pose[3].tolist()}, expected [0, 0, 0, 1]"
    return None


def read_numbers(path: Path) -> list[list[float]]:
    """Rows of numbers of a text file: whitespace or comma separated, `#` comments and blank lines skipped."""
    return [row for _, row in numbered_rows(path)]


def numbered_rows(path: Path) -> list[tuple[int, list[float]]]:
    """`read_numbers` with the line number (from 1) of each row."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read {path}: {exc}") from exc
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            rows.append((line_no, [float(v) for v in line.split()]))
        except ValueError as exc:
            raise DatasetError(f"{path}, line {line_no}: not a row of numbers: {line!r}") from exc
    return rows


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A small matrix written as rows of numbers (or all on one line, row-major)."""
    values = [v for row in read_numbers(path) for v in row]
    if len(values) != shape[0] * shape[1]:
        raise DatasetError(
            f"{path}: expected a {shape[0]}x{shape[1]} matrix "
            f"({shape[0] * shape[1]} numbers), got {len(values)} numbers"
        )
    return np.asarray(values, dtype=np.float64).reshape(shape)


def camera_from_matrix(k: np.ndarray, width: int, height: int, source: Path) -> Camera:
    """A pinhole camera from the upper-left 3x3 of an intrinsic matrix read from `source`."""
    return make_camera(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), width, height, source)


def make_camera(fx: float, fy: float, cx: float, cy: float, width: int, height: int, source: Path) -> Camera:
    """A Camera, with invalid values (fx <= 0, NaN, ...) reported against the file they came from."""
    try:
        return Camera(fx=fx, fy=fy, cx=cx, cy=cy, width=int(width), height=int(height))
    except ValueError as exc:
        raise DatasetError(f"{source}: {exc}") from exc


def positive_number(value: float, where: str) -> float:
    if not math.isfinite(value) or value <= 0:
        raise DatasetError(f"{where} must be a positive number, got {value!r}")
    return float(value)


def preview(items: list, limit: int = 8) -> str:
    """A short listing for messages: the first few items and how many there are."""
    shown = ", ".join(str(x) for x in items[:limit])
    return shown + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def _wxh(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def _slice_text(frames: slice) -> str:
    parts = ["" if v is None else str(v) for v in (frames.start, frames.stop, frames.step)]
    return ":".join(parts).rstrip(":") or ":"
