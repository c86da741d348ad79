"""Depth priors of the monocular mode (paper III-C) and their correction against the map.

    from slam.priors import DepthPriorConfig, open_depth_prior, fit_scale_shift, ScaleShift

    prior = open_depth_prior(DepthPriorConfig(source="dir:priors/room0"), sequence, seed=0)
    depth = prior.depth(position, sequence.frame(position))   # [1, H, W] float32, 0 = missing; None: no prior
    fit = fit_scale_shift(depth, rendered_depth, silhouette[0] > 0.99)
    align = ScaleShift.from_fit(fit)                           # optimised with the map:
    loss = (align(depth) - rendered_depth).abs()[mask].mean() + weight * align.regularizer()

Sources: "none" (slam.priors.base), "simulated" (slam.priors.simulated), "dir:PATH"
(slam.priors.directory), "dust3r" (slam.priors.adapter); image sets in slam.priors.sets.
"""

from __future__ import annotations

from pathlib import Path

import torch

from slam.data.frames import Sequence
from slam.priors.adapter import ADAPTERS, DepthModel, Dust3rModel, ModelDepthPrior, load_dust3r
from slam.priors.alignment import ScaleShift, ScaleShiftFit, fit_scale_shift
from slam.priors.base import DepthPrior, NoDepthPrior
from slam.priors.config import ADAPTER_NAMES, DepthPriorConfig, PriorSource, parse_source
from slam.priors.directory import DirectoryDepthPrior
from slam.priors.errors import DepthPriorConfigError, DepthPriorError
from slam.priors.sets import ImageSets
from slam.priors.simulated import SetDistortion, SimulatedDepthPrior

__all__ = [
    "ADAPTERS",
    "ADAPTER_NAMES",
    "DepthModel",
    "DepthPrior",
    "DepthPriorConfig",
    "DepthPriorConfigError",
    "DepthPriorError",
    "DirectoryDepthPrior",
    "Dust3rModel",
    "ImageSets",
    "ModelDepthPrior",
    "NoDepthPrior",
    "PriorSource",
    "ScaleShift",
    "ScaleShiftFit",
    "SetDistortion",
    "SimulatedDepthPrior",
    "fit_scale_shift",
    "load_dust3r",
    "open_depth_prior",
    "parse_source",
]


def open_depth_prior(
    config: DepthPriorConfig,
    sequence: Sequence,
    seed: int = 0,
    *,
    device: torch.device | str = "cpu",
    model: DepthModel | None = None,
) -> DepthPrior:
    """The depth prior of `config.source` for the selected frames of `sequence`, validated up front.

    seed: the simulated prior's seed (the run's seed). device: where an adapter's model runs (its depths
    are returned on the device of the frame passed to `depth`). model: a `DepthModel` to use for an adapter
    source instead of loading the checkpoint (another model from Python, or a test double).
    """
    source = parse_source(config.source)
    if model is not None and source.kind not in ADAPTERS:
        raise DepthPriorError(f"a model was given, but depth prior source {config.source!r} runs no model")
    if source.kind == "none":
        return NoDepthPrior(config, sequence)
    if source.kind == "simulated":
        return SimulatedDepthPrior(config, sequence, seed)
    if source.kind == "dir":
        return DirectoryDepthPrior(Path(source.path).expanduser(), config, sequence)
    return ModelDepthPrior(
        model if model is not None else ADAPTERS[source.kind](config, device), config, sequence, source.kind
    )
