"""`DepthPriorConfig`: where monocular depth priors come from and how they are sampled.

It follows slam.config's conventions (frozen dataclass, a docstring per field, validation naming the field,
`from_dict`/`to_dict` through slam.configio's converters, which slam.config uses too) so that it nests as
`SlamConfig.mono.prior` without importing slam.config. Only plain scalar fields are used (no tuples), which
the converter handles and YAML keeps as is.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from slam.configio import from_dict, to_dict
from slam.priors.errors import DepthPriorConfigError

ADAPTER_NAMES = ("dust3r",)
SOURCE_FORMS = ("none", "simulated", "dir:PATH", *ADAPTER_NAMES)


@dataclass(frozen=True)
class PriorSource:
    """A parsed `DepthPriorConfig.source`: kind "none", "simulated", "dir" or an adapter name."""

    kind: str
    path: str | None = None  # the folder of kind "dir"


def parse_source(text: str) -> PriorSource:
    """ "none" | "simulated" | "dir:PATH" | an adapter name -> PriorSource; anything else is an error."""
    if not isinstance(text, str):
        raise DepthPriorConfigError(f"depth prior source must be a string, got {text!r}")
    if text.startswith("dir:"):
        path = text[len("dir:") :]
        if not path.strip():
            raise DepthPriorConfigError("depth prior source 'dir:' needs a folder: dir:PATH")
        return PriorSource("dir", path)
    if text in ("none", "simulated", *ADAPTER_NAMES):
        return PriorSource(text)
    raise DepthPriorConfigError(
        f"unknown depth prior source {text!r}; expected one of {', '.join(SOURCE_FORMS)}"
    )


@dataclass(frozen=True)
class DepthPriorConfig:
    """Depth priors of the monocular mode (paper III-C "Geometric prior acquisition")."""

    source: str = "none"
    """Where the per-frame depth comes from: "none" (no prior: the SLAM loop starts from a constant depth
    and refines it photometrically, as MonoGS does, so monocular runs need nothing else), "simulated"
    (ground-truth depth distorted per image set, for tests and benchmarks; needs a dataset with depth),
    "dir:PATH" (depth maps pre-computed by any model, one file per frame, see slam.priors.directory) or
    "dust3r" (run a local DUSt3R checkpoint on every image set, see slam.priors.adapter). "none" is the
    default because it is the only source that works on every dataset without extra files."""
    set_size: int = 4
    """S: frames per image set, i.e. views a multi-view model sees together (paper: DUSt3R on S views)."""
    set_skip: int = 5
    """delta: positions between consecutive frames of one image set (see slam.priors.sets)."""
    scale_min: float = 0.5
    """simulated: lower bound of the per-set scale, drawn uniformly from [scale_min, scale_max]."""
    scale_max: float = 2.0
    """simulated: upper bound of the per-set scale."""
    shift_min: float = -0.2
    """simulated: lower bound of the per-set shift in metres (added before scaling), uniform."""
    shift_max: float = 0.2
    """simulated: upper bound of the per-set shift in metres."""
    warp: float = 0.03
    """simulated: amplitude of the smooth multiplicative per-set warp (0.03: depth x [0.97, 1.03])."""
    warp_cells: int = 2
    """simulated: the warp is bilinear over a (warp_cells + 1)^2 grid of random nodes spanning the image, so
    larger values give less smooth warps (2: one bump per image half)."""
    noise: float = 0.01
    """simulated: per-pixel Gaussian noise, standard deviation as a fraction of the depth (0.01: 1 %)."""
    missing: float = 0.05
    """simulated: probability that a pixel of valid ground-truth depth is missing (0) in the prior."""
    file_pattern: str = r"\D*(\d+)\D*\.(?:npy|png)"
    """dir: regular expression a prior file's whole name must match; group 1 is the dataset frame index.
    The default accepts one number per name: 000012.npy, depth_12.png, frame000012_depth.npy, ..."""
    png_depth_scale: float = 1000.0
    """dir: 16-bit PNG values are divided by this (1000: millimetres to metres; any unit works, a prior's
    scale is estimated anyway)."""
    checkpoint: str | None = None
    """dust3r: path of a local checkpoint (a .pth file or a Hugging Face model folder); never downloaded."""
    model_resolution: int = 512
    """dust3r: long side of the images fed to the model, a multiple of 16 (DUSt3R checkpoints: 512 or 224)."""
    align_iterations: int = 300
    """dust3r: iterations of DUSt3R's global alignment of a set of more than two views (its demo's 300)."""

    def __post_init__(self) -> None:
        parse_source(self.source)
        for name in ("set_size", "set_skip", "warp_cells", "model_resolution"):
            _require(self, name, getattr(self, name) >= 1, ">= 1")
        _require(self, "align_iterations", self.align_iterations >= 0, ">= 0")
        _require(self, "model_resolution", self.model_resolution % 16 == 0, "a multiple of 16")
        _require(self, "scale_min", self.scale_min > 0, "> 0")
        _require(self, "scale_max", self.scale_max >= self.scale_min, f">= scale_min ({self.scale_min})")
        _require(self, "shift_max", self.shift_max >= self.shift_min, f">= shift_min ({self.shift_min})")
        _require(self, "warp", 0 <= self.warp < 1, "in [0, 1)")
        _require(self, "noise", 0 <= self.noise < 1, "in [0, 1)")
        _require(self, "missing", 0 <= self.missing < 1, "in [0, 1)")
        _require(self, "png_depth_scale", self.png_depth_scale > 0, "> 0")
        for name in ("scale_min", "scale_max", "shift_min", "shift_max"):
            _require(self, name, math.isfinite(getattr(self, name)), "finite")
        try:
            groups = re.compile(self.file_pattern).groups
        except re.error as exc:
            raise DepthPriorConfigError(
                f"DepthPriorConfig.file_pattern {self.file_pattern!r} is not a regular expression: {exc}"
            ) from None
        _require(self, "file_pattern", groups >= 1, "a regular expression whose group 1 is the frame index")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DepthPriorConfig:
        return from_dict(cls, data)


def _require(config: DepthPriorConfig, name: str, ok: bool, what: str) -> None:
    if not ok:
        raise DepthPriorConfigError(f"DepthPriorConfig.{name} must be {what}, got {getattr(config, name)!r}")
