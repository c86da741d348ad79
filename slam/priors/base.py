"""The `DepthPrior` interface every source implements, the "none" source and shared resampling.

Frames are addressed by *position*, the index among the selected frames of a `Sequence` (what
`Sequence.frame(position)` takes); image sets are formed over positions (slam.priors.sets), files of the
"dir" source are named by the dataset's own frame index (`Frame.index`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch
from torch import Tensor

from slam.data.frames import Frame, Sequence
from slam.data.images import resize_nearest
from slam.priors.config import DepthPriorConfig
from slam.priors.errors import DepthPriorError
from slam.priors.sets import ImageSets

# Relative difference of aspect ratios (width / height) up to which a depth map is resized to the processing
# resolution: covers rounding (1200x680 -> 160x91) and the crop to multiples of 16 of DUSt3R's inputs
# (1200x680 -> 512x288, 0.7 %); larger differences mean another crop or camera and would misregister.
ASPECT_TOLERANCE = 0.01


class DepthPrior(ABC):
    """Per-frame depth of a monocular sequence, up to an unknown scale and shift per frame.

    `depth(position, frame)` returns [1, H, W] float32 at the frame's (processing) resolution on the device
    of `frame.depth`, 0 where the prior has no value, or None when the source provides no depth.
    """

    def __init__(self, config: DepthPriorConfig, sequence: Sequence) -> None:
        self.config = config
        self.sets = ImageSets(len(sequence), config.set_size, config.set_skip)
        self.frame_indices = sequence.frame_indices
        self.resolution = (sequence.camera.width, sequence.camera.height)

    def set_id(self, position: int) -> int:
        """The image set the frame at `position` belongs to (see slam.priors.sets)."""
        return self.sets.set_id(position)

    def depth(self, position: int, frame: Frame) -> Tensor | None:  # [1, H, W] float32, 0 = missing
        """The prior of the selected frame at `position`; `frame` must be `sequence.frame(position)`."""
        self._check_frame(position, frame)
        depth = self._depth(position, frame)
        if depth is None:
            return None
        return depth.to(device=frame.depth.device, dtype=torch.float32)

    @abstractmethod
    def _depth(self, position: int, frame: Frame) -> Tensor | None: ...

    @abstractmethod
    def describe(self) -> str:
        """One line for logs and run summaries."""

    def _check_frame(self, position: int, frame: Frame) -> None:
        self.sets.set_id(position)  # raises IndexError for a position outside the sequence
        expected = self.frame_indices[position]
        if frame.index != expected:
            raise DepthPriorError(
                f"depth prior asked for position {position} (dataset frame {expected}) "
                f"with frame {frame.index}"
            )
        height, width = frame.depth.shape[-2:]
        if (width, height) != self.resolution:
            raise DepthPriorError(
                f"frame {frame.index}: depth is {width}x{height}, the prior was opened for "
                f"{self.resolution[0]}x{self.resolution[1]}"
            )


class NoDepthPrior(DepthPrior):
    """Source "none": no depth at all; the SLAM loop initialises depth itself (constant, then photometric)."""

    def _depth(self, position: int, frame: Frame) -> None:
        return None

    def describe(self) -> str:
        return "none (no depth prior)"


def to_resolution(
    depth: np.ndarray, width: int, height: int, what: str
) -> np.ndarray:  # [h, w] -> [height, width] float32, 0 = missing
    """A depth map at the processing resolution: non-finite or negative values become 0 (missing), and a map
    of another size with the same aspect ratio is resized by nearest neighbour (0 stays missing, no depths
    blend across edges); another aspect ratio is an error naming `what` (the frame and file)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise DepthPriorError(f"{what}: expected a 2-D depth map, got shape {tuple(depth.shape)}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
    h, w = depth.shape
    check_resizable((w, h), (width, height), what)
    return resize_nearest(depth, width, height)


def check_resizable(size: tuple[int, int], resolution: tuple[int, int], what: str) -> None:
    """Raise unless a (width, height) map can be resized onto `resolution` (same aspect ratio within 1 %)."""
    (w, h), (width, height) = size, resolution
    if w < 1 or h < 1:
        raise DepthPriorError(f"{what} is empty ({w}x{h})")
    if abs((w / h) / (width / height) - 1.0) > ASPECT_TOLERANCE:
        raise DepthPriorError(
            f"{what} is {w}x{h}, the processing resolution is {width}x{height}: the aspect ratios "
            f"differ ({w / h:.3f} vs {width / height:.3f}), so the map cannot be resized onto the frame; "
            f"write it at {width}x{height} or another size of the same aspect ratio"
        )
