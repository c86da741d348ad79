"""Real-sensor effects on the exact renders: Kinect-like depth noise and drifting auto exposure.

Both are reproducible from the scene seed (depth noise also from the frame index), and both are the
identity at strength 0, so a scene without them is byte-identical to one written before they existed.
"""

from __future__ import annotations

import math

import numpy as np

MIN_DEPTH_M = 1e-3  # noisy depth is kept at least this far (a valid, non-zero 16-bit depth value)
EXPOSURE_BIAS_SCALE = 0.1  # bias amplitude per unit of exposure strength, in colour units [0, 1]
_DEPTH_NOISE_STREAM = 0x44455054  # separate random streams per effect, so they never correlate
_EXPOSURE_STREAM = 0x45585053


def kinect_depth_sigma(depth: np.ndarray) -> np.ndarray:  # [...] metres -> [...] metres
    """Axial noise std of a Kinect at depth z: 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen et al. 2012)."""
    return 0.0012 + 0.0019 * (depth - 0.4) ** 2


def add_depth_noise(depth: np.ndarray, factor: float, seed: int, index: int) -> np.ndarray:  # [H, W] metres
    """Depth plus per-pixel Gaussian noise of std factor * kinect_depth_sigma, seeded by (seed, frame)."""
    if factor == 0.0:
        return depth
    rng = np.random.default_rng((_DEPTH_NOISE_STREAM, seed, index))
    noisy = depth + factor * kinect_depth_sigma(depth) * rng.standard_normal(depth.shape)
    return np.maximum(noisy, MIN_DEPTH_M)


def smooth_signal(frames: int, rng: np.random.Generator) -> np.ndarray:  # -> [frames] in [-1, 1]
    """Two sinusoids of random phase with periods of 80-160 and 30-60 frames: an auto-exposure drift."""
    k = np.arange(frames, dtype=np.float64)
    periods = rng.uniform((80.0, 30.0), (160.0, 60.0))
    phases = rng.uniform(0.0, 2.0 * math.pi, size=2)
    slow, fast = (np.sin(2.0 * math.pi * k / p + ph) for p, ph in zip(periods, phases, strict=True))
    return (slow + 0.4 * fast) / 1.4


def exposure_curve(frames: int, exposure: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (gain [frames], bias [frames]): gain = exp(exposure * s1), bias = 0.1 exposure * s2."""
    rng = np.random.default_rng((_EXPOSURE_STREAM, seed))
    gain = np.exp(exposure * smooth_signal(frames, rng))
    bias = EXPOSURE_BIAS_SCALE * exposure * smooth_signal(frames, rng) + 0.0  # + 0.0: never -0.0
    return gain, bias


def apply_exposure(color: np.ndarray, gain: float, bias: float) -> np.ndarray:  # [H, W, 3] -> [H, W, 3]
    """clip(gain * colour + bias) in [0, 1]; exact identity for gain 1 and bias 0."""
    return np.clip(gain * color + bias, 0.0, 1.0)
