"""slam.pipeline: tracking overlapped with mapping is reproducible, resumable at a flush, and tracks as
well as the sequential loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_slam_system import frames, make_system  # noqa: F401 - the module-scoped frames fixture

from slam.data import Frame
from slam.metrics.ate import ate
from slam.pipeline import FramePipeline


def run(  # noqa: ANN201
    views: list[Frame], concurrent: bool, flush_after: int | None = None, system=None, lag: int = 1  # noqa: ANN001
):
    system = system or make_system()
    pipeline = FramePipeline(system, concurrent, lag)
    results = []
    try:
        for i, frame in enumerate(views):
            results += pipeline.push(frame)
            if flush_after is not None and i + 1 == flush_after:
                results += pipeline.flush()
        results += pipeline.flush()
    finally:
        pipeline.close()
    return system, results


def positions(system) -> np.ndarray:  # noqa: ANN001
    return system.trajectory().positions


@pytest.mark.parametrize("lag", [1, 3])
def test_concurrent_runs_are_reproducible_and_track_like_sequential_ones(frames, lag):  # noqa: F811
    first, results = run(frames, concurrent=True, lag=lag)
    second, _ = run(frames, concurrent=True, lag=lag)
    sequential, _ = run(frames, concurrent=False)
    assert [r.index for r in results] == [f.index for f in frames]  # every frame, in order, once
    np.testing.assert_array_equal(positions(first), positions(second))
    gt = np.stack([f.pose.numpy()[:3, 3] for f in frames])
    concurrent_ate = ate(positions(first), gt, "se3").rmse_m
    sequential_ate = ate(positions(sequential), gt, "se3").rmse_m
    assert concurrent_ate < max(2.0 * sequential_ate, 0.005), (concurrent_ate, sequential_ate)
    assert not np.array_equal(positions(first), positions(sequential))  # tracking saw an older map


def test_a_flushed_concurrent_run_resumes_exactly(frames):  # noqa: F811
    whole, _ = run(frames, concurrent=True, flush_after=5)
    head, _ = run(frames[:5], concurrent=True)
    restored = make_system()
    restored.load_state_dict(head.state_dict())
    tail, _ = run(frames[5:], concurrent=True, system=restored)
    np.testing.assert_array_equal(positions(whole), positions(tail))
    for name, value in whole.map.params.items():
        assert torch.equal(value, tail.map.params[name]), name


def test_monocular_systems_stay_sequential(frames):  # noqa: F811
    system = make_system(changes={"mode": "mono"})
    pipeline = FramePipeline(system, concurrent=True)
    assert not pipeline.concurrent
    pipeline.close()


@pytest.mark.parametrize("concurrent", [False, True])
def test_a_failed_frame_stops_the_pipeline_with_the_error(frames, concurrent):  # noqa: F811
    system = make_system()
    pipeline = FramePipeline(system, concurrent)
    broken = Frame(99, 9.9, frames[2].color, torch.zeros_like(frames[2].depth), None, None)
    try:
        pipeline.push(frames[0])
        pipeline.push(frames[1])
        with pytest.raises(Exception, match="no valid pixel"):
            pipeline.push(broken)
            pipeline.flush()
    finally:
        pipeline.close()
