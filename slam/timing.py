"""Where a run's time goes: named sections of wall time, summed over frames (metrics.json "time_s").

Each stage reports its own seconds in its result (TrackingResult, MappingStats, FrameResult.sections); the
runner adds reading frames and checkpoints ("io") and the final evaluation and outputs ("evaluation").
On CUDA kernels run asynchronously, so a section may be billed for work queued by an earlier one.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

SECTIONS = (
    "tracking_render",  # render passes of tracking (with the Jacobian when analytic)
    "tracking_solve",  # residuals, normal equations, odometry term, start-pose choice
    "mapping_forward",  # mapping renders and losses
    "mapping_backward",
    "mapping_optimizer",  # Adam steps of the map, decoder and prior scales
    "densify_prune",  # finding missing pixels, adding, pruning and the map budget
    "keyframe_selection",  # keyframe decision and the overlap-based window
    "other",  # the rest of a frame: input checks, monocular priors, odometry reference
    "io",  # reading frames, checkpoints
    "evaluation",  # the final evaluation, renders and outputs
    "refine",  # the final map refinement
)


@dataclass
class Stopwatch:
    """Wall seconds summed over `timed()` blocks."""

    seconds: float = 0.0

    @contextmanager
    def timed(self) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds += time.perf_counter() - started


def add_sections(total: dict[str, float], part: dict[str, float]) -> dict[str, float]:
    """`total` with every section of `part` added (sections missing from either count as 0)."""
    names = [name for name in SECTIONS if name in total or name in part]
    return {name: total.get(name, 0.0) + part.get(name, 0.0) for name in names}
