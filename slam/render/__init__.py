"""Differentiable rendering of isotropic 3D Gaussians: colour, depth, silhouette and features in one pass.

`render` takes world-frame Gaussians and a pose; `rasterize` takes camera-frame values. Both choose a
backend ("auto", "torch", "cpu", "gsplat"; see `slam.render.backends`).
"""

from slam.render.api import (
    RenderOutput,
    check_gaussians,
    rasterize,
    rasterize_jacobian,
    rasterize_pose_jacobian,
    render,
)
from slam.render.backends import (
    BACKENDS,
    BackendUnavailableError,
    available_backends,
    get_rasterizer,
    resolve_backend,
)
from slam.render.camera import Camera

__all__ = [
    "BACKENDS",
    "BackendUnavailableError",
    "Camera",
    "RenderOutput",
    "available_backends",
    "check_gaussians",
    "get_rasterizer",
    "rasterize",
    "rasterize_jacobian",
    "rasterize_pose_jacobian",
    "render",
    "resolve_backend",
]
