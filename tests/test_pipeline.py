"""The generation pipeline: validator loop under fault injection, group counts, provenance, bad input."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from class_lists import NYU40

from treegen.cli import main as treegen_main
from treegen.errors import TreegenError
from treegen.llm.base import LLMRequest
from treegen.llm.cache import ResponseCache, read_entry
from treegen.model import Leaf, load_tree, validate_tree
from treegen.pipeline import (
    AnswerProblem,
    BuildOptions,
    build_tree,
    clean_group_name,
    group_bounds,
    parse_grouping,
    parse_levels,
)
from treegen.stats import tree_stats

NAMES = ["chair", "table", "lamp", "mug", "book", "sofa", "bed", "plant", "rug", "clock", "vase", "desk"]
CLASSES = [Leaf(id=i, name=name) for i, name in enumerate(NAMES, start=1)]
QUIET: Callable[[str], None] = lambda message: None  # noqa: E731


class HashEmbedder:
    """Deterministic pseudo shape vectors, so these tests do not depend on the proxy meshes."""

    name = "test-hash"

    def embed(self, names):
        return np.array([[b / 255 for b in hashlib.sha256(n.encode()).digest()[:6]] for n in names])


def honest_answer(request: LLMRequest) -> dict[str, list[str]]:
    """A correct answer: the items dealt into the smallest allowed number of groups."""
    items = list(request.items)
    if "existing_groups" in request.context:
        return {next(iter(request.context["existing_groups"])): items}
    k = max(1, min(request.context["min_groups"], len(items)))
    groups = {
        f"{request.stage.title()}{'-'.join(request.context.get('path', []))}G{i}": items[i::k]
        for i in range(k)
    }
    return {name: members for name, members in groups.items() if members}


class ScriptedBackend:
    """Answers request number i with script[i](request) (text), then honestly; logs every request."""

    name = "scripted"
    model = "script-1"

    def __init__(
        self,
        script: dict[int, Callable[[LLMRequest], str]] | None = None,
        fallback: Callable[[LLMRequest], str] | None = None,
    ) -> None:
        self.script = script or {}
        self.fallback = fallback or (lambda request: json.dumps(honest_answer(request)))
        self.requests: list[LLMRequest] = []

    def complete(self, request: LLMRequest) -> str:
        self.requests.append(request)
        return self.script.get(len(self.requests) - 1, self.fallback)(request)


def build(backend, levels=("size", "function", "geometry"), classes=CLASSES, **options):
    return build_tree(
        classes, backend, HashEmbedder(), BuildOptions(levels=levels, **options), progress=QUIET
    )


def leaf_names(tree) -> list[str]:
    return sorted(leaf.name for leaf in tree.leaves())


def test_honest_backend_builds_a_valid_tree_with_uniform_depth_and_provenance():
    backend = ScriptedBackend()
    tree, report = build(backend, seed=7)
    validate_tree(tree, CLASSES)
    assert tree.levels == ["size", "function", "geometry", "class"]
    assert leaf_names(tree) == sorted(NAMES)
    assert report.requests == len(backend.requests) and report.reprompts == report.format_retries == 0
    provenance = tree.provenance
    assert (provenance.llm_backend, provenance.llm_model, provenance.seed) == (
        "scripted",
        "hierslam-offline-v1",
        7,
    )
    assert provenance.shape_source == "test-hash"
    assert sorted(provenance.prompts_sha256) == [
        "function_grouping.v1.txt",
        "geometry_refine.v1.txt",
        "size_grouping.v1.txt",
    ]
    # The request contract with the offline backend.
    size, first_function = backend.requests[0], backend.requests[1]
    assert (
        size.stage == "size"
        and list(size.items) == NAMES
        and set(size.context) == {"min_groups", "max_groups"}
    )
    assert first_function.stage == "function"
    assert set(first_function.context) == {
        "parent",
        "path",
        "level",
        "min_groups",
        "max_groups",
        "function_depth",
    }
    assert first_function.context["path"] == [first_function.context["parent"]]
    assert first_function.context["function_depth"] == 0 and first_function.context["level"] == 1
    geometry = [r for r in backend.requests if r.stage == "geometry"]
    for request in geometry:
        assert set(request.context) == {"parent", "path", "clusters", "min_groups", "max_groups"}
        clustered = [m for members in request.context["clusters"].values() for m in members]
        assert sorted(clustered) == sorted(request.items)
    assert sum(len(r.items) for r in geometry) == len(NAMES)


def test_validator_repairs_broken_json_omissions_extras_duplicates_and_case():
    def faulty(request: LLMRequest) -> str:
        items = list(request.items)
        return json.dumps(
            {
                "Small Things": [
                    items[0].upper() + " ",
                    items[1],
                    "unicorn",
                ],  # case/space variant + an extra
                "small things": [items[2]],  # same group name, other spelling: merged
                "Large/Heavy": [items[3], items[1]],  # a '/' in the name, and a duplicate
                "Empty": ["dragon"],  # only an extra: the group vanishes
                # items[4:] omitted: re-prompted
            }
        )

    backend = ScriptedBackend(
        {0: lambda r: '{"SmallItems": ["chair", ', 1: faulty, 2: lambda r: "not json at all"}
    )
    tree, report = build(backend)
    validate_tree(tree, CLASSES)
    assert leaf_names(tree) == sorted(NAMES)
    assert [group.name for group in tree.root.children] == ["Small Things", "Large & Heavy"]
    assert report.format_retries == 2 and report.reprompts == 1
    assert (report.extras_dropped, report.duplicates_dropped, report.groups_merged) == (2, 1, 1)
    retry = backend.requests[1]
    assert "attempt 1" in retry.prompt and "not valid JSON" in retry.prompt
    follow_up = backend.requests[3]  # after the unusable "not json at all" answer to the re-prompt
    assert follow_up.stage == "size" and list(follow_up.items) == NAMES[4:]
    assert follow_up.context["existing_groups"] == {
        "Small Things": ["chair", "table", "lamp"],
        "Large & Heavy": ["mug"],
    }


def test_an_item_the_backend_never_places_is_a_clear_error():
    def never_lamp(request: LLMRequest) -> str:
        answer = honest_answer(request)
        return json.dumps(
            {name: [m for m in members if m != "lamp"] or ["lamp-less"] for name, members in answer.items()}
        )

    with pytest.raises(TreegenError) as info:
        build(ScriptedBackend(fallback=never_lamp), max_rounds=3)
    message = str(info.value)
    assert "size grouping of all classes" in message
    assert "1 item(s) still missing after 3 re-prompts (3 requests, all answered by the backend): " in message
    assert message.endswith(": lamp")


def test_re_prompts_answered_by_the_cache_say_so(tmp_path: Path):
    """A re-prompt that repeats an earlier request is answered by the cache, not the model; the message
    says how many answers really came from the backend."""

    def never_lamp(request: LLMRequest) -> str:
        groups = honest_answer(request).items()
        return json.dumps({name: [m for m in members if m != "lamp"] or ["x"] for name, members in groups})

    cache = tmp_path / "cache"
    with pytest.raises(TreegenError) as info:
        build(ResponseCache(cache, "record", ScriptedBackend(fallback=never_lamp)))
    assert (
        "after 5 re-prompts (5 requests: 4 answers replayed from the response cache, 1 by the backend)"
        in str(info.value)
    )
    with pytest.raises(TreegenError) as info:
        build(ResponseCache(cache, "replay"))
    assert (
        "after 5 re-prompts (all 5 answers replayed from the response cache; the backend was not asked again)"
        in str(info.value)
    )


def test_missing_items_deep_in_the_tree_name_the_parent_path():
    def drop_sofa_below_level_0(request: LLMRequest) -> str:
        answer = honest_answer(request)
        if request.stage == "function":
            answer = {name: [m for m in members if m != "sofa"] for name, members in answer.items()}
        return json.dumps(
            {name: members for name, members in answer.items() if members} or {"None": ["ghost"]}
        )

    with pytest.raises(TreegenError, match=r"function grouping of SizeG\d: .*still missing.*: sofa"):
        build(ScriptedBackend(fallback=drop_sofa_below_level_0))


def test_hopeless_answers_end_with_the_last_problem():
    with pytest.raises(
        TreegenError,
        match=r"size grouping of all classes: no usable answer after 4 attempts; "
        r"last problem: the top level is not a JSON object",
    ):
        build(ScriptedBackend(fallback=lambda r: "[1, 2, 3]"))
    with pytest.raises(TreegenError, match="none of its group members is one of the listed items"):
        build(ScriptedBackend(fallback=lambda r: '{"Animals": ["cat", "dog"]}'))


def test_a_wrong_group_count_is_re_asked_then_accepted_with_a_warning():
    def one_group_per_item(request: LLMRequest) -> str:
        if request.stage == "size":
            return json.dumps({f"G{i}": [item] for i, item in enumerate(request.items)})
        return json.dumps(honest_answer(request))

    messages: list[str] = []
    tree, report = build_tree(
        CLASSES,
        ScriptedBackend(fallback=one_group_per_item),
        HashEmbedder(),
        BuildOptions(levels=("size", "function")),
        progress=messages.append,
    )
    assert report.format_retries == 3 and report.count_warnings == 1
    assert any(
        "it has 12 groups, but between 2 and 3 were asked for; keeping that answer" in m for m in messages
    )
    assert len(tree.root.children) == 12
    validate_tree(tree, CLASSES)


def test_the_same_answers_give_the_same_bytes(tmp_path: Path):
    first, _ = build(ResponseCache(tmp_path, "record", ScriptedBackend()))
    second, report = build(ResponseCache(tmp_path, "replay"))
    assert first.to_json() == second.to_json()
    assert report.cached == report.requests
    assert second.provenance.llm_backend == "scripted"  # the backend that answered, not the cache


def test_group_bounds_spread_leaves_evenly():
    assert group_bounds(101, 5) == (2, 4)  # round(101 ** 0.2) = 3 groups
    assert group_bounds(549, 5) == (3, 5)
    assert group_bounds(2, 3) == (1, 1)  # too few to split: a pass-through group
    assert group_bounds(1, 2) == (1, 1)
    assert group_bounds(4, 2) == (2, 3)
    assert group_bounds(3, 2) == (1, 3)  # two groups would leave a single item alone
    for n in range(1, 200):
        for levels_left in range(1, 6):
            low, high = group_bounds(n, levels_left)
            assert 1 <= low <= high <= n


def test_parse_levels_checks_the_order():
    assert parse_levels("size, function,function,geometry") == ("size", "function", "function", "geometry")
    assert parse_levels(["size"]) == ("size",)
    for bad, reason in [
        ("", "empty"),
        ("size,colour", "unknown level 'colour' at position 2"),
        ("function,size", "'size' must be the first"),
        ("size,geometry,function", "last level"),
    ]:
        with pytest.raises(TreegenError, match=reason):
            parse_levels(bad)


def test_parse_grouping_accepts_fences_and_keeps_repeated_keys():
    assert parse_grouping('```json\n{"A": ["x"], "A": "y"}\n```') == [("A", ["x"]), ("A", ["y"])]
    assert clean_group_name("  Tables/Desks\n") == "Tables & Desks"
    for text, problem in [
        ("", "empty"),
        ('{"": ["x"]}', "empty name"),
        ('{"A": [1]}', "not a list of item"),
        ("{}", "no groups"),
    ]:
        with pytest.raises(AnswerProblem, match=problem):
            parse_grouping(text)


# --- the CLI on bad input, and the offline backend on lists it has never seen -----------------------------


def write_classes(path: Path, names: list[str]) -> Path:
    path.write_text("".join(f"{i}\t{name}\n" for i, name in enumerate(names, start=1)), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "class list not found"),
        (b"", "the class list is empty"),
        (b"1\tchair\n", "only one class"),
        (b"1\tchair\n2\tcaf\xe9\n", r":2: not valid UTF-8"),
        (b"1\tchair\n2\tChair \n", "duplicate class name"),
    ],
)
def test_bad_class_lists_fail_clearly_without_output(tmp_path: Path, capsys, content, message):
    classes = tmp_path / "classes.txt"
    if content is not None:
        classes.write_bytes(content)
    out = tmp_path / "tree.json"
    assert treegen_main(["build", "--classes", str(classes), "--llm", "offline", "-o", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == (
        ["classes.txt"] if content is not None else []
    )


def test_replay_of_an_unknown_list_fails_without_output(tmp_path: Path, capsys):
    classes = write_classes(tmp_path / "mine.txt", ["teapot", "kettle", "toaster"])
    out = tmp_path / "tree.json"
    assert treegen_main(["build", "--classes", str(classes), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "replay: no cached response for the 'size' request" in err and "prompt begins:" in err
    assert not out.exists()


def test_offline_build_of_an_unseen_list_via_the_cli(tmp_path: Path, capsys):
    classes = write_classes(tmp_path / "nyu40.txt", NYU40)
    out, cache = tmp_path / "nyu40.json", tmp_path / "cache"
    assert treegen_main(["build", "--classes", str(classes), "--llm", "offline", "-o", str(out)]) == 0
    tree = load_tree(out)
    assert tree.name == "nyu40" and tree.num_levels == 5
    assert leaf_names(tree) == sorted(NYU40)
    assert tree.provenance.llm_backend == "offline" and tree.provenance.shape_source == "proxy-mesh-v1"
    err = capsys.readouterr().err
    assert "one-hot dims:" in err and "binary bits:" in err and "backend:      offline" in err

    # Recorded, then replayed from that cache: same bytes, and the provenance still says "offline".
    recorded, replayed = tmp_path / "recorded.json", tmp_path / "replayed.json"
    assert (
        treegen_main(
            [
                "build",
                "--classes",
                str(classes),
                "--llm",
                "offline",
                "--cache",
                str(cache),
                "-o",
                str(recorded),
            ]
        )
        == 0
    )
    assert treegen_main(["build", "--classes", str(classes), "--cache", str(cache), "-o", str(replayed)]) == 0
    assert out.read_bytes() == recorded.read_bytes() == replayed.read_bytes()
    assert "cache" in capsys.readouterr().err


def test_thousands_of_classes_build_offline(tmp_path: Path):
    names = [f"object type {i:04d}" for i in range(3000)]
    classes = [Leaf(id=i, name=name) for i, name in enumerate(names, start=1)]
    from treegen.llm.offline import OfflineBackend
    from treegen.shapes import ProxyMeshEmbedder

    tree, report = build_tree(classes, OfflineBackend(), ProxyMeshEmbedder(), BuildOptions(), progress=QUIET)
    validate_tree(tree, classes)
    stats = tree_stats(tree)
    assert stats.num_levels == 5 and stats.flat_dims == 3000
    assert stats.one_hot_dims < 3000 / 10


def test_stdout_output_is_the_tree(tmp_path: Path, capsys):
    classes = write_classes(tmp_path / "few.txt", NAMES)
    assert treegen_main(["build", "--classes", str(classes), "--llm", "offline"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["name"] == "few"
    assert "treegen build:" in captured.err and "treegen build:" not in captured.out


def test_cli_option_mistakes_are_clear(tmp_path: Path, capsys):
    classes = write_classes(tmp_path / "few.txt", NAMES)
    for argv, message in [
        (["--llm", "openai"], "--llm openai needs --model"),
        (["--llm", "replay", "--record"], "--record needs a backend"),
        (["--llm", "offline", "--base-url", "http://x"], "--base-url only applies to --llm openai"),
        (["--llm", "offline", "--levels", "size,shape"], "unknown level 'shape'"),
        (["--llm", "offline", "--meshes", str(tmp_path / "nope")], "not a folder"),
    ]:
        assert treegen_main(["build", "--classes", str(classes), *argv]) == 2, argv
        assert message in capsys.readouterr().err


def test_ctrl_c_leaves_no_output_and_a_consistent_cache(tmp_path: Path, monkeypatch, capsys):
    from treegen.llm import offline

    answered = []
    original = offline.OfflineBackend.complete

    def interrupted_on_the_third_request(self, request):
        if len(answered) == 2:
            raise KeyboardInterrupt
        answered.append(request)
        return original(self, request)

    monkeypatch.setattr(offline.OfflineBackend, "complete", interrupted_on_the_third_request)
    classes = write_classes(tmp_path / "nyu40.txt", NYU40)
    out, cache = tmp_path / "tree.json", tmp_path / "cache"
    argv = ["build", "--classes", str(classes), "--llm", "offline", "--cache", str(cache), "-o", str(out)]
    assert treegen_main(argv) == 130
    assert "interrupted; no output was written" in capsys.readouterr().err
    assert not out.exists()
    entries = sorted(cache.iterdir())
    assert len(entries) == 2 and all(p.suffix == ".json" for p in entries)  # complete entries, no temp files
    for entry in entries:
        read_entry(entry, entry.stem)


def test_user_meshes_feed_the_geometric_level(tmp_path: Path):
    import trimesh

    names = ["chair", "table", "lamp", "mug", "book", "sofa"]
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i, name in enumerate(names):
        trimesh.creation.box(extents=(1.0, 1.0 + i, 0.2 + 0.3 * i)).export(meshes / f"{name}.obj")
    classes = write_classes(tmp_path / "six.txt", names)
    out = tmp_path / "six.json"
    argv = ["build", "--classes", str(classes), "--llm", "offline", "--meshes", str(meshes), "-o", str(out)]
    assert treegen_main(argv) == 0
    tree = load_tree(out)
    assert tree.provenance.shape_source.startswith("mesh-dir-v1:")
    assert leaf_names(tree) == sorted(names)
