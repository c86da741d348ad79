"""Import and export of the tree formats of the earlier Hier-SLAM code (DESIGN.md section 2, "Tree file").

Both formats give every class its path from the top level down, one `(level id, level name)` pair per
level, the class itself included as the last pair (the paper's 5-level path for `bed` ends in `Bed`).
A level id is the node's index among its siblings: Hier-SLAM identifies a node by the tuple of ids from
the top (`read_tree_annotation`) and sizes level l's one-hot block as max(id) + 1, so sibling indices
give the compact code (n_l) and are what `treegen` writes and reads: on import, the ids of a node's children
must be 0, 1, ... n - 1 (a gap would change the codes Hier-SLAM computes from the file, so it is an error
naming the missing index, never renumbered).

- `replica-json`, Hier-SLAM's `info_semantic_tree.json`: `{"<id>_<name>": [{"<level id>": "<level name>"},
  ...], ...}`, one entry per class in class order. The key is split at its first `_` (Hier-SLAM itself
  splits at every `_`, so avoid `_` in class names meant for it). Level names, the tree name and
  provenance have no place in this format: pass `levels` / `name` on import to restore them.
- `scannet-tsv`, the layout of ScanNet's `scannetv2-labels.combined.tsv` with level columns: the 17 official
  columns, then an id and a name column per level (headers `<level>_id`, `<level>_name`, which carry the
  level names), one row per raw category; rows of labels that are not in the tree leave the level columns
  empty. Export copies every row of a template table (the official TSV) or writes one row per class.

Imports are checked as a graph (networkx): a node named differently by two entries, a class with two
parents (two rows of one id placing it differently), two classes on one code, levels missing or of
different depth; every problem names the entry (JSON path or file:line). Label id 0 is void and never a
class: entries with id 0 are dropped and the drop is noted in the provenance. If the last level does not
name the class (a file that lists only the groups), the classes are added below it, ordered by id.
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import networkx as nx

from treegen import __version__
from treegen.atomic import atomic_write_text
from treegen.errors import TreegenError
from treegen.model import (
    MAX_LEVELS,
    Group,
    Leaf,
    Problem,
    Provenance,
    Tree,
    TreeValidationError,
    class_list_sha256,
    parse_class_id,
    parse_json,
    parse_tree,
    read_utf8,
    save_tree,
    validate_tree,
    walk,
)
from treegen.names import normalize_name
from treegen.schema import json_path

FORMATS = ("tree", "replica-json", "scannet-tsv")
IMPORTED_BACKEND = "imported"
SCANNET_COLUMNS = (
    "id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyuClass", "nyu40class",
    "eigen13class", "ModelNet40", "ModelNet10", "ShapeNetCore55", "synsetoffset", "wnsynsetid", "wnsynsetkey",
    "mpcat40", "mpcat40index",
)  # fmt: skip
_REPLICA_KEY = re.compile(r"(\d+)_(.+)", re.DOTALL)
_LEVEL_ID = re.compile(r"\d+")
_ROOT: tuple[int, ...] = ()

LevelPath = tuple[tuple[int, str], ...]  # (level id, level name) per level, top first


@dataclass(frozen=True)
class _Entry:
    """One class's path as a file gives it."""

    where: str  # JSON path or file:line, for messages
    class_id: int
    name_hint: str  # the class name the file states (replica key; ScanNet category)
    aliases: tuple[str, ...]  # names that identify the class in the last level (ScanNet: category, raw)
    nodes: LevelPath


# ----------------------------------------------------------------------------------------------- export


def _level_paths(tree: Tree) -> dict[int, LevelPath]:
    """class id -> (sibling index, name) at every level, the class itself last."""
    return {
        info.node.id: tuple(zip(info.indices, info.names, strict=True))
        for info in walk(tree.root)
        if isinstance(info.node, Leaf)
    }


def replica_json_text(tree: Tree) -> str:
    """The tree as Hier-SLAM's `info_semantic_tree.json`: one line per class, in `tree.classes` order."""
    paths = _level_paths(tree)
    lines = [
        f"  {json.dumps(f'{leaf.id}_{leaf.name}', ensure_ascii=False)}: "
        + json.dumps([{str(index): name} for index, name in paths[leaf.id]], ensure_ascii=False)
        for leaf in tree.classes
    ]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def scannet_tsv_text(tree: Tree, template: str | None = None, template_source: str = "template") -> str:
    """The tree as a ScanNet label TSV with level columns.

    With `template` (the text of `scannetv2-labels.combined.tsv`), every row is copied (its first 17 columns)
    and gets the level columns of its id, empty for ids not in the tree; classes the template lacks get a
    row of their own at the end. Without a template, one row per class (`raw_category` = `category` = name).
    The output keeps the template's line ending (CRLF for the official table).
    """
    paths = _level_paths(tree)
    level_header = [f"{level}_{part}" for level in tree.levels for part in ("id", "name")]
    empty_levels = [""] * len(level_header)

    def level_cells(class_id: int) -> list[str]:
        return [cell for index, name in paths[class_id] for cell in (str(index), name)]

    def synthesized(leaf: Leaf) -> list[str]:
        return [str(leaf.id), leaf.name, leaf.name] + [""] * (len(SCANNET_COLUMNS) - 3) + level_cells(leaf.id)

    if template is None:
        rows = [list(SCANNET_COLUMNS) + level_header] + [synthesized(leaf) for leaf in tree.classes]
        return "".join("\t".join(row) + "\n" for row in rows)

    lines = template.split("\n")
    newline = "\r\n" if lines[0].endswith("\r") else "\n"
    header = lines[0].rstrip("\r").split("\t")
    if len(header) < len(SCANNET_COLUMNS) or header[0] != "id":
        raise TreegenError(
            f"{template_source}:1: not a ScanNet label table (expected the 17 columns id, raw_category, "
            f"category, ...; found {len(header)} columns starting with {header[0]!r})"
        )
    rows = [header[: len(SCANNET_COLUMNS)] + level_header]
    seen: set[int] = set()
    for number, line in enumerate(lines[1:], start=2):
        cells = line.rstrip("\r").split("\t")
        if not line.strip():
            continue
        if not _LEVEL_ID.fullmatch(cells[0].strip()):
            raise TreegenError(f"{template_source}:{number}: id {cells[0]!r} is not a label id")
        class_id = parse_class_id(cells[0].strip(), f"{template_source}:{number}", "label id")
        cells = (cells + [""] * len(SCANNET_COLUMNS))[: len(SCANNET_COLUMNS)]
        rows.append(cells + (level_cells(class_id) if class_id in paths else empty_levels))
        seen.add(class_id)
    rows += [synthesized(leaf) for leaf in tree.classes if leaf.id not in seen]
    return "".join("\t".join(row) + newline for row in rows)


# ----------------------------------------------------------------------------------------------- import


def tree_from_replica_json(
    text: str,
    source: str,
    *,
    classes: list[Leaf] | None = None,
    levels: list[str] | None = None,
    name: str | None = None,
) -> Tree:
    """Import Hier-SLAM's `info_semantic_tree.json`; `classes` (optional) must agree with its keys."""
    data = parse_json(text, source)
    if not isinstance(data, dict):
        raise TreeValidationError(source, [Problem("$", 'expected an object {"<id>_<name>": [levels]}')])
    problems: list[Problem] = []
    entries: list[_Entry] = []
    for key, value in data.items():
        where = json_path([key])
        match = _REPLICA_KEY.fullmatch(key)
        if not match:
            problems.append(Problem(where, "key is not '<class id>_<class name>'"))
            continue
        nodes = _replica_levels(value, where, problems)
        if nodes is not None:
            class_name = match.group(2).strip()
            class_id = parse_class_id(match.group(1), where)
            entries.append(_Entry(where, class_id, class_name, (class_name,), nodes))
    if problems:
        raise TreeValidationError(source, problems)
    return _build_tree(entries, source, "replica-json", classes, levels, name, names_in_keys=True)


def _replica_levels(value: Any, where: str, problems: list[Problem]) -> LevelPath | None:
    if not isinstance(value, list) or not value:
        problems.append(Problem(where, 'expected a non-empty list of {"<level id>": "<level name>"} objects'))
        return None
    if len(value) > MAX_LEVELS:
        problems.append(Problem(where, f"gives {len(value)} levels; a tree has at most {MAX_LEVELS}"))
        return None
    nodes: list[tuple[int, str]] = []
    for index, item in enumerate(value):
        item_where = f"{where}[{index}]"
        if not isinstance(item, dict) or len(item) != 1:
            problems.append(Problem(item_where, 'expected one {"<level id>": "<level name>"} object'))
            return None
        ((level_id, level_name),) = item.items()
        if not _LEVEL_ID.fullmatch(level_id):
            problems.append(Problem(item_where, f"level id {level_id!r} is not a non-negative integer"))
            return None
        if not isinstance(level_name, str) or not level_name.strip():
            problems.append(Problem(item_where, f"level name {level_name!r} is not a non-empty string"))
            return None
        nodes.append((parse_class_id(level_id, item_where, "level id"), level_name.strip()))
    return tuple(nodes)


def tree_from_scannet_tsv(
    text: str,
    source: str,
    *,
    classes: list[Leaf] | None = None,
    levels: list[str] | None = None,
    name: str | None = None,
) -> Tree:
    """Import a ScanNet label TSV with level id/name column pairs after the 17 official columns."""
    lines = text.split("\n")
    header = lines[0].rstrip("\r").split("\t")
    width = len(SCANNET_COLUMNS)
    if len(header) < width or header[0] != "id" or header[2] != "category":
        raise TreegenError(
            f"{source}:1: not a ScanNet label table with tree levels (expected the 17 official columns id, "
            f"raw_category, category, ... then level id/name pairs; found {len(header)} columns)"
        )
    if len(header) == width or (len(header) - width) % 2:
        raise TreegenError(
            f"{source}:1: expected pairs of level id/name columns after the 17 official columns, "
            f"found {len(header) - width} extra columns"
        )
    if (len(header) - width) // 2 > MAX_LEVELS:
        raise TreegenError(
            f"{source}:1: {(len(header) - width) // 2} levels of columns; a tree has at most {MAX_LEVELS}"
        )
    problems: list[Problem] = []
    entries: list[_Entry] = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{source}:{number}"
        cells = line.rstrip("\r").split("\t")
        cells += [""] * (len(header) - len(cells))
        if not _LEVEL_ID.fullmatch(cells[0].strip()):
            problems.append(Problem(where, f"id {cells[0]!r} is not a label id"))
            continue
        nodes = _tsv_levels(cells[width : len(header)], where, problems)
        if nodes:  # None: bad cells (reported); (): a label that is not in the tree
            category, raw = cells[2].strip(), cells[1].strip()
            class_id = parse_class_id(cells[0].strip(), where, "label id")
            entries.append(_Entry(where, class_id, category, (category, raw), nodes))
    if problems:
        raise TreeValidationError(source, problems)
    file_levels = [
        _tsv_level_name(header[i], header[i + 1], (i - width) // 2) for i in range(width, len(header), 2)
    ]
    return _build_tree(entries, source, "scannet-tsv", classes, levels, name, file_levels=file_levels)


def _tsv_levels(cells: list[str], where: str, problems: list[Problem]) -> LevelPath | None:
    pairs = [(cells[i].strip(), cells[i + 1].strip()) for i in range(0, len(cells), 2)]
    filled = [bool(level_id or level_name) for level_id, level_name in pairs]
    if not any(filled):
        return ()
    if not all(filled):
        missing = ", ".join(str(level) for level, ok in enumerate(filled) if not ok)
        problems.append(
            Problem(where, f"level columns are empty for level(s) {missing} but filled for others")
        )
        return None
    nodes: list[tuple[int, str]] = []
    for level, (level_id, level_name) in enumerate(pairs):
        if not _LEVEL_ID.fullmatch(level_id):
            problems.append(Problem(where, f"level {level} id {level_id!r} is not a non-negative integer"))
            return None
        if not level_name:
            problems.append(Problem(where, f"level {level} has id {level_id} but no name"))
            return None
        nodes.append((parse_class_id(level_id, where, f"level {level} id"), level_name))
    return tuple(nodes)


def _tsv_level_name(id_header: str, name_header: str, level: int) -> str:
    """`size_id` / `size_name` -> "size"; anything else -> "level<l>"."""
    if id_header.endswith("_id") and name_header.endswith("_name") and id_header[:-3] == name_header[:-5]:
        return id_header[:-3].strip() or f"level{level}"
    return f"level{level}"


def _build_tree(
    entries: list[_Entry],
    source: str,
    fmt: str,
    class_list: list[Leaf] | None,
    levels: list[str] | None,
    name: str | None,
    *,
    names_in_keys: bool = False,
    file_levels: list[str] | None = None,
) -> Tree:
    void = sorted({entry.where for entry in entries if entry.class_id == 0})
    entries = [entry for entry in entries if entry.class_id != 0]
    if not entries:
        raise TreegenError(f"{source}: the file places no classes in a tree")
    _check_depths(entries, source)
    listed = {leaf.id: leaf for leaf in class_list} if class_list is not None else None
    aliases = _aliases(entries, listed)
    # The last level is the class itself (a "leaf level") when it names the class for most entries.
    leaf_level = 2 * sum(_last_level_names_class(entry, aliases) for entry in entries) > len(entries)
    problems: list[Problem] = []
    names = _class_names(entries, listed, aliases, leaf_level, names_in_keys, problems)
    graph = _import_graph(entries, leaf_level, problems)
    problems += _graph_problems(graph, names)
    problems += _index_gap_problems(graph, leaf_level)
    if problems:
        raise TreeValidationError(source, problems)

    depth = len(entries[0].nodes) + (0 if leaf_level else 1)
    tree_levels = _tree_levels(levels, file_levels, leaf_level, depth, source)
    if class_list is not None:
        classes = [leaf for leaf in class_list if leaf.id in names]
    else:
        classes = [Leaf(id=class_id, name=names[class_id]) for class_id in sorted(names)]
    notes = f"imported from {fmt} file {Path(source).name}"
    if void:
        notes += f"; dropped void (id 0) entries {', '.join(void)}"
    tree = Tree(
        name=name or Path(source).stem,
        levels=tree_levels,
        provenance=Provenance(
            tool_version=__version__,
            class_list_sha256=class_list_sha256(classes),
            llm_backend=IMPORTED_BACKEND,
            notes=notes,
        ),
        classes=classes,
        root=_nested(graph, _ROOT, names),
    )
    validate_tree(tree, class_list, source=f"{source} (imported as a tree)")
    return tree


def _check_depths(entries: list[_Entry], source: str) -> None:
    depths = Counter(len(entry.nodes) for entry in entries)
    if len(depths) == 1:
        return
    usual = depths.most_common(1)[0][0]
    raise TreeValidationError(
        source,
        [
            Problem(entry.where, f"gives {len(entry.nodes)} levels, most entries give {usual}")
            for entry in entries
            if len(entry.nodes) != usual
        ],
    )


def _aliases(entries: list[_Entry], listed: dict[int, Leaf] | None) -> dict[int, set[str]]:
    """class id -> normalised names that identify it: its names in all entries and in the class list."""
    aliases: dict[int, set[str]] = {}
    for entry in entries:
        aliases.setdefault(entry.class_id, set()).update(normalize_name(alias) for alias in entry.aliases)
        if listed is not None and entry.class_id in listed:
            aliases[entry.class_id].add(normalize_name(listed[entry.class_id].name))
    return aliases


def _last_level_names_class(entry: _Entry, aliases: dict[int, set[str]]) -> bool:
    return normalize_name(entry.nodes[-1][1]) in aliases[entry.class_id]


def _class_names(
    entries: list[_Entry],
    listed: dict[int, Leaf] | None,
    aliases: dict[int, set[str]],
    leaf_level: bool,
    names_in_keys: bool,
    problems: list[Problem],
) -> dict[int, str]:
    """class id -> class name: the class list's, else the key's (replica) or the last level's / category."""
    names: dict[int, str] = {}
    where_named: dict[int, str] = {}
    for entry in entries:
        if listed is not None:
            if entry.class_id not in listed:
                problems.append(Problem(entry.where, f"class id {entry.class_id} is not in the class list"))
                continue
            name = listed[entry.class_id].name
            if names_in_keys and normalize_name(entry.name_hint) != normalize_name(name):
                problems.append(
                    Problem(
                        entry.where,
                        f"names class {entry.class_id} {entry.name_hint!r}; the class list: {name!r}",
                    )
                )
        elif leaf_level and not names_in_keys:
            name = entry.nodes[-1][1]
        else:
            name = entry.name_hint
        if leaf_level and not _last_level_names_class(entry, aliases):
            problems.append(
                Problem(
                    entry.where,
                    f"last level {entry.nodes[-1][1]!r} is not the class {entry.class_id} {name!r}",
                )
            )
        if entry.class_id in names and names[entry.class_id] != name:
            problems.append(
                Problem(
                    entry.where,
                    f"class {entry.class_id} is named {name!r} here but {names[entry.class_id]!r} "
                    f"at {where_named[entry.class_id]}",
                )
            )
            continue
        names.setdefault(entry.class_id, name)
        where_named.setdefault(entry.class_id, entry.where)
    return names


def _import_graph(entries: list[_Entry], leaf_level: bool, problems: list[Problem]) -> nx.DiGraph:
    """Groups keyed by their tuple of level ids from the top (as Hier-SLAM reads them), classes by id."""
    graph = nx.DiGraph()
    graph.add_node(_ROOT, name="root", order=0, where="")
    for entry in entries:
        groups = entry.nodes[:-1] if leaf_level else entry.nodes
        parent = _ROOT
        for level_id, level_name in groups:
            key = (*parent, level_id)
            if key not in graph:
                graph.add_node(key, name=level_name, order=level_id, where=entry.where)
            elif graph.nodes[key]["name"] != level_name:
                problems.append(
                    Problem(
                        entry.where,
                        f"node {list(key)} is named {level_name!r} here but {graph.nodes[key]['name']!r} "
                        f"at {graph.nodes[key]['where']}",
                    )
                )
            graph.add_edge(parent, key)
            parent = key
        leaf = ("class", entry.class_id)
        order = entry.nodes[-1][0] if leaf_level else entry.class_id
        graph.add_node(leaf, order=order, where=entry.where)
        graph.add_edge(parent, leaf, where=entry.where)
    return graph


def _graph_problems(graph: nx.DiGraph, names: dict[int, str]) -> list[Problem]:
    """Classes with two parents and two classes on one code."""
    problems: list[Problem] = []
    for node in graph.nodes:
        if node[:1] != ("class",):
            continue
        parents = sorted(graph.predecessors(node))
        if len(parents) > 1:
            places = " and ".join(
                f"{_group_path(graph, p)} ({graph.edges[p, node]['where']})" for p in parents
            )
            problems.append(
                Problem(
                    graph.nodes[node]["where"],
                    f"class {node[1]} {names.get(node[1])!r} has two parents: {places}",
                )
            )
    for parent in graph.nodes:
        holder: dict[int, tuple[str, int]] = {}
        for child in graph.successors(parent):
            if child[:1] != ("class",):
                continue
            order = graph.nodes[child]["order"]
            if order in holder:
                other_where, other_id = holder[order]
                problems.append(
                    Problem(
                        graph.nodes[child]["where"],
                        f"classes {other_id} ({other_where}) and {child[1]} share the code "
                        f"{[*parent, order]} under {_group_path(graph, parent)}",
                    )
                )
            holder.setdefault(order, (graph.nodes[child]["where"], child[1]))
    return problems


def _index_gap_problems(graph: nx.DiGraph, leaf_level: bool) -> list[Problem]:
    """Children whose level ids are not 0 .. n - 1 (classes count when the file gives their level)."""
    problems: list[Problem] = []
    for parent in graph.nodes:
        if parent[:1] == ("class",):
            continue
        children = [c for c in graph.successors(parent) if leaf_level or c[:1] != ("class",)]
        orders = sorted({graph.nodes[c]["order"] for c in children})
        missing = next((index for index, order in enumerate(orders) if order != index), None)
        if missing is None:
            continue
        after = next(c for c in children if graph.nodes[c]["order"] == orders[missing])
        problems.append(
            Problem(
                graph.nodes[after]["where"],
                f"level id {orders[missing]} under {_group_path(graph, parent)}: index {missing} is missing "
                f"(the level ids of its {len(orders)} children must be 0 to {len(orders) - 1}, their sibling "
                "indices; renumbering them would change the codes)",
            )
        )
    return problems


def _group_path(graph: nx.DiGraph, key: tuple[int, ...]) -> str:
    return "/".join(["root", *(graph.nodes[key[: i + 1]]["name"] for i in range(len(key)))])


def _tree_levels(
    levels: list[str] | None, file_levels: list[str] | None, leaf_level: bool, depth: int, source: str
) -> list[str]:
    if levels is not None:
        if len(levels) != depth:
            raise TreegenError(
                f"{source}: {len(levels)} level names given ({', '.join(levels)}), "
                f"but the file has {depth} levels (the class level included)"
            )
        return list(levels)
    if file_levels:
        names = list(file_levels)
    else:
        names = [f"level{level}" for level in range(depth if leaf_level else depth - 1)]
        if leaf_level:
            names[-1] = "class"
    return names if leaf_level else [*names, "class"]


def _nested(graph: nx.DiGraph, key: Any, names: dict[int, str]) -> Group:
    children: list[Group | Leaf] = []
    for child in sorted(graph.successors(key), key=lambda k: graph.nodes[k]["order"]):
        if child[:1] == ("class",):
            children.append(Leaf(id=child[1], name=names[child[1]]))
        else:
            children.append(_nested(graph, child, names))
    return Group(name=graph.nodes[key]["name"], children=children)


# ---------------------------------------------------------------------------------------------- files


def detect_format(path: str | os.PathLike[str], text: str) -> str:
    """Which of FORMATS a file holds, from its content (JSON layout or TSV header)."""
    stripped = text.lstrip("\ufeff \t\r\n")
    if not stripped:
        raise TreegenError(f"{path}: the file is empty (truncated or never written?)")
    if stripped.startswith("{"):
        data = parse_json(text, str(path))
        if isinstance(data, dict) and ("schema_version" in data or "root" in data):
            return "tree"
        if isinstance(data, dict) and data and all(_REPLICA_KEY.fullmatch(key) for key in data):
            return "replica-json"
    elif text.split("\n", 1)[0].startswith("id\t"):
        return "scannet-tsv"
    raise TreegenError(f"{path}: cannot tell the format (one of {', '.join(FORMATS)}); pass --from")


def output_format(path: str | os.PathLike[str], input_format: str) -> str:
    """Format for an output path: `.tsv` -> scannet-tsv; `.json` -> the other JSON format than the input."""
    suffix = Path(path).suffix.lower()
    if suffix == ".tsv":
        return "scannet-tsv"
    if suffix == ".json":
        return "replica-json" if input_format == "tree" else "tree"
    raise TreegenError(
        f"{path}: cannot tell the output format from the extension; pass --to ({', '.join(FORMATS)})"
    )


def read_tree_as(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    *,
    classes: list[Leaf] | None = None,
    levels: list[str] | None = None,
    name: str | None = None,
) -> tuple[Tree, str]:
    """Read a tree file of any of FORMATS (detected when `fmt` is None); returns the tree and the format."""
    text = read_utf8(path, "tree file")
    fmt = fmt or detect_format(path, text)
    if fmt == "tree":
        if levels is not None or name is not None:
            raise TreegenError(f"{path}: level names and tree name apply to imports, not to a treegen tree")
        tree = parse_tree(text, str(path))
        if classes is not None:
            validate_tree(tree, classes, source=str(path))
        return tree, fmt
    if fmt == "replica-json":
        return tree_from_replica_json(text, str(path), classes=classes, levels=levels, name=name), fmt
    if fmt == "scannet-tsv":
        return tree_from_scannet_tsv(text, str(path), classes=classes, levels=levels, name=name), fmt
    raise TreegenError(f"unknown tree format {fmt!r}; choose one of {', '.join(FORMATS)}")


def write_tree_as(
    tree: Tree, path: str | os.PathLike[str], fmt: str, *, template: str | os.PathLike[str] | None = None
) -> None:
    """Write `tree` atomically in one of FORMATS (`template`: a ScanNet label table, scannet-tsv only)."""
    if template is not None and fmt != "scannet-tsv":
        raise TreegenError(f"--template is for scannet-tsv output, not {fmt}")
    if fmt == "tree":
        save_tree(tree, path)
    elif fmt == "replica-json":
        atomic_write_text(path, replica_json_text(tree))
    elif fmt == "scannet-tsv":
        template_text = read_utf8(template, "template table") if template is not None else None
        atomic_write_text(path, scannet_tsv_text(tree, template_text, str(template)))
    else:
        raise TreegenError(f"unknown tree format {fmt!r}; choose one of {', '.join(FORMATS)}")
