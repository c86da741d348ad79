"""Keyframe selection: overlap of the current view with each keyframe, best or random choice."""

from __future__ import annotations

import torch

from slam.keyframes import Keyframe, overlap_fraction, select_keyframes
from slam.render import Camera

CAMERA = Camera(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def keyframe_at(x: float) -> Keyframe:
    """A keyframe whose camera sits at (x, 0, 0) looking down +z (world-to-camera translates by -x)."""
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[0, 3] = -x
    return Keyframe(0, torch.zeros(3, 48, 64), torch.ones(1, 48, 64), None, w2c)


def wall_points() -> torch.Tensor:  # [M, 3] points of a wall 1 m ahead, seen by a camera at the origin
    u, v = torch.meshgrid(torch.linspace(0, 63, 16), torch.linspace(0, 47, 12), indexing="xy")
    x = (u.reshape(-1) - CAMERA.cx) / CAMERA.fx
    y = (v.reshape(-1) - CAMERA.cy) / CAMERA.fy
    return torch.stack([x, y, torch.ones_like(x)], dim=1).double()


def test_overlap_falls_as_the_camera_moves_away() -> None:
    points = wall_points()
    overlaps = [
        overlap_fraction(points, keyframe_at(x).world_to_camera, CAMERA) for x in (0.0, 0.3, 0.6, 5.0)
    ]
    assert overlaps[0] == 1.0 and overlaps[0] > overlaps[1] > overlaps[2] > 0 and overlaps[3] == 0.0


def test_best_takes_the_most_overlapping_and_random_draws_among_the_overlapping() -> None:
    # Keyframes 0..5 at growing distance from the current view; 6 sees nothing; 7 is the latest.
    keyframes = [keyframe_at(x) for x in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 5.0, 0.6)]
    points = wall_points()
    assert select_keyframes(keyframes, points, CAMERA, window=4, selection="best") == [7, 0, 1]
    draws = set()
    for seed in range(20):
        chosen = select_keyframes(keyframes, points, CAMERA, 4, "random", torch.Generator().manual_seed(seed))
        assert chosen[0] == 7 and len(chosen) == 3 and len(set(chosen)) == 3
        assert 6 not in chosen  # no overlap, never drawn
        draws.update(chosen[1:])
        again = select_keyframes(keyframes, points, CAMERA, 4, "random", torch.Generator().manual_seed(seed))
        assert again == chosen  # the system's seeded generator makes it reproducible
    assert draws == {0, 1, 2, 3, 4, 5}
    assert select_keyframes([], points, CAMERA, 4, "random") == []
