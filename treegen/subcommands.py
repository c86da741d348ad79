"""Shared sub-command command line of `treegen` and `slam`: a registry of command modules and one main loop.

Each command module defines `register(subparsers)` (adds its parser, sets `func=run`) and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from treegen.errors import TreegenError
from treegen.redact import redact, redact_logs


def build_command_parser(
    prog: str, description: str, version: str, package: str, commands: Sequence[str]
) -> argparse.ArgumentParser:
    """Parser for `prog COMMAND ...` with one sub-parser per module `<package>.<command>`."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"{prog} {version}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in commands:
        importlib.import_module(f"{package}.{name}").register(subparsers)
    return parser


def os_error_message(exc: OSError) -> str:
    """`path: reason` of an OS error, e.g. `out.json: File too large`."""
    reason = exc.strerror or str(exc)
    return f"{exc.filename}: {reason}" if exc.filename else f"{reason} (errno {exc.errno})"


def run_command_line(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None, interrupted_message: str = "interrupted"
) -> int:
    """Parse `argv`, run the chosen command and map its outcome to an exit code.

    0 or the command's own code on success (also 0 when the reader of stdout went away, e.g. `... | head`),
    2 for a user-facing `TreegenError` or an OS error (printed as `<prog> <command>: error: ...`), 130 for
    Ctrl-C.
    Messages and log records are redacted (`treegen.redact`).
    """
    redact_logs()
    args = parser.parse_args(argv)
    where = f"{parser.prog} {args.command}"
    try:
        return int(args.func(args) or 0)
    except TreegenError as exc:
        print(f"{where}: error: {redact(str(exc))}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away; not an error of ours.
        sys.stderr.close()
        return 0
    except OSError as exc:  # the system refused a read or write that no check reported (e.g. a full disk)
        print(f"{where}: error: {redact(os_error_message(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{where}: {interrupted_message}", file=sys.stderr)
        return 130
