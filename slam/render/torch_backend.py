"""Pure-PyTorch tile rasteriser: the exact reference backend (CPU and CUDA) with bounded memory.

Semantics are those of `slam.render.reference.rasterize_naive` (see its docstring); this module only
reorganises the work:

1. Cull Gaussians with z <= near or opacity < 1/255 (then o G < 1/255 at every pixel), sort the rest
   by z (stable).
2. Bin them into square tiles by the footprint on which they can pass the alpha threshold:
   o G >= 1/255  <=>  (dx / sigma_x)^2 + (dy / sigma_y)^2 <= 2 ln(255 o), an axis-aligned ellipse whose
   bounding box (widened by a small margin against rounding) selects the tiles. A Gaussian outside
   the box contributes nothing to a pixel there, so binning never changes the result.
3. Group tiles with similar list lengths into chunks whose padded working set fits `memory_budget`
   (a tile whose list alone is too long is split into row bands), and composite each chunk with the
   reference formulas, vectorised over pixels and list entries.

The backward recomputes each chunk under autograd and accumulates its gradients, so peak memory is one
chunk's working set plus O(N K) for the inputs and their gradients, in training as in inference.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from slam.render.reference import ALPHA_MIN, OPACITY_CLAMP, TRANSMITTANCE_MIN

TILE_CANDIDATES = (1, 2, 4, 8, 16, 32)
DEFAULT_MEMORY_BUDGET = 128 * 2**20  # bytes of working set per chunk

# Bytes per (pixel, list entry) and per (pixel or entry, channel) of the working set, in units of the
# element size: the per-entry tensors autograd keeps while a chunk's backward runs.
_PER_PIXEL_ENTRY = 16
_PER_CHANNEL = 4
# Fixed cost of one (tile, Gaussian) pair in units of one (pixel, entry) of compositing (measured on CPU).
_PAIR_OVERHEAD = 12


@dataclass(frozen=True)
class _Chunk:
    """Rectangular pixel blocks of equal size and their padded, depth-ordered Gaussian lists."""

    gaussians: Tensor  # [U, L] indices into the inputs (padding repeats the first entry)
    valid: Tensor  # [U, L] False on padding
    row0: Tensor  # [U] first pixel row of each block
    col0: Tensor  # [U] first pixel column of each block
    rows: int  # block height (the tile size, or less for a band of an oversized tile)
    cols: int  # block width (the tile size)


@dataclass(frozen=True)
class _Plan:
    chunks: list[_Chunk]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def rasterize_torch(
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
    *,
    tile_size: int | None = None,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
) -> tuple[Tensor, Tensor]:  # ([K, H, W] composited values, [H, W] accumulated alpha)
    if (tile_size is not None and tile_size <= 0) or memory_budget <= 0:
        raise ValueError(f"tile_size and memory_budget must be > 0, got {tile_size} and {memory_budget}")
    with torch.no_grad():
        plan = _plan(
            means_cam.detach(), radii.detach(), opacities.detach(), int(values.shape[1]),
            float(fx), float(fy), float(cx), float(cy), int(width), int(height), float(near),
            tile_size, memory_budget,
        )  # fmt: skip
    return _TileRasterize.apply(means_cam, radii, opacities, values, plan)


def _projection(
    means: Tensor, radii: Tensor, fx: float, fy: float, cx: float, cy: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # u, v, sigma_x, sigma_y, each [...]
    """Screen-space centre and footprint, written exactly as in the reference so results agree."""
    z = means[..., 2]
    u = fx * means[..., 0] / z + cx
    v = fy * means[..., 1] / z + cy
    return u, v, fx * radii / z, fy * radii / z


def _plan(
    means: Tensor,
    radii: Tensor,
    opacities: Tensor,
    channels: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float,
    tile: int | None,
    memory_budget: int,
) -> _Plan:
    device = means.device
    kept = torch.nonzero((means[:, 2] > near) & (opacities >= ALPHA_MIN)).squeeze(1)
    kept = kept[torch.argsort(means[kept, 2], stable=True)]
    u, v, sigma_x, sigma_y = (t.double() for t in _projection(means[kept], radii[kept], fx, fy, cx, cy))
    reach = torch.sqrt(2.0 * torch.log(opacities[kept].double() / ALPHA_MIN).clamp(min=0.0))
    col_lo, col_hi = _pixel_range(u, sigma_x * reach, width)
    row_lo, row_hi = _pixel_range(v, sigma_y * reach, height)
    finite = torch.isfinite(u + v + sigma_x + sigma_y)  # NaN would make the int conversion undefined
    on_screen = finite & (col_lo <= col_hi) & (row_lo <= row_hi)
    kept, col_lo, col_hi, row_lo, row_hi = (t[on_screen] for t in (kept, col_lo, col_hi, row_lo, row_hi))
    if tile is None:
        tile = _best_tile_size(col_lo, col_hi, row_lo, row_hi)

    tiles_x = -(-width // tile)
    tx0, ty0 = col_lo // tile, row_lo // tile
    nx, ny = col_hi // tile - tx0 + 1, row_hi // tile - ty0 + 1
    per_gaussian = nx * ny
    owner = torch.repeat_interleave(torch.arange(kept.numel(), device=device), per_gaussian)
    first = torch.cumsum(per_gaussian, 0) - per_gaussian
    local = torch.arange(owner.numel(), device=device) - first[owner]
    tile_id = (ty0[owner] + local // nx[owner]) * tiles_x + tx0[owner] + local % nx[owner]
    # Pairs are generated in depth order; a stable sort by tile keeps that order inside each tile.
    tile_id, by_tile = torch.sort(tile_id, stable=True)
    pair_gaussian = kept[owner[by_tile]]

    n_tiles = tiles_x * -(-height // tile)
    counts = torch.bincount(tile_id, minlength=n_tiles)
    offsets = torch.cumsum(counts, 0) - counts
    busy = torch.nonzero(counts).squeeze(1)
    busy = busy[torch.argsort(counts[busy], stable=True)]
    itemsize = torch.finfo(means.dtype).bits // 8
    chunks = []
    for start, stop, band in _group_tiles(counts[busy].tolist(), tile, channels, itemsize, memory_budget):
        chunks += _make_chunks(busy[start:stop], band, counts, offsets, pair_gaussian, tiles_x, tile, height)
    return _Plan(chunks, fx, fy, cx, cy, width, height)


def _best_tile_size(col_lo: Tensor, col_hi: Tensor, row_lo: Tensor, row_hi: Tensor) -> int:
    """The candidate tile size with the least estimated work for these footprints.

    Compositing costs one unit per (pixel, list entry) of a tile; every (tile, Gaussian) pair adds a
    fixed overhead (binning, sorting, gathering). Small footprints favour small tiles.
    """
    best, best_cost = TILE_CANDIDATES[0], float("inf")
    for tile in TILE_CANDIDATES:
        pairs = ((col_hi // tile - col_lo // tile + 1) * (row_hi // tile - row_lo // tile + 1)).sum()
        cost = float(pairs) * (tile * tile + _PAIR_OVERHEAD)
        if cost < best_cost:
            best, best_cost = tile, cost
    return best


def _pixel_range(centre: Tensor, extent: Tensor, size: int) -> tuple[Tensor, Tensor]:  # int64 [M] each
    """First and last pixel index within [centre - extent, centre + extent], clipped to the image.

    The margin covers rounding in the compositing dtype (the centre's last bits, exp's error).
    """
    margin = 1e-3 + 1e-4 * (centre.abs() + extent)
    lo = torch.ceil((centre - extent - margin).clamp(-1.0, size)).long().clamp(min=0)
    hi = torch.floor((centre + extent + margin).clamp(-1.0, size)).long().clamp(max=size - 1)
    return lo, hi


def _group_tiles(
    counts: list[int], tile: int, channels: int, itemsize: int, budget: int
) -> list[tuple[int, int, int]]:
    """(start, stop, band rows) ranges of the ascending `counts` whose padded chunk fits the budget."""

    def cost(pixels: int, entries: int) -> int:
        return itemsize * (pixels * entries * _PER_PIXEL_ENTRY + (pixels + entries) * channels * _PER_CHANNEL)

    groups: list[tuple[int, int, int]] = []
    start = 0
    while start < len(counts):
        stop = start + 1
        if cost(tile * tile, counts[start]) > budget:
            fitting = (r for r in range(1, tile) if cost(r * tile, counts[start]) <= budget)
            groups.append((start, stop, max(fitting, default=1)))
        else:
            # Lists ascend, so the chunk's padded length is that of its last tile.
            while stop < len(counts) and (stop + 1 - start) * cost(tile * tile, counts[stop]) <= budget:
                stop += 1
            groups.append((start, stop, tile))
        start = stop
    return groups


def _make_chunks(
    tiles: Tensor,  # [T] tile indices, ascending list length
    band: int,
    counts: Tensor,  # [n_tiles]
    offsets: Tensor,  # [n_tiles]
    pair_gaussian: Tensor,  # [P] Gaussian index per (tile, entry) pair, grouped by tile
    tiles_x: int,
    tile: int,
    height: int,
) -> list[_Chunk]:
    """One chunk for the tiles, or one per row band when a single tile is over the budget."""
    n = counts[tiles]
    length = int(n.max())
    entry = torch.arange(length, device=tiles.device)
    valid = entry < n[:, None]
    gaussians = pair_gaussian[offsets[tiles][:, None] + torch.where(valid, entry, 0)]
    row0 = (tiles // tiles_x) * tile
    col0 = (tiles % tiles_x) * tile
    if band == tile:
        return [_Chunk(gaussians, valid, row0, col0, tile, tile)]
    return [
        _Chunk(gaussians, valid, row0 + start, col0, min(band, tile - start), tile)
        for start in range(0, tile, band)
        if int(row0) + start < height
    ]


def _composite_chunk(
    means: Tensor,  # [U, L, 3]
    radii: Tensor,  # [U, L]
    opacities: Tensor,  # [U, L]
    values: Tensor,  # [U, L, K]
    chunk: _Chunk,
    plan: _Plan,
) -> tuple[Tensor, Tensor]:  # ([U, P, K] composited values, [U, P] accumulated alpha), P = rows * cols
    u, v, sigma_x, sigma_y = _projection(means, radii, plan.fx, plan.fy, plan.cx, plan.cy)
    offsets_y = torch.arange(chunk.rows, dtype=means.dtype, device=means.device)
    offsets_x = torch.arange(chunk.cols, dtype=means.dtype, device=means.device)
    rows = chunk.row0.to(means.dtype)[:, None] + offsets_y  # [U, rows]
    cols = chunk.col0.to(means.dtype)[:, None] + offsets_x  # [U, cols]
    # The exponent is separable over a pixel block: both terms on [U, side, L], their sum on [U, P, L].
    term_x = ((cols[:, :, None] - u[:, None, :]) / sigma_x[:, None, :]) ** 2
    term_y = ((rows[:, :, None] - v[:, None, :]) / sigma_y[:, None, :]) ** 2
    exponent = (term_x[:, None, :, :] + term_y[:, :, None, :]).flatten(1, 2)  # [U, P, L]
    gauss = torch.exp(-0.5 * exponent)
    alpha = torch.clamp(opacities[:, None, :] * gauss, max=OPACITY_CLAMP)
    alpha = alpha.masked_fill((alpha < ALPHA_MIN) | ~chunk.valid[:, None, :], 0.0)
    t_after = torch.cumprod(1.0 - alpha, dim=2)
    t_before = torch.cat([torch.ones_like(t_after[:, :, :1]), t_after[:, :, :-1]], dim=2)
    # Skipped entries have alpha = 0 and weigh 0 anyway, so only the termination needs a mask.
    weights = (alpha * t_before).masked_fill(t_after < TRANSMITTANCE_MIN, 0.0)  # [U, P, L]
    return torch.bmm(weights, values), weights.sum(dim=2)


def _chunk_pixels(chunk: _Chunk, plan: _Plan) -> tuple[Tensor, Tensor]:  # flat index [U*P], inside [U*P]
    device = chunk.row0.device
    rows = chunk.row0[:, None] + torch.arange(chunk.rows, device=device)  # [U, rows]
    cols = chunk.col0[:, None] + torch.arange(chunk.cols, device=device)  # [U, cols]
    inside = (rows < plan.height)[:, :, None] & (cols < plan.width)[:, None, :]
    flat = rows[:, :, None] * plan.width + cols[:, None, :]
    return flat.flatten(), inside.flatten()


class _TileRasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, radii, opacities, values, plan: _Plan):  # noqa: ANN001, ANN205
        n_pixels, channels = plan.height * plan.width, values.shape[1]
        image = values.new_zeros(n_pixels, channels)
        accumulated = values.new_zeros(n_pixels)
        for chunk in plan.chunks:
            idx = chunk.gaussians
            out, acc = _composite_chunk(means[idx], radii[idx], opacities[idx], values[idx], chunk, plan)
            flat, inside = _chunk_pixels(chunk, plan)
            image[flat[inside]] = out.flatten(0, 1)[inside]
            accumulated[flat[inside]] = acc.flatten()[inside]
        ctx.save_for_backward(means, radii, opacities, values)
        ctx.plan = plan
        return (
            image.t().contiguous().view(channels, plan.height, plan.width),
            accumulated.view(plan.height, plan.width),
        )

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_image, grad_accumulated):  # noqa: ANN001, ANN205
        inputs = ctx.saved_tensors
        plan: _Plan = ctx.plan
        wanted = ctx.needs_input_grad[:4]
        grads = [torch.zeros_like(t) if need else None for t, need in zip(inputs, wanted, strict=True)]
        channels = inputs[3].shape[1]
        grad_image = grad_image.reshape(channels, plan.height * plan.width).t().contiguous()  # [H*W, K]
        grad_accumulated = grad_accumulated.reshape(-1)
        for chunk in plan.chunks:
            idx = chunk.gaussians
            flat, inside = _chunk_pixels(chunk, plan)
            flat = torch.where(inside, flat, 0)
            shape = (idx.shape[0], chunk.rows * chunk.cols)
            grad_out = torch.where(inside[:, None], grad_image[flat], 0.0).view(*shape, channels)
            grad_acc = torch.where(inside, grad_accumulated[flat], 0.0).view(shape)
            with torch.enable_grad():
                gathered = [t.detach()[idx].requires_grad_(n) for t, n in zip(inputs, wanted, strict=True)]
                out, acc = _composite_chunk(*gathered, chunk, plan)
                leaves = [g for g, need in zip(gathered, wanted, strict=True) if need]
                chunk_grads = iter(
                    torch.autograd.grad((out, acc), leaves, (grad_out, grad_acc), allow_unused=True)
                )
            valid = chunk.valid
            for i, need in enumerate(wanted):
                if not need:
                    continue
                g = next(chunk_grads)
                if g is not None:
                    grads[i].index_add_(0, idx[valid], g[valid])
        return (*grads, None)


@torch.no_grad()
def rasterize_torch_jacobian(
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
    *,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # image [K,H,W], alpha [H,W], [H',W',K,T], [H',W',T]
    """The twin of the compiled kernel's tangent pass: forward-mode AD (`torch.func.jvp`, vectorised over
    the T directions) through the same chunked compositing as `rasterize_torch`, on CPU or CUDA; the
    tangents of every `stride`-th pixel and row are returned."""
    channels = int(values.shape[1])
    tangents = int(means_jacobian.shape[2])
    if values_jacobian is None:
        values_jacobian = values.new_zeros(*values.shape, tangents)
    # The working set grows by the T tangent copies: plan chunks for 1 + T times the memory.
    plan = _plan(
        means_cam, radii, opacities, channels, float(fx), float(fy), float(cx), float(cy), int(width),
        int(height), float(near), None, max(memory_budget // (1 + tangents), 1),
    )  # fmt: skip
    n_pixels = plan.height * plan.width
    image = values.new_zeros(n_pixels, channels)
    accumulated = values.new_zeros(n_pixels)
    image_t = values.new_zeros(tangents, n_pixels, channels)
    accumulated_t = values.new_zeros(tangents, n_pixels)
    for chunk in plan.chunks:
        idx = chunk.gaussians
        (out, acc), (out_t, acc_t) = _chunk_jacobian(
            means_cam[idx], radii[idx], opacities[idx], values[idx], means_jacobian[idx],
            values_jacobian[idx], chunk, plan,
        )  # fmt: skip
        flat, inside = _chunk_pixels(chunk, plan)
        image[flat[inside]] = out.flatten(0, 1)[inside]
        accumulated[flat[inside]] = acc.flatten()[inside]
        image_t[:, flat[inside]] = out_t.flatten(1, 2)[:, inside]
        accumulated_t[:, flat[inside]] = acc_t.flatten(1, 2)[:, inside]
    shape = (plan.height, plan.width)
    return (
        image.t().reshape(channels, *shape),
        accumulated.view(shape),
        image_t.permute(1, 2, 0).reshape(*shape, channels, tangents)[::stride, ::stride].contiguous(),
        accumulated_t.t().reshape(*shape, tangents)[::stride, ::stride].contiguous(),
    )


def _chunk_jacobian(
    means: Tensor,  # [U, L, 3]
    radii: Tensor,  # [U, L]
    opacities: Tensor,  # [U, L]
    values: Tensor,  # [U, L, K]
    means_jacobian: Tensor,  # [U, L, 3, T]
    values_jacobian: Tensor,  # [U, L, K, T]
    chunk: _Chunk,
    plan: _Plan,
) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:  # (([U,P,K], [U,P]), ([T,U,P,K], [T,U,P]))
    """`_composite_chunk` and its derivatives along each of the T columns of the Jacobians."""

    def composite(m: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        return _composite_chunk(m, radii, opacities, v, chunk, plan)

    def along(m_t: Tensor, v_t: Tensor) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
        return torch.func.jvp(composite, (means, values), (m_t, v_t))

    return torch.func.vmap(along, in_dims=-1, out_dims=(None, 0))(means_jacobian, values_jacobian)
