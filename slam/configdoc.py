"""The configuration reference of docs/slam.md, generated from the config classes' field docstrings.

    python -m slam.configdoc                          # print the reference
    python -m slam.configdoc --write docs/slam.md     # replace the block between the markers
    python -m slam.configdoc --check docs/slam.md     # exit 1 when that block is stale

Every field of `SlamConfig` is documented by the string literal right under it (slam/config.py and the
sections it nests, e.g. `slam.priors.config.DepthPriorConfig`, `slam.semantics.SemanticLossConfig`). This
module walks the tree of nested config classes from a default `SlamConfig()` (so a nested section's default
is the one `SlamConfig` gives it, not its class's own), reads each field's docstring from the class source
with `ast`, and renders one Markdown list per section: dotted key, type, default (as YAML writes it) and the
docstring. The `run:` section of config files (`slam.runner.RunSettings`) and the `--speed` changes
(`slam.config.SPEEDS`) follow. New fields and sections appear without changes here. Pydantic models are
walked too (their `Field(description=...)`, else the docstring under the field).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import os
import re
import sys
import textwrap
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

START = "<!-- config-reference:start -->"
END = "<!-- config-reference:end -->"
DEFAULT_DOC = Path(__file__).resolve().parents[1] / "docs" / "slam.md"
REGENERATE = "python -m slam.configdoc --write docs/slam.md"
WIDTH = 110  # wrap width of the generated Markdown source
# Types whose YAML spelling the annotation does not show (keys are dotted paths).
TYPE_OVERRIDES = {"run.resolution": "WxH or null", "run.tree": "path or shipped tree name"}


@dataclass(frozen=True)
class Entry:
    """One scalar configuration key."""

    path: str  # dotted key, e.g. "tracking.lm_iterations"
    type: str  # as Markdown, e.g. "`lm` | `adam`"
    default: str  # YAML scalar, e.g. "1.0e-05"
    doc: str  # the field's docstring (empty when it has none)


@dataclass(frozen=True)
class Section:
    """A config class at one place in the tree."""

    path: str  # dotted key of the section, "" for the top level
    class_name: str
    doc: str  # the class docstring, then the docstring of the field holding it
    entries: tuple[Entry, ...]


# ----- reading the classes ----------------------------------------------------------------------------------
def field_docstrings(cls: type) -> dict[str, str]:
    """{field name: docstring} of the string literals right under annotated fields, base classes first."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        node = _class_node(klass)
        if node is None:
            continue
        body = node.body
        for statement, following in zip(body, body[1:], strict=False):
            if (
                isinstance(statement, ast.AnnAssign)
                and isinstance(statement.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[statement.target.id] = inspect.cleandoc(following.value.value)
    return docs


def class_docstring(cls: type) -> str:
    """The docstring written in the class body (not the signature dataclasses put into __doc__)."""
    node = _class_node(cls)
    return (ast.get_docstring(node) or "") if node is not None else ""


def _class_node(cls: type) -> ast.ClassDef | None:
    if cls is object or cls.__module__ == "builtins":
        return None
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return None
    for node in ast.parse(source).body:
        if isinstance(node, ast.ClassDef) and node.name == cls.__name__:
            return node
    return None


def module_docstring_after(module: types.ModuleType, name: str) -> str:
    """The string literal right after the module-level assignment to `name` ("" when there is none)."""
    try:
        tree = ast.parse(inspect.getsource(module))
    except (OSError, TypeError):
        return ""
    for statement, following in zip(tree.body, tree.body[1:], strict=False):
        targets = (
            statement.targets if isinstance(statement, ast.Assign) else [getattr(statement, "target", None)]
        )
        if (
            any(isinstance(t, ast.Name) and t.id == name for t in targets)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            return inspect.cleandoc(following.value.value)
    return ""


def is_config(value: Any) -> bool:
    """A config section: a dataclass instance or a pydantic model instance."""
    is_dataclass = dataclasses.is_dataclass(value) and not isinstance(value, type)
    return is_dataclass or (hasattr(type(value), "model_fields") and not isinstance(value, type))


def config_fields(cls: type) -> list[tuple[str, Any, str]]:
    """(name, type hint, docstring) of every field of a dataclass or pydantic model, in declaration order."""
    docs = field_docstrings(cls)
    if hasattr(cls, "model_fields"):  # pydantic
        return [
            (name, info.annotation, info.description or docs.get(name, ""))
            for name, info in cls.model_fields.items()
        ]
    hints = typing.get_type_hints(cls)
    return [(f.name, hints.get(f.name, f.type), docs.get(f.name, "")) for f in dataclasses.fields(cls)]


def walk(config: Any, path: str = "", holder_doc: str = "") -> list[Section]:
    """The sections of `config` (an instance) and of every section nested in it, depth first."""
    cls = type(config)
    entries, nested = [], []
    for name, hint, doc in config_fields(cls):
        key = f"{path}.{name}" if path else name
        value = getattr(config, name)
        if is_config(value):
            nested.append((value, key, doc))
            continue
        entries.append(Entry(key, TYPE_OVERRIDES.get(key) or type_text(hint), yaml_scalar(value), doc))
    doc = "\n\n".join(part for part in (class_docstring(cls), holder_doc) if part)
    sections = [Section(path, cls.__name__, doc, tuple(entries))]
    for value, key, doc in nested:
        sections += walk(value, key, doc)
    return sections


def type_text(hint: Any) -> str:
    """Markdown for a field's type, in the terms of a YAML config file."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        return " \\| ".join(f"`{yaml_scalar(choice)}`" for choice in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        args = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        text = " or ".join(type_text(arg) for arg in args)
        return f"{text} or null" if len(args) < len(typing.get_args(hint)) else text
    names = {bool: "bool", int: "int", float: "float", str: "string", Path: "path"}
    if hint in names:
        return names[hint]
    return f"`{getattr(hint, '__name__', None) or hint}`"


def yaml_scalar(value: Any) -> str:
    """`value` as YAML writes it in a config file (`config.yaml` of a run)."""
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str) and os.path.isabs(value):
        value = Path(value).name  # a shipped file (the default tree): shown by the name the CLI accepts
    if isinstance(value, tuple):
        value = list(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    text = yaml.safe_dump(value, default_flow_style=True, width=sys.maxsize)
    return text.removesuffix("\n").removesuffix("\n...").strip()


# ----- rendering --------------------------------------------------------------------------------------------
def reference() -> str:
    """The whole generated block (without the markers)."""
    from slam import config as config_module
    from slam.config import SlamConfig
    from slam.runner import RunSettings

    parts = [
        "<!-- Generated by `python -m slam.configdoc` from the field docstrings; do not edit by hand. -->",
        _wrap(
            "Keys are dotted paths into a config file; in YAML each dot is a nesting level "
            "(`tracking.lm_iterations` is the key `lm_iterations` under `tracking:`). Defaults are those of "
            "`SlamConfig()`, before any preset."
        ),
    ]
    for section in walk(SlamConfig()):
        parts.append(render_section(section))
    run = walk(RunSettings(), "run")[0]
    parts.append(render_section(run, title="`run:` (RunSettings, slam/runner.py; not part of SlamConfig)"))
    speeds = getattr(config_module, "SPEEDS", None)
    if speeds:
        parts.append(render_speeds(speeds, module_docstring_after(config_module, "SPEEDS")))
    parts.append(render_presets())
    return "\n\n".join(parts) + "\n"


def render_section(section: Section, title: str | None = None) -> str:
    if title is None:
        title = (
            f"`{section.path}` ({section.class_name})"
            if section.path
            else f"Top level ({section.class_name})"
        )
    lines = [f"### {title}", ""]
    if section.doc:
        lines += ["\n\n".join(_wrap(paragraph) for paragraph in section.doc.split("\n\n")), ""]
    for entry in section.entries:
        head = f"- `{entry.path}`: {entry.type}, default `{entry.default}`."
        lines.append(_wrap(head, indent="  ", first_indent=""))
        if entry.doc:
            lines.append(_wrap(entry.doc, indent="  "))
    return "\n".join(lines).rstrip()


def render_speeds(speeds: dict[str, dict[str, Any]], doc: str) -> str:
    lines = ["### `slam run --speed` (SPEEDS, slam/config.py)", ""]
    if doc:
        lines += [_wrap(doc), ""]
    lines += ["| `--speed` | keys it sets on top of the preset |", "|---|---|"]
    for name, changes in speeds.items():
        flat = ", ".join(f"`{key}: {value}`" for key, value in _flatten(changes)) or "none"
        lines.append(f"| `{name}` | {flat} |")
    return "\n".join(lines)


def render_presets() -> str:
    """Every key each shipped preset (configs/*.yaml) sets; the keys it leaves out keep the defaults."""
    from slam.config import read_yaml
    from slam.resources import configs_dir, preset_names

    lines = [
        "### Presets (configs/*.yaml)",
        "",
        _wrap(
            "`slam run --config NAME` takes a preset by name; without `--config` the preset of the "
            "detected dataset format is used (`synthetic` without `--data`; a `folder` dataset gets the "
            "defaults). Each preset sets only the keys listed here."
        ),
        "",
        "| preset | keys it sets |",
        "|---|---|",
    ]
    for name in preset_names():
        data = read_yaml(configs_dir() / f"{name}.yaml") or {}
        flat = ", ".join(f"`{key}: {value}`" for key, value in _flatten(data)) or "none"
        lines.append(f"| `{name}` | {flat} |")
    return "\n".join(lines)


def _flatten(changes: dict[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    items = []
    for key, value in changes.items():
        if isinstance(value, dict):
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", yaml_scalar(value)))
    return items


# Words that, at the start of a line, would open a list, quote, heading, code fence or table.
_RISKY_START = re.compile(r"^(?:[-+*=#]+|\d{1,9}[.)]|[>|].*|```.*|~~~.*)$")


def _wrap(text: str, indent: str = "", first_indent: str | None = None) -> str:
    """Greedy wrap at WIDTH that never starts a line with a token Markdown reads as block syntax, and
    escapes `<` before a letter (raw HTML otherwise)."""
    words = re.sub(r"<(?=[A-Za-z/!?])", "&lt;", text).split()
    lines: list[str] = []
    current = indent if first_indent is None else first_indent
    started = False
    for word in words:
        if started and len(current) + 1 + len(word) > WIDTH and not _RISKY_START.match(word):
            lines.append(current)
            current = indent + word
        else:
            current = f"{current} {word}" if started else current + word
        started = True
    lines.append(current)
    return "\n".join(line.rstrip() for line in lines)


# ----- the block in a Markdown file -------------------------------------------------------------------------
class MarkerError(ValueError):
    """The file lacks the start and end markers (once each, in that order)."""


def block_span(text: str) -> tuple[int, int]:
    """(start, end) offsets of the text between the markers."""
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise MarkerError(f"expected one {START!r} line followed by one {END!r} line")
    return text.index(START) + len(START), text.index(END)


def current_block(text: str) -> str:
    start, end = block_span(text)
    return text[start:end].strip("\n") + "\n"


def with_block(text: str, block: str) -> str:
    start, end = block_span(text)
    return text[:start] + "\n" + block.strip("\n") + "\n" + text[end:]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slam.configdoc", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--write",
        metavar="MD",
        type=Path,
        nargs="?",
        const=DEFAULT_DOC,
        help="replace the block between the markers of MD (default docs/slam.md)",
    )
    mode.add_argument(
        "--check",
        metavar="MD",
        type=Path,
        nargs="?",
        const=DEFAULT_DOC,
        help="exit 1 when the block of MD (default docs/slam.md) is not the generated one",
    )
    args = parser.parse_args(argv)
    generated = reference()
    target = args.write or args.check
    if target is None:
        sys.stdout.write(generated)
        return 0
    try:
        text = target.read_text(encoding="utf-8")
        if args.check:
            if current_block(text) == generated:
                return 0
            print(f"{target}: the configuration reference is stale; regenerate it with `{REGENERATE}`")
            return 1
        updated = with_block(text, generated)
    except (OSError, MarkerError) as exc:
        print(f"{target}: {exc}", file=sys.stderr)
        return 2
    if updated != text:
        target.write_text(updated, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
