"""The Gaussian map: per-Gaussian parameters and an Adam optimiser that survives densification and pruning.

Parameters (isotropic, view-independent Gaussians, as SplaTAM and Hier-SLAM):

    means           [N, 3]    centre in the world frame (metres)
    log_radii       [N]       log of the isotropic radius (metres)
    opacity_logits  [N]       opacity = sigmoid(logit)
    colors          [N, 3]    RGB stored as raw values, kept in [0, 1] by clamping after every step (SplaTAM
                              optimises raw values too; a clamp keeps renders in range without the vanishing
                              gradients a sigmoid has near 0 and 1)
    embeddings      [N, dim]  semantic embedding (logits of the codec, see SemanticCodec.code_vectors);
                              dim = 0 without semantics

Adam keeps per-row moments (exp_avg, exp_avg_sq): `add` appends zero moments for the new rows and `remove`
drops the rows of the removed Gaussians, so every surviving Gaussian keeps exactly its own optimiser state.
With `sparse=True` the optimiser is `slam.optim.SelectiveAdam`: a step updates only the Gaussians whose
gradient is non-zero (those the view touched), and a per-row step counter (new rows at 0) joins the moments
as row-aligned state.

Besides the parameters every Gaussian has an anchor [N] int64 (not optimised): the trajectory position of
the frame whose densification created it, so that a loop closure (slam.loops) moves it rigidly with the
correction of that frame's keyframe. New Gaussians start anchored to position 0 until `anchor_newest`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from slam.optim import SelectiveAdam, dense_adam_state
from slam.render import Camera, RenderOutput, render

PARAM_NAMES = ("means", "log_radii", "opacity_logits", "colors", "embeddings")
BYTES_PER_FLOAT = 4  # parameters are float32


@dataclass(frozen=True)
class LearningRates:
    """Adam learning rate per parameter tensor."""

    means: float
    log_radii: float
    opacity_logits: float
    colors: float
    embeddings: float


class GaussianMap:
    """Per-Gaussian parameters (leaf tensors requiring grad) and their Adam optimiser (dense torch Adam, or
    `SelectiveAdam` with `sparse`: only the Gaussians with a gradient are stepped)."""

    def __init__(
        self,
        dim: int,
        learning_rates: LearningRates,
        device: torch.device | str = "cpu",
        *,
        sparse: bool = False,
    ) -> None:
        if dim < 0:
            raise ValueError(f"GaussianMap: embedding dimension must be >= 0, got {dim}")
        self.dim = dim
        self.sparse = sparse
        self.learning_rates = learning_rates
        self.device = torch.device(device)
        empty = {
            "means": torch.zeros(0, 3),
            "log_radii": torch.zeros(0),
            "opacity_logits": torch.zeros(0),
            "colors": torch.zeros(0, 3),
            "embeddings": torch.zeros(0, dim),
        }
        self.params: dict[str, Tensor] = {
            name: value.to(self.device).requires_grad_(True) for name, value in empty.items()
        }
        self.anchors = torch.zeros(0, dtype=torch.int64, device=self.device)  # [N] trajectory positions
        groups = [
            {"params": [self.params[name]], "lr": getattr(learning_rates, name), "name": name}
            for name in self._optimised()
        ]
        eps = 1e-15  # as 3DGS/SplaTAM: the gradients of single Gaussians are tiny
        self.optimizer: torch.optim.Optimizer = (
            SelectiveAdam(groups, lr=learning_rates.means, eps=eps)
            if sparse
            else torch.optim.Adam(groups, lr=learning_rates.means, eps=eps)
        )

    def _optimised(self) -> tuple[str, ...]:
        return PARAM_NAMES if self.dim > 0 else PARAM_NAMES[:-1]

    # ----- access ------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def means(self) -> Tensor:
        return self.params["means"]

    @property
    def radii(self) -> Tensor:  # [N] detached
        return torch.exp(self.params["log_radii"].detach())

    @property
    def opacities(self) -> Tensor:  # [N] detached
        return torch.sigmoid(self.params["opacity_logits"].detach())

    def render(
        self, camera: Camera, world_to_camera: Tensor, *, semantics: bool, backend: str = "auto"
    ) -> RenderOutput:
        """Colour, depth, silhouette (and the embedding if `semantics`) in one differentiable pass."""
        p = self.params
        features = p["embeddings"] if semantics and self.dim > 0 else None
        return render(
            p["means"], p["log_radii"], p["opacity_logits"], p["colors"], camera,
            world_to_camera.to(p["means"]), features, backend=backend,
        )  # fmt: skip

    def detached(self) -> dict[str, Tensor]:
        """Parameters without autograd history, e.g. for tracking against a frozen map."""
        return {name: value.detach() for name, value in self.params.items()}

    # ----- optimisation ------------------------------------------------------------------------------------
    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def step(self) -> None:
        self.optimizer.step()
        with torch.no_grad():
            self.params["colors"].clamp_(0.0, 1.0)

    # ----- structure changes -------------------------------------------------------------------------------
    def add(self, new: dict[str, Tensor]) -> None:
        """Append Gaussians (a row per Gaussian in every parameter); their Adam moments (and, sparse, step
        counts) start at zero, their anchors at 0."""
        count = _check_rows(new, self.dim)
        if count == 0:
            return
        self._rebuild(
            lambda old, name: torch.cat([old, new[name].to(old)], dim=0),
            lambda moment, name: torch.cat([moment, moment.new_zeros((count, *moment.shape[1:]))]),
        )
        self.anchors = torch.cat([self.anchors, self.anchors.new_zeros(count)])

    def anchor_newest(self, count: int, anchor: int) -> None:
        """Anchor the last `count` Gaussians (those just added) to trajectory position `anchor`."""
        if count > 0:
            self.anchors[len(self) - count :] = anchor

    def move_means(self, means: Tensor) -> None:  # [N, 3]
        """Replace the centres in place (a loop correction); the optimiser state stays with its rows."""
        if means.shape != self.means.shape:
            raise ValueError(
                f"GaussianMap.move_means needs shape {list(self.means.shape)}, got {list(means.shape)}"
            )
        with torch.no_grad():
            self.params["means"].copy_(means)

    def remove(self, mask: Tensor) -> None:  # [N] bool, True = remove
        """Drop Gaussians and exactly their rows of the optimiser state."""
        if mask.shape != (len(self),) or mask.dtype != torch.bool:
            raise ValueError(
                f"GaussianMap.remove needs a bool mask of shape [{len(self)}], got "
                f"{mask.dtype} {list(mask.shape)}"
            )
        if not bool(mask.any()):
            return
        keep = ~mask.to(self.device)
        self._rebuild(lambda old, _name: old[keep], lambda moment, _name: moment[keep])
        self.anchors = self.anchors[keep]

    def _rebuild(
        self, change_param: Callable[[Tensor, str], Tensor], change_moment: Callable[[Tensor, str], Tensor]
    ) -> None:
        for name in PARAM_NAMES:
            old = self.params[name]
            fresh = change_param(old.detach(), name).contiguous().requires_grad_(True)
            self.params[name] = fresh
            group = self._group(name)
            if group is None:
                continue
            state = self.optimizer.state.pop(old, None)
            group["params"] = [fresh]
            if state:
                for key, value in state.items():
                    if value.dim() > 0:  # row-aligned: the moments, and SelectiveAdam's per-row steps [N]
                        state[key] = change_moment(value, name).contiguous()
                self.optimizer.state[fresh] = state

    def _group(self, name: str) -> dict | None:
        for group in self.optimizer.param_groups:
            if group["name"] == name:
                return group
        return None

    def enforce_budget(self, max_gaussians: int | None) -> int:
        """Remove the lowest-opacity Gaussians beyond `max_gaussians` (ties: the older ones stay); returns
        how many were removed. Opacity ranks how much a Gaussian contributes to any render, so the map keeps
        what it shows most."""
        excess = len(self) - (max_gaussians if max_gaussians is not None else len(self))
        if excess <= 0:
            return 0
        order = torch.argsort(self.opacities, stable=True)
        mask = torch.zeros(len(self), dtype=torch.bool, device=self.device)
        mask[order[:excess]] = True
        self.remove(mask)
        return excess

    # ----- memory ------------------------------------------------------------------------------------------
    def bytes_per_gaussian(self) -> tuple[int, int]:
        """(all parameters, the semantic embedding alone) in bytes per Gaussian, float32."""
        total = (3 + 1 + 1 + 3 + self.dim) * BYTES_PER_FLOAT
        return total, self.dim * BYTES_PER_FLOAT

    def num_params_bytes(self) -> tuple[int, int]:
        """(all per-Gaussian parameters, the semantic embeddings alone) of the whole map in bytes."""
        total, semantic = self.bytes_per_gaussian()
        return total * len(self), semantic * len(self)

    # ----- checkpoints -------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Parameters, anchors and optimiser state (sparse: per-row "step" tensors [N] instead of scalars)."""
        return {
            "dim": self.dim,
            "params": {name: value.detach().clone() for name, value in self.params.items()},
            "anchors": self.anchors.clone(),
            # A deep copy: Optimizer.state_dict() returns the live moment tensors, which later steps mutate.
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore `state_dict()` exactly; a dense checkpoint also loads into a sparse map (every row then
        counts the dense steps), a sparse one into a dense map only where all rows took the same steps. A
        checkpoint without anchors (before loop closure) anchors every Gaussian to position 0."""
        if state["dim"] != self.dim:
            raise ValueError(f"checkpoint map has embedding dimension {state['dim']}, this map {self.dim}")
        count = _check_rows(state["params"], self.dim)
        anchors = state.get("anchors")
        if anchors is None:
            anchors = torch.zeros(count, dtype=torch.int64)
        if tuple(anchors.shape) != (count,):
            raise ValueError(f"checkpoint map has {count} Gaussians but {len(anchors)} anchors")
        self.anchors = anchors.to(self.device, torch.int64).clone()
        for name in PARAM_NAMES:
            self.params[name] = state["params"][name].to(self.device).clone().requires_grad_(True)
            group = self._group(name)
            if group is not None:
                group["params"] = [self.params[name]]
        saved = copy.deepcopy(state["optimizer"])
        if not self.sparse:
            saved = dense_adam_state(saved)
        # Hyper-parameters this optimiser needs but the checkpoint's kind lacks (dense <-> sparse) keep
        # their current values; everything the checkpoint has wins.
        saved["param_groups"] = [
            {**{k: v for k, v in current.items() if k != "params"}, **group}
            for current, group in zip(self.optimizer.param_groups, saved["param_groups"], strict=True)
        ]
        self.optimizer.state.clear()
        self.optimizer.load_state_dict(saved)


def _check_rows(params: dict[str, Tensor], dim: int) -> int:
    """Every parameter present with the right trailing shape and one common row count (returned)."""
    missing = [name for name in PARAM_NAMES if name not in params]
    if missing:
        raise ValueError(f"Gaussian parameters missing: {', '.join(missing)}")
    count = int(params["means"].shape[0])
    trailing = {"means": (3,), "log_radii": (), "opacity_logits": (), "colors": (3,), "embeddings": (dim,)}
    for name, shape in trailing.items():
        if tuple(params[name].shape) != (count, *shape):
            raise ValueError(
                f"Gaussian parameter {name} has shape {list(params[name].shape)}, expected {[count, *shape]}"
            )
    return count


def gaussians_from_pixels(
    color: Tensor,  # [3, H, W]
    depth: Tensor,  # [1, H, W] metres, 0 = invalid
    camera_to_world: Tensor,  # [4, 4]
    camera: Camera,
    mask: Tensor,  # [H, W] bool: pixels that may receive a Gaussian
    *,
    pixel_stride: int,
    radius_scale: float,
    initial_opacity: float,
    embedding_image: Tensor,  # [dim, H, W] initial embedding per pixel (dim may be 0)
    edge_radius_scale: float = 1.0,
    edge_depth_jump: float = 0.05,
) -> dict[str, Tensor]:
    """One Gaussian per selected pixel on the stride grid: back-projected centre, colour of the pixel,
    radius = radius_scale * pixel_stride * depth / focal (the pixel block's footprint), times
    `edge_radius_scale` on the near side of a depth edge (`foreground_edges` with `edge_depth_jump`)."""
    height, width = depth.shape[-2:]
    grid = torch.zeros(height, width, dtype=torch.bool, device=depth.device)
    grid[::pixel_stride, ::pixel_stride] = True
    use = mask & grid & (depth[0] > 0)
    rows, cols = torch.nonzero(use, as_tuple=True)
    z = depth[0, rows, cols]
    x = (cols.to(z.dtype) - camera.cx) / camera.fx * z
    y = (rows.to(z.dtype) - camera.cy) / camera.fy * z
    points_cam = torch.stack([x, y, z], dim=1)
    c2w = camera_to_world.to(z.dtype)
    means = points_cam @ c2w[:3, :3].T + c2w[:3, 3]
    focal = 0.5 * (camera.fx + camera.fy)
    radii = radius_scale * pixel_stride * z / focal
    if edge_radius_scale != 1.0:
        edges = foreground_edges(depth, edge_depth_jump)[rows, cols]
        radii = torch.where(edges, radii * edge_radius_scale, radii)
    embeddings = embedding_image[:, rows, cols].T
    return {
        "means": means,
        "log_radii": torch.log(radii),
        "opacity_logits": torch.full_like(z, math.log(initial_opacity / (1.0 - initial_opacity))),
        "colors": color[:, rows, cols].T.clamp(0.0, 1.0),
        "embeddings": embeddings.contiguous(),
    }


def foreground_edges(depth: Tensor, relative_jump: float) -> Tensor:  # [1, H, W] metres -> [H, W] bool
    """Valid pixels with a 3x3 neighbour farther away by more than `relative_jump` x their depth: the near
    side of a depth discontinuity. A Gaussian there spills its depth onto the far side's pixels (at one pixel
    from the centre a radius of 0.75 px still weighs exp(-0.5 / 0.75**2) = 0.41), so it starts smaller."""
    farthest = F.max_pool2d(depth[None], kernel_size=3, stride=1, padding=1)[0, 0]
    near = depth[0]
    return (near > 0) & (farthest - near > relative_jump * near)
