"""Source "simulated": ground-truth depth distorted the way a feed-forward model's depth is.

For the frame at position p with ground-truth depth D (metres, 0 = invalid) in image set k = set_id(p):

    prior = scale_k * (D * W_k * (1 + noise * n) + shift_k)

- scale_k ~ U(scale_min, scale_max) and shift_k ~ U(shift_min, shift_max) metres: one draw per image set,
  so the frames of a set agree with each other up to noise, and different sets do not (as DUSt3R's
  per-set reconstructions);
- W_k = 1 + warp * w_k(u, v), w_k bilinear over a (warp_cells + 1)^2 grid of nodes ~ U(-1, 1) spanning the
  image: a smooth per-set distortion within +-warp, the same in image coordinates for every frame of the set;
- n ~ N(0, 1) per pixel and per frame (noise: relative standard deviation);
- per frame, each pixel is missing (0) with probability `missing`; pixels of invalid ground truth and pixels
  whose distorted depth is not positive are missing too.

The aligned prior (scale 1 / scale_k, shift -shift_k) recovers D up to the warp and the noise.

Determinism: the set parameters are drawn from a generator seeded by (seed, 0, set id), the noise and the
holes from one seeded by (seed, 1, dataset frame index), both through numpy's SeedSequence. No generator
state is carried from frame to frame, so a resumed run and a second instance give the same maps, whatever
order frames are asked in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from slam.data.frames import Frame, Sequence
from slam.priors.base import DepthPrior
from slam.priors.config import DepthPriorConfig
from slam.priors.errors import DepthPriorError

_SET_STREAM = 0
_FRAME_STREAM = 1


@dataclass(frozen=True)
class SetDistortion:
    """The distortion shared by the frames of one image set."""

    scale: float
    shift: float  # metres, added before scaling
    warp_nodes: np.ndarray  # [cells + 1, cells + 1] float64 in [-1, 1]

    def warp_field(self, amplitude: float, width: int, height: int) -> np.ndarray:  # [height, width] float64
        """1 + amplitude * (the nodes interpolated bilinearly, corner nodes on the corner pixel centres)."""
        nodes = torch.from_numpy(self.warp_nodes)[None, None]
        field = F.interpolate(nodes, size=(height, width), mode="bilinear", align_corners=True)
        return 1.0 + amplitude * field[0, 0].numpy()


class SimulatedDepthPrior(DepthPrior):
    def __init__(self, config: DepthPriorConfig, sequence: Sequence, seed: int = 0) -> None:
        super().__init__(config, sequence)
        # SeedSequence takes non-negative entropy; the modulus keeps distinct 64-bit seeds distinct.
        self.seed = int(seed) % (1 << 64)

    def distortion(self, set_id: int) -> SetDistortion:
        """The scale, shift and warp of image set `set_id`."""
        self.sets.members(set_id)  # raises IndexError for an unknown set
        rng = np.random.default_rng([self.seed, _SET_STREAM, set_id])
        c = self.config
        scale = float(rng.uniform(c.scale_min, c.scale_max))
        shift = float(rng.uniform(c.shift_min, c.shift_max))
        nodes = rng.uniform(-1.0, 1.0, size=(c.warp_cells + 1, c.warp_cells + 1))
        return SetDistortion(scale, shift, nodes)

    def _depth(self, position: int, frame: Frame) -> Tensor:  # [1, H, W] float32
        truth = frame.depth[0].detach().cpu().numpy().astype(np.float64)  # [H, W]
        valid = truth > 0
        if not valid.any():
            raise DepthPriorError(
                f"frame {frame.index}: the simulated depth prior needs ground-truth depth, and this frame "
                "has no valid depth pixel"
            )
        height, width = truth.shape
        c = self.config
        distortion = self.distortion(self.set_id(position))
        rng = np.random.default_rng([self.seed, _FRAME_STREAM, frame.index])
        noise = rng.standard_normal(size=truth.shape)
        holes = rng.random(size=truth.shape) < c.missing
        warped = truth * distortion.warp_field(c.warp, width, height) * (1.0 + c.noise * noise)
        prior = distortion.scale * (warped + distortion.shift)
        prior[~valid | holes | (prior <= 0)] = 0.0
        return torch.from_numpy(prior.astype(np.float32))[None]

    def describe(self) -> str:
        c = self.config
        return (
            f"simulated (seed {self.seed}; sets of {c.set_size} frames {c.set_skip} apart; scale "
            f"U({c.scale_min:g}, {c.scale_max:g}), shift U({c.shift_min:g}, {c.shift_max:g}) m, warp "
            f"+-{c.warp:g}, noise {c.noise:g}, missing {c.missing:g})"
        )
