"""Model adapters: run a multi-view depth model on every image set of the sequence (paper: DUSt3R).

`ModelDepthPrior` asks a `DepthModel` for the depths of a whole image set the first time one of its frames
is requested and keeps the few sets in flight (the sets of one block are interleaved). Any object with
`predict(images) -> depths` is a `DepthModel`, so other models plug in from Python.

`Dust3rModel` wraps the dust3r package (https://github.com/naver/dust3r, not on PyPI): it is imported only
when this source is used, loads a user-given local checkpoint (never a download), runs the network on all
ordered pairs of the set, fuses them with DUSt3R's global alignment (more than two views) or its pair viewer
(two views; a single view is paired with itself) and keeps only the depth maps, as the paper does.
"""

from __future__ import annotations

import copy
import importlib
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from slam.data.frames import Frame, Sequence
from slam.priors.base import DepthPrior, to_resolution
from slam.priors.config import DepthPriorConfig
from slam.priors.errors import DepthPriorError

_DUST3R_HINT = (
    "install it from https://github.com/naver/dust3r (it is not on PyPI: clone it with --recursive and put "
    "the clone on PYTHONPATH), or run a model elsewhere and use --depth-prior dir:PATH"
)


class DepthModel(Protocol):
    def predict(self, images: list[Tensor]) -> list[Tensor]:
        """Depth maps of one image set: images [3, H, W] float32 in [0, 1] -> one [h, w] map per image, in
        the same order, any positive unit, 0 or non-finite where unknown. h x w may differ from H x W when
        the aspect ratio is the same."""
        ...


class ModelDepthPrior(DepthPrior):
    """Source <adapter>: depth from a `DepthModel` run on each image set."""

    def __init__(self, model: DepthModel, config: DepthPriorConfig, sequence: Sequence, name: str) -> None:
        super().__init__(config, sequence)
        self.model = model
        self.name = name
        self.sequence = sequence
        # Frames come in order and the set_skip sets of a block interleave, so all of them stay in use until
        # the block's last frames; one more covers the step into the next block. Frames asked again after
        # their set was dropped (old keyframes) cost a new model run: callers keep those depths themselves.
        self._capacity = config.set_skip + 1
        self._cache: OrderedDict[int, dict[int, Tensor]] = OrderedDict()

    def _depth(self, position: int, frame: Frame) -> Tensor:  # [1, H, W] float32
        set_id = self.set_id(position)
        if set_id not in self._cache:
            self._cache[set_id] = self._predict_set(set_id, position, frame)
            while len(self._cache) > self._capacity:
                self._cache.popitem(last=False)
        self._cache.move_to_end(set_id)
        return self._cache[set_id][position]

    def _predict_set(self, set_id: int, position: int, frame: Frame) -> dict[int, Tensor]:
        members = self.sets.members(set_id)
        frames = {p: frame if p == position else self.sequence.frame(p) for p in members}
        with torch.no_grad():
            depths = self.model.predict([frames[p].color for p in members])
        if len(depths) != len(members):
            raise DepthPriorError(
                f"{self.name}: the model returned {len(depths)} depth maps for the {len(members)} frames of "
                f"image set {set_id} (dataset frames {[frames[p].index for p in members]})"
            )
        out = {}
        for p, depth in zip(members, depths, strict=True):
            what = f"frame {frames[p].index}: {self.name} depth"
            array = torch.as_tensor(depth).detach().float().cpu().numpy()
            array = to_resolution(array, *self.resolution, what)
            if not (array > 0).any():
                raise DepthPriorError(f"{what} has no valid pixel")
            out[p] = torch.from_numpy(array)[None]
        return out

    def describe(self) -> str:
        return f"{self.name} (sets of {self.config.set_size} frames {self.config.set_skip} apart)"


class Dust3rModel:
    """DUSt3R as a `DepthModel` (see the module docs)."""

    def __init__(
        self,
        network: torch.nn.Module,
        modules: dict[str, ModuleType],
        resolution: int,
        align_iterations: int,
        device: torch.device | str,
    ) -> None:
        self.network = network
        self.modules = modules
        self.resolution = resolution
        self.align_iterations = align_iterations
        self.device = device

    def predict(self, images: list[Tensor]) -> list[Tensor]:
        views = [self._view(image, i) for i, image in enumerate(images)]
        if len(views) == 1:
            twin = copy.deepcopy(views[0])
            twin.update(idx=1, instance="1")
            views.append(twin)
        pairs_module = self.modules["dust3r.image_pairs"]
        inference_module = self.modules["dust3r.inference"]
        cloud_opt = self.modules["dust3r.cloud_opt"]
        pairs = pairs_module.make_pairs(views, scene_graph="complete", prefilter=None, symmetrize=True)
        output = inference_module.inference(pairs, self.network, self.device, batch_size=1, verbose=False)
        modes = cloud_opt.GlobalAlignerMode
        mode = modes.PointCloudOptimizer if len(views) > 2 else modes.PairViewer
        with torch.enable_grad():
            scene = cloud_opt.global_aligner(output, device=self.device, mode=mode)
            if mode == modes.PointCloudOptimizer and self.align_iterations > 0:
                scene.compute_global_alignment(
                    init="mst", niter=self.align_iterations, schedule="cosine", lr=0.01
                )
        depths = [d.detach().float().cpu() for d in scene.get_depthmaps()]
        return depths[: len(images)]

    def _view(self, image: Tensor, index: int) -> dict:
        """DUSt3R's input record of one image: long side `resolution`, both sides multiples of 16 (resized,
        not cropped, so the depth maps cover the whole frame), values in [-1, 1]."""
        height, width = image.shape[-2:]
        factor = self.resolution / max(width, height)
        size = (_multiple_of_16(height * factor), _multiple_of_16(width * factor))
        resized = F.interpolate(
            image[None].float(), size=size, mode="bilinear", align_corners=False, antialias=True
        )
        return {
            "img": (resized.clamp(0.0, 1.0) - 0.5) / 0.5,  # [1, 3, h, w]
            "true_shape": np.int32([size]),
            "idx": index,
            "instance": str(index),
        }


def load_dust3r(config: DepthPriorConfig, device: torch.device | str = "cpu") -> Dust3rModel:
    """The DUSt3R network of `config.checkpoint`; errors say when the checkpoint or the package is missing."""
    if config.checkpoint is None:
        raise DepthPriorError(
            "depth prior source 'dust3r' needs a checkpoint: set mono.prior.checkpoint to a local DUSt3R "
            "checkpoint (a .pth file such as DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth, or a Hugging Face "
            "model folder); weights are never downloaded"
        )
    checkpoint = Path(config.checkpoint).expanduser()
    if not checkpoint.exists():
        raise DepthPriorError(f"DUSt3R checkpoint {checkpoint} does not exist")
    modules = import_modules(
        "dust3r", ("dust3r.model", "dust3r.inference", "dust3r.image_pairs", "dust3r.cloud_opt"), _DUST3R_HINT
    )
    try:
        network = modules["dust3r.model"].AsymmetricCroCo3DStereo.from_pretrained(str(checkpoint))
    except Exception as exc:  # torch.load / the Hub mixin raise many kinds; all mean "unusable checkpoint"
        raise DepthPriorError(f"cannot load the DUSt3R checkpoint {checkpoint}: {exc}") from exc
    return Dust3rModel(
        network.to(device).eval(), modules, config.model_resolution, config.align_iterations, device
    )


def import_modules(package: str, names: tuple[str, ...], hint: str) -> dict[str, ModuleType]:
    """Import an optional package's modules on first use, with an install hint when it is missing."""
    try:
        return {name: importlib.import_module(name) for name in names}
    except ImportError as exc:
        raise DepthPriorError(
            f"depth prior source {package!r} needs the {package} package, which cannot be imported "
            f"({exc}); {hint}"
        ) from exc


def _multiple_of_16(length: float) -> int:
    return max(16, int(round(length / 16)) * 16)


ADAPTERS: dict[str, Callable[[DepthPriorConfig, torch.device | str], DepthModel]] = {"dust3r": load_dust3r}
"""Loaders of the model of each adapter source name (slam.priors.config.ADAPTER_NAMES)."""
