"""Mapping: densification, the map optimisation over keyframes, and pruning (paper III-D "Mapping").

A round, with the poses fixed:
1. densify (`densify`): new Gaussians on the current frame where the map is missing: silhouette below
   `densify.silhouette_threshold`, or rendered depth behind the GT depth by more than `depth_error_factor`
   times the median depth error (SplaTAM's rule);
2. `iterations` Adam steps (`optimize_map`), each on one view drawn at random from the selected keyframes
   plus the current frame: L = w3 mean_M |D - D_gt| + w4 (0.8 mean |C - C_gt| + 0.2 (1 - SSIM)) + w5 L_sem,
   M = valid GT depth, with colour, depth and semantic channels from ONE render pass; L_sem's omega schedule
   follows the iteration within the round;
   In monocular mode with prior correction the depth target is the keyframe's lambda D_hat + tau, with
   lambda and tau optimised too, and + w_reg (|lambda - lambda_0| + |tau - tau_0|) joins the loss;
3. prune (`prune`): Gaussians with opacity below `prune.min_opacity` or a radius above
   `prune.max_radius_fraction` of the scene radius.
A non-finite loss raises `MappingDivergedError` before the step is applied, so the map stays finite.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from slam.config import DensifyConfig, ExposureConfig, MappingConfig, MonoConfig, PruneConfig
from slam.exposure import prior_penalty, to_frame_exposure
from slam.gaussians import GaussianMap, gaussians_from_pixels
from slam.keyframes import Keyframe
from slam.metrics.image import ssim
from slam.pose import invert_pose, se3_exp
from slam.render import Camera
from slam.semantics import SemanticLoss
from treegen.errors import TreegenError


class MappingDivergedError(TreegenError):
    """The mapping loss became NaN or infinite; the message names the frame and the iteration."""


@dataclass
class MappingStats:
    iterations: int = 0
    seconds: float = 0.0
    losses: dict[str, float] = field(default_factory=dict)  # mean of each term over the round
    forward_seconds: float = 0.0  # renders and losses
    backward_seconds: float = 0.0
    optimizer_seconds: float = 0.0  # the Adam steps of the map, decoder and prior scales


def missing_pixels(
    gmap: GaussianMap, view: Keyframe, camera: Camera, config: DensifyConfig, backend: str
) -> Tensor:  # [H, W] bool
    """Valid-depth pixels the map does not explain at the view's pose (all of them on an empty map)."""
    depth = view.depth
    if len(gmap) == 0:
        return depth[0] > 0
    with torch.no_grad():
        out = gmap.render(camera, view.world_to_camera, semantics=False, backend=backend)
    rendered = out.depth[0]
    error = (depth[0] - rendered).abs() * (depth[0] > 0)
    behind = (rendered > depth[0]) & (error > config.depth_error_factor * error.median())
    return ((out.silhouette[0] < config.silhouette_threshold) | behind) & (depth[0] > 0)


def densify(
    gmap: GaussianMap,
    view: Keyframe,
    camera: Camera,
    config: DensifyConfig,
    embedding_image: Tensor,  # [dim, H, W] initial embedding per pixel
    missing: Tensor,  # [H, W] bool, from `missing_pixels`
) -> int:  # number of Gaussians added
    """Add Gaussians on the `missing` pixels of the view."""
    depth = view.depth
    new = gaussians_from_pixels(
        view.color, depth, invert_pose(view.world_to_camera), camera, missing,
        pixel_stride=config.pixel_stride, radius_scale=config.radius_scale,
        initial_opacity=config.initial_opacity, embedding_image=embedding_image,
        edge_radius_scale=config.edge_radius_scale, edge_depth_jump=config.edge_depth_jump,
    )  # fmt: skip
    gmap.add(new)
    return int(new["means"].shape[0])


def mapping_loss(
    gmap: GaussianMap,
    view: Keyframe,
    camera: Camera,
    config: MappingConfig,
    semantic_loss: SemanticLoss | None,
    semantic_weight: float,
    iteration_in_round: int,
    backend: str,
    prior_regularizer_weight: float = 0.0,
    generator: torch.Generator | None = None,
    world_to_camera: Tensor | None = None,
    exposure: Tensor | None = None,
    exposure_prior: float = 0.0,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The loss of one view; `world_to_camera` (default: the view's) may carry a pose gradient, and
    `exposure` (default: the view's; None: the map's) an exposure gradient, with its prior."""
    semantics = semantic_loss is not None and view.targets is not None
    pose = view.world_to_camera if world_to_camera is None else world_to_camera
    out = gmap.render(camera, pose, semantics=semantics, backend=backend)
    # Monocular with correction: the prior's scale and shift are optimised with the map (paper III-C).
    target = view.depth if view.scale_shift is None else view.scale_shift(view.prior)
    valid = (target[0] > 0) & view.depth_supervised
    depth_term = (out.depth[0] - target[0]).abs()[valid].mean() if bool(valid.any()) else out.depth.sum() * 0
    exposure = view.exposure if exposure is None else exposure
    color = out.color if exposure is None else to_frame_exposure(out.color, exposure)
    l1 = (color - view.color).abs().mean()
    color_term = (1.0 - config.ssim_weight) * l1 + config.ssim_weight * (1.0 - ssim(color, view.color))
    total = config.depth_weight * depth_term + config.color_weight * color_term
    parts = {"depth": depth_term.detach(), "color": color_term.detach()}
    if exposure is not None and exposure.requires_grad:
        total = total + config.color_weight * prior_penalty(exposure, exposure_prior).to(total)
    if view.scale_shift is not None:
        regularizer = view.scale_shift.regularizer()
        total = total + prior_regularizer_weight * regularizer
        parts["prior_reg"] = regularizer.detach()
    if semantics:
        sem, sem_parts = semantic_loss(
            out.features, view.targets, iteration_in_round=iteration_in_round, generator=generator
        )
        total = total + semantic_weight * sem
        parts["semantic"] = sem.detach()
    parts["total"] = total.detach()
    return total, parts


def optimize_map(
    gmap: GaussianMap,
    views: Sequence[Keyframe],
    camera: Camera,
    config: MappingConfig,
    iterations: int,
    generator: torch.Generator,
    *,
    semantic_loss: SemanticLoss | None,
    semantic_weight: float,
    decoder_optimizer: torch.optim.Optimizer | None,
    frame_index: int,
    backend: str,
    prior: MonoConfig | None = None,
    adjust_poses: Sequence[int] = (),
    exposure: ExposureConfig | None = None,
    on_step: Callable[[], None] | None = None,
) -> MappingStats:
    """`iterations` Adam steps on the map, each on a random view of `views`; with `prior` (monocular), the
    views' prior scales and shifts are optimised too (Adam state per round) and their depths refreshed.
    The poses of the views at positions `adjust_poses` are optimised with the map (keyframe bundle
    adjustment, `PoseAdjustment`) and written back to them; with `exposure`, so are the exposures of the
    views that have one (`ExposureAdjustment`). `views` is only indexed (and, with `prior`, `adjust_poses`
    or `exposure`, iterated), so it may build each view when asked for it; `on_step` is called after every
    step (progress bars)."""
    started = time.perf_counter()
    poses = PoseAdjustment.of(views, adjust_poses, config) if adjust_poses else None
    lights = ExposureAdjustment.of(views, exposure) if exposure is not None else None
    sums: dict[str, float] = {}
    aligned = [] if prior is None else [view for view in views if view.scale_shift is not None]
    prior_optimizer = None
    if prior is not None and aligned:
        parameters = [p for view in aligned for p in view.scale_shift.parameters()]
        prior_optimizer = torch.optim.Adam(parameters, lr=prior.scale_shift_lr)
    regularizer_weight = 0.0 if prior is None else prior.regularizer_weight
    forward = backward = stepping = 0.0
    for iteration in range(iterations):
        pick = int(torch.randint(len(views), (1,), generator=generator))
        view = views[pick]
        tick = time.perf_counter()
        loss, parts = mapping_loss(
            gmap, view, camera, config, semantic_loss, semantic_weight, iteration, backend,
            prior_regularizer_weight=regularizer_weight, generator=generator,
            world_to_camera=None if poses is None else poses.pose(pick, view),
            exposure=None if lights is None else lights.exposure(pick),
            exposure_prior=0.0 if exposure is None else exposure.prior_weight,
        )  # fmt: skip
        if not torch.isfinite(loss):
            terms = ", ".join(f"{k}={float(v):.4g}" for k, v in parts.items())
            raise MappingDivergedError(
                f"mapping diverged at frame {frame_index}, iteration {iteration} of the round "
                f"(view of frame {view.frame_index}): loss is {float(loss.detach())} ({terms})"
            )
        gmap.zero_grad()
        pose_optimizer = None if poses is None else poses.optimizer
        exposure_optimizer = None if lights is None else lights.optimizer
        optimizers = (decoder_optimizer, prior_optimizer, pose_optimizer, exposure_optimizer)
        for optimizer in optimizers:
            if optimizer is not None:
                optimizer.zero_grad(set_to_none=True)
        tock = time.perf_counter()
        loss.backward()
        stepped = time.perf_counter()
        gmap.step()
        for optimizer in optimizers:
            if optimizer is not None:
                optimizer.step()
        forward, backward = forward + tock - tick, backward + stepped - tock
        stepping += time.perf_counter() - stepped
        for key, value in parts.items():
            sums[key] = sums.get(key, 0.0) + float(value)
        if on_step is not None:
            on_step()
    for view in aligned:
        view.refresh_depth()
    if poses is not None:
        poses.write_back(views)
    if lights is not None:
        lights.write_back(views)
    losses = {key: value / max(iterations, 1) for key, value in sums.items()}
    return MappingStats(
        iterations, time.perf_counter() - started, losses, forward_seconds=forward, backward_seconds=backward,
        optimizer_seconds=stepping,
    )  # fmt: skip


class PoseAdjustment:
    """Twists (rho, phi) of some views' poses, w2c = exp(rho, phi) w2c_0, optimised by Adam next to the map
    in one round, at `pose_translation_lr` for rho and `pose_rotation_lr` for phi (fresh state per round)."""

    def __init__(self, initial: dict[int, Tensor], config: MappingConfig) -> None:  # position -> [4, 4]
        self.initial = initial
        self.rho = {position: torch.zeros(3, dtype=torch.float64, requires_grad=True) for position in initial}
        self.phi = {position: torch.zeros(3, dtype=torch.float64, requires_grad=True) for position in initial}
        self.optimizer = torch.optim.Adam([
            {"params": list(self.rho.values()), "lr": config.pose_translation_lr},
            {"params": list(self.phi.values()), "lr": config.pose_rotation_lr},
        ])  # fmt: skip

    @classmethod
    def of(cls, views: Sequence[Keyframe], positions: Sequence[int], config: MappingConfig) -> PoseAdjustment:
        return cls({position: views[position].world_to_camera.double() for position in positions}, config)

    def pose(self, position: int, view: Keyframe) -> Tensor:  # [4, 4] world-to-camera
        if position not in self.initial:
            return view.world_to_camera
        twist = torch.cat([self.rho[position], self.phi[position]])
        return se3_exp(twist) @ self.initial[position]

    def write_back(self, views: Sequence[Keyframe]) -> None:
        with torch.no_grad():
            for position in self.initial:
                views[position].world_to_camera = self.pose(position, views[position]).detach().clone()


class ExposureAdjustment:
    """The exposures (log gain, bias) of the views that carry one, optimised by Adam next to the map in one
    round at `log_gain_lr` and `bias_lr` (fresh state per round); views without one keep the map's exposure
    and hold its gauge."""

    def __init__(self, initial: dict[int, Tensor], config: ExposureConfig) -> None:  # position -> [2]
        self.gain = {p: value[:1].detach().clone().requires_grad_(True) for p, value in initial.items()}
        self.bias = {p: value[1:].detach().clone().requires_grad_(True) for p, value in initial.items()}
        self.optimizer = None if not initial else torch.optim.Adam([
            {"params": list(self.gain.values()), "lr": config.log_gain_lr},
            {"params": list(self.bias.values()), "lr": config.bias_lr},
        ])  # fmt: skip

    @classmethod
    def of(cls, views: Sequence[Keyframe], config: ExposureConfig) -> ExposureAdjustment:
        initial = {p: view.exposure for p, view in enumerate(views) if view.exposure is not None}
        return cls(initial, config)

    def exposure(self, position: int) -> Tensor | None:  # [2], None: the map's exposure
        if position not in self.gain:
            return None
        return torch.cat([self.gain[position], self.bias[position]])

    def write_back(self, views: Sequence[Keyframe]) -> None:
        with torch.no_grad():
            for position in self.gain:
                views[position].exposure = self.exposure(position).detach().clone()


def prune(gmap: GaussianMap, config: PruneConfig, scene_radius: float) -> int:
    """Remove transparent and huge Gaussians; returns how many."""
    mask = (gmap.opacities < config.min_opacity) | (gmap.radii > config.max_radius_fraction * scene_radius)
    removed = int(mask.sum())
    gmap.remove(mask)
    return removed
