"""`slam run` end to end on a tiny synthetic scene: outputs, checkpoints, resume, Ctrl-C and bad input."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from slam import __version__
from slam import runner as slam_runner
from slam.export.ply import read_ply
from slam.mapping import MappingDivergedError
from slam.metrics.trajectory import read_tum
from slam.runner import RunSettings, load_run_config
from slam.synth import SynthConfig, write_scene
from slam.system import SlamSystem
from treegen.resources import trees_dir
from treegen.subcommands import build_command_parser, run_command_line

FRAMES = 6
# Few iterations and the pure-torch renderer: a frame takes a fraction of a second and no kernel is built.
FAST_CONFIG = """\
backend: torch
tracking:
  lm_iterations: 4
mapping:
  iterations: 5
  first_frame_iterations: 20
  final_iterations: 10
run:
  checkpoint_every: 2
  concurrent: false
"""
METRIC_KEYS = {
    "frames", "resolution", "codec", "tree", "ate_rmse_cm", "ate_mean_cm", "ate_splatam_cm",
    "depth_l1_cm", "psnr", "ssim", "miou", "miou_levels", "gaussians", "params_mb", "semantic_params_mb",
    "decoder_params_mb", "tracking_ms_per_iter", "mapping_ms_per_iter", "s_per_frame", "refine_iterations",
    "refine_s", "wall_s",
}  # fmt: skip
POSE_TOLERANCE_M = 1e-6


def slam(*argv: str | Path) -> int:
    parser = build_command_parser("slam", "test", __version__, "slam.commands", ("run",))
    return run_command_line(parser, [str(a) for a in argv])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("slam_run")
    write_scene(root / "scene", SynthConfig(seed=0, frames=FRAMES, resolution=(40, 30)), progress=False)
    (root / "fast.yaml").write_text(FAST_CONFIG, encoding="utf-8")
    return root


def run_args(workdir: Path, out: Path, *extra: str | Path) -> list[str | Path]:
    return [
        "run",
        "--data",
        workdir / "scene",
        "--config",
        workdir / "fast.yaml",
        "--out",
        out,
        "--quiet",
        *extra,
    ]


@pytest.fixture(scope="module")
def straight(workdir: Path) -> Path:
    """A complete one-hot run over all frames: the reference of the resume tests."""
    out = workdir / "straight"
    assert slam(*run_args(workdir, out, "--codec", "onehot")) == 0
    return out


@pytest.fixture
def skip_renders(monkeypatch: pytest.MonkeyPatch) -> list[list[int]]:
    """Replace the render figures (~0.7 s each with matplotlib; checked once in the straight run) by a
    recorder of the frame positions they would show."""
    calls: list[list[int]] = []
    monkeypatch.setattr(
        slam_runner,
        "write_renders",
        lambda out, system, seq, codec, positions, backend, depth_scale: calls.append(positions),
    )
    return calls


def poses(out: Path) -> np.ndarray:  # [N, 4, 4]
    return read_tum(out / "trajectory.txt").poses


def test_outputs_exist_and_reopen(straight: Path, workdir: Path) -> None:
    trajectory = read_tum(straight / "trajectory.txt")
    assert len(trajectory) == FRAMES
    metrics = json.loads((straight / "metrics.json").read_text(encoding="utf-8"))
    assert METRIC_KEYS <= set(metrics)
    assert metrics["frames"] == FRAMES and metrics["codec"] == "onehot" and metrics["resolution"] == "40x30"
    assert metrics["ate_rmse_cm"] < 10.0  # a few cm at most on 6 frames 2 cm apart
    config, section = load_run_config(straight / "config.yaml")
    settings = RunSettings.from_section(section)
    assert config.semantics.codec == "onehot" and config.backend == "torch" and config.mapping.iterations == 5
    assert settings.data == (workdir / "scene").resolve() and settings.format == "replica"
    assert settings.tree == trees_dir() / "replica_v2.json"
    ply = read_ply(straight / "map.ply")
    assert len(ply["x"]) == metrics["gaussians"]
    assert any(name.startswith("sem_") for name in ply)
    renders = {p.name for p in (straight / "renders").iterdir()}
    for index in (0, 2, 5):  # first, middle and last frame
        assert {f"frame_{index:06d}_{kind}.png" for kind in ("color", "depth", "semantic_level0")} <= renders
    assert (straight / "trajectory.png").stat().st_size > 0
    state = torch.load(straight / "checkpoint.pt", weights_only=True)
    assert state["frames_done"] == FRAMES and state["codec"] == "onehot"
    assert state["data"]["path"] == str(settings.data) and state["config"] == config.to_dict()
    # The state after the last frame (to extend the run) plus the refined map, which map.ply holds.
    assert metrics["refine_iterations"] == 10 and 0 < metrics["refine_s"] < metrics["wall_s"]
    assert state["timing"]["refine_iterations"] == 10
    assert len(state["refined"]["map"]["params"]["means"]) == metrics["gaussians"]
    assert not torch.equal(state["refined"]["map"]["params"]["colors"], state["map"]["params"]["colors"])


def test_resume_extends_a_shorter_run_to_the_straight_trajectory(
    straight: Path, workdir: Path, skip_renders: list[list[int]]
) -> None:
    out = workdir / "extended"
    assert slam(*run_args(workdir, out, "--frames", "0:3")) == 0
    assert len(poses(out)) == 3
    assert slam(*run_args(workdir, out, "--frames", "0:6", "--resume")) == 0
    assert skip_renders == [[0, 1, 2], [0, 2, 5]]  # first, middle and last processed frame
    assert poses(out).shape == (FRAMES, 4, 4)
    np.testing.assert_allclose(poses(out), poses(straight), atol=POSE_TOLERANCE_M)
    assert json.loads((out / "metrics.json").read_text(encoding="utf-8"))["frames"] == FRAMES


def test_ctrl_c_checkpoints_and_resume_completes(
    straight: Path,
    workdir: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    skip_renders: list[list[int]],
) -> None:
    out = workdir / "interrupted"
    original = SlamSystem.process

    def interrupt_during_second_frame(self: SlamSystem, frame):  # noqa: ANN001, ANN202
        if self.frames_processed == 1:
            os.kill(os.getpid(), signal.SIGINT)
        return original(self, frame)

    monkeypatch.setattr(SlamSystem, "process", interrupt_during_second_frame)
    assert slam(*run_args(workdir, out)) == 130
    assert "continue with --resume" in capsys.readouterr().out
    assert torch.load(out / "checkpoint.pt", weights_only=True)["frames_done"] == 2
    assert len(poses(out)) == 2
    assert not (out / "metrics.json").exists()
    monkeypatch.setattr(SlamSystem, "process", original)
    assert slam("run", "--out", out, "--resume", "--quiet") == 0  # data and settings from out/config.yaml
    np.testing.assert_allclose(poses(out), poses(straight), atol=POSE_TOLERANCE_M)


def test_ctrl_c_during_the_refinement_keeps_the_last_frame_and_resume_refines(
    straight: Path,
    workdir: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    skip_renders: list[list[int]],
) -> None:
    out = workdir / "interrupted_refinement"

    def interrupt(self: SlamSystem, sequence, progress):  # noqa: ANN001, ANN202
        raise KeyboardInterrupt

    monkeypatch.setattr(SlamSystem, "refine", interrupt)
    assert slam(*run_args(workdir, out, "--codec", "onehot")) == 130
    assert "interrupted during the final refinement" in capsys.readouterr().out
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["frames_done"] == FRAMES and "refined" not in state
    assert not (out / "metrics.json").exists()
    monkeypatch.undo()
    assert slam(*run_args(workdir, out, "--codec", "onehot", "--resume")) == 0
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    expected = json.loads((straight / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["refine_iterations"] == 10
    for key in ("depth_l1_cm", "psnr", "miou", "gaussians"):  # the same refined map as the straight run
        assert metrics[key] == pytest.approx(expected[key], rel=1e-6), key


def test_resume_of_a_finished_run_exits_0_without_touching_it(
    straight: Path, workdir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = (straight / "metrics.json").stat().st_mtime_ns
    assert slam(*run_args(workdir, straight, "--resume")) == 0
    assert "already finished" in capsys.readouterr().out
    assert (straight / "metrics.json").stat().st_mtime_ns == before


def test_resume_without_checkpoint_warns_and_runs_fresh(
    workdir: Path, caplog: pytest.LogCaptureFixture, skip_renders: list[list[int]]
) -> None:
    out = workdir / "fresh"
    with caplog.at_level(logging.WARNING, logger="slam.runner"):
        assert slam(*run_args(workdir, out, "--codec", "none", "--frames", "0:2", "--resume")) == 0
    assert "no checkpoint to resume from" in caplog.text
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["codec"] == "none" and metrics["miou"] is None and metrics["frames"] == 2
    assert not any(name.startswith("sem_") for name in read_ply(out / "map.ply"))


def test_labels_outside_the_tree_warn_and_the_run_finishes(
    workdir: Path, caplog: pytest.LogCaptureFixture, skip_renders: list[list[int]]
) -> None:
    out = workdir / "other_tree"
    tree = trees_dir() / "scannet_v2.json"  # ScanNet ids; the scene is labelled with Replica ids
    with caplog.at_level(logging.WARNING):
        assert slam(*run_args(workdir, out, "--tree", tree, "--frames", "0:2")) == 0
    assert "are not classes of the tree" in caplog.text
    assert json.loads((out / "metrics.json").read_text(encoding="utf-8"))["tree"] == str(tree)


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (("--codec", "binary"), "codec"),
        (("--tree", str(trees_dir() / "scannet_v2.json")), "tree"),
        (("--resolution", "32x24"), "resolution"),
        (("--seed", "3"), "config seed"),
    ],
)
def test_resume_with_other_settings_is_an_error(
    straight: Path, workdir: Path, capsys: pytest.CaptureFixture[str], change: tuple[str, str], named: str
) -> None:
    assert slam(*run_args(workdir, straight, "--resume", *change)) == 2
    err = capsys.readouterr().err
    assert "slam run: error: cannot resume" in err and named in err


def test_an_existing_run_is_not_overwritten_without_resume(
    straight: Path, workdir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert slam(*run_args(workdir, straight)) == 2
    assert "--resume" in capsys.readouterr().err


def test_divergence_stops_with_the_frame_index_and_keeps_the_checkpoint(
    workdir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = workdir / "diverged"
    original = SlamSystem.process

    def diverge_at_fourth_frame(self: SlamSystem, frame):  # noqa: ANN001, ANN202
        if self.frames_processed == 3:
            raise MappingDivergedError(f"frame {frame.index}: mapping loss is NaN at iteration 2")
        return original(self, frame)

    monkeypatch.setattr(SlamSystem, "process", diverge_at_fourth_frame)
    assert slam(*run_args(workdir, out, "--codec", "none")) == 2
    err = capsys.readouterr().err
    assert "mapping loss is NaN" in err and "stopped at frame 3" in err and "checkpoint (2 frames)" in err
    assert torch.load(out / "checkpoint.pt", weights_only=True)["frames_done"] == 2
    assert not (out / "metrics.json").exists()


def test_corrupt_image_names_the_file(workdir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = workdir / "corrupt_scene"
    shutil.copytree(workdir / "scene", scene)
    (scene / "results" / "frame000001.jpg").write_bytes(b"not a jpeg")
    out = workdir / "corrupt"
    args = [
        "run",
        "--data",
        scene,
        "--config",
        workdir / "fast.yaml",
        "--out",
        out,
        "--quiet",
        "--codec",
        "none",
    ]
    assert slam(*args) == 2
    err = capsys.readouterr().err
    assert "frame000001.jpg" in err and "stopped at frame 1" in err


def test_all_zero_depth_stops_at_that_frame(workdir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = workdir / "zero_depth_scene"
    shutil.copytree(workdir / "scene", scene)
    Image.fromarray(np.zeros((30, 40), dtype=np.uint16)).save(scene / "results" / "depth000002.png")
    out = workdir / "zero_depth"
    assert slam("run", "--data", scene, "--config", workdir / "fast.yaml", "--out", out, "--quiet") == 2
    err = capsys.readouterr().err
    assert "frame 2: the depth image has no valid pixel" in err and "checkpoint (2 frames)" in err


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--frames", "1-4", "expected START:END[:STEP]"),
        ("--frames", "100:200", "keeps no frame"),
        ("--resolution", "640", "expected WIDTHxHEIGHT"),
        ("--config", "no_such_preset", "neither a file nor a shipped preset"),
    ],
)
def test_bad_options_give_clear_errors(
    workdir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, message: str
) -> None:
    assert slam(*run_args(workdir, tmp_path / "out", option, value)) == 2
    err = capsys.readouterr().err
    assert err.startswith("slam run: error: ") and message in err


def test_missing_data_folder_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert slam("run", "--data", tmp_path / "nowhere", "--out", tmp_path / "out", "--quiet") == 2
    err = capsys.readouterr().err
    assert "nowhere: no such folder" in err
