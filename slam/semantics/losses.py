"""Semantic losses of the paper (III-B): L_sem = omega1 L_intra + omega2 L_inter.

- Intra-level, per code level l (``codec.level_slices``), on the pixels that have a class:
  one-hot: cross-entropy of softmax(h_l) against the sibling index; binary: binary cross-entropy of
  sigmoid(b_l) against the bits of the sibling index (summed over the level's bits, so a level's term is the
  negative log-likelihood of its node, like the one-hot term); flat: cross-entropy over all classes (one
  level). Each level's term is a mean over the selected pixels; the levels are summed, as in the paper's
  L_intra = sum_l L_ce and the earlier Hier-SLAM code (which sums per-level ``CrossEntropyLoss()`` means).
- Inter-level (one-hot and binary codes only): a small decoder maps the whole embedding of a pixel to the
  flat classes, cross-entropy against the class index.
- Schedule within a mapping round: omega1 = 1 always; omega2 = 0 for the first eta = 15 iterations
  (``iteration_in_round`` 0..14, counted from 0), then 5. The earlier Hier-SLAM code switches at
  ``iter_mapping >= 14`` (14 iterations off); we follow the paper's eta = 15.

Pixels without a class (void, ids not in the tree) or outside the caller's mask never contribute; a frame with
no such pixel gives a loss of exactly 0 that still back-propagates (zero gradients, no NaN).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from slam.semantics.codec import IGNORE_INDEX, SemanticCodec, SemanticCodecError, SemanticTargets


@dataclass(frozen=True)
class SemanticLossConfig:
    """Weights and schedule of L_sem = omega1 L_intra + omega2 L_inter (paper III-B, Hier-SLAM defaults)."""

    intra_weight: float = 1.0
    """omega1: weight of the intra-level loss, the same at every iteration."""
    inter_weight: float = 5.0
    """omega2 after the warm-up: weight of the inter-level (decoder) loss."""
    inter_warmup: int = 15
    """eta: omega2 is 0 for mapping iterations 0..eta-1 of every mapping round (the decoder is not run)."""
    decoder_hidden: int = 64
    """Width of the decoder's hidden layer. The paper gives none (the earlier Hier-SLAM code has a single
    1x1 convolution); 64 keeps it cheap on a CPU. Decoder + cross-entropy, forward+backward, 160x120 pixels,
    26 -> 101 classes, one thread: ~48 ms at 64, ~81 ms at 128, ~149 ms at 256, ~29 ms for one layer."""
    decoder_lr: float = 5e-4
    """Adam learning rate for the decoder's parameters (the earlier Hier-SLAM code's value)."""
    inter_max_pixels: int | None = None
    """If set, the decoder runs on at most this many randomly drawn labelled pixels per call (an unbiased
    estimate of the same mean, for speed on large images on a CPU); None uses every labelled pixel."""

    def __post_init__(self) -> None:
        for name in ("intra_weight", "inter_weight", "decoder_lr"):
            if getattr(self, name) < 0:
                raise ValueError(f"SemanticLossConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.inter_warmup < 0:
            raise ValueError(f"SemanticLossConfig.inter_warmup must be >= 0, got {self.inter_warmup}")
        if self.decoder_hidden < 1:
            raise ValueError(f"SemanticLossConfig.decoder_hidden must be >= 1, got {self.decoder_hidden}")
        if self.inter_max_pixels is not None and self.inter_max_pixels < 1:
            raise ValueError(
                f"SemanticLossConfig.inter_max_pixels must be >= 1 or None, got {self.inter_max_pixels}"
            )


class InterLevelDecoder(nn.Module):
    """Conv1x1(dim -> hidden) -> ReLU -> Conv1x1(hidden -> classes): the whole embedding to flat logits.

    A 1x1 convolution is the same linear map at every pixel, so the layers are stored as ``nn.Linear``
    (identical parameters) and applied to the pixels the loss selects only.
    """

    def __init__(self, dim: int, num_classes: int, hidden: int = 64) -> None:
        super().__init__()
        if dim < 1 or num_classes < 1 or hidden < 1:
            raise ValueError(
                f"InterLevelDecoder needs positive sizes, got dim={dim}, classes={num_classes}, "
                f"hidden={hidden}"
            )
        self.hidden_layer = nn.Linear(dim, hidden)
        self.output_layer = nn.Linear(hidden, num_classes)

    def forward(self, features: Tensor) -> Tensor:  # [..., dim] -> [..., num_classes] logits
        return self.output_layer(F.relu(self.hidden_layer(features)))

    def decode_image(self, embedding: Tensor) -> Tensor:  # [dim, *S] -> [num_classes, *S] logits
        return self(embedding.movedim(0, -1)).movedim(-1, 0)

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


class SemanticLoss(nn.Module):
    """L_sem for one codec. Call as ``loss(embedding, targets, iteration_in_round, mask)``.

    Holds the inter-level decoder (one-hot and binary codes); optimise ``loss.decoder.parameters()`` with
    ``config.decoder_lr`` alongside the map.
    """

    def __init__(self, codec: SemanticCodec, config: SemanticLossConfig | None = None) -> None:
        super().__init__()
        self.codec = codec
        self.config = config or SemanticLossConfig()
        hierarchical = codec.kind in ("onehot", "binary")
        self.decoder = (
            InterLevelDecoder(codec.dim, codec.num_classes, self.config.decoder_hidden)
            if hierarchical
            else None
        )

    @property
    def decoder_params(self) -> int:
        """Parameter count of the inter-level decoder (0 without one)."""
        return 0 if self.decoder is None else self.decoder.num_params

    @torch.no_grad()
    def leaf_log_probs(self, features: Tensor) -> Tensor:  # [P, dim] -> [P, num_classes]
        """The decoder's flat class log-probabilities (a `leaf_scorer` for ``codec.decode``)."""
        if self.decoder is None:
            raise SemanticCodecError(f"codec {self.codec.kind!r} has no inter-level decoder")
        return F.log_softmax(self.decoder(features.to(self.decoder.output_layer.weight.dtype)), dim=-1)

    def inter_weight_at(self, iteration_in_round: int) -> float:
        """omega2 at mapping iteration `iteration_in_round` (0-based within the round)."""
        if self.decoder is None or iteration_in_round < self.config.inter_warmup:
            return 0.0
        return self.config.inter_weight

    def forward(
        self,
        embedding: Tensor,  # [dim, *S] rendered semantic channels
        targets: SemanticTargets,  # from codec.encode(labels [*S])
        iteration_in_round: int,
        mask: Tensor | None = None,  # [*S] bool: pixels allowed to contribute
        generator: torch.Generator | None = None,  # CPU generator of the inter-level pixel subsample
    ) -> tuple[Tensor, dict[str, Tensor]]:  # (total scalar, detached parts)
        zero = embedding.reshape(-1)[:0].sum()  # exactly 0, connected to the graph
        if self.codec.dim == 0:
            return zero, {"intra": zero.detach(), "inter": zero.detach()}
        self._check_shapes(embedding, targets, mask)
        use = targets.valid if mask is None else targets.valid & mask.bool()
        level_terms = self._intra_terms(embedding, targets.levels, use, zero)
        intra = sum(level_terms, zero)
        inter_weight = self.inter_weight_at(iteration_in_round)
        inter = self._inter_term(embedding, targets.flat, use, zero, generator) if inter_weight > 0 else zero
        total = self.config.intra_weight * intra + inter_weight * inter
        parts = {"intra": intra.detach(), "inter": inter.detach()}
        for level, term in enumerate(level_terms):
            parts[f"intra_level_{level}"] = term.detach()
        return total, parts

    def _check_shapes(self, embedding: Tensor, targets: SemanticTargets, mask: Tensor | None) -> None:
        if embedding.dim() < 1 or embedding.shape[0] != self.codec.dim:
            raise SemanticCodecError(
                f"semantic loss: expected an embedding [{self.codec.dim}, ...] for codec {self.codec.kind}, "
                f"got {tuple(embedding.shape)}"
            )
        if embedding.shape[1:] != targets.flat.shape:
            raise SemanticCodecError(
                f"semantic loss: embedding pixels {tuple(embedding.shape[1:])} do not match the label map "
                f"{tuple(targets.flat.shape)}"
            )
        if mask is not None and mask.shape != targets.flat.shape:
            raise SemanticCodecError(
                f"semantic loss: mask {tuple(mask.shape)} does not match the label map "
                f"{tuple(targets.flat.shape)}"
            )

    def _intra_terms(
        self, embedding: Tensor, levels: Tensor, use: Tensor, zero: Tensor
    ) -> list[Tensor]:  # embedding [dim, *S], levels [Lc, *S], use [*S] -> one scalar per code level
        # Whole-image losses with ignored pixels (about twice as fast on a CPU as gathering the used pixels),
        # summed and divided by the used-pixel count: a mean that is 0, not NaN, when no pixel is used.
        count = use.sum().clamp(min=1)
        terms = []
        for level, (sl, width) in enumerate(
            zip(self.codec.level_slices, self.codec.level_widths, strict=True)
        ):
            target = torch.where(use, levels[level], torch.full_like(levels[level], IGNORE_INDEX))
            if self.codec.kind != "binary":
                logits = embedding[sl].unsqueeze(0)  # [1, n_l, *S]
                ce = F.cross_entropy(logits, target.unsqueeze(0), ignore_index=IGNORE_INDEX, reduction="sum")
                terms.append(ce / count)
            elif width == 0:  # a level with one node carries no bit and no information
                terms.append(zero)
            else:
                shifts = torch.arange(width - 1, -1, -1, device=target.device).reshape(-1, *([1] * use.dim()))
                bits = ((target.clamp(min=0).unsqueeze(0) >> shifts) & 1).to(embedding.dtype)  # [k, *S]
                bce = F.binary_cross_entropy_with_logits(embedding[sl], bits, reduction="none")
                terms.append((bce * use).sum() / count)
        return terms

    def _inter_term(
        self, embedding: Tensor, flat: Tensor, use: Tensor, zero: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        index = use.reshape(-1).nonzero().squeeze(1)
        if index.numel() == 0:
            return zero
        limit = self.config.inter_max_pixels
        if limit is not None and index.numel() > limit:
            # Drawn on the CPU from the caller's generator: a run must not depend on torch's global RNG.
            pick = torch.randperm(index.numel(), generator=generator)[:limit].to(index.device)
            index = index[pick]
        features = embedding.reshape(self.codec.dim, -1).index_select(1, index).T  # [P, dim]
        return F.cross_entropy(self.decoder(features), flat.reshape(-1).index_select(0, index))
