"""treegen against hostile inputs: every case exits with the expected code and message, without a traceback,
and leaves every file of the user as it was.

Each case builds its inputs in a fresh folder, runs the CLI in-process, and compares the folder's bytes before
and after (a case that is meant to write lists the files it writes).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from treegen.cli import main as treegen_main

KITCHEN = Path(__file__).resolve().parents[1] / "fixtures" / "trees" / "kitchen.json"
CLASSES = "1\tchair\n2\ttable\n3\tlamp\n4\tmug\n"


@dataclass(frozen=True)
class Case:
    name: str
    setup: Callable[[Path], list[str]]  # writes the inputs into the folder, returns the argv
    code: int
    fragment: str  # expected in stderr (errors) or stdout (success)
    writes: tuple[str, ...] = ()  # files the command may create or change


def run_case(case: Case, folder: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    argv = case.setup(folder)
    before = snapshot(folder)
    code = treegen_main(argv)
    out, err = capsys.readouterr()
    after = snapshot(folder)
    changed = sorted(name for name in before.keys() | after.keys() if before.get(name) != after.get(name))
    assert set(changed) <= set(case.writes), f"{case.name}: files changed: {changed}"
    return code, out, err


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(path.relative_to(folder)): path.read_bytes() for path in folder.rglob("*") if path.is_file()}


def check(case: Case, folder: Path, capsys: pytest.CaptureFixture[str]) -> str:
    code, out, err = run_case(case, folder, capsys)
    assert "Traceback" not in err, err
    assert code == case.code, f"{case.name}: exit {code}, stderr: {err}"
    if code == 2:
        first = err.splitlines()[0]
        assert first.startswith("treegen ") and ": error: " in first, err
        assert case.fragment in err, err
    else:
        assert case.fragment in out + err, out + err
    return err


def write(folder: Path, name: str, data: str | bytes) -> str:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data, encoding="utf-8")
    return str(path)


def kitchen(folder: Path, name: str = "kitchen.json") -> str:
    shutil.copy(KITCHEN, folder / name)
    return str(folder / name)


def build_argv(folder: Path, *extra: str) -> list[str]:
    return ["build", "--classes", write(folder, "classes.txt", CLASSES), "--llm", "offline", *extra]


# ------------------------------------------------------------------------------------------- outputs

OUTPUT_CASES = [
    Case(
        "build refuses an existing output",
        lambda d: build_argv(d, "-o", write(d, "mine.json", "my own file\n")),
        2,
        "mine.json: already exists; pass --overwrite to replace it",
    ),
    Case(
        "build replaces an existing output with --overwrite",
        lambda d: build_argv(d, "-o", write(d, "mine.json", "old\n"), "--overwrite"),
        0,
        "wrote",
        writes=("mine.json",),
    ),
    Case(
        "build into a folder",
        lambda d: build_argv(d, "-o", str(d)),
        2,
        "cannot write: Is a directory",
    ),
    Case(
        "build under a file",
        lambda d: build_argv(d, "-o", str(Path(write(d, "a_file", "x")) / "tree.json")),
        2,
        "a_file is a file, not a folder",
    ),
    Case(
        "convert refuses an existing output",
        lambda d: ["convert", kitchen(d), write(d, "out.json", "{}\n")],
        2,
        "out.json: already exists; pass --overwrite",
    ),
    Case(
        "convert onto its own input",
        lambda d: ["convert", kitchen(d), str(d / "kitchen.json"), "--to", "tree"],
        2,
        "kitchen.json: already exists",
    ),
    Case(
        "convert with --overwrite",
        lambda d: ["convert", kitchen(d), write(d, "out.json", "{}\n"), "--overwrite"],
        0,
        "wrote",
        writes=("out.json",),
    ),
    Case(
        "edit -o refuses an existing output",
        lambda d: ["edit", kitchen(d), "-o", write(d, "mine.json", "x"), "--move", "lamp", "Small/Tableware"],
        2,
        "mine.json: already exists",
    ),
    Case(
        "edit in place needs no --overwrite",
        lambda d: ["edit", kitchen(d), "--move", "lamp", "Small/Tableware"],
        0,
        "wrote",
        writes=("kitchen.json",),
    ),
]


@pytest.mark.parametrize("case", OUTPUT_CASES, ids=lambda case: case.name)
def test_outputs(case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    check(case, tmp_path, capsys)


def test_build_refuses_before_any_llm_request(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The existing output is refused up front: an answering backend is never asked (no cache written)."""
    cache = tmp_path / "cache"
    argv = build_argv(tmp_path, "-o", write(tmp_path, "mine.json", "x"), "--cache", str(cache))
    assert treegen_main(argv) == 2
    assert not cache.exists()
    assert "already exists" in capsys.readouterr().err
