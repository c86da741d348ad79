"""Semantic losses against hand computations on a 2x2 image, gradients, schedule, masks and void frames."""

from __future__ import annotations

import math

import pytest
import torch

from slam.semantics import SemanticCodecError, SemanticLoss, SemanticLossConfig, build_codec
from treegen.model import Group, Leaf, Provenance, Tree

# Labels of the 2x2 image: a (id 1), c (id 3) / void, b (id 2).
LABELS = torch.tensor([[1, 3], [0, 2]])


def small_tree() -> Tree:
    """n = [2, 2]: G0 {a=1, b=2}, G1 {c=3}. a -> (0, 0), b -> (0, 1), c -> (1, 0)."""
    root = Group(
        name="root",
        children=[
            Group(name="G0", children=[Leaf(id=1, name="a"), Leaf(id=2, name="b")]),
            Group(name="G1", children=[Leaf(id=3, name="c")]),
        ],
    )
    provenance = Provenance(tool_version="test", class_list_sha256="0" * 64, llm_backend="test")
    classes = [Leaf(id=1, name="a"), Leaf(id=2, name="b"), Leaf(id=3, name="c")]
    return Tree(name="small", levels=["group", "class"], provenance=provenance, classes=classes, root=root)


def image(pixels: dict[tuple[int, int], list[float]]) -> torch.Tensor:  # -> [dim, 2, 2]
    values = torch.tensor([[pixels[(0, 0)], pixels[(0, 1)]], [pixels[(1, 0)], pixels[(1, 1)]]])
    return values.movedim(-1, 0).clone().requires_grad_(True)


def ce(logits: list[float], target: int) -> float:
    return -logits[target] + math.log(sum(math.exp(v) for v in logits))


def softplus(x: float) -> float:
    return math.log(1 + math.exp(x))


ONEHOT_PIXELS = {
    (0, 0): [1.0, 0.0, 2.0, 0.0],  # a: level 0 -> 0, level 1 -> 0
    (0, 1): [0.0, 0.0, 0.0, 1.0],  # c: level 0 -> 1, level 1 -> 0
    (1, 0): [9.0, -9.0, 9.0, -9.0],  # void: must not count
    (1, 1): [0.5, -0.5, 0.0, 0.0],  # b: level 0 -> 0, level 1 -> 1
}
ONEHOT_LEVEL0 = (ce([1, 0], 0) + ce([0, 0], 1) + ce([0.5, -0.5], 0)) / 3
ONEHOT_LEVEL1 = (ce([2, 0], 0) + ce([0, 1], 0) + ce([0, 0], 1)) / 3


def onehot_loss(**config) -> SemanticLoss:
    return SemanticLoss(build_codec(small_tree(), "onehot"), SemanticLossConfig(**config))


def test_onehot_intra_level_by_hand():
    loss = onehot_loss()
    codec = loss.codec
    total, parts = loss(image(ONEHOT_PIXELS), codec.encode(LABELS), iteration_in_round=0)
    assert float(parts["intra_level_0"]) == pytest.approx(ONEHOT_LEVEL0, abs=1e-6)
    assert float(parts["intra_level_1"]) == pytest.approx(ONEHOT_LEVEL1, abs=1e-6)
    assert total.item() == pytest.approx(ONEHOT_LEVEL0 + ONEHOT_LEVEL1, abs=1e-6)
    assert float(parts["inter"]) == 0.0


def test_binary_intra_level_by_hand():
    codec = build_codec(small_tree(), "binary")
    assert codec.dim == 2
    pixels = {(0, 0): [1.0, -2.0], (0, 1): [0.5, 0.5], (1, 0): [5.0, 5.0], (1, 1): [-1.0, 3.0]}
    # bits: a = 0|0, c = 1|0, b = 0|1 ; BCE(x, y) = softplus(x) - y x
    level0 = (softplus(1.0) + softplus(0.5) - 0.5 + softplus(-1.0)) / 3
    level1 = (softplus(-2.0) + softplus(0.5) + softplus(3.0) - 3.0) / 3
    total, parts = SemanticLoss(codec)(image(pixels), codec.encode(LABELS), iteration_in_round=0)
    assert float(parts["intra_level_0"]) == pytest.approx(level0, abs=1e-6)
    assert float(parts["intra_level_1"]) == pytest.approx(level1, abs=1e-6)
    assert total.item() == pytest.approx(level0 + level1, abs=1e-6)


def test_binary_multi_bit_level_sums_its_bits_and_single_node_level_is_free():
    root = Group(
        name="root",
        children=[
            Group(name="All", children=[Leaf(id=1, name="a"), Leaf(id=2, name="b"), Leaf(id=3, name="c")])
        ],
    )
    tree = small_tree().model_copy(update={"root": root})
    codec = build_codec(tree, "binary")
    assert codec.level_widths == [0, 2]
    pixels = {(0, 0): [1.0, -1.0], (0, 1): [0.5, 2.0], (1, 0): [5.0, 5.0], (1, 1): [-1.0, 0.0]}
    # level 1 bits: a = 00, b = 01, c = 10; a level's term is the sum over its bits, averaged over pixels
    a = softplus(1.0) + softplus(-1.0)
    c = softplus(0.5) - 0.5 + softplus(2.0)
    b = softplus(-1.0) + softplus(0.0)
    total, parts = SemanticLoss(codec)(image(pixels), codec.encode(LABELS), iteration_in_round=0)
    assert float(parts["intra_level_0"]) == 0.0
    assert float(parts["intra_level_1"]) == pytest.approx((a + b + c) / 3, abs=1e-6)
    assert total.item() == pytest.approx((a + b + c) / 3, abs=1e-6)


def test_flat_cross_entropy_by_hand_and_no_decoder():
    codec = build_codec(small_tree(), "flat")
    loss = SemanticLoss(codec)
    assert loss.decoder is None and loss.decoder_params == 0
    pixels = {
        (0, 0): [2.0, 0.0, 0.0],
        (0, 1): [0.0, 1.0, 0.0],
        (1, 0): [0.0, 0.0, 0.0],
        (1, 1): [0.0, 0.0, 1.0],
    }
    expected = (ce([2, 0, 0], 0) + ce([0, 1, 0], 2) + ce([0, 0, 1], 1)) / 3
    total, parts = loss(image(pixels), codec.encode(LABELS), iteration_in_round=50)
    assert total.item() == pytest.approx(expected, abs=1e-6)
    assert float(parts["inter"]) == 0.0


def set_decoder(loss: SemanticLoss) -> None:
    with torch.no_grad():
        loss.decoder.hidden_layer.weight.copy_(torch.eye(4))
        loss.decoder.hidden_layer.bias.zero_()
        loss.decoder.output_layer.weight.copy_(torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1]]))
        loss.decoder.output_layer.bias.zero_()


def test_inter_level_loss_by_hand_and_schedule():
    loss = onehot_loss(decoder_hidden=4)
    set_decoder(loss)
    targets = loss.codec.encode(LABELS)
    # logits = W relu(h); classes in id order a, b, c
    inter = (ce([1, 0, 2], 0) + ce([0, 0, 1], 2) + ce([0.5, 0, 0], 1)) / 3
    total, parts = loss(image(ONEHOT_PIXELS), targets, iteration_in_round=15)
    assert float(parts["inter"]) == pytest.approx(inter, abs=1e-6)
    assert total.item() == pytest.approx(ONEHOT_LEVEL0 + ONEHOT_LEVEL1 + 5.0 * inter, abs=1e-5)
    assert [loss.inter_weight_at(i) for i in (0, 14, 15, 59)] == [0.0, 0.0, 5.0, 5.0]
    warm_total, warm_parts = loss(image(ONEHOT_PIXELS), targets, iteration_in_round=14)
    assert warm_total.item() == pytest.approx(ONEHOT_LEVEL0 + ONEHOT_LEVEL1, abs=1e-6)
    assert float(warm_parts["inter"]) == 0.0
    custom = onehot_loss(decoder_hidden=4, intra_weight=2.0, inter_weight=0.5, inter_warmup=0)
    set_decoder(custom)
    total, _ = custom(image(ONEHOT_PIXELS), targets, iteration_in_round=0)
    assert total.item() == pytest.approx(2.0 * (ONEHOT_LEVEL0 + ONEHOT_LEVEL1) + 0.5 * inter, abs=1e-5)


def test_gradients_reach_embedding_and_decoder_only_where_they_should():
    loss = onehot_loss()
    targets = loss.codec.encode(LABELS)
    embedding = image(ONEHOT_PIXELS)
    total, _ = loss(embedding, targets, iteration_in_round=3)
    total.backward()
    assert all(p.grad is None for p in loss.decoder.parameters())  # warm-up: decoder not run
    grad = embedding.grad
    assert grad[:, 1, 0].abs().sum() == 0  # void pixel
    assert (grad[:, 0, 0].abs().sum() > 0) and (grad[:, 1, 1].abs().sum() > 0)
    embedding = image(ONEHOT_PIXELS)
    total, _ = loss(embedding, targets, iteration_in_round=20)
    total.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.decoder.parameters())
    assert embedding.grad[:, 1, 0].abs().sum() == 0


def test_mask_equals_voiding_the_pixel():
    loss = onehot_loss()
    mask = torch.tensor([[False, True], [True, True]])
    masked, _ = loss(image(ONEHOT_PIXELS), loss.codec.encode(LABELS), 20, mask=mask)
    voided, _ = loss(image(ONEHOT_PIXELS), loss.codec.encode(torch.tensor([[0, 3], [0, 2]])), 20)
    assert masked.item() == pytest.approx(voided.item(), abs=1e-6)


@pytest.mark.parametrize("kind", ["flat", "onehot", "binary"])
def test_all_void_frame_gives_zero_without_nan(kind):
    codec = build_codec(small_tree(), kind)
    loss = SemanticLoss(codec)
    embedding = torch.randn(codec.dim, 2, 2, requires_grad=True)
    for labels, mask in (
        (torch.zeros(2, 2, dtype=torch.long), None),
        (LABELS, torch.zeros(2, 2, dtype=torch.bool)),
        (torch.full((2, 2), 77), None),
    ):
        total, parts = loss(embedding, codec.encode(labels), iteration_in_round=30, mask=mask)
        assert total.item() == 0.0 and all(float(v) == 0.0 for v in parts.values())
        assert set(parts) == {"intra", "inter"} | {f"intra_level_{l}" for l in range(codec.num_levels)}
        total.backward()
        assert torch.equal(embedding.grad, torch.zeros_like(embedding))


def test_none_codec_loss_is_zero():
    codec = build_codec(None, "none")
    loss = SemanticLoss(codec)
    total, parts = loss(torch.zeros(0, 3, 3), None, iteration_in_round=30)
    assert total.item() == 0.0 and loss.decoder_params == 0 and float(parts["inter"]) == 0.0


def test_inter_max_pixels_draws_a_subset_for_the_decoder():
    loss = onehot_loss(decoder_hidden=4, inter_max_pixels=1)
    set_decoder(loss)
    targets = loss.codec.encode(LABELS)
    per_pixel = {round(v, 5) for v in (ce([1, 0, 2], 0), ce([0, 0, 1], 2), ce([0.5, 0, 0], 1))}
    torch.manual_seed(0)
    seen = set()
    for _ in range(20):
        total, parts = loss(image(ONEHOT_PIXELS), targets, 20)
        assert float(parts["intra"]) == pytest.approx(ONEHOT_LEVEL0 + ONEHOT_LEVEL1, abs=1e-6)  # all pixels
        seen.add(round(float(parts["inter"]), 5))
    assert seen <= per_pixel and len(seen) > 1
    everything = onehot_loss(decoder_hidden=4, inter_max_pixels=3)
    set_decoder(everything)
    inter = sum(per_pixel) / 3
    assert float(everything(image(ONEHOT_PIXELS), targets, 20)[1]["inter"]) == pytest.approx(inter, abs=1e-4)


def test_decoder_size_and_image_decoding():
    loss = onehot_loss()
    dim, classes, hidden = 4, 3, 64
    assert loss.decoder_params == dim * hidden + hidden + hidden * classes + classes
    logits = loss.decoder.decode_image(torch.randn(dim, 5, 6))
    assert logits.shape == (classes, 5, 6)


def test_leaf_log_probs_are_the_decoders_normalised_opinion_and_need_a_decoder():
    loss = onehot_loss()
    features = torch.randn(7, 4, dtype=torch.float64)
    log_probs = loss.leaf_log_probs(features)
    assert log_probs.shape == (7, 3) and not log_probs.requires_grad
    assert torch.allclose(log_probs.exp().sum(-1), torch.ones(7))
    assert torch.equal(log_probs.argmax(-1), loss.decoder(features.float()).argmax(-1))
    flat = SemanticLoss(build_codec(small_tree(), "flat"))
    with pytest.raises(SemanticCodecError, match="no inter-level decoder"):
        flat.leaf_log_probs(torch.zeros(1, 3))


def test_shape_errors_and_bad_config():
    loss = onehot_loss()
    targets = loss.codec.encode(LABELS)
    with pytest.raises(SemanticCodecError, match=r"expected an embedding \[4, ...\]"):
        loss(torch.zeros(3, 2, 2), targets, 0)
    with pytest.raises(SemanticCodecError, match="do not match the label map"):
        loss(torch.zeros(4, 3, 2), targets, 0)
    with pytest.raises(SemanticCodecError, match="mask"):
        loss(torch.zeros(4, 2, 2), targets, 0, mask=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="inter_weight must be >= 0"):
        SemanticLossConfig(inter_weight=-1.0)
    with pytest.raises(ValueError, match="inter_max_pixels"):
        SemanticLossConfig(inter_max_pixels=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("kind", ["flat", "onehot", "binary"])
def test_cuda_matches_cpu(kind):
    codec = build_codec(small_tree(), kind)
    loss = SemanticLoss(codec)
    embedding = torch.randn(codec.dim, 2, 2)
    expected, _ = loss(embedding, codec.encode(LABELS), 20)
    got, _ = loss.cuda()(embedding.cuda(), codec.encode(LABELS.cuda()), 20)
    assert got.item() == pytest.approx(expected.item(), abs=1e-5)
