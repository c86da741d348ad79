"""The SLAM loop: track every frame, map the keyframes, checkpoint exactly.

RGB-D (`mode: rgbd`) reads depth from the sensor; monocular (`mode: mono`) takes it from a depth prior
(`SlamSystem(..., depth_prior=open_depth_prior(...))`) aligned to the map as slam.mono describes.

    system = SlamSystem(SlamConfig(), camera, codec)      # codec None: no semantics
    trajectory = system.run(sequence)                      # or: for frame in sequence: system.process(frame)
    torch.save(system.state_dict(), "ckpt.pt")            # ... later, in a fresh process:
    system = SlamSystem(config, camera, codec); system.load_state_dict(torch.load("ckpt.pt"))
    system.run(sequence)                                   # continues after the last processed frame

First frame: its pose is the GT pose when the dataset has one (SplaTAM's convention, so estimates live in the
GT frame), else the identity; the map is initialised from it and optimised `first_frame_iterations` times.
Later frames: constant-velocity prediction, tracking (slam.tracking), Gaussians added where the map is
empty, and on keyframes (at most `keyframes.every` frames apart, earlier when the frame shows new geometry;
with `mapping.frames: all` on every frame) a mapping round (slam.mapping) on the current frame and the
selected keyframes (slam.keyframes).

Loop closure (`loops.enabled`, RGB-D; slam.loops): each new keyframe is checked against the older ones; an
accepted loop corrects the keyframes through the pose graph, which holds the new keyframe, so the frames
between keyframes follow the latest keyframe at or before them, the Gaussians the frame that created them
(GaussianMap.anchors), and the new keyframe, the frames after it and the world points of the odometry
reference keep their poses. A frame tracked meanwhile (slam.pipeline: frame t tracked while frame t-1 is
finished) therefore needs no correction; the one pose it reads that a correction changes, the frame before
the new keyframe, it reads as tracked (`_tracking_poses`), in both modes, so runs stay reproducible.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections.abc import Sequence as SequenceOf
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from slam.config import SlamConfig
from slam.data import Frame, Sequence
from slam.gaussians import GaussianMap, LearningRates
from slam.keyframes import Keyframe, sample_points, select_keyframes
from slam.loops import LoopCloser, frame_corrections, move_points
from slam.mapping import MappingStats, densify, missing_pixels, optimize_map, prune
from slam.metrics.trajectory import Trajectory
from slam.mono import Alignment, align_prior, placeholder_depth, scale_shift_module
from slam.pose import constant_velocity, invert_pose, orthonormalize
from slam.priors import DepthPrior, ScaleShift
from slam.render import Camera, resolve_backend
from slam.semantics import SemanticCodec, SemanticLoss, SemanticTargets
from slam.timing import Stopwatch
from slam.tracking import FrozenMap, OdometryReference, TrackingResult, TrackingTarget, best_start, track
from treegen.errors import TreegenError

log = logging.getLogger("slam.system")

STATE_VERSION = 1
# SplaTAM's scene radius: the first frame's largest depth divided by this (scene_radius_depth_ratio).
SCENE_RADIUS_DEPTH_RATIO = 3.0


class SlamError(TreegenError):
    """A frame or checkpoint the SLAM system cannot use; the message names the frame."""


@dataclass(frozen=True)
class FrameResult:
    index: int  # the dataset's frame index
    camera_to_world: np.ndarray  # [4, 4] float64 estimate
    tracking: TrackingResult | None  # None on the first frame
    mapping: MappingStats | None  # None when this frame had no mapping round
    added: int  # Gaussians added by densification
    pruned: int  # Gaussians removed by pruning and the budget
    gaussians: int  # map size after the frame
    seconds: float  # wall time of the whole frame
    keyframe: bool
    sections: dict[str, float] = field(default_factory=dict)  # `seconds` split as slam.timing.SECTIONS

    @property
    def tracking_ms_per_iter(self) -> float | None:
        if self.tracking is None or self.tracking.iterations == 0:
            return None
        return 1000.0 * self.tracking.seconds / self.tracking.iterations

    @property
    def mapping_ms_per_iter(self) -> float | None:
        if self.mapping is None or self.mapping.iterations == 0:
            return None
        return 1000.0 * self.mapping.seconds / self.mapping.iterations


@dataclass(frozen=True)
class PendingFrame:
    """A tracked frame whose densification and mapping are still to come (`SlamSystem.finish_frame`)."""

    position: int  # its place in the trajectory (0: the first frame)
    view: Keyframe  # at the tracked pose
    tracking: TrackingResult | None  # None on the first frame
    seconds: float  # wall time of tracking
    previous_reference: OdometryReference | None  # restored if the frame fails


@dataclass
class _FrameClocks:
    """The parts of a frame that no stage result times itself."""

    densify_prune: Stopwatch = field(default_factory=Stopwatch)
    keyframe_selection: Stopwatch = field(default_factory=Stopwatch)

    def sections(
        self, tracking: TrackingResult | None, mapping: MappingStats | None, seconds: float
    ) -> dict[str, float]:
        """The frame's `seconds` by slam.timing section ("other": what no section covers)."""
        parts = {
            "densify_prune": self.densify_prune.seconds,
            "keyframe_selection": self.keyframe_selection.seconds,
        }
        if tracking is not None:
            parts["tracking_render"] = tracking.render_seconds
            parts["tracking_solve"] = tracking.seconds - tracking.render_seconds
        if mapping is not None:
            parts["mapping_forward"] = mapping.forward_seconds
            parts["mapping_backward"] = mapping.backward_seconds
            parts["mapping_optimizer"] = mapping.optimizer_seconds
        parts["other"] = max(seconds - sum(parts.values()), 0.0)
        return parts


@dataclass
class _History:
    """What the system remembers of processed frames (all float64 poses on the CPU)."""

    frame_indices: list[int] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    world_to_camera: list[Tensor] = field(default_factory=list)
    exposures: list[Tensor] = field(default_factory=list)  # [2] (log gain, bias) as tracked; 0 with it off


class SlamSystem:
    """RGB-D semantic Gaussian-splatting SLAM for one camera."""

    def __init__(
        self,
        config: SlamConfig,
        camera: Camera,
        codec: SemanticCodec | None = None,
        depth_prior: DepthPrior | None = None,
    ) -> None:
        if codec is not None and codec.kind != config.semantics.codec:
            raise SlamError(
                f"the codec is {codec.kind!r} but config.semantics.codec is {config.semantics.codec!r}"
            )
        self.mono = config.mode == "mono"
        if depth_prior is not None and not self.mono:
            raise SlamError("a depth prior was given but config.mode is 'rgbd' (sensor depth)")
        self.config = config
        self.depth_prior = depth_prior  # monocular; None is enough to evaluate or render a restored map
        # Monocular: the scale and shift of the last aligned prior, kept when a frame cannot be aligned.
        self.last_alignment = (1.0, 0.0)
        self.camera = camera
        self.device = torch.device(config.device)
        self.backend = resolve_backend(config.backend, self.device)
        self.codec = codec if codec is not None and codec.dim > 0 else None
        dim = 0 if self.codec is None else self.codec.dim
        m, s = config.mapping, config.semantics
        rates = LearningRates(m.means_lr, m.log_radii_lr, m.opacity_lr, m.color_lr, s.embedding_lr)
        self.map = GaussianMap(dim, rates, self.device, sparse=config.mapping.sparse_adam)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.semantic_loss: SemanticLoss | None = None
        self.decoder_optimizer: torch.optim.Optimizer | None = None
        if self.codec is not None:
            with torch.random.fork_rng(devices=[]):  # the decoder's initialisation depends on the seed only
                torch.manual_seed(config.seed)
                self.semantic_loss = SemanticLoss(self.codec, s.loss).to(self.device)
            if self.semantic_loss.decoder is not None:
                self.decoder_optimizer = torch.optim.Adam(
                    self.semantic_loss.decoder.parameters(), lr=s.loss.decoder_lr
                )
            self._code_vectors = self.codec.code_vectors(s.init_scale).to(self.device)
        self.keyframes: list[Keyframe] = []
        # RGB-D with tracking.odometry_weight > 0: the last frame, for the frame-to-frame term.
        self.odometry_reference: OdometryReference | None = None
        self.history = _History()
        self.scene_radius = 0.0
        self.reported_unknown_ids: set[int] = set()
        if config.loops.enabled and self.mono:
            raise SlamError("loop closure (loops.enabled) needs sensor depth: config.mode must be 'rgbd'")
        self.loops = LoopCloser(config.loops, camera)
        # Poses as tracked, by trajectory position, that a loop correction changed while the next frame
        # may be tracking from them; read by tracking instead of the corrected history (module docstring).
        self.tracked_poses: dict[int, Tensor] = {}
        self._history_lock = threading.Lock()

    # ----- the loop ----------------------------------------------------------------------------------------
    @property
    def frames_processed(self) -> int:
        return len(self.history.frame_indices)

    def run(self, sequence: Sequence, progress: bool = True) -> Trajectory:
        """Process the frames of `sequence` after those already processed (a restored system resumes)."""
        todo = range(self.frames_processed, len(sequence))
        bar = tqdm(
            todo,
            desc="slam",
            unit="frame",
            disable=not progress,
            initial=self.frames_processed,
            total=len(sequence),
        )
        for i in bar:
            result = self.process(sequence.frame(i))
            if progress:
                bar.set_postfix_str(progress_text(result))
        bar.close()
        return self.trajectory()

    def refine(self, sequence: Sequence, progress: bool = True) -> MappingStats:
        """The final map refinement (`mapping.final_iterations` steps, poses fixed) over the processed frames
        of `sequence` at their estimated poses, read again from the dataset when drawn (RGB-D), or over the
        keyframes (monocular: only they hold aligned depth priors); prunes like a mapping round."""
        if self.frames_processed == 0:
            raise SlamError("nothing to refine: no frame was processed")
        views: SequenceOf[Keyframe] = self.keyframes if self.mono else _ProcessedViews(self, sequence)
        iterations = self.config.mapping.final_iterations
        bar = tqdm(total=iterations, desc="refine", unit="step", disable=not progress)
        stats = optimize_map(
            self.map, views, self.camera, self.config.mapping, iterations, self.generator,
            semantic_loss=self.semantic_loss, semantic_weight=self.config.semantics.weight,
            decoder_optimizer=self.decoder_optimizer, frame_index=self.history.frame_indices[-1],
            backend=self.backend, on_step=bar.update,
        )  # fmt: skip
        bar.close()
        prune(self.map, self.config.prune, self.scene_radius)
        return stats

    def refined_state(self) -> dict:
        """What `refine` changes (map and decoder), to store next to the state after the last frame."""
        decoder = None if self.semantic_loss is None else copy.deepcopy(self.semantic_loss.state_dict())
        return {"map": self.map.state_dict(), "decoder": decoder}

    def load_refined_state(self, state: dict) -> None:
        self.map.load_state_dict(state["map"])
        if self.semantic_loss is not None:
            self.semantic_loss.load_state_dict(copy.deepcopy(state["decoder"]))

    def trajectory(self) -> Trajectory:
        """Estimated camera-to-world poses of every processed frame."""
        poses = [invert_pose(w2c).numpy() for w2c in self.history.world_to_camera]
        return Trajectory(
            np.asarray(self.history.timestamps, dtype=np.float64),
            np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4),
        )

    def process(self, frame: Frame) -> FrameResult:
        """Track and map one frame (`finish_frame(track_frame(frame))`). On a divergence (SlamError,
        MappingDivergedError) the frame is not recorded and the map keeps its last finite parameters; save a
        checkpoint before processing to be able to return to a frame boundary."""
        return self.finish_frame(self.track_frame(frame))

    def track_frame(self, frame: Frame, snapshot: FrozenMap | None = None) -> PendingFrame:
        """The first half of `process`: the frame's pose, tracked against `snapshot` (default: the map as
        it is now), recorded in the trajectory. It reads the map only through the snapshot (RGB-D), so it
        may run while `finish_frame` maps the previous frame (slam.pipeline)."""
        started = time.perf_counter()
        view = self._prepare(frame)
        first = self.frames_processed == 0
        tracking = None
        if first:
            w2c = (
                torch.eye(4, dtype=torch.float64) if frame.pose is None else invert_pose(frame.pose.double())
            )
        else:
            initial = self._predicted_pose()
            if self.mono:
                self._set_monocular_depth(view, initial, final=False)
            tracking = self._track(view, initial, snapshot)
            w2c = tracking.world_to_camera
            view.exposure = tracking.exposure
        view.world_to_camera = w2c
        if self.mono and not first:
            self._set_monocular_depth(view, w2c, final=True)
        previous_reference = self.odometry_reference
        if self.config.tracking.odometry_weight > 0.0 and not self.mono:
            self.odometry_reference = OdometryReference.from_view(
                view.color, view.depth, w2c, self.camera, self.config.tracking.odometry_smoothing
            )
        position = self.frames_processed
        self.history.frame_indices.append(int(frame.index))
        self.history.timestamps.append(float(frame.timestamp))
        self.history.world_to_camera.append(w2c.cpu())
        self.history.exposures.append(self._exposure_of(view).clone())
        return PendingFrame(position, view, tracking, time.perf_counter() - started, previous_reference)

    def finish_frame(self, pending: PendingFrame) -> FrameResult:
        """The second half of `process`: densification, the keyframe decision and the mapping round of a
        tracked frame. On an error the frame leaves the trajectory again (it must be the last one)."""
        started = time.perf_counter()
        try:
            return self._finish(pending, started)
        except Exception:
            if self.frames_processed == pending.position + 1:
                history = self.history
                entries_of = (
                    history.frame_indices, history.timestamps, history.world_to_camera, history.exposures
                )
                for entries in entries_of:
                    del entries[pending.position]
                self.odometry_reference = pending.previous_reference
            raise

    def _finish(self, pending: PendingFrame, started: float) -> FrameResult:
        view, tracking, first = pending.view, pending.tracking, pending.position == 0
        with self._history_lock:
            self.tracked_poses.clear()  # the frame that could read them is tracked
        if first:
            self.scene_radius = float(view.depth.max()) / SCENE_RADIUS_DEPTH_RATIO
        clocks = _FrameClocks()
        with clocks.densify_prune.timed():
            missing = missing_pixels(self.map, view, self.camera, self.config.densify, self.backend)
        with clocks.keyframe_selection.timed():
            is_keyframe = first or self._wants_keyframe(missing, view, pending.position)
        with clocks.densify_prune.timed():
            added = densify(
                self.map, view, self.camera, self.config.densify, self._embedding_image(view), missing
            )
            self.map.anchor_newest(added, pending.position)
            pruned = self.map.enforce_budget(self.config.max_gaussians)
        mapping = None
        if is_keyframe or self.config.mapping.frames == "all":
            more_pruned, mapping = self._map(view, first, clocks)
            pruned += more_pruned
        if is_keyframe:
            self.keyframes.append(view)
        self.history.world_to_camera[pending.position] = view.world_to_camera.cpu()  # bundle adjustment
        if is_keyframe and self.config.loops.enabled:
            self._close_loops(view)
        seconds = pending.seconds + time.perf_counter() - started
        return FrameResult(
            index=view.frame_index, camera_to_world=invert_pose(view.world_to_camera).numpy(),
            tracking=tracking, mapping=mapping, added=added, pruned=pruned, gaussians=len(self.map),
            seconds=seconds, keyframe=is_keyframe, sections=clocks.sections(tracking, mapping, seconds),
        )  # fmt: skip

    @staticmethod
    def _exposure_of(view: Keyframe) -> Tensor:  # [2] float64 on the CPU
        if view.exposure is None:
            return torch.zeros(2, dtype=torch.float64)
        return view.exposure.detach().double().cpu()

    def _tracking_poses(self) -> tuple[Tensor, Tensor | None]:  # world-to-camera [4, 4] each
        """The last two poses as tracking reads them: the history, except a pose a loop correction changed
        since (`tracked_poses`); None when only one frame was processed."""
        with self._history_lock:
            poses = self.history.world_to_camera
            last = len(poses) - 1
            previous = self.tracked_poses.get(last, poses[last])
            before = self.tracked_poses.get(last - 1, poses[last - 1]) if last >= 1 else None
        return previous, before

    def _predicted_pose(self) -> Tensor:  # [4, 4] world-to-camera of the constant-velocity model
        previous, before = self._tracking_poses()
        return invert_pose(
            constant_velocity(invert_pose(previous), None if before is None else invert_pose(before))
        )

    def _track(self, view: Keyframe, initial: Tensor, snapshot: FrozenMap | None) -> TrackingResult:
        target = TrackingTarget(view.color, view.depth)
        config = self.config.tracking
        if not view.depth_supervised:
            config = replace(config, depth_weight=0.0)
        started = time.perf_counter()
        frozen = FrozenMap.from_params(self.map.params) if snapshot is None else snapshot
        rendering = frozen.clock.seconds
        start = initial
        if config.zero_velocity_fallback:
            candidates = [initial, self._tracking_poses()[0]]
            start = best_start(frozen, target, self.camera, candidates, config, self.backend)
        exposure = None
        if self.config.exposure.enabled and view.depth_supervised:  # started from the previous frame's
            exposure = self.history.exposures[-1]
        try:
            result = track(
                frozen, target, self.camera, start, config, self.backend, self.odometry_reference,
                exposure=exposure, exposure_prior=self.config.exposure.prior_weight,
            )  # fmt: skip
        except FloatingPointError as exc:
            raise SlamError(f"tracking diverged at frame {view.frame_index}: {exc}") from None
        # The start-pose choice counts as tracking: its renders and the rest.
        rendering = frozen.clock.seconds - rendering
        result = replace(result, seconds=time.perf_counter() - started, render_seconds=rendering)
        if result.mask_pixels == 0:
            log.warning(
                "frame %d: the map covers none of the frame's valid-depth pixels; "
                "keeping the constant-velocity pose",
                view.frame_index,
            )
        return result

    def _wants_keyframe(self, missing: Tensor, view: Keyframe, position: int) -> bool:
        """`keyframes.every` frames since the last keyframe, or new geometry in view (KeyframeConfig);
        `position` is the view's place in the trajectory."""
        indices = self.history.frame_indices
        last = len(indices) - 1 - indices[::-1].index(self.keyframes[-1].frame_index)
        if position - last >= self.config.keyframes.every:
            return True
        valid = int((view.depth[0] > 0).sum())
        return valid > 0 and int(missing.sum()) > self.config.keyframes.new_geometry * valid

    def _map(self, view: Keyframe, first: bool, clocks: _FrameClocks) -> tuple[int, MappingStats]:
        """A mapping round on the view and its keyframe window; (Gaussians pruned, stats)."""
        config = self.config
        views = [view]
        with clocks.keyframe_selection.timed():
            if not first:
                views += [self.keyframes[i] for i in self._keyframe_window(view)]
        iterations = config.mapping.first_frame_iterations if first else config.mapping.iterations
        adjusted = self._adjusted_views(views) if config.mapping.bundle_adjustment else []
        stats = optimize_map(
            self.map, views, self.camera, config.mapping, iterations, self.generator,
            semantic_loss=self.semantic_loss, semantic_weight=config.semantics.weight,
            decoder_optimizer=self.decoder_optimizer, frame_index=view.frame_index, backend=self.backend,
            prior=config.mono if self.mono else None, adjust_poses=adjusted,
            exposure=config.exposure if config.exposure.enabled else None,
        )  # fmt: skip
        for position in adjusted:  # the trajectory follows the adjusted keyframes
            adjusted_view = views[position]
            if adjusted_view is not view:
                at = self.history.frame_indices.index(adjusted_view.frame_index)
                self.history.world_to_camera[at] = adjusted_view.world_to_camera.cpu()
        with clocks.densify_prune.timed():
            return prune(self.map, config.prune, self.scene_radius), stats

    def _close_loops(self, view: Keyframe) -> None:
        """Loops to the newest keyframe `view`: on an accepted one, correct the keyframes, the trajectory and
        the map (module docstring), then refine the map over the keyframes for `loops.refine_iterations`."""
        at = {index: position for position, index in enumerate(self.history.frame_indices)}
        positions = [at[kf.frame_index] for kf in self.keyframes]
        corrections = self.loops.add_keyframe(self.keyframes, positions, self.generator)
        if corrections is None:
            return
        for keyframe, correction in zip(self.keyframes[:-1], corrections[:-1], strict=True):  # newest: I
            keyframe.world_to_camera = orthonormalize(
                keyframe.world_to_camera @ invert_pose(correction).to(keyframe.world_to_camera)
            )
        newest = positions[-1]
        per_frame = frame_corrections(positions, corrections, newest + 1)
        with self._history_lock:
            poses = self.history.world_to_camera
            if newest >= 1:
                self.tracked_poses[newest - 1] = poses[newest - 1]
            for position in range(newest):
                poses[position] = orthonormalize(poses[position] @ invert_pose(per_frame[position]))
        self.map.move_means(move_points(self.map.means.detach(), self.map.anchors, per_frame))
        config = self.config
        if config.loops.refine_iterations > 0:
            optimize_map(
                self.map, self.keyframes, self.camera, config.mapping, config.loops.refine_iterations,
                self.generator, semantic_loss=self.semantic_loss, semantic_weight=config.semantics.weight,
                decoder_optimizer=self.decoder_optimizer, frame_index=view.frame_index, backend=self.backend,
            )  # fmt: skip

    @staticmethod
    def _adjusted_views(views: list[Keyframe]) -> list[int]:
        """Positions in `views` whose poses a bundle-adjusting round optimises: all but the oldest frame
        (which holds the gauge); none when the window has a single view."""
        oldest = min(range(len(views)), key=lambda position: views[position].frame_index)
        return [position for position in range(len(views)) if position != oldest]

    def _keyframe_window(self, view: Keyframe) -> list[int]:
        """Indices of the keyframes the round on `view` optimises besides it (slam.keyframes)."""
        config = self.config.keyframes
        points = sample_points(
            view.depth, invert_pose(view.world_to_camera), self.camera, config.overlap_samples, self.generator
        )
        return select_keyframes(
            self.keyframes, points, self.camera, config.window, config.selection, self.generator
        )

    # ----- inputs ------------------------------------------------------------------------------------------
    def _prepare(self, frame: Frame) -> Keyframe:
        expected = (self.camera.height, self.camera.width)
        images = [("color", frame.color, 3)]
        if not self.mono:  # monocular frames may carry no depth, or GT depth for metrics only
            images.append(("depth", frame.depth, 1))
        for name, tensor, channels in images:
            if tuple(tensor.shape) != (channels, *expected):
                raise SlamError(
                    f"frame {frame.index}: {name} has shape {list(tensor.shape)}, expected "
                    f"[{channels}, {expected[0]}, {expected[1]}] (the camera's size)"
                )
        if frame.semantics is not None and tuple(frame.semantics.shape) != expected:
            raise SlamError(
                f"frame {frame.index}: labels have shape {list(frame.semantics.shape)}, "
                f"expected {list(expected)}"
            )
        color = frame.color.to(self.device, torch.float32)
        if not bool(torch.isfinite(color).all()):
            raise SlamError(f"frame {frame.index}: colour contains NaN or infinite values")
        view = Keyframe(
            int(frame.index), color, torch.zeros(1, *expected, device=self.device), self._targets(frame),
            torch.eye(4, dtype=torch.float64),
        )  # fmt: skip
        if not self.mono:
            view.depth = frame.depth.to(self.device, torch.float32)
            if not bool((view.depth > 0).any()):
                raise SlamError(
                    f"frame {frame.index}: the depth image has no valid pixel (colour-only data needs "
                    "--mode mono)"
                )
            if not bool(torch.isfinite(view.depth).all()):
                raise SlamError(f"frame {frame.index}: depth contains NaN or infinite values")
        else:
            self._attach_prior(view, frame)
        return view

    def _attach_prior(self, view: Keyframe, frame: Frame) -> None:
        """Monocular: the frame's raw prior; the first frame's depth is the prior itself (it fixes the
        map's scale) or, without a prior, the constant initial depth."""
        if self.depth_prior is None:
            raise SlamError(
                f"frame {frame.index}: monocular mode needs a depth prior to process frames "
                "(slam.priors.open_depth_prior; source 'none' for no prior)"
            )
        shape = (self.camera.height, self.camera.width)
        prior = self.depth_prior.depth(self.frames_processed, frame)
        if prior is None:
            view.depth_supervised = False
            view.depth = placeholder_depth(None, None, shape, self.config.mono.initial_depth, self.device)
            return
        view.prior = prior.to(self.device, torch.float32)
        view.depth = view.prior
        if self.config.mono.correction and self.frames_processed == 0:
            view.scale_shift = scale_shift_module(Alignment(1.0, 0.0, fitted=True), self.device)

    def _set_monocular_depth(self, view: Keyframe, world_to_camera: Tensor, *, final: bool) -> None:
        """Monocular target depth at a pose: the prior aligned to the map there (with `correction`) or the
        map's placeholder depth (no prior); `final` (the tracked pose) also starts the frame's ScaleShift."""
        mono = self.config.mono
        if view.prior is not None and not mono.correction:
            return  # the raw prior, as set by _attach_prior
        with torch.no_grad():
            image, silhouette = FrozenMap.from_params(self.map.params).render(
                world_to_camera, self.camera, self.backend
            )
        rendered = image[3:4]
        if view.prior is None:
            shape = (self.camera.height, self.camera.width)
            view.depth = placeholder_depth(rendered, silhouette, shape, mono.initial_depth, self.device)
            return
        alignment = align_prior(view.prior, rendered, silhouette, mono, self.last_alignment)
        module = scale_shift_module(alignment, self.device)
        with torch.no_grad():
            view.depth = module(view.prior)
        if final:
            if not alignment.fitted:
                log.warning(
                    "frame %d: the prior cannot be aligned (%s); keeping the previous scale %.4g and "
                    "shift %.4g",
                    view.frame_index, alignment.reason, alignment.scale, alignment.shift,
                )  # fmt: skip
            self.last_alignment = (alignment.scale, alignment.shift)
            view.scale_shift = module

    def _targets(self, frame: Frame) -> SemanticTargets | None:
        if self.codec is None or frame.semantics is None:
            return None
        labels = frame.semantics.to(self.device)
        unknown = self.codec.unknown_ids(labels) - self.reported_unknown_ids
        if unknown:
            self.reported_unknown_ids |= unknown
            log.warning(
                "frame %d: label ids %s are not classes of the tree; those pixels carry no semantic loss",
                frame.index,
                sorted(unknown),
            )
        return self.codec.encode(labels)

    def _embedding_image(self, view: Keyframe) -> Tensor:  # [dim, H, W]
        dim = self.map.dim
        height, width = view.depth.shape[-2:]
        if view.targets is None:
            return torch.zeros(dim, height, width, device=self.device)
        index = view.targets.flat
        vectors = self._code_vectors[index.clamp(min=0)] * (index >= 0)[..., None]
        return vectors.permute(2, 0, 1)

    # ----- checkpoints -------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue exactly: map + optimiser, decoder, poses, keyframes, the system's
        generator (the only random source of a run: torch's global generator is never used)."""
        return {
            "version": STATE_VERSION,
            "config": self.config.to_dict(),
            "camera": asdict(self.camera),
            "codec": None if self.codec is None else {"kind": self.codec.kind, "dim": self.codec.dim},
            "map": self.map.state_dict(),
            "decoder": None if self.semantic_loss is None else copy.deepcopy(self.semantic_loss.state_dict()),
            "decoder_optimizer": (
                None if self.decoder_optimizer is None else copy.deepcopy(self.decoder_optimizer.state_dict())
            ),
            "history": asdict(self.history),
            "keyframes": [_keyframe_state(kf) for kf in self.keyframes],
            "scene_radius": self.scene_radius,
            "generator": self.generator.get_state(),
            "reported_unknown_ids": sorted(self.reported_unknown_ids),
            "last_alignment": list(self.last_alignment),
            "odometry_reference": None if self.odometry_reference is None else {
                k: v.cpu() for k, v in asdict(self.odometry_reference).items()
            },
            "loops": {**self.loops.state_dict(), "tracked_poses": dict(self.tracked_poses)},
        }  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION:
            raise SlamError(f"checkpoint version {state.get('version')!r} is not {STATE_VERSION}")
        if state["camera"] != asdict(self.camera):
            raise SlamError(
                f"checkpoint camera {state['camera']} differs from this run's {asdict(self.camera)}"
            )
        codec = None if self.codec is None else {"kind": self.codec.kind, "dim": self.codec.dim}
        if state["codec"] != codec:
            raise SlamError(f"checkpoint codec {state['codec']} differs from this run's {codec}")
        self.map.load_state_dict(state["map"])
        if self.semantic_loss is not None:
            self.semantic_loss.load_state_dict(copy.deepcopy(state["decoder"]))
        if self.decoder_optimizer is not None:
            self.decoder_optimizer.load_state_dict(copy.deepcopy(state["decoder_optimizer"]))
        history = state["history"]
        self.history = _History(
            list(history["frame_indices"]),
            list(history["timestamps"]),
            [p.double().clone() for p in history["world_to_camera"]],
            [e.double().clone() for e in history.get("exposures", ())]
            or [torch.zeros(2, dtype=torch.float64) for _ in history["frame_indices"]],
        )
        self.keyframes = [_keyframe_from_state(kf, self.device) for kf in state["keyframes"]]
        self.scene_radius = float(state["scene_radius"])
        self.generator.set_state(state["generator"])
        self.reported_unknown_ids = set(state["reported_unknown_ids"])
        self.last_alignment = tuple(float(v) for v in state.get("last_alignment", (1.0, 0.0)))
        reference = state.get("odometry_reference")
        self.odometry_reference = None if reference is None else OdometryReference(
            **{k: v.to(self.device) for k, v in reference.items()}
        )  # fmt: skip
        loops = state.get("loops")  # absent before loop closure: an empty graph
        self.loops = LoopCloser(self.config.loops, self.camera)
        self.tracked_poses = {}
        if loops is not None:
            self.loops.load_state_dict(loops)
            self.tracked_poses = {int(k): v.double().clone() for k, v in loops["tracked_poses"].items()}


class _ProcessedViews(SequenceOf[Keyframe]):
    """The processed frames of a sequence as mapping views at their estimated poses, each read from the
    dataset when indexed (holding every frame would cost ~1 MB per 320x240 frame)."""

    def __init__(self, system: SlamSystem, sequence: Sequence) -> None:
        self.system = system
        self.sequence = sequence

    def __len__(self) -> int:
        return self.system.frames_processed

    def __getitem__(self, position: int) -> Keyframe:  # type: ignore[override]
        frame = self.sequence.frame(position)
        expected = self.system.history.frame_indices[position]
        if int(frame.index) != expected:
            raise SlamError(
                f"position {position} of the sequence is frame {frame.index}, but the run "
                f"processed frame {expected} there"
            )
        view = self.system._prepare(frame)
        view.world_to_camera = self.system.history.world_to_camera[position]
        if position > 0 and self.system.config.exposure.enabled:
            view.exposure = self.system.history.exposures[position]
        return view


def _keyframe_state(kf: Keyframe) -> dict:
    return {
        "frame_index": kf.frame_index, "color": kf.color.cpu(), "depth": kf.depth.cpu(),
        "targets": None if kf.targets is None else asdict(kf.targets), "world_to_camera": kf.world_to_camera,
        "prior": None if kf.prior is None else kf.prior.cpu(),
        "scale_shift": None if kf.scale_shift is None else {
            k: v.detach().cpu().clone() for k, v in kf.scale_shift.state_dict().items()
        },
        "depth_supervised": kf.depth_supervised,
        "exposure": kf.exposure,
    }  # fmt: skip


def _keyframe_from_state(state: dict, device: torch.device) -> Keyframe:
    targets = state["targets"]
    keyframe = Keyframe(
        frame_index=int(state["frame_index"]),
        color=state["color"].to(device),
        depth=state["depth"].to(device),
        targets=None if targets is None else SemanticTargets(**{k: v.to(device) for k, v in targets.items()}),
        world_to_camera=state["world_to_camera"].double(),
        prior=None if state.get("prior") is None else state["prior"].to(device),
        depth_supervised=bool(state.get("depth_supervised", True)),
        exposure=state.get("exposure"),
    )
    if state.get("scale_shift") is not None:
        keyframe.scale_shift = ScaleShift(1.0, 0.0).to(device)
        keyframe.scale_shift.load_state_dict(state["scale_shift"])
    return keyframe


def progress_text(result: FrameResult) -> str:
    parts = [f"frame {result.index}", f"{result.seconds:.2f} s/frame", f"{result.gaussians} G"]
    if result.tracking is not None:
        parts.append(f"track {result.tracking.loss:.3g}")
    if result.mapping is not None:
        parts += [f"{key} {value:.3g}" for key, value in result.mapping.losses.items() if key != "total"]
    return ", ".join(parts)
