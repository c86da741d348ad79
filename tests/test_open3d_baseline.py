"""The Open3D odometry baseline and the 7-Scenes benchmark script (skipped without open3d or the data)."""

from __future__ import annotations

import argparse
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


def test_segments_split_the_selected_frames_and_a_short_tail_joins_the_last_segment():
    split = seven_scenes.segment_selections
    assert split(list(range(400)), 100, 1) == ["0:100", "100:200", "200:300", "300:400"]
    assert split(list(range(10)), 4, 1) == ["0:4", "4:10"]  # a 2-frame tail cannot be aligned alone
    assert split(list(range(11)), 4, 1) == ["0:4", "4:8", "8:11"]
    assert split(list(range(10, 30, 2)), 4, 2) == ["10:17:2", "18:29:2"]
    assert seven_scenes.segment_folder("100:200") == "seg_100_200"
    assert seven_scenes.segment_folder("10:17:2") == "seg_10_17_2"
    with pytest.raises(seven_scenes.BenchmarkError, match="at least 3 frames"):
        split(list(range(10)), 2, 1)
    with pytest.raises(seven_scenes.BenchmarkError, match="single segment.*N <= 3"):
        split(list(range(6)), 4, 1)


@needs_data
def test_each_segment_selection_opens_exactly_its_frames():
    whole = open_sequence(SEVEN_SCENES, frames="5:40:3")
    selections = seven_scenes.segment_selections(whole.frame_indices, 4, 3)
    parts = [open_sequence(SEVEN_SCENES, frames=frames).frame_indices for frames in selections]
    assert [len(part) for part in parts] == [4, 4, 4]
    assert sum(parts, []) == whole.frame_indices


def _row(method: str, ate_cm: float, s_per_frame: float) -> dict:
    return {"method": method, "ate_rmse_cm": ate_cm, "s_per_frame_mean": s_per_frame}


def test_ratios_and_the_comparison_table_of_segments_and_the_whole_selection():
    ours, theirs = seven_scenes.OURS_METHOD, seven_scenes.OPEN3D_METHOD
    both = [_row(ours, 3.0, 12.0), _row(theirs, 4.0, 0.25)]
    assert seven_scenes.ratios(both) == {
        "ate_rmse_ours_over_open3d": 0.75,
        "s_per_frame_ours_over_open3d": 48.0,
    }
    assert seven_scenes.ratios(both[1:]) == {
        "ate_rmse_ours_over_open3d": None,
        "s_per_frame_ours_over_open3d": None,
    }
    segment = {"frames": "0:100", "rows": both[1:], "ratios": seven_scenes.ratios(both[1:])}
    document = {"frames": "0:200", "rows": both, "ratios": seven_scenes.ratios(both), "segments": [segment]}
    header, _, first, whole = seven_scenes.comparison_table(document).splitlines()
    assert header.startswith("| frames | ours ATE RMSE (cm) | Open3D ATE RMSE (cm) | ATE ours/Open3D |")
    assert first == "| 0:100 | - | 4.00 | - | - | 0.250 | - |"
    assert whole == "| 0:200 (all) | 3.00 | 4.00 | 0.750 | 12.000 | 0.250 | 48.00 |"


def test_set_options_become_nested_config_changes():
    setting = seven_scenes.config_setting
    assert setting("tracking.lm_iterations=4") == ("tracking.lm_iterations", 4)
    assert setting("tracking.lm_fd_step=1e-4") == ("tracking.lm_fd_step", 1e-4)
    assert setting("tracking.method=adam") == ("tracking.method", "adam")
    assert setting("max_gaussians=null") == ("max_gaussians", None)
    with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
        setting("tracking.lm_iterations")
    args = seven_scenes.parse_args(["--set", "tracking.lm_iterations=4", "--set", "seed=3"])
    changes = seven_scenes.nested_changes(dict(args.set))
    assert changes == {"tracking": {"lm_iterations": 4}, "seed": 3}
    config, _ = seven_scenes.our_settings(Path("data"), (320, 240), "0:4", changes)
    assert (config.tracking.lm_iterations, config.seed, config.semantics.codec) == (4, 3, "none")
    with pytest.raises(seven_scenes.BenchmarkError, match="one key sets a value inside the other"):
        seven_scenes.nested_changes({"tracking": {}, "tracking.lm_iterations": 4})


@needs_data
def test_an_unknown_set_key_is_a_user_error_before_any_work(tmp_path, capsys):
    code = seven_scenes.main(
        ["--frames", "0:3", "--skip-open3d", "--set", "tracking.nope=1", "--out", str(tmp_path)]
    )
    assert code == 2
    assert "unknown config key 'tracking.nope'" in capsys.readouterr().err
    assert not (tmp_path / seven_scenes.OURS_DIR).exists()


@needs_data
def test_segments_reuse_their_own_finished_runs_and_are_tabulated(tmp_path, capsys):
    runs = {"0:6": tmp_path / seven_scenes.OURS_DIR}
    runs |= {
        frames: tmp_path / f"seg_{frames.replace(':', '_')}" / seven_scenes.OURS_DIR
        for frames in ("0:3", "3:6")
    }
    for frames, out in runs.items():
        sequence = open_sequence(SEVEN_SCENES, resolution=(320, 240), frames=frames)
        moved = sequence.gt_poses().copy()
        moved[1, :3, 3] += [0.03, 0.0, 0.04]  # the second camera of each run 5 cm off
        _finished_run(out, frames, moved, sequence.timestamps)
    code = seven_scenes.main(["--frames", "0:6", "--segments", "3", "--skip-open3d", "--out", str(tmp_path)])
    assert code == 0
    document = json.loads((tmp_path / seven_scenes.RESULT_FILE).read_text())
    assert (document["segment_frames"], document["overrides"], document["frames"]) == (3, {}, "0:6")
    assert [part["frames"] for part in document["segments"]] == ["0:3", "3:6"]
    for part, first in zip(document["segments"], (0, 3), strict=True):
        assert (part["frame_count"], part["frame_indices"]) == (3, [first, first + 2])
        (row,) = part["rows"]
        assert row["reused"] is True and row["output"] == str(runs[part["frames"]])
        assert row["ate_rmse_cm"] > 1.0 and row["s_per_frame_mean"] == pytest.approx(8.0 / 3)
        assert part["ratios"] == {"ate_rmse_ours_over_open3d": None, "s_per_frame_ours_over_open3d": None}
    (row,) = document["rows"]
    assert row["reused"] is True and row["frames"] == 6
    table = capsys.readouterr().out
    assert (
        f"| 0:3 | {document['segments'][0]['rows'][0]['ate_rmse_cm']:.2f} | - | - | 2.667 | - | - |" in table
    )
    assert f"| 0:6 (all) | {row['ate_rmse_cm']:.2f} | - | - | 1.333 | - | - |" in table


@needs_open3d
@needs_data
def test_both_rows_print_the_ratios_ours_over_open3d(tmp_path, capsys):
    sequence = open_sequence(SEVEN_SCENES, resolution=(320, 240), frames="0:4")
    moved = sequence.gt_poses().copy()
    moved[2, :3, 3] += [0.03, 0.0, 0.04]
    _finished_run(tmp_path / seven_scenes.OURS_DIR, "0:4", moved, sequence.timestamps)
    code = seven_scenes.main(["--frames", "0:4", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    document = json.loads((tmp_path / seven_scenes.RESULT_FILE).read_text())
    ours, theirs = document["rows"]
    ratios = document["ratios"]
    assert ratios["ate_rmse_ours_over_open3d"] == pytest.approx(ours["ate_rmse_cm"] / theirs["ate_rmse_cm"])
    assert ratios["s_per_frame_ours_over_open3d"] == pytest.approx(2.0 / theirs["s_per_frame_mean"])
    assert document["segments"] == [] and document["segment_frames"] is None
    table = capsys.readouterr().out
    ate_cells = (
        f"{ours['ate_rmse_cm']:.2f} | {theirs['ate_rmse_cm']:.2f} | {ratios['ate_rmse_ours_over_open3d']:.3f}"
    )
    assert f"| 0:4 (all) | {ate_cells} |" in table
