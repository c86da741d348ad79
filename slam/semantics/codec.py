"""Semantic codes built from a class tree (paper III-B): flat, one-hot and binary hierarchical, none.

A class is a path root -> leaf; at tree level l a node is named by its index among its siblings, and n_l
is the largest sibling count at level l. Every codec turns a class into a fixed-length embedding that each
Gaussian carries and the renderer alpha-blends:

- ``flat``: one-hot over all C classes (the degenerate one-level tree), dim = C.
- ``onehot``: per-level one-hot of the sibling index, concatenated; dim D = sum_l n_l, level l occupies
  ``[offset_l, offset_l + n_l)``. The rendered values are logits: level l's class distribution is the softmax
  of its slice.
- ``binary``: per-level binary number of the sibling index, most significant bit first; K = sum_l
  ceil(log2 n_l) bits (a level with a single node costs no bit). The rendered values are bit logits:
  P(bit = 1) = sigmoid(value).
- ``none``: no semantics, dim 0.

Decoding is exact and tree-consistent: every leaf c gets the log-likelihood of its whole path,

    onehot: sum_l log softmax(h_l)[s_l(c)]
    binary: sum_k [b_k(c) log sigmoid(x_k) + (1 - b_k(c)) log sigmoid(-x_k)]
          = x . b(c) + sum_k log sigmoid(-x_k)          (since log sigmoid(x) - log sigmoid(-x) = x)
    flat:   log softmax(h)[c]

computed for all leaves at once as one matrix product per chunk of pixels, and the arg-max leaf is the
prediction. The predicted node at every level is that leaf's ancestor, so the predicted path always exists
(unlike per-level arg-max, which can pick a child of a node it did not pick).

Sibling indices share code slots across subtrees, so a pixel that blends two classes A and B (every object
boundary) can score a third class best: A's ancestors with B's sibling indices below the level where A and
B part. `decode(..., leaf_scorer=...)` adds a second opinion per leaf, the log-probabilities of the
inter-level decoder (`SemanticLoss.leaf_log_probs`), which is trained on whole embeddings, blends included:
the prediction is the arg-max of the sum (a product of the two experts), still a leaf of the tree.
Measured on the synthetic room (160x120, 100 frames, one-hot, every 5th frame): leaf mIoU 56.6 % with the
path alone, 91.1 % with the decoder alone, 92.9 % with the sum.

Label maps hold the dataset's own class ids. Id 0 is void; ids that are not leaves of the tree are treated as
void too (ignored by the losses and metrics) and reported by ``unknown_ids``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from treegen.model import Tree, walk

CodecKind = Literal["flat", "onehot", "binary", "none"]
CODEC_KINDS: tuple[str, ...] = ("flat", "onehot", "binary", "none")
VOID_ID = 0
IGNORE_INDEX = -1
# Pixels scored per matrix product in decode: bounds memory at about DECODE_CHUNK * num_classes floats.
DECODE_CHUNK = 65536


class SemanticCodecError(ValueError):
    """A tree, label map or embedding that a codec cannot work with; the message says what and where."""


@dataclass(frozen=True)
class Hierarchy:
    """The tree flattened into lookup tables, independent of any code.

    Classes are ordered by ascending class id (``class_ids[i]`` is class index i). At level l the distinct
    nodes are numbered 0..num_nodes(l)-1 in depth-first order (their global id at that level);
    ``node_names[l][g]`` names node g. The last level is the classes themselves.
    """

    level_names: tuple[str, ...]
    class_ids: tuple[int, ...]
    class_names: tuple[str, ...]
    level_sizes: tuple[int, ...]  # n_l: the largest sibling count at level l
    node_names: tuple[tuple[str, ...], ...]
    siblings: Tensor  # [C, L] int64 sibling index of class i's ancestor at level l
    nodes: Tensor  # [C, L] int64 global node id of class i's ancestor at level l

    @property
    def num_levels(self) -> int:
        return len(self.level_sizes)

    @property
    def num_classes(self) -> int:
        return len(self.class_ids)

    def num_nodes(self, level: int) -> int:
        return len(self.node_names[level])


def hierarchy_from_tree(tree: Tree) -> Hierarchy:
    """Flatten `tree` (``Tree.paths()``, ``Tree.level_sizes()``); every class must sit at the same depth."""
    paths = tree.paths()
    if not paths:
        raise SemanticCodecError(f"tree {tree.name!r} has no classes: nothing to encode")
    depth = len(next(iter(paths.values())))
    for class_id, path in paths.items():
        if len(path) != depth:
            raise SemanticCodecError(
                f"tree {tree.name!r}: class {class_id} is at depth {len(path)} but others are at depth "
                f"{depth}; a hierarchical code needs every class at the same depth"
            )
    if len(tree.levels) != depth:
        raise SemanticCodecError(
            f"tree {tree.name!r} names {len(tree.levels)} levels ({tree.levels}) but its classes sit at "
            f"depth {depth}"
        )
    class_ids = tuple(sorted(paths))
    names_by_prefix = {info.indices: info.node.name for info in walk(tree.root)}
    node_names: list[tuple[str, ...]] = []
    node_of_prefix: list[dict[tuple[int, ...], int]] = []
    for level in range(depth):
        prefixes = sorted({paths[c][: level + 1] for c in class_ids})
        node_of_prefix.append({p: g for g, p in enumerate(prefixes)})
        node_names.append(tuple(names_by_prefix[p] for p in prefixes))
    siblings = torch.tensor([list(paths[c]) for c in class_ids], dtype=torch.long)
    nodes = torch.tensor(
        [[node_of_prefix[l][paths[c][: l + 1]] for l in range(depth)] for c in class_ids], dtype=torch.long
    )
    return Hierarchy(
        level_names=tuple(tree.levels),
        class_ids=class_ids,
        class_names=tuple(names_by_prefix[paths[c]] for c in class_ids),
        level_sizes=tuple(int(n) for n in tree.level_sizes()),
        node_names=tuple(node_names),
        siblings=siblings,
        nodes=nodes,
    )


@dataclass(frozen=True)
class SemanticTargets:
    """What a label map means for the losses and the metrics (-1 = ignore: void or an id not in the tree)."""

    levels: Tensor  # [Lc, *S] int64 sibling index per code level (flat: the class index, Lc = 1)
    flat: Tensor  # [*S] int64 class index into codec.class_ids
    nodes: Tensor  # [L, *S] int64 global node id per tree level (for per-level mIoU)

    @property
    def valid(self) -> Tensor:  # [*S] bool
        return self.flat >= 0


@dataclass(frozen=True)
class Decoded:
    """A tree-consistent prediction: the best leaf and its ancestors."""

    leaf_index: Tensor  # [*S] int64 index into codec.class_ids
    class_ids: Tensor  # [*S] int64 dataset class id
    nodes: Tensor  # [L, *S] int64 global node id per tree level (root level first, leaf level last)
    siblings: Tensor  # [L, *S] int64 sibling index per tree level
    log_likelihood: Tensor  # [*S] float log-likelihood of the chosen path under the codec's model


@dataclass
class _Tables:
    lookup: Tensor  # [max_id + 1] class id -> class index or -1
    code_siblings: Tensor  # [C, Lc]
    tree_siblings: Tensor  # [C, L]
    tree_nodes: Tensor  # [C, L]
    class_ids: Tensor  # [C]
    codewords: Tensor  # [C, dim] float 0/1


class SemanticCodec:
    """A class <-> embedding code for one tree. Device-agnostic: tables follow the tensors they are used with.

    Code levels (``num_levels``, ``level_slices``, ``level_sizes``, ``level_widths``) describe the embedding:
    for ``onehot`` and ``binary`` they are the tree levels, for ``flat`` a single level of C classes, for
    ``none`` there are none. ``hierarchy`` describes the tree for per-level metrics whatever the code.
    """

    def __init__(self, kind: CodecKind, hierarchy: Hierarchy | None) -> None:
        if kind not in CODEC_KINDS:
            raise SemanticCodecError(f"unknown codec {kind!r}; choose one of {', '.join(CODEC_KINDS)}")
        if kind != "none" and hierarchy is None:
            raise SemanticCodecError(f"codec {kind!r} needs a tree")
        self.kind: str = kind
        self.hierarchy = hierarchy if kind != "none" else None
        if kind == "none":
            sizes: tuple[int, ...] = ()
            widths: tuple[int, ...] = ()
        elif kind == "flat":
            sizes = (hierarchy.num_classes,)
            widths = sizes
        elif kind == "onehot":
            sizes = hierarchy.level_sizes
            widths = sizes
        else:
            sizes = hierarchy.level_sizes
            widths = tuple(_bits_for(n) for n in sizes)
        self.level_sizes: list[int] = list(sizes)
        self.level_widths: list[int] = list(widths)
        offsets = [0]
        for width in widths:
            offsets.append(offsets[-1] + width)
        self.level_slices: list[slice] = [slice(a, b) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
        self.dim: int = offsets[-1]
        self._cpu = self._build_tables() if self.hierarchy is not None else None
        self._by_device: dict[torch.device, _Tables] = {}

    # ----- description -------------------------------------------------------------------------------------
    @property
    def num_levels(self) -> int:
        return len(self.level_slices)

    @property
    def num_classes(self) -> int:
        return 0 if self.hierarchy is None else self.hierarchy.num_classes

    @property
    def class_ids(self) -> Tensor:  # [C] int64, ascending
        if self._cpu is None:
            return torch.zeros(0, dtype=torch.long)
        return self._cpu.class_ids

    def summary(self) -> str:
        """One line per code level: name, nodes, embedding channels."""
        if self.hierarchy is None:
            return "codec none: no semantic channels"
        names = self.hierarchy.level_names if self.kind != "flat" else ("class",)
        lines = [f"codec {self.kind}: {self.dim} channels for {self.num_classes} classes"]
        for name, size, width, sl in zip(
            names, self.level_sizes, self.level_widths, self.level_slices, strict=True
        ):
            lines.append(f"  level {name}: n={size}, channels [{sl.start}, {sl.stop}) ({width})")
        return "\n".join(lines)

    # ----- codes -------------------------------------------------------------------------------------------
    def codewords(self) -> Tensor:  # [C, dim] float 0/1, row i = class_ids[i]
        """The code itself: one-hot entries or bits, as 0/1."""
        return self._require("codewords").codewords.clone()

    def code_vectors(self, scale: float = 1.0) -> Tensor:  # [C, dim] float
        """The ideal embedding per class, in logits: ``decode(code_vectors()[i]) == i``.

        One-hot and flat: `scale` on the class's entries, 0 elsewhere (a softmax only sees differences).
        Binary: +scale for 1-bits and -scale for 0-bits, because a bit is read as sigmoid(value) > 0.5; plain
        0/1 bits would leave every 0-bit undecided (see ``codewords`` for those).
        """
        if scale <= 0:
            raise SemanticCodecError(f"code_vectors scale must be > 0, got {scale}")
        words = self._require("code_vectors").codewords
        if self.kind == "binary":
            return (2.0 * words - 1.0) * scale
        return words * scale

    # ----- labels ------------------------------------------------------------------------------------------
    def encode(self, labels: Tensor) -> SemanticTargets:  # labels [*S] integer class ids
        """Per-level targets for a label map of dataset class ids (any integer dtype, any shape)."""
        tables = self._tables_for(labels, "encode")
        index = self._class_index(_as_ids(labels), tables)
        valid = index >= 0
        safe = index.clamp(min=0)

        def per_level(table: Tensor) -> Tensor:  # table [C, L] -> [L, *S]
            picked = table[safe].movedim(-1, 0)
            return torch.where(valid, picked, torch.full_like(picked, IGNORE_INDEX))

        return SemanticTargets(
            levels=per_level(tables.code_siblings), flat=index, nodes=per_level(tables.tree_nodes)
        )

    def unknown_ids(self, labels: Tensor) -> set[int]:
        """Label ids in `labels` that are neither void (0) nor a class of the tree."""
        tables = self._tables_for(labels, "unknown_ids")
        values = torch.unique(_as_ids(labels))
        known = self._class_index(values, tables) >= 0
        return {int(v) for v in values[~known & (values != VOID_ID)].tolist()}

    def _class_index(self, ids: Tensor, tables: _Tables) -> Tensor:  # [*S] int64 -> [*S] class index or -1
        max_id = tables.lookup.numel() - 1
        inside = (ids >= 0) & (ids <= max_id)
        return torch.where(inside, tables.lookup[ids.clamp(0, max_id)], torch.full_like(ids, IGNORE_INDEX))

    # ----- embeddings --------------------------------------------------------------------------------------
    def path_log_likelihood(self, features: Tensor) -> Tensor:  # [P, dim] -> [P, C]
        """Log-likelihood of every class's whole path given per-pixel embeddings (see module docstring)."""
        tables = self._tables_for(features, "path_log_likelihood")
        if features.dim() != 2 or features.shape[1] != self.dim:
            raise SemanticCodecError(
                f"path_log_likelihood: expected [P, {self.dim}] embeddings, got {tuple(features.shape)}"
            )
        x = features.float()
        if self.kind == "flat":
            return F.log_softmax(x, dim=-1)
        words = tables.codewords.to(x.dtype)
        if self.kind == "onehot":
            level_logp = torch.cat([F.log_softmax(x[:, sl], dim=-1) for sl in self.level_slices], dim=-1)
            return level_logp @ words.T
        return x @ words.T + F.logsigmoid(-x).sum(dim=-1, keepdim=True)

    @torch.no_grad()
    def decode(
        self,
        embedding: Tensor,
        channel_dim: int = 0,
        leaf_scorer: Callable[[Tensor], Tensor] | None = None,  # [P, dim] -> [P, C] log-scores per leaf
    ) -> Decoded:
        """Best tree path per pixel. `embedding` holds ``dim`` channels along `channel_dim`
        (renders: [dim, H, W] with the default 0; per-Gaussian or channels-last: ``channel_dim=-1``).
        `leaf_scorer`'s log-scores are added to the path log-likelihoods before the arg-max (see the module
        docstring); `log_likelihood` stays the path's own."""
        tables = self._tables_for(embedding, "decode")
        if embedding.dim() == 0 or embedding.shape[channel_dim] != self.dim:
            raise SemanticCodecError(
                f"decode: expected {self.dim} channels along dim {channel_dim} for codec {self.kind}, "
                f"got shape {tuple(embedding.shape)}"
            )
        channels_last = embedding.movedim(channel_dim, -1)
        spatial = channels_last.shape[:-1]
        features = channels_last.reshape(-1, self.dim)
        best = torch.empty(features.shape[0], dtype=torch.long, device=embedding.device)
        best_ll = torch.empty(features.shape[0], dtype=torch.float32, device=embedding.device)
        for start in range(0, features.shape[0], DECODE_CHUNK):
            chunk = features[start : start + DECODE_CHUNK]
            path_ll = self.path_log_likelihood(chunk)
            scores = path_ll if leaf_scorer is None else path_ll + self._leaf_scores(leaf_scorer, chunk)
            choice = scores.argmax(dim=-1)
            best[start : start + DECODE_CHUNK] = choice
            best_ll[start : start + DECODE_CHUNK] = path_ll.gather(1, choice[:, None]).squeeze(1)
        best = best.reshape(spatial)
        return Decoded(
            leaf_index=best,
            class_ids=tables.class_ids[best],
            nodes=tables.tree_nodes[best].movedim(-1, 0),
            siblings=tables.tree_siblings[best].movedim(-1, 0),
            log_likelihood=best_ll.reshape(spatial),
        )

    def _leaf_scores(self, leaf_scorer: Callable[[Tensor], Tensor], features: Tensor) -> Tensor:
        scores = leaf_scorer(features)
        if tuple(scores.shape) != (features.shape[0], self.num_classes):
            raise SemanticCodecError(
                f"decode: leaf_scorer returned shape {tuple(scores.shape)}, expected "
                f"[{features.shape[0]}, {self.num_classes}] (one log-score per pixel and class)"
            )
        return scores.float()

    # ----- tables ------------------------------------------------------------------------------------------
    def _build_tables(self) -> _Tables:
        hierarchy = self.hierarchy
        class_ids = torch.tensor(hierarchy.class_ids, dtype=torch.long)
        lookup = torch.full((int(class_ids.max()) + 1,), IGNORE_INDEX, dtype=torch.long)
        lookup[class_ids] = torch.arange(len(class_ids))
        if self.kind == "flat":
            code_siblings = torch.arange(len(class_ids)).unsqueeze(1)
        else:
            code_siblings = hierarchy.siblings
        return _Tables(
            lookup=lookup,
            code_siblings=code_siblings,
            tree_siblings=hierarchy.siblings,
            tree_nodes=hierarchy.nodes,
            class_ids=class_ids,
            codewords=self._codewords_for(code_siblings),
        )

    def _codewords_for(self, code_siblings: Tensor) -> Tensor:  # [C, Lc] -> [C, dim]
        words = torch.zeros(code_siblings.shape[0], self.dim)
        for level, (sl, width) in enumerate(zip(self.level_slices, self.level_widths, strict=True)):
            index = code_siblings[:, level]
            if self.kind == "binary":
                shifts = torch.arange(width - 1, -1, -1)
                words[:, sl] = ((index.unsqueeze(1) >> shifts) & 1).float()
            else:
                words[:, sl] = F.one_hot(index, width).float()
        return words

    def _require(self, what: str) -> _Tables:
        if self._cpu is None:
            raise SemanticCodecError(
                f"{what}: codec 'none' carries no semantics; use --codec flat|onehot|binary for labels"
            )
        return self._cpu

    def _tables_for(self, like: Tensor, what: str) -> _Tables:
        cpu = self._require(what)
        device = like.device
        if device.type == "cpu":
            return cpu
        if device not in self._by_device:
            self._by_device[device] = _Tables(**{k: v.to(device) for k, v in vars(cpu).items()})
        return self._by_device[device]


def _as_ids(labels: Tensor) -> Tensor:  # [*S] any integer dtype -> [*S] int64
    if labels.dtype.is_floating_point or labels.dtype.is_complex or labels.dtype == torch.bool:
        raise SemanticCodecError(f"labels must be an integer tensor of class ids, got dtype {labels.dtype}")
    return labels.long()


def _bits_for(n: int) -> int:
    """Bits to number n siblings: ceil(log2 n), exactly (0 for a single node)."""
    return max(n - 1, 0).bit_length()


def build_codec(tree: Tree | None, kind: str) -> SemanticCodec:
    """The codec of `kind` for `tree` (``none`` needs no tree)."""
    if kind not in CODEC_KINDS:
        raise SemanticCodecError(f"unknown codec {kind!r}; choose one of {', '.join(CODEC_KINDS)}")
    if kind == "none":
        return SemanticCodec("none", None)
    if tree is None:
        raise SemanticCodecError(f"codec {kind!r} needs a tree (--tree)")
    return SemanticCodec(kind, hierarchy_from_tree(tree))
