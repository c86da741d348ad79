"""Output files of the treegen commands: a user's existing file is never replaced without `--overwrite`.

Commands call `check_output` before any long work and again right before their atomic write, so a long build
never ends in a refusal that could have been given at the start, and a file that appeared meanwhile is not
replaced either.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from treegen.errors import TreegenError

OVERWRITE_HELP = "replace OUT if it exists (default: refuse, so no existing file is ever replaced)"


class OutputExistsError(TreegenError):
    """The output file exists and `--overwrite` was not given, or the output path cannot be a file."""


def add_overwrite_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)


def check_output(path: str | os.PathLike[str], overwrite: bool) -> None:
    """Refuse an output that is a folder, lies under a file, or exists (unless `overwrite`)."""
    target = Path(path)
    if target.is_dir():
        raise OutputExistsError(f"{target}: cannot write: Is a directory; give the path of a file")
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise OutputExistsError(f"{target}: already exists; pass --overwrite to replace it")
        return
    blocking = next((parent for parent in target.parents if parent.is_file()), None)
    if blocking is not None:
        raise OutputExistsError(f"{target}: cannot write: {blocking} is a file, not a folder")

