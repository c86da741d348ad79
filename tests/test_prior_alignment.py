"""Geometric prior correction: least-squares scale/shift and the regularised ScaleShift module."""

from __future__ import annotations

import math

import pytest
import torch

from slam.priors import ScaleShift, fit_scale_shift


def random_depth(height: int = 24, width: int = 32, seed: int = 0) -> torch.Tensor:  # [1, H, W] in [0.5, 4]
    generator = torch.Generator().manual_seed(seed)
    return 0.5 + 3.5 * torch.rand(1, height, width, generator=generator)


def everywhere(depth: torch.Tensor) -> torch.Tensor:
    return torch.ones(depth.shape[1:], dtype=torch.bool)


def test_noiseless_data_gives_the_exact_scale_and_shift() -> None:
    prior = random_depth().double()
    rendered = 2.5 * prior - 0.3
    fit = fit_scale_shift(prior, rendered, everywhere(prior))
    assert fit.method == "affine"
    assert fit.scale == pytest.approx(2.5, abs=1e-12)
    assert fit.shift == pytest.approx(-0.3, abs=1e-12)
    assert fit.pixels == 24 * 32
    assert fit.rms < 1e-12
    scale, shift = fit  # unpacks like the (scale, shift) pair
    assert (scale, shift) == (fit.scale, fit.shift)


def test_float32_inputs_are_fitted_in_double_precision() -> None:
    prior = random_depth()
    rendered = 0.7 * prior + 0.15
    scale, shift = fit_scale_shift(prior, rendered, everywhere(prior))
    assert scale == pytest.approx(0.7, abs=1e-6)
    assert shift == pytest.approx(0.15, abs=1e-6)


def test_only_masked_pixels_with_positive_depths_enter_the_fit() -> None:
    prior = random_depth(seed=1)
    rendered = 1.8 * prior + 0.05
    mask = everywhere(prior)
    rendered[0, :, :8] = 50.0  # outliers outside the silhouette
    mask[:, :8] = False
    rendered[0, 0, 10] = 0.0  # no rendered depth: ignored although inside the mask
    prior[0, 1, 10] = 0.0  # missing prior: ignored
    rendered[0, 1, 10] = 99.0
    prior[0, 2, 10] = float("nan")
    fit = fit_scale_shift(prior, rendered, mask)
    assert fit.pixels == 24 * 24 - 3
    assert fit.scale == pytest.approx(1.8, abs=1e-5)
    assert fit.shift == pytest.approx(0.05, abs=1e-5)


def test_noisy_data_with_outliers_masked_is_recovered_within_tolerance() -> None:
    prior = random_depth(seed=2)
    generator = torch.Generator().manual_seed(3)
    rendered = (1.3 * prior + 0.2) * (1 + 0.01 * torch.randn(prior.shape, generator=generator))
    outliers = torch.rand(prior.shape[1:], generator=generator) < 0.1
    rendered[0][outliers] *= 3.0
    fit = fit_scale_shift(prior, rendered, ~outliers)
    assert fit.scale == pytest.approx(1.3, rel=0.02)
    assert fit.shift == pytest.approx(0.2, abs=0.03)
    assert fit.rms == pytest.approx(0.01 * float((1.3 * prior + 0.2).square().mean().sqrt()), rel=0.15)


def test_too_few_pixels_fall_back_to_identity_with_a_reason() -> None:
    prior = random_depth()
    mask = torch.zeros(prior.shape[1:], dtype=torch.bool)
    mask[0, :5] = True
    fit = fit_scale_shift(prior, 2 * prior, mask, min_pixels=6)
    assert (fit.scale, fit.shift, fit.method, fit.pixels) == (1.0, 0.0, "identity", 5)
    assert fit.method == "identity" and "only 5 usable pixels" in fit.reason
    assert math.isnan(fit.rms)


def test_a_constant_prior_fits_a_scale_only() -> None:
    prior = torch.full((1, 24, 32), 2.0)
    rendered = random_depth(seed=4)
    fit = fit_scale_shift(prior, rendered, everywhere(prior))
    assert fit.method == "scale" and "nearly constant" in fit.reason
    assert fit.shift == 0.0
    assert fit.scale == pytest.approx(float(rendered.double().mean()) / 2.0, rel=1e-9)


def test_an_anticorrelated_prior_fits_a_positive_scale_only() -> None:
    prior = random_depth(seed=5)
    rendered = 5.0 - prior
    fit = fit_scale_shift(prior, rendered, everywhere(prior))
    assert fit.method == "scale" and fit.scale > 0 and "<= 0" in fit.reason


def test_mismatched_shapes_are_rejected() -> None:
    prior = random_depth()
    with pytest.raises(ValueError, match="must both be \\[1, H, W\\]"):
        fit_scale_shift(prior, prior[:, :-1], everywhere(prior))
    with pytest.raises(ValueError, match="mask must be a bool"):
        fit_scale_shift(prior, prior, everywhere(prior).float())
    with pytest.raises(ValueError, match="mask must be a bool"):
        fit_scale_shift(prior, prior, torch.ones(1, 24, 32, dtype=torch.bool))


def test_scale_shift_module_aligns_and_keeps_missing_pixels_missing() -> None:
    prior = random_depth()
    prior[0, 3, 4] = 0.0
    module = ScaleShift(2.0, -0.5)
    aligned = module(prior)
    assert aligned[0, 3, 4] == 0.0
    keep = prior > 0
    assert torch.allclose(aligned[keep], 2.0 * prior[keep] - 0.5)
    assert module.regularizer().item() == 0.0
    with torch.no_grad():
        module.scale += 0.25
        module.shift -= 0.1
    reg = module.regularizer()
    assert reg.item() == pytest.approx(0.35, abs=1e-6)
    reg.backward()
    assert (module.scale.grad.item(), module.shift.grad.item()) == (1.0, -1.0)
    assert module.values() == pytest.approx((2.25, -0.6), abs=1e-6)


def optimise(weight: float, steps: int = 300) -> ScaleShift:
    """Adam on |align(prior) - target| + weight * L_reg, where the target wants scale 2 and shift 0.3."""
    prior = random_depth(seed=6)
    target = 2.0 * prior + 0.3
    module = ScaleShift(1.0, 0.0)
    optimiser = torch.optim.Adam(module.parameters(), lr=0.01)
    for _ in range(steps):
        optimiser.zero_grad()
        loss = (module(prior) - target).abs().mean() + weight * module.regularizer()
        loss.backward()
        optimiser.step()
    return module


def test_a_strong_regulariser_holds_the_parameters_at_their_start() -> None:
    scale, shift = optimise(weight=100.0).values()
    assert abs(scale - 1.0) < 0.03 and abs(shift) < 0.03


def test_without_the_regulariser_the_data_term_moves_the_parameters() -> None:
    scale, shift = optimise(weight=0.0).values()
    assert scale == pytest.approx(2.0, abs=0.02)
    assert shift == pytest.approx(0.3, abs=0.03)


def test_scale_shift_state_round_trips_with_its_start_values() -> None:
    module = ScaleShift(1.5, 0.1)
    with torch.no_grad():
        module.scale.fill_(1.7)
    restored = ScaleShift(0.0, 0.0)
    restored.load_state_dict(module.state_dict())
    assert restored.values() == pytest.approx((1.7, 0.1))
    assert restored.regularizer().item() == pytest.approx(0.2, abs=1e-6)


def test_a_module_started_at_a_fit_reproduces_it() -> None:
    prior = random_depth()
    module = ScaleShift(*fit_scale_shift(prior, 3 * prior + 1, everywhere(prior)))
    assert module.values() == pytest.approx((3.0, 1.0), abs=1e-5)
    assert module.regularizer().item() == 0.0
