"""Synthetic RGB-D scenes with exact depth, class labels and poses (`slam synth`).

    from slam.synth import SynthConfig, write_scene
    write_scene(Path("outputs/room"), SynthConfig(seed=0, frames=100, resolution=(160, 120)))
    seq = slam.data.open_sequence("outputs/room")   # read back with the Replica loader

See `slam.synth.room` for the scene and camera paths, `slam.synth.sensor` for the simulated depth
noise and auto exposure, and `slam.synth.writer` for the files.
"""

from slam.synth.room import Room, build_room, camera_path, camera_poses, loop_path, render_view, synth_camera
from slam.synth.writer import SynthConfig, SynthError, SynthSummary, write_scene

__all__ = [
    "Room",
    "SynthConfig",
    "SynthError",
    "SynthSummary",
    "build_room",
    "camera_path",
    "camera_poses",
    "loop_path",
    "render_view",
    "synth_camera",
    "write_scene",
]
