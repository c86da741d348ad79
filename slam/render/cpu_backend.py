"""The `cpu` backend: the compiled tile rasteriser (csrc/rasterize.cpp) as an autograd function.

`rasterize_cpu` has the signature and semantics of `reference.rasterize_naive`; forward and backward
run in C++ for float32 and float64 with torch.get_num_threads() threads. The backward skips the value
gradients when `values` needs none (pose or geometry only, as in tracking) and only walks the channels
whose incoming gradient is non-zero, so a loss on colour and depth does not pay for the feature channels.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx, once_differentiable

from slam.render.build import extension_status, load_extension
from slam.render.camera import Camera


def cpu_backend_status() -> tuple[bool, str]:
    """(usable, where the kernel was built or why it is not usable); builds it on first call."""
    return extension_status()


class _RasterizeCpu(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: FunctionCtx,
        means_cam: Tensor,
        radii: Tensor,
        opacities: Tensor,
        values: Tensor,
        camera: tuple[float, float, float, float, int, int, float],
    ) -> tuple[Tensor, Tensor]:
        image, alpha, *state = load_extension().forward(means_cam, radii, opacities, values, *camera)
        ctx.save_for_backward(means_cam, radii, opacities, values, *state)
        ctx.camera = camera
        return image, alpha

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, grad_image: Tensor, grad_alpha: Tensor) -> tuple[Tensor | None, ...]:
        means_cam, radii, opacities, values, *state = ctx.saved_tensors
        fx, fy, cx, cy, width, height, _near = ctx.camera
        need_values = ctx.needs_input_grad[3]
        g_means, g_radii, g_opacities, g_values = load_extension().backward(
            grad_image, grad_alpha, means_cam, radii, opacities, values,
            *state, fx, fy, cx, cy, width, height, need_values,
        )  # fmt: skip
        return g_means, g_radii, g_opacities, (g_values if need_values else None), None


def _check_inputs(means_cam: Tensor, radii: Tensor, opacities: Tensor, values: Tensor) -> None:
    n = means_cam.shape[0] if means_cam.dim() == 2 else -1
    expected = {"means_cam": (means_cam, (n, 3)), "radii": (radii, (n,)), "opacities": (opacities, (n,))}
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(f"rasterize_cpu: {name} has shape {tuple(tensor.shape)}, expected {shape}")
    if values.dim() != 2 or values.shape[0] != n:
        raise ValueError(f"rasterize_cpu: values has shape {tuple(values.shape)}, expected [N = {n}, K]")
    named = {"means_cam": means_cam, "radii": radii, "opacities": opacities, "values": values}
    for name, tensor in named.items():
        if tensor.device.type != "cpu":
            raise ValueError(f"rasterize_cpu: {name} is on {tensor.device}; this backend needs CPU tensors")
        if tensor.dtype not in (torch.float32, torch.float64) or tensor.dtype != means_cam.dtype:
            raise ValueError(
                f"rasterize_cpu: {name} is {tensor.dtype}; all inputs must be float32 or all float64"
                f" (means_cam is {means_cam.dtype})"
            )


def rasterize_cpu(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N] metric radius (> 0)
    opacities: Tensor,  # [N] in (0, 1)
    values: Tensor,  # [N, K] per-Gaussian values to composite
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float = 0.01,
) -> tuple[Tensor, Tensor]:  # ([K, H, W] composited values, [H, W] accumulated alpha)
    """Composite `values` of the Gaussians; see `reference.rasterize_naive` for the exact semantics."""
    _check_inputs(means_cam, radii, opacities, values)
    if width < 0 or height < 0:
        raise ValueError(f"rasterize_cpu: image size {width}x{height} must be non-negative")
    camera = (float(fx), float(fy), float(cx), float(cy), int(width), int(height), float(near))
    return _RasterizeCpu.apply(
        means_cam.contiguous(), radii.contiguous(), opacities.contiguous(), values.contiguous(), camera
    )


@torch.no_grad()
def rasterize_cpu_jacobian(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N]
    opacities: Tensor,  # [N]
    values: Tensor,  # [N, K]
    means_jacobian: Tensor,  # [N, 3, T] d means_cam / d parameters
    values_jacobian: Tensor | None,  # [N, K, T] d values / d parameters (None: constant values)
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float = 0.01,
    stride: int = 1,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [K,H,W], alpha [H,W], [H',W',K,T], [H',W',T]
    """The render and its Jacobians w.r.t. T parameters in one pass of the compiled kernel (see
    `slam.render.api.rasterize_jacobian`)."""
    _check_inputs(means_cam, radii, opacities, values)
    values_jacobian = values.new_zeros(0) if values_jacobian is None else values_jacobian.contiguous()
    return tuple(load_extension().forward_tangents(
        means_cam.contiguous(), radii.contiguous(), opacities.contiguous(), values.contiguous(),
        means_jacobian.contiguous(), values_jacobian,
        float(fx), float(fy), float(cx), float(cy), int(width), int(height), float(near), int(stride),
    ))  # fmt: skip


@torch.no_grad()
def rasterize_cpu_pose_jacobian(
    means_cam: Tensor,  # [N, 3] camera frame
    radii: Tensor,  # [N]
    opacities: Tensor,  # [N]
    values: Tensor,  # [N, K]
    depth_channel: int | None,  # the channel of `values` holding camera depth (None: values are constant)
    camera: Camera,
    stride: int = 1,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [K,H,W], alpha [H,W], [H',W',K,6], [H',W',6]
    """The render and its Jacobian w.r.t. a pose twist applied to the means, the twist's motion built
    inside the kernel (see `slam.render.api.rasterize_pose_jacobian`)."""
    _check_inputs(means_cam, radii, opacities, values)
    return tuple(load_extension().forward_twist(
        means_cam.contiguous(), radii.contiguous(), opacities.contiguous(), values.contiguous(),
        -1 if depth_channel is None else int(depth_channel), *camera.raster_args(), int(stride),
    ))  # fmt: skip
