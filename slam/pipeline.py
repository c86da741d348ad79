"""The frame loop's two modes: sequential, and tracking on one core while mapping runs on another.

    pipeline = FramePipeline(system, concurrent=True)
    for frame in frames:
        for result in pipeline.push(frame):   # results arrive one frame late in concurrent mode
            ...
    results = pipeline.flush()               # before a checkpoint and at the end

Concurrent (as PTAM / ORB-SLAM / MonoGS split them): while this thread densifies and maps frame t-1
(`SlamSystem.finish_frame`), a worker thread tracks frame t (`SlamSystem.track_frame`) against a snapshot
of the map taken before that mapping started, i.e. the map after frame t-2. The schedule does not depend on
thread timing, so concurrent runs are reproducible too, though not equal to sequential ones: tracking sees
the map one frame later. The frame after the first and every frame after a `flush` are tracked against the
current map (nothing to overlap with). Each thread runs torch with half the process's threads (at least 1).
Monocular runs stay sequential: aligning the depth prior reads the live map.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait

import torch

from slam.data import Frame
from slam.system import FrameResult, PendingFrame, SlamSystem
from slam.tracking import FrozenMap


class FramePipeline:
    """Feeds frames to a SlamSystem, sequentially or with tracking and mapping overlapped."""

    def __init__(self, system: SlamSystem, concurrent: bool) -> None:
        self.system = system
        self.concurrent = concurrent and not system.mono
        self.pending: PendingFrame | None = None
        self.executor: ThreadPoolExecutor | None = None
        if self.concurrent:
            threads = max(1, torch.get_num_threads() // 2)
            torch.set_num_threads(threads)  # this thread maps, the worker tracks
            self.executor = ThreadPoolExecutor(
                1, thread_name_prefix="tracker", initializer=torch.set_num_threads, initargs=(threads,)
            )

    def push(self, frame: Frame) -> list[FrameResult]:
        """Process `frame` as far as the mode allows; returns the results completed by this call."""
        system = self.system
        if not self.concurrent:
            return [system.process(frame)]
        if self.pending is None or self.pending.position == 0:
            done = self.flush()
            self.pending = system.track_frame(frame)
            return done
        snapshot = FrozenMap.snapshot(system.map.params)  # the map after frame t-2
        tracked = self.executor.submit(system.track_frame, frame, snapshot)
        previous, self.pending = self.pending, None
        try:
            done = [system.finish_frame(previous)]
        except BaseException:
            wait([tracked])  # the run stops here: let the tracker end before the error propagates
            raise
        self.pending = tracked.result()  # raises the tracker's error if it failed
        return done

    def flush(self) -> list[FrameResult]:
        """Finish the frame still in flight (concurrent mode), so the system is at a frame boundary."""
        if self.pending is None:
            return []
        pending, self.pending = self.pending, None
        return [self.system.finish_frame(pending)]

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True)
