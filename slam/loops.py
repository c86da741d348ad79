"""Loop closure for the RGB-D loop: recognise a revisited place, verify it in 3-D, spread the correction.

When a keyframe is added (slam.system), `LoopCloser.add_keyframe` runs three stages:

1. Place recognition (as ORB-SLAM's bag-of-words query, here with a global descriptor in the spirit of
   small-image relocalisers): every keyframe is described by a blurred grey thumbnail and a depth thumbnail,
   each zero-mean and unit-norm, compared by cosine similarity. A candidate is a keyframe at least
   `min_gap` keyframes and `min_frame_gap` frames older, similar enough, and geometrically plausible under
   the current estimates (cameras close enough, rotation small enough, the current view's points visible
   in it: slam.keyframes.overlap_fraction); the `max_candidates` most similar are verified.
2. Verification by dense registration (KinectFusion's projective point-to-plane ICP on the two depth
   images, coarse to fine, float64), started from the relative pose of the current estimates. A loop is
   accepted only with enough inliers, a small inlier RMSE and a bounded correction of the start; every
   decision keeps its reason (`LoopDecision`, written to loops.json by the runner).
3. Pose-graph optimisation over the keyframes (GTSAM, Levenberg-Marquardt): odometry edges between
   consecutive keyframes from their current relative poses, every accepted loop edge under a robust kernel
   (a false loop pulls with a bounded force), and a prior that holds one keyframe. The system holds the
   current keyframe (the map around the camera, and the frames tracked against it meanwhile, stay put; the
   old part of the trajectory is pulled onto it), moves the other keyframes, the frames between them (each
   with the correction of the latest keyframe at or before it) and the Gaussians (each with the correction
   of the frame that created it: GaussianMap.anchors), then refines the map briefly.

Poses: world-to-camera [4, 4] float64 as the system stores them; the graph works on camera-to-world poses
(gtsam.Pose3 from a 4x4 numpy matrix); a relative pose "query in match" is c2w_match^-1 c2w_query, the map
from the current (query) camera's frame into the older (match) camera's frame. A correction is a world
transform C with c2w_new = C c2w_old.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import gtsam
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from slam.config import LoopConfig
from slam.keyframes import Keyframe, overlap_fraction, sample_points
from slam.pose import invert_pose, orthonormalize, point_twist_jacobian, pose_distance, se3_exp
from slam.render import Camera

GREY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma
OVERLAP_SAMPLES = 800  # current-view pixels projected into a candidate for the overlap test
MIN_CORRESPONDENCES = 50  # fewer: the registration of a level is skipped (and the pair rejected)
STEP_TOLERANCE = 1e-9  # a Gauss-Newton step of smaller norm ends the level
PRIOR_SIGMA = 1e-6  # the held keyframe's prior (rad and m)


# ----- place recognition -----------------------------------------------------------------------------------
def keyframe_descriptor(
    color: Tensor,  # [3, H, W] in [0, 1]
    depth: Tensor,  # [1, H, W] metres, 0 = invalid
    width: int,
) -> Tensor:  # [2 * width * height] float64, unit norm
    """Grey and depth thumbnails of `width` pixels across (area averaging blurs them), each zero-mean and
    unit-norm, concatenated and scaled to unit norm. Invalid depth takes the mean valid depth."""
    height = max(1, round(width * color.shape[-2] / color.shape[-1]))
    weights = color.new_tensor(GREY_WEIGHTS)[:, None, None]
    grey = (color * weights).sum(0, keepdim=True).double()
    valid = depth > 0
    fill = depth[valid].double().mean() if bool(valid.any()) else depth.new_zeros((), dtype=torch.float64)
    filled = torch.where(valid, depth.double(), fill)
    parts = [
        _unit(F.interpolate(image[None], size=(height, width), mode="area").flatten())
        for image in (grey, filled)
    ]
    return torch.cat(parts) / math.sqrt(2.0)


def _unit(values: Tensor) -> Tensor:  # [D] -> [D] zero-mean, unit norm (zero when constant)
    centred = values - values.mean()
    norm = torch.linalg.norm(centred)
    return centred / norm if float(norm) > 0.0 else centred


def cosine_similarity(a: Tensor, b: Tensor) -> float:  # [D], [D]
    norm = float(torch.linalg.norm(a) * torch.linalg.norm(b))
    return float(a @ b) / norm if norm > 0.0 else 0.0


@dataclass(frozen=True)
class Candidate:
    """An older keyframe that looks like the current one."""

    keyframe: int  # index into the keyframe list
    similarity: float
    initial: Tensor  # [4, 4] float64 the current keyframe in the candidate's camera, from the estimates
    reason: str | None  # why it is implausible; None: to be verified


def select_candidates(
    descriptors: Tensor,  # [K, D] of every keyframe, the current one last
    positions: list[int],  # [K] trajectory positions of the keyframes
    world_to_camera: Tensor,  # [K, 4, 4] current estimates
    points: Tensor,  # [M, 3] world points sampled from the current keyframe
    camera: Camera,
    config: LoopConfig,
) -> list[Candidate]:
    """Keyframes old enough and similar enough to the current (last) one, the most similar first: the
    `max_candidates` most similar plausible ones (close, small rotation, overlapping view; reason None) and
    the implausible ones more similar than the first of them, at most `max_candidates` (look-alikes worth
    reporting; further ones are dropped unreported, so a long run's record stays small)."""
    current = len(positions) - 1
    c2w = invert_pose(world_to_camera[current])
    similarities = (descriptors[:current] @ descriptors[current]).tolist()
    old_enough = [
        k
        for k in range(current)
        if current - k >= config.min_gap and positions[current] - positions[k] >= config.min_frame_gap
    ]
    similar = [k for k in old_enough if similarities[k] >= config.min_similarity]
    plausible: list[Candidate] = []
    implausible: list[Candidate] = []
    for k in sorted(similar, key=lambda k: (-similarities[k], k)):
        initial = world_to_camera[k] @ c2w
        reason = _implausible(initial, points, world_to_camera[k], camera, config)
        if reason is None:
            plausible.append(Candidate(k, similarities[k], initial, None))
            if len(plausible) == config.max_candidates:
                break
        elif not plausible and len(implausible) < config.max_candidates:
            implausible.append(Candidate(k, similarities[k], initial, reason))
    return implausible + plausible


def _implausible(
    initial: Tensor,  # [4, 4] current in candidate
    points: Tensor,  # [M, 3]
    world_to_camera: Tensor,  # [4, 4] the candidate's
    camera: Camera,
    config: LoopConfig,
) -> str | None:
    distance, angle = pose_distance(torch.eye(4, dtype=torch.float64), initial)
    if distance > config.max_distance_m:
        return f"cameras {distance:.2f} m apart > {config.max_distance_m:g} m"
    if math.degrees(angle) > config.max_angle_deg:
        return f"rotation {math.degrees(angle):.1f} deg > {config.max_angle_deg:g} deg"
    if overlap_fraction(points, world_to_camera, camera) <= 0.0:
        return "no view overlap under the current estimates"
    return None


# ----- verification ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Registration:
    relative: Tensor  # [4, 4] float64 the query camera in the match camera's frame
    inlier_fraction: float  # of the query's valid pixels (finest level)
    rmse_m: float  # RMS point-to-plane distance of the inliers (inf without inliers)
    iterations: int  # Gauss-Newton steps over all levels


def register_depth(
    query_depth: Tensor,  # [1, H, W] metres, 0 = invalid
    match_depth: Tensor,  # [1, H, W]
    camera: Camera,
    initial: Tensor,  # [4, 4] float64 query in match
    config: LoopConfig,
    colors: tuple[Tensor, Tensor] | None = None,  # ([3, H, W] query, [3, H, W] match) in [0, 1]
) -> Registration:
    """Projective point-to-plane ICP (KinectFusion): query pixels back-projected, moved by the estimate,
    projected into the match image and compared with its vertex there along its normal; Gauss-Newton on the
    left twist (slam.pose), coarse to fine over `icp_levels` pixel strides. With `colors`, a photometric
    term (grey of the match image at the projection minus the query pixel's, weighted by
    `config.photometric_weight` metres per grey level) joins it, as in Open3D's hybrid RGB-D odometry: it
    holds the motions a planar scene leaves free. Inliers are counted at the finest level against
    `inlier_distance_m`."""
    relative = initial.double().clone()
    steps = 0
    eye = 1e-9 * torch.eye(6, dtype=torch.float64)
    for level in reversed(range(config.icp_levels)):
        stride = 2**level
        source = _vertices(query_depth, camera, stride)
        target = _vertices(match_depth, camera, stride)
        valid = source[..., 2] > 0
        points = source[valid]
        normals = _normals(target)
        photometric = None if colors is None else _Photometric.at(colors, valid, stride)
        for _ in range(config.icp_iterations):
            moved, residual, jacobian_normal, ok = _associate(
                points, relative, target, normals, camera, stride, config.icp_distance_m
            )
            if int(ok.sum()) < MIN_CORRESPONDENCES:
                break
            n, p, r = jacobian_normal[ok], moved[ok], residual[ok]
            jacobian = torch.einsum("ni,nij->nj", n, point_twist_jacobian(p))  # [M, 6]
            weights = (config.inlier_distance_m / r.abs().clamp(min=1e-12)).clamp(max=1.0)  # Huber IRLS
            hessian = jacobian.T @ (weights[:, None] * jacobian) + eye
            gradient = jacobian.T @ (weights * r)
            if photometric is not None:
                rows, residual_p = photometric.linearised(moved[ok], ok, camera, stride)
                rows, residual_p = config.photometric_weight * rows, config.photometric_weight * residual_p
                weights_p = (config.inlier_distance_m / residual_p.abs().clamp(min=1e-12)).clamp(max=1.0)
                hessian = hessian + rows.T @ (weights_p[:, None] * rows)
                gradient = gradient + rows.T @ (weights_p * residual_p)
            step = -torch.linalg.solve(hessian, gradient)
            relative = se3_exp(step) @ relative
            steps += 1
            if float(torch.linalg.norm(step)) < STEP_TOLERANCE:
                break
    source = _vertices(query_depth, camera, 1)
    points = source[source[..., 2] > 0]
    _, residual, _, ok = _associate(
        points, relative, _vertices(match_depth, camera, 1), _normals(_vertices(match_depth, camera, 1)),
        camera, 1, config.icp_distance_m,
    )  # fmt: skip
    inliers = ok & (residual.abs() < config.inlier_distance_m)
    count = int(inliers.sum())
    rmse = float(torch.sqrt((residual[inliers] ** 2).mean())) if count else math.inf
    return Registration(relative, count / max(len(points), 1), rmse, steps)


@dataclass(frozen=True)
class _Photometric:
    """The grey images of one pyramid level: the query's at its valid pixels, the match's with gradients."""

    query: Tensor  # [N] grey of the query points (the valid pixels, row-major)
    match: Tensor  # [3, h, w] grey, d/du, d/dv of the match image on the level's grid

    @classmethod
    def at(cls, colors: tuple[Tensor, Tensor], valid: Tensor, stride: int) -> _Photometric:
        query, match = (_grey(color, stride) for color in colors)
        du = torch.zeros_like(match)
        dv = torch.zeros_like(match)
        du[:, 1:-1] = 0.5 * (match[:, 2:] - match[:, :-2])
        dv[1:-1] = 0.5 * (match[2:] - match[:-2])
        return cls(query[valid], torch.stack([match, du, dv]))

    def linearised(
        self, moved: Tensor, ok: Tensor, camera: Camera, stride: int  # [M, 3] match-camera points, [N] bool
    ) -> tuple[Tensor, Tensor]:  # rows [M, 6] d residual / d twist, residual [M]
        """grey_match(pi(p)) - grey_query at the associated points, and its Jacobian through the projection
        (level pixels: (f (x / z) + c) / stride)."""
        x, y, z = moved.unbind(1)
        u = (camera.fx * x / z + camera.cx) / stride
        v = (camera.fy * y / z + camera.cy) / stride
        h, w = self.match.shape[-2:]
        grid = torch.stack([2 * u / max(w - 1, 1) - 1, 2 * v / max(h - 1, 1) - 1], dim=-1)  # align_corners
        sampled = F.grid_sample(
            self.match[None], grid[None, None].to(self.match), align_corners=True, padding_mode="border"
        )[0, :, 0]  # [3, M]
        grey, du, dv = sampled.double()
        d_pixel = torch.stack(
            [
                torch.stack([camera.fx / z, torch.zeros_like(z), -camera.fx * x / z**2], dim=1) / stride,
                torch.stack([torch.zeros_like(z), camera.fy / z, -camera.fy * y / z**2], dim=1) / stride,
            ],
            dim=1,
        )  # [M, 2, 3]
        image_gradient = torch.stack([du, dv], dim=1)[:, None, :]  # [M, 1, 2]
        rows = (image_gradient @ d_pixel @ point_twist_jacobian(moved))[:, 0]  # [M, 6]
        return rows, grey - self.query[ok]


def _grey(color: Tensor, stride: int) -> Tensor:  # [3, H, W] -> [h, w] float64, averaged over stride blocks
    grey = color.double().cpu().mean(dim=0, keepdim=True)[None]
    if stride > 1:
        height, width = grey.shape[-2:]
        pad = (0, (-width) % stride, 0, (-height) % stride)
        grey = F.avg_pool2d(F.pad(grey, pad, mode="replicate"), stride)
    return grey[0, 0]


def _vertices(depth: Tensor, camera: Camera, stride: int) -> Tensor:  # [1, H, W] -> [h, w, 3] float64
    """Camera-frame points of every `stride`-th pixel (z = 0 where invalid)."""
    z = depth[0, ::stride, ::stride].double().cpu()
    rows = torch.arange(0, depth.shape[-2], stride, dtype=torch.float64)[:, None]
    cols = torch.arange(0, depth.shape[-1], stride, dtype=torch.float64)[None, :]
    return torch.stack([(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z], dim=-1)


def _normals(vertices: Tensor) -> Tensor:  # [h, w, 3] -> [h, w, 3] unit, towards the camera; 0 = none
    """Normals from central differences of the vertex map, where all four neighbours are valid."""
    normals = torch.zeros_like(vertices)
    dx = vertices[1:-1, 2:] - vertices[1:-1, :-2]
    dy = vertices[2:, 1:-1] - vertices[:-2, 1:-1]
    cross = torch.linalg.cross(dx, dy)
    norm = torch.linalg.norm(cross, dim=-1, keepdim=True)
    z = vertices[..., 2]
    valid = (
        (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0) & (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0) & (z[1:-1, 1:-1] > 0)
    )
    valid &= norm[..., 0] > 0
    unit = cross / norm.clamp(min=1e-12)
    towards = torch.where(((unit * vertices[1:-1, 1:-1]).sum(-1, keepdim=True) > 0), -unit, unit)
    normals[1:-1, 1:-1] = torch.where(valid[..., None], towards, torch.zeros_like(towards))
    return normals


def _associate(
    points: Tensor,  # [N, 3] query-camera points
    relative: Tensor,  # [4, 4] query in match
    target: Tensor,  # [h, w, 3] match vertices
    normals: Tensor,  # [h, w, 3]
    camera: Camera,
    stride: int,
    max_distance: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # moved [N, 3], residual [N], normal [N, 3], ok [N] bool
    """Projective data association: the match pixel each moved point falls on, its point-to-plane residual,
    valid where the pixel has a vertex and a normal within `max_distance` of the point."""
    moved = points @ relative[:3, :3].T + relative[:3, 3]
    z = moved[:, 2]
    front = z > camera.near
    z_safe = torch.where(front, z, torch.ones_like(z))
    u = torch.round((camera.fx * moved[:, 0] / z_safe + camera.cx) / stride)
    v = torch.round((camera.fy * moved[:, 1] / z_safe + camera.cy) / stride)
    h, w = target.shape[:2]
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    index = (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)).long()
    q = target.reshape(-1, 3)[index]
    n = normals.reshape(-1, 3)[index]
    residual = ((moved - q) * n).sum(-1)
    ok = (
        inside & (q[:, 2] > 0) & (n.abs().sum(-1) > 0) & (torch.linalg.norm(moved - q, dim=-1) < max_distance)
    )
    return moved, residual, n, ok


def verify(registration: Registration, initial: Tensor, config: LoopConfig) -> tuple[bool, str]:
    """Accept a registration with enough inliers, a small inlier RMSE and a bounded correction of
    `initial` [4, 4]; the reason says which test decided."""
    r = registration
    fraction = f"{100 * r.inlier_fraction:.0f}% inliers"
    if not bool(torch.isfinite(r.relative).all()):
        return False, "registration diverged"
    if r.inlier_fraction < config.min_inlier_fraction:
        return False, f"{fraction} < {100 * config.min_inlier_fraction:g}%"
    if r.rmse_m > config.max_rmse_m:
        return False, f"inlier RMSE {1000 * r.rmse_m:.1f} mm > {1000 * config.max_rmse_m:g} mm"
    distance, angle = pose_distance(initial, r.relative)
    moved = f"correction {100 * distance:.1f} cm, {math.degrees(angle):.2f} deg"
    if distance > config.max_correction_m:
        return False, f"{moved}: > {100 * config.max_correction_m:g} cm"
    if math.degrees(angle) > config.max_correction_deg:
        return False, f"{moved}: > {config.max_correction_deg:g} deg"
    return True, f"{fraction}, inlier RMSE {1000 * r.rmse_m:.1f} mm, {moved}"


# ----- the pose graph --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopEdge:
    """An accepted loop: keyframe `query` seen from keyframe `match` (indices into the keyframe list)."""

    match: int
    query: int
    relative: Tensor  # [4, 4] float64 query in match, measured by registration


def optimize_pose_graph(
    camera_to_world: Tensor,  # [K, 4, 4] float64 current keyframe estimates
    loops: list[LoopEdge],
    config: LoopConfig,
    fixed: int = 0,
) -> Tensor:  # [K, 4, 4] float64 optimised
    """Levenberg-Marquardt on the keyframe pose graph: odometry edges between consecutive keyframes from
    their current relative poses, the loop edges under the robust kernel, a prior holding keyframe `fixed`
    at its current pose. gtsam's tangent order is (rotation, translation)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    poses = [gtsam.Pose3(c2w.numpy()) for c2w in camera_to_world.double().cpu()]
    for k, pose in enumerate(poses):
        values.insert(k, pose)
    graph.add(gtsam.PriorFactorPose3(fixed, poses[fixed], gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    odometry = _sigmas(config.odometry_sigma_deg, config.odometry_sigma_m)
    for k in range(len(poses) - 1):
        graph.add(gtsam.BetweenFactorPose3(k, k + 1, poses[k].between(poses[k + 1]), odometry))
    for edge in loops:
        measured = gtsam.Pose3(edge.relative.double().cpu().numpy())
        noise = gtsam.noiseModel.Robust.Create(
            _kernel(config, loop_kernel_width(abs(edge.query - edge.match), config)),
            _sigmas(config.loop_sigma_deg, config.loop_sigma_m),
        )
        graph.add(gtsam.BetweenFactorPose3(edge.match, edge.query, measured, noise))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    return torch.from_numpy(np.stack([result.atPose3(k).matrix() for k in range(len(poses))]))


def loop_kernel_width(span: int, config: LoopConfig) -> float:
    """The robust kernel's width for a loop over `span` odometry edges, in loop sigmas: `kernel_width`,
    widened to cover the drift the chain may have gathered (3 sqrt(span) odometry sigmas), so a true loop
    after a long drift keeps its pull while a loop far outside what the chain allows still loses it."""
    chain = 3.0 * math.sqrt(span) * max(
        config.odometry_sigma_m / config.loop_sigma_m, config.odometry_sigma_deg / config.loop_sigma_deg
    )
    return max(config.kernel_width, chain)


def _kernel(config: LoopConfig, width: float) -> gtsam.noiseModel.mEstimator.Base:
    if config.robust_kernel == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(width)
    return gtsam.noiseModel.mEstimator.Cauchy.Create(width)


def _sigmas(degrees: float, metres: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([math.radians(degrees)] * 3 + [metres] * 3))


# ----- applying the correction -----------------------------------------------------------------------------
def frame_corrections(
    keyframe_positions: list[int],  # [K] increasing trajectory positions of the keyframes
    corrections: Tensor,  # [K, 4, 4] world transforms, c2w_new = C c2w_old
    frames: int,
) -> Tensor:  # [frames, 4, 4]
    """The correction of every trajectory position: that of the latest keyframe at or before it."""
    latest = torch.searchsorted(
        torch.tensor(keyframe_positions), torch.arange(frames), right=True
    ) - 1  # fmt: skip
    return corrections[latest.clamp(min=0)]


def move_points(
    points: Tensor,  # [N, 3]
    anchors: Tensor,  # [N] int64 trajectory positions
    corrections: Tensor,  # [P, 4, 4] per position (frame_corrections)
) -> Tensor:  # [N, 3]
    """Each point moved rigidly with the correction of its anchor."""
    transform = corrections.to(points)[anchors.to(points.device)]
    return torch.einsum("nij,nj->ni", transform[:, :3, :3], points) + transform[:, :3, 3]


# ----- the state of a run ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopDecision:
    """One verified or rejected candidate pair (loops.json)."""

    query_frame: int  # dataset frame index of the current keyframe
    match_frame: int  # ... of the older keyframe
    query_position: int  # trajectory positions
    match_position: int
    similarity: float
    relative: Tensor  # [4, 4] query in match: the registration's, or the estimates' when not registered
    accepted: bool
    reason: str
    inlier_fraction: float | None = None  # None: not registered
    rmse_m: float | None = None

    def to_json(self) -> dict:
        return {**asdict(self), "relative": self.relative.tolist()}


class LoopCloser:
    """Loop-closure state of a run: keyframe descriptors, accepted loop edges and every decision."""

    def __init__(self, config: LoopConfig, camera: Camera) -> None:
        self.config = config
        self.camera = camera
        self.descriptors: list[Tensor] = []  # [D] per keyframe
        self.loops: list[LoopEdge] = []
        self.decisions: list[LoopDecision] = []

    def add_keyframe(
        self, keyframes: list[Keyframe], positions: list[int], generator: torch.Generator
    ) -> Tensor | None:  # [K, 4, 4] corrections c2w_new = C c2w_old of the keyframes, or None
        """Describe the keyframes not described yet (the newest: the last of `keyframes`, at trajectory
        `positions`), look for loops to the newest and verify them; with one accepted, optimise the graph
        holding the newest keyframe and return each keyframe's correction (the newest's exactly I)."""
        config = self.config
        newest = keyframes[-1]
        for keyframe in keyframes[len(self.descriptors) :]:
            descriptor = keyframe_descriptor(keyframe.color, keyframe.depth, config.descriptor_width)
            self.descriptors.append(descriptor.cpu())
        if len(keyframes) <= config.min_gap:
            return None
        world_to_camera = torch.stack([kf.world_to_camera.double().cpu() for kf in keyframes])
        points = sample_points(
            newest.depth, invert_pose(world_to_camera[-1]), self.camera, OVERLAP_SAMPLES, generator
        ).cpu()
        candidates = select_candidates(
            torch.stack(self.descriptors), positions, world_to_camera, points, self.camera, config
        )
        query = len(keyframes) - 1
        accepted = False
        for candidate in candidates:
            k = candidate.keyframe
            decision = dict(
                query_frame=newest.frame_index, match_frame=keyframes[k].frame_index,
                query_position=positions[query], match_position=positions[k], similarity=candidate.similarity,
            )  # fmt: skip
            if candidate.reason is not None:
                self.decisions.append(LoopDecision(**decision, relative=candidate.initial, accepted=False,
                                                   reason=candidate.reason))  # fmt: skip
                continue
            colors = (newest.color, keyframes[k].color) if config.photometric_weight > 0 else None
            registration = register_depth(
                newest.depth, keyframes[k].depth, self.camera, candidate.initial, config, colors
            )
            ok, reason = verify(registration, candidate.initial, config)
            self.decisions.append(
                LoopDecision(
                    **decision,
                    relative=registration.relative,
                    accepted=ok,
                    reason=reason,
                    inlier_fraction=registration.inlier_fraction,
                    rmse_m=registration.rmse_m,
                )  # fmt: skip
            )
            if ok:
                self.loops.append(LoopEdge(k, query, registration.relative))
                accepted = True
        if not accepted:
            return None
        camera_to_world = torch.stack([invert_pose(w2c) for w2c in world_to_camera])
        optimised = optimize_pose_graph(camera_to_world, self.loops, config, fixed=query)
        corrections = optimised @ world_to_camera
        corrections = invert_pose(corrections[query]) @ corrections  # the prior holds it to ~1e-6
        corrections[query] = torch.eye(4, dtype=torch.float64)
        # Exact rotations: corrections compose into the poses at every loop, so no rounding may accumulate.
        return torch.stack([orthonormalize(correction) for correction in corrections])

    def state_dict(self) -> dict:
        return {
            "descriptors": [d.clone() for d in self.descriptors],
            "loops": [asdict(edge) for edge in self.loops],
            "decisions": [asdict(decision) for decision in self.decisions],
        }

    def load_state_dict(self, state: dict) -> None:
        self.descriptors = [d.double() for d in state["descriptors"]]
        self.loops = [LoopEdge(**edge) for edge in state["loops"]]
        self.decisions = [LoopDecision(**decision) for decision in state["decisions"]]
