"""Public rendering entry points: `render` (world-frame Gaussians, one pass for every map),
`rasterize` (camera-frame values, e.g. colour and depth only during tracking) and `rasterize_jacobian`
(the same plus forward-mode derivatives along directions of the means) and `rasterize_pose_jacobian` (the
derivatives along a camera pose twist, as tracking needs them)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from slam.pose import point_twist_jacobian
from slam.render.backends import get_rasterizer, resolve_backend
from slam.render.camera import Camera

TANGENT_STRIDES = (1, 2, 4, 8, 16)  # divisors of the compiled kernel's 16-pixel tiles


@dataclass(frozen=True)
class RenderOutput:
    color: Tensor  # [3, H, W]
    depth: Tensor  # [1, H, W] alpha-blended camera z (not divided by the silhouette)
    silhouette: Tensor  # [1, H, W] accumulated alpha
    features: Tensor  # [C, H, W], C = 0 without features


def render(
    means: Tensor,  # [N, 3] world frame
    log_radii: Tensor,  # [N]
    opacity_logits: Tensor,  # [N]
    colors: Tensor,  # [N, 3]
    camera: Camera,
    world_to_camera: Tensor,  # [4, 4]
    features: Tensor | None = None,  # [N, C]
    *,
    backend: str = "auto",
) -> RenderOutput:
    """Render colour, depth, silhouette and features of isotropic Gaussians in one rasterisation pass.

    Differentiable w.r.t. every tensor argument, the pose included: the means are moved into the camera
    frame with autograd, so the backend only differentiates camera-frame values.
    """
    n = _check_tensor("means", means, means, (None, 3))
    _check_tensor("log_radii", log_radii, means, (n,))
    _check_tensor("opacity_logits", opacity_logits, means, (n,))
    _check_tensor("colors", colors, means, (n, 3))
    _check_tensor("world_to_camera", world_to_camera, means, (4, 4))
    if features is None:
        features = means.new_zeros(n, 0)
    _check_tensor("features", features, means, (n, None))
    _check_pose(world_to_camera)

    radii = torch.exp(log_radii)
    _check_radii_of_logs(log_radii, radii)
    means_cam = means @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    values = torch.cat([colors, means_cam[:, 2:3], features], dim=1)  # [N, 4 + C]
    image, alpha = rasterize(
        means_cam, radii, torch.sigmoid(opacity_logits), values, camera, backend=backend, validate=False
    )  # the camera-frame inputs derive from the checked ones
    return RenderOutput(color=image[:3], depth=image[3:4], silhouette=alpha[None], features=image[4:])


def rasterize(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N] metric radius (> 0)
    opacities: Tensor,  # [N] in [0, 1]
    values: Tensor,  # [N, K]
    camera: Camera,
    *,
    backend: str = "auto",
    validate: bool = True,
) -> tuple[Tensor, Tensor]:  # ([K, H, W] composited values, [H, W] accumulated alpha)
    """Composite arbitrary per-Gaussian values with the chosen backend. `validate=False` skips the input
    checks of `check_gaussians`, for callers that checked the same Gaussians once (tracking's renders)."""
    _check_camera(camera)
    if validate:
        check_gaussians(means_cam, radii, opacities, values)
    rasterizer = get_rasterizer(backend, means_cam.device)
    return rasterizer(means_cam, radii, opacities, values, *camera.raster_args())


def rasterize_jacobian(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N] metric radius (> 0)
    opacities: Tensor,  # [N] in [0, 1]
    values: Tensor,  # [N, K]
    means_jacobian: Tensor,  # [N, 3, T] d means_cam / d parameters
    values_jacobian: Tensor | None,  # [N, K, T] d values / d parameters (None: constant values)
    camera: Camera,
    *,
    stride: int = 1,
    backend: str = "auto",
    validate: bool = True,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [K,H,W], alpha [H,W], [H',W',K,T], [H',W',T]
    """`rasterize` and its Jacobians w.r.t. T parameters that move the means (and values) in one
    forward-mode pass (no autograd graph), pixel-major: [i, j, k, t] is d image[k, i s, j s] / d param t on
    every s = `stride`-th row and column (1, 2, 4, 8 or 16; H' = ceil(H / s)). Radii and opacities are
    held fixed. The compiled kernel serves "cpu"; "torch" and "gsplat" (CUDA) use the forward-mode twin in
    `slam.render.torch_backend`."""
    _check_camera(camera)
    if validate:
        n = check_gaussians(means_cam, radii, opacities, values)
        _check_tensor("means_jacobian", means_jacobian, means_cam, (n, 3, None))
        if values_jacobian is not None:
            shape = (n, int(values.shape[1]), int(means_jacobian.shape[2]))
            _check_tensor("values_jacobian", values_jacobian, means_cam, shape)
    _check_stride(stride)
    values_jacobian = None if values_jacobian is None else values_jacobian.detach()
    args = (
        means_cam.detach(), radii.detach(), opacities.detach(), values.detach(), means_jacobian.detach(),
        values_jacobian, *camera.raster_args(), stride,
    )  # fmt: skip
    if resolve_backend(backend, means_cam.device) == "cpu":
        from slam.render.cpu_backend import rasterize_cpu_jacobian

        return rasterize_cpu_jacobian(*args)
    from slam.render.torch_backend import rasterize_torch_jacobian

    return rasterize_torch_jacobian(*args)


def rasterize_pose_jacobian(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N] metric radius (> 0)
    opacities: Tensor,  # [N] in [0, 1]
    values: Tensor,  # [N, K]
    camera: Camera,
    *,
    depth_channel: int | None = None,
    stride: int = 1,
    backend: str = "auto",
    validate: bool = True,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [K,H,W], alpha [H,W], [H',W',K,6], [H',W',6]
    """`rasterize_jacobian` along the twist xi = (rho, phi) of a pose change exp(xi) applied to the
    camera-frame means (slam.pose.se3_exp), i.e. means_jacobian = point_twist_jacobian(means_cam); channel
    `depth_channel` of `values` is the camera depth z and moves with it, the other channels are constant.
    The compiled kernel builds the twist's motion per Gaussian itself, which saves the [N, 3, 6] and
    [N, K, 6] inputs; other backends build them and call the forward-mode twin."""
    _check_camera(camera)
    if validate:
        check_gaussians(means_cam, radii, opacities, values)
    channels = int(values.shape[1])
    if depth_channel is not None and not 0 <= depth_channel < channels:
        raise ValueError(f"depth_channel must be in [0, {channels}) or None, got {depth_channel!r}")
    _check_stride(stride)
    if resolve_backend(backend, means_cam.device) == "cpu":
        from slam.render.cpu_backend import rasterize_cpu_pose_jacobian

        return rasterize_cpu_pose_jacobian(
            means_cam.detach(), radii.detach(), opacities.detach(), values.detach(), depth_channel, camera,
            stride,
        )  # fmt: skip
    means_jacobian = point_twist_jacobian(means_cam.detach())  # [N, 3, 6]
    values_jacobian = None
    if depth_channel is not None:
        values_jacobian = means_jacobian.new_zeros(len(means_cam), channels, 6)
        values_jacobian[:, depth_channel] = means_jacobian[:, 2]
    return rasterize_jacobian(
        means_cam, radii, opacities, values, means_jacobian, values_jacobian, camera,
        stride=stride, backend=backend, validate=False,
    )  # fmt: skip


def _check_camera(camera: Camera) -> None:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a slam.render.Camera, got {type(camera).__name__}")


def _check_stride(stride: int) -> None:
    if stride not in TANGENT_STRIDES:
        raise ValueError(f"stride must be one of {', '.join(map(str, TANGENT_STRIDES))}, got {stride!r}")


def check_gaussians(means_cam: Tensor, radii: Tensor, opacities: Tensor, values: Tensor) -> int:
    """Shapes, dtypes, devices, finite values and ranges of camera-frame Gaussians; returns N. Raises
    ValueError / TypeError naming the tensor and the first bad index."""
    n = _check_tensor("means_cam", means_cam, means_cam, (None, 3))
    _check_tensor("radii", radii, means_cam, (n,))
    _check_tensor("opacities", opacities, means_cam, (n,))
    _check_tensor("values", values, means_cam, (n, None))
    _check_range("radii", radii, low=0.0, low_inclusive=False)
    _check_range("opacities", opacities, low=0.0, high=1.0)
    return n


def _check_tensor(
    name: str, tensor: Tensor, like: Tensor, shape: tuple[int | None, ...]
) -> int:  # the first dimension
    """Shape (None = any size), floating dtype and device equal to `like`'s, and finite values."""
    if not isinstance(tensor, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dim() != len(shape) or any(
        want is not None and got != want for got, want in zip(tensor.shape, shape, strict=False)
    ):
        wanted = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {wanted}, got {list(tensor.shape)}")
    if not tensor.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {tensor.dtype}")
    if tensor.dtype != like.dtype or tensor.device != like.device:
        raise ValueError(
            f"{name} is {tensor.dtype} on {tensor.device}, but the means are {like.dtype} on {like.device}"
        )
    bad = ~torch.isfinite(tensor.detach())
    if bad.any():
        index = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(
            f"{name} contains a non-finite value at index {_format_index(index)}: {tensor[index].item()}"
        )
    return int(tensor.shape[0])


def _check_range(
    name: str, tensor: Tensor, *, low: float, high: float | None = None, low_inclusive: bool = True
) -> None:
    detached = tensor.detach()
    bad = (detached < low) if low_inclusive else (detached <= low)
    if high is not None:
        bad |= detached > high
    if bad.any():
        index = int(torch.nonzero(bad)[0, 0])
        interval = f"{'[' if low_inclusive else '('}{low}, {'inf)' if high is None else f'{high}]'}"
        raise ValueError(f"{name}[{index}] = {detached[index].item()} is outside {interval}")


def _check_radii_of_logs(log_radii: Tensor, radii: Tensor) -> None:  # both [N]
    """exp() overflows or underflows for finite log radii far outside any scene's scale; name the input."""
    bad = ~(torch.isfinite(radii.detach()) & (radii.detach() > 0))
    if bad.any():
        index = int(torch.nonzero(bad)[0, 0])
        raise ValueError(
            f"log_radii[{index}] = {log_radii[index].item()} gives the radius {radii[index].item()} in "
            f"{radii.dtype} (exp over- or underflows); a radius must be positive and finite"
        )


def _check_pose(world_to_camera: Tensor) -> None:
    bottom = world_to_camera.detach()[3]
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=bottom.dtype, device=bottom.device)
    if not torch.allclose(bottom, expected, atol=1e-6, rtol=0.0):
        raise ValueError(
            f"world_to_camera must be a 4x4 rigid transform with bottom row [0, 0, 0, 1], got "
            f"{bottom.tolist()} (a transposed matrix?)"
        )


def _format_index(index: tuple[int, ...]) -> str:
    return "[" + ", ".join(str(i) for i in index) + "]"
