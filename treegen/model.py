"""Typed model of a semantic class tree, its canonical JSON form, and its validation.

A tree file is one JSON object:

    {"schema_version": 1, "kind": "hierslam.semantic_tree", "name": ..., "levels": [...],
     "provenance": {...}, "classes": [{"id": 1, "name": "backpack"}, ...],
     "root": {"name": "root", "children": [{"name": "SmallItems", "children": [...]}, ...]}}

Leaves are `{"id": <class id>, "name": <class name>}` with no `children`; every other node is a group
`{"name": ..., "children": [...]}`. `levels[l]` names what level l groups by (level 0 is the first
level under the virtual root; the last level is the classes themselves), so every leaf sits at depth
`len(levels)` below the root and a class's code has one sibling index per level (DESIGN.md "Codes").

Every load validates, in this order: JSON syntax (line and column), schema version and kind, the JSON
Schema (`treegen/tree.schema.json`), then the semantic rules of `validate_tree`; problems are reported
with JSON paths such as `$.root.children[2].children[0].name`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field
from pydantic import ValidationError as PydanticValidationError

from treegen import __version__
from treegen.atomic import atomic_write_text
from treegen.errors import TreegenError
from treegen.names import group_key, normalize_name
from treegen.schema import json_path, schema_problems

if TYPE_CHECKING:
    import networkx as nx

SCHEMA_VERSION = 1
SUPPORTED_SCHEMA_VERSIONS = (1,)
TREE_KIND = "hierslam.semantic_tree"
ROOT_ID = "root"  # node id of the virtual root in `Tree.graph()`
MAX_REPORTED_PROBLEMS = 20
# Label ids are int64 in slam (torch.long label images and codes).
MAX_CLASS_ID = 2**63 - 1
# Levels of a tree, the class level included; Hier-SLAM's trees have 3 to 6. The limit keeps every walk,
# parse and check of a tree file far inside Python's recursion limit.
MAX_LEVELS = 64
# JSON nesting of a tree file with MAX_LEVELS levels: two per level (group object, children list) plus the
# top object, `root` and a class.
MAX_JSON_NESTING = 2 * MAX_LEVELS + 4


class Leaf(BaseModel):
    """A semantic class: the dataset's own label id and its name."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    id: int = Field(ge=1, le=MAX_CLASS_ID, description="Dataset label id (0 is void and never a leaf).")
    name: str = Field(min_length=1)


class Group(BaseModel):
    """An inner node: a named group of sub-groups or classes."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1)
    children: list[Union[Group, Leaf]]  # noqa: UP007 (pydantic resolves the union in this order)


class Provenance(BaseModel):
    """Where a tree came from; enough to rebuild it byte for byte."""

    model_config = ConfigDict(extra="forbid")
    tool_version: str
    class_list_sha256: str = Field(description="sha256 of the class list, canonical `id<TAB>name` lines.")
    prompts_sha256: dict[str, str] = Field(default_factory=dict, description="prompt file name -> sha256")
    llm_backend: str = Field(description="Backend that originally answered: openai, offline, curated, ...")
    llm_model: str | None = None
    seed: int = 0
    shape_source: str | None = Field(default=None, description="proxy, meshes, ... (geometric level)")
    notes: str | None = None


def class_list_sha256(classes: list[Leaf]) -> str:
    """sha256 (hex) of the canonical form of a class list: `id<TAB>name<LF>` lines sorted by id, UTF-8."""
    canonical = "".join(f"{leaf.id}\t{leaf.name}\n" for leaf in sorted(classes, key=lambda leaf: leaf.id))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def parse_class_id(digits: str, where: str, what: str = "class id") -> int:
    """`int(digits)` for digits matched by `[+-]?\\d+`; an id beyond 64 bits is a TreegenError at `where`."""
    if len(digits.lstrip("+-").lstrip("0")) <= len(str(MAX_CLASS_ID)):
        value = int(digits)
        if value <= MAX_CLASS_ID:
            return value
    shown = digits if len(digits) <= 40 else f"{digits[:20]}... ({len(digits)} digits)"
    raise TreegenError(f"{where}: {what} {shown} is beyond 64 bits (at most 2**63 - 1 = {MAX_CLASS_ID})")


@dataclass(frozen=True)
class NodeInfo:
    """A node met while walking a tree (see `walk`)."""

    node: Group | Leaf
    names: tuple[str, ...]  # names from level 0 down to this node (empty for the root)
    indices: tuple[int, ...]  # sibling index at each level, same length as `names`
    json_parts: tuple[str | int, ...]  # location in the tree file, for `json_path`

    @property
    def depth(self) -> int:
        """0 for the root, 1 for level-0 nodes, ..., len(levels) for the classes of a valid tree."""
        return len(self.names)

    @property
    def node_id(self) -> str:
        """Stable path string, e.g. "root/LargeItems/Furniture" (the node id in `Tree.graph()`)."""
        return "/".join((ROOT_ID, *self.names))


def walk(root: Group) -> Iterator[NodeInfo]:
    """All nodes in tree order (pre-order, children in file order), the root first."""
    stack = [NodeInfo(root, (), (), ("root",))]
    while stack:
        info = stack.pop()
        yield info
        if isinstance(info.node, Group):
            children = [
                NodeInfo(
                    child,
                    (*info.names, child.name),
                    (*info.indices, index),
                    (*info.json_parts, "children", index),
                )
                for index, child in enumerate(info.node.children)
            ]
            stack.extend(reversed(children))


class Tree(BaseModel):
    """A versioned semantic tree."""

    model_config = ConfigDict(extra="forbid")
    schema_version: Literal[1] = SCHEMA_VERSION
    kind: Literal["hierslam.semantic_tree"] = TREE_KIND
    name: str
    levels: list[str] = Field(description="What each level groups by, root level first; last is 'class'.")
    provenance: Provenance
    classes: list[Leaf]
    root: Group

    def to_json(self) -> str:
        """Canonical form: same tree -> same bytes (2-space indent, fixed key order, LF, final newline)."""
        return (
            json.dumps(self.model_dump(mode="json", exclude_none=True), indent=2, ensure_ascii=False) + "\n"
        )

    @property
    def num_levels(self) -> int:
        """Number of levels including the class level (= length of every code path)."""
        return len(self.levels)

    def leaves(self) -> list[Leaf]:
        """The classes in tree order (depth first, children in file order)."""
        return [info.node for info in walk(self.root) if isinstance(info.node, Leaf)]

    def paths(self) -> dict[int, tuple[int, ...]]:
        """class id -> sibling index at each level, root level first (the class's hierarchical code)."""
        return {info.node.id: info.indices for info in walk(self.root) if isinstance(info.node, Leaf)}

    def names_path(self, class_id: int) -> tuple[str, ...]:
        """Group names from level 0 down to the class, ending with the class name itself."""
        for info in walk(self.root):
            if isinstance(info.node, Leaf) and info.node.id == class_id:
                return info.names
        raise TreegenError(f"class id {class_id} is not in tree {self.name!r}")

    def level_sizes(self) -> list[int]:
        """n_l for every level: the largest number of siblings at level l (DESIGN.md "Codes")."""
        sizes: list[int] = []
        for info in walk(self.root):
            if isinstance(info.node, Group) and info.node.children:
                while len(sizes) <= info.depth:
                    sizes.append(0)
                sizes[info.depth] = max(sizes[info.depth], len(info.node.children))
        return sizes

    def graph(self) -> nx.DiGraph:
        """networkx view: nodes are path strings ("root/LargeItems/Furniture", classes end in their name).

        Node attributes: `name`, `level` (-1 for the root, 0 for its children, ...), `index` (sibling index),
        and `class_id` for classes. Edges point from parent to child.
        """
        import networkx as nx

        graph = nx.DiGraph(name=self.name)
        for info in walk(self.root):
            attrs: dict[str, Any] = {
                "name": info.node.name,
                "level": info.depth - 1,
                "index": info.indices[-1] if info.indices else 0,
            }
            if isinstance(info.node, Leaf):
                attrs["class_id"] = info.node.id
            graph.add_node(info.node_id, **attrs)
            if info.names:
                graph.add_edge("/".join((ROOT_ID, *info.names[:-1])), info.node_id)
        return graph


@dataclass(frozen=True)
class Problem:
    """One validation problem: where (JSON path, or file:line) and why."""

    where: str
    reason: str

    def __str__(self) -> str:
        return f"{self.where}: {self.reason}"


class TreeValidationError(TreegenError):
    """A tree breaks the format; `problems` lists every problem found (the message shows the first 20)."""

    def __init__(self, source: str, problems: list[Problem]) -> None:
        self.source = source
        self.problems = problems
        shown = "\n".join(f"  {p}" for p in problems[:MAX_REPORTED_PROBLEMS])
        more = len(problems) - MAX_REPORTED_PROBLEMS
        tail = f"\n  ... and {more} more" if more > 0 else ""
        count = "1 problem" if len(problems) == 1 else f"{len(problems)} problems"
        super().__init__(f"{source}: invalid tree ({count}):\n{shown}{tail}")


def parse_tree(text: str, source: str = "<string>") -> Tree:
    """Parse and fully validate tree-file text; `source` names the file in error messages."""
    data = parse_json(text, source)
    _check_version_and_kind(data, source)
    problems = [Problem(path, reason) for path, reason in schema_problems(data)]
    if problems:
        raise TreeValidationError(source, problems)
    try:
        tree = Tree.model_validate(data)
    except PydanticValidationError as exc:  # the schema should have caught it; report it the same way
        raise TreeValidationError(
            source, [Problem(json_path(e["loc"]), f"{e['msg']} (found {e['input']!r})") for e in exc.errors()]
        ) from None
    validate_tree(tree, source=source)
    return tree


def load_tree(path: str | os.PathLike[str]) -> Tree:
    """Read and fully validate a tree file."""
    return parse_tree(read_utf8(path, "tree file"), str(path))


def read_utf8(path: str | os.PathLike[str], what: str) -> str:
    """Text of a UTF-8 file (a leading BOM dropped); errors say what the file is and where a bad byte sits."""
    file = Path(path)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise TreegenError(f"{file}: {what} not found") from None
    except IsADirectoryError:
        raise TreegenError(f"{file}: is a directory, expected a {what}") from None
    except OSError as exc:
        raise TreegenError(f"{file}: cannot read {what}: {exc.strerror}") from None
    bom = b"\xef\xbb\xbf"
    start = len(bom) if data.startswith(bom) else 0
    try:
        return data[start:].decode("utf-8")
    except UnicodeDecodeError as exc:
        offset = start + exc.start
        line = data.count(b"\n", 0, offset) + 1
        column = offset - (data.rfind(b"\n", 0, offset) + 1)
        raise TreegenError(
            f"{file}:{line}: not valid UTF-8 (byte 0x{data[offset]:02x} at byte {column} of the line, "
            f"byte {offset} of the file); save the {what} as UTF-8"
        ) from None


def save_tree(tree: Tree, path: str | os.PathLike[str]) -> None:
    """Validate, then write the canonical bytes atomically (an invalid tree is never written)."""
    validate_tree(tree, source=str(path))
    atomic_write_text(path, tree.to_json())


class _DuplicateKeys(dict):
    """A JSON object that repeated a key (json keeps the last value silently; we report it)."""

    def __init__(self, pairs: list[tuple[str, Any]], duplicates: list[str]) -> None:
        super().__init__(pairs)
        self.duplicates = duplicates


def _object_hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [key for key, _ in pairs]
    duplicates = sorted({key for key in keys if keys.count(key) > 1}) if len(set(keys)) < len(keys) else []
    return _DuplicateKeys(pairs, duplicates) if duplicates else dict(pairs)


def parse_json(text: str, source: str) -> Any:
    """`json.loads` that reports syntax errors with line and column and rejects repeated object keys."""
    try:
        data = json.loads(text, object_pairs_hook=_object_hook)
    except RecursionError:
        raise _too_deep(source) from None
    except json.JSONDecodeError as exc:
        # The parser stops at the end of the text, or at a string the end of the text cut open.
        at_end = exc.pos >= len(text.rstrip()) or (
            exc.msg.startswith("Unterminated string") and "\n" not in text[exc.pos :]
        )
        hint = " (the file ends early: truncated?)" if at_end else ""
        raise TreegenError(f"{source}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}{hint}") from None
    except ValueError as exc:  # an integer of more than 4300 digits
        raise TreegenError(f"{source}: not valid JSON: {exc}") from None
    if _nesting(data) > MAX_JSON_NESTING:
        raise _too_deep(source)
    problems = list(_duplicate_key_problems(data, ()))
    if problems:
        raise TreeValidationError(source, problems)
    return data


def _too_deep(source: str) -> TreegenError:
    return TreegenError(
        f"{source}: JSON nested more than {MAX_JSON_NESTING} deep; a tree has at most {MAX_LEVELS} levels"
    )


def _nesting(value: Any) -> int:
    """How deep objects and arrays nest in a parsed JSON value (1 for a flat object), without recursion;
    stops counting past MAX_JSON_NESTING."""
    deepest = 0
    stack = [(value, 1)]
    while stack and deepest <= MAX_JSON_NESTING:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is not None:
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in children)
    return deepest


def _duplicate_key_problems(value: Any, parts: tuple[str | int, ...]) -> Iterator[Problem]:
    if isinstance(value, _DuplicateKeys):
        for key in value.duplicates:
            yield Problem(json_path(parts), f"key {key!r} appears more than once in this object")
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _duplicate_key_problems(child, (*parts, key))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _duplicate_key_problems(child, (*parts, index))


def _check_version_and_kind(data: Any, source: str) -> None:
    if not isinstance(data, dict):
        raise TreeValidationError(
            source, [Problem("$", f"a tree file is a JSON object, not {type(data).__name__}")]
        )
    version = data.get("schema_version")
    if "schema_version" in data and version not in SUPPORTED_SCHEMA_VERSIONS:
        readable = ", ".join(str(v) for v in SUPPORTED_SCHEMA_VERSIONS)
        raise TreeValidationError(
            source,
            [
                Problem(
                    "$.schema_version",
                    f"unknown schema_version {version!r}; treegen {__version__} reads {readable}",
                )
            ],
        )
    if "kind" in data and data["kind"] != TREE_KIND:
        raise TreeValidationError(
            source,
            [Problem("$.kind", f"unknown kind {data['kind']!r}; a treegen tree has kind {TREE_KIND!r}")],
        )


def validate_tree(tree: Tree, classes: list[Leaf] | None = None, *, source: str = "tree") -> None:
    """Check the rules JSON Schema cannot express; raise TreeValidationError listing every problem.

    - every class of `tree.classes` exactly once in the tree, and nothing else (ids and names match);
      with `classes` (a class list), the tree must also cover exactly that list;
    - no empty groups; every class at depth `len(levels)` (uniform depth: the codecs need it);
    - names non-blank, without control characters or surrounding whitespace; group names without '/'
      (the path separator) and unique among siblings (compared with `normalize_name`);
    - `provenance.class_list_sha256` is the hash of `tree.classes`.
    """
    problems = _semantic_problems(tree, classes)
    if problems:
        raise TreeValidationError(source, problems)


def _semantic_problems(tree: Tree, class_list: list[Leaf] | None) -> list[Problem]:
    problems: list[Problem] = []
    problems += _name_problems(tree.name, "$.name", "tree name")
    for index, level in enumerate(tree.levels):
        problems += _name_problems(level, f"$.levels[{index}]", "level name")

    declared: dict[int, tuple[int, Leaf]] = {}
    names_seen: dict[str, int] = {}
    for index, leaf in enumerate(tree.classes):
        where = f"$.classes[{index}]"
        problems += _name_problems(leaf.name, f"{where}.name", "class name")
        if leaf.id in declared:
            problems.append(
                Problem(where, f"class id {leaf.id} is listed twice (also $.classes[{declared[leaf.id][0]}])")
            )
            continue
        key = normalize_name(leaf.name)
        if key in names_seen:
            problems.append(
                Problem(
                    where, f"class name {leaf.name!r} is listed twice (also $.classes[{names_seen[key]}])"
                )
            )
        names_seen.setdefault(key, index)
        declared[leaf.id] = (index, leaf)

    depth = len(tree.levels)
    placed: dict[int, str] = {}
    for info in walk(tree.root):
        where = json_path(info.json_parts)
        node = info.node
        if isinstance(node, Leaf):
            problems += _leaf_problems(node, info, where, depth, declared, placed)
            continue
        label = "root" if info.depth == 0 else f"group {node.name!r}"
        problems += _name_problems(
            node.name, f"{where}.name", "root name" if info.depth == 0 else "group name"
        )
        if "/" in node.name:
            problems.append(
                Problem(f"{where}.name", f"group name {node.name!r} contains '/', the path separator")
            )
        if not node.children:
            problems.append(Problem(where, f"{label} is empty (a group needs at least one child)"))
        if info.depth >= depth:
            problems.append(
                Problem(
                    where, f"{label} sits at depth {info.depth}; with {depth} levels only classes sit there"
                )
            )
        problems += _sibling_problems(node, where, label)

    for class_id, (index, leaf) in declared.items():
        if class_id not in placed:
            problems.append(Problem(f"$.classes[{index}]", f"class {_label(leaf)} is missing from the tree"))
    if class_list is not None:
        problems += _class_list_problems(tree, class_list, placed)
    expected_hash = class_list_sha256(tree.classes)
    if tree.provenance.class_list_sha256 != expected_hash:
        problems.append(
            Problem(
                "$.provenance.class_list_sha256",
                f"does not match the tree's classes (their hash is {expected_hash}); "
                "was the class list edited by hand?",
            )
        )
    return problems


def _label(leaf: Leaf) -> str:
    return f"{leaf.id} {leaf.name!r}"


def _name_problems(name: str, where: str, what: str) -> list[Problem]:
    if not name.strip():
        return [Problem(where, f"{what} is blank")]
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        return [Problem(where, f"{what} {name!r} contains a control character (TAB, newline, ...)")]
    if name != name.strip():
        return [Problem(where, f"{what} {name!r} has leading or trailing whitespace")]
    return []


def _leaf_problems(
    leaf: Leaf,
    info: NodeInfo,
    where: str,
    depth: int,
    declared: dict[int, tuple[int, Leaf]],
    placed: dict[int, str],
) -> list[Problem]:
    problems: list[Problem] = []
    if info.depth != depth:
        problems.append(
            Problem(
                where,
                f"class {_label(leaf)} sits at depth {info.depth}, but the tree has {depth} levels; "
                f"every class must sit at depth {depth}",
            )
        )
    if leaf.id in placed:
        problems.append(Problem(where, f"class {_label(leaf)} appears twice (also at {placed[leaf.id]})"))
        return problems
    placed[leaf.id] = where
    if leaf.id not in declared:
        problems.append(Problem(where, f"class {_label(leaf)} is not in $.classes"))
    elif declared[leaf.id][1].name != leaf.name:
        index, entry = declared[leaf.id]
        problems.append(
            Problem(where, f"class {_label(leaf)} does not match $.classes[{index}] ({_label(entry)})")
        )
    return problems


def _sibling_problems(group: Group, where: str, label: str) -> list[Problem]:
    """Sibling groups whose names differ only by case, whitespace, `_` or `-` (`group_key`)."""
    problems: list[Problem] = []
    first_index: dict[str, int] = {}
    for index, child in enumerate(group.children):
        if not isinstance(child, Group):
            continue
        key = group_key(child.name)
        if key in first_index:
            problems.append(
                Problem(
                    f"{where}.children[{index}].name",
                    f"group name {child.name!r} repeats sibling {where}.children[{first_index[key]}] "
                    f"({group.children[first_index[key]].name!r}) under {label}: names that differ only "
                    "in case, whitespace, '_' or '-' are one name",
                )
            )
        first_index.setdefault(key, index)
    return problems


def _class_list_problems(tree: Tree, class_list: list[Leaf], placed: dict[int, str]) -> list[Problem]:
    problems: list[Problem] = []
    wanted = {leaf.id: leaf for leaf in class_list}
    in_tree = {leaf.id: leaf for leaf in tree.leaves()}
    for class_id, leaf in wanted.items():
        if class_id not in in_tree:
            problems.append(
                Problem("$.root", f"class {_label(leaf)} of the class list is missing from the tree")
            )
        elif in_tree[class_id].name != leaf.name:
            problems.append(
                Problem(
                    placed[class_id],
                    f"class {_label(in_tree[class_id])} is called {leaf.name!r} in the class list",
                )
            )
    for class_id, leaf in in_tree.items():
        if class_id not in wanted:
            problems.append(Problem(placed[class_id], f"class {_label(leaf)} is not in the class list"))
    return problems
