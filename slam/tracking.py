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
  current pose with the render's Jacobian w.r.t. xi, computed in the same pass by forward-mode derivatives
  (`FrozenMap.render_jacobian`, on every `jacobian_stride`-th pixel; "fd": 6 finite-difference renders),
  solves the damped normal equations with iteratively reweighted least squares (Huber weights beyond
  `lm_huber_color` / `lm_huber_depth`, a robust approximation of the L1 loss), and accepts a step only if
  it lowers the L1 loss on the pixels of the linearisation's mask (a sum over a changing mask would reward
  pushing pixels out of it); the damping grows on rejection and shrinks on success, so the final pose is
  the best one found. A trial render carries the Jacobian for the next iteration; retries after a
  rejection do not. The odometry term's Jacobian is the DVO one (image gradients times d pixel / d xi).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from slam.config import TrackingConfig
from slam.exposure import exposure_jacobian, prior_penalty, to_map_exposure
from slam.pose import invert_pose, point_twist_jacobian, se3_exp
from slam.render import Camera, check_gaussians, rasterize, rasterize_pose_jacobian
from slam.timing import Stopwatch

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
    render_seconds: float = 0.0  # of `seconds`, in render passes (the rest: residuals and the LM solve)
    exposure: Tensor | None = None  # [2] float64 (log gain, bias) found with the pose; None: not estimated


@dataclass(frozen=True)
class FrozenMap:
    """The detached map as tracking renders it: colour + camera depth only. `clock` sums its render time."""

    means: Tensor  # [N, 3]
    radii: Tensor  # [N]
    opacities: Tensor  # [N]
    colors: Tensor  # [N, 3]
    clock: Stopwatch = field(default_factory=Stopwatch, compare=False, repr=False)

    def __post_init__(self) -> None:  # checked once: the renders of a rigid motion of them skip the checks
        check_gaussians(self.means, self.radii, self.opacities, self.colors)

    @classmethod
    def from_params(cls, params: dict[str, Tensor]) -> FrozenMap:
        """The map's current parameters (means and colours share their storage)."""
        return cls(
            means=params["means"].detach(),
            radii=torch.exp(params["log_radii"].detach()),
            opacities=torch.sigmoid(params["opacity_logits"].detach()),
            colors=params["colors"].detach(),
        )

    @classmethod
    def snapshot(cls, params: dict[str, Tensor]) -> FrozenMap:
        """A copy of the map's current parameters that later optimiser steps do not change."""
        frozen = cls.from_params(params)
        return replace(frozen, means=frozen.means.clone(), colors=frozen.colors.clone())

    def render(self, world_to_camera: Tensor, camera: Camera, backend: str) -> tuple[Tensor, Tensor]:
        """([4, H, W] colour + depth, [H, W] silhouette); differentiable w.r.t. the pose only."""
        w2c = world_to_camera.to(self.means)
        means_cam = self.means @ w2c[:3, :3].T + w2c[:3, 3]
        values = torch.cat([self.colors, means_cam[:, 2:3]], dim=1)
        with self.clock.timed():
            return rasterize(
                means_cam, self.radii, self.opacities, values, camera, backend=backend, validate=False
            )

    def render_jacobian(
        self, world_to_camera: Tensor, camera: Camera, backend: str, stride: int = 1
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # [4, H, W], [H, W], [H', W', 4, 6], [H', W', 6]
        """`render` and its Jacobian w.r.t. the twist xi of exp(xi) world_to_camera in the same pass, on
        every `stride`-th pixel and row (slam.render.rasterize_pose_jacobian)."""
        w2c = world_to_camera.to(self.means)
        means_cam = self.means @ w2c[:3, :3].T + w2c[:3, 3]
        values = torch.cat([self.colors, means_cam[:, 2:3]], dim=1)
        with self.clock.timed():
            return rasterize_pose_jacobian(
                means_cam, self.radii, self.opacities, values, camera, depth_channel=3, stride=stride,
                backend=backend, validate=False,
            )  # fmt: skip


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
    `TrackingConfig.odometry_smoothing`, with this frame's image gradients for the analytic Jacobian."""

    reference: OdometryReference
    target: TrackingTarget
    gradients: Tensor  # [2, 4, H, W] d/dx and d/dy of colour and depth (0 where depth has no valid pair)

    @classmethod
    def of(cls, reference: OdometryReference, target: TrackingTarget) -> OdometryTerm:
        return cls(reference, target, image_gradients(target))


def image_gradients(target: TrackingTarget) -> Tensor:  # [2, 4, H, W]
    """Central differences along x and y of colour and depth (one-sided at the border); the depth
    derivative is 0 unless both neighbours have valid depth (a difference with a hole is no slope)."""
    images = torch.cat([target.color, target.depth])  # [4, H, W]
    valid = (target.depth > 0).to(images.dtype)
    gradients = []
    for dim in (2, 1):  # x (columns), then y (rows)
        size = images.shape[dim]
        ahead = torch.arange(size, device=images.device).add(1).clamp(max=size - 1)
        behind = torch.arange(size, device=images.device).sub(1).clamp(min=0)
        span = (ahead - behind).clamp(min=1).to(images.dtype)
        shape = [1, 1, 1]
        shape[dim] = size
        difference = (images.index_select(dim, ahead) - images.index_select(dim, behind)) / span.view(shape)
        pair = valid.index_select(dim, ahead) * valid.index_select(dim, behind)
        difference[3:] = difference[3:] * pair
        gradients.append(difference)
    return torch.stack(gradients)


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


def odometry_jacobian(
    term: OdometryTerm, world_to_camera: Tensor, camera: Camera, config: TrackingConfig
) -> Tensor:  # [P, 4, 6]
    """d `odometry_residuals` / d twist (left perturbation of world_to_camera): the image gradients at the
    warped points times d(u, v) / d xi, and for depth minus d z / d xi (the DVO Jacobian)."""
    w2c = world_to_camera.to(term.reference.points)
    points = term.reference.points @ w2c[:3, :3].T + w2c[:3, 3]
    x, y = points[:, 0], points[:, 1]
    z = points[:, 2].clamp(min=camera.near)
    u = camera.fx * x / z + camera.cx
    v = camera.fy * y / z + camera.cy
    span_u, span_v = max(camera.width - 1, 1), max(camera.height - 1, 1)
    grid = torch.stack([2.0 * u / span_u - 1.0, 2.0 * v / span_v - 1.0], dim=-1)[None, None]
    slopes = F.grid_sample(
        term.gradients.flatten(0, 1)[None], grid.to(term.gradients.dtype), mode="bilinear",
        padding_mode="border", align_corners=True,
    )[0, :, 0].view(2, 4, -1)  # fmt: skip
    motion = point_twist_jacobian(points)  # [P, 3, 6]
    du = camera.fx / z[:, None] * (motion[:, 0] - (x / z)[:, None] * motion[:, 2])  # [P, 6]
    dv = camera.fy / z[:, None] * (motion[:, 1] - (y / z)[:, None] * motion[:, 2])
    jacobian = slopes[0].T[:, :, None] * du[:, None] + slopes[1].T[:, :, None] * dv[:, None]  # [P, 4, 6]
    jacobian[:, 3] -= motion[:, 2]
    weights = torch.tensor([config.color_weight] * 3 + [config.depth_weight], dtype=jacobian.dtype)
    return config.odometry_weight * jacobian * weights.to(jacobian.device)[:, None]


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
    exposure: Tensor | None = None,  # [2] start (log gain, bias); None: the exposure is not estimated
    exposure_prior: float = 0.0,
) -> TrackingResult:
    """Optimise the pose of one frame; the method is `config.method`, coarse to fine when
    `config.coarse_levels` > 0. With `odometry` (and `config.odometry_weight` > 0) the loss adds the
    frame-to-frame term of `odometry_residuals` at full resolution. With `exposure` (LM only) the frame's
    exposure (slam.exposure) is estimated with the pose at full resolution, with the prior
    `exposure_prior` / 2 |e|^2 per masked pixel; the frame-to-frame term compares raw colours."""
    if exposure is not None and config.method != "lm":
        raise ValueError("exposure estimation needs tracking.method 'lm'")
    term = None
    if odometry is not None and config.odometry_weight > 0.0:
        term = OdometryTerm.of(odometry, smoothed(target, config.odometry_smoothing))
    started, rendering = time.perf_counter(), frozen.clock.seconds
    initial = initial_world_to_camera.double()
    optimise = _track_lm if config.method == "lm" else _track_adam
    pose, iterations, renders, coarse_initial_loss = initial, 0, 0, None
    for level in range(config.coarse_levels, 0, -1):
        small_map, small_target, small_camera = coarser(frozen, target, camera, 2**level)
        level = optimise(small_map, small_target, small_camera, pose, config, backend, None)
        pose, iterations, renders = level.pose, iterations + level.iterations, renders + level.renders
    if config.coarse_levels > 0:
        with torch.no_grad():  # the loss at the start pose, at full resolution, for the result
            image, alpha = frozen.render(initial, camera, backend)
        coarse_initial_loss = float(tracking_loss(image, alpha, target, config))
        renders += 1
    extra = {} if exposure is None else {"exposure": exposure, "exposure_prior": exposure_prior}
    final = optimise(frozen, target, camera, pose, config, backend, term, **extra)
    if not torch.isfinite(final.pose).all():
        raise FloatingPointError("tracking produced a non-finite pose")
    return TrackingResult(
        final.pose, final.loss, final.initial_loss if coarse_initial_loss is None else coarse_initial_loss,
        iterations + final.iterations, renders + final.renders, time.perf_counter() - started,
        final.mask_pixels, frozen.clock.seconds - rendering, final.exposure,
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
    widened = FrozenMap(frozen.means, frozen.radii * factor, frozen.opacities, frozen.colors, frozen.clock)
    return widened, TrackingTarget(color, depth), small


@dataclass(frozen=True)
class _Optimised:
    """What one optimiser run on one resolution level found (the fields of TrackingResult it fills)."""

    pose: Tensor  # [4, 4] float64 world-to-camera
    loss: float
    initial_loss: float
    iterations: int
    renders: int
    mask_pixels: int
    exposure: Tensor | None = None  # [2] (log gain, bias) when it was estimated


def _track_adam(
    frozen: FrozenMap, target: TrackingTarget, camera: Camera, initial: Tensor, config: TrackingConfig,
    backend: str, odometry: OdometryTerm | None,
) -> _Optimised:  # fmt: skip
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
    best_loss = best_loss if mask_pixels else 0.0
    return _Optimised(best_pose, best_loss, initial_loss, iterations, iterations, mask_pixels)


@dataclass(frozen=True)
class _Evaluation:
    """The tracking residuals at one pose, with the map part's Jacobian when it was asked for."""

    residuals: Tensor  # [4, H, W] weighted map residuals
    mask: Tensor  # [H, W] bool, M
    odometry: Tensor  # [4, P] weighted odometry residuals (P = 0 without the term)
    valid: Tensor  # [P] bool
    jacobian: Tensor | None  # [H', W', 4, 6] d residuals / d twist on the stride grid (analytic only)
    seen_color: Tensor  # [3, H, W] the observed colour the residuals compare with (in the map's exposure)

    def loss_on(self, mask: Tensor, valid: Tensor) -> float:
        """The L1 loss on given pixels and odometry points (those of another evaluation)."""
        map_loss = self.residuals.abs()[:, mask].sum(dtype=torch.float64)
        return float(map_loss + self.odometry.abs()[:, valid].sum(dtype=torch.float64))


def residual_jacobian(
    image: Tensor,  # [4, H, W] composited colour and depth
    alpha: Tensor,  # [H, W]
    image_jacobian: Tensor,  # [H', W', 4, T] of the composites on every stride-th pixel
    alpha_jacobian: Tensor,  # [H', W', T]
    stride: int,
    config: TrackingConfig,
) -> Tensor:  # [H', W', 4, T]
    """The Jacobian of `weighted_residuals` from the render's: d(C / S) = (dC - (C / S) dS) / S when
    normalising by the silhouette, then the channel weights."""
    jacobian = image_jacobian
    if config.normalize_by_silhouette:
        silhouette = alpha[::stride, ::stride].clamp(min=1e-6)[..., None, None]  # [H', W', 1, 1]
        normalised = image[:, ::stride, ::stride].permute(1, 2, 0)[..., None] / silhouette
        jacobian = (image_jacobian - normalised * alpha_jacobian[:, :, None, :]) / silhouette
    weights = torch.tensor([config.color_weight] * 3 + [config.depth_weight], dtype=jacobian.dtype)
    return jacobian * weights.to(jacobian.device)[:, None]


def _track_lm(
    frozen: FrozenMap, target: TrackingTarget, camera: Camera, initial: Tensor, config: TrackingConfig,
    backend: str, odometry: OdometryTerm | None, exposure: Tensor | None = None, exposure_prior: float = 0.0,
) -> _Optimised:  # fmt: skip
    """LM on the twist, and on the exposure e = (log gain, bias) too when `exposure` (its start) is given:
    the colour residuals then compare the render with the observed colour in the map's exposure."""
    analytic = config.jacobian == "analytic"
    stride = config.jacobian_stride if analytic else 1
    dof = 6 if exposure is None else 8

    def evaluate(pose: Tensor, light: Tensor | None, with_jacobian: bool) -> _Evaluation:
        if analytic and with_jacobian:
            image, alpha, *render_jacobian = frozen.render_jacobian(pose, camera, backend, stride)
            jacobian = residual_jacobian(image, alpha, *render_jacobian, stride, config)
        else:
            (image, alpha), jacobian = frozen.render(pose, camera, backend), None
        odometry_residual, valid = odometry_at(pose)
        seen = target if light is None else TrackingTarget(to_map_exposure(target.color, light), target.depth)
        return _Evaluation(
            weighted_residuals(image, alpha, seen, config), loss_mask(alpha, target, config),
            odometry_residual, valid, jacobian, seen.color,
        )  # fmt: skip

    def odometry_at(pose: Tensor) -> tuple[Tensor, Tensor]:
        if odometry is None:
            return frozen.means.new_zeros(4, 0), torch.zeros(0, dtype=torch.bool, device=frozen.means.device)
        return odometry_residuals(odometry.reference, pose, odometry.target, camera, config)

    def perturbed(pose: Tensor, k: int) -> Tensor:  # the pose moved by lm_fd_step along twist axis k
        step = torch.zeros(6, dtype=torch.float64)
        step[k] = config.lm_fd_step
        return se3_exp(step) @ pose

    def map_rows(
        current: _Evaluation, pose: Tensor, light: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, int]:
        """(J [dof, R], r [R], channel [R]) of the map residuals in the normal equations, and the number of
        frame pixels one row stands for (stride^2)."""
        if analytic:
            sampled = current.mask[::stride, ::stride]
            r = current.residuals[:, ::stride, ::stride][:, sampled].T  # [M, 4]
            jacobian = current.jacobian[sampled]  # [M, 4, 6]
            if light is not None:
                corrected = current.seen_color[:, ::stride, ::stride][:, sampled].T  # [M, 3]
                rows = exposure_jacobian(corrected, light, config.color_weight).to(jacobian)
                jacobian = torch.cat([jacobian, rows], dim=2)
            channel = torch.arange(4, device=r.device).repeat(r.shape[0])
            return jacobian.reshape(-1, dof).T, r.reshape(-1), channel, stride * stride
        r = current.residuals[:, current.mask]  # [4, M]
        jacobian = r.new_empty(dof, r.numel(), dtype=torch.float64)
        for k in range(6):
            image, alpha = frozen.render(perturbed(pose, k), camera, backend)
            seen = TrackingTarget(current.seen_color, target.depth)
            shifted = weighted_residuals(image, alpha, seen, config)[:, current.mask]
            jacobian[k] = ((shifted - r).reshape(-1).double()) / config.lm_fd_step
        if light is not None:  # exact: the render does not depend on the exposure
            rows = exposure_jacobian(current.seen_color[:, current.mask].T, light, config.color_weight)
            jacobian[6:] = rows.permute(2, 1, 0).reshape(2, -1).double()
        channel = torch.arange(4, device=r.device).repeat_interleave(r.shape[1])
        return jacobian, r.reshape(-1).double(), channel, 1

    def odometry_rows(current: _Evaluation, pose: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r = current.odometry[:, current.valid]  # [4, P']
        jacobian = r.new_zeros(dof, r.numel(), dtype=torch.float64)  # no exposure rows: raw colours
        if analytic:
            rows = odometry_jacobian(odometry, pose, camera, config)[current.valid]  # [P', 4, 6]
            jacobian[:6] = rows.permute(1, 0, 2).reshape(-1, 6).T.double()
        else:
            for k in range(6):  # finite differences: warping points costs no render
                shifted = odometry_at(perturbed(pose, k))[0][:, current.valid]
                jacobian[k] = ((shifted - r).reshape(-1).double()) / config.lm_fd_step
        channel = torch.arange(4, device=r.device).repeat_interleave(r.shape[1])
        return jacobian, r.reshape(-1).double(), channel

    def prior_loss(light: Tensor | None, pixels: int) -> float:
        return 0.0 if light is None else float(prior_penalty(light, exposure_prior)) * pixels

    with torch.no_grad():
        pose = initial
        light = None if exposure is None else exposure.double().cpu().clone()
        current = evaluate(pose, light, with_jacobian=True)
        renders, iterations = 1, 0
        mask_pixels = int(current.mask.sum())
        initial_loss = loss = current.loss_on(current.mask, current.valid) + prior_loss(light, mask_pixels)
        # IRLS: Huber thresholds per residual channel (w_color (C - C_gt) x 3, w_depth (D - D_gt)).
        channel_deltas = torch.tensor(
            [config.color_weight * config.lm_huber_color] * 3 + [config.depth_weight * config.lm_huber_depth],
            dtype=torch.float64, device=current.residuals.device,
        ).clamp(min=1e-12)  # fmt: skip
        damping = config.lm_damping
        while iterations < config.lm_iterations and int(current.mask.sum()) >= 6:
            iterations += 1
            if analytic and current.jacobian is None:  # accepted on a retry, evaluated without it
                current = evaluate(pose, light, with_jacobian=True)
                renders += 1
            jacobian, r, channel, pixels_per_row = map_rows(current, pose, light)
            if not analytic:
                renders += 6
            # Normal equations in the residuals' dtype (float32 sums over ~1e5 rows are ample for a step).
            weights = pixels_per_row / torch.maximum(r.abs(), channel_deltas[channel].to(r.dtype))
            hessian = ((jacobian * weights) @ jacobian.T).double()
            gradient = ((jacobian * weights) @ r).double()
            if odometry is not None:
                jacobian, r, channel = odometry_rows(current, pose)
                deltas = (config.odometry_weight * channel_deltas[channel]).clamp(min=1e-12)
                weights = 1.0 / torch.maximum(r.abs(), deltas)
                hessian = hessian + (jacobian * weights) @ jacobian.T
                gradient = gradient + (jacobian * weights) @ r
            pixels = int(current.mask.sum())
            if light is not None:  # the prior exposure_prior / 2 |e|^2 per masked pixel
                hessian[6:, 6:] += exposure_prior * pixels * torch.eye(2, dtype=hessian.dtype)
                gradient[6:] += exposure_prior * pixels * light.to(gradient)
            before = current.loss_on(current.mask, current.valid) + prior_loss(light, pixels)
            accepted = False
            for attempt in range(LM_MAX_REJECTIONS):
                damped = hessian + torch.diag(damping * torch.diagonal(hessian) + 1e-12)
                delta = -torch.linalg.solve(damped, gradient).cpu()
                if float(delta.abs().max()) < config.lm_min_step:
                    break  # converged: the step would not move the camera measurably
                candidate_pose = se3_exp(delta[:6]) @ pose
                candidate_light = None if light is None else light + delta[6:]
                # The first trial usually succeeds and carries the next Jacobian; retries after a rejection
                # render without it, and an accepted retry gets it at the next iteration.
                candidate = evaluate(candidate_pose, candidate_light, with_jacobian=attempt == 0)
                renders += 1
                # Compared on the same pixels: a loss summed over a changing mask would reward shrinking it.
                after = candidate.loss_on(current.mask, current.valid) + prior_loss(candidate_light, pixels)
                if not math.isfinite(after):
                    raise FloatingPointError("tracking loss is not finite")
                if after < before:
                    accepted = True
                    damping = max(damping / 10.0, 1e-9)
                    break
                damping *= 10.0
            if not accepted:
                break
            improvement = (before - after) / max(before, 1e-12)
            pose, light, current = candidate_pose, candidate_light, candidate
            loss = current.loss_on(current.mask, current.valid) + prior_loss(light, int(current.mask.sum()))
            if improvement < config.lm_min_improvement:
                break
    return _Optimised(pose, loss, initial_loss, iterations, renders, mask_pixels, light)
