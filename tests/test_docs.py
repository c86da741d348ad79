"""The documentation against the code: the generated configuration reference is current, every link and
repository path exists, every config field is documented, and commands use options that exist."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import re
from pathlib import Path

import pytest

from slam import configdoc
from slam.cli import build_parser as slam_parser
from slam.config import SlamConfig
from treegen.cli import build_parser as treegen_parser

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SLAM_DOC = REPO / "docs" / "slam.md"
# Top-level folders whose paths the docs mention; every such path must exist.
PATH_ROOTS = ("docs", "configs", "benchmarks", "slam", "treegen", "tests", "classes", "trees", "prompts")
PATH = re.compile(r"(?<![\w./$<>-])((?:" + "|".join(PATH_ROOTS) + r")/[\w.*<>{}/-]*)")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
MODULE = re.compile(r"python -m ([\w.]+)")
FLAG = re.compile(r"(?<![\w-])(--[a-z][\w-]*)")
COMMAND = re.compile(r"(?<![\w/.-])(slam|treegen) ([a-z]+)\b([^`\n#;|)]*)")
# Options of other programs that the docs show (git clone --recursive for the dust3r package).
FOREIGN_FLAGS = {"--recursive"}


def doc_ids() -> list[str]:
    return [str(path.relative_to(REPO)) for path in DOCS]


def test_the_docs_exist() -> None:
    names = {path.name for path in DOCS}
    expected = {
        "treegen.md",
        "slam.md",
        "datasets.md",
        "outputs.md",
        "renderer.md",
        "benchmarks.md",
        "results.md",
    }
    assert expected <= names
    assert len((REPO / "README.md").read_text(encoding="utf-8").splitlines()) <= 250


def test_config_reference_is_current() -> None:
    documented = configdoc.current_block(SLAM_DOC.read_text(encoding="utf-8"))
    assert documented == configdoc.reference(), (
        f"docs/slam.md's configuration reference is stale: regenerate it with `{configdoc.REGENERATE}`"
    )


def test_configdoc_check_and_write(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stale = tmp_path / "slam.md"
    stale.write_text(f"# head\n\n{configdoc.START}\nold\n{configdoc.END}\n\ntail\n", encoding="utf-8")
    assert configdoc.main(["--check", str(stale)]) == 1
    assert configdoc.REGENERATE in capsys.readouterr().out
    assert configdoc.main(["--write", str(stale)]) == 0
    text = stale.read_text(encoding="utf-8")
    assert text.startswith("# head\n\n") and text.endswith(f"{configdoc.END}\n\ntail\n")
    assert configdoc.main(["--check", str(stale)]) == 0
    missing = tmp_path / "none.md"
    missing.write_text("no markers\n", encoding="utf-8")
    assert configdoc.main(["--check", str(missing)]) == 2


def config_keys(config: object, prefix: str = "") -> list[str]:
    """Dotted paths of every scalar field under `config` (an instance; nested sections recursed)."""
    keys = []
    names = (
        list(type(config).model_fields)
        if hasattr(type(config), "model_fields")
        else [f.name for f in dataclasses.fields(config)]
    )
    for name in names:
        value = getattr(config, name)
        key = f"{prefix}{name}"
        nested = dataclasses.is_dataclass(value) or hasattr(type(value), "model_fields")
        keys += config_keys(value, f"{key}.") if nested else [key]
    return keys


def test_every_config_field_is_in_the_reference() -> None:
    text = SLAM_DOC.read_text(encoding="utf-8")
    keys = config_keys(SlamConfig())
    assert len(keys) > 50
    missing = [key for key in keys if f"`{key}`" not in text]
    assert not missing, f"not in docs/slam.md: {missing}; run `{configdoc.REGENERATE}`"


def test_every_config_field_has_a_docstring() -> None:
    undocumented = [e.path for s in configdoc.walk(SlamConfig()) for e in s.entries if not e.doc.strip()]
    assert not undocumented, f"fields without a docstring under them: {undocumented}"


def test_docstrings_are_read_from_the_source() -> None:
    docs = configdoc.field_docstrings(type(SlamConfig().tracking))
    assert docs["lm_iterations"].startswith("Maximum Levenberg-Marquardt iterations")
    assert configdoc.yaml_scalar(1e-5) == "1.0e-05"  # what PyYAML reads back as a float
    assert configdoc.yaml_scalar(None) == "null"


def anchors(path: Path) -> set[str]:
    """GitHub's heading anchors of a Markdown file."""
    slugs: set[str] = set()
    in_code = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        match = re.match(r"#{1,6} (.*)", line)
        if match and not in_code:
            slug = re.sub(r"[^\w\- ]", "", match.group(1).strip().lower()).replace(" ", "-")
            slugs.add(slug)
    return slugs


@pytest.mark.parametrize("doc", DOCS, ids=doc_ids())
def test_links_resolve(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        linked = (doc.parent / file_part).resolve() if file_part else doc
        if not linked.exists():
            broken.append(target)
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            broken.append(target)
    assert not broken, f"{doc.name}: broken links {broken}"


@pytest.mark.parametrize("doc", DOCS, ids=doc_ids())
def test_repository_paths_exist(doc: Path) -> None:
    text = re.sub(r"https?://\S+", "", doc.read_text(encoding="utf-8"))
    missing = []
    for raw in PATH.findall(text):
        path = raw.rstrip(".,:")
        pattern = re.sub(r"<[^>]*>|\{[^}]*\}", "*", path)
        if "*" in pattern:
            if not list(REPO.glob(pattern.rstrip("/"))):
                missing.append(path)
        elif not (REPO / path).exists():
            missing.append(path)
    assert not missing, f"{doc.name} mentions paths that do not exist: {sorted(set(missing))}"


@pytest.mark.parametrize("doc", DOCS, ids=doc_ids())
def test_python_modules_exist(doc: Path) -> None:
    modules = MODULE.findall(doc.read_text(encoding="utf-8"))
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    assert not missing, f"{doc.name}: `python -m` of modules that do not exist: {missing}"


def subcommand_options() -> dict[tuple[str, str], set[str]]:
    """{(tool, command): its option strings}."""
    options = {}
    for tool, parser in (("slam", slam_parser()), ("treegen", treegen_parser())):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    options[tool, name] = {s for a in sub._actions for s in a.option_strings}
    return options


def known_flags() -> set[str]:
    """Every long option of the two CLIs, the configdoc tool and the benchmark scripts."""
    flags = {flag for opts in subcommand_options().values() for flag in opts}
    flags |= {"--write", "--check", "--version", "--help"}
    for source in (REPO / "benchmarks").rglob("*.py"):
        flags |= set(re.findall(r"[\"'](--[a-z][\w-]*)[\"']", source.read_text(encoding="utf-8")))
    return flags | FOREIGN_FLAGS


@pytest.mark.parametrize("doc", DOCS, ids=doc_ids())
def test_options_exist(doc: Path) -> None:
    text = re.sub(r"https?://\S+", "", doc.read_text(encoding="utf-8"))
    flags = known_flags()
    unknown = sorted({flag for flag in FLAG.findall(text) if flag not in flags})
    assert not unknown, f"{doc.name} shows options no command has: {unknown}"
    options = subcommand_options()
    wrong = []
    for tool, command, rest in COMMAND.findall(text):
        if (tool, command) not in options:
            continue
        wrong += [
            f"{tool} {command} {flag}" for flag in FLAG.findall(rest) if flag not in options[tool, command]
        ]
    assert not wrong, f"{doc.name}: options the command does not have: {sorted(set(wrong))}"


@pytest.mark.parametrize("doc", DOCS, ids=doc_ids())
def test_config_keys_exist(doc: Path) -> None:
    """Dotted config keys the docs mention (`tracking.lm_iterations`, `run.concurrent`) exist."""
    from slam.runner import RUN_KEYS

    keys = set(config_keys(SlamConfig())) | {f"run.{key}" for key in RUN_KEYS}
    sections = {key.rsplit(".", 1)[0] for key in keys if "." in key}
    roots = sorted({key.split(".")[0] for key in keys if "." in key} | {"run"})
    pattern = re.compile(r"(?<![\w./-])((?:" + "|".join(roots) + r")\.[a-z_][\w.]*[a-z0-9_*])")
    unknown = []
    for key in pattern.findall(doc.read_text(encoding="utf-8")):
        if key.endswith((".py", ".md", ".yaml", ".json", ".txt", ".png")):
            continue
        if key.endswith(".*"):
            if key[:-2] not in sections:
                unknown.append(key)
        elif key not in keys and key not in sections:
            unknown.append(key)
    assert not unknown, f"{doc.name} mentions config keys that do not exist: {sorted(set(unknown))}"
