"""The Open3D odometry baseline and the 7-Scenes benchmark script (skipped without open3d or the data)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import seven_scenes
from benchmarks.baselines.open3d_odometry import BaselineUnavailable, load_open3d, run_open3d_odometry
from slam.config import override
from slam.data import open_sequence
from slam.metrics import Trajectory, ate, write_tum
from slam.runner import CONFIG, METRICS, TRAJECTORY, save_run_config
from slam.synth import SynthConfig, write_scene

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"


def _open3d_available() -> bool:
    try:
        load_open3d()
    except BaselineUnavailable:
        return False
    return True


needs_open3d = pytest.mark.skipif(
    not _open3d_available(), reason="open3d not importable: pip install -e '.[baselines]' (and libusb-1.0-0)"
)
needs_data = pytest.mark.skipif(not SEVEN_SCENES.is_dir(), reason=f"{SEVEN_SCENES} is absent")


@pytest.fixture(scope="module")
def synthetic_sequence(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synth") / "room"
    # 160x120, not smaller: Open3D's three-level pyramid leaves 40x30 at the coarsest level (at 80x60 the
    # 20x15 top level no longer locks on and the error grows ~7x).
    write_scene(folder, SynthConfig(seed=0, frames=10, resolution=(160, 120)), progress=False)
    return open_sequence(folder)


@needs_open3d
def test_tracks_the_synthetic_room_to_millimetres(synthetic_sequence):
    result = run_open3d_odometry(synthetic_sequence)
    gt = synthetic_sequence.gt_poses()
    assert result.poses.shape == (10, 4, 4)
    assert result.frame_indices == synthetic_sequence.frame_indices
    np.testing.assert_allclose(result.poses[0], gt[0], atol=1e-12)  # chained from the first GT pose
    error = ate(result.poses[:, :3, 3], gt[:, :3, 3])
    path_length = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert result.failures == 0
    # Measured: 2.9 mm over the 18 cm path of the synthetic room.
    assert error.rmse_m < 0.05 * path_length, (error.rmse_m, path_length)
    # Unaligned too: the alignment would hide a trajectory run backwards along this nearly straight path.
    steps = np.linalg.inv(result.poses[:-1]) @ result.poses[1:]
    gt_steps = np.linalg.inv(gt[:-1]) @ gt[1:]
    step_errors = np.linalg.norm(steps[:, :3, 3] - gt_steps[:, :3, 3], axis=1)
    assert np.median(step_errors) < 0.25 * np.median(np.linalg.norm(gt_steps[:, :3, 3], axis=1)), step_errors
    assert np.linalg.norm(result.poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.1 * path_length
    assert result.frame_seconds.shape == (10,) and (result.frame_seconds > 0).all()


@needs_open3d
def test_failed_pair_keeps_the_previous_motion_and_is_counted(synthetic_sequence, monkeypatch):
    o3d = load_open3d()
    real = o3d.pipelines.odometry.compute_rgbd_odometry
    calls = []

    def fail_third_pair(*args):
        calls.append(1)
        success, transform, info = real(*args)
        return (False, np.eye(4), info) if len(calls) == 3 else (success, transform, info)

    monkeypatch.setattr(o3d.pipelines.odometry, "compute_rgbd_odometry", fail_third_pair)
    result = run_open3d_odometry(synthetic_sequence)
    indices = synthetic_sequence.frame_indices
    assert result.failed_frames == [indices[3]]
    motion = np.linalg.inv(result.poses[2]) @ result.poses[3]
    previous = np.linalg.inv(result.poses[1]) @ result.poses[2]
    np.testing.assert_allclose(motion, previous, atol=1e-9)


def test_missing_open3d_is_reported_with_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(BaselineUnavailable, match=r"pip install .*open3d.*libusb-1\.0-0"):
        load_open3d()


@needs_data
def test_script_notes_a_missing_open3d_and_still_writes_the_json(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "open3d", None)
    code = seven_scenes.main(["--frames", "0:3", "--skip-ours", "--out", str(tmp_path)])
    assert code == 0
    assert "Open3D baseline skipped" in capsys.readouterr().err
    document = json.loads((tmp_path / seven_scenes.RESULT_FILE).read_text())
    assert document["rows"] == []
    assert "pip install" in document["skipped"]["open3d"]


@needs_open3d
@needs_data
def test_script_writes_a_json_that_reopens_with_the_open3d_row(tmp_path, capsys):
    code = seven_scenes.main(["--frames", "0:4", "--skip-ours", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    document = json.loads((tmp_path / seven_scenes.RESULT_FILE).read_text())
    assert (document["frames"], document["frame_count"], document["resolution"]) == ("0:4", 4, "320x240")
    assert document["frame_indices"] == [0, 3]
    assert document["skipped"] == {"ours": "--skip-ours"}
    assert document["omp_num_threads"] is not None and document["open3d"] is not None
    assert {"machine", "date", "commit", "dirty"} <= set(document)
    (row,) = document["rows"]
    assert row["method"] == seven_scenes.OPEN3D_METHOD
    assert row["frames"] == 4 and row["failures"] == 0
    # 4 frames at ~1 cm/frame: frame-to-frame odometry stays within a few millimetres.
    assert 0.0 < row["ate_rmse_cm"] < 1.0
    assert row["ate_mean_cm"] <= row["ate_rmse_cm"]
    table = capsys.readouterr().out
    header = "| method | ATE RMSE (cm) | ATE mean (cm) | RPE (cm/frame) | RPE (deg/frame) | s/frame |"
    assert header in table
    assert 0.0 < row["rpe_trans_cm"] < 1.0 and 0.0 < row["rpe_rot_deg"] < 1.0
    assert f"| {row['method']} | {row['ate_rmse_cm']:.2f} |" in table


@needs_data
def test_bad_frame_selection_is_a_user_error(tmp_path, capsys):
    code = seven_scenes.main(["--frames", "500:600", "--skip-ours", "--out", str(tmp_path)])
    assert code == 2
    assert "frame selection 500:600 keeps no frame" in capsys.readouterr().err
    assert not (tmp_path / seven_scenes.RESULT_FILE).exists()


def _finished_run(out: Path, frames: str, poses: np.ndarray, timestamps: list[float]) -> None:
    """What a finished `slam run` of the benchmark's settings leaves behind (config, trajectory, metrics)."""
    config, settings = seven_scenes.our_settings(SEVEN_SCENES.resolve(), (320, 240), frames)
    out.mkdir(parents=True)
    save_run_config(out / CONFIG, config, settings)
    write_tum(out / TRAJECTORY, Trajectory(np.asarray(timestamps), poses))
    (out / METRICS).write_text(json.dumps({"frames": len(poses), "wall_s": 8.0, "s_per_frame": 1.5}))


@needs_data
def test_a_finished_run_of_the_same_frames_is_reused_and_another_selection_is_not(tmp_path):
    sequence = open_sequence(SEVEN_SCENES, resolution=(320, 240), frames="0:4")
    moved = sequence.gt_poses().copy()
    moved[2, :3, 3] += [0.03, 0.0, 0.04]  # one camera 5 cm off
    _finished_run(tmp_path / seven_scenes.OURS_DIR, "0:4", moved, sequence.timestamps)
    config, _ = seven_scenes.our_settings(SEVEN_SCENES, (320, 240), "0:4")
    run = tmp_path / seven_scenes.OURS_DIR
    assert seven_scenes.finished_run_matches(run, sequence, config)
    longer = open_sequence(SEVEN_SCENES, resolution=(320, 240), frames="0:5")
    smaller = open_sequence(SEVEN_SCENES, resolution=(160, 120), frames="0:4")
    assert not seven_scenes.finished_run_matches(run, longer, config)
    assert not seven_scenes.finished_run_matches(run, smaller, config)
    assert not seven_scenes.finished_run_matches(run, sequence, override(config, {"seed": config.seed + 1}))
    code = seven_scenes.main(["--frames", "0:4", "--skip-open3d", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    (row,) = json.loads((tmp_path / seven_scenes.RESULT_FILE).read_text())["rows"]
    assert row["reused"] is True and row["method"] == seven_scenes.OURS_METHOD
    expected = ate(moved[:, :3, 3], sequence.gt_poses()[:, :3, 3])
    assert row["ate_rmse_cm"] == pytest.approx(100 * expected.rmse_m, abs=1e-6)
    assert row["ate_rmse_cm"] > 1.0
    # The moved camera spoils the two steps that touch it (5 cm each) and not the first one.
    assert row["rpe_trans_cm"] == pytest.approx(5.0 * (2 / 3) ** 0.5, abs=1e-4)
    assert (row["s_per_frame_mean"], row["s_per_frame_median"], row["frames"]) == (2.0, 1.5, 4)
