"""The frame loop's two modes: sequential, and tracking on one core while mapping runs on another.

    pipeline = FramePipeline(system, concurrent=True)
    for frame in frames:
        for result in pipeline.push(frame):   # concurrent: results arrive up to `lag` frames late
            ...
    results = pipeline.flush()               # before a checkpoint and at the end

Concurrent (as PTAM / ORB-SLAM / MonoGS split them): a worker thread tracks the frames in order
(`SlamSystem.track_frame`) while this thread densifies and maps them (`SlamSystem.finish_frame`), at most
`lag` frames behind. Frame t is tracked against a snapshot of the map taken when frame t was pushed, which
is the map after frame t - lag - 1 was mapped. The schedule does not depend on thread timing: concurrent
runs are reproducible too, though not equal to sequential ones (tracking sees an older map). The first
frame, and the frames after a `flush`, start from the current map. Each thread runs torch with half the
process's threads (at least 1). Monocular runs stay sequential: aligning the depth prior reads the live map.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor, wait

import torch

from slam.data import Frame
from slam.system import FrameResult, PendingFrame, SlamSystem
from slam.tracking import FrozenMap

DEFAULT_LAG = 1
"""Frames the tracker may run ahead of the mapper. A lag of 3 (a keyframe round overlapping the tracking of
all frames up to the next keyframe) measured no faster than 1 on the synthetic room (docs/results.md): the
two threads contend for the GIL in torch's Python-level work, and 1 keeps tracking's map the freshest."""


class FramePipeline:
    """Feeds frames to a SlamSystem, sequentially or with tracking and mapping overlapped."""

    def __init__(self, system: SlamSystem, concurrent: bool, lag: int = DEFAULT_LAG) -> None:
        if lag < 1:
            raise ValueError(f"lag must be >= 1, got {lag}")
        self.system = system
        self.concurrent = concurrent and not system.mono
        self.lag = lag
        self.tracked: deque[Future[PendingFrame]] = deque()
        self.executor: ThreadPoolExecutor | None = None
        self.threads_before = torch.get_num_threads()
        if self.concurrent:
            threads = max(1, self.threads_before // 2)
            torch.set_num_threads(threads)  # this thread maps, the worker tracks
            self.executor = ThreadPoolExecutor(
                1, thread_name_prefix="tracker", initializer=torch.set_num_threads, initargs=(threads,)
            )

    def push(self, frame: Frame) -> list[FrameResult]:
        """Process `frame` as far as the mode allows; returns the results completed by this call."""
        system = self.system
        if not self.concurrent or system.frames_processed == 0:
            return [system.process(frame)]  # sequential, or the first frame: tracking needs its map
        snapshot = FrozenMap.snapshot(system.map.params)
        self.tracked.append(self.executor.submit(system.track_frame, frame, snapshot))
        return self._finish(keep=self.lag)

    def flush(self) -> list[FrameResult]:
        """Finish the frames in flight, so the system is at a frame boundary (before a checkpoint)."""
        return self._finish(keep=0)

    def _finish(self, keep: int) -> list[FrameResult]:
        done = []
        try:
            while len(self.tracked) > keep:
                done.append(self.system.finish_frame(self.tracked.popleft().result()))
        except BaseException:
            for future in self.tracked:  # the run stops: no further frame is tracked
                future.cancel()
            wait(self.tracked)
            self.tracked.clear()
            raise
        return done

    def close(self) -> None:
        """Stop the worker and give this thread its torch thread count back."""
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            torch.set_num_threads(self.threads_before)
