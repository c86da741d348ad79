"""The SLAM loop end to end on a tiny synthetic room, checkpoints, bad input, and the config files."""

from __future__ import annotations

import io
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import slam.mapping
from slam.config import ConfigError, SlamConfig, from_dict, load_config, override, save_config
from slam.data import Frame
from slam.mapping import MappingDivergedError
from slam.metrics.ate import ate
from slam.semantics import build_codec
from slam.synth import build_room, camera_path, render_view, synth_camera
from slam.synth.room import resolve_classes
from slam.system import SlamError, SlamSystem
from treegen.model import Group, Leaf, Provenance, Tree

WIDTH, HEIGHT = 64, 48
# Small budgets: the test checks behaviour, not the presets' accuracy.
FAST = {"mapping": {"iterations": 12, "first_frame_iterations": 40}, "keyframes": {"every": 2, "window": 4}}


def room_tree() -> Tree:
    """Two levels over the synthetic room's classes: grouped by the parity of their id."""
    classes = sorted(set(resolve_classes(None)[0].values()))
    leaves = [Leaf(id=cid, name=name) for cid, name in classes]
    root = Group(name="root", children=[
        Group(name="even", children=[leaf for leaf in leaves if leaf.id % 2 == 0]),
        Group(name="odd", children=[leaf for leaf in leaves if leaf.id % 2 == 1]),
    ])  # fmt: skip
    provenance = Provenance(tool_version="test", class_list_sha256="0" * 64, llm_backend="test")
    return Tree(name="room", levels=["parity", "class"], provenance=provenance, classes=leaves, root=root)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    room = build_room(0)
    camera = synth_camera(WIDTH, HEIGHT)
    poses = camera_path(10, 0)
    out = []
    for i, pose in enumerate(poses):
        color, depth, labels = render_view(room, pose, camera)
        out.append(Frame(
            index=i, timestamp=i / 30.0, color=torch.from_numpy(color).float().permute(2, 0, 1).contiguous(),
            depth=torch.from_numpy(depth).float()[None], semantics=torch.from_numpy(labels),
            pose=torch.from_numpy(pose),
        ))  # fmt: skip
    return out


def make_system(codec_kind: str = "onehot", changes: dict | None = None) -> SlamSystem:
    config = override(override(SlamConfig(), {**FAST, "semantics": {"codec": codec_kind}}), changes or {})
    codec = build_codec(room_tree(), codec_kind) if codec_kind != "none" else None
    return SlamSystem(config, synth_camera(WIDTH, HEIGHT), codec)


def color_error(system: SlamSystem, frame: Frame, i: int) -> float:
    with torch.no_grad():
        out = system.map.render(system.camera, system.history.world_to_camera[i], semantics=False)
    return float((out.color - frame.color).abs().mean())


def back_projection_error(frame: Frame) -> float:
    """Colour error of the frame's own back-projection (a one-frame map without optimisation)."""
    untrained = make_system(changes={"mapping": {"first_frame_iterations": 0}})
    untrained.process(replace(frame, index=0, timestamp=0.0))
    return color_error(untrained, frame, 0)


def test_short_run_tracks_and_maps(frames: list[Frame]) -> None:
    system = make_system()
    results = [system.process(frame) for frame in frames]
    trajectory = system.trajectory()
    gt = np.stack([f.pose.numpy() for f in frames])
    result = ate(trajectory.positions, gt[:, :3, 3], "se3")
    assert result.rmse_m < 0.02
    # The first pose is the GT pose; later estimates stay near GT even without alignment.
    assert np.allclose(trajectory.poses[0], gt[0])
    assert np.linalg.norm(trajectory.positions - gt[:, :3, 3], axis=1).max() < 0.1
    # Mapping must improve on back-projecting each frame alone (colour L1 ~0.027 per frame here).
    trained = sum(color_error(system, frame, i) for i, frame in enumerate(frames))
    assert trained < 0.95 * sum(back_projection_error(frame) for frame in frames)
    # Semantics: the rendered embedding decodes to the right class on most labelled pixels.
    with torch.no_grad():
        out = system.map.render(system.camera, system.history.world_to_camera[-1], semantics=True)
    decoded = system.codec.decode(out.features)
    labelled = frames[-1].semantics > 0
    accuracy = (decoded.class_ids[labelled] == frames[-1].semantics[labelled]).float().mean()
    assert accuracy > 0.8
    assert all(r.tracking is not None and r.tracking.iterations >= 1 for r in results[1:])
    assert results[0].tracking is None and results[0].keyframe
    assert results[-1].gaussians == len(system.map) > 0
    assert results[-1].mapping_ms_per_iter > 0 and results[-1].tracking_ms_per_iter > 0
    assert set(results[-1].mapping.losses) >= {"depth", "color", "semantic", "total"}


@pytest.mark.parametrize(("odometry_weight", "exposure"), [(0.0, False), (1.0, False), (0.0, True)])
def test_checkpoint_continues_identically(
    frames: list[Frame], odometry_weight: float, exposure: bool
) -> None:
    # 18 iterations: past the decoder's warm-up, so the inter-level term (random pixel subset) runs too.
    changes = {
        "mapping": {"iterations": 18}, "semantics": {"loss": {"inter_max_pixels": 500}},
        "tracking": {"odometry_weight": odometry_weight},  # the checkpoint holds the previous frame
        "exposure": {"enabled": exposure},  # and the frames' exposures
    }  # fmt: skip
    system = make_system("binary", changes)
    for frame in frames[:4]:
        system.process(frame)
    buffer = io.BytesIO()
    torch.save(system.state_dict(), buffer)
    for frame in frames[4:7]:
        system.process(frame)

    buffer.seek(0)
    restored = make_system("binary", changes)
    restored.load_state_dict(torch.load(buffer, weights_only=True))  # plain tensors and containers only
    assert restored.frames_processed == 4
    torch.manual_seed(12345)  # a resumed process starts with another global RNG state
    for frame in frames[4:7]:
        restored.process(frame)
    assert np.array_equal(system.trajectory().poses, restored.trajectory().poses)
    for name, value in system.map.params.items():
        assert torch.equal(value, restored.map.params[name]), name
    exposures = torch.stack(system.history.exposures)
    assert torch.equal(exposures, torch.stack(restored.history.exposures))
    assert bool(exposures[1:].abs().sum() > 0) == exposure  # estimated only when on


def test_a_run_does_not_depend_on_the_global_random_state(frames: list[Frame]) -> None:
    """Two processes with the same config give the same run: only the system's own generator is random
    (the inter-level term's pixel subsample once drew from torch's global generator)."""
    changes = {"mapping": {"iterations": 18}, "semantics": {"loss": {"inter_max_pixels": 500}}}
    runs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        system = make_system("onehot", changes)
        for frame in frames[:3]:
            system.process(frame)
        runs.append(system)
    assert np.array_equal(runs[0].trajectory().poses, runs[1].trajectory().poses)
    for name, value in runs[0].map.params.items():
        assert torch.equal(value, runs[1].map.params[name]), name


class InMemorySequence:
    """What SlamSystem.refine reads of a Sequence: the i-th selected frame."""

    def __init__(self, frames: list[Frame]) -> None:
        self.frames = frames

    def frame(self, position: int) -> Frame:
        return self.frames[position]


def depth_errors(system: SlamSystem, frames: list[Frame]) -> np.ndarray:  # [N] mean |D - D_gt| per frame
    errors = []
    for i, frame in enumerate(frames):
        with torch.no_grad():
            out = system.map.render(system.camera, system.history.world_to_camera[i], semantics=False)
        valid = frame.depth > 0
        errors.append(float((out.depth - frame.depth).abs()[valid].mean()))
    return np.array(errors)


def test_final_refinement_sharpens_every_processed_frame(frames: list[Frame]) -> None:
    # Keyframes every 5: frames 1-4 and 6-9 were only optimised while they were the current frame.
    system = make_system(changes={"keyframes": {"every": 5}, "mapping": {"final_iterations": 30}})
    for frame in frames:
        system.process(frame)
    poses = system.trajectory().poses
    before = depth_errors(system, frames)
    stats = system.refine(InMemorySequence(frames), progress=False)
    after = depth_errors(system, frames)
    assert stats.iterations == 30 and set(stats.losses) >= {"depth", "color", "semantic"}
    # Measured: mean 3.79 -> 3.21 cm, every frame lower (ratios 0.78-0.98).
    assert after.mean() < 0.92 * before.mean()
    assert (after < before).all()
    assert np.array_equal(system.trajectory().poses, poses)  # poses stay fixed

    refined = make_system(changes={"keyframes": {"every": 5}})
    refined.load_state_dict(system.state_dict())
    refined.load_refined_state(system.refined_state())
    np.testing.assert_allclose(depth_errors(refined, frames), after, rtol=1e-6)


def test_refinement_reads_the_frames_the_run_processed(frames: list[Frame]) -> None:
    system = make_system("none", {"mapping": {"first_frame_iterations": 2, "final_iterations": 3}})
    system.process(frames[0])
    with pytest.raises(SlamError, match="position 0 of the sequence is frame 4, but the run processed frame"):
        system.refine(InMemorySequence([frames[4]]), progress=False)
    with pytest.raises(SlamError, match="nothing to refine"):
        make_system("none").refine(InMemorySequence(frames), progress=False)


def test_checkpoint_from_another_codec_is_rejected(frames: list[Frame]) -> None:
    system = make_system("binary", {"mapping": {"first_frame_iterations": 1}})
    system.process(frames[0])
    other = make_system("onehot")
    with pytest.raises(SlamError, match="checkpoint codec"):
        other.load_state_dict(system.state_dict())


def test_bad_frames_name_the_frame(frames: list[Frame]) -> None:
    system = make_system("none")
    good = frames[0]
    small = Frame(7, 0.0, good.color[:, :10], good.depth[:, :10], None, None)
    with pytest.raises(SlamError, match="frame 7: color has shape \\[3, 10, 64\\]"):
        system.process(small)
    empty = Frame(8, 0.0, good.color, torch.zeros_like(good.depth), None, None)
    with pytest.raises(SlamError, match="frame 8: the depth image has no valid pixel"):
        system.process(empty)
    with pytest.raises(SlamError, match="codec is 'binary' but config.semantics.codec is 'onehot'"):
        SlamSystem(SlamConfig(), synth_camera(WIDTH, HEIGHT), build_codec(room_tree(), "binary"))


def test_unknown_label_ids_are_reported_once(frames: list[Frame], caplog: pytest.LogCaptureFixture) -> None:
    system = make_system("onehot", {"mapping": {"first_frame_iterations": 1}})
    labels = frames[0].semantics.clone()
    labels[:4, :4] = 999
    frame = Frame(0, 0.0, frames[0].color, frames[0].depth, labels, frames[0].pose)
    with caplog.at_level("WARNING", logger="slam.system"):
        system.process(frame)
    assert "label ids [999] are not classes of the tree" in caplog.text


def test_nan_loss_stops_with_the_frame_index(frames: list[Frame], monkeypatch: pytest.MonkeyPatch) -> None:
    system = make_system("none", {"mapping": {"first_frame_iterations": 2}})
    system.process(frames[0])
    before = {name: value.detach().clone() for name, value in system.map.params.items()}

    def nan_loss(*args: object, **kwargs: object) -> tuple[torch.Tensor, dict]:
        return torch.tensor(math.nan, requires_grad=True), {"depth": torch.tensor(math.nan)}

    monkeypatch.setattr(slam.mapping, "mapping_loss", nan_loss)
    with pytest.raises(MappingDivergedError, match="mapping diverged at frame 1, iteration 0"):
        system.process(frames[1])
    assert system.frames_processed == 1
    for name, value in system.map.params.items():  # densification may add rows; old rows are untouched
        assert torch.equal(value.detach()[: len(before[name])], before[name])


def test_config_round_trip_and_errors(tmp_path) -> None:
    config = override(
        SlamConfig(), {"mapping": {"iterations": 7}, "semantics": {"loss": {"inter_warmup": 3}}}
    )
    assert config.mapping.iterations == 7 and config.semantics.loss.inter_warmup == 3
    path = tmp_path / "config.yaml"
    save_config(config, path)
    assert load_config(path) == config
    assert from_dict(SlamConfig, config.to_dict()) == config
    with pytest.raises(ConfigError, match="unknown config key 'mapping.iters'"):
        override(config, {"mapping": {"iters": 3}})
    with pytest.raises(ConfigError, match="'tracking.adam_iterations' must be an integer, got str"):
        SlamConfig.from_dict({"tracking": {"adam_iterations": "forty"}})
    with pytest.raises(ConfigError, match="'backend' must be one of"):
        SlamConfig.from_dict({"backend": "metal"})
    with pytest.raises(ConfigError, match="MappingConfig.iterations must be > 0"):
        SlamConfig.from_dict({"mapping": {"iterations": 0}})
    path.write_text("mapping: [1, 2\n")
    with pytest.raises(ConfigError, match="is not valid YAML"):
        load_config(path)
