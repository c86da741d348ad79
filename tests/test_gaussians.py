"""GaussianMap: initialisation from a frame, Adam state kept row-consistent through add/remove, budgets."""

from __future__ import annotations

import math

import pytest
import torch

from slam.gaussians import GaussianMap, LearningRates, foreground_edges, gaussians_from_pixels
from slam.render import Camera

RATES = LearningRates(means=1e-3, log_radii=1e-3, opacity_logits=0.05, colors=2.5e-3, embeddings=0.01)


def random_params(count: int, dim: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "means": torch.randn(count, 3, generator=g) + torch.tensor([0.0, 0.0, 3.0]),
        "log_radii": torch.full((count,), math.log(0.05)),
        "opacity_logits": torch.randn(count, generator=g),
        "colors": torch.rand(count, 3, generator=g),
        "embeddings": torch.randn(count, dim, generator=g),
    }


def take_steps(gmap: GaussianMap, steps: int = 3) -> None:
    for _ in range(steps):
        gmap.zero_grad()
        loss = sum((value**2).sum() for value in gmap.params.values())
        loss.backward()
        gmap.step()


def moments(gmap: GaussianMap) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    out = {}
    for name, value in gmap.params.items():
        state = gmap.optimizer.state[value]
        out[name] = (state["exp_avg"].clone(), state["exp_avg_sq"].clone())
    return out


def test_add_appends_zero_moments_and_keeps_old_rows() -> None:
    gmap = GaussianMap(dim=5, learning_rates=RATES)
    gmap.add(random_params(10, 5, seed=0))
    take_steps(gmap)
    before = moments(gmap)
    gmap.add(random_params(4, 5, seed=1))
    assert len(gmap) == 14
    after = moments(gmap)
    for name, (avg, avg_sq) in after.items():
        assert avg.shape[0] == 14 and avg.shape == gmap.params[name].shape
        assert torch.equal(avg[:10], before[name][0]) and torch.equal(avg_sq[:10], before[name][1])
        assert torch.count_nonzero(avg[10:]) == 0 and torch.count_nonzero(avg_sq[10:]) == 0
    take_steps(gmap, 1)  # the optimiser still runs on the new tensors
    assert all(torch.isfinite(v).all() for v in gmap.params.values())


def test_remove_drops_exactly_the_masked_rows() -> None:
    gmap = GaussianMap(dim=3, learning_rates=RATES)
    params = random_params(8, 3, seed=2)
    gmap.add(params)
    take_steps(gmap)
    before = moments(gmap)
    means_before = gmap.params["means"].detach().clone()
    mask = torch.tensor([True, False, False, True, False, True, False, False])
    gmap.remove(mask)
    assert len(gmap) == 5
    assert torch.equal(gmap.params["means"].detach(), means_before[~mask])
    for name, (avg, avg_sq) in moments(gmap).items():
        assert torch.equal(avg, before[name][0][~mask]) and torch.equal(avg_sq, before[name][1][~mask])
    with pytest.raises(ValueError, match="bool mask of shape \\[5\\]"):
        gmap.remove(torch.zeros(4, dtype=torch.bool))


def test_budget_removes_lowest_opacity_first() -> None:
    gmap = GaussianMap(dim=0, learning_rates=RATES)
    params = random_params(6, 0, seed=3)
    params["opacity_logits"] = torch.tensor([0.5, -3.0, 2.0, -1.0, 1.0, 0.0])
    gmap.add(params)
    assert gmap.enforce_budget(4) == 2
    assert torch.allclose(gmap.params["opacity_logits"].detach(), torch.tensor([0.5, 2.0, 1.0, 0.0]))
    assert gmap.enforce_budget(None) == 0 and gmap.enforce_budget(10) == 0


def test_parameter_bytes_count_the_embedding() -> None:
    flat, onehot = GaussianMap(100, RATES), GaussianMap(26, RATES)
    flat.add(random_params(7, 100, seed=4))
    assert flat.num_params_bytes() == (7 * (8 + 100) * 4, 7 * 100 * 4)
    assert onehot.bytes_per_gaussian() == ((8 + 26) * 4, 26 * 4)


def test_wrong_shapes_are_rejected_with_the_name() -> None:
    gmap = GaussianMap(dim=4, learning_rates=RATES)
    params = random_params(3, 4, seed=5)
    params["colors"] = torch.rand(3, 4)
    with pytest.raises(ValueError, match="colors has shape \\[3, 4\\], expected \\[3, 3\\]"):
        gmap.add(params)


def test_gaussians_from_pixels_back_projects_the_depth() -> None:
    camera = Camera(fx=20.0, fy=20.0, cx=3.5, cy=2.5, width=8, height=6)
    depth = torch.full((1, 6, 8), 2.0)
    depth[0, 0, 0] = 0.0  # invalid: no Gaussian
    color = torch.rand(3, 6, 8)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 3] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    embedding = torch.arange(2 * 48, dtype=torch.float32).reshape(2, 6, 8)
    mask = torch.ones(6, 8, dtype=torch.bool)
    new = gaussians_from_pixels(
        color,
        depth,
        c2w,
        camera,
        mask,
        pixel_stride=2,
        radius_scale=1.0,
        initial_opacity=0.5,
        embedding_image=embedding,
    )
    assert new["means"].shape == (3 * 4 - 1, 3)
    # pixel (row 2, col 6): x = (6 - 3.5) / 20 * 2 = 0.25, y = (2 - 2.5) / 20 * 2 = -0.05, shifted by c2w.
    assert any(torch.allclose(m, torch.tensor([1.25, -0.05, 2.0])) for m in new["means"])
    assert torch.allclose(torch.exp(new["log_radii"]), torch.full((11,), 2 * 2.0 / 20.0))
    assert torch.allclose(new["opacity_logits"], torch.zeros(11))
    assert torch.equal(new["embeddings"][0], embedding[:, 0, 2])


def test_foreground_edges_mark_only_the_near_side_of_a_depth_jump() -> None:
    depth = torch.full((1, 5, 6), 3.0)
    depth[0, :, :3] = 1.0  # a near box on the left half
    depth[0, 0, 0] = 0.0  # invalid pixels are never edges and never count as farther
    edges = foreground_edges(depth, relative_jump=0.05)
    expected = torch.zeros(5, 6, dtype=torch.bool)
    expected[:, 2] = True  # the near column touching the far half
    assert torch.equal(edges, expected)
    depth[0, :, 3:] = 1.04  # a 4 % step is below the threshold
    assert not foreground_edges(depth, relative_jump=0.05).any()


def test_gaussians_on_the_near_side_of_an_edge_start_smaller() -> None:
    camera = Camera(fx=10.0, fy=10.0, cx=2.5, cy=1.5, width=6, height=4)
    depth = torch.full((1, 4, 6), 2.0)
    depth[0, :, :3] = 1.0
    new = gaussians_from_pixels(
        torch.rand(3, 4, 6), depth, torch.eye(4, dtype=torch.float64), camera,
        torch.ones(4, 6, dtype=torch.bool), pixel_stride=1, radius_scale=1.0, initial_opacity=0.5,
        embedding_image=torch.zeros(0, 4, 6), edge_radius_scale=0.5,
    )  # fmt: skip
    radii = torch.exp(new["log_radii"]).reshape(4, 6)
    expected = (depth[0] / 10.0).clone()
    expected[:, 2] *= 0.5
    assert torch.allclose(radii, expected)


def test_state_dict_round_trip_restores_parameters_and_moments() -> None:
    gmap = GaussianMap(dim=2, learning_rates=RATES)
    gmap.add(random_params(5, 2, seed=6))
    take_steps(gmap)
    state = gmap.state_dict()
    restored = GaussianMap(dim=2, learning_rates=RATES)
    restored.load_state_dict(state)
    take_steps(gmap, 2)
    take_steps(restored, 2)
    for name in gmap.params:
        assert torch.equal(gmap.params[name], restored.params[name])
