"""Typed configuration of the SLAM loop: one dataclass per stage, nested in `SlamConfig`.

    config = SlamConfig()                                   # the CPU-friendly defaults
    config = load_config("configs/replica.yaml")            # a preset (YAML of `SlamConfig.to_dict()`)
    config = override(config, {"mapping": {"iterations": 60}, "seed": 3})
    save_config(config, "out/config.yaml")

`from_dict` accepts partial dictionaries (missing keys keep their defaults) and rejects unknown keys and
values of the wrong type with a `ConfigError` naming the key path (``mapping.iterations``). Every field is
documented where it is declared; the defaults and why they were chosen are in the comments.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from slam.configio import Config, ConfigError, _join, _kind, from_dict, to_dict
from slam.priors.config import DepthPriorConfig
from slam.semantics import CODEC_KINDS, SemanticLossConfig
from treegen.atomic import atomic_write_text

TRACKING_METHODS = ("lm", "adam")
JACOBIANS = ("analytic", "fd")
BACKEND_NAMES = ("auto", "torch", "cpu", "gsplat")
MODES = ("rgbd", "mono")
DEVICE_FORM = re.compile(r"cpu|cuda(:\d+)?")
MAX_SEED = 2**32 - 1


@dataclass(frozen=True)
class TrackingConfig:
    """Pose-only optimisation per frame against the frozen map (paper III-D "Tracking")."""

    method: Literal["lm", "adam"] = "lm"
    """"lm": Levenberg-Marquardt on the 6-DoF twist (see `jacobian`); "adam": SplaTAM's gradient descent.
    LM is the default: it reaches the same accuracy with far fewer render passes (docs/results.md)."""
    adam_iterations: int = 40
    """Adam steps per frame (SplaTAM: 40 on Replica, 200 on TUM)."""
    rotation_lr: float = 4e-4
    """Adam learning rate of the rotation part of the twist (radians per step scale; SplaTAM's 4e-4)."""
    translation_lr: float = 2e-3
    """Adam learning rate of the translation part of the twist (metres per step scale; SplaTAM's 2e-3)."""
    lm_iterations: int = 8
    """Maximum Levenberg-Marquardt iterations per frame (each: one Jacobian of 6 renders, plus one render per
    trial step); the loop stops earlier when a step no longer lowers the loss."""
    lm_damping: float = 1e-3
    """Initial LM damping lambda, relative to the diagonal of J^T W J."""
    jacobian: Literal["analytic", "fd"] = "analytic"
    """LM's Jacobian of the map residuals: "analytic" from forward-mode derivatives carried through the same
    render pass (slam.render.rasterize_jacobian; one pass per iteration), "fd" from 6 extra
    finite-difference renders of step `lm_fd_step` (the former method, kept for comparison)."""
    jacobian_stride: int = 1
    """Analytic Jacobian: only every `jacobian_stride`-th pixel of every `jacobian_stride`-th row enters the
    normal equations (1, 2, 4, 8 or 16); the step is still accepted on the loss over all pixels."""
    lm_fd_step: float = 1e-3
    """`jacobian: fd`: the finite-difference step of the twist (radians and metres). On Kinect frames a
    small rotation and a translation change the image almost alike; steps above ~1e-4 blur the two."""
    lm_min_improvement: float = 1e-4
    """LM stops when an accepted step lowers the loss by less than this fraction."""
    lm_min_step: float = 1e-5
    """LM stops when its next step is below this in every twist component (radians and metres: 0.01 mm,
    0.6 millidegrees), without rendering it."""
    lm_huber_color: float = 0.1
    """Colour residual (per channel, [0, 1] units, before `color_weight`) beyond which LM's IRLS weights
    switch from least squares to the L1 regime of the tracking loss."""
    lm_huber_depth: float = 0.02
    """Depth residual in metres (before `depth_weight`) beyond which LM's IRLS weights switch from least
    squares to the L1 regime. Kinect depth at object boundaries, pixels the map does not yet explain and
    misregistered colour give residuals of decimetres; under least squares (the former 0.3 m / 0.6) a few
    of them steer the step. Measured on 7-Scenes redkitchen at 320x240, frames 0-79: ATE 2.08 -> 0.89 cm
    (the camera no longer jumps 5 cm at frames 41-57); on the synthetic room (160x120, 30 frames)
    0.31 -> 0.24 cm."""
    zero_velocity_fallback: bool = False
    """Also try the previous pose (zero velocity) as the start and keep whichever explains the frame better
    (mean loss per masked pixel), so that the velocity of one badly tracked frame is not extrapolated frame
    after frame. On by the 7-Scenes and TUM presets (handheld, irregular motion): on 7-Scenes redkitchen at
    320x240 the constant-velocity start alone lost the camera at frames 40-44 (21 cm off at frame 44, error
    growing 3-4 cm per frame), with the fallback the error peaked at 8 cm at frame 51 and came back to 4 cm
    by frame 55. Off elsewhere (smooth trajectories: no measured need, one extra render per frame)."""
    coarse_levels: int = 0
    """Coarse-to-fine: first optimise at 1/2^k resolution for k = coarse_levels..1 (each with the full
    iteration budget; the map's radii widened by 2^k), then at full resolution. It widens the basin of
    convergence: on tests/test_tracking.py's box scene (128x96) 2 levels recover an 8 cm / 3 degree offset
    that one level does not. Off by default: on 7-Scenes redkitchen at 320x240, where plain LM loses the
    camera at frames 40-44 (8 or 20 iterations alike; the same frames at 160x120 stay within 3 cm), 1 or 2
    levels on frames 30-42 still drifted 5-8 cm, so they are not yet the fix there."""
    depth_weight: float = 1.0
    """w1: weight of the L1 depth term (metres)."""
    color_weight: float = 0.5
    """w2: weight of the L1 colour term (summed over RGB)."""
    odometry_weight: float = 0.0
    """Weight of a frame-to-frame term next to the map (RGB-D only): the previous frame's valid pixels, at
    its estimated pose, warped into this frame, with the same w1 / w2 L1 depth and colour residuals against
    this frame's measurements (dense RGB-D odometry as in Open3D's hybrid term). 0 (default) tracks
    against the map alone. It helps where the map is still thin or off (new surfaces seen from one view,
    Kinect edges): there, the map's loss minimum lies off the true motion."""
    odometry_max_depth_difference: float = 0.03
    """Warped points whose depth differs from this frame's by more than this (metres; Open3D's default
    max_depth_diff) are occluded or newly seen and leave the odometry term."""
    odometry_smoothing: float = 2.0
    """Gaussian blur (sigma, pixels) of both frames' colour and depth for the odometry term, so that its
    linearisation holds over more than a pixel (Open3D smooths its pyramid levels likewise). On 8 7-Scenes
    redkitchen pairs (frames 150-240, 320x240, odometry alone from the GT constant-velocity start, 1e-4
    finite-difference step) the error against the GT motion was 0.31 cm on average unblurred and 0.25 cm
    with 2 pixels (Open3D on the same pairs: 0.18 cm)."""
    silhouette_threshold: float = 0.99
    """delta: only pixels whose rendered silhouette exceeds this (and with valid depth) enter the loss."""
    normalize_by_silhouette: bool = True
    """Compare C / S and D / S with the frame instead of the raw composites C and D (SplaTAM: raw). The raw
    depth is short by (1 - S) x depth, up to 3 cm at 3 m inside the S > 0.99 mask, and S changes with the
    pose; the normalised values are what a sensor measures. On single-frame maps of the synthetic room the
    two gave poses within a few millimetres of each other."""

    def __post_init__(self) -> None:
        _check_choice(self, "method", TRACKING_METHODS)
        _check_choice(self, "jacobian", JACOBIANS)
        _check_choice(self, "jacobian_stride", (1, 2, 4, 8, 16))
        _check_positive(
            self, "adam_iterations", "lm_iterations", "rotation_lr", "translation_lr", "lm_fd_step",
            "odometry_max_depth_difference",
        )  # fmt: skip
        _check_non_negative(
            self, "lm_damping", "lm_min_improvement", "lm_min_step", "lm_huber_color", "lm_huber_depth",
            "depth_weight",
            "color_weight", "coarse_levels", "odometry_weight", "odometry_smoothing",
        )  # fmt: skip
        _check_unit_interval(self, "silhouette_threshold")


@dataclass(frozen=True)
class MappingConfig:
    """Map optimisation over keyframes with the poses fixed (paper III-D "Mapping")."""

    frames: Literal["keyframes", "all"] = "keyframes"
    """Which frames get a mapping round: "keyframes" (see KeyframeConfig: every `every`-th frame, or earlier
    when the frame shows new geometry) or "all" (SplaTAM: every frame). Frames without a round still get
    Gaussians where the map is empty, so tracking the next frame sees them."""
    iterations: int = 20
    """Adam steps per mapping round (Hier-SLAM: 60 on a GPU; 20 fits the 3 s/frame CPU budget at 160x120)."""
    first_frame_iterations: int = 100
    """Adam steps on the first frame, which has no map to start from."""
    final_iterations: int = 500
    """Adam steps of the final refinement after the last frame, each on one processed frame drawn at random
    and seen from its estimated pose (monocular: on the keyframes, whose depth targets are the aligned
    priors); poses stay fixed. A round optimises the current frame and a window of keyframes only, so the
    views between keyframes keep whatever later rounds did to them. On the synthetic room (160x120, 100
    frames, one-hot) depth L1 went 1.033 -> 0.998 / 0.967 / 0.942 / 0.910 cm after 100 / 200 / 400 / 800
    steps over all frames, and to 1.007 / 0.998 / 0.992 / 0.969 cm over the keyframes alone (58 ms per
    step there); a whole run with the 500 default: depth L1 0.935 cm, PSNR 31.04 dB, leaf mIoU 96.39 %
    (1.033, 30.30, 95.12 without), 62 s on a busy 2-core machine. 0 turns it off."""
    depth_weight: float = 2.0
    """w3: weight of the L1 depth term over valid GT depth (SplaTAM: 1.0). Measured on the synthetic room
    (160x120, 30 frames, one-hot, densify silhouette threshold 0.97): depth L1 1.07 cm at 1.0, 0.95 cm at
    2.0, with PSNR 30.24 / 30.26 dB and ATE 0.23 / 0.21 cm."""
    color_weight: float = 0.5
    """w4: weight of the colour term (1 - ssim_weight) L1 + ssim_weight (1 - SSIM)."""
    ssim_weight: float = 0.2
    """Share of (1 - SSIM) in the colour term (SplaTAM and Hier-SLAM: 0.2)."""
    means_lr: float = 1e-4
    """Adam learning rate of the Gaussian centres in metres (SplaTAM's Replica value)."""
    log_radii_lr: float = 1e-3
    """Adam learning rate of the log radii (SplaTAM's log_scales)."""
    opacity_lr: float = 0.05
    """Adam learning rate of the opacity logits (SplaTAM)."""
    color_lr: float = 2.5e-3
    """Adam learning rate of the RGB colours (stored as raw values clamped to [0, 1]; SplaTAM)."""
    bundle_adjustment: bool = False
    """Keyframe bundle adjustment: a round also optimises the poses of the keyframes in its window and of
    the current frame, the oldest view of the window held fixed (the gauge; MonoGS); the trajectory keeps
    the adjusted poses."""
    pose_translation_lr: float = 5e-4
    """Adam learning rate of the adjusted poses' translations (metres per step scale)."""
    pose_rotation_lr: float = 2.5e-4
    """Adam learning rate of the adjusted poses' rotations (radians per step scale)."""
    sparse_adam: bool = False
    """Adam steps only the Gaussians with a gradient (gsplat's SelectiveAdam; unseen ones keep their
    state). Off: on CPU a view reaches nearly all of a room-sized map; the row gathers cost more than they
    save."""

    def __post_init__(self) -> None:
        _check_positive(
            self, "iterations", "means_lr", "log_radii_lr", "opacity_lr", "color_lr", "pose_translation_lr",
            "pose_rotation_lr",
        )  # fmt: skip
        _check_choice(self, "frames", ("keyframes", "all"))
        _check_non_negative(
            self, "first_frame_iterations", "final_iterations", "depth_weight", "color_weight"
        )
        _check_unit_interval(self, "ssim_weight")


@dataclass(frozen=True)
class DensifyConfig:
    """Where new Gaussians are added: the first frame entirely, later frames where the map is missing."""

    pixel_stride: int = 1
    """One Gaussian per `pixel_stride`-th pixel in each direction (1: every pixel, as SplaTAM). Measured on
    the synthetic room at 160x120: stride 2 needs radii twice as large to close the gaps, and the wide
    Gaussians blend depths across slanted surfaces (median depth error 5 cm vs 1.5 cm after 30 first-frame
    iterations) while costing MORE per iteration (83 vs 29 ms), since each covers four times the pixels."""
    radius_scale: float = 0.75
    """Initial radius = radius_scale * pixel_stride * depth / focal (SplaTAM: 1.0). Measured on the synthetic
    room (160x120, 30 frames, one-hot): 1.0 gave ATE 0.38 cm, depth L1 2.4 cm, 2.0 s/frame; 0.75 gave
    0.29 cm, 1.9 cm, 1.8 s/frame; 0.6 gave 0.47 cm, 2.1 cm; 0.5 leaves holes between Gaussians at sub-pixel
    offsets, so the tracking mask (silhouette > 0.99) collapses. Over 100 frames: 1.0 gave 0.41 cm, 2.4 cm,
    2.2 s/frame; 0.75 gave 0.51 cm, 2.0 cm, 2.1 s/frame."""
    edge_radius_scale: float = 0.5
    """Factor on the initial radius of Gaussians on the near side of a depth edge (a 3x3 neighbour farther by
    more than `edge_depth_jump` x depth), whose footprint otherwise blends their depth into the far side.
    Measured on the synthetic room (160x120, 30 frames, one-hot, densify silhouette threshold 0.5, mapping
    depth weight 1): depth L1 1.92 cm at 1.0, 1.68 cm at 0.5, 1.75 cm at 0.3 (ATE, PSNR and mIoU unchanged
    within noise). 1.0 turns it off."""
    edge_depth_jump: float = 0.05
    """Relative depth jump that marks a depth edge for `edge_radius_scale`."""
    initial_opacity: float = 0.99
    """Opacity of new Gaussians. The rendered depth is not normalised by the silhouette, so its error is
    about (1 - silhouette) x depth: new surfaces start nearly opaque (SplaTAM starts at 0.5 and spends many
    more iterations raising it) and the tracking mask (silhouette > 0.99) covers them at once."""
    silhouette_threshold: float = 0.97
    """Add Gaussians where the rendered silhouette is below this (SplaTAM: 0.5). Disoccluded background
    next to an object is covered only by the tails of the object's Gaussians (silhouette 0.5-0.9): with
    SplaTAM's 0.5 it is never filled and its rendered depth stays between the object and nothing. Measured
    on the synthetic room (160x120, 30 frames, one-hot, mapping depth weight 1): depth L1 1.65 cm at 0.5,
    1.17 cm at 0.9, 1.07 cm at 0.97, PSNR 29.47 / 29.95 / 30.24 dB, at 30k / 35k / 40k Gaussians."""
    depth_error_factor: float = 50.0
    """... or where the map is behind the GT depth by more than this many times the median depth error."""

    def __post_init__(self) -> None:
        _check_positive(
            self, "pixel_stride", "radius_scale", "depth_error_factor", "edge_radius_scale", "edge_depth_jump"
        )
        _check_unit_interval(self, "silhouette_threshold")
        if not 0.0 < self.initial_opacity < 1.0:
            raise ConfigError(
                f"DensifyConfig.initial_opacity must be in (0, 1), got {self.initial_opacity!r}"
            )


@dataclass(frozen=True)
class PruneConfig:
    """Removal of useless Gaussians at the end of every mapping round."""

    min_opacity: float = 0.005
    """Remove Gaussians whose opacity sigmoid(logit) is below this (SplaTAM: 0.005)."""
    max_radius_fraction: float = 0.1
    """Remove Gaussians whose radius exceeds this fraction of the scene radius (SplaTAM: 0.1), the scene
    radius being the first frame's largest depth divided by 3 (SplaTAM's scene_radius_depth_ratio)."""

    def __post_init__(self) -> None:
        _check_unit_interval(self, "min_opacity")
        _check_positive(self, "max_radius_fraction")


@dataclass(frozen=True)
class KeyframeConfig:
    """Keyframes and their overlap-based selection for mapping (SplaTAM)."""

    every: int = 3
    """A frame becomes a keyframe at the latest `every` frames after the previous one (SplaTAM: every 5th,
    mapping every frame); the first frame always is one. With mapping on keyframes only, 3 keeps the
    synthetic room's map quality at a third of the mapping work (docs/results.md)."""
    new_geometry: float = 0.05
    """... or earlier, when more than this fraction of its valid-depth pixels is missing from the map (the
    pixels densification fills): the camera sees new surfaces, which need a mapping round. 1 turns it off."""
    window: int = 8
    """Frames each mapping round draws from: the current frame, the latest keyframe and the window - 2
    keyframes that overlap the current view most (SplaTAM: 24 at 60 iterations; fewer iterations here)."""
    overlap_samples: int = 1600
    """Valid-depth pixels of the current frame projected into each keyframe to measure overlap (SplaTAM)."""
    selection: Literal["best", "random"] = "random"
    """Which overlapping keyframes fill the window: "random" drawn among all overlapping ones with the
    system's seed (SplaTAM), "best" the most overlapping. Measured on the synthetic room (160x120, 100 frames,
    one-hot, 1 thread): random gave PSNR 28.88 dB, SSIM 0.913, depth L1 1.81 cm, ATE 0.41 cm, leaf mIoU
    93.7 %; best gave 27.88 dB, 0.869, 1.98 cm, 0.46 cm, 91.2 %: the most overlapping keyframes are the
    latest ones, so the views the camera left behind were never revisited and faded (their PSNR fell from
    ~29 to ~26 dB over the run)."""

    def __post_init__(self) -> None:
        _check_positive(self, "every", "overlap_samples")
        _check_unit_interval(self, "new_geometry")
        _check_choice(self, "selection", ("best", "random"))
        if self.window < 2:
            raise ConfigError(
                f"keyframes.window must be >= 2 (current frame and latest keyframe), got {self.window}"
            )


@dataclass(frozen=True)
class SemanticConfig:
    """Semantic embedding per Gaussian and its loss (paper III-B)."""

    codec: Literal["flat", "onehot", "binary", "none"] = "onehot"
    """Semantic code: "flat" (one channel per class), "onehot" (sum of level sizes), "binary" (sum of
    ceil(log2 n_l) bits), "none" (no semantic channels)."""
    weight: float = 0.2
    """w5: weight of L_sem in the mapping loss (Hier-SLAM: 0.2)."""
    init_scale: float = 3.0
    """New Gaussians start at codec.code_vectors(init_scale) of their pixel's class (logits; zeros without
    labels): softmax probability ~0.8-0.95 for the labelled node, still easy to correct."""
    embedding_lr: float = 0.01
    """Adam learning rate of the semantic embeddings (logits, a few units large, so larger than colours)."""
    loss: SemanticLossConfig = field(default_factory=lambda: SemanticLossConfig(inter_max_pixels=4096))
    """omega1/omega2 schedule and the inter-level decoder (see slam.semantics.losses). The decoder runs on
    4096 random labelled pixels per iteration (an unbiased estimate of the full-image term): on all 19200
    pixels of a 160x120 frame it cost ~50 ms per iteration, as much as the rest of a one-hot iteration."""

    decode: Literal["path+decoder", "path"] = "path+decoder"
    """How rendered embeddings become classes in the evaluation and renders: "path" the arg-max of the
    tree-path log-likelihood alone; "path+decoder" adds the inter-level decoder's log-probabilities (one-hot
    and binary codes; flat has no decoder, both are the same there). Blended boundary pixels decode to a
    third class on the path alone (slam.semantics.codec): leaf mIoU 56.6 % vs 92.9 % on the 100-frame
    synthetic room."""

    def __post_init__(self) -> None:
        _check_choice(self, "codec", CODEC_KINDS)
        _check_choice(self, "decode", ("path+decoder", "path"))
        _check_non_negative(self, "weight")
        _check_positive(self, "init_scale", "embedding_lr")


@dataclass(frozen=True)
class MonoConfig:
    """Monocular mode (paper III-C): depth from a scale-free prior instead of the sensor."""

    prior: DepthPriorConfig = field(default_factory=DepthPriorConfig)
    """Where the per-frame prior depth comes from and how image sets are formed (slam.priors)."""
    correction: bool = True
    """Geometric prior correction: fit each frame's prior to the depth rendered at its pose (least-squares
    scale and shift over the visible region), then optimise scale and shift with the map. False uses the
    prior as it comes (for ablations: what the correction buys)."""
    visible_threshold: float = 0.99
    """Pixels whose rendered silhouette exceeds this enter the scale-shift fit (the map sees them)."""
    min_fit_pixels: int = 200
    """Fewer visible pixels than this: the frame keeps the previous frame's scale and shift."""
    regularizer_weight: float = 0.1
    """Weight of L_reg = |lambda - lambda_0| + |tau - tau_0| in the mapping loss (the paper gives none)."""
    scale_shift_lr: float = 1e-3
    """Adam learning rate of every keyframe's scale and shift during mapping."""
    initial_depth: float = 1.0
    """Without a prior ("none"): the depth of the first frame's Gaussians and of new ones where the map has
    nothing to say (MonoGS-style constant initialisation; the map's unit is arbitrary in monocular mode)."""

    def __post_init__(self) -> None:
        _check_unit_interval(self, "visible_threshold")
        _check_positive(self, "min_fit_pixels", "scale_shift_lr", "initial_depth")
        _check_non_negative(self, "regularizer_weight")


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure on keyframes: place recognition, RGB-D verification, pose-graph optimisation
    (slam.loops)."""

    enabled: bool = False
    """Look for loops whenever a keyframe is added (RGB-D only). Off until measured better on the presets."""
    descriptor_width: int = 16
    """Width in pixels of the keyframe descriptor's thumbnails (height from the aspect ratio): 16x12 keeps
    the layout of a view and averages away texture and noise, and costs nothing to compare."""
    min_similarity: float = 0.6
    """Cosine similarity of two descriptors (grey and depth thumbnails, zero-mean) above which a keyframe
    becomes a candidate; low on purpose: the geometric checks and the registration do the rejecting."""
    min_gap: int = 10
    """Candidates are at least this many keyframes older than the current one: closer keyframes are
    already tied to it by the odometry chain and the mapping window."""
    min_frame_gap: int = 30
    """... and at least this many frames older (keyframes can be dense where new geometry appears)."""
    max_distance_m: float = 1.0
    """Largest distance between the two cameras under the current estimates: drift stays well below this
    over a room-sized loop, and a distant look-alike is no loop."""
    max_angle_deg: float = 45.0
    """Largest rotation between the two cameras under the current estimates (views that far apart share
    too little of the scene to register)."""
    max_candidates: int = 2
    """Plausible candidates verified per keyframe, the most similar first (each costs one registration)."""
    icp_levels: int = 3
    """Pyramid levels of the registration (pixel strides 4, 2, 1 for 3): the coarse levels widen the basin
    of convergence at a fraction of the cost."""
    icp_iterations: int = 8
    """Gauss-Newton iterations per pyramid level (each stops early on a negligible step)."""
    icp_distance_m: float = 0.1
    """Correspondences farther apart than this are ignored while registering (projective association)."""
    photometric_weight: float = 0.3
    """Weight of the registration's photometric term in metres per grey level (Open3D's hybrid odometry
    weighs it similarly): it constrains the slides along walls and floors that depth alone leaves free;
    0 registers depth only."""
    inlier_distance_m: float = 0.02
    """A valid pixel of the current keyframe is an inlier when its point-to-plane distance after
    registration is below this (a pixel's footprint at a few metres on the CPU presets' images)."""
    min_inlier_fraction: float = 0.5
    """Accept a loop only if at least this fraction of the current keyframe's valid pixels are inliers:
    views of different places do not overlap in 3-D. Planar walls and floors alone make ~20 % of a
    synthetic room view's pixels inliers for a wrong pose; true loops measured ~90 % (tests/test_loops.py)."""
    max_rmse_m: float = 0.015
    """... and if the inliers' RMS point-to-plane distance is below this. Residuals spread evenly over
    +-inlier_distance_m give 1.15 cm; true loops measured 3-4 mm on clean synthetic depth and 9.6 mm with
    `slam synth --depth-noise 1` (Kinect axial noise) at 64x48."""
    max_correction_m: float = 0.3
    """... and if the registration moved the relative pose of the current estimates by at most this much:
    a larger jump means the initial pose was wrong, and ICP converged to a local minimum or a look-alike."""
    max_correction_deg: float = 10.0
    """... and by at most this rotation."""
    odometry_sigma_m: float = 0.01
    """Standard deviation of the translation of an odometry edge (consecutive keyframes, a few frames of
    tracking apart) in the pose graph."""
    odometry_sigma_deg: float = 0.5
    """Standard deviation of the rotation of an odometry edge."""
    loop_sigma_m: float = 0.02
    """Standard deviation of the translation of a verified loop edge; with `kernel_width` it sets the
    residual beyond which a loop loses its weight (3 x 2 cm: drift up to a few decimetres is corrected)."""
    loop_sigma_deg: float = 1.0
    """Standard deviation of the rotation of a loop edge."""
    robust_kernel: Literal["huber", "cauchy"] = "cauchy"
    """M-estimator of the loop edges (gtsam.noiseModel.Robust). On a 40-edge square with 30 cm drift
    (tests/test_loops.py) "cauchy" corrected the end to 2 mm and ignored a false loop claiming two places
    2 m apart coincide (end error 31 cm with it alone, drift 30 cm); "huber" (bounded but not vanishing
    force) let that loop bend the trajectory to 1.25 m."""
    kernel_width: float = 3.0
    """Width of the robust kernel in standard deviations (whitened residual units); at 1 the Cauchy kernel
    also ignored the correct loop of 30 cm."""
    refine_iterations: int = 20
    """Mapping iterations over random keyframes after a correction, to blend the moved parts of the map;
    0 turns the refinement off."""

    def __post_init__(self) -> None:
        _check_positive(
            self, "descriptor_width", "min_gap", "min_frame_gap", "max_distance_m", "max_angle_deg",
            "max_candidates", "icp_levels", "icp_iterations", "icp_distance_m", "inlier_distance_m",
            "max_rmse_m", "max_correction_m", "max_correction_deg", "odometry_sigma_m",
            "odometry_sigma_deg", "loop_sigma_m", "loop_sigma_deg", "kernel_width",
        )  # fmt: skip
        _check_non_negative(self, "refine_iterations", "photometric_weight")
        _check_unit_interval(self, "min_inlier_fraction")
        _check_choice(self, "robust_kernel", ("huber", "cauchy"))
        if not -1.0 <= self.min_similarity <= 1.0:
            raise ConfigError(f"LoopConfig.min_similarity must be in [-1, 1], got {self.min_similarity!r}")


@dataclass(frozen=True)
class ExposureConfig:
    """Per-frame exposure compensation (slam.exposure): observed colour = exp(g) x map colour + b."""

    enabled: bool = False
    """Estimate (g, b) per frame in tracking (LM only) and refine the keyframes' in mapping; the map keeps
    the first frame's exposure. Off by default: the synthetic and Replica scenes have fixed exposure."""
    prior_weight: float = 0.1
    """Pull of (g, b) towards identity, per pixel (tracking: times the masked pixels; mapping: per view), in
    the units of the colour loss; small, so real exposure changes are followed."""
    log_gain_lr: float = 1e-3
    """Mapping's Adam learning rate of a keyframe's log gain g."""
    bias_lr: float = 1e-3
    """Mapping's Adam learning rate of a keyframe's bias b (colour units, 0-1)."""

    def __post_init__(self) -> None:
        _check_non_negative(self, "prior_weight", "log_gain_lr", "bias_lr")


@dataclass(frozen=True)
class SlamConfig:
    """The whole SLAM loop. Defaults aim at <= 3 s per 160x120 frame on one CPU thread."""

    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    prune: PruneConfig = field(default_factory=PruneConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    semantics: SemanticConfig = field(default_factory=SemanticConfig)
    mode: Literal["rgbd", "mono"] = "rgbd"
    """"rgbd": depth from the sensor; "mono": colour only, depth from `mono.prior` (paper III-C)."""
    mono: MonoConfig = field(default_factory=MonoConfig)
    """Settings of the monocular mode (ignored in rgbd mode)."""
    loops: LoopConfig = field(default_factory=LoopConfig)
    """Loop closure with pose-graph optimisation (RGB-D; off by default)."""
    exposure: ExposureConfig = field(default_factory=ExposureConfig)
    """Per-frame exposure compensation (gain and bias; off by default)."""
    max_gaussians: int | None = None
    """Upper bound on the map size; above it the lowest-opacity Gaussians are removed. None: unbounded."""
    backend: Literal["auto", "torch", "cpu", "gsplat"] = "auto"
    """Renderer backend (slam.render): auto picks gsplat on CUDA, the compiled kernel on CPU, else torch."""
    device: str = "cpu"
    """torch device of the map and the images ("cpu", "cuda", "cuda:1", ...)."""
    seed: int = 0
    """Seed of the system's random generator (keyframe draws, decoder initialisation)."""

    def __post_init__(self) -> None:
        _check_choice(self, "backend", BACKEND_NAMES)
        _check_choice(self, "mode", MODES)
        if not DEVICE_FORM.fullmatch(self.device):
            raise ConfigError(f"device must be cpu, cuda or cuda:N, got {self.device!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be in 0..{MAX_SEED} (2^32 - 1), got {self.seed}")
        if self.max_gaussians is not None and self.max_gaussians < 1:
            raise ConfigError(f"max_gaussians must be >= 1 or null, got {self.max_gaussians}")
        if self.exposure.enabled and self.tracking.method != "lm":
            raise ConfigError("exposure.enabled needs tracking.method: lm (Adam tracking keeps the exposure)")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SlamConfig:
        return from_dict(cls, data)


SPEEDS: dict[str, dict[str, Any]] = {
    "fast": {
        "keyframes": {"every": 5}, "tracking": {"jacobian_stride": 2}, "mapping": {"final_iterations": 100}
    },
    "balanced": {},
    "accurate": {
        "mapping": {"frames": "all", "final_iterations": 1000}, "tracking": {"jacobian_stride": 1}
    },
}  # fmt: skip
"""`slam run --speed`: changes on top of the preset. "fast" maps every 5th frame, subsamples the tracking
Jacobian and refines briefly; "balanced" is the preset; "accurate" maps every frame (SplaTAM's schedule) with
the full Jacobian and a longer refinement. Their measured costs and accuracy: docs/results.md."""


def override(config: Config, changes: dict[str, Any]) -> Config:
    """A copy of `config` with the (nested, partial) `changes` applied, validated like `from_dict`."""
    return from_dict(type(config), _merge(to_dict(config), changes, ""))


def _merge(base: dict[str, Any], changes: dict[str, Any], path: str) -> dict[str, Any]:
    if not isinstance(changes, dict):
        raise ConfigError(
            f"config overrides{' for ' + repr(path) if path else ''} must be a mapping, got {_kind(changes)}"
        )
    merged = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            merged[key] = _merge(base[key], value, _join(path, str(key)))
        else:
            merged[key] = value
    return merged


def save_config(config: Any, path: str | os.PathLike[str]) -> None:
    """Write the full config as YAML (atomically)."""
    atomic_write_text(Path(path), yaml.safe_dump(to_dict(config), sort_keys=False))


def read_yaml(path: str | os.PathLike[str]) -> Any:
    """Parsed YAML config file (None when empty); unreadable or invalid files raise ConfigError."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None


def load_config(path: str | os.PathLike[str], base: SlamConfig | None = None) -> SlamConfig:
    """Read a YAML config; keys it does not set keep the values of `base` (default: the defaults)."""
    path = Path(path)
    data = read_yaml(path)
    try:
        return override(base or SlamConfig(), data if data is not None else {})
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _check_positive(config: Any, *names: str) -> None:
    for name in names:
        if getattr(config, name) <= 0:
            raise ConfigError(f"{_field(config, name)} must be > 0, got {getattr(config, name)!r}")


def _check_non_negative(config: Any, *names: str) -> None:
    for name in names:
        if getattr(config, name) < 0:
            raise ConfigError(f"{_field(config, name)} must be >= 0, got {getattr(config, name)!r}")


def _check_unit_interval(config: Any, *names: str) -> None:
    for name in names:
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ConfigError(f"{_field(config, name)} must be in [0, 1], got {getattr(config, name)!r}")


def _check_choice(config: Any, name: str, choices: tuple[object, ...]) -> None:
    if getattr(config, name) not in choices:
        allowed = ", ".join(map(str, choices))
        raise ConfigError(f"{_field(config, name)} must be one of {allowed}, got {getattr(config, name)!r}")


def _field(config: Any, name: str) -> str:
    return f"{type(config).__name__}.{name}"
