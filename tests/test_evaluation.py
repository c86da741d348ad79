"""Evaluation of a finished map (slam.evaluation) and `slam eval DIR` on a tiny synthetic run."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from slam import __version__
from slam.config import SlamConfig, override
from slam.data import Frame
from slam.evaluation import evaluate, frame_renders, ground_truth_labels, memory_metrics
from slam.metrics.ate import ate, ate_splatam
from slam.metrics.image import depth_l1_cm, psnr
from slam.metrics.rpe import rpe
from slam.runner import RunSettings, execute_run
from slam.semantics import build_codec
from slam.synth import build_room, camera_path, render_view, synth_camera
from slam.system import SlamError, SlamSystem
from tests.test_slam_system import room_tree
from treegen.subcommands import build_command_parser, run_command_line

WIDTH, HEIGHT = 40, 30
# A short final refinement: `slam eval` must evaluate the refined map, not the state after the last frame.
FAST = {
    "mapping": {"iterations": 8, "first_frame_iterations": 25, "final_iterations": 20},
    "backend": "torch",
}
KEYS = (
    "frames", "resolution", "codec", "tree", "ate_rmse_cm", "ate_mean_cm", "ate_splatam_cm", "depth_l1_cm",
    "psnr", "ssim", "miou", "miou_levels", "gaussians", "params_mb", "semantic_params_mb",
    "decoder_params_mb",
)  # fmt: skip


class FrameList:
    """An in-memory sequence (what evaluate needs of slam.data.Sequence)."""

    def __init__(self, frames: list[Frame], with_poses: bool = True) -> None:
        self.frames = frames
        self.with_poses = with_poses

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, i: int) -> Frame:
        return self.frames[i]

    def gt_poses(self) -> np.ndarray | None:
        return np.stack([f.pose.numpy() for f in self.frames]) if self.with_poses else None


def synthetic_frames(count: int) -> list[Frame]:
    room = build_room(0)
    camera = synth_camera(WIDTH, HEIGHT)
    frames = []
    for i, pose in enumerate(camera_path(count, 0)):
        color, depth, labels = render_view(room, pose, camera)
        frames.append(Frame(
            index=i, timestamp=i / 30.0, color=torch.from_numpy(color).float().permute(2, 0, 1).contiguous(),
            depth=torch.from_numpy(depth).float()[None], semantics=torch.from_numpy(labels),
            pose=torch.from_numpy(pose),
        ))  # fmt: skip
    return frames


def run_system(frames: list[Frame], codec_kind: str) -> SlamSystem:
    config = override(SlamConfig(), {**FAST, "semantics": {"codec": codec_kind}})
    codec = build_codec(room_tree(), codec_kind) if codec_kind != "none" else None
    system = SlamSystem(config, synth_camera(WIDTH, HEIGHT), codec)
    for frame in frames:
        system.process(frame)
    return system


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return synthetic_frames(4)


@pytest.fixture(scope="module")
def system(frames: list[Frame]) -> SlamSystem:
    return run_system(frames, "onehot")


def test_metrics_dict_has_every_key_with_the_right_types(system: SlamSystem, frames: list[Frame]) -> None:
    timing = {"tracking_ms_per_iter": 1.5, "mapping_ms_per_iter": 2.5, "s_per_frame": 0.3, "wall_s": 1.2}
    metrics = evaluate(system, FrameList(frames), system.codec, backend="torch", tree="t.json", timing=timing)
    assert set(KEYS) <= set(metrics) and all(metrics[key] == value for key, value in timing.items())
    assert metrics["frames"] == metrics["eval_frames"] == 4
    assert (metrics["resolution"], metrics["codec"], metrics["tree"]) == ("40x30", "onehot", "t.json")
    assert metrics["gaussians"] == len(system.map) > 0
    for key in ("ate_rmse_cm", "ate_mean_cm", "ate_splatam_cm", "depth_l1_cm", "psnr", "ssim", "miou"):
        assert isinstance(metrics[key], float) and math.isfinite(metrics[key]), key
    assert 0.0 <= metrics["miou"] <= 100.0 and 0.0 < metrics["ssim"] <= 1.0
    assert len(metrics["miou_levels"]) == 2 and all(0.0 <= v <= 100.0 for v in metrics["miou_levels"])
    # The leaf level is the classes: its per-level mIoU is the leaf mIoU.
    assert metrics["miou_levels"][-1] == pytest.approx(metrics["miou"])
    json.dumps(metrics, allow_nan=False)


def test_metrics_are_the_final_map_rendered_at_the_estimated_poses(
    system: SlamSystem, frames: list[Frame]
) -> None:
    metrics = evaluate(system, FrameList(frames), system.codec, backend="torch")
    psnrs, depth_errors = [], []
    with torch.no_grad():
        for i, frame in enumerate(frames):
            out = system.map.render(system.camera, system.history.world_to_camera[i], semantics=False,
                                    backend="torch")  # fmt: skip
            psnrs.append(float(psnr(out.color, frame.color)))
            depth_errors.append(float(depth_l1_cm(out.depth, frame.depth)))
    assert metrics["psnr"] == pytest.approx(np.mean(psnrs), rel=1e-6)
    assert metrics["depth_l1_cm"] == pytest.approx(np.mean(depth_errors), rel=1e-6)
    est = system.trajectory().poses
    gt = np.stack([f.pose.numpy() for f in frames])
    reference = ate(est[:, :3, 3], gt[:, :3, 3], "se3")
    assert metrics["ate_rmse_cm"] == pytest.approx(100 * reference.rmse_m, rel=1e-12)
    assert metrics["ate_mean_cm"] == pytest.approx(100 * reference.mean_m, rel=1e-12)
    assert metrics["ate_splatam_cm"] == pytest.approx(100 * ate_splatam(est, gt), rel=1e-12)
    assert metrics["ate_alignment"] == "se3" and metrics["ate_scale"] == 1.0
    steps = rpe(est, gt)
    assert metrics["rpe_trans_cm"] == pytest.approx(100 * steps.trans_rmse_m, rel=1e-12)
    assert metrics["rpe_rot_deg"] == pytest.approx(steps.rot_rmse_deg, rel=1e-12)
    worst = int(np.argmax(steps.trans_errors_m))
    assert metrics["rpe_worst_frames"][0] == frames[worst + 1].index


def test_parameter_memory_counts_float32_per_gaussian(system: SlamSystem) -> None:
    memory = memory_metrics(system)
    dim = system.codec.dim
    assert memory["params_mb"] == len(system.map) * (3 + 1 + 1 + 3 + dim) * 4 / 2**20
    assert memory["semantic_params_mb"] == len(system.map) * dim * 4 / 2**20
    decoder = sum(p.numel() for p in system.semantic_loss.decoder.parameters())
    assert memory["decoder_params_mb"] == decoder * 4 / 2**20 > 0


def test_every_kth_frame_and_monocular_alignment(system: SlamSystem, frames: list[Frame]) -> None:
    rgbd = evaluate(system, FrameList(frames), system.codec, backend="torch")
    mono = evaluate(system, FrameList(frames), system.codec, every=3, mode="mono", backend="torch")
    assert mono["eval_frames"] == 2 and mono["eval_every"] == 3  # frames 0 and 3
    assert mono["ate_alignment"] == "sim3" and isinstance(mono["ate_scale"], float)
    assert mono["ate_rmse_cm"] <= rgbd["ate_rmse_cm"] + 1e-9  # a scale more to fit can only help
    with pytest.raises(ValueError, match="mode must be one of rgbd, mono"):
        evaluate(system, FrameList(frames), system.codec, mode="stereo")
    with pytest.raises(ValueError, match="every must be >= 1"):
        evaluate(system, FrameList(frames), system.codec, every=0)


def test_nulls_without_ground_truth_poses_or_labels(system: SlamSystem, frames: list[Frame]) -> None:
    unlabelled = [Frame(f.index, f.timestamp, f.color, f.depth, None, f.pose) for f in frames]
    metrics = evaluate(system, FrameList(unlabelled, with_poses=False), system.codec, backend="torch")
    for key in ("ate_rmse_cm", "ate_mean_cm", "ate_splatam_cm", "ate_scale", "miou", "miou_levels"):
        assert metrics[key] is None, key
    assert isinstance(metrics["psnr"], float)
    json.dumps(metrics, allow_nan=False)


def test_codec_none_has_null_miou_and_no_semantic_memory(frames: list[Frame]) -> None:
    plain = run_system(frames[:3], "none")
    metrics = evaluate(plain, FrameList(frames[:3]), build_codec(None, "none"), backend="torch")
    assert metrics["codec"] == "none" and metrics["miou"] is None and metrics["miou_levels"] is None
    assert metrics["semantic_params_mb"] == 0.0 and metrics["decoder_params_mb"] == 0.0
    assert metrics["params_mb"] == len(plain.map) * 8 * 4 / 2**20
    assert isinstance(metrics["ate_rmse_cm"], float)  # 3 poses are enough for SE(3)


def test_a_different_sequence_is_refused(system: SlamSystem, frames: list[Frame]) -> None:
    shifted = [Frame(f.index + 10, f.timestamp, f.color, f.depth, f.semantics, f.pose) for f in frames]
    with pytest.raises(SlamError, match="sequence frame 0 is dataset frame 10"):
        evaluate(system, FrameList(shifted), system.codec, backend="torch")
    with pytest.raises(SlamError, match="processed 4 frames but the sequence has only 2"):
        evaluate(system, FrameList(frames[:2]), system.codec, backend="torch")


def test_frame_renders_decode_every_level(system: SlamSystem, frames: list[Frame]) -> None:
    render = frame_renders(system, frames[2], system.camera, system.codec, backend="torch")
    assert render.color.shape == (3, HEIGHT, WIDTH) and render.depth.shape == (1, HEIGHT, WIDTH)
    assert render.silhouette.shape == (1, HEIGHT, WIDTH)
    assert render.levels.shape == (2, HEIGHT, WIDTH) and render.class_ids.shape == (HEIGHT, WIDTH)
    assert set(render.class_ids.unique().tolist()) <= set(system.codec.class_ids.tolist())
    # Tree-consistent: each pixel's level-0 node is the ancestor of its leaf.
    nodes = system.codec.hierarchy.nodes  # [C, L]
    leaf_index = torch.searchsorted(system.codec.class_ids, render.class_ids)
    assert torch.equal(nodes[leaf_index, 0], render.levels[0])
    unprocessed = Frame(99, 0.0, frames[0].color, frames[0].depth, None, None)
    with pytest.raises(SlamError, match="frame 99 was not processed"):
        frame_renders(system, unprocessed, system.camera, system.codec)


def test_decoding_rule_follows_the_config(system: SlamSystem, frames: list[Frame]) -> None:
    out = system.map.render(system.camera, system.history.world_to_camera[1], semantics=True, backend="torch")
    path_only = system.codec.decode(out.features)
    with_decoder = system.codec.decode(out.features, leaf_scorer=system.semantic_loss.leaf_log_probs)
    default = frame_renders(system, frames[1], system.camera, system.codec, backend="torch")
    assert torch.equal(default.class_ids, with_decoder.class_ids)
    config = system.config
    try:
        system.config = replace(config, semantics=replace(config.semantics, decode="path"))
        ablation = frame_renders(system, frames[1], system.camera, system.codec, backend="torch")
    finally:
        system.config = config
    assert torch.equal(ablation.class_ids, path_only.class_ids)
    assert not torch.equal(path_only.class_ids, with_decoder.class_ids)  # the rules differ on this map


def test_ground_truth_labels_treat_unknown_ids_as_void(system: SlamSystem) -> None:
    known = int(system.codec.class_ids[0])
    labels = torch.tensor([[known, 0, 9999]])
    gt = ground_truth_labels(system.codec, labels)
    assert gt.class_ids.tolist() == [[known, 0, 0]]
    assert (gt.levels[:, 0, 0] >= 1).all() and not gt.levels[:, 0, 1:].any()


# ----- slam eval DIR ---------------------------------------------------------------------------------------
def slam(*argv: str) -> int:
    parser = build_command_parser(
        prog="slam", description="test", version=__version__, package="slam.commands",
        commands=("eval", "render"),
    )  # fmt: skip
    return run_command_line(parser, list(argv))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    config = override(SlamConfig(), {**FAST, "semantics": {"codec": "binary"}})
    settings = RunSettings(resolution=(WIDTH, HEIGHT), synthetic_frames=4)
    assert execute_run(config, settings, out, progress=False) == 0
    return out


def test_eval_recomputes_the_runs_metrics(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    written = json.loads((run_dir / "metrics.json").read_text())
    assert slam("eval", str(run_dir), "--out", str(run_dir / "again.json")) == 0
    again = json.loads((run_dir / "again.json").read_text())
    assert set(again) == set(written)
    for key, value in written.items():
        if key == "time_s":  # the run's sections, and this evaluation's own time
            assert set(again[key]) == set(value) and again[key]["evaluation"] > 0
            assert {k: v for k, v in again[key].items() if k != "evaluation"} == {
                k: v for k, v in value.items() if k != "evaluation"
            }
        elif isinstance(value, float):
            assert again[key] == pytest.approx(value, rel=1e-6), key
        else:
            assert again[key] == value, key
    assert again["tracking_ms_per_iter"] == written["tracking_ms_per_iter"]  # kept from the run
    assert "wrote" in capsys.readouterr().out


def test_eval_every_overrides_the_runs_setting(run_dir: Path) -> None:
    assert slam("eval", str(run_dir), "--every", "2", "--out", str(run_dir / "every2.json")) == 0
    assert json.loads((run_dir / "every2.json").read_text())["eval_frames"] == 2


def test_eval_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert slam("eval", str(tmp_path / "absent")) == 2
    assert "absent: no such directory" in capsys.readouterr().err
    assert slam("eval", str(tmp_path)) == 2
    assert "checkpoint.pt: no checkpoint" in capsys.readouterr().err
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    assert slam("eval", str(tmp_path)) == 2
    assert "is damaged or not a PyTorch file" in capsys.readouterr().err
