"""Image sets of the geometric prior (paper III-C): which selected frames a multi-view model sees together.

The paper samples S frames with a skip of delta frames, {I_i | i = i0 + delta (s - 1), s = 1..S}. Here the
selected frames (positions 0..N-1 of a `Sequence`, so `--frames` slicing and steps apply first) are cut into
blocks of S * delta consecutive positions; block b holds delta interleaved sets

    {b S delta + r + delta s  |  s = 0..S-1},   r = 0..delta-1,

so every frame belongs to exactly one set and each set spans (S - 1) delta positions. A last, shorter block
of m < S delta positions uses the skip ceil(m / S) instead of delta, which keeps its sets S frames large
(only the last set of the sequence can be smaller). Set ids count up block by block: block b's sets are
b delta + r.

Example, S = 4, delta = 5, N = 27: sets 0..4 are {0, 5, 10, 15}, {1, 6, 11, 16}, ..., {4, 9, 14, 19};
the last block holds 7 positions (20..26), skip 2: set 5 = {20, 22, 24, 26}, set 6 = {21, 23, 25}.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ImageSets:
    """The image sets of `count` selected frames, `size` (S) frames each, `skip` (delta) positions apart."""

    count: int
    size: int
    skip: int

    def __post_init__(self) -> None:
        for name in ("count", "size", "skip"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ImageSets.{name} must be a positive integer, got {value!r}")

    @property
    def block_length(self) -> int:
        return self.size * self.skip

    def __len__(self) -> int:
        full, rest = divmod(self.count, self.block_length)
        return full * self.skip + (math.ceil(rest / self.size) if rest else 0)

    def set_id(self, position: int) -> int:
        """The id of the set holding the frame at `position` (0 <= position < count)."""
        self._check_position(position)
        block, offset = divmod(position, self.block_length)
        return block * self.skip + offset % self._block_skip(block)

    def members(self, set_id: int) -> tuple[int, ...]:
        """Positions of the frames of set `set_id`, ascending."""
        if not 0 <= set_id < len(self):
            raise IndexError(f"image set {set_id} out of range: {self.count} frames form {len(self)} sets")
        block, r = divmod(set_id, self.skip)
        start = block * self.block_length
        end = min(start + self.block_length, self.count)
        step = self._block_skip(block)
        return tuple(p for p in range(start + r, end, step)[: self.size])

    def _block_skip(self, block: int) -> int:
        remaining = self.count - block * self.block_length
        if remaining >= self.block_length:
            return self.skip
        return math.ceil(remaining / self.size)

    def _check_position(self, position: int) -> None:
        if isinstance(position, bool) or not isinstance(position, int) or not 0 <= position < self.count:
            raise IndexError(f"frame position {position!r} out of range: there are {self.count} frames")
