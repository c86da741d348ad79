"""`treegen edit TREE ...`: rename, move and merge groups; the result is validated and written atomically."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from treegen.editing import Edit, apply_edits
from treegen.model import load_tree, save_tree
from treegen.outputs import add_overwrite_option, check_output


class _AppendEdit(argparse.Action):
    """Collects every edit option into one ordered list, so edits apply in command-line order."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        assert isinstance(values, list)
        edits = [*getattr(namespace, self.dest), Edit(self.const, values[0], values[1])]
        setattr(namespace, self.dest, edits)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "edit",
        help="rename, move or merge groups of a tree",
        description=(
            "Edit a tree file. Edits apply in the order given; paths name groups from the top level down "
            "(`LargeItems/Furniture`, optionally starting with `root/`), and a class may be named by path, "
            "by name or by id (`bed`, `7`). A moved node keeps its level, so its destination must be one "
            "level above it; a group left empty by a move or merge is removed. The result is validated and "
            "written atomically (in place, or to -o OUT: an existing OUT only with --overwrite); on any "
            "error nothing is written. The provenance notes record the edits."
        ),
    )
    parser.add_argument("tree", metavar="TREE", help="treegen tree file")
    parser.add_argument(
        "-o", "--output", metavar="OUT", help="where to write the result (default: TREE, in place)"
    )
    parser.add_argument(
        "--rename-group", nargs=2, metavar=("PATH", "NEWNAME"), action=_AppendEdit, const="rename-group",
        dest="edits", default=[], help="rename the group at PATH",
    )  # fmt: skip
    parser.add_argument(
        "--move", nargs=2, metavar=("PATH", "DEST_GROUP"), action=_AppendEdit, const="move", dest="edits",
        help="move a class or group under DEST_GROUP (appended as its last child)",
    )  # fmt: skip
    parser.add_argument(
        "--merge-groups", nargs=2, metavar=("PATH_A", "PATH_B"), action=_AppendEdit, const="merge-groups",
        dest="edits", help="move the children of group B into group A (same-named sub-groups merge), drop B",
    )  # fmt: skip
    parser.add_argument("--dry-run", action="store_true", help="check and report the edits, write nothing")
    add_overwrite_option(parser)
    parser.set_defaults(func=run)


def in_place(tree: str, output: str) -> bool:
    """Whether `output` is the edited file itself (editing in place needs no --overwrite)."""
    return output == tree or (Path(output).exists() and Path(output).samefile(tree))


def run(args: argparse.Namespace) -> int:
    tree = load_tree(args.tree)
    edited, log = apply_edits(tree, args.edits)
    for line in log:
        print(line)
    output = args.output or args.tree
    if args.dry_run:
        print(f"dry run: {output} not written")
    else:
        check_output(output, args.overwrite or in_place(args.tree, output))
        save_tree(edited, output)
        print(f"wrote {output}")
    return 0
