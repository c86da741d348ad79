"""Geometric prior correction (paper III-C): align a scale-free depth prior to the map's rendered depth.

1. `fit_scale_shift`: with D the depth rendered at the current pose, S its silhouette and D_hat the prior,
   {lambda, tau} = argmin sum_M (lambda D_hat + tau - D)^2 over the visible mask M (the caller's silhouette
   test, plus D_hat > 0 and D > 0 here), in closed form.
2. `ScaleShift`: lambda and tau as parameters initialised from the fit, optimised with the map under
   |D_hat_align - D| M + L_reg, where L_reg = |lambda - lambda_0| + |tau - tau_0| keeps them near the fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

# Below this relative spread (std / mean) of the prior over the mask, scale and shift cannot be told apart:
# a fronto-parallel wall seen by the prior as one depth fits any (lambda, tau) on a line.
MIN_RELATIVE_SPREAD = 1e-3


@dataclass(frozen=True)
class ScaleShiftFit:
    """The result of `fit_scale_shift`; unpacks as `scale, shift = fit`.

    method "affine": the least-squares scale and shift; "scale": the prior was nearly constant over the mask
    (or the affine fit had scale <= 0), so only a scale was fitted (shift 0); "identity": fewer than
    `min_pixels` usable pixels, scale 1 and shift 0, i.e. nothing was learnt and the prior should not be used
    for this frame. `reason` says why for the last two.
    """

    scale: float
    shift: float
    pixels: int  # pixels that entered the fit
    rms: float  # root mean square residual of the aligned prior over those pixels (nan for "identity")
    method: Literal["affine", "scale", "identity"]
    reason: str = ""

    def __iter__(self):
        return iter((self.scale, self.shift))


def fit_scale_shift(
    prior: Tensor,  # [1, H, W] prior depth, 0 = missing
    rendered: Tensor,  # [1, H, W] rendered depth
    mask: Tensor,  # [H, W] bool: pixels the map sees (e.g. silhouette > threshold)
    min_pixels: int = 16,
) -> ScaleShiftFit:
    """Least-squares scale and shift with scale * prior + shift ~ rendered over `mask`, where both depths are
    positive and finite; see ScaleShiftFit for the fallbacks. Computed in float64."""
    if prior.shape != rendered.shape or prior.dim() != 3 or prior.shape[0] != 1:
        raise ValueError(
            f"fit_scale_shift: prior and rendered depth must both be [1, H, W], got {tuple(prior.shape)} "
            f"and {tuple(rendered.shape)}"
        )
    if mask.shape != prior.shape[1:] or mask.dtype != torch.bool:
        raise ValueError(
            f"fit_scale_shift: mask must be a bool [H, W] = {tuple(prior.shape[1:])}, "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )
    p = prior[0].detach().double()
    r = rendered[0].detach().double()
    valid = mask & (p > 0) & (r > 0) & torch.isfinite(p) & torch.isfinite(r)
    p, r = p[valid], r[valid]
    pixels = int(p.numel())
    if pixels < min_pixels:
        reason = f"only {pixels} usable pixels (need {min_pixels})"
        return ScaleShiftFit(1.0, 0.0, pixels, float("nan"), "identity", reason)
    p_mean, r_mean = p.mean(), r.mean()
    p_var = ((p - p_mean) ** 2).mean()
    if p_var.sqrt() <= MIN_RELATIVE_SPREAD * p_mean:
        return _scale_only(p, r, "the prior is nearly constant over the mask")
    scale = ((p - p_mean) * (r - r_mean)).mean() / p_var
    if scale <= 0:
        return _scale_only(p, r, f"the affine fit has scale {float(scale):.3g} <= 0")
    shift = r_mean - scale * p_mean
    return ScaleShiftFit(float(scale), float(shift), pixels, _rms(p, r, scale, shift), "affine")


def _scale_only(p: Tensor, r: Tensor, reason: str) -> ScaleShiftFit:  # p, r: [M] float64, both > 0
    scale = (p * r).sum() / (p * p).sum()
    return ScaleShiftFit(float(scale), 0.0, int(p.numel()), _rms(p, r, scale, 0.0), "scale", reason)


def _rms(p: Tensor, r: Tensor, scale: Tensor, shift: Tensor | float) -> float:
    return float(((scale * p + shift - r) ** 2).mean().sqrt())


class ScaleShift(nn.Module):
    """Per-frame scale and shift of a depth prior, optimised with the map under an L1 pull to their start."""

    def __init__(self, scale: float, shift: float) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(float(scale)))
        self.shift = nn.Parameter(torch.tensor(float(shift)))
        self.register_buffer("scale0", torch.tensor(float(scale)))
        self.register_buffer("shift0", torch.tensor(float(shift)))

    def forward(self, prior: Tensor) -> Tensor:  # [..., H, W] -> [..., H, W], 0 where the prior is missing
        return torch.where(prior > 0, self.scale * prior + self.shift, torch.zeros_like(prior))

    def regularizer(self) -> Tensor:  # [] differentiable
        """L_reg = |scale - scale_0| + |shift - shift_0| (scale unitless, shift in the map's unit)."""
        return (self.scale - self.scale0).abs() + (self.shift - self.shift0).abs()

    def values(self) -> tuple[float, float]:
        return self.scale.item(), self.shift.item()

    def extra_repr(self) -> str:
        scale, shift = self.values()
        start_scale, start_shift = self.scale0.item(), self.shift0.item()
        return f"scale={scale:.4g} (start {start_scale:.4g}), shift={shift:.4g} (start {start_shift:.4g})"
