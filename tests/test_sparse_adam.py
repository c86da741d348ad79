"""Selective (sparse) Adam of the Gaussian map: the same update as dense Adam on the rows with a gradient,
nothing at all on the others, exact per-row bias correction, checkpoints and row alignment."""

from __future__ import annotations

import io

import pytest
import torch

from slam.config import SlamConfig, override
from slam.gaussians import PARAM_NAMES, GaussianMap
from slam.optim import SelectiveAdam, active_rows, dense_adam_state
from slam.render import Camera
from slam.system import SlamSystem
from tests.test_gaussians import RATES, random_params

DIM = 4


def make_map(count: int, *, sparse: bool, seed: int = 0) -> GaussianMap:
    gmap = GaussianMap(DIM, RATES, sparse=sparse)
    gmap.add(random_params(count, DIM, seed))
    return gmap


def row_gradients(count: int, seed: int, rows: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Random gradients per parameter, zero outside `rows` (None: every row)."""
    g = torch.Generator().manual_seed(seed)
    shapes = {"means": (3,), "log_radii": (), "opacity_logits": (), "colors": (3,), "embeddings": (DIM,)}
    grads = {}
    for name, shape in shapes.items():
        grad = torch.randn(count, *shape, generator=g) * 1e-3
        if rows is not None:
            keep = torch.zeros(count, dtype=torch.bool)
            keep[rows] = True
            grad = grad * keep.view(-1, *[1] * len(shape))
        grads[name] = grad
    return grads


def apply(gmap: GaussianMap, grads: dict[str, torch.Tensor]) -> None:
    gmap.zero_grad()
    for name in PARAM_NAMES:
        gmap.params[name].grad = grads[name].clone()
    gmap.step()


def state_of(gmap: GaussianMap) -> dict[str, tuple[torch.Tensor, ...]]:
    """(parameter, exp_avg, exp_avg_sq) per name, cloned."""
    out = {}
    for name, value in gmap.params.items():
        state = gmap.optimizer.state[value]
        out[name] = (value.detach().clone(), state["exp_avg"].clone(), state["exp_avg_sq"].clone())
    return out


def test_config_switch_reaches_the_map() -> None:
    camera = Camera(fx=50.0, fy=50.0, cx=15.5, cy=11.5, width=32, height=24)
    for sparse in (False, True):
        config = override(SlamConfig(), {"mapping": {"sparse_adam": sparse}, "semantics": {"codec": "none"}})
        assert isinstance(SlamSystem(config, camera).map.optimizer, SelectiveAdam) is sparse
    assert isinstance(GaussianMap(DIM, RATES, sparse=True).optimizer, SelectiveAdam)
    assert type(GaussianMap(DIM, RATES).optimizer) is torch.optim.Adam


def test_every_row_with_a_gradient_matches_dense_adam() -> None:
    dense, sparse = make_map(40, sparse=False), make_map(40, sparse=True)
    for step in range(5):
        grads = row_gradients(40, seed=step)
        apply(dense, grads)
        apply(sparse, grads)
    for name, (param, avg, avg_sq) in state_of(dense).items():
        sparse_param, sparse_avg, sparse_avg_sq = state_of(sparse)[name]
        torch.testing.assert_close(sparse_param, param)
        torch.testing.assert_close(sparse_avg, avg)
        torch.testing.assert_close(sparse_avg_sq, avg_sq)
        # On CPU the same float32 operations run with the same scalars: bit-identical, in fact.
        assert torch.equal(sparse_param, param), name
    assert torch.equal(sparse.optimizer.state[sparse.means]["step"], torch.full((40,), 5, dtype=torch.int32))


@pytest.mark.parametrize("touched", [[2, 5, 11, 29], [i for i in range(30) if i not in (0, 7, 8, 20)]])
def test_rows_without_gradient_keep_parameters_and_moments_bit_identical(touched: list[int]) -> None:
    # A few rows touched: gathered and scattered; most rows: updated in place, the untouched ones restored.
    gmap = make_map(30, sparse=True)
    apply(gmap, row_gradients(30, seed=1))  # every row gets moments
    before = state_of(gmap)
    touched = torch.tensor(touched)
    apply(gmap, row_gradients(30, seed=2, rows=touched))
    after = state_of(gmap)
    untouched = torch.ones(30, dtype=torch.bool)
    untouched[touched] = False
    for name in PARAM_NAMES:
        for old, new in zip(before[name], after[name], strict=True):
            assert torch.equal(new[untouched], old[untouched]), name
            assert not torch.equal(new[touched], old[touched]), name
    steps = gmap.optimizer.state[gmap.means]["step"]
    assert bool((steps[touched] == 2).all()) and bool((steps[untouched] == 1).all())


@pytest.mark.parametrize("others", [[0, 3, 12, 19], [i for i in range(20) if i not in (2, 7, 9)]])
def test_a_row_stepped_twice_ends_as_dense_adam_on_those_two_gradients(others: list[int]) -> None:
    sparse = make_map(20, sparse=True)
    start = {name: value.detach()[7:8].clone() for name, value in sparse.params.items()}
    others = torch.tensor(others)
    schedule = [torch.cat([others, torch.tensor([7])]), others, torch.tensor([1, 7, 15])]  # row 7: steps 1, 3
    grads = [row_gradients(20, seed=10 + i, rows=rows) for i, rows in enumerate(schedule)]
    for step_grads in grads:
        apply(sparse, step_grads)

    reference = GaussianMap(DIM, RATES)  # dense Adam on row 7 alone, fed its gradients of steps 1 and 3
    reference.add(start)
    for i in (0, 2):
        apply(reference, {name: grad[7:8] for name, grad in grads[i].items()})
    for name, (param, avg, avg_sq) in state_of(reference).items():
        sparse_param, sparse_avg, sparse_avg_sq = state_of(sparse)[name]
        assert torch.equal(sparse_param[7:8], param), name
        assert torch.equal(sparse_avg[7:8], avg), name
        assert torch.equal(sparse_avg_sq[7:8], avg_sq), name
    assert int(sparse.optimizer.state[sparse.means]["step"][7]) == 2


def test_a_parameter_without_grad_is_skipped_and_a_zero_gradient_is_a_no_op() -> None:
    gmap = make_map(6, sparse=True)
    before = {name: value.detach().clone() for name, value in gmap.params.items()}
    gmap.zero_grad()
    gmap.params["means"].grad = torch.zeros(6, 3)
    gmap.step()  # no row has a gradient: nothing moves, no state is created
    assert not gmap.optimizer.state
    gmap.params["means"].grad = torch.ones(6, 3)
    gmap.step()  # only `means` has a grad: the other parameters are skipped, as torch's Adam does
    assert set(gmap.optimizer.state) == {gmap.means}
    for name in PARAM_NAMES[1:]:
        assert torch.equal(gmap.params[name].detach(), before[name]), name
    grads = [torch.tensor([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]), torch.tensor([0.0, -2.0, float("nan")])]
    assert active_rows(grads).tolist() == [True, True, True]
    assert active_rows([torch.tensor([[0.0, -0.0], [1e-40, 0.0]])]).tolist() == [False, True]


def test_sparse_state_round_trip_and_resume_are_bit_identical() -> None:
    gmap = make_map(25, sparse=True)
    for step in range(3):
        apply(gmap, row_gradients(25, seed=20 + step, rows=torch.arange(step, 25, 3)))
    buffer = io.BytesIO()
    torch.save(gmap.state_dict(), buffer)
    buffer.seek(0)
    restored = GaussianMap(DIM, RATES, sparse=True)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    for step in range(3, 6):
        grads = row_gradients(25, seed=20 + step, rows=torch.arange(0, 25, step - 1))
        apply(gmap, grads)
        apply(restored, grads)
    for name, values in state_of(gmap).items():
        for a, b in zip(values, state_of(restored)[name], strict=True):
            assert torch.equal(a, b), name
        assert torch.equal(gmap.optimizer.state[gmap.params[name]]["step"],
                           restored.optimizer.state[restored.params[name]]["step"])  # fmt: skip


def test_add_and_remove_keep_step_counts_row_aligned() -> None:
    gmap = make_map(10, sparse=True)
    apply(gmap, row_gradients(10, seed=30))
    apply(gmap, row_gradients(10, seed=31, rows=torch.tensor([1, 4, 8])))
    gmap.add(random_params(3, DIM, seed=32))
    for name, value in gmap.params.items():
        state = gmap.optimizer.state[value]
        assert state["step"].tolist() == [1, 2, 1, 1, 2, 1, 1, 1, 2, 1, 0, 0, 0], name
        assert state["exp_avg"].shape == value.shape and state["exp_avg_sq"].shape == value.shape
    before = state_of(gmap)
    mask = torch.zeros(13, dtype=torch.bool)
    mask[[0, 4, 11]] = True
    gmap.remove(mask)
    for name, values in state_of(gmap).items():
        for old, new in zip(before[name], values, strict=True):
            assert torch.equal(new, old[~mask]), name
        steps = gmap.optimizer.state[gmap.params[name]]["step"]
        assert steps.tolist() == [2, 1, 1, 1, 1, 1, 2, 1, 0, 0], name
    apply(gmap, row_gradients(10, seed=33, rows=torch.tensor([8])))  # a new row's first step
    assert gmap.optimizer.state[gmap.means]["step"].tolist() == [2, 1, 1, 1, 1, 1, 2, 1, 1, 0]
    gmap.enforce_budget(4)
    assert all(gmap.optimizer.state[value]["step"].shape == (4,) for value in gmap.params.values())


def test_dense_checkpoint_resumes_sparse_and_uniform_sparse_resumes_dense() -> None:
    dense = make_map(12, sparse=False)
    for step in range(2):
        apply(dense, row_gradients(12, seed=40 + step))
    as_sparse = GaussianMap(DIM, RATES, sparse=True)
    as_sparse.load_state_dict(dense.state_dict())  # every row counts the dense steps: the same future
    assert as_sparse.optimizer.state[as_sparse.means]["step"].tolist() == [2] * 12
    back = GaussianMap(DIM, RATES)
    back.load_state_dict(as_sparse.state_dict())
    for gmap in (dense, as_sparse, back):
        apply(gmap, row_gradients(12, seed=42))
    for name, values in state_of(dense).items():
        for reference in (as_sparse, back):
            for a, b in zip(values, state_of(reference)[name], strict=True):
                assert torch.equal(a, b), name
    apply(as_sparse, row_gradients(12, seed=43, rows=torch.tensor([3])))
    with pytest.raises(ValueError, match="sparse_adam: true"):
        GaussianMap(DIM, RATES).load_state_dict(as_sparse.state_dict())
    assert dense_adam_state({"state": {}, "param_groups": []}) == {"state": {}, "param_groups": []}
