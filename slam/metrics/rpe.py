"""Relative pose error (RPE): the drift of a trajectory over a fixed step, free of any global alignment.

Sturm et al. 2012 (TUM RGB-D benchmark), eq. 1: for poses P_i (estimate) and Q_i (ground truth), both
camera-to-world, the error over a step of `delta` frames is

    E_i = (Q_i^-1 Q_{i+delta})^-1 (P_i^-1 P_{i+delta})

and the statistics are taken over the translation norms |trans(E_i)| (metres) and the rotation angles
angle(E_i) = arccos((trace(R(E_i)) - 1) / 2) (degrees). ATE says how far the whole trajectory ends up from
the ground truth; RPE says how much each step adds, so one bad frame shows up as one large error instead of
an offset of every later pose. With `scale` (the Sim(3) scale of a monocular run) the estimated relative
translations are multiplied by it first, so that both are in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.metrics.alignment import AlignmentError


@dataclass(frozen=True)
class RpeResult:
    """RPE over `pairs` steps of `delta` poses: translation in metres, rotation in degrees."""

    delta: int
    pairs: int
    trans_rmse_m: float
    trans_mean_m: float
    trans_median_m: float
    trans_max_m: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_max_deg: float
    trans_errors_m: np.ndarray  # [pairs] step i -> i + delta
    rot_errors_deg: np.ndarray  # [pairs]

    def worst_steps(self, count: int) -> np.ndarray:  # -> [count] indices i of the largest trans errors
        """Indices i (steps i -> i + delta) of the largest translation errors, largest first."""
        return np.argsort(-self.trans_errors_m, kind="stable")[:count]


def rpe(
    est_c2w: np.ndarray,  # [N, 4, 4] estimated camera-to-world, associated with gt_c2w
    gt_c2w: np.ndarray,  # [N, 4, 4] ground-truth camera-to-world
    delta: int = 1,
    scale: float = 1.0,
) -> RpeResult:
    """RPE of the steps i -> i + delta (Sturm et al. 2012, eq. 1)."""
    est = np.asarray(est_c2w, dtype=np.float64)
    gt = np.asarray(gt_c2w, dtype=np.float64)
    if est.ndim != 3 or est.shape[1:] != (4, 4) or est.shape != gt.shape:
        raise AlignmentError(
            f"RPE needs two [N, 4, 4] pose arrays of the same shape, got {est.shape} and {gt.shape}"
        )
    if delta < 1:
        raise AlignmentError(f"RPE step delta must be >= 1, got {delta}")
    if est.shape[0] <= delta:
        raise AlignmentError(f"RPE over {delta} frame(s) needs more than {delta} poses, got {est.shape[0]}")
    est_steps = relative_motions(est, delta)
    est_steps[:, :3, 3] *= scale
    errors = np.linalg.inv(relative_motions(gt, delta)) @ est_steps
    trans = np.linalg.norm(errors[:, :3, 3], axis=1)
    cos = (np.trace(errors[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
    rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return RpeResult(
        delta=delta, pairs=int(trans.size),
        trans_rmse_m=float(np.sqrt(np.mean(trans**2))), trans_mean_m=float(np.mean(trans)),
        trans_median_m=float(np.median(trans)), trans_max_m=float(np.max(trans)),
        rot_rmse_deg=float(np.sqrt(np.mean(rot**2))), rot_mean_deg=float(np.mean(rot)),
        rot_median_deg=float(np.median(rot)), rot_max_deg=float(np.max(rot)),
        trans_errors_m=trans, rot_errors_deg=rot,
    )  # fmt: skip


def relative_motions(c2w: np.ndarray, delta: int) -> np.ndarray:  # [N, 4, 4] -> [N - delta, 4, 4]
    """P_i^-1 P_{i+delta}: the motion from pose i to pose i + delta, in the frame of camera i."""
    return np.linalg.inv(c2w[:-delta]) @ c2w[delta:]
