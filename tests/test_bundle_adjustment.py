"""Keyframe bundle adjustment in mapping: poses that tracking got wrong are pulled back by the map."""

from __future__ import annotations

import math

import numpy as np
import torch

from slam.config import SlamConfig, override
from slam.gaussians import GaussianMap, LearningRates
from slam.keyframes import Keyframe
from slam.mapping import densify, missing_pixels, optimize_map
from slam.pose import invert_pose, pose_distance, se3_exp
from slam.synth import build_room, camera_path, render_view, synth_camera

WIDTH, HEIGHT = 80, 60


def mapped_views() -> tuple[GaussianMap, list[Keyframe], list[torch.Tensor], SlamConfig]:
    """Five views of the synthetic room 16 cm apart, a map densified and optimised at their true poses."""
    room, camera = build_room(0), synth_camera(WIDTH, HEIGHT)
    config = SlamConfig()
    views, truth = [], []
    for i, c2w in enumerate(camera_path(40, 0)[::8][:5]):
        color, depth, _ = render_view(room, c2w, camera)
        w2c = invert_pose(torch.from_numpy(c2w))
        truth.append(w2c)
        image = torch.from_numpy(color).float().permute(2, 0, 1).contiguous()
        views.append(Keyframe(i, image, torch.from_numpy(depth).float()[None], None, w2c))
    m = config.mapping
    gmap = GaussianMap(0, LearningRates(m.means_lr, m.log_radii_lr, m.opacity_lr, m.color_lr, 0.01))
    for view in views:
        missing = missing_pixels(gmap, view, camera, config.densify, "auto")
        densify(gmap, view, camera, config.densify, torch.zeros(0, HEIGHT, WIDTH), missing)
    optimize_map(
        gmap, views, camera, config.mapping, 100, torch.Generator().manual_seed(0), semantic_loss=None,
        semantic_weight=0.0, decoder_optimizer=None, frame_index=0, backend="auto",
    )  # fmt: skip
    return gmap, views, truth, config


def test_bundle_adjustment_pulls_perturbed_keyframe_poses_back() -> None:
    gmap, views, truth, config = mapped_views()
    g = torch.Generator().manual_seed(1)
    for view in views[1:]:  # 1.5 cm and 0.5 degrees off, as a tracking error
        xi = torch.randn(6, generator=g, dtype=torch.float64)
        xi[:3] *= 0.015 / xi[:3].norm()
        xi[3:] *= math.radians(0.5) / xi[3:].norm()
        view.world_to_camera = se3_exp(xi) @ view.world_to_camera
    mapping = override(config, {"mapping": {"bundle_adjustment": True}}).mapping
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        optimize_map(
            gmap, views, synth_camera(WIDTH, HEIGHT), mapping, 60, generator, semantic_loss=None,
            semantic_weight=0.0, decoder_optimizer=None, frame_index=0, backend="auto",
            adjust_poses=[1, 2, 3, 4],
        )  # fmt: skip
    errors = [
        pose_distance(invert_pose(view.world_to_camera), invert_pose(true_w2c))
        for view, true_w2c in zip(views, truth, strict=True)
    ]
    assert errors[0] == (0.0, 0.0)  # the gauge view is held
    metres, radians = np.array(errors[1:]).T
    assert metres.mean() < 0.8 * 0.015 and radians.mean() < 0.5 * math.radians(0.5), errors
