"""Relative pose error against hand-built trajectories with known answers (Sturm et al. 2012, eq. 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.metrics import AlignmentError, rpe


def smooth_trajectory(count: int, seed: int = 0) -> np.ndarray:  # -> [count, 4, 4] camera-to-world
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    angles = np.cumsum(rng.normal(0.0, 0.03, size=(count, 3)), axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(angles).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0.0, 0.02, size=(count, 3)), axis=0)
    return poses


def world_transform(rotvec: list[float], translation: list[float]) -> np.ndarray:  # -> [4, 4]
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    transform[:3, 3] = translation
    return transform


def test_a_rigidly_moved_copy_has_no_relative_error() -> None:
    gt = smooth_trajectory(20)
    moved = world_transform([0.3, -1.0, 0.5], [2.0, -1.0, 0.4]) @ gt
    result = rpe(moved, gt)
    assert result.pairs == 19 and result.delta == 1
    assert result.trans_max_m < 1e-12 and result.rot_max_deg < 1e-5


def test_one_jump_is_one_large_step_error() -> None:
    gt = smooth_trajectory(30, seed=1)
    est = gt.copy()
    # From frame 12 on, the estimate is shifted 5 cm in the world frame: only step 11 -> 12 is wrong.
    est[12:] = world_transform([0.0, 0.0, 0.0], [0.03, 0.0, 0.04]) @ gt[12:]
    result = rpe(est, gt)
    expected = np.zeros(29)
    expected[11] = 0.05
    assert np.allclose(result.trans_errors_m, expected, atol=1e-12)
    assert result.trans_max_m == pytest.approx(0.05)
    assert result.trans_rmse_m == pytest.approx(0.05 / math.sqrt(29))
    assert result.worst_steps(1).tolist() == [11]
    assert result.rot_max_deg < 1e-5


def test_a_rotation_error_of_one_step_is_its_angle() -> None:
    gt = smooth_trajectory(10, seed=2)
    est = gt.copy()
    # From frame 5 on, the estimate is turned 2 degrees about a world axis (and point).
    est[5:] = world_transform([0.0, math.radians(2.0), 0.0], [0.1, 0.0, 0.0]) @ gt[5:]
    result = rpe(est, gt)
    assert result.rot_errors_deg[4] == pytest.approx(2.0, abs=1e-9)
    assert np.delete(result.rot_errors_deg, 4).max() < 1e-5


def test_delta_compares_poses_further_apart() -> None:
    gt = smooth_trajectory(12, seed=3)
    est = gt.copy()
    est[6:] = world_transform([0.0, 0.0, 0.0], [0.0, 0.02, 0.0]) @ gt[6:]
    result = rpe(est, gt, delta=3)
    assert result.pairs == 9
    # Steps 3 -> 6, 4 -> 7 and 5 -> 8 straddle the jump.
    assert np.allclose(result.trans_errors_m, [0, 0, 0, 0.02, 0.02, 0.02, 0, 0, 0], atol=1e-12)


def test_scale_brings_a_monocular_estimate_to_metres() -> None:
    gt = smooth_trajectory(15, seed=4)
    est = gt.copy()
    est[:, :3, 3] /= 2.5  # a map in its own unit, 2.5 GT metres per unit
    assert rpe(est, gt).trans_max_m > 1e-3
    assert rpe(est, gt, scale=2.5).trans_max_m < 1e-12


def test_bad_input_is_named() -> None:
    gt = smooth_trajectory(4)
    with pytest.raises(AlignmentError, match="same shape"):
        rpe(gt[:3], gt)
    with pytest.raises(AlignmentError, match="needs more than 4 poses, got 4"):
        rpe(gt, gt, delta=4)
    with pytest.raises(AlignmentError, match="delta must be >= 1"):
        rpe(gt, gt, delta=0)
