"""Frame-to-frame RGB-D odometry with Open3D (hybrid photometric + geometric term): a classical CPU baseline.

    from benchmarks.baselines.open3d_odometry import run_open3d_odometry
    result = run_open3d_odometry(open_sequence(path, resolution=(320, 240), frames="0:400"))
    result.poses        # [N, 4, 4] camera-to-world, one per selected frame

Each frame is registered to the previous one with `compute_rgbd_odometry` (Steinbruecker et al. 2011 /
Park et al. 2017 hybrid Jacobian, Open3D's default `OdometryOption`: 20/10/5 iterations over three pyramid
levels, depth 0-4 m, depth-difference gate 3 cm), starting from the identity, and the relative motions are
chained from the first ground-truth pose (identity without ground truth). No keyframes, no loop closure,
no global optimisation: the drift accumulates, as it would for any frame-to-frame tracker.

A pair Open3D reports as failed keeps the previous pair's relative motion (constant velocity; the identity
for the first pair) and is counted in `failures`.

Open3D is optional (`pip install open3d`, the `baselines` extra; its Linux wheels also need the system's
libusb-1.0, Debian/Ubuntu package `libusb-1.0-0`). Open3D 0.20 parallelises with TBB, which ignores
OMP_NUM_THREADS; the CPU time it used is returned next to the wall time so that the thread use is visible.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import torch

from slam.data import Frame, Sequence
from slam.render.camera import Camera
from treegen.errors import TreegenError

INSTALL_HINT = (
    "install the optional baseline with `pip install 'open3d>=0.18'` (or `pip install -e '.[baselines]'`); "
    "on Debian/Ubuntu it also needs `apt-get install libusb-1.0-0`"
)
METHOD = "Open3D RGB-D odometry (hybrid, frame-to-frame)"
# Open3D's OdometryOption default: pixels with larger depth are not used for tracking. Depth beyond it is
# also cut when the RGB-D image is built, so both stay consistent.
DEPTH_MAX_M = 4.0


class BaselineUnavailable(TreegenError):
    """The optional dependency of a baseline is missing; the message says how to install it."""


def load_open3d() -> ModuleType:
    """The open3d module; BaselineUnavailable when the package or a library it links (libusb) is missing."""
    try:
        import open3d
    except (ImportError, OSError) as exc:  # OSError: a shared library the wheel links (libusb-1.0) is absent
        raise BaselineUnavailable(f"open3d cannot be imported ({exc}); {INSTALL_HINT}") from None
    return open3d


@dataclass(frozen=True)
class OdometryResult:
    """Camera-to-world poses of the selected frames and what they cost."""

    frame_indices: list[int]  # the dataset's frame indices
    timestamps: np.ndarray  # [N] seconds
    poses: np.ndarray  # [N, 4, 4] float64 camera-to-world
    frame_seconds: np.ndarray  # [N] wall time per frame: RGB-D image building + odometry (not disk reading)
    cpu_seconds: float  # process CPU time over the same spans as frame_seconds (more: several threads ran)
    failed_frames: list[int]  # dataset indices of frames whose odometry to the previous frame failed

    @property
    def failures(self) -> int:
        return len(self.failed_frames)


def run_open3d_odometry(sequence: Sequence, depth_max_m: float = DEPTH_MAX_M) -> OdometryResult:
    """Track every selected frame of `sequence` against the previous one with Open3D's hybrid odometry."""
    o3d = load_open3d()
    intrinsic = _pinhole(o3d, sequence.camera)
    option = o3d.pipelines.odometry.OdometryOption()
    option.depth_max = depth_max_m
    jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    gt = sequence.gt_poses()
    pose = np.eye(4) if gt is None else gt[0].copy()
    motion = np.eye(4)  # the current camera's pose in the previous camera's frame; kept when a pair fails
    poses, seconds, failed = [], [], []
    previous = None
    cpu_seconds = 0.0
    for frame in sequence:
        start, cpu_start = time.perf_counter(), time.process_time()
        current = _rgbd_image(o3d, frame, depth_max_m)
        if previous is not None:
            # source = current, target = previous: the result maps current-camera points into the previous
            # camera, i.e. it is the current camera's pose in the previous camera's frame.
            success, transform, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                current, previous, intrinsic, np.eye(4), jacobian, option
            )
            if success:
                motion = np.asarray(transform, dtype=np.float64)
            else:
                failed.append(frame.index)
            pose = pose @ motion
        seconds.append(time.perf_counter() - start)
        cpu_seconds += time.process_time() - cpu_start
        poses.append(pose.copy())
        previous = current
    return OdometryResult(
        frame_indices=sequence.frame_indices,
        timestamps=np.asarray(sequence.timestamps, dtype=np.float64),
        poses=np.stack(poses),
        frame_seconds=np.asarray(seconds),
        cpu_seconds=cpu_seconds,
        failed_frames=failed,
    )


def _pinhole(o3d: ModuleType, camera: Camera):  # -> o3d.camera.PinholeCameraIntrinsic
    return o3d.camera.PinholeCameraIntrinsic(
        camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy
    )


def _rgbd_image(o3d: ModuleType, frame: Frame, depth_max_m: float):  # -> o3d.geometry.RGBDImage
    """Open3D's RGB-D image of a frame: 8-bit colour (turned into intensity by Open3D), depth in metres."""
    color = (frame.color.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)  # [3, H, W]
    color_hwc = np.ascontiguousarray(color.permute(1, 2, 0).numpy())  # [H, W, 3]
    depth = np.ascontiguousarray(frame.depth[0].numpy(), dtype=np.float32)  # [H, W] metres, 0 = invalid
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(color_hwc),
        o3d.geometry.Image(depth),
        depth_scale=1.0,
        depth_trunc=depth_max_m,
        convert_rgb_to_intensity=True,
    )
