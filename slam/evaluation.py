"""Evaluate a finished map: render it at the estimated pose of the processed frames and score the renders.

    metrics = evaluate(system, sequence, codec, timing={"wall_s": 12.3})   # -> one flat, JSON-ready dict

Protocol (issue 4, DESIGN.md "Metrics"): the FINAL map is rendered at the estimated pose of every processed
frame (or every `every`-th), at the processing resolution (the system's camera). Per frame: PSNR over all
pixels, SSIM, MS-SSIM, depth L1 over valid ground-truth depth (the rendered depth as blended, not divided by
the silhouette, as SplaTAM evaluates it; with exposure compensation the render's colour is put in the
frame's estimated exposure first), and mIoU over the classes present in the frame's ground truth or
prediction (void and label ids the tree does not know are ignored); each metric is the mean over frames.
ATE uses every processed frame: camera centres after Umeyama alignment, SE(3) for RGB-D and Sim(3) for
monocular runs (`ate_scale` is the Sim(3) scale, GT metres per map unit); `ate_splatam_cm` is SplaTAM's
differently defined number (see `slam.metrics.ate`; null for monocular maps, it has no scale). A monocular map
has no metric unit: its depth L1 is computed on the rendered depth times `ate_scale` (null without GT poses
or when a monocular map is evaluated with SE(3)).

Keys (all floats unrounded; null where not applicable: no GT poses -> ATE null, no labels or codec none ->
mIoU null, images smaller than the 11-pixel SSIM window -> SSIM null):
    frames, eval_frames, eval_every, resolution ("WxH"), codec, tree,
    ate_rmse_cm, ate_mean_cm, ate_splatam_cm, ate_alignment, ate_scale,
    rpe_trans_cm, rpe_rot_deg (RMSE of the relative pose error between consecutive processed frames, see
    `slam.metrics.rpe`; monocular translations times `ate_scale`), rpe_worst_frames (dataset indices of the
    frames ending the 5 worst steps, worst first: where to look when the trajectory drifts),
    depth_l1_cm, psnr, psnr_splatam, ssim, ms_ssim, miou (leaf level, percent), miou_levels (root first),
    gaussians, params_mb, semantic_params_mb, decoder_params_mb (MB = 2**20 bytes of float32 parameters),
    plus the `timing` entries (tracking_ms_per_iter, mapping_ms_per_iter, tracking_iters_per_frame,
    mapping_iters_per_frame, s_per_frame, refine_iterations, refine_s, wall_s).
"""

from __future__ import annotations

import logging
import statistics
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from slam.data import Frame
from slam.exposure import to_frame_exposure
from slam.metrics.alignment import AlignmentError
from slam.metrics.ate import ate, ate_splatam
from slam.metrics.image import SSIM_WINDOW, depth_l1_cm, ms_ssim, psnr, ssim
from slam.metrics.rpe import rpe
from slam.metrics.semantic import mean_iou
from slam.render import Camera
from slam.semantics import SemanticCodec
from slam.system import SlamError, SlamSystem

log = logging.getLogger("slam.evaluation")

MODES = ("rgbd", "mono")
BYTES_PER_MB = 2**20
BYTES_PER_PARAMETER = 4  # float32
RPE_WORST_FRAMES = 5  # frames listed in `rpe_worst_frames`
# Void pixels in the per-level maps handed to mean_iou (which ignores id 0): node ids are shifted by one.
_VOID = 0


class FrameSource(Protocol):
    """What evaluation needs of a sequence (`slam.data.Sequence` is one)."""

    def __len__(self) -> int: ...

    def frame(self, i: int) -> Frame: ...

    def gt_poses(self) -> np.ndarray | None: ...  # [N, 4, 4] camera-to-world, None without GT


@dataclass(frozen=True)
class FrameRender:
    """The final map rendered at one pose."""

    color: Tensor  # [3, H, W] in [0, 1]
    depth: Tensor  # [1, H, W] metres, alpha-blended (not divided by the silhouette)
    silhouette: Tensor  # [1, H, W] accumulated opacity
    class_ids: Tensor | None  # [H, W] predicted dataset class id; None without semantics
    levels: Tensor | None  # [L, H, W] predicted global node id per tree level, root level first


@dataclass(frozen=True)
class GroundTruthLabels:
    """A frame's labels in the form the metrics compare: void and unknown ids are `_VOID`."""

    class_ids: Tensor  # [H, W] dataset class ids, unknown ids set to void (0)
    levels: Tensor  # [L, H, W] global node id + 1 per tree level, void 0


def has_semantics(codec: SemanticCodec | None) -> bool:
    return codec is not None and codec.hierarchy is not None and codec.dim > 0


def estimated_world_to_camera(system: SlamSystem, frame_index: int) -> Tensor:  # [4, 4] float64
    """The system's pose estimate of the dataset frame `frame_index`."""
    try:
        position = system.history.frame_indices.index(int(frame_index))
    except ValueError:
        raise SlamError(
            f"frame {frame_index} was not processed (processed: {_describe(system.history.frame_indices)})"
        ) from None
    return system.history.world_to_camera[position]


@torch.no_grad()
def render_at(
    system: SlamSystem,
    world_to_camera: Tensor,  # [4, 4]
    camera: Camera,
    codec: SemanticCodec | None,
    backend: str = "auto",
) -> FrameRender:
    """Render the system's map at any pose; semantics decoded tree-consistently when the codec has them,
    with the inter-level decoder's opinion added when the system has one and `semantics.decode` says so."""
    semantic = has_semantics(codec)
    if semantic and system.map.dim != codec.dim:
        raise SlamError(
            f"codec {codec.kind!r} has {codec.dim} channels but the map's embeddings have {system.map.dim}"
        )
    out = system.map.render(camera, world_to_camera, semantics=semantic, backend=backend)
    class_ids = levels = None
    if semantic:
        loss = system.semantic_loss
        with_decoder = system.config.semantics.decode == "path+decoder" and loss is not None
        scorer = loss.leaf_log_probs if with_decoder and loss.decoder is not None else None
        decoded = codec.decode(out.features, leaf_scorer=scorer)
        class_ids, levels = decoded.class_ids, decoded.nodes
    return FrameRender(out.color, out.depth, out.silhouette, class_ids, levels)


def frame_renders(
    system: SlamSystem,
    frame: Frame,
    camera: Camera,
    codec: SemanticCodec | None,
    backend: str = "auto",
) -> FrameRender:
    """The final map rendered at the estimated pose of `frame` (which the system must have processed)."""
    return render_at(system, estimated_world_to_camera(system, frame.index), camera, codec, backend)


def ground_truth_labels(codec: SemanticCodec, labels: Tensor) -> GroundTruthLabels:  # labels [H, W]
    targets = codec.encode(labels)
    known = targets.flat >= 0
    return GroundTruthLabels(
        class_ids=torch.where(known, labels.long(), torch.full_like(labels.long(), _VOID)),
        levels=targets.nodes + 1,  # IGNORE_INDEX (-1) becomes 0 = void
    )


class _Means:
    """Per-frame values of each metric, averaged at the end (None for a metric no frame produced)."""

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {}

    def add(self, name: str, value: float | None) -> None:
        if value is not None and np.isfinite(value):
            self.values.setdefault(name, []).append(float(value))

    def mean(self, name: str) -> float | None:
        values = self.values.get(name)
        return statistics.fmean(values) if values else None


def evaluate(
    system: SlamSystem,
    sequence: FrameSource,
    codec: SemanticCodec | None,
    *,
    every: int = 1,
    mode: str | None = None,
    backend: str = "auto",
    tree: str | None = None,
    timing: dict[str, float | None] | None = None,
) -> dict[str, object]:
    """The flat metrics dict of a run (see the module docstring for the keys and the protocol).

    `sequence` must be the one the system processed: its frame i is the system's i-th processed frame.
    """
    if every < 1:
        raise ValueError(f"evaluate: every must be >= 1, got {every}")
    mode = system.config.mode if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"evaluate: mode must be one of {', '.join(MODES)}, got {mode!r}")
    processed = system.frames_processed
    if processed == 0:
        raise SlamError("evaluate: the system has processed no frame")
    if len(sequence) < processed:
        raise SlamError(
            f"evaluate: the system processed {processed} frames but the sequence has only {len(sequence)}"
        )
    camera = system.camera
    semantic = has_semantics(codec)
    means = _Means()
    level_count = codec.hierarchy.num_levels if semantic else 0
    trajectory = _trajectory_metrics(system, sequence, mode)
    # A monocular map has no metric unit: only a Sim(3) alignment to the GT trajectory gives its scale.
    metric_map = system.config.mode == "rgbd"
    depth_scale = 1.0 if metric_map else trajectory["ate_scale"] if mode == "mono" else None
    evaluated = 0
    with torch.no_grad():
        for position in range(0, processed, every):
            frame = sequence.frame(position)
            expected = system.history.frame_indices[position]
            if frame.index != expected:
                raise SlamError(
                    f"evaluate: sequence frame {position} is dataset frame {frame.index}, but the system's "
                    f"frame {position} was dataset frame {expected}: not the sequence the system processed"
                )
            rendered = render_at(system, system.history.world_to_camera[position], camera, codec, backend)
            if system.config.exposure.enabled:  # the map's colours as this frame's exposure shows them
                exposure = system.history.exposures[position].to(rendered.color.device)
                rendered = replace(rendered, color=to_frame_exposure(rendered.color, exposure).clamp(0, 1))
            _score_images(means, rendered, frame, depth_scale)
            if semantic and frame.semantics is not None:
                _score_semantics(
                    means, rendered, ground_truth_labels(codec, frame.semantics.to(system.device))
                )
            evaluated += 1
    miou_levels = [means.mean(f"miou_level{level}") for level in range(level_count)]
    metrics: dict[str, object] = {
        "frames": processed,
        "eval_frames": evaluated,
        "eval_every": every,
        "resolution": f"{camera.width}x{camera.height}",
        "codec": codec.kind if codec is not None else "none",
        "tree": tree,
        **trajectory,
        "depth_l1_cm": means.mean("depth_l1_cm"),
        "psnr": means.mean("psnr"),
        "psnr_splatam": means.mean("psnr_splatam"),
        "ssim": means.mean("ssim"),
        "ms_ssim": means.mean("ms_ssim"),
        "miou": means.mean("miou"),
        "miou_levels": miou_levels if any(v is not None for v in miou_levels) else None,
        **memory_metrics(system),
    }
    metrics.update(timing or {})
    return metrics


def _score_images(means: _Means, rendered: FrameRender, frame: Frame, depth_scale: float | None) -> None:
    color = frame.color.to(rendered.color)
    depth = frame.depth.to(rendered.depth)
    means.add("psnr", float(psnr(rendered.color, color)))
    means.add("psnr_splatam", float(psnr(rendered.color, color, splatam_gt_depth=depth)))
    if min(color.shape[-2:]) >= SSIM_WINDOW:
        means.add("ssim", float(ssim(rendered.color, color)))
        means.add("ms_ssim", float(ms_ssim(rendered.color, color)))
    if depth_scale is not None:  # NaN (skipped) without valid depth
        means.add("depth_l1_cm", float(depth_l1_cm(depth_scale * rendered.depth, depth)))


def _score_semantics(means: _Means, rendered: FrameRender, gt: GroundTruthLabels) -> None:
    # Per frame, as Hier-SLAM: a frame whose pixels are all void contributes to no mean (miou NaN).
    means.add("miou", mean_iou(rendered.class_ids, gt.class_ids, ignore_index=_VOID).miou)
    for level in range(gt.levels.shape[0]):
        result = mean_iou(rendered.levels[level] + 1, gt.levels[level], ignore_index=_VOID)
        means.add(f"miou_level{level}", result.miou)


def _trajectory_metrics(system: SlamSystem, sequence: FrameSource, mode: str) -> dict[str, object]:
    alignment = "se3" if mode == "rgbd" else "sim3"
    out: dict[str, object] = {
        "ate_rmse_cm": None, "ate_mean_cm": None, "ate_splatam_cm": None,
        "ate_alignment": alignment, "ate_scale": None,
        "rpe_trans_cm": None, "rpe_rot_deg": None, "rpe_worst_frames": None,
    }  # fmt: skip
    gt_poses = sequence.gt_poses()
    if gt_poses is None:
        return out
    estimate = system.trajectory().poses
    gt = np.asarray(gt_poses, dtype=np.float64)[: len(estimate)]
    try:
        result = ate(estimate[:, :3, 3], gt[:, :3, 3], alignment)
    except AlignmentError as exc:
        log.warning("ATE not computed: %s", exc)
        return out
    out.update(ate_rmse_cm=100.0 * result.rmse_m, ate_mean_cm=100.0 * result.mean_m, ate_scale=result.scale)
    if len(estimate) > 1:
        steps = rpe(estimate, gt, delta=1, scale=result.scale)
        frame_indices = system.history.frame_indices
        out.update(
            rpe_trans_cm=100.0 * steps.trans_rmse_m,
            rpe_rot_deg=steps.rot_rmse_deg,
            rpe_worst_frames=[frame_indices[i + 1] for i in steps.worst_steps(RPE_WORST_FRAMES).tolist()],
        )
    if mode == "mono" or system.config.mode == "mono":
        return out
    try:
        out["ate_splatam_cm"] = 100.0 * ate_splatam(estimate, gt)
    except AlignmentError as exc:
        log.warning("SplaTAM's ATE not computed: %s", exc)
    return out


def memory_metrics(system: SlamSystem) -> dict[str, float | int]:
    """Gaussian count and parameter memory of the final map (the paper's "Param MB"), in MB = 2**20 bytes."""
    total, semantic = system.map.num_params_bytes()
    decoder = 0 if system.semantic_loss is None else system.semantic_loss.decoder_params
    return {
        "gaussians": len(system.map),
        "params_mb": total / BYTES_PER_MB,
        "semantic_params_mb": semantic / BYTES_PER_MB,
        "decoder_params_mb": decoder * BYTES_PER_PARAMETER / BYTES_PER_MB,
    }


def _describe(indices: list[int]) -> str:
    if not indices:
        return "none"
    if len(indices) <= 6:
        return ", ".join(str(i) for i in indices)
    return f"{len(indices)} frames, {indices[0]}..{indices[-1]}"
