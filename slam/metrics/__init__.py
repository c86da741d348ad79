"""Evaluation metrics: trajectory error (ATE, the SplaTAM variant, RPE), image/depth quality, semantic mIoU.

Units are part of the names: `_m` metres, `_cm` centimetres, PSNR in dB, SSIM/MS-SSIM unitless, mIoU in
percent. The trajectory metrics below need only numpy/scipy; the torch-based ones live in `slam.metrics.image`
(PSNR, SSIM, MS-SSIM, depth L1, LPIPS) and `slam.metrics.semantic` (mIoU) so that `slam ate` starts without
importing torch.
"""

from slam.metrics.alignment import ALIGNMENTS, Alignment, AlignmentError, Similarity, align, umeyama
from slam.metrics.ate import AteResult, TrajectoryEvaluation, ate, ate_splatam, evaluate_trajectory
from slam.metrics.rpe import RpeResult, rpe
from slam.metrics.trajectory import (
    DuplicateTimestampWarning,
    Trajectory,
    TrajectoryError,
    associate,
    format_tum,
    poses_from_tum_rows,
    read_tum,
    tum_rows_from_poses,
    write_tum,
)

__all__ = [
    "ALIGNMENTS",
    "Alignment",
    "AlignmentError",
    "AteResult",
    "DuplicateTimestampWarning",
    "RpeResult",
    "Similarity",
    "Trajectory",
    "TrajectoryError",
    "TrajectoryEvaluation",
    "align",
    "associate",
    "ate",
    "ate_splatam",
    "evaluate_trajectory",
    "format_tum",
    "poses_from_tum_rows",
    "read_tum",
    "rpe",
    "tum_rows_from_poses",
    "umeyama",
    "write_tum",
]
