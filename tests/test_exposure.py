"""Exposure compensation (slam.exposure): the affine model, tracking that estimates the exposure with the
pose, and mapping that refines it per keyframe while the map keeps the first frame's exposure."""

from __future__ import annotations

import math

import pytest
import torch
from test_bundle_adjustment import HEIGHT, WIDTH, mapped_views
from test_tracking import rendered_target, textured_box_map

from slam.config import ConfigError, ExposureConfig, SlamConfig, TrackingConfig
from slam.exposure import exposure_jacobian, to_frame_exposure, to_map_exposure
from slam.mapping import optimize_map
from slam.pose import invert_pose, pose_distance, se3_exp
from slam.render import Camera
from slam.synth import synth_camera
from slam.tracking import TrackingTarget, track, weighted_residuals

CAMERA = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def test_the_two_directions_invert_each_other():
    color = torch.rand(3, 5, 7, dtype=torch.float64)
    exposure = torch.tensor([0.3, -0.05], dtype=torch.float64)
    assert torch.allclose(to_map_exposure(to_frame_exposure(color, exposure), exposure), color)
    assert torch.equal(to_frame_exposure(color, torch.zeros(2, dtype=torch.float64)), color)


def test_exposure_jacobian_matches_finite_differences():
    camera = Camera(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)
    frozen = textured_box_map(camera)
    rendered = rendered_target(frozen, camera, torch.eye(4, dtype=torch.float64))
    target = TrackingTarget(rendered.color.double(), rendered.depth.double())
    image, alpha = frozen.render(torch.eye(4, dtype=torch.float64), camera, "torch")
    config = TrackingConfig(color_weight=0.7)
    exposure = torch.tensor([0.2, 0.03], dtype=torch.float64)

    def residuals(e: torch.Tensor) -> torch.Tensor:  # [H*W, 4]
        seen = TrackingTarget(to_map_exposure(target.color, e), target.depth)
        return weighted_residuals(image.double(), alpha.double(), seen, config).reshape(4, -1).T

    corrected = to_map_exposure(target.color, exposure).reshape(3, -1).T
    analytic = exposure_jacobian(corrected, exposure, config.color_weight)  # [M, 4, 2]
    for k in range(2):
        step = torch.zeros(2, dtype=torch.float64)
        step[k] = 1e-6
        numeric = (residuals(exposure + step) - residuals(exposure - step)) / 2e-6
        assert torch.allclose(analytic[..., k], numeric, atol=1e-6)


@pytest.mark.parametrize("jacobian", ["analytic", "fd"])
def test_tracking_recovers_pose_and_exposure_of_a_darker_frame(jacobian):
    frozen = textured_box_map(CAMERA)
    truth = torch.eye(4, dtype=torch.float64)
    target = rendered_target(frozen, CAMERA, truth)
    light = torch.tensor([math.log(0.7), 0.04], dtype=torch.float64)  # 30 % darker, lifted blacks
    dark = TrackingTarget(to_frame_exposure(target.color, light).clamp(0, 1), target.depth)
    start = se3_exp(torch.tensor([0.012, -0.008, 0.006, 0.008, -0.01, 0.005], dtype=torch.float64)) @ truth
    config = TrackingConfig(jacobian=jacobian, lm_iterations=12)
    with_exposure = track(
        frozen, dark, CAMERA, start, config, "auto", exposure=torch.zeros(2, dtype=torch.float64),
        exposure_prior=1e-3,
    )  # fmt: skip
    without = track(frozen, dark, CAMERA, start, config, "auto")
    metres, radians = pose_distance(invert_pose(with_exposure.world_to_camera), invert_pose(truth))
    assert metres < 0.002 and radians < math.radians(0.1)
    assert with_exposure.exposure is not None and without.exposure is None
    assert torch.allclose(with_exposure.exposure, light, atol=0.01)
    metres_without, _ = pose_distance(invert_pose(without.world_to_camera), invert_pose(truth))
    assert metres < metres_without  # the uncompensated fit trades pose for brightness


def test_the_prior_holds_the_exposure_at_identity_without_evidence():
    frozen = textured_box_map(CAMERA)
    target = rendered_target(frozen, CAMERA, torch.eye(4, dtype=torch.float64))
    result = track(
        frozen, target, CAMERA, torch.eye(4, dtype=torch.float64), TrackingConfig(), "auto",
        exposure=torch.tensor([0.1, 0.02], dtype=torch.float64), exposure_prior=1e-3,
    )  # fmt: skip
    assert float(result.exposure.abs().max()) < 0.005  # the frame matches the map: back to identity


def test_exposure_needs_lm_tracking():
    with pytest.raises(ConfigError, match="exposure.enabled needs tracking.method: lm"):
        SlamConfig.from_dict({"exposure": {"enabled": True}, "tracking": {"method": "adam"}})
    with pytest.raises(ConfigError, match="ExposureConfig.prior_weight must be >= 0"):
        SlamConfig.from_dict({"exposure": {"prior_weight": -1.0}})


def test_mapping_finds_a_keyframes_exposure_and_keeps_the_maps():
    """Five views of the synthetic room; view 3 is 25 % brighter with a bias. Mapping with its exposure
    free (from identity) finds it, and the map's colours stay those of the other views."""
    gmap, views, _, config = mapped_views()
    light = torch.tensor([math.log(1.25), -0.03], dtype=torch.float64)
    bright = views[3]
    bright.color = to_frame_exposure(bright.color, light).clamp(0, 1)
    for view in views[1:]:
        view.exposure = torch.zeros(2, dtype=torch.float64)
    exposure = ExposureConfig(enabled=True, prior_weight=1e-3, log_gain_lr=0.02, bias_lr=0.01)
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        optimize_map(
            gmap, views, synth_camera(WIDTH, HEIGHT), config.mapping, 60, generator, semantic_loss=None,
            semantic_weight=0.0, decoder_optimizer=None, frame_index=0, backend="auto", exposure=exposure,
        )  # fmt: skip
    assert views[0].exposure is None  # the map's exposure: the gauge
    grey = torch.tensor([0.2, 0.5, 0.8], dtype=torch.float64)  # the response over the colour range
    found = to_frame_exposure(grey, bright.exposure)
    assert torch.allclose(found, to_frame_exposure(grey, light), atol=0.02), bright.exposure
    for view in (views[1], views[2], views[4]):
        assert float(view.exposure.abs().max()) < 0.04, view.exposure
