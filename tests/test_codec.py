"""Semantic codecs on tiny trees with known answers (and the shipped trees when they exist)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from slam.semantics import SemanticCodecError, build_codec, hierarchy_from_tree
from slam.semantics.palette import colorize, hierarchy_palettes, legend_image, level_colors, write_png
from treegen.model import Group, Leaf, Provenance, Tree, load_tree

REPO = Path(__file__).resolve().parents[1]
KINDS = ("flat", "onehot", "binary")


def make_tree(name: str, root_children: list, levels: list[str]) -> Tree:
    leaves: list[Leaf] = []

    def collect(node: Group | Leaf) -> None:
        if isinstance(node, Leaf):
            leaves.append(node)
        else:
            for child in node.children:
                collect(child)

    root = Group(name="root", children=root_children)
    collect(root)
    provenance = Provenance(tool_version="test", class_list_sha256="0" * 64, llm_backend="test")
    return Tree(
        name=name, levels=levels, provenance=provenance, classes=sorted(leaves, key=lambda x: x.id), root=root
    )


def uneven_tree() -> Tree:
    """3 levels, n = [2, 3, 5]; ids 1..12 except 13 (unknown) and 15 (pliers)."""
    return make_tree(
        "uneven",
        [
            Group(
                name="Big",
                children=[
                    Group(
                        name="Furniture",
                        children=[
                            Leaf(id=3, name="chair"),
                            Leaf(id=5, name="table"),
                            Leaf(id=7, name="sofa"),
                        ],
                    ),
                    Group(name="Structure", children=[Leaf(id=1, name="wall")]),
                ],
            ),
            Group(
                name="Small",
                children=[
                    Group(name="Tableware", children=[Leaf(id=2, name="cup"), Leaf(id=4, name="plate")]),
                    Group(name="Decor", children=[Leaf(id=6, name="vase")]),
                    Group(
                        name="Tools",
                        children=[
                            Leaf(id=9, name="hammer"),
                            Leaf(id=8, name="saw"),
                            Leaf(id=10, name="drill"),
                            Leaf(id=11, name="knife"),
                            Leaf(id=15, name="pliers"),
                        ],
                    ),
                ],
            ),
        ],
        ["size", "function", "class"],
    )


def single_group_tree() -> Tree:
    """2 levels, n = [1, 3]: the first level has one node (0 bits in the binary code)."""
    return make_tree(
        "single",
        [Group(name="All", children=[Leaf(id=2, name="a"), Leaf(id=4, name="b"), Leaf(id=6, name="c")])],
        ["group", "class"],
    )


TREES = {"uneven": uneven_tree, "single": single_group_tree}


def test_dimensions_follow_the_level_sizes():
    tree = uneven_tree()
    assert tree.level_sizes() == [2, 3, 5]
    flat, onehot, binary = (build_codec(tree, kind) for kind in KINDS)
    assert (flat.dim, onehot.dim, binary.dim) == (12, 2 + 3 + 5, 1 + 2 + 3)
    assert onehot.level_slices == [slice(0, 2), slice(2, 5), slice(5, 10)]
    assert binary.level_slices == [slice(0, 1), slice(1, 3), slice(3, 6)]
    assert onehot.level_sizes == binary.level_sizes == [2, 3, 5]
    assert (flat.num_levels, onehot.num_levels, binary.num_levels) == (1, 3, 3)
    assert flat.class_ids.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 15]
    single = build_codec(single_group_tree(), "binary")
    assert single.dim == 2 and single.level_widths == [0, 2] and single.level_slices[0] == slice(0, 0)


@pytest.mark.parametrize("tree_file", ["replica_v2.json", "scannet_v2.json"])
def test_shipped_tree_dimensions(tree_file):
    path = REPO / "trees" / tree_file
    if not path.exists():
        pytest.skip(f"{path} not built yet")
    tree = load_tree(path)
    sizes = tree.level_sizes()
    assert build_codec(tree, "onehot").dim == sum(sizes)
    assert build_codec(tree, "binary").dim == sum(math.ceil(math.log2(n)) for n in sizes)
    assert build_codec(tree, "flat").dim == len(tree.paths())
    # compression the paper relies on: far fewer channels than flat
    assert build_codec(tree, "onehot").dim < build_codec(tree, "flat").dim / 2


def test_known_codewords_and_targets():
    tree = uneven_tree()
    onehot, binary, flat = (build_codec(tree, kind) for kind in ("onehot", "binary", "flat"))
    pliers = onehot.class_ids.tolist().index(15)
    assert onehot.codewords()[pliers].tolist() == [0, 1, 0, 0, 1, 0, 0, 0, 0, 1]
    assert binary.codewords()[pliers].tolist() == [1, 1, 0, 1, 0, 0]  # 1 | 10 | 100, most significant first
    assert binary.code_vectors(scale=2.0)[pliers].tolist() == [2, 2, -2, 2, -2, -2]

    labels = torch.tensor([[15, 3], [0, 13]])
    targets = onehot.encode(labels)
    assert targets.levels[:, 0, 0].tolist() == [1, 2, 4]  # Small / Tools / pliers (5th child)
    assert targets.levels[:, 0, 1].tolist() == [0, 0, 0]  # Big / Furniture / chair
    assert (targets.levels[:, 1, :] == -1).all()  # void and an id not in the tree
    assert targets.flat.tolist() == [[pliers, 2], [-1, -1]]
    hierarchy = onehot.hierarchy
    assert [hierarchy.node_names[0][g] for g in targets.nodes[:, 0, 0].tolist()[:1]] == ["Small"]
    assert [hierarchy.node_names[l][g] for l, g in enumerate(targets.nodes[:, 0, 0].tolist())] == [
        "Small",
        "Tools",
        "pliers",
    ]
    assert hierarchy.node_names[1] == ("Furniture", "Structure", "Tableware", "Decor", "Tools")
    assert flat.encode(labels).levels.tolist() == [[[pliers, 2], [-1, -1]]]
    assert binary.encode(labels).levels.tolist() == targets.levels.tolist()


@pytest.mark.parametrize("tree_name", sorted(TREES))
@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_every_class(tree_name, kind):
    tree = TREES[tree_name]()
    codec = build_codec(tree, kind)
    decoded = codec.decode(codec.code_vectors(), channel_dim=-1)
    assert decoded.leaf_index.tolist() == list(range(codec.num_classes))
    assert decoded.class_ids.tolist() == codec.class_ids.tolist()
    paths = tree.paths()
    for i, class_id in enumerate(codec.class_ids.tolist()):
        assert tuple(decoded.siblings[:, i].tolist()) == paths[class_id]
    # encode(labels) and decode(ideal embedding) agree pixel by pixel
    labels = codec.class_ids.reshape(1, -1)
    targets = codec.encode(labels)
    image = codec.code_vectors()[targets.flat].movedim(-1, 0)  # [dim, 1, C]
    assert torch.equal(codec.decode(image).nodes, targets.nodes)


@pytest.mark.parametrize("kind", KINDS)
def test_noisy_codes_decode_to_their_class(kind):
    codec = build_codec(uneven_tree(), kind)
    generator = torch.Generator().manual_seed(0)
    clean = codec.code_vectors(scale=4.0).repeat(20, 1)
    noisy = clean + 0.3 * torch.randn(clean.shape, generator=generator)
    assert codec.decode(noisy, channel_dim=-1).leaf_index.tolist() == list(range(codec.num_classes)) * 20


@pytest.mark.parametrize("tree_name", sorted(TREES))
@pytest.mark.parametrize("kind", KINDS)
def test_random_logits_always_decode_to_a_real_path(tree_name, kind):
    tree = TREES[tree_name]()
    codec = build_codec(tree, kind)
    generator = torch.Generator().manual_seed(1)
    logits = 3.0 * torch.randn(codec.dim, 16, 16, generator=generator)
    decoded = codec.decode(logits)
    paths = tree.paths()
    hierarchy = codec.hierarchy
    for class_id, siblings, nodes in zip(
        decoded.class_ids.flatten().tolist(),
        decoded.siblings.reshape(hierarchy.num_levels, -1).T.tolist(),
        decoded.nodes.reshape(hierarchy.num_levels, -1).T.tolist(),
        strict=True,
    ):
        assert tuple(siblings) == paths[class_id]
        row = hierarchy.class_ids.index(class_id)
        assert nodes == hierarchy.nodes[row].tolist()
    # the decoded leaf is the arg-max of the exact path log-likelihood
    scores = codec.path_log_likelihood(logits.reshape(codec.dim, -1).T)
    assert torch.equal(decoded.leaf_index.flatten(), scores.argmax(dim=1))
    assert torch.allclose(decoded.log_likelihood.flatten(), scores.max(dim=1).values)


def test_decode_is_tree_consistent_where_per_level_argmax_is_not():
    codec = build_codec(uneven_tree(), "onehot")
    # per level: Big, third child, fifth child -- Big has no third child, so that path does not exist
    logits = torch.tensor([2.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 3.0])
    decoded = codec.decode(logits, channel_dim=-1)
    # best real path: Small/Tools/pliers (-2.127 - 0.095 - 0.182 = -2.403) beats Big/Furniture/chair (-6.39)
    assert int(decoded.class_ids) == 15
    assert decoded.siblings.tolist() == [1, 2, 4]
    by_hand = (
        (-2 - math.log(1 + math.exp(-2))) + (3 - math.log(2 + math.exp(3))) + (3 - math.log(4 + math.exp(3)))
    )
    assert float(decoded.log_likelihood) == pytest.approx(by_hand, abs=1e-5)


def test_binary_log_likelihood_matches_bitwise_sum():
    codec = build_codec(uneven_tree(), "binary")
    x = torch.tensor([[0.5, -1.0, 2.0, 0.3, -0.7, 1.2]])
    words = codec.codewords()
    by_hand = (words * torch.log(torch.sigmoid(x)) + (1 - words) * torch.log(torch.sigmoid(-x))).sum(dim=1)
    assert torch.allclose(codec.path_log_likelihood(x)[0], by_hand, atol=1e-6)


def test_batched_shapes():
    codec = build_codec(uneven_tree(), "onehot")
    labels = torch.randint(0, 16, (2, 3, 4, 5))
    targets = codec.encode(labels)
    assert targets.levels.shape == (3, 2, 3, 4, 5) and targets.flat.shape == (2, 3, 4, 5)
    assert targets.nodes.shape == (3, 2, 3, 4, 5)
    image = torch.randn(codec.dim, 4, 5)
    assert codec.decode(image).nodes.shape == (3, 4, 5)
    batch = torch.randn(2, codec.dim, 4, 5)
    by_frame = codec.decode(batch, channel_dim=1)
    assert by_frame.class_ids.shape == (2, 4, 5)
    assert torch.equal(by_frame.class_ids[1], codec.decode(batch[1]).class_ids)
    gaussians = torch.randn(7, codec.dim)
    assert codec.decode(gaussians, channel_dim=-1).leaf_index.shape == (7,)
    assert codec.decode(torch.randn(codec.dim, 0, 5)).leaf_index.shape == (0, 5)


def test_unknown_ids_are_reported_and_ignored():
    codec = build_codec(uneven_tree(), "binary")
    labels = torch.tensor([[0, 13, 3], [99, 70000, 15]], dtype=torch.int32)
    assert codec.unknown_ids(labels) == {13, 99, 70000}
    targets = codec.encode(labels)
    assert targets.valid.tolist() == [[False, False, True], [False, False, True]]
    assert codec.unknown_ids(torch.tensor([1, 2, 0])) == set()
    assert codec.encode(torch.tensor([[3]], dtype=torch.uint8)).flat.tolist() == [[2]]
    as_uint16 = torch.tensor([[15, 13]], dtype=torch.int32).to(torch.uint16)  # what 16-bit label PNGs load as
    assert codec.encode(as_uint16).flat.tolist() == [[11, -1]] and codec.unknown_ids(as_uint16) == {13}


def test_errors_say_what_is_wrong():
    tree = uneven_tree()
    with pytest.raises(SemanticCodecError, match="choose one of flat, onehot, binary, none"):
        build_codec(tree, "ternary")
    with pytest.raises(SemanticCodecError, match="needs a tree"):
        build_codec(None, "onehot")
    codec = build_codec(tree, "onehot")
    with pytest.raises(SemanticCodecError, match="integer"):
        codec.encode(torch.zeros(2, 2))
    with pytest.raises(SemanticCodecError, match="expected 10 channels"):
        codec.decode(torch.zeros(6, 2, 2))
    none = build_codec(tree, "none")
    assert none.dim == 0 and none.num_levels == 0 and none.num_classes == 0
    with pytest.raises(SemanticCodecError, match="codec 'none' carries no semantics"):
        none.encode(torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(SemanticCodecError, match="codec 'none'"):
        none.decode(torch.zeros(0, 2, 2))
    uneven = make_tree(
        "deep", [Group(name="G", children=[Leaf(id=1, name="a")]), Leaf(id=2, name="b")], ["group", "class"]
    )
    with pytest.raises(SemanticCodecError, match="class 2 is at depth 1"):
        hierarchy_from_tree(uneven)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    codec = build_codec(uneven_tree(), "binary")
    labels = torch.randint(0, 16, (8, 8))
    logits = torch.randn(codec.dim, 8, 8)
    assert torch.equal(codec.encode(labels.cuda()).levels.cpu(), codec.encode(labels).levels)
    assert torch.equal(codec.decode(logits.cuda()).class_ids.cpu(), codec.decode(logits).class_ids)


def test_palette_is_deterministic_distinct_and_legend_renders(tmp_path):
    colors = level_colors(120)
    assert np.array_equal(colors, level_colors(120))
    assert len({tuple(c) for c in colors.tolist()}) == 120
    assert colors.sum(axis=1).min() > 0  # black is reserved for void
    codec = build_codec(uneven_tree(), "onehot")
    palettes = hierarchy_palettes(codec.hierarchy)
    assert [len(p) for p in palettes] == [2, 5, 12]
    rgb = colorize(np.array([[0, -1], [1, 0]]), palettes[0])
    assert rgb[0, 1].tolist() == [0, 0, 0] and rgb[0, 0].tolist() == palettes[0][0].tolist()
    with pytest.raises(ValueError, match="no colour"):
        colorize(np.array([5]), palettes[0])
    legend = legend_image(list(codec.hierarchy.node_names[2]), palettes[2], title="class")
    assert legend.dtype == np.uint8 and legend.ndim == 3 and legend.shape[2] == 3
    swatch = palettes[2][3]
    assert (np.abs(legend.astype(int) - swatch).sum(axis=2) == 0).any()
    assert legend_image(["x"] * 61, level_colors(61)).shape[1] > legend.shape[1]  # 3 columns
    write_png(tmp_path / "legend.png", legend)
    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(tmp_path / "legend.png")), legend)


def test_leaf_scorer_resolves_blends_that_the_path_alone_decodes_to_a_third_class():
    """A boundary pixel mixing chair (0, 0, 0) and saw (1, 2, 1): sibling slots are shared across subtrees, so
    chair's ancestors with saw's last sibling index name table (0, 0, 1), a class on neither side."""
    codec = build_codec(uneven_tree(), "onehot")
    index = {class_id: i for i, class_id in enumerate(codec.class_ids.tolist())}
    chair, saw = codec.code_vectors(scale=4.0)[[index[3], index[8]]]
    last = codec.level_slices[-1]
    blend = 0.6 * chair + 0.4 * saw
    blend[last] = 0.4 * chair[last] + 0.6 * saw[last]
    assert codec.decode(blend[None], channel_dim=-1).class_ids.tolist() == [5]  # table

    def boundary_opinion(features):  # a decoder that has seen such pixels: chair or saw, mostly chair
        scores = torch.full((features.shape[0], codec.num_classes), math.log(0.01))
        scores[:, index[3]], scores[:, index[8]] = math.log(0.6), math.log(0.3)
        return scores

    decoded = codec.decode(blend[None], channel_dim=-1, leaf_scorer=boundary_opinion)
    assert decoded.class_ids.tolist() == [3]
    # the reported log-likelihood is the chosen path's own, not the sum with the scorer's opinion
    expected = codec.path_log_likelihood(blend[None])[0, index[3]]
    assert decoded.log_likelihood.item() == pytest.approx(expected.item())


def test_leaf_scorer_of_the_wrong_shape_is_rejected():
    codec = build_codec(uneven_tree(), "binary")
    with pytest.raises(SemanticCodecError, match=r"leaf_scorer returned shape \(4, 3\)"):
        codec.decode(torch.zeros(codec.dim, 2, 2), leaf_scorer=lambda f: torch.zeros(f.shape[0], 3))
