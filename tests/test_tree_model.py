"""Tree model: accessors, canonical bytes, load/save, every validation rule (with JSON paths), statistics."""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import pytest

from treegen.classlist import class_list_sha256, parse_class_list
from treegen.errors import TreegenError
from treegen.model import (
    Group,
    Leaf,
    Provenance,
    Tree,
    TreeValidationError,
    load_tree,
    parse_tree,
    save_tree,
    validate_tree,
)
from treegen.schema import tree_schema
from treegen.stats import bits_for, tree_stats

KITCHEN = Path(__file__).parent / "fixtures" / "trees" / "kitchen.json"


@pytest.fixture
def kitchen() -> Tree:
    return load_tree(KITCHEN)


@pytest.fixture
def data() -> dict:
    """The kitchen tree file as plain JSON data, to break by hand."""
    return json.loads(KITCHEN.read_text(encoding="utf-8"))


def problems_of(data: dict) -> list[str]:
    with pytest.raises(TreeValidationError) as info:
        parse_tree(json.dumps(data), "kitchen.json")
    assert str(info.value).startswith("kitchen.json: invalid tree")
    return [str(problem) for problem in info.value.problems]


def make_tree(root: Group, levels: list[str], classes: list[Leaf]) -> Tree:
    provenance = Provenance(
        tool_version="0.1.0", class_list_sha256=class_list_sha256(classes), llm_backend="curated"
    )
    return Tree(name="t", levels=levels, provenance=provenance, classes=classes, root=root)


# ------------------------------------------------------------------------------------------- accessors


def test_accessors_of_the_kitchen_tree(kitchen):
    assert kitchen.num_levels == 3
    assert [leaf.name for leaf in kitchen.leaves()] == [
        "wall",
        "floor",
        "chair",
        "table",
        "cup",
        "plate",
        "fork",
        "lamp",
    ]
    assert kitchen.paths() == {
        1: (0, 0, 0), 2: (0, 0, 1), 3: (0, 1, 0), 5: (0, 1, 1),
        7: (1, 0, 0), 8: (1, 0, 1), 9: (1, 0, 2), 12: (1, 1, 0),
    }  # fmt: skip
    assert kitchen.names_path(9) == ("Small", "Tableware", "fork")
    assert kitchen.level_sizes() == [2, 2, 3]
    with pytest.raises(TreegenError, match="class id 4 is not in tree 'kitchen'"):
        kitchen.names_path(4)


def test_graph_view_is_a_tree_with_path_ids(kitchen):
    graph = kitchen.graph()
    assert nx.is_arborescence(graph)
    assert graph.number_of_nodes() == 1 + 2 + 4 + 8
    assert graph.nodes["root/Small/Tableware"] == {"name": "Tableware", "level": 1, "index": 0}
    assert graph.nodes["root/Small/Tableware/fork"] == {"name": "fork", "level": 2, "index": 2, "class_id": 9}
    assert list(graph.successors("root/Large")) == ["root/Large/Structure", "root/Large/Furniture"]
    leaves = [n for n in graph if graph.out_degree(n) == 0]
    assert sorted(graph.nodes[n]["class_id"] for n in leaves) == [1, 2, 3, 5, 7, 8, 9, 12]


# ------------------------------------------------------------------------------- bytes and files


def test_serialisation_is_deterministic_and_a_load_save_fixpoint(kitchen, tmp_path):
    assert kitchen.to_json() == kitchen.model_copy(deep=True).to_json()
    out = tmp_path / "again.json"
    save_tree(kitchen, out)
    assert out.read_bytes() == KITCHEN.read_bytes()
    save_tree(load_tree(out), out)
    assert out.read_bytes() == KITCHEN.read_bytes()
    text = out.read_text(encoding="utf-8")
    assert text.endswith("}\n") and "\r" not in text and '\n  "schema_version": 1,' in text


def test_save_refuses_an_invalid_tree_and_leaves_the_old_file(kitchen, tmp_path):
    out = tmp_path / "tree.json"
    save_tree(kitchen, out)
    before = out.read_bytes()
    broken = kitchen.model_copy(deep=True)
    broken.root.children[1].children[1].children.clear()  # Small/Lighting is now empty
    with pytest.raises(
        TreeValidationError, match=r"\$\.root\.children\[1\]\.children\[1\]: group 'Lighting' is empty"
    ):
        save_tree(broken, out)
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["tree.json"]  # no temporary file left behind


def test_missing_and_non_utf8_tree_files(tmp_path):
    with pytest.raises(TreegenError, match="tree file not found"):
        load_tree(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_bytes(b'{\n  "name": "caf\xe9"\n}\n')
    with pytest.raises(TreegenError, match=r"bad\.json:2: not valid UTF-8 \(byte 0xe9 at byte 14 of"):
        load_tree(bad)


def test_the_schema_is_valid_draft_2020_12():
    from jsonschema import Draft202012Validator

    schema = tree_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    Draft202012Validator.check_schema(schema)


# ---------------------------------------------------------------------------------- load errors


@pytest.mark.parametrize("keep", [0.05, 0.3, 0.5, 0.77, 0.999])
def test_truncated_file_reports_line_and_column(keep):
    text = KITCHEN.read_text(encoding="utf-8")
    cut = text[: int(len(text) * keep)]
    with pytest.raises(TreegenError) as info:
        parse_tree(cut, "kitchen.json")
    message = str(info.value)
    line = int(message.split(":")[1])
    assert line in (cut.rstrip().count("\n") + 1, cut.count("\n") + 1)  # the cut, or the whitespace after it
    assert "not valid JSON" in message and "truncated?" in message


def test_unknown_schema_version_says_which_versions_are_read(data):
    data["schema_version"] = 2
    assert problems_of(data) == ["$.schema_version: unknown schema_version 2; treegen 0.1.0 reads 1"]


def test_unknown_kind(data):
    data["kind"] = "nyu.labels"
    assert problems_of(data) == [
        "$.kind: unknown kind 'nyu.labels'; a treegen tree has kind 'hierslam.semantic_tree'"
    ]


def test_schema_errors_carry_json_paths(data):
    data["root"]["children"][1]["children"][0]["children"][2]["name"] = 5
    del data["root"]["children"][0]["children"][1]["children"]
    data["provenance"]["colour"] = "blue"
    problems = problems_of(data)
    assert "$.root.children[1].children[0].children[2].name: 5 is not of type 'string'" in problems
    assert (
        "$.root.children[0].children[1]: node has neither 'children' (a group) nor 'id' (a class)" in problems
    )
    assert any(p.startswith("$.provenance: Additional properties") and "'colour'" in p for p in problems)


def test_repeated_keys_are_reported_not_silently_dropped():
    text = KITCHEN.read_text(encoding="utf-8").replace(
        '"name": "Tableware",', '"name": "Tableware", "name": "Cups",'
    )
    with pytest.raises(TreeValidationError) as info:
        parse_tree(text, "kitchen.json")
    assert [str(p) for p in info.value.problems] == [
        "$.root.children[1].children[0]: key 'name' appears more than once in this object"
    ]


def test_a_class_twice_and_a_class_missing(data):
    tableware = data["root"]["children"][1]["children"][0]
    tableware["children"][2] = {"id": 3, "name": "chair"}  # fork replaced by a second chair
    problems = problems_of(data)
    assert (
        "$.root.children[1].children[0].children[2]: class 3 'chair' appears twice "
        "(also at $.root.children[0].children[1].children[0])"
    ) in problems
    assert "$.classes[6]: class 9 'fork' is missing from the tree" in problems


def test_a_leaf_that_is_not_a_class(data):
    lighting = data["root"]["children"][1]["children"][1]
    lighting["children"].append({"id": 40, "name": "candle"})
    lighting["children"][0]["name"] = "lamps"
    problems = problems_of(data)
    assert (
        "$.root.children[1].children[1].children[0]: class 12 'lamps' does not match $.classes[7] (12 'lamp')"
        in problems
    )
    assert "$.root.children[1].children[1].children[1]: class 40 'candle' is not in $.classes" in problems


def test_empty_group_and_uneven_depth(data):
    small = data["root"]["children"][1]
    small["children"][1]["children"] = []
    small["children"].append({"id": 12, "name": "lamp"})
    problems = problems_of(data)
    assert (
        "$.root.children[1].children[1]: group 'Lighting' is empty (a group needs at least one child)"
        in problems
    )
    assert (
        "$.root.children[1].children[2]: class 12 'lamp' sits at depth 2, but the tree has 3 levels; "
        "every class must sit at depth 3"
    ) in problems


def test_group_names_unique_among_siblings_and_well_formed(data):
    large = data["root"]["children"][0]
    large["children"][1]["name"] = "structure"
    data["root"]["children"][1]["children"][0]["name"] = "Cups/Plates"
    data["root"]["children"][1]["children"][1]["name"] = "   "
    problems = problems_of(data)
    assert (
        "$.root.children[0].children[1].name: group name 'structure' repeats sibling "
        "$.root.children[0].children[0] ('Structure') under group 'Large': names that differ only in case, "
        "whitespace, '_' or '-' are one name" in problems
    )
    assert (
        "$.root.children[1].children[0].name: group name 'Cups/Plates' contains '/', the path separator"
        in problems
    )
    assert "$.root.children[1].children[1].name: group name is blank" in problems


def test_classes_list_and_provenance_hash_checks(data):
    data["classes"].append({"id": 3, "name": "stool"})
    data["provenance"]["class_list_sha256"] = "0" * 64
    problems = problems_of(data)
    assert "$.classes[8]: class id 3 is listed twice (also $.classes[2])" in problems
    assert any(
        p.startswith("$.provenance.class_list_sha256: does not match the tree's classes") for p in problems
    )


def test_many_problems_are_all_collected_but_the_message_is_bounded(data):
    for leaf in data["root"]["children"][1]["children"][0]["children"]:
        leaf["id"] += 100
    data["classes"] += [{"id": 200 + i, "name": f"extra {i}"} for i in range(30)]
    with pytest.raises(TreeValidationError) as info:
        parse_tree(json.dumps(data), "kitchen.json")
    assert len(info.value.problems) > 30
    message = str(info.value)
    assert message.count("\n  $") == 20
    assert f"... and {len(info.value.problems) - 20} more" in message


def test_validate_against_a_class_list_reports_missing_and_extra(kitchen):
    class_list = parse_class_list(
        "1\twall\n2\tfloor\n3\tchair\n5\ttable\n7\tcup\n8\tdish\n12\tlamp\n13\tsink\n", "x"
    )
    with pytest.raises(TreeValidationError) as info:
        validate_tree(kitchen, class_list, source="kitchen.json")
    problems = [str(p) for p in info.value.problems]
    assert "$.root: class 13 'sink' of the class list is missing from the tree" in problems
    assert (
        "$.root.children[1].children[0].children[1]: class 8 'plate' is called 'dish' in the class list"
        in problems
    )
    assert "$.root.children[1].children[0].children[2]: class 9 'fork' is not in the class list" in problems
    validate_tree(kitchen, list(kitchen.classes))


# --------------------------------------------------------------------------------------- statistics


@pytest.mark.parametrize(("n", "bits"), [(1, 0), (2, 1), (3, 2), (4, 2), (5, 3), (8, 3), (9, 4), (26, 5)])
def test_bits_for(n, bits):
    assert bits_for(n) == bits


def test_stats_of_the_kitchen_tree(kitchen):
    stats = tree_stats(kitchen)
    assert stats.level_sizes == [2, 2, 3]
    assert [level.nodes for level in stats.levels] == [2, 4, 8]
    assert (stats.flat_dims, stats.one_hot_dims, stats.binary_bits) == (8, 7, 4)
    assert stats.one_hot_vs_flat == pytest.approx(7 / 8) and stats.binary_vs_flat == pytest.approx(4 / 8)
    last = stats.levels[2]
    assert (last.min_children, last.mean_children, last.max_children) == (1, 2.0, 3)
    # level balance: 1, 1, mean(2, 2, 3, 1) / 3 = 2/3
    assert stats.balance == pytest.approx((1 + 1 + 2 / 3) / 3)
    assert stats.single_child_groups == 1  # Small/Lighting holds only the lamp


def test_a_complete_tree_is_perfectly_balanced_and_compact():
    classes = [Leaf(id=i + 1, name=f"c{i}") for i in range(2 * 3 * 4)]
    root = Group(
        name="root",
        children=[
            Group(
                name=f"A{a}",
                children=[
                    Group(name=f"B{b}", children=classes[(a * 3 + b) * 4 : (a * 3 + b + 1) * 4])
                    for b in range(3)
                ],
            )
            for a in range(2)
        ],
    )
    stats = tree_stats(make_tree(root, ["a", "b", "class"], classes))
    assert (stats.one_hot_dims, stats.binary_bits, stats.flat_dims) == (2 + 3 + 4, 1 + 2 + 2, 24)
    assert stats.balance == pytest.approx(1.0)
    assert stats.single_child_groups == 0
    assert json.loads(json.dumps(stats.to_dict()))["level_sizes"] == [2, 3, 4]
