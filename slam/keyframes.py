"""Keyframes and SplaTAM's overlap-based choice of the frames a mapping round optimises.

Overlap of keyframe k with the current frame: sample valid-depth pixels of the current frame, back-project
them with the current pose estimate, project them into keyframe k with its pose, and count the fraction that
lands inside k's image in front of its camera. The round uses the current frame, the latest keyframe and
`window - 2` keyframes drawn at random among those that overlap (SplaTAM; `keyframes.selection: random`, the
default) or the ones of largest overlap ("best"; measured worse, see KeyframeConfig.selection).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from slam.priors import ScaleShift
from slam.render import Camera
from slam.semantics import SemanticTargets


@dataclass
class Keyframe:
    """What mapping needs of a past frame."""

    frame_index: int  # the dataset's frame index
    color: Tensor  # [3, H, W]
    depth: Tensor  # [1, H, W] target depth in the map's unit (RGB-D: metres), 0 = invalid
    targets: SemanticTargets | None  # encoded labels, None without labels or semantics
    world_to_camera: Tensor  # [4, 4] float64, the estimate when the frame was tracked
    prior: Tensor | None = None  # [1, H, W] monocular: the raw depth prior that `scale_shift` aligns
    scale_shift: ScaleShift | None = None  # monocular with correction: optimised with the map
    depth_supervised: bool = True  # False: `depth` only places Gaussians (monocular without a prior)
    exposure: Tensor | None = None  # [2] float64 (log gain, bias) of slam.exposure; None: the map's, fixed

    def refresh_depth(self) -> None:
        """Re-derive `depth` from the prior after mapping moved its scale and shift."""
        if self.scale_shift is not None and self.prior is not None:
            with torch.no_grad():
                self.depth = self.scale_shift(self.prior)


def sample_points(
    depth: Tensor,  # [1, H, W]
    camera_to_world: Tensor,  # [4, 4]
    camera: Camera,
    count: int,
    generator: torch.Generator,
) -> Tensor:  # [M, 3] world points, M <= count
    """Back-project `count` random valid-depth pixels (without replacement) into the world frame."""
    valid = torch.nonzero(depth[0] > 0)
    if valid.shape[0] > count:
        pick = torch.randperm(valid.shape[0], generator=generator, device="cpu")[:count]
        valid = valid[pick.to(valid.device)]
    rows, cols = valid[:, 0], valid[:, 1]
    z = depth[0, rows, cols].double()
    x = (cols.double() - camera.cx) / camera.fx * z
    y = (rows.double() - camera.cy) / camera.fy * z
    points = torch.stack([x, y, z], dim=1)
    c2w = camera_to_world.double()
    return points @ c2w[:3, :3].T + c2w[:3, 3]


def overlap_fraction(points: Tensor, world_to_camera: Tensor, camera: Camera) -> float:  # [M, 3], [4, 4]
    """Fraction of the world points that a camera at `world_to_camera` sees inside its image."""
    if points.shape[0] == 0:
        return 0.0
    w2c = world_to_camera.to(points)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    in_front = z > camera.near
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u = camera.fx * cam[:, 0] / z_safe + camera.cx
    v = camera.fy * cam[:, 1] / z_safe + camera.cy
    inside = in_front & (u >= -0.5) & (u <= camera.width - 0.5) & (v >= -0.5) & (v <= camera.height - 0.5)
    return float(inside.double().mean())


def select_keyframes(
    keyframes: list[Keyframe],
    points: Tensor,  # [M, 3] world points sampled from the current frame
    camera: Camera,
    window: int,
    selection: str,
    generator: torch.Generator | None = None,
) -> list[int]:
    """Indices into `keyframes` of the latest keyframe and `window - 2` others that overlap the current
    frame (overlap > 0 only): "best" the most overlapping, best first; "random" drawn uniformly among the
    overlapping ones with `generator` (SplaTAM). The caller adds the current frame."""
    if not keyframes:
        return []
    latest = len(keyframes) - 1
    scored = [
        (overlap_fraction(points, kf.world_to_camera, camera), i) for i, kf in enumerate(keyframes[:-1])
    ]
    overlapping = [s for s in scored if s[0] > 0.0]
    count = max(window - 2, 0)
    if selection == "random":
        order = torch.randperm(len(overlapping), generator=generator).tolist()
        return [latest, *(overlapping[k][1] for k in order[:count])]
    best = sorted(overlapping, key=lambda s: (-s[0], -s[1]))[:count]
    return [latest, *(i for _, i in best)]
