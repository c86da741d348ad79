"""Per-frame affine exposure: observed colour = gain * map colour + bias, with gain = exp(g).

Cameras with auto exposure (Kinect, RealSense, phones) brighten and darken frames by a few per cent from
one frame to the next and by tens of per cent over a recording. The map holds colour in one exposure (that of
the first frame); every later frame carries e = (g, b) (log gain, bias), estimated by tracking (LM, next to
the pose) and refined by mapping for keyframes, both with a prior pulling e towards identity (0, 0).
"""

from __future__ import annotations

import torch
from torch import Tensor


def to_map_exposure(color: Tensor, exposure: Tensor) -> Tensor:  # [3, ...], [2] -> [3, ...]
    """An observed colour in the map's exposure: (I - b) / exp(g)."""
    return (color - exposure[1].to(color)) * torch.exp(-exposure[0]).to(color)


def to_frame_exposure(color: Tensor, exposure: Tensor) -> Tensor:  # [3, ...], [2] -> [3, ...]
    """A map colour as the frame observes it: exp(g) C + b (differentiable in both)."""
    return color * torch.exp(exposure[0]).to(color) + exposure[1].to(color)


def exposure_jacobian(
    corrected: Tensor,  # [M, 3] observed colours in the map's exposure, (I - b) / exp(g)
    exposure: Tensor,  # [2]
    color_weight: float,
) -> Tensor:  # [M, 4, 2]
    """d r / d (g, b) of the tracking residuals r = w_c (C - (I - b) / exp(g)) (colour channels) and
    w_d (D - D_gt) (depth, which exposure does not touch): w_c (I - b) / exp(g) and w_c / exp(g)."""
    rows = corrected.new_zeros(corrected.shape[0], 4, 2)
    rows[:, :3, 0] = color_weight * corrected
    rows[:, :3, 1] = color_weight * float(torch.exp(-exposure[0]))
    return rows


def prior_penalty(exposure: Tensor, weight: float) -> Tensor:  # [2] -> []
    """weight / 2 |e|^2: the pull towards identity, per pixel it applies to."""
    return 0.5 * weight * (exposure**2).sum()
