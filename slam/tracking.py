"""Pose-only tracking of one frame against the frozen map (paper III-D "Tracking").

Loss (SplaTAM / Hier-SLAM): L = sum over pixels in M of w_depth |D - D_gt| + w_color sum_rgb |C - C_gt|,
M = (silhouette > delta) & (D_gt > 0), recomputed at every iterate as in SplaTAM. By default C and D are the
composites divided by the silhouette (`normalize_by_silhouette`; SplaTAM compares the raw composites, which
are short by (1 - S) of the true value). The pose is w2c(xi) = exp(xi) w2c_0 with a twist xi in the camera
frame; w2c_0 comes from the constant-velocity model. The map is detached and only colour and depth are
composited (no semantic channels), so tracking never pays for map gradients or semantics.

Two optimisers:
- "adam" (SplaTAM): `adam_iterations` gradient steps on xi (one forward + backward render each); the pose of
  the lowest loss seen is kept.
- "lm" (default): Levenberg-Marquardt. Each iteration linearises the weighted residual image around the
  current pose with a forward finite-difference Jacobian (6 forward-only renders, no backward pass), solves
  the damped normal equations with iteratively reweighted least squares (Huber weights beyond
  `lm_huber_color` / `lm_huber_depth`, a robust approximation of the L1 loss), and accepts a step only if
  it lowers the L1 loss on the pixels of the linearisation's mask (a sum over a changing mask would reward
  pushing pixels out of it); the damping grows on rejection and shrinks on success, so the final pose is
  the best one found.
  Measured on tests/test_tracking.py's box scene (64x48, 2 cm / 1 degree off, cpu backend, one thread):
  LM with 8 iterations (57 forward renders) ends 0.04 cm off; Adam is still 2.1 cm off after SplaTAM's 40
  steps and needs ~200 (forward + backward each) to reach 0.004 cm. On the synthetic room (160x120, map from
  one frame, 2-10 cm initial error) LM ended 1.2 cm off in 4-8 iterations (0.6-1.0 s), Adam 1.1-10 cm off
  after 40 steps (1.6 s): LM is the default.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from slam.config import TrackingConfig
from slam.pose import invert_pose, se3_exp
from slam.render import Camera, rasterize

# LM retries a rejected step this many times with a larger damping before giving up for the frame.
LM_MAX_REJECTIONS = 4


@dataclass(frozen=True)
class TrackingResult:
    world_to_camera: Tensor  # [4, 4] float64, the best pose found
    loss: float  # tracking loss at that pose (with the odometry term when it is on)
    initial_loss: float  # loss at the initial (constant-velocity) pose
    iterations: int  # optimiser iterations (Adam steps or LM Jacobians)
    renders: int  # render passes (Adam: forward + backward each)
    seconds: float
    mask_pixels: int  # pixels in M at the initial pose; 0 means the map does not cover the frame


@dataclass(frozen=True)
class FrozenMap:
    """The detached map as tracking renders it: colour + camera depth only."""

    means: Tensor  # [N, 3]
    radii: Tensor  # [N]
    opacities: Tensor  # [N]
    colors: Tensor  # [N, 3]

    @classmethod
    def from_params(cls, params: dict[str, Tensor]) -> FrozenMap:
        return cls(
            means=params["means"].detach(),
            radii=torch.exp(params["log_radii"].detach()),
            opacities=torch.sigmoid(params["opacity_logits"].detach()),
            colors=params["colors"].detach(),
        )

    def render(self, world_to_camera: Tensor, camera: Camera, backend: str) -> tuple[Tensor, Tensor]:
        """([4, H, W] colour + depth, [H, W] silhouette); differentiable w.r.t. the pose only."""
        w2c = world_to_camera.to(self.means)
        means_cam = self.means @ w2c[:3, :3].T + w2c[:3, 3]
        values = torch.cat([self.colors, means_cam[:, 2:3]], dim=1)
        return rasterize(means_cam, self.radii, self.opacities, values, camera, backend=backend)


@dataclass(frozen=True)
class TrackingTarget:
    color: Tensor  # [3, H, W]
    depth: Tensor  # [1, H, W], 0 = invalid


@dataclass(frozen=True)
class OdometryReference:
    """The previous frame for the frame-to-frame term: its valid-depth pixels as world points (at the
    frame's estimated pose) with their colours."""

    points: Tensor  # [P, 3] world
    colors: Tensor  # [P, 3]

    @classmethod
    def from_view(
        cls,
        color: Tensor,  # [3, H, W]
        depth: Tensor,  # [1, H, W], 0 = invalid
        world_to_camera: Tensor,  # [4, 4]
        camera: Camera,
        smoothing: float = 0.0,  # Gaussian sigma in pixels, as `smoothed`
    ) -> OdometryReference:
        smooth = smoothed(TrackingTarget(color, depth), smoothing)
        color, depth = smooth.color, smooth.depth
        rows, cols = torch.nonzero(depth[0] > 0, as_tuple=True)
        z = depth[0, rows, cols].double()
        x = (cols.double() - camera.cx) / camera.fx * z
        y = (rows.double() - camera.cy) / camera.fy * z
        camera_to_world = invert_pose(world_to_camera.double().cpu()).to(z.device)
        world = torch.stack([x, y, z], dim=1) @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
        return cls(points=world.to(depth.dtype), colors=color[:, rows, cols].T.contiguous())


@dataclass(frozen=True)
class OdometryTerm:
    """The frame-to-frame term of one frame's tracking: the previous frame and this frame, both smoothed by
    `TrackingConfig.odometry_smoothing`."""

    reference: OdometryReference
    target: TrackingTarget


def smoothed(target: TrackingTarget, sigma: float) -> TrackingTarget:
    """Colour and depth blurred by a Gaussian of `sigma` pixels (0: unchanged). Depth is averaged over its
    valid pixels only (normalised convolution), and a pixel stays valid where it was valid and at least half
    of its kernel's weight is. Dense odometry linearises the images, and unblurred Kinect frames are linear
    over a fraction of a pixel only (see `TrackingConfig.odometry_smoothing` for what 2 pixels measured)."""
    if sigma == 0.0:
        return target
    radius = max(int(math.ceil(2.0 * sigma)), 1)
    offsets = torch.arange(-radius, radius + 1, dtype=target.color.dtype, device=target.color.device)
    kernel = torch.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = kernel / kernel.sum()

    def blur(images: Tensor) -> Tensor:  # [C, H, W] -> [C, H, W], edges replicated
        channels = images.shape[0]
        rows = F.conv2d(
            F.pad(images[None], (radius, radius, 0, 0), mode="replicate"),
            kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels,
        )  # fmt: skip
        return F.conv2d(
            F.pad(rows, (0, 0, radius, radius), mode="replicate"),
            kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels,
        )[0]  # fmt: skip

    valid = (target.depth > 0).to(target.depth.dtype)
    sums = blur(torch.cat([target.depth * valid, valid]))
    keep = (valid > 0) & (sums[1:2] >= 0.5)
    depth = torch.where(keep, sums[0:1] / sums[1:2].clamp(min=1e-12), torch.zeros_like(target.depth))
    return TrackingTarget(color=blur(target.color), depth=depth)


def odometry_residuals(
    reference: OdometryReference, world_to_camera: Tensor, target: TrackingTarget, camera: Camera,
    config: TrackingConfig,
) -> tuple[Tensor, Tensor]:  # ([4, P] weighted residuals, [P] bool valid)  # fmt: skip
    """Dense RGB-D odometry residuals of the previous frame's points warped into this frame (Steinbruecker
    et al. 2011, the photometric + geometric "hybrid" term of Open3D): w_odometry w_color (C(u) - C_prev)
    per channel and w_odometry w_depth (D(u) - z), with C and D sampled bilinearly at the projection u and
    z the point's depth in this camera. Valid: in front of the camera, inside the image (the half-pixel
    border samples the edge pixels), all four depth neighbours valid and |D(u) - z| below
    `odometry_max_depth_difference` (occlusions, new surfaces). `target` is this frame smoothed as the
    reference was."""
    w2c = world_to_camera.to(reference.points)
    points = reference.points @ w2c[:3, :3].T + w2c[:3, 3]
    z = points[:, 2]
    safe_z = z.clamp(min=camera.near)
    u = camera.fx * points[:, 0] / safe_z + camera.cx
    v = camera.fy * points[:, 1] / safe_z + camera.cy
    span_u, span_v = max(camera.width - 1, 1), max(camera.height - 1, 1)
    grid = torch.stack([2.0 * u / span_u - 1.0, 2.0 * v / span_v - 1.0], dim=-1)[None, None]
    images = torch.cat([target.color, target.depth, (target.depth > 0).to(target.depth.dtype)])
    sampled = F.grid_sample(
        images[None], grid.to(images.dtype), mode="bilinear", padding_mode="border", align_corners=True
    )[0, :, 0]  # [5, P]
    depth_difference = sampled[3] - z
    valid = (
        (z > camera.near) & (u >= -0.5) & (u <= span_u + 0.5) & (v >= -0.5) & (v <= span_v + 0.5)
        & (sampled[4] > 0.999)
        & (depth_difference.abs() < config.odometry_max_depth_difference)
    )  # fmt: skip
    color_residual = config.color_weight * (sampled[:3] - reference.colors.T)
    residual = torch.cat([color_residual, config.depth_weight * depth_difference[None]])
    return config.odometry_weight * residual, valid


def weighted_residuals(
    image: Tensor, alpha: Tensor, target: TrackingTarget, config: TrackingConfig
) -> Tensor:  # [4, H, W], [H, W] -> [4, H, W]
    """w_color (C - C_gt) per channel and w_depth (D - D_gt): their absolute sum over M is the loss.

    With `config.normalize_by_silhouette`, C and D are divided by the silhouette first."""
    if config.normalize_by_silhouette:
        image = image / alpha.clamp(min=1e-6)
    return torch.cat(
        [config.color_weight * (image[:3] - target.color), config.depth_weight * (image[3:4] - target.depth)]
    )


def loss_mask(alpha: Tensor, target: TrackingTarget, config: TrackingConfig) -> Tensor:  # -> [H, W] bool
    return (alpha.detach() > config.silhouette_threshold) & (target.depth[0] > 0)


def tracking_loss(image: Tensor, alpha: Tensor, target: TrackingTarget, config: TrackingConfig) -> Tensor:
    mask = loss_mask(alpha, target, config)
    return weighted_residuals(image, alpha, target, config).abs()[:, mask].sum()


def track(
    frozen: FrozenMap,
    target: TrackingTarget,
    camera: Camera,
    initial_world_to_camera: Tensor,  # [4, 4] float64
    config: TrackingConfig,
    backend: str = "auto",
    odometry: OdometryReference | None = None,
) -> TrackingResult:
    """Optimise the pose of one frame; the method is `config.method`, coarse to fine when
    `config.coarse_levels` > 0. With `odometry` (and `config.odometry_weight` > 0) the loss adds the
    frame-to-frame term of `odometry_residuals` at full resolution."""
    term = None
    if odometry is not None and config.odometry_weight > 0.0:
        term = OdometryTerm(odometry, smoothed(target, config.odometry_smoothing))
    started = time.perf_counter()
    initial = initial_world_to_camera.double()
    optimise = _track_lm if config.method == "lm" else _track_adam
    pose, iterations, renders, coarse_initial_loss = initial, 0, 0, None
    for level in range(config.coarse_levels, 0, -1):
        small_map, small_target, small_camera = coarser(frozen, target, camera, 2**level)
        pose, _, level_initial_loss, level_iterations, level_renders, _ = optimise(
            small_map, small_target, small_camera, pose, config, backend, None
        )
        iterations, renders = iterations + level_iterations, renders + level_renders
    if config.coarse_levels > 0:
        with torch.no_grad():  # the loss at the start pose, at full resolution, for the result
            image, alpha = frozen.render(initial, camera, backend)
        coarse_initial_loss = float(tracking_loss(image, alpha, target, config))
        renders += 1
    pose, loss, initial_loss, level_iterations, level_renders, mask_pixels = optimise(
        frozen, target, camera, pose, config, backend, term
    )
    iterations, renders = iterations + level_iterations, renders + level_renders
    if not torch.isfinite(pose).all():
        raise FloatingPointError("tracking produced a non-finite pose")
    return TrackingResult(
        pose, loss, initial_loss if coarse_initial_loss is None else coarse_initial_loss, iterations,
        renders, time.perf_counter() - started, mask_pixels,
    )  # fmt: skip


@torch.no_grad()
def best_start(
    frozen: FrozenMap,
    target: TrackingTarget,
    camera: Camera,
    candidates: list[Tensor],  # [4, 4] world-to-camera start poses, the preferred one first
    config: TrackingConfig,
    backend: str = "auto",
) -> Tensor:
    """The candidate with the lowest mean tracking loss per masked pixel (a sum would favour poses that see
    less of the map); ties and empty masks keep the earlier candidate."""
    best, best_loss = candidates[0], math.inf
    for pose in candidates:
        image, alpha = frozen.render(pose.double(), camera, backend)
        mask = loss_mask(alpha, target, config)
        pixels = int(mask.sum())
        if pixels == 0:
            continue
        loss = float(weighted_residuals(image, alpha, target, config).abs()[:, mask].sum()) / pixels
        if loss < best_loss:
            best, best_loss = pose, loss
    return best


def coarser(
    frozen: FrozenMap, target: TrackingTarget, camera: Camera, factor: int
) -> tuple[FrozenMap, TrackingTarget, Camera]:
    """The tracking problem at 1/`factor` resolution: the target averaged over factor x factor blocks (depth
    over its valid pixels), the camera resized by the pixel-centre rule, and the map's radii widened by
    `factor` so that its render is as smooth as the averaged image (isotropic Gaussians of about a pixel
    would otherwise fall between the coarse pixels and leave holes in the silhouette)."""
    height, width = target.color.shape[-2:]
    small = camera.resized(max(width // factor, 1), max(height // factor, 1))
    crop_h, crop_w = small.height * factor, small.width * factor
    color = F.avg_pool2d(target.color[None, :, :crop_h, :crop_w], factor)[0]
    depth = target.depth[:, :crop_h, :crop_w]
    valid = (depth > 0).to(depth.dtype)
    depth_sum = F.avg_pool2d((depth * valid)[None], factor)[0]
    valid_share = F.avg_pool2d(valid[None], factor)[0]
    mean_depth = depth_sum / valid_share.clamp(min=1e-12)
    depth = torch.where(valid_share > 0, mean_depth, torch.zeros_like(depth_sum))
    widened = FrozenMap(frozen.means, frozen.radii * factor, frozen.opacities, frozen.colors)
    return widened, TrackingTarget(color, depth), small


def _track_adam(
    frozen: FrozenMap, target: TrackingTarget, camera: Camera, initial: Tensor, config: TrackingConfig,
    backend: str, odometry: OdometryTerm | None,
) -> tuple[Tensor, float, float, int, int, int]:  # fmt: skip
    rho = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.Adam(
        [{"params": [rho], "lr": config.translation_lr}, {"params": [phi], "lr": config.rotation_lr}]
    )
    best_pose, best_loss = initial, float("inf")
    initial_loss, mask_pixels = None, 0
    for _ in range(config.adam_iterations):
        pose = se3_exp(torch.cat([rho, phi])) @ initial
        image, alpha = frozen.render(pose, camera, backend)
        mask = loss_mask(alpha, target, config)
        loss = weighted_residuals(image, alpha, target, config).abs()[:, mask].sum()
        if odometry is not None:
            odometry_residual, valid = odometry_residuals(
                odometry.reference, pose, odometry.target, camera, config
            )
            loss = loss + odometry_residual.abs()[:, valid].sum()
        value = float(loss.detach())
        if not torch.isfinite(loss):
            raise FloatingPointError("tracking loss is not finite")
        if initial_loss is None:
            initial_loss, mask_pixels = value, int(mask.sum())
            if mask_pixels == 0:
                break
        if value < best_loss:
            best_loss, best_pose = value, pose.detach().clone()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    iterations = config.adam_iterations if mask_pixels else 1
    initial_loss = 0.0 if initial_loss is None else initial_loss
    return best_pose, (best_loss if mask_pixels else 0.0), initial_loss, iterations, iterations, mask_pixels


def _track_lm(
    frozen: FrozenMap, target: TrackingTarget, camera: Camera, initial: Tensor, config: TrackingConfig,
    backend: str, odometry: OdometryTerm | None,
) -> tuple[Tensor, float, float, int, int, int]:  # fmt: skip
    def residuals(pose: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """([4, H, W] map residuals, [H, W] mask, [4, P] odometry residuals, [P] valid); P = 0 without
        odometry."""
        image, alpha = frozen.render(pose, camera, backend)
        if odometry is None:
            odometry_residual = image.new_zeros(4, 0)
            valid = torch.zeros(0, dtype=torch.bool, device=image.device)
        else:
            odometry_residual, valid = odometry_residuals(
                odometry.reference, pose, odometry.target, camera, config
            )
        return weighted_residuals(image, alpha, target, config), loss_mask(alpha, target, config), \
            odometry_residual, valid  # fmt: skip

    def stacked(r: Tensor, o: Tensor, mask: Tensor, valid: Tensor) -> Tensor:  # the LM residual vector
        return torch.cat([r[:, mask].reshape(-1), o[:, valid].reshape(-1)]).double()

    with torch.no_grad():
        pose = initial
        r0, mask, o0, valid = residuals(pose)
        renders, iterations = 1, 0
        mask_pixels = int(mask.sum())
        loss = float(stacked(r0, o0, mask, valid).abs().sum())
        initial_loss = loss
        # Per residual channel: the weighted residuals are w_color (C - C_gt) and w_depth (D - D_gt).
        channel_deltas = torch.tensor(
            [config.color_weight * config.lm_huber_color] * 3 + [config.depth_weight * config.lm_huber_depth],
            dtype=torch.float64,
            device=r0.device,
        ).clamp(min=1e-12)
        damping = config.lm_damping
        while iterations < config.lm_iterations and int(mask.sum()) >= 6:
            iterations += 1
            r_vec = stacked(r0, o0, mask, valid)
            huber_deltas = torch.cat([
                channel_deltas.repeat_interleave(int(mask.sum())),
                (config.odometry_weight * channel_deltas).repeat_interleave(int(valid.sum())),
            ]).clamp(min=1e-12)  # fmt: skip
            jacobian = r_vec.new_empty(6, r_vec.numel())
            for k in range(6):
                step = torch.zeros(6, dtype=torch.float64)
                step[k] = config.lm_fd_step
                r_k, _, o_k, _ = residuals(se3_exp(step) @ pose)
                jacobian[k] = (stacked(r_k, o_k, mask, valid) - r_vec) / config.lm_fd_step
            renders += 6
            weights = 1.0 / torch.maximum(r_vec.abs(), huber_deltas)
            hessian = (jacobian * weights) @ jacobian.T
            gradient = (jacobian * weights) @ r_vec
            accepted = False
            for _ in range(LM_MAX_REJECTIONS):
                damped = hessian + torch.diag(damping * torch.diagonal(hessian) + 1e-12)
                delta = -torch.linalg.solve(damped, gradient).cpu()
                candidate = se3_exp(delta) @ pose
                r1, mask1, o1, valid1 = residuals(candidate)
                renders += 1
                # Compared on the same pixels: a loss summed over a changing mask would reward shrinking it.
                loss_same_pixels = float(stacked(r1, o1, mask, valid).abs().sum())
                current = float(r_vec.abs().sum())
                if not math.isfinite(loss_same_pixels):
                    raise FloatingPointError("tracking loss is not finite")
                if loss_same_pixels < current:
                    accepted = True
                    damping = max(damping / 10.0, 1e-9)
                    break
                damping *= 10.0
            if not accepted:
                break
            improvement = (current - loss_same_pixels) / max(current, 1e-12)
            pose, r0, mask, o0, valid = candidate, r1, mask1, o1, valid1
            loss = float(stacked(r0, o0, mask, valid).abs().sum())
            if improvement < config.lm_min_improvement:
                break
    return pose, loss, initial_loss, iterations, renders, mask_pixels
