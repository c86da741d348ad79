"""Tracking recovers a known pose perturbation against a frozen map rendered from the same Gaussians."""

from __future__ import annotations

import math

import pytest
import torch

from slam.config import TrackingConfig
from slam.pose import invert_pose, pose_distance, se3_exp
from slam.render import Camera
from slam.tracking import (
    FrozenMap,
    OdometryReference,
    TrackingTarget,
    best_start,
    coarser,
    loss_mask,
    odometry_residuals,
    residual_jacobian,
    smoothed,
    track,
    weighted_residuals,
)


def textured_box_map(camera: Camera) -> FrozenMap:
    """Gaussians on the inside of a box (back wall, floor, side wall) that fill the whole view, as in a
    mapped room, with a smooth colour pattern."""
    g = torch.Generator().manual_seed(0)

    def grid(
        a: tuple[float, float], b: tuple[float, float], spacing: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        u, v = torch.meshgrid(
            torch.arange(a[0], a[1], spacing), torch.arange(b[0], b[1], spacing), indexing="ij"
        )
        return u.reshape(-1), v.reshape(-1)

    x, y = grid((-2.5, 2.5), (-2.0, 2.0), 0.04)
    back = torch.stack([x, y, torch.full_like(x, 3.0)], dim=1)
    x, z = grid((-2.5, 2.5), (1.0, 3.0), 0.04)
    floor = torch.stack([x, torch.full_like(x, 1.0), z], dim=1)
    z, y = grid((0.8, 3.0), (-2.0, 1.0), 0.04)
    side = torch.stack([torch.full_like(z, -1.4), y, z], dim=1)
    means = torch.cat([back, floor, side])
    # Exactly coplanar Gaussians would swap their compositing order under any rotation (a discontinuous
    # render); real maps are never that flat.
    normals = torch.cat(
        [
            torch.tensor([[0.0, 0.0, 1.0]]).expand(len(back), 3),
            torch.tensor([[0.0, 1.0, 0.0]]).expand(len(floor), 3),
            torch.tensor([[1.0, 0.0, 0.0]]).expand(len(side), 3),
        ]
    )
    means = means + 0.02 * torch.rand(len(means), 1, generator=g) * normals
    pattern = torch.stack(
        [torch.sin(4 * means[:, 0]), torch.cos(5 * means[:, 1]), torch.sin(3 * means[:, 2])], 1
    )
    colors = 0.5 + 0.4 * pattern + 0.05 * torch.rand(means.shape, generator=g)
    radii = torch.full((means.shape[0],), 0.04)
    return FrozenMap(
        means=means, radii=radii, opacities=torch.full_like(radii, 0.7), colors=colors.clamp(0, 1)
    )


def rendered_target(frozen: FrozenMap, camera: Camera, world_to_camera: torch.Tensor) -> TrackingTarget:
    """The frame the map itself renders at a pose: what tracking must recover that pose from."""
    image, alpha = frozen.render(world_to_camera, camera, backend="torch")
    return TrackingTarget(
        color=(image[:3] / alpha).clone(), depth=torch.where(alpha > 0.5, image[3] / alpha, 0.0)[None].clone()
    )


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_tracking_recovers_a_small_perturbation(method: str) -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    true_w2c = torch.eye(4, dtype=torch.float64)
    target = rendered_target(frozen, camera, true_w2c)
    # 2 cm and ~1 degree off.
    start = se3_exp(torch.tensor([0.015, -0.01, 0.008, 0.01, -0.012, 0.006], dtype=torch.float64)) @ true_w2c
    config = TrackingConfig(method=method, adam_iterations=200, lm_iterations=8)
    result = track(frozen, target, camera, start, config, backend="auto")
    start_metres, start_radians = pose_distance(invert_pose(start), invert_pose(true_w2c))
    metres, radians = pose_distance(invert_pose(result.world_to_camera), invert_pose(true_w2c))
    assert start_metres > 0.015
    assert metres < 0.002 and radians < math.radians(0.1)
    assert result.loss < 0.05 * result.initial_loss
    assert result.mask_pixels > 0.5 * camera.width * camera.height


def test_lm_needs_far_fewer_renders_than_adam() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    target = rendered_target(frozen, camera, torch.eye(4, dtype=torch.float64))
    start = se3_exp(torch.tensor([0.01, 0.0, 0.0, 0.0, 0.005, 0.0], dtype=torch.float64))
    result = track(frozen, target, camera, start, TrackingConfig(method="lm"), backend="auto")
    assert result.renders <= 8 * 7 + 4
    assert result.iterations >= 1 and result.loss < result.initial_loss


def test_no_overlap_keeps_the_initial_pose() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    target = TrackingTarget(color=torch.zeros(3, 48, 64), depth=torch.ones(1, 48, 64))
    away = torch.eye(4, dtype=torch.float64)
    away[2, 3] = -10.0  # every Gaussian behind the camera
    for method in ("lm", "adam"):
        result = track(frozen, target, camera, away, TrackingConfig(method=method), backend="auto")
        assert result.mask_pixels == 0
        assert torch.equal(result.world_to_camera, away)


def test_coarser_averages_the_target_and_widens_the_map() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    color = torch.rand(3, 48, 64)
    depth = torch.rand(1, 48, 64) + 1.0
    depth[0, 0, 0] = 0.0  # invalid: the block's depth is the mean of its three valid pixels
    depth[0, 2:4, 2:4] = 0.0  # a wholly invalid block stays invalid
    small_map, small, small_camera = coarser(frozen, TrackingTarget(color, depth), camera, 2)
    assert small_camera == camera.resized(32, 24)
    assert small.color.shape == (3, 24, 32) and small.depth.shape == (1, 24, 32)
    assert torch.allclose(small.color[:, 5, 7], color[:, 10:12, 14:16].mean(dim=(1, 2)))
    assert small.depth[0, 0, 0] == pytest.approx(float(depth[0, :2, :2].sum() / 3))
    assert small.depth[0, 1, 1] == 0.0
    assert torch.equal(small_map.radii, 2 * frozen.radii) and torch.equal(small_map.means, frozen.means)


def test_coarse_to_fine_recovers_what_one_level_cannot() -> None:
    """8 cm and ~3 degrees off: beyond one resolution's basin for the finite-difference Jacobian, within a
    coarser one's."""
    camera = Camera(fx=100.0, fy=100.0, cx=63.5, cy=47.5, width=128, height=96)
    frozen = textured_box_map(camera)
    true_w2c = torch.eye(4, dtype=torch.float64)
    target = rendered_target(frozen, camera, true_w2c)
    start = se3_exp(torch.tensor([0.06, -0.04, 0.03, 0.03, -0.04, 0.02], dtype=torch.float64)) @ true_w2c
    errors = {}
    for levels in (0, 2):
        config = TrackingConfig(method="lm", jacobian="fd", lm_iterations=8, coarse_levels=levels)
        result = track(frozen, target, camera, start, config, backend="auto")
        errors[levels] = pose_distance(invert_pose(result.world_to_camera), invert_pose(true_w2c))[0]
        assert result.initial_loss > result.loss
    assert errors[2] < 0.005 and errors[2] < 0.5 * errors[0], errors


@pytest.mark.parametrize("stride", [1, 2])
def test_analytic_jacobian_recovers_a_large_offset_in_one_pass_per_iteration(stride: int) -> None:
    """The same 8 cm / 3 degree offset at one level: the exact Jacobian has no finite-difference step to
    blur it, and each LM iteration costs a single (Jacobian-carrying) render."""
    camera = Camera(fx=100.0, fy=100.0, cx=63.5, cy=47.5, width=128, height=96)
    frozen = textured_box_map(camera)
    true_w2c = torch.eye(4, dtype=torch.float64)
    target = rendered_target(frozen, camera, true_w2c)
    start = se3_exp(torch.tensor([0.06, -0.04, 0.03, 0.03, -0.04, 0.02], dtype=torch.float64)) @ true_w2c
    config = TrackingConfig(method="lm", lm_iterations=12, jacobian_stride=stride)
    result = track(frozen, target, camera, start, config, backend="auto")
    metres, radians = pose_distance(invert_pose(result.world_to_camera), invert_pose(true_w2c))
    assert metres < 0.002 and radians < math.radians(0.1), (metres, math.degrees(radians))
    assert result.renders <= 1 + result.iterations + 4  # one per trial step (4 rejections at most once)


def test_analytic_and_finite_difference_jacobians_agree_on_the_residuals() -> None:
    """residual_jacobian (forward mode through the render) against central differences of
    weighted_residuals at a pose, float64, on the pixels of the tracking mask."""
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    frozen = FrozenMap(*(t.double() for t in (frozen.means, frozen.radii, frozen.opacities, frozen.colors)))
    target = rendered_target(frozen, camera, torch.eye(4, dtype=torch.float64))
    pose = se3_exp(torch.tensor([0.01, -0.005, 0.004, 0.004, -0.006, 0.003], dtype=torch.float64))
    config = TrackingConfig()
    image, alpha, *render_jacobian = frozen.render_jacobian(pose, camera, backend="auto")
    jacobian = residual_jacobian(image, alpha, *render_jacobian, 1, config)  # [H, W, 4, 6]
    mask = loss_mask(alpha, target, config)
    step = 1e-6
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = step
        plus = weighted_residuals(*frozen.render(se3_exp(xi) @ pose, camera, "auto"), target, config)
        minus = weighted_residuals(*frozen.render(se3_exp(-xi) @ pose, camera, "auto"), target, config)
        central = ((plus - minus) / (2 * step))[:, mask].T  # [M, 4]
        # A few pixels sit where a Gaussian crosses the 1/255 threshold or the early termination within
        # the difference step (the render is not smooth there); everywhere else the two agree.
        close = (jacobian[..., k][mask] - central).abs() <= 1e-5 + 1e-4 * central.abs()
        assert float(close.double().mean()) > 0.99, (k, float(close.double().mean()))


def test_best_start_takes_the_candidate_that_explains_the_frame_better() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    true_w2c = torch.eye(4, dtype=torch.float64)
    target = rendered_target(frozen, camera, true_w2c)
    runaway = se3_exp(torch.tensor([0.08, 0.0, 0.0, 0.0, 0.03, 0.0], dtype=torch.float64))  # extrapolated
    still = se3_exp(torch.tensor([0.005, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64))  # previous pose
    config = TrackingConfig()
    assert torch.equal(best_start(frozen, target, camera, [runaway, still], config), still)
    assert torch.equal(best_start(frozen, target, camera, [still, runaway], config), still)
    behind = torch.eye(4, dtype=torch.float64)
    behind[2, 3] = -10.0  # sees nothing: never chosen, and alone it is kept
    assert torch.equal(best_start(frozen, target, camera, [behind, runaway], config), runaway)
    assert torch.equal(best_start(frozen, target, camera, [behind], config), behind)


def test_robust_weights_ignore_a_patch_of_wrong_depth() -> None:
    """A block of depth 30 cm too far (a Kinect artefact, an object the map has not seen) biases a least-
    squares step; LM's Huber weights at 2 cm / 0.1 treat it like the L1 loss does and ignore it."""
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    true_w2c = torch.eye(4, dtype=torch.float64)
    clean = rendered_target(frozen, camera, true_w2c)
    depth = clean.depth.clone()
    depth[:, 10:20, 45:55] += 0.3  # 3 % of the pixels
    target = TrackingTarget(color=clean.color, depth=depth)
    start = se3_exp(torch.tensor([0.01, -0.008, 0.006, 0.006, -0.008, 0.004], dtype=torch.float64)) @ true_w2c

    def error_cm(**huber: float) -> float:
        config = TrackingConfig(lm_iterations=8, **huber)
        result = track(frozen, target, camera, start, config, backend="auto")
        return 100 * pose_distance(invert_pose(result.world_to_camera), invert_pose(true_w2c))[0]

    robust = error_cm(lm_huber_depth=0.02, lm_huber_color=0.1)  # the defaults
    least_squares = error_cm(lm_huber_depth=0.5, lm_huber_color=1.0)
    assert robust < 0.5  # measured 0.26 cm, from 1.4 cm
    assert least_squares > 4 * robust  # measured 2.4 cm: further off than the start


def test_odometry_residuals_vanish_at_the_true_motion() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    frozen = textured_box_map(camera)
    previous_w2c = torch.eye(4, dtype=torch.float64)
    previous = rendered_target(frozen, camera, previous_w2c)
    reference = OdometryReference.from_view(previous.color, previous.depth, previous_w2c, camera)
    config = TrackingConfig(odometry_weight=1.0, odometry_smoothing=0.0)
    # The same frame at the same pose: every valid pixel lands on itself.
    residual, valid = odometry_residuals(reference, previous_w2c, previous, camera, config)
    assert int(valid.sum()) == int((previous.depth > 0).sum()) == reference.points.shape[0]
    assert residual.abs().max() < 1e-5

    true_w2c = se3_exp(torch.tensor([0.02, 0.01, -0.01, 0.0, 0.01, 0.0], dtype=torch.float64))
    target = rendered_target(frozen, camera, true_w2c)  # unsmoothed: 64x48 has no pixels to spare
    residual, valid = odometry_residuals(reference, true_w2c, target, camera, config)
    assert valid.float().mean() > 0.8
    at_truth = residual[3, valid].abs().median()
    off = se3_exp(torch.tensor([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], dtype=torch.float64)) @ true_w2c
    residual_off, valid_off = odometry_residuals(reference, off, target, camera, config)
    assert at_truth < 0.003  # metres; the rest is where the box's corners interpolate across an edge
    assert residual_off[3, valid_off].abs().median() > 5 * at_truth


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_odometry_term_pulls_tracking_to_the_true_motion_where_the_map_is_off(method: str) -> None:
    """A map 1.5 cm off (a surface mapped from a drifted pose) holds the camera 1.5 cm off; the previous
    frame, at its correct pose, pulls it back to the measured motion."""
    camera = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    scene = textured_box_map(camera)
    previous_w2c = torch.eye(4, dtype=torch.float64)
    previous = rendered_target(scene, camera, previous_w2c)
    true_w2c = se3_exp(torch.tensor([0.015, -0.01, 0.01, 0.005, 0.01, 0.0], dtype=torch.float64))
    target = rendered_target(scene, camera, true_w2c)
    offset = torch.tensor([0.015, 0.0, 0.0])
    shifted = FrozenMap(scene.means + offset, scene.radii, scene.opacities, scene.colors)
    reference = OdometryReference.from_view(previous.color, previous.depth, previous_w2c, camera)

    def error_cm(weight: float) -> float:
        config = TrackingConfig(
            method=method, adam_iterations=200, lm_iterations=8,
            odometry_weight=weight, odometry_smoothing=0.0,
        )  # fmt: skip
        result = track(shifted, target, camera, previous_w2c, config, "auto", reference)
        return 100 * pose_distance(invert_pose(result.world_to_camera), invert_pose(true_w2c))[0]

    map_only, with_odometry = error_cm(0.0), error_cm(4.0)
    assert map_only > 1.0
    # Measured: 1.50 -> 0.34 cm (LM, which weighs the map's pull against the frame's), 1.49 -> 0.07 cm (Adam).
    assert with_odometry < 0.5 * map_only, (map_only, with_odometry)


def test_smoothing_averages_valid_depth_only() -> None:
    color = torch.rand(3, 24, 32)
    depth = torch.full((1, 24, 32), 2.0)
    depth[0, :, 16:] = 3.0  # a depth edge
    depth[0, 5:8, 5:8] = 0.0  # a hole
    out = smoothed(TrackingTarget(color, depth), 1.5)
    assert torch.equal(smoothed(TrackingTarget(color, depth), 0.0).depth, depth)
    assert torch.equal(out.depth[0, 5:8, 5:8], torch.zeros(3, 3))  # holes stay holes
    # Next to the hole the average is over valid pixels only: no pull towards 0.
    assert torch.allclose(out.depth[0, 4:9, 2:10][out.depth[0, 4:9, 2:10] > 0], torch.tensor(2.0))
    assert 2.0 < float(out.depth[0, 12, 15]) < 3.0 and 2.0 < float(out.depth[0, 12, 16]) < 3.0  # the edge
    assert torch.allclose(out.depth[0, :, 22:], torch.tensor(3.0))
    assert out.color.shape == color.shape and out.color.std() < color.std()
    flat = torch.full((3, 24, 32), 0.25)
    assert torch.allclose(smoothed(TrackingTarget(flat, depth), 2.0).color, flat)  # edges replicated
