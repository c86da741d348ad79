"""`treegen convert IN OUT`: between treegen trees and the Hier-SLAM formats (replica-json, scannet-tsv)."""

from __future__ import annotations

import argparse

from treegen.classlist import load_class_list
from treegen.errors import TreegenError
from treegen.formats import FORMATS, output_format, read_tree_as, write_tree_as
from treegen.outputs import add_overwrite_option, check_output


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convert",
        help="convert between treegen trees and the Hier-SLAM tree formats",
        description=(
            "Convert a tree between formats: `tree` (treegen JSON), `replica-json` (Hier-SLAM's "
            "info_semantic_tree.json) and `scannet-tsv` (ScanNet's label table with level id/name column "
            "pairs). The input format is read from the content, the output format from the extension "
            "(.tsv: scannet-tsv; .json: the other JSON format than the input). Imports are checked: a class "
            "with two parents, a node named two ways, uneven depth and the tree rules are errors. "
            "replica-json has no place for level names or the tree name: give --levels and --name to keep "
            "them. Output is written atomically; an existing OUT is replaced only with --overwrite."
        ),
    )
    parser.add_argument("input", metavar="IN", help="tree to read")
    parser.add_argument("output", metavar="OUT", help="file to write")
    parser.add_argument(
        "--from", dest="from_format", choices=FORMATS, help="format of IN (default: detected)"
    )
    parser.add_argument(
        "--to", dest="to_format", choices=FORMATS, help="format of OUT (default: from extension)"
    )
    parser.add_argument(
        "--classes",
        metavar="FILE",
        help="class list for the import: ids and names must agree, and be covered",
    )
    parser.add_argument(
        "--levels", metavar="NAMES", help="comma-separated level names for the import, class level included"
    )
    parser.add_argument("--name", help="tree name for the import (default: the input file's stem)")
    parser.add_argument(
        "--template", metavar="TSV",
        help="scannet-tsv output: copy every row of this ScanNet label table and append the level columns",
    )  # fmt: skip
    add_overwrite_option(parser)
    parser.set_defaults(func=run)


def _level_names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [name.strip() for name in text.split(",")]
    if not all(names):
        raise TreegenError(f"--levels {text!r}: every level needs a name (comma-separated, no empty entries)")
    return names


def run(args: argparse.Namespace) -> int:
    classes = load_class_list(args.classes) if args.classes else None
    tree, in_format = read_tree_as(
        args.input, args.from_format, classes=classes, levels=_level_names(args.levels), name=args.name
    )
    out_format = args.to_format or output_format(args.output, in_format)
    check_output(args.output, args.overwrite)
    write_tree_as(tree, args.output, out_format, template=args.template)
    print(f"wrote {args.output} ({out_format}): {len(tree.classes)} classes, {tree.num_levels} levels")
    return 0
