"""Selective ("sparse") Adam for row-aligned parameters: a step touches only the rows that got a gradient.

One view's render gives gradients only to the Gaussians it touches, yet dense Adam decays the moments of
every row and moves every row by its momentum. `SelectiveAdam` (as gsplat's SelectiveAdam / the
"sparse_grad" strategy) updates a row only where its gradient is non-zero in at least one parameter; the
other rows keep parameters and moments bit-identical. A per-row step counter gives each row exactly the bias
correction of dense Adam run on the steps where that row had a gradient, so on CPU an updated row is
bit-identical to `torch.optim.Adam` (single-tensor path) fed only those gradients.

All parameters of one optimiser share their row count (dim 0 = N, one row per Gaussian). A parameter whose
`grad` is None is skipped, as torch's Adam does; its rows' counters do not advance.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor

STEP_DTYPE = torch.int32  # per-row step counters


class SelectiveAdam(torch.optim.Optimizer):
    """Adam (torch's defaults and update formula) that updates only the rows with a non-zero gradient."""

    GATHER_FRACTION = 0.5
    """Up to this fraction of active rows a step gathers them; above, it updates all and restores the rest."""

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if lr < 0.0 or eps < 0.0 or not all(0.0 <= beta < 1.0 for beta in betas):
            raise ValueError(f"SelectiveAdam: invalid lr {lr}, betas {betas} or eps {eps}")
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})
        # (lr, beta1, beta2, device) -> (-lr / (1 - beta1^t), sqrt(1 - beta2^t)) for t = 0..T, float32 [T+1].
        self._tables: dict[tuple, tuple[Tensor, Tensor]] = {}

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """One Adam step on the rows with a non-zero gradient in any parameter; other rows stay unchanged."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        stepped = [(p, group) for group in self.param_groups for p in group["params"] if p.grad is not None]
        if not stepped:
            return loss
        active = active_rows([p.grad for p, _ in stepped])  # [N] bool
        count = int(active.sum())
        if count == 0:
            return loss
        # Few active rows: gather them, update, scatter back. Many: update every row in place and put the
        # frozen rows back, so that a mostly visible map costs about what dense Adam does.
        gather = count <= self.GATHER_FRACTION * active.shape[0]
        rows = (active if gather else ~active).nonzero().squeeze(1)  # [K] or [N - K]
        for param, group in stepped:
            self._update_rows(param, group, rows, gather=gather)
        return loss

    def _update_rows(self, param: Tensor, group: dict[str, Any], rows: Tensor, *, gather: bool) -> None:
        """Adam, with the same float32 operations as torch's single-tensor Adam, on `param[rows]` (`gather`)
        or on every row but `rows` (computed in place for all, then `rows` restored bit-identically)."""
        beta1, beta2 = group["betas"]
        state = self.state[param]
        if not state:
            state["step"] = torch.zeros(param.shape[0], dtype=STEP_DTYPE, device=param.device)  # [N]
            state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
        targets = (param, state["exp_avg"], state["exp_avg_sq"], state["step"])  # all row-aligned [N, ...]
        if gather:
            value, exp_avg, exp_avg_sq, steps = (t.index_select(0, rows) for t in targets)  # [K, ...]
            grad = param.grad.index_select(0, rows)
        else:
            frozen = [t.index_select(0, rows) for t in targets]  # the rows to put back after the update
            value, exp_avg, exp_avg_sq, steps = targets
            grad = param.grad
        steps.add_(1)
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        neg_step_size, bias_correction2_sqrt = self._bias_corrections(group, param.device, steps)
        per_row = (-1,) + (1,) * (param.dim() - 1)
        denom = exp_avg_sq.sqrt().div_(bias_correction2_sqrt.view(per_row)).add_(group["eps"])
        value.addcdiv_(exp_avg * neg_step_size.view(per_row), denom)
        written = (value, exp_avg, exp_avg_sq, steps) if gather else frozen
        for target, rows_value in zip(targets, written, strict=True):
            target.index_copy_(0, rows, rows_value)

    def _bias_corrections(
        self, group: dict[str, Any], device: torch.device, steps: Tensor
    ) -> tuple[Tensor, Tensor]:
        """(-lr / (1 - beta1^t), sqrt(1 - beta2^t)) per row as float32 [K], from a table computed in Python
        doubles exactly as torch's Adam computes its scalars, so the float32 roundings match too."""
        lr, (beta1, beta2) = group["lr"], group["betas"]
        key = (lr, beta1, beta2, device)
        tables = self._tables.get(key)
        needed = int(steps.max()) + 1
        if tables is None or tables[0].shape[0] < needed:
            size = max(needed, 2 * (0 if tables is None else tables[0].shape[0]), 64)
            neg_step_size = [0.0] + [-(lr / (1 - beta1**t)) for t in range(1, size)]
            bias_correction2_sqrt = [1.0] + [(1 - beta2**t) ** 0.5 for t in range(1, size)]
            tables = (_float32(neg_step_size, device), _float32(bias_correction2_sqrt, device))
            self._tables[key] = tables
        return tables[0].index_select(0, steps), tables[1].index_select(0, steps)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Also accepts a `torch.optim.Adam` state: its scalar step becomes every row's count (exact, since
        dense Adam stepped every row). Counters are moved to their parameter's device."""
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            for param in group["params"]:
                state = self.state.get(param)
                if not state:
                    continue
                step = state["step"]
                if step.dim() == 0:
                    step = torch.full((param.shape[0],), int(step.item()), dtype=STEP_DTYPE)
                state["step"] = step.to(device=param.device, dtype=STEP_DTYPE)


def _float32(values: list[float], device: torch.device) -> Tensor:
    """Python doubles rounded to float32 as torch rounds a double scalar operand of a float32 kernel."""
    return torch.tensor(values, dtype=torch.float64).to(device=device, dtype=torch.float32)


def active_rows(grads: list[Tensor]) -> Tensor:  # [N] bool
    """Rows with a non-zero gradient in at least one of `grads` (all [N, ...] with the same N)."""
    active = torch.zeros(grads[0].shape[0], dtype=torch.bool, device=grads[0].device)  # [N]
    for grad in grads:
        if grad.shape[0] != active.shape[0]:
            raise ValueError(f"SelectiveAdam: parameters have {active.shape[0]} and {grad.shape[0]} rows")
        if grad.dim() > 1:
            # A row's sum of magnitudes is 0 exactly where all its entries are (NaN counts as non-zero, as in
            # `!= 0`); as a matrix-vector product it is ~3x faster on CPU than (grad != 0).any(1).
            magnitudes = grad.flatten(1).abs()  # [N, D]
            grad = torch.mv(magnitudes, magnitudes.new_ones(magnitudes.shape[1]))  # [N]
        active |= grad != 0
    return active


def dense_adam_state(state_dict: dict[str, Any]) -> dict[str, Any]:
    """A `SelectiveAdam` state as a `torch.optim.Adam` one: per-row counts become the scalar step. Only
    exact when every row of a parameter took the same number of steps; otherwise a ValueError."""
    state = {}
    for key, entry in state_dict["state"].items():
        step = entry["step"]
        if step.dim() == 1:
            counts = torch.unique(step)
            if counts.numel() > 1:
                raise ValueError(
                    "the optimiser state holds per-row Adam step counts (sparse Adam) that differ between "
                    "rows; dense Adam cannot continue it exactly (resume with mapping.sparse_adam: true)"
                )
            step = torch.tensor(float(counts[0]) if counts.numel() else 0.0, dtype=torch.float32)
        state[key] = {**entry, "step": step}
    return {**state_dict, "state": state}
