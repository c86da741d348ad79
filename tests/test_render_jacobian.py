"""`rasterize_jacobian`: the render's forward-mode Jacobian in one pass, compiled kernel and torch twin,
checked against central finite differences and against autograd's reverse mode (float64); and
`rasterize_pose_jacobian`, its special case along a camera pose twist."""

from __future__ import annotations

import pytest
import torch
from render_scenes import Scene, plausible_scene, random_scene, tiny_scene
from test_render_cpu import _require_kernel

from slam.pose import point_twist_jacobian, se3_exp
from slam.render import rasterize, rasterize_jacobian, rasterize_pose_jacobian

BACKENDS = ("cpu", "torch")


@pytest.fixture(params=BACKENDS)
def backend(request):
    if request.param == "cpu":
        _require_kernel()
    return request.param


def parameter_jacobians(scene: Scene, parameters: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random d means / d theta [N, 3, T] and d values / d theta [N, K, T]."""
    g = torch.Generator().manual_seed(seed)
    n, k = scene.values.shape
    scale = scene.means_cam[:, 2:3, None].abs() * 0.1
    means_jacobian = torch.randn(n, 3, parameters, generator=g, dtype=torch.float64).to(scene.values) * scale
    values_jacobian = torch.randn(n, k, parameters, generator=g, dtype=torch.float64).to(scene.values)
    return means_jacobian, values_jacobian


def moved(scene: Scene, means_jacobian: torch.Tensor, values_jacobian: torch.Tensor, theta: torch.Tensor):
    """The means and values at parameters theta [T] of the linear motion the Jacobians describe."""
    return scene.means_cam + means_jacobian @ theta, scene.values + values_jacobian @ theta


def assert_central_differences(render_at, image_jacobian, alpha_jacobian, step: float) -> None:
    """Each of the 6 parameters' Jacobian columns against (render(+step e_t) - render(-step e_t)) / 2 step."""
    for t in range(6):
        theta = torch.zeros(6, dtype=torch.float64)
        theta[t] = step
        (image_plus, alpha_plus), (image_minus, alpha_minus) = render_at(theta), render_at(-theta)
        image_fd = (image_plus - image_minus) / (2 * step)
        alpha_fd = (alpha_plus - alpha_minus) / (2 * step)
        assert torch.allclose(image_jacobian[..., t].permute(2, 0, 1), image_fd, atol=1e-6, rtol=1e-6)
        assert torch.allclose(alpha_jacobian[..., t], alpha_fd, atol=1e-6, rtol=1e-6)


def test_jacobian_matches_central_differences(backend):
    scene = tiny_scene()  # away from every non-smooth point of the compositing rule
    means_jacobian, values_jacobian = parameter_jacobians(scene, 6)
    image, alpha, image_jacobian, alpha_jacobian = rasterize_jacobian(
        scene.means_cam, scene.radii, scene.opacities, scene.values, means_jacobian, values_jacobian,
        scene.camera, backend=backend,
    )  # fmt: skip
    reference_image, reference_alpha = rasterize(*scene.raster_args()[:4], scene.camera, backend="torch")
    assert torch.allclose(image, reference_image, atol=1e-12)
    assert torch.allclose(alpha, reference_alpha, atol=1e-12)
    step = 1e-6

    def render_at(theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        means, values = moved(scene, means_jacobian, values_jacobian, theta)
        return rasterize(means, scene.radii, scene.opacities, values, scene.camera, backend="torch")

    assert_central_differences(render_at, image_jacobian, alpha_jacobian, step)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_agrees_with_reverse_mode_autograd(backend, seed):
    """u . (J e_t) = d (u . render) / d theta_t for random cotangents u: forward mode against the
    hand-written and autograd backward passes."""
    scene = random_scene(60, 4, seed=seed)
    means_jacobian, values_jacobian = parameter_jacobians(scene, 6, seed)
    _, _, image_jacobian, alpha_jacobian = rasterize_jacobian(
        scene.means_cam, scene.radii, scene.opacities, scene.values, means_jacobian, values_jacobian,
        scene.camera, backend=backend,
    )  # fmt: skip
    g = torch.Generator().manual_seed(seed + 10)
    u_image = torch.randn(4, scene.camera.height, scene.camera.width, generator=g, dtype=torch.float64)
    u_alpha = torch.randn(scene.camera.height, scene.camera.width, generator=g, dtype=torch.float64)
    theta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    means, values = moved(scene, means_jacobian, values_jacobian, theta)
    image, alpha = rasterize(means, scene.radii, scene.opacities, values, scene.camera, backend=backend)
    ((u_image * image).sum() + (u_alpha * alpha).sum()).backward()
    forward_mode = torch.einsum("khw,hwkt->t", u_image, image_jacobian) + torch.einsum(
        "hw,hwt->t", u_alpha, alpha_jacobian
    )
    assert torch.allclose(forward_mode, theta.grad, rtol=1e-8, atol=1e-8)


def test_compiled_kernel_matches_the_torch_twin_on_a_plausible_scene():
    _require_kernel()
    scene = plausible_scene(64, 48, 3000, 0)
    means_jacobian, values_jacobian = parameter_jacobians(scene, 6)
    args = (scene.means_cam, scene.radii, scene.opacities, scene.values, means_jacobian, values_jacobian)
    cpu = rasterize_jacobian(*args, scene.camera, backend="cpu")
    twin = rasterize_jacobian(*args, scene.camera, backend="torch")
    for got, want in zip(cpu, twin, strict=True):
        scale = float(want.abs().max())
        assert float((got - want).abs().max()) <= 1e-4 * scale


def test_stride_returns_the_full_jacobian_on_the_stride_grid(backend):
    scene = random_scene(80, 4, width=40, height=30, seed=3)
    means_jacobian, values_jacobian = parameter_jacobians(scene, 6)
    args = (scene.means_cam, scene.radii, scene.opacities, scene.values, means_jacobian, values_jacobian)
    full = rasterize_jacobian(*args, scene.camera, backend=backend)
    for stride in (2, 4):
        image, alpha, image_jacobian, alpha_jacobian = rasterize_jacobian(
            *args, scene.camera, backend=backend, stride=stride
        )
        assert torch.equal(image, full[0]) and torch.equal(alpha, full[1])
        assert image_jacobian.shape == (-(-30 // stride), -(-40 // stride), 4, 6)
        assert torch.allclose(image_jacobian, full[2][::stride, ::stride], atol=1e-12)
        assert torch.allclose(alpha_jacobian, full[3][::stride, ::stride], atol=1e-12)


def test_constant_values_are_the_same_as_zero_value_jacobians(backend):
    scene = random_scene(50, 3, seed=4)
    means_jacobian, values_jacobian = parameter_jacobians(scene, 2)
    base = (scene.means_cam, scene.radii, scene.opacities, scene.values, means_jacobian)
    none = rasterize_jacobian(*base, None, scene.camera, backend=backend)
    zeros = rasterize_jacobian(*base, torch.zeros_like(values_jacobian), scene.camera, backend=backend)
    for a, b in zip(none, zeros, strict=True):
        assert torch.equal(a, b)


def test_bad_inputs_are_named(backend):
    scene = random_scene(10, 3)
    means_jacobian, values_jacobian = parameter_jacobians(scene, 6)
    base = (scene.means_cam, scene.radii, scene.opacities, scene.values)
    with pytest.raises(ValueError, match="means_jacobian must have shape"):
        rasterize_jacobian(*base, means_jacobian[:5], None, scene.camera, backend=backend)
    with pytest.raises(ValueError, match="values_jacobian must have shape"):
        rasterize_jacobian(*base, means_jacobian, values_jacobian[:, :2], scene.camera, backend=backend)
    with pytest.raises(ValueError, match="stride must be one of"):
        rasterize_jacobian(*base, means_jacobian, None, scene.camera, backend=backend, stride=3)


def twist_jacobians(scene: Scene, depth_channel: int | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The general Jacobians of a pose twist: [I | -[p]x] for the means, dz for the depth channel."""
    means_jacobian = point_twist_jacobian(scene.means_cam)
    if depth_channel is None:
        return means_jacobian, None
    values_jacobian = means_jacobian.new_zeros(len(scene.means_cam), scene.values.shape[1], 6)
    values_jacobian[:, depth_channel] = means_jacobian[:, 2]
    return means_jacobian, values_jacobian


@pytest.mark.parametrize("depth_channel", [None, 0, 3])
@pytest.mark.parametrize("stride", [1, 4])
def test_pose_jacobian_is_the_general_jacobian_of_a_twist(backend, depth_channel, stride):
    scene = plausible_scene(48, 32, 1500, 0, seed=5)
    general = rasterize_jacobian(
        *scene.raster_args()[:4], *twist_jacobians(scene, depth_channel), scene.camera, backend=backend,
        stride=stride,
    )  # fmt: skip
    pose = rasterize_pose_jacobian(
        *scene.raster_args()[:4], scene.camera, depth_channel=depth_channel, stride=stride, backend=backend
    )
    for got, want in zip(pose, general, strict=True):
        assert got.shape == want.shape
        assert float((got - want).abs().max()) <= 1e-12 * max(float(want.abs().max()), 1.0)


def test_pose_jacobian_matches_central_differences_of_a_pose(backend):
    """Moving the camera by exp(xi): the render of the moved means, depth channel recomputed."""
    scene = tiny_scene()
    values = torch.cat([scene.values, scene.means_cam[:, 2:3]], dim=1)  # the camera depth appended
    depth_channel = values.shape[1] - 1
    _, _, image_jacobian, alpha_jacobian = rasterize_pose_jacobian(
        scene.means_cam, scene.radii, scene.opacities, values, scene.camera, depth_channel=depth_channel,
        backend=backend,
    )  # fmt: skip
    step = 1e-6

    def render_at(xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        motion = se3_exp(xi).to(scene.means_cam)
        means = scene.means_cam @ motion[:3, :3].T + motion[:3, 3]
        moved_values = values.clone()
        moved_values[:, depth_channel] = means[:, 2]
        return rasterize(means, scene.radii, scene.opacities, moved_values, scene.camera, backend="torch")

    assert_central_differences(render_at, image_jacobian, alpha_jacobian, step)


def test_pose_jacobian_bad_inputs_are_named(backend):
    scene = random_scene(10, 3)
    base = (scene.means_cam, scene.radii, scene.opacities, scene.values)
    with pytest.raises(ValueError, match=r"depth_channel must be in \[0, 3\)"):
        rasterize_pose_jacobian(*base, scene.camera, depth_channel=3, backend=backend)
    with pytest.raises(ValueError, match="stride must be one of"):
        rasterize_pose_jacobian(*base, scene.camera, stride=3, backend=backend)
    with pytest.raises(ValueError, match="radii"):
        rasterize_pose_jacobian(scene.means_cam, -scene.radii, *base[2:], scene.camera, backend=backend)
