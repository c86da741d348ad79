"""Class lists: the input of `treegen build` (DESIGN.md section 2, "Class lists").

One class per line, either `id<TAB>name` (the dataset's own label id) or a bare `name` (numbered from 1 in
file order); one file uses one form. Empty lines and lines starting with `#` are skipped. Id 0 is void and
never a class. Names must be unique after `normalize_name` (case, whitespace, `_` and `-` variants of one
name are the same class), and a tree needs at least two classes.
"""

from __future__ import annotations

import os
import re

from treegen.errors import TreegenError
from treegen.model import Leaf, class_list_sha256, parse_class_id, read_utf8
from treegen.names import normalize_name

# The class-list API; `normalize_name` and `class_list_sha256` live in treegen.names and treegen.model.
__all__ = ["class_list_sha256", "load_class_list", "normalize_name", "parse_class_list"]

_INTEGER = re.compile(r"[+-]?\d+")
# A bare line such as "12 chair" is almost always an id separated by spaces instead of a TAB.
_SPACE_SEPARATED_ID = re.compile(r"\d+\s+\S")


def load_class_list(path: str | os.PathLike[str]) -> list[Leaf]:
    """Read and check a class list file; errors name the file and line."""
    return parse_class_list(read_utf8(path, "class list"), str(path))


def parse_class_list(text: str, source: str) -> list[Leaf]:
    """Parse class-list text (see the module docstring); `source` names the file in error messages."""
    entries: list[tuple[int, int | None, str]] = []  # (line number, explicit id or None, name)
    for number, raw in enumerate(text.split("\n"), start=1):
        line = raw.rstrip("\r")
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        entries.append((number, *_parse_line(line, stripped, source, number)))
    if not entries:
        raise TreegenError(f"{source}: the class list is empty (no classes, only blank or # comment lines)")
    _check_single_form(entries, source)
    if entries[0][1] is None:
        numbered = [(number, index, name) for index, (number, _, name) in enumerate(entries, start=1)]
    else:
        numbered = [(number, class_id, name) for number, class_id, name in entries if class_id is not None]
    _check_unique(numbered, source)
    if len(numbered) < 2:
        raise TreegenError(
            f"{source}: only one class ({numbered[0][2]!r}); a tree needs at least two classes"
        )
    return [Leaf(id=class_id, name=name) for _, class_id, name in numbered]


def _parse_line(line: str, stripped: str, source: str, number: int) -> tuple[int | None, str]:
    where = f"{source}:{number}"
    if "\t" not in line:
        if _SPACE_SEPARATED_ID.match(stripped):
            raise TreegenError(
                f"{where}: {stripped!r} looks like an id and a name separated by spaces; "
                "separate them with one TAB (`id<TAB>name`)"
            )
        return None, stripped
    fields = line.split("\t")
    if len(fields) != 2:
        raise TreegenError(f"{where}: expected `id<TAB>name`, found {len(fields)} TAB-separated fields")
    id_text, name = fields[0].strip(), fields[1].strip()
    if not _INTEGER.fullmatch(id_text):
        raise TreegenError(f"{where}: class id {id_text!r} is not an integer")
    class_id = parse_class_id(id_text, where)
    if class_id < 0:
        raise TreegenError(
            f"{where}: class id {class_id} is negative; ids are the dataset's label ids (>= 1)"
        )
    if class_id == 0:
        raise TreegenError(f"{where}: class id 0 is void and never a class; leave it out of the list")
    if not name:
        raise TreegenError(f"{where}: class {class_id} has an empty name")
    return class_id, name


def _check_single_form(entries: list[tuple[int, int | None, str]], source: str) -> None:
    with_id = next((number for number, class_id, _ in entries if class_id is not None), None)
    bare = next((number for number, class_id, _ in entries if class_id is None), None)
    if with_id is not None and bare is not None:
        raise TreegenError(
            f"{source}: mixes `id<TAB>name` lines (first at line {with_id}) with bare names "
            f"(first at line {bare}); use one form for the whole file"
        )


def _check_unique(numbered: list[tuple[int, int, str]], source: str) -> None:
    line_of_id: dict[int, int] = {}
    first_of_name: dict[str, tuple[int, str]] = {}
    for number, class_id, name in numbered:
        if class_id in line_of_id:
            raise TreegenError(
                f"{source}:{number}: duplicate class id {class_id} "
                f"(first used at line {line_of_id[class_id]})"
            )
        line_of_id[class_id] = number
        key = normalize_name(name)
        if not key:
            raise TreegenError(f"{source}:{number}: class name {name!r} has no letters or digits")
        if key in first_of_name:
            first_line, first_name = first_of_name[key]
            raise TreegenError(
                f"{source}:{number}: duplicate class name {name!r}: "
                f"same as {first_name!r} at line {first_line} "
                "(names are compared ignoring case, whitespace, '_' and '-')"
            )
        first_of_name[key] = (number, name)
