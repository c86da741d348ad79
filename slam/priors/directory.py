"""Source "dir:PATH": depth maps pre-computed by any model (DUSt3R, MASt3R, Depth Anything, ...).

Layout: one file per frame directly in PATH, named so that `DepthPriorConfig.file_pattern` matches the whole
name with the dataset's frame index (`Frame.index`, the number in the dataset's own file names) as group 1;
the default accepts any name with one number, e.g. `000012.npy`, `depth_12.png`, `frame000012.npy`.

- `.npy`: a 2-D float array [H, W] (or [H, W, 1]) in any unit (metres, or the model's own: a prior's scale
  and shift are estimated against the map anyway);
- `.png`: a single-channel 16-bit PNG, value / `png_depth_scale` (default 1000, i.e. millimetres).

Zero, negative, NaN and inf values (and 65535 in a PNG) mean "no depth here". Maps at another size than
the processing resolution are resized by nearest neighbour when the aspect ratio matches (within 1 %).

Checked when the prior is opened: the folder exists, no frame has two files, every selected frame has one,
and every file's size (read from its header) can be resized onto the frame. Checked when a frame is read:
the file decodes (16-bit PNG / 2-D npy) and has at least one valid pixel.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import Tensor

from slam.data.frames import DatasetError, Frame, Sequence, indexed_files, preview
from slam.data.images import image_size, read_depth
from slam.priors.base import DepthPrior, check_resizable, to_resolution
from slam.priors.config import DepthPriorConfig
from slam.priors.errors import DepthPriorError


class DirectoryDepthPrior(DepthPrior):
    def __init__(self, folder: Path, config: DepthPriorConfig, sequence: Sequence) -> None:
        super().__init__(config, sequence)
        self.folder = Path(folder)
        self.files = find_prior_files(self.folder, config.file_pattern, self.frame_indices)
        for index in self.frame_indices:
            path = self.files[index]
            try:
                size = image_size(path)
            except DatasetError as exc:
                raise DepthPriorError(f"frame {index}: depth prior {exc}") from None
            check_resizable(size, self.resolution, f"frame {index}: depth prior {path}")

    def _depth(self, position: int, frame: Frame) -> Tensor:  # [1, H, W] float32
        path = self.files[frame.index]
        try:
            raw = read_depth(path, self.config.png_depth_scale)
        except DatasetError as exc:
            raise DepthPriorError(f"frame {frame.index}: {exc}") from None
        depth = to_resolution(raw, *self.resolution, f"frame {frame.index}: depth prior {path}")
        if not (depth > 0).any():
            raise DepthPriorError(
                f"frame {frame.index}: depth prior {path} has no valid pixel "
                "(every value is zero, negative, NaN or inf)"
            )
        return torch.from_numpy(depth)[None]

    def describe(self) -> str:
        return f"dir:{self.folder} ({len(self.frame_indices)} frames)"


def find_prior_files(folder: Path, pattern: str, wanted: list[int]) -> dict[int, Path]:
    """The prior file of every dataset frame index in `wanted`, by index; errors name what is missing."""
    if not folder.is_dir():
        raise DepthPriorError(f"depth prior folder {folder} does not exist or is not a folder")
    try:
        found = indexed_files(folder, re.compile(pattern))
    except DatasetError as exc:
        raise DepthPriorError(f"depth priors: {exc}") from None
    missing = [i for i in wanted if i not in found]
    if missing:
        have = f"; it has files for frames {preview(sorted(found))}" if found else ""
        raise DepthPriorError(
            f"depth prior folder {folder}: no file for {len(missing)} of the {len(wanted)} selected frames "
            f"(dataset frame indices {preview(missing)}); expected one file per frame whose name matches "
            f"{pattern!r} with the frame index as group 1, e.g. {wanted[0]:06d}.npy or {wanted[0]:06d}.png"
            f"{have}"
        )
    return {i: found[i] for i in wanted}
