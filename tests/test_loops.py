"""Loop closure (slam.loops): registration, candidate checks, the pose graph, anchored map corrections, and
the SLAM loop with loops enabled."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from slam.config import ConfigError, LoopConfig, SlamConfig, override
from slam.gaussians import GaussianMap, LearningRates
from slam.keyframes import sample_points
from slam.loops import (
    LoopCloser,
    LoopEdge,
    Registration,
    cosine_similarity,
    frame_corrections,
    keyframe_descriptor,
    loop_kernel_width,
    move_points,
    optimize_pose_graph,
    register_depth,
    select_candidates,
    verify,
)
from slam.pose import invert_pose, pose_distance, se3_exp
from slam.synth.room import build_room, camera_path, loop_path, render_view, synth_camera
from slam.synth.sensor import add_depth_noise

EYE = torch.eye(4, dtype=torch.float64)


@pytest.fixture(scope="module")
def room():
    return build_room(0)


@pytest.fixture(scope="module")
def path() -> np.ndarray:
    return camera_path(200)


def view(room, c2w: np.ndarray, camera) -> tuple[torch.Tensor, torch.Tensor]:  # [3, H, W], [1, H, W]
    color, depth, _ = render_view(room, c2w, camera)
    return torch.from_numpy(color).permute(2, 0, 1).float(), torch.from_numpy(depth).float()[None]


def twist(*values: float) -> torch.Tensor:
    return se3_exp(torch.tensor(values, dtype=torch.float64))


# ----- verification ----------------------------------------------------------------------------------------
def test_registration_recovers_a_known_relative_pose(room, path) -> None:
    camera = synth_camera(160, 120)
    match = path[0]
    query = match @ twist(0.05, -0.03, 0.02, 0.02, -0.03, 0.04).numpy()  # 6 cm, 3 degrees
    _, match_depth = view(room, match, camera)
    _, query_depth = view(room, query, camera)
    truth = torch.from_numpy(np.linalg.inv(match) @ query)
    registration = register_depth(query_depth, match_depth, camera, EYE, LoopConfig())
    metres, radians = pose_distance(truth, registration.relative)
    assert metres < 1e-3 and math.degrees(radians) < 0.1  # measured 0.17 mm, 0.011 deg
    assert registration.inlier_fraction > 0.9 and registration.rmse_m < 3e-3  # 93 %, 2.0 mm
    accepted, reason = verify(registration, EYE, LoopConfig())
    assert accepted, reason
    assert "inliers" in reason and "correction 6.2 cm" in reason


def test_registration_rejects_views_that_do_not_overlap(room, path) -> None:
    camera = synth_camera(80, 60)
    _, match_depth = view(room, path[0], camera)
    _, query_depth = view(room, path[140], camera)  # the other side of the room, looking back
    registration = register_depth(query_depth, match_depth, camera, EYE, LoopConfig())
    accepted, reason = verify(registration, EYE, LoopConfig())
    assert not accepted and reason.endswith("inliers < 50%")
    assert registration.inlier_fraction < 0.1  # measured 3 %


@pytest.mark.parametrize(
    ("wrong", "expected"),
    [
        ((0.4, 0.0, 0.0, 0.0, 0.0, 0.0), "inliers < 50%"),  # slid 40 cm along the wall it faces
        ((0.0, 0.0, 0.0, 0.0, 0.35, 0.0), "inliers < 50%"),  # turned 20 degrees
    ],
)
def test_a_false_candidate_is_rejected(room, path, wrong, expected) -> None:
    """The same place under a wrong relative pose: walls and floor are repeated planar structure, so
    ICP slides to a partial fit (11-22 % inliers) that verification rejects."""
    camera = synth_camera(80, 60)
    _, depth = view(room, path[0], camera)
    initial = twist(*wrong)
    registration = register_depth(depth, depth, camera, initial, LoopConfig())
    accepted, reason = verify(registration, initial, LoopConfig())
    assert not accepted and reason.endswith(expected)


def test_verification_bounds_the_correction() -> None:
    good = Registration(twist(0.5, 0.0, 0.0, 0.0, 0.0, 0.0), 0.9, 0.002, 10)
    accepted, reason = verify(good, EYE, LoopConfig())
    assert not accepted and reason == "correction 50.0 cm, 0.00 deg: > 30 cm"
    rough = replace(good, relative=EYE, rmse_m=0.02)
    assert verify(rough, EYE, LoopConfig()) == (False, "inlier RMSE 20.0 mm > 15 mm")


# ----- place recognition -----------------------------------------------------------------------------------
def test_descriptor_prefers_the_same_place(room, path) -> None:
    camera = synth_camera(80, 60)
    here = keyframe_descriptor(*view(room, path[0], camera), 16)
    near = keyframe_descriptor(*view(room, path[0] @ twist(0.05, 0, 0, 0, 0.03, 0).numpy(), camera), 16)
    far = keyframe_descriptor(*view(room, path[140], camera), 16)
    assert here.shape == (2 * 16 * 12,) and abs(float(torch.linalg.norm(here)) - 1.0) < 1e-12
    assert cosine_similarity(here, near) > 0.8 > 0.5 > cosine_similarity(here, far)  # 0.87, 0.25


def test_candidates_are_old_similar_and_plausible(room, path) -> None:
    camera = synth_camera(80, 60)
    config = LoopConfig(min_gap=2, min_frame_gap=2, max_candidates=1)
    query = path[0]
    # 0: 4 cm away (plausible), 1: the very same view but believed 2 m away (a look-alike), 2: the other
    # side of the room (not similar), 3: too recent, 4: the query
    c2w = [query @ twist(0.04, 0, 0, 0, 0, 0).numpy(), query, path[140], query, query]
    positions = [0, 10, 20, 30, 40]
    views = [view(room, pose, camera) for pose in c2w]
    descriptors = torch.stack([keyframe_descriptor(color, depth, 16) for color, depth in views])
    estimates = [torch.from_numpy(pose) for pose in c2w]
    estimates[1] = estimates[1] @ twist(2.0, 0, 0, 0, 0, 0)
    world_to_camera = torch.stack([invert_pose(pose) for pose in estimates])
    points = sample_points(views[-1][1], estimates[-1], camera, 400, torch.Generator().manual_seed(0))
    candidates = select_candidates(descriptors, positions, world_to_camera, points, camera, config)
    assert [c.keyframe for c in candidates] == [1, 0]  # the more similar look-alike is reported first
    assert candidates[0].reason == "cameras 2.00 m apart > 1 m" and candidates[0].similarity > 0.999
    assert candidates[1].reason is None and candidates[1].similarity > config.min_similarity
    assert torch.allclose(candidates[1].initial, invert_pose(twist(0.04, 0, 0, 0, 0, 0)))


# ----- the pose graph --------------------------------------------------------------------------------------
def square(per_side: int = 10, side: float = 2.0) -> torch.Tensor:  # [4 per_side + 1, 4, 4] c2w
    """A camera walking a square and turning 90 degrees at each corner, back at the start."""
    corners = np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side], [0.0, 0.0]])
    poses = []
    for k in range(4 * per_side + 1):
        leg, step = min(k // per_side, 3), k - min(k // per_side, 3) * per_side
        xy = corners[leg] + (corners[leg + 1] - corners[leg]) * step / per_side
        yaw = math.pi / 2 * leg
        pose = np.eye(4)
        pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        pose[:2, 3] = xy
        poses.append(pose)
    return torch.from_numpy(np.stack(poses))


def drifted(truth: torch.Tensor) -> torch.Tensor:  # odometry with a bias of 4 mm and 0.3 degrees per step
    bias = twist(0.004, 0.002, 0.0, 0.0, 0.0, math.radians(0.3))
    poses = [truth[0]]
    for k in range(1, len(truth)):
        poses.append(poses[-1] @ invert_pose(truth[k - 1]) @ truth[k] @ bias)
    return torch.stack(poses)


def end_error(poses: torch.Tensor, truth: torch.Tensor) -> float:
    return float(torch.linalg.norm(poses[-1, :3, 3] - truth[-1, :3, 3]))


def test_one_correct_loop_removes_most_of_the_drift() -> None:
    truth = square()
    estimate = drifted(truth)
    last = len(truth) - 1
    loop = LoopEdge(0, last, invert_pose(truth[0]) @ truth[last])
    corrected = optimize_pose_graph(estimate, [loop], LoopConfig())
    before, after = end_error(estimate, truth), end_error(corrected, truth)
    assert before > 0.25 and after <= before / 3  # measured 29.6 cm -> 0.2 cm
    assert torch.allclose(corrected[0], estimate[0], atol=1e-6)  # the prior holds the first keyframe
    worst = float(torch.linalg.norm(corrected[:, :3, 3] - truth[:, :3, 3], dim=1).max())
    assert worst < 0.1  # 7.2 cm, halfway round


def test_the_robust_kernel_keeps_a_false_loop_from_bending_the_trajectory() -> None:
    """A look-alike forced into the graph: keyframes 5 and 25 (2 m apart) said to be the same place."""
    truth = square()
    estimate = drifted(truth)
    last = len(truth) - 1
    loop = LoopEdge(0, last, invert_pose(truth[0]) @ truth[last])
    false = LoopEdge(5, 25, EYE)
    config = LoopConfig()
    both = optimize_pose_graph(estimate, [loop, false], config)
    assert end_error(both, truth) < 0.01  # measured 0.3 cm
    alone = optimize_pose_graph(estimate, [false], config)
    # The kernel is widened to the drift 20 edges may gather (loop_kernel_width): 37.6 cm vs 29.6 cm
    assert end_error(alone, truth) < end_error(estimate, truth) + 0.1
    squared = optimize_pose_graph(estimate, [false], replace(config, robust_kernel="huber"))
    assert end_error(squared, truth) > 1.0  # Huber: 1.25 m


def test_the_kernel_widens_with_the_drift_a_loop_spans() -> None:
    config = LoopConfig()
    assert loop_kernel_width(1, config) == config.kernel_width
    assert loop_kernel_width(40, config) == pytest.approx(3 * math.sqrt(40) * 0.5)  # sigmas 1 cm vs 2 cm


def test_the_graph_can_hold_any_keyframe() -> None:
    truth = square()
    estimate = drifted(truth)
    last = len(truth) - 1
    loop = LoopEdge(0, last, invert_pose(truth[0]) @ truth[last])
    held = optimize_pose_graph(estimate, [loop], LoopConfig(), fixed=last)
    assert torch.allclose(held[last], estimate[last], atol=1e-6)
    relative = invert_pose(held[0]) @ held[last]
    metres, _ = pose_distance(relative, loop.relative)
    assert metres < 0.01


# ----- corrections of poses and the map --------------------------------------------------------------------
def test_frames_follow_the_latest_keyframe_and_gaussians_their_anchor() -> None:
    corrections = torch.stack([EYE, twist(0.1, 0, 0, 0, 0, 0.2), twist(0, 0.3, 0, 0.1, 0, 0)])
    per_frame = frame_corrections([0, 3, 5], corrections, 7)
    assert torch.equal(per_frame, corrections[[0, 0, 0, 1, 1, 2, 2]])
    rates = LearningRates(1e-3, 1e-3, 1e-2, 1e-2, 1e-2)
    gmap = GaussianMap(0, rates)
    points = torch.randn(6, 3, generator=torch.Generator().manual_seed(0))
    new = {
        "means": points, "log_radii": torch.zeros(6), "opacity_logits": torch.zeros(6),
        "colors": torch.zeros(6, 3), "embeddings": torch.zeros(6, 0),
    }  # fmt: skip
    gmap.add({k: v[:2] for k, v in new.items()})
    gmap.add({k: v[2:] for k, v in new.items()})
    gmap.anchor_newest(4, 3)
    assert gmap.anchors.tolist() == [0, 0, 3, 3, 3, 3]
    gmap.remove(torch.tensor([False, True, False, True, False, False]))
    assert gmap.anchors.tolist() == [0, 3, 3, 3]
    kept = points[[0, 2, 4, 5]]
    gmap.move_means(move_points(gmap.means.detach(), gmap.anchors, per_frame))
    moved = gmap.means.detach().double()
    assert torch.allclose(moved[0], kept[0].double(), atol=1e-6)
    rigid = corrections[1]
    assert torch.allclose(moved[1:], kept[1:].double() @ rigid[:3, :3].T + rigid[:3, 3], atol=1e-6)
    # pairwise distances inside the anchored group are unchanged: a rigid motion
    assert torch.allclose(
        torch.cdist(moved[1:], moved[1:]), torch.cdist(kept[1:], kept[1:]).double(), atol=1e-5
    )
    restored = GaussianMap(0, rates)
    restored.load_state_dict(gmap.state_dict())
    assert restored.anchors.tolist() == [0, 3, 3, 3]
    legacy = gmap.state_dict()
    del legacy["anchors"]
    restored.load_state_dict(legacy)
    assert restored.anchors.tolist() == [0, 0, 0, 0]


def test_loop_closer_state_round_trips(room, path) -> None:
    from slam.keyframes import Keyframe

    camera = synth_camera(80, 60)
    config = LoopConfig(min_gap=2, min_frame_gap=2)
    closer = LoopCloser(config, camera)
    keyframes = []
    c2w = [path[0], path[10], path[20], path[0] @ twist(0.03, 0.0, 0.01, 0.0, 0.02, 0.0).numpy()]
    generator = torch.Generator().manual_seed(0)
    corrections = None
    for k, pose in enumerate(c2w):
        color, depth = view(room, pose, camera)
        estimate = torch.from_numpy(pose) if k < 3 else torch.from_numpy(path[0])  # drifted back to path[0]
        keyframes.append(Keyframe(10 * k, color, depth, None, invert_pose(estimate)))
        corrections = closer.add_keyframe(keyframes, [10 * k for k in range(len(keyframes))], generator)
    accepted = {(d.query_frame, d.match_frame) for d in closer.decisions if d.accepted}
    assert accepted == {(30, 0), (30, 10)}  # both overlap the view that drifted by 3 cm and 1 degree
    assert corrections is not None and torch.equal(corrections[-1], EYE)  # the newest is held
    corrected = [corrections[k] @ invert_pose(kf.world_to_camera) for k, kf in enumerate(keyframes)]
    metres, radians = pose_distance(
        invert_pose(corrected[0]) @ corrected[3], torch.from_numpy(np.linalg.inv(c2w[0]) @ c2w[3])
    )
    drift, _ = pose_distance(torch.from_numpy(c2w[3]), torch.from_numpy(path[0]))
    assert metres < 0.5 * drift  # 1.5 cm of 3.2 cm: two loop edges against three odometry edges
    state = closer.state_dict()
    restored = LoopCloser(config, camera)
    restored.load_state_dict(torch.load(_saved(state), weights_only=True))
    assert [d.reason for d in restored.decisions] == [d.reason for d in closer.decisions]
    assert torch.equal(restored.loops[0].relative, closer.loops[0].relative)
    assert all(torch.equal(a, b) for a, b in zip(restored.descriptors, closer.descriptors, strict=True))
    assert closer.decisions[0].to_json()["relative"] == closer.decisions[0].relative.tolist()


def _saved(state: dict):
    import io

    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return buffer


def test_config_section_validates() -> None:
    config = override(SlamConfig(), {"loops": {"enabled": True, "robust_kernel": "huber"}})
    assert config.loops.enabled and config.loops.robust_kernel == "huber"
    assert not SlamConfig().loops.enabled
    with pytest.raises(ConfigError, match="LoopConfig.min_gap must be > 0"):
        LoopConfig(min_gap=0)
    with pytest.raises(ConfigError, match="loops.robust_kernel"):
        override(SlamConfig(), {"loops": {"robust_kernel": "l2"}})


# ----- the SLAM loop ---------------------------------------------------------------------------------------
E2E_WIDTH, E2E_HEIGHT = 64, 48
E2E = {
    "mapping": {"iterations": 12, "first_frame_iterations": 40}, "keyframes": {"every": 2, "window": 4},
    "semantics": {"codec": "none"},
    "loops": {"enabled": True, "min_gap": 3, "min_frame_gap": 6, "refine_iterations": 5},
}  # fmt: skip


@pytest.fixture(scope="module")
def return_trip(room) -> list:
    """Out 28 cm along the synthetic path and back to the start (4 cm per frame): the way back revisits."""
    from slam.data import Frame

    camera = synth_camera(E2E_WIDTH, E2E_HEIGHT)
    poses = camera_path(16, 0)
    order = [*range(0, 16, 2), *range(12, -1, -2)]
    frames = []
    for i, k in enumerate(order):
        color, depth = view(room, poses[k], camera)
        pose = torch.from_numpy(poses[k])
        frames.append(Frame(i, i / 30.0, color.contiguous(), depth, semantics=None, pose=pose))
    return frames


def loop_system():
    from slam.system import SlamSystem

    return SlamSystem(override(SlamConfig(), E2E), synth_camera(E2E_WIDTH, E2E_HEIGHT))


def test_slam_with_loops_closes_the_return_trip_and_resumes_exactly(return_trip) -> None:
    from slam.metrics.ate import ate

    system = loop_system()
    saved = None
    for frame in return_trip:
        system.process(frame)
        if saved is None and system.tracked_poses:  # just after the first correction
            saved = _saved(system.state_dict())
            resume_at = system.frames_processed
    accepted = [d for d in system.loops.decisions if d.accepted]
    assert accepted and all(d.query_frame - d.match_frame >= 6 for d in system.loops.decisions)
    assert all(d.inlier_fraction >= 0.5 for d in accepted)
    # keyframes and the trajectory agree after the corrections
    for keyframe in system.keyframes:
        at = system.history.frame_indices.index(keyframe.frame_index)
        assert torch.equal(keyframe.world_to_camera.cpu(), system.history.world_to_camera[at])
    trajectory = system.trajectory()
    assert np.isfinite(trajectory.poses).all()
    gt = np.stack([frame.pose.numpy() for frame in return_trip])
    # 1.22 cm (1.72 cm with loops off). Holding the newest keyframe moves the start off its GT pose; ATE
    # aligns the trajectories (and SplaTAM's variant expresses them relative to the first pose).
    assert ate(trajectory.positions, gt[:, :3, 3], "se3").rmse_m < 0.015
    assert int(system.map.anchors.max()) <= len(return_trip) - 1 and len(system.map.anchors) == len(
        system.map
    )

    restored = loop_system()
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert restored.tracked_poses and len(restored.loops.loops) >= 1
    for frame in return_trip[resume_at:]:
        restored.process(frame)
    assert np.array_equal(restored.trajectory().poses, trajectory.poses)
    assert torch.equal(restored.map.means, system.map.means)
    assert [d.reason for d in restored.loops.decisions] == [d.reason for d in system.loops.decisions]


def test_concurrent_loop_closure_is_reproducible(return_trip) -> None:
    from slam.pipeline import FramePipeline

    runs = []
    for _ in range(2):
        system = loop_system()
        pipeline = FramePipeline(system, concurrent=True)
        try:
            for frame in return_trip:
                pipeline.push(frame)
            pipeline.flush()
        finally:
            pipeline.close()
        assert any(d.accepted for d in system.loops.decisions)
        runs.append(system.trajectory().poses)
    assert np.array_equal(runs[0], runs[1])


def test_trajectory_plot_marks_the_loops(tmp_path) -> None:
    from slam.visualize import trajectory_figure, write_trajectory_plot

    c2w = square().numpy()
    write_trajectory_plot(tmp_path / "trajectory.png", c2w, c2w, "se3", loops=[(0, 40), (5, 35)])
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    positions = c2w[:, :3, 3]
    figure = trajectory_figure(positions, positions, "title", [(0, 40), (5, 35)])
    lines = figure.axes[0].get_lines()
    loops = [line for line in lines if line.get_color() == "tab:blue"]
    assert len(loops) == 2 and loops[0].get_label() == "loop closures (2)"
    assert np.allclose(loops[1].get_xydata(), positions[[5, 35]][:, :2])


@pytest.mark.slow
def test_run_on_a_closed_lap_writes_consistent_loops(tmp_path) -> None:
    """`slam synth --path loop --depth-noise 1` then `slam run` with loops on: loops.json agrees with the
    trajectory and the plot is written."""
    import json

    from slam.runner import LOOPS, RunSettings, execute_run
    from slam.synth import SynthConfig, write_scene

    scene = tmp_path / "scene"
    synth = SynthConfig(seed=0, frames=60, resolution=(64, 48), path="loop", depth_noise=1.0)
    write_scene(scene, synth, overwrite=True, progress=False)
    # The default gaps (10 keyframes, 30 frames); only the last frames of the lap see what the first saw
    # (similarity 0.81 at the last, 0.57 one before), so a lower threshold leaves a margin.
    changes = {**E2E, "loops": {"enabled": True, "min_similarity": 0.5}}
    config = override(override(SlamConfig(), changes), {"mapping": {"final_iterations": 20}})
    settings = RunSettings(data=scene, checkpoint_every=25, eval_every=10, concurrent=False)
    out = tmp_path / "run"
    assert execute_run(config, settings, out, progress=False) == 0
    document = json.loads((out / LOOPS).read_text())
    lines = (out / "trajectory.txt").read_text().splitlines()
    frames = [line for line in lines if line and not line.startswith("#")]
    assert document["accepted"] == sum(c["accepted"] for c in document["candidates"]) >= 1
    for candidate in document["candidates"]:
        assert 0 <= candidate["match_position"] < candidate["query_position"] < len(frames)
        assert candidate["query_position"] - candidate["match_position"] >= 30
        assert len(candidate["relative"]) == 4 and candidate["reason"]
    assert (out / "trajectory.png").exists() and (out / "metrics.json").exists()


def test_the_photometric_term_holds_a_slide_that_noisy_depth_leaves_free():
    """A view facing a wall 6 cm / 2 cm to the side of another, both with Kinect depth noise: depth-only ICP
    slides by cm, the hybrid registration (colour too) stays within 2 mm."""
    room, camera = build_room(0), synth_camera(160, 120)
    c2w = loop_path(120, 0)[0]
    shift = np.eye(4)
    shift[:2, 3] = (0.06, 0.02)
    views = []
    for index, pose in enumerate((c2w, c2w @ shift)):
        color, depth, _ = render_view(room, pose, camera)
        noisy = add_depth_noise(depth.astype(np.float64), 1.0, 0, index)
        image = torch.from_numpy(color).float().permute(2, 0, 1)
        views.append((image, torch.from_numpy(noisy).float()[None]))
    (match_color, match_depth), (query_color, query_depth) = views
    truth = torch.from_numpy(shift)
    errors = {}
    for weight in (0.0, LoopConfig().photometric_weight):
        colors = (query_color, match_color) if weight > 0 else None
        registration = register_depth(
            query_depth, match_depth, camera, EYE, LoopConfig(photometric_weight=weight), colors
        )
        errors[weight] = float((torch.linalg.inv(truth) @ registration.relative)[:3, 3].norm())
    assert errors[0.0] > 0.01  # the wall lets depth slide
    assert errors[LoopConfig().photometric_weight] < 0.002, errors
