"""Hand edits of a tree (`treegen edit`): rename a group, move a class or group, merge two groups.

Nodes are named by paths below the root, `LargeItems/Furniture`, optionally starting with `root/`; the
last step may be a class name or a class id (`LargeItems/Furniture/bed`, `.../7`). A single step also
finds a class anywhere by name or id (`bed`, `7`). Names match exactly, else ignoring case, whitespace,
`_` and `-` (`normalize_name`).

Rules that keep the codes valid (every class at depth `len(levels)`):
- a moved node keeps its level: its destination must sit one level above it;
- merging needs two groups of the same level; sub-groups of the same name merge recursively;
- a group left empty by a move or merge is removed, and so is any ancestor left empty; each removal is
  reported;
- the result is validated again, so an edit never produces an invalid tree.
Edits are applied in order on a copy; the provenance notes record them (no timestamps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from treegen.errors import TreegenError
from treegen.model import Group, Leaf, Tree, TreeValidationError, validate_tree
from treegen.names import group_key, normalize_name

EditOp = Literal["rename-group", "move", "merge-groups"]
EDIT_OPS: tuple[EditOp, ...] = ("rename-group", "move", "merge-groups")


@dataclass(frozen=True)
class Edit:
    """One edit: `rename-group PATH NEWNAME`, `move PATH DEST_GROUP`, or `merge-groups PATH_A PATH_B`."""

    op: EditOp
    first: str
    second: str

    def describe(self) -> str:
        return f"{self.op} {self.first!r} {self.second!r}"


@dataclass(frozen=True)
class _Located:
    chain: tuple[Group, ...]  # the root down to the parent of `node`
    node: Group | Leaf

    @property
    def depth(self) -> int:
        return len(self.chain)

    @property
    def path(self) -> str:
        return "/".join(node.name for node in (*self.chain[1:], self.node)) or "root"


def apply_edits(tree: Tree, edits: list[Edit]) -> tuple[Tree, list[str]]:
    """Apply `edits` in order to a copy of `tree`; returns the validated result and a log of what happened."""
    if not edits:
        raise TreegenError("no edit given (use --rename-group, --move or --merge-groups)")
    edited = tree.model_copy(deep=True)
    log: list[str] = []
    for number, edit in enumerate(edits, start=1):
        try:
            log += _APPLY[edit.op](edited.root, edit.first, edit.second)
        except TreegenError as exc:
            raise TreegenError(f"edit {number} ({edit.describe()}): {exc}") from None
    note = "edited: " + "; ".join(edit.describe() for edit in edits)
    notes = f"{edited.provenance.notes}; {note}" if edited.provenance.notes else note
    edited.provenance = edited.provenance.model_copy(update={"notes": notes})
    try:
        validate_tree(edited, source="edited tree")
    except TreeValidationError as exc:
        raise TreegenError(f"the edits would make an invalid tree; nothing was written.\n{exc}") from None
    return edited, log


def _rename_group(root: Group, path: str, new_name: str) -> list[str]:
    target = _locate(root, path)
    if not isinstance(target.node, Group):
        raise TreegenError(
            f"{target.path!r} is a class; only groups can be renamed (class names come from the list)"
        )
    name = _check_group_name(new_name)
    if target.chain:
        _check_free(target.chain[-1], name, ignore=target.node)
    old = target.path
    target.node.name = name
    return [f"renamed group {old!r} to {name!r}"]


def _move(root: Group, path: str, dest_path: str) -> list[str]:
    target = _locate(root, path)
    dest = _locate(root, dest_path)
    if not target.chain:
        raise TreegenError("the root cannot be moved")
    if not isinstance(dest.node, Group):
        raise TreegenError(f"destination {dest.path!r} is a class, not a group")
    if dest.node is target.node or any(node is target.node for node in dest.chain):
        raise TreegenError(f"cannot move {target.path!r} into itself ({dest.path!r})")
    if dest.node is target.chain[-1]:
        raise TreegenError(f"{target.path!r} is already in {dest.path!r}")
    if dest.depth + 1 != target.depth:
        what = "class" if isinstance(target.node, Leaf) else "group"
        raise TreegenError(
            f"{what} {target.path!r} sits at level {target.depth - 1}, but under {dest.path!r} it would "
            f"sit at level {dest.depth}; every class must stay at the last level, so choose a destination "
            f"at level {target.depth - 2}"
        )
    if isinstance(target.node, Group):
        _check_free(dest.node, target.node.name, ignore=None)
    target.chain[-1].children.remove(target.node)
    dest.node.children.append(target.node)
    return [f"moved {target.path!r} to {dest.path!r}", *_prune(target.chain)]


def _merge_groups(root: Group, path_a: str, path_b: str) -> list[str]:
    into = _locate(root, path_a)
    source = _locate(root, path_b)
    into_group, source_group = _mergeable(into), _mergeable(source)
    if into_group is source_group:
        raise TreegenError(f"cannot merge {into.path!r} with itself")
    if into.depth != source.depth:
        raise TreegenError(
            f"{into.path!r} (level {into.depth - 1}) and {source.path!r} (level {source.depth - 1}) are on "
            "different levels; only groups of one level can merge"
        )
    _merge_children(into_group, source_group)
    source.chain[-1].children.remove(source_group)
    return [f"merged {source.path!r} into {into.path!r}", *_prune(source.chain)]


def _mergeable(located: _Located) -> Group:
    if not isinstance(located.node, Group) or not located.chain:
        raise TreegenError(f"{located.path!r} is not a group (the root and classes cannot be merged)")
    return located.node


def _merge_children(into: Group, source: Group) -> None:
    """Append the children of `source` to `into`; sub-groups of the same (normalised) name merge."""
    for child in source.children:
        twin = _same_named_group(into, child.name) if isinstance(child, Group) else None
        if twin is not None and isinstance(child, Group):
            _merge_children(twin, child)
        else:
            into.children.append(child)


def _same_named_group(parent: Group, name: str) -> Group | None:
    key = group_key(name)
    return next((c for c in parent.children if isinstance(c, Group) and group_key(c.name) == key), None)


def _prune(chain: tuple[Group, ...]) -> list[str]:
    """Remove the groups of `chain` (root first) that are now empty, deepest first."""
    log: list[str] = []
    for depth in range(len(chain) - 1, 0, -1):
        group = chain[depth]
        if group.children:
            break
        chain[depth - 1].children.remove(group)
        log.append(f"removed group {'/'.join(g.name for g in chain[1 : depth + 1])!r}, which was left empty")
    return log


def _check_group_name(name: str) -> str:
    cleaned = name.strip()
    if not cleaned:
        raise TreegenError("the new group name is blank")
    if "/" in cleaned or any(ord(ch) < 32 for ch in cleaned):
        raise TreegenError(f"group name {cleaned!r} may not contain '/' or control characters")
    return cleaned


def _check_free(parent: Group, name: str, ignore: Group | None) -> None:
    twin = _same_named_group(parent, name)
    if twin is not None and twin is not ignore:
        raise TreegenError(
            f"{parent.name!r} already has a group called {twin.name!r} (to combine them, use --merge-groups)"
        )


def _locate(root: Group, path: str) -> _Located:
    steps = [step.strip() for step in path.strip().strip("/").split("/")]
    if steps == [""] or steps == ["root"]:
        return _Located((), root)
    found, error = _walk_steps(root, steps)
    if found is None and steps[0] == "root":
        found, _ = _walk_steps(root, steps[1:])
    if found is None and len(steps) == 1:
        found = _find_class(root, steps[0])
    if found is None:
        raise TreegenError(error)
    return found


def _walk_steps(root: Group, steps: list[str]) -> tuple[_Located | None, str]:
    """Follow `steps` from the root: the node found, or None and what went wrong."""
    chain: tuple[Group, ...] = ()
    node: Group | Leaf = root
    for depth, step in enumerate(steps):
        where = "/".join(steps[:depth])
        if not isinstance(node, Group):
            return None, f"{where!r} is a class; it holds no {step!r}"
        child = _child(node, step)
        if child is None:
            options = ", ".join(repr(c.name) for c in node.children[:12])
            more = ", ..." if len(node.children) > 12 else ""
            return None, f"no group or class {step!r} in {where or 'the root'!r} (it holds {options}{more})"
        chain, node = (*chain, node), child
    return _Located(chain, node), ""


def _child(group: Group, step: str) -> Group | Leaf | None:
    for matches in (
        lambda c: c.name == step,
        lambda c: normalize_name(c.name) == normalize_name(step),
        lambda c: isinstance(c, Leaf) and step.isdigit() and c.id == int(step),
    ):
        hits = [child for child in group.children if matches(child)]
        if len(hits) == 1:
            return hits[0]
    return None


def _find_class(root: Group, step: str) -> _Located | None:
    """A class anywhere in the tree, by name (exact, then normalised) or by id."""
    found: list[_Located] = []

    def visit(chain: tuple[Group, ...], group: Group) -> None:
        for child in group.children:
            if isinstance(child, Group):
                visit((*chain, group), child)
            elif (
                child.name == step
                or normalize_name(child.name) == normalize_name(step)
                or (step.isdigit() and str(child.id) == step.lstrip("0"))
            ):
                found.append(_Located((*chain, group), child))

    visit((), root)
    return found[0] if len(found) == 1 else None


_APPLY = {"rename-group": _rename_group, "move": _move, "merge-groups": _merge_groups}
