"""Monocular depth (paper III-C): the depth prior of each frame aligned to the map, or a constant start.

The SLAM loop (slam.system) works on a per-frame *target depth* in the map's unit; in monocular mode it comes
from here instead of the sensor:

- With a prior and `correction` (the paper): the depth D and silhouette S of the map are rendered at the
  frame's pose (the constant-velocity guess before tracking, the tracked pose after), and `align_prior` fits
  lambda, tau of lambda D_hat + tau ~ D / S over S > visible_threshold (slam.priors.fit_scale_shift). The
  first frame has no map to align to: its lambda, tau start at 1, 0 (held there by L_reg only) and so set
  the map's scale. The keyframe
  then carries a `ScaleShift` that mapping optimises with the map under L_reg (slam.mapping).
- With a prior and no correction: the prior is used as it comes (scale and shift of its image set).
- Without a prior (source "none", MonoGS-style): `placeholder_depth` is the map's own depth where it is
  opaque and its median elsewhere; no depth term enters tracking or mapping, so the geometry is refined
  photometrically and the placeholder only places new Gaussians.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from slam.config import MonoConfig
from slam.priors import ScaleShift, fit_scale_shift

OPAQUE_SILHOUETTE = 0.5  # where the map is opaque enough for its depth to place a new Gaussian


@dataclass(frozen=True)
class Alignment:
    scale: float
    shift: float
    fitted: bool  # False: too few visible pixels; the previous values were kept
    reason: str = ""  # why not fitted


def align_prior(
    prior: Tensor,  # [1, H, W] raw prior depth, 0 = missing
    rendered_depth: Tensor,  # [1, H, W] composited depth of the map
    silhouette: Tensor,  # [H, W]
    config: MonoConfig,
    previous: tuple[float, float],
) -> Alignment:
    """Least-squares scale and shift of the prior against the map's depth over its visible region."""
    visible = silhouette.detach() > config.visible_threshold
    fit = fit_scale_shift(prior, normalized_depth(rendered_depth, silhouette), visible, config.min_fit_pixels)
    if fit.method == "identity":
        return Alignment(*previous, fitted=False, reason=fit.reason)
    return Alignment(fit.scale, fit.shift, fitted=True)


def scale_shift_module(alignment: Alignment, device: torch.device) -> ScaleShift:
    """lambda, tau as a module: `module(prior)` is the aligned depth (0 stays missing), optimisable."""
    return ScaleShift(alignment.scale, alignment.shift).to(device)


def normalized_depth(rendered_depth: Tensor, silhouette: Tensor) -> Tensor:  # [1, H, W], [H, W] -> [1, H, W]
    """The composited depth divided by the silhouette: the surface depth where the map is opaque."""
    return rendered_depth.detach() / silhouette.detach().clamp(min=1e-6)


def placeholder_depth(
    rendered_depth: Tensor | None,  # [1, H, W] composited depth of the map, None before the first frame
    silhouette: Tensor | None,  # [H, W]
    shape: tuple[int, int],
    initial_depth: float,
    device: torch.device,
) -> Tensor:  # [1, H, W] > 0 everywhere
    """The map's own depth where it is opaque; elsewhere the median of that depth (new surfaces are guessed
    at the distance of the ones seen), or `initial_depth` when the map covers nothing (no prior: "none")."""
    if rendered_depth is None or silhouette is None:
        return torch.full((1, *shape), float(initial_depth), device=device)
    normalized = normalized_depth(rendered_depth, silhouette)
    opaque = (silhouette.detach() > OPAQUE_SILHOUETTE)[None] & (normalized > 0)
    fill = float(normalized[opaque].median()) if bool(opaque.any()) else float(initial_depth)
    return torch.where(opaque, normalized, torch.full_like(normalized, fill))
