"""Microsoft 7-Scenes sequences (one `seq-XX` folder).

Layout (other files are ignored):

    <seq>/frame-%06d.color.png         640x480 colour (.jpg also accepted)
    <seq>/frame-%06d.depth.png         uint16 depth in millimetres; 0 and 65535 are invalid
    <seq>/frame-%06d.pose.txt          optional 4x4 camera-to-world
    <seq>/camera-intrinsics.txt        optional 3x3 matrix, here or in the parent folder

Without an intrinsics file the published depth-camera values apply: fx = fy = 585, cx = 320, cy = 240.
The sequences have no timestamps; frame i gets i / 30 s.

The colour images come from the Kinect's other camera (fx = fy = 525, about 2.6 cm to the side) and are
not registered to depth: taken as seen by the depth camera they are 11 % too wide, 19-38 pixels off
at the image border. The loader registers colour to depth (`register_color`, on by default) with the
Kinect calibration that the 7-Scenes relocalisation works use (DSAC*, ACE: colour focal length 525 and
the depth-to-colour transform of the LIRIS Kinect calibration), so processing happens in the depth
camera, whose poses the ground truth gives. Warping frames into the frame 10 earlier with the ground-truth
poses, this cuts the mean colour error by 28-49 % (redkitchen, 640x480: 0.030 -> 0.015 at frames 10/20,
0.048 -> 0.026 at 100/110). An intrinsics override (`Sequence.with_intrinsics`) takes the images as
registered already.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from slam.data import images
from slam.data.frames import (
    DatasetError,
    FrameRecord,
    Sequence,
    camera_from_matrix,
    file_here_or_in_parent,
    indexed_files,
    read_matrix,
    require_frames,
)
from slam.render.camera import Camera

DEPTH_SCALE = 1000.0
FPS = 30.0
DEFAULT_INTRINSICS = (585.0, 585.0, 320.0, 240.0)  # fx fy cx cy of the depth camera
# The colour camera at 640x480 and the depth-to-colour transform (metres), from the LIRIS Kinect calibration
# (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html) as the 7-Scenes works apply it.
COLOR_CAMERA = Camera(525.0, 525.0, 320.0, 240.0, 640, 480)
DEPTH_TO_COLOR = np.array(
    [
        [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
        [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
        [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

_COLOR = re.compile(r"frame-(\d+)\.color\.(?:png|jpg|jpeg)", re.IGNORECASE)
_DEPTH = re.compile(r"frame-(\d+)\.depth\.png", re.IGNORECASE)
_POSE = re.compile(r"frame-(\d+)\.pose\.txt", re.IGNORECASE)


def looks_like_sevenscenes(root: Path) -> bool:
    return root.is_dir() and any(root.glob("frame-*.depth.png"))


def open_sevenscenes(
    root: Path,
    resolution: tuple[int, int] | None = None,
    frames: slice | None = None,
    register_color: bool = True,
) -> Sequence:
    colors = indexed_files(root, _COLOR)
    depths = indexed_files(root, _DEPTH)
    poses = indexed_files(root, _POSE)
    if not depths:
        raise DatasetError(
            f"{root}: not a 7-Scenes sequence (expected frame-%06d.color.png|jpg, "
            "frame-%06d.depth.png, frame-%06d.pose.txt)"
        )
    require_frames(root, colors, depths, "frames have no depth image")
    require_frames(root, depths, colors, "frames have no colour image")
    if poses:
        require_frames(root, colors, poses, "frames have no frame-%06d.pose.txt")
    native = _camera(root, images.image_size(depths[min(depths)]))
    records = [
        FrameRecord(
            index=i,
            timestamp=i / FPS,
            color_path=colors[i],
            depth_path=depths[i],
            pose=read_matrix(poses[i], (4, 4)) if poses else None,
            pose_source=poses[i].name if poses else "",
        )
        for i in sorted(colors)
    ]
    return Sequence(
        name=root.resolve().name,
        format="7scenes",
        root=root,
        native_camera=native,
        depth_scale=DEPTH_SCALE,
        records=records,
        resolution=resolution,
        frames=frames,
        color_registration=_registration(native) if register_color else None,
    )


def _registration(depth_camera: Camera) -> images.ColorRegistration:
    """The colour camera at the sequence's image size (the images share the depth image's size)."""
    return images.ColorRegistration(
        color_camera=COLOR_CAMERA.resized(depth_camera.width, depth_camera.height),
        depth_to_color=DEPTH_TO_COLOR,
    )


def _camera(root: Path, size: tuple[int, int]) -> Camera:
    path = file_here_or_in_parent(root, "camera-intrinsics.txt")
    if path is None:
        return Camera(*DEFAULT_INTRINSICS, *size)
    return camera_from_matrix(read_matrix(path, (3, 3)), *size, path)
