"""Generated synthetic rooms for tests: one place that writes a `slam synth` scene into a temp folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from slam.synth import SynthConfig, write_scene


def synthetic_room(
    tmp_path_factory: pytest.TempPathFactory, name: str, frames: int, width: int, height: int
) -> Path:
    """A room of seed 0 with `frames` frames at width x height, in the Replica-with-semantics layout."""
    out = tmp_path_factory.mktemp(name)
    write_scene(
        out, SynthConfig(seed=0, frames=frames, resolution=(width, height)), overwrite=True, progress=False
    )
    return out
