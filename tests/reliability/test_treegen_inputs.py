"""treegen against hostile inputs: every case exits with the expected code and message, without a traceback,
and leaves every file of the user as it was.

Each case builds its inputs in a fresh folder, runs the CLI in-process, and compares the folder's bytes before
and after (a case that is meant to write lists the files it writes).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from treegen.cli import main as treegen_main
from treegen.formats import SCANNET_COLUMNS
from treegen.model import Leaf, class_list_sha256
from treegen.redact import redact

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
        errors = [line for line in err.splitlines() if ": error: " in line]
        assert len(errors) == 1 and errors[0].startswith("treegen "), err  # progress lines may come first
        assert case.fragment in err[err.index(errors[0]) :], err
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


# ------------------------------------------------------------------------------------- LLM servers

SECRET = "sk-reliability-0123456789-SECRET"
URL_PASSWORD = "url-pass-4321"
URL_QUERY_KEY = "query-key-9876"


class RawServer:
    """An OpenAI-compatible endpoint that answers every request with fixed bytes; `{auth}` in the body is
    replaced by the request's Authorization header (a server that echoes the key in its error)."""

    def __init__(self, status: int, content_type: str, body: bytes) -> None:
        reply = (status, content_type, body)

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server API)
                self.rfile.read(int(self.headers["Content-Length"]))
                status, content_type, body = reply
                data = body.replace(b"{auth}", self.headers.get("Authorization", "").encode())
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True).start()
        self.address = f"127.0.0.1:{self.httpd.server_address[1]}"


@pytest.fixture
def server(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[int, str, bytes], RawServer]]:
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("NO_PROXY", "127.0.0.1")
    monkeypatch.setenv("HIERSLAM_LLM_API_KEY", SECRET)
    servers: list[RawServer] = []

    def start(status: int, content_type: str, body: bytes) -> RawServer:
        servers.append(RawServer(status, content_type, body))
        return servers[-1]

    yield start
    for started in servers:
        started.httpd.shutdown()
        started.httpd.server_close()


def openai_argv(folder: Path, base_url: str) -> list[str]:
    return [
        *build_argv(folder, "-o", str(folder / "tree.json")),
        "--llm", "openai", "--model", "m", "--base-url", base_url, "--max-retries", "0",
    ]  # fmt: skip


SERVER_CASES = [
    (200, "text/html", b"<html><body>" + b"maintenance " * 500 + b"</body></html>",
     "answered the 'size' request with HTTP 200 but not a chat completion (content type 'text/html'): "
     "'<html><body>maintenance"),
    (200, "application/json", b'{"error": {"message": "quota"}}', "not a chat completion"),
    (200, "application/json", b"", "not a chat completion (content type 'application/json'): an empty body"),
    (200, "application/json", b'{"choices": [{"message": {"content": 7}}]}', "not a chat completion"),
    (200, "application/json", b"[" * 100_000, "not a chat completion"),
    (400, "application/json", b'{"error": {"message": "invalid key {auth}"}}', "HTTP 400: 'Error code: 400"),
    (502, "text/html", b"<html>bad gateway {auth}</html>", "failed the 'size' request 1 times"),
]  # fmt: skip


@pytest.mark.parametrize(("status", "content_type", "body", "fragment"), SERVER_CASES)
def test_llm_server_answers(server, tmp_path, capsys, status, content_type, body, fragment):
    address = server(status, content_type, body).address
    case = Case("server", lambda d: openai_argv(d, f"http://{address}/v1"), 2, fragment)
    err = check(case, tmp_path, capsys)
    assert f"LLM server http://{address}/v1/" in err
    assert max(len(line) for line in err.splitlines()) < 600  # the body is cut, not pasted whole
    assert SECRET not in err


def test_credentials_in_the_base_url_are_redacted(server, tmp_path, capsys):
    address = server(400, "application/json", b'{"error": {"message": "no: {auth}"}}').address
    url = f"http://alice:{URL_PASSWORD}@{address}/v1?key={URL_QUERY_KEY}"
    case = Case(
        "credentials", lambda d: openai_argv(d, url), 2, f"LLM server http://***@{address}/v1/?key=***"
    )
    err = check(case, tmp_path, capsys)
    for secret in (SECRET, URL_PASSWORD, URL_QUERY_KEY, "alice"):
        assert secret not in err
    assert "Basic ***" in err  # the server echoed the Basic header the client made of alice:url-pass-4321


def test_log_records_are_redacted(server, tmp_path, capsys):
    address = server(500, "text/plain", b"down").address
    treegen_main(openai_argv(tmp_path, f"http://{address}/v1?key={URL_QUERY_KEY}"))
    capsys.readouterr()
    record = logging.getLogger("httpx").makeRecord("httpx", logging.INFO, "f", 1, "GET %s with %s", (
        f"http://{address}/v1?key={URL_QUERY_KEY}", SECRET), None)  # fmt: skip
    assert URL_QUERY_KEY not in record.getMessage() and SECRET not in record.getMessage()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("see https://bob:hunter2@example.com/v1", "see https://***@example.com/v1"),
        ("GET http://h/v1/chat?api_key=abc123&x=1 failed", "GET http://h/v1/chat?api_key=***&x=*** failed"),
        ("Authorization: Bearer abc.def-ghi", "Authorization: Bearer ***"),
        ("key sk-abcdefghijklmnop echoed", "key sk-*** echoed"),
        ("nothing secret here: tree.json:3", "nothing secret here: tree.json:3"),
    ],
)
def test_redact(text: str, expected: str) -> None:
    assert redact(text) == expected


# ------------------------------------------------------------------------------- tree files and lists


def kitchen_text() -> str:
    return KITCHEN.read_text(encoding="utf-8")


def kitchen_data() -> dict:
    return json.loads(kitchen_text())


def tree_file(folder: Path, edit: Callable[[dict], object]) -> str:
    data = kitchen_data()
    edit(data)
    return write(folder, "tree.json", json.dumps(data))


def deep_tree(levels: int) -> dict:
    """A valid-looking tree with `levels` levels: a chain of single-child groups above two classes."""
    data = kitchen_data()
    classes = [{"id": 1, "name": "wall"}, {"id": 2, "name": "floor"}]
    node: dict = {"name": "g0", "children": classes}
    for level in range(1, levels - 1):
        node = {"name": f"g{level}", "children": [node]}
    data.update(levels=[f"l{i}" for i in range(levels - 1)] + ["class"], classes=classes)
    data["root"] = {"name": "root", "children": [node]}
    data["provenance"]["class_list_sha256"] = class_list_sha256([Leaf(**leaf) for leaf in classes])
    return data


def replica(entries: dict[str, list[tuple[int, str]]]) -> str:
    return json.dumps({key: [{str(i): name} for i, name in path] for key, path in entries.items()})


TSV_HEADER = "\t".join(SCANNET_COLUMNS)


def tsv(levels: int) -> str:
    header = TSV_HEADER + "".join(f"\tl{i}_id\tl{i}_name" for i in range(levels))
    groups = "".join(f"\t0\tg{j}" for j in range(levels - 1))
    cells = "\t" * 14  # the official columns after id, raw_category and category, empty
    rows = [f"{i}\t{name}\t{name}{cells}{groups}\t{i - 1}\t{name}" for i, name in ((1, "wall"), (2, "floor"))]
    return "\n".join([header, *rows]) + "\n"


BIG = str(2**64)
HUGE = "9" * 5000  # more digits than Python converts to int by default

TREE_CASES = [
    # deep trees: a stated limit, never a RecursionError
    Case("64 levels are read", lambda d: ["validate", write(d, "t.json", json.dumps(deep_tree(64)))],
         0, "OK: "),
    Case("200 levels", lambda d: ["validate", write(d, "t.json", json.dumps(deep_tree(200)))],
         2, "JSON nested more than 132 deep; a tree has at most 64 levels"),
    Case("JSON nested 100000 deep",
         lambda d: ["show", write(d, "t.json", '{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")],
         2, "t.json: JSON nested more than 132 deep"),
    Case("replica-json of 5000 levels", lambda d: ["validate", write(d, "r.json", replica({
        "1_wall": [(0, f"g{i}") for i in range(4999)] + [(0, "wall")],
        "2_floor": [(0, f"g{i}") for i in range(4999)] + [(1, "floor")]}))],
         2, "$[\"1_wall\"]: gives 5000 levels; a tree has at most 64"),
    Case("scannet-tsv of 100 levels", lambda d: ["validate", write(d, "t.tsv", tsv(100))],
         2, "t.tsv:1: 100 levels of columns; a tree has at most 64"),
    Case("scannet-tsv of 3 levels", lambda d: ["validate", write(d, "t.tsv", tsv(3))], 0, "OK: "),
    Case("--levels of 100", lambda d: build_argv(d, "--levels", "size," + ",".join(["function"] * 99)),
         2, "--levels: 100 levels; a tree has at most 63 above the classes"),
    # class ids beyond 64 bits
    Case("class list id 2**64",
         lambda d: ["build", "--classes", write(d, "c.txt", f"1\ta\n{BIG}\tb\n"), "--llm", "offline"],
         2, f"c.txt:2: class id {BIG} is beyond 64 bits"),
    Case("class list id of 5000 digits",
         lambda d: ["build", "--classes", write(d, "c.txt", f"1\ta\n{HUGE}\tb\n"), "--llm", "offline"],
         2, "c.txt:2: class id 99999999999999999999... (5000 digits) is beyond 64 bits"),
    Case("tree file id 2**63",
         lambda d: ["validate", tree_file(d, lambda t: t["classes"][0].update(id=2**63))],
         2, f"$.classes[0].id: Input should be less than or equal to {2**63 - 1} (found {2**63})"),
    Case("tree file id of 5000 digits",
         lambda d: ["show", write(d, "t.json", kitchen_text().replace('"id": 1,', f'"id": {HUGE},'))],
         2, "t.json: not valid JSON: Exceeds the limit"),
    Case("replica-json class id 2**64", lambda d: ["validate", write(d, "r.json", replica({
        "1_wall": [(0, "G"), (0, "wall")], f"{BIG}_floor": [(0, "G"), (1, "floor")]}))],
         2, f"$[\"{BIG}_floor\"]: class id {BIG} is beyond 64 bits"),
    Case("replica-json level id 2**64", lambda d: ["validate", write(d, "r.json", replica({
        "1_wall": [(0, "G"), (0, "wall")], "2_floor": [(0, "G"), (int(BIG), "floor")]}))],
         2, f"$[\"2_floor\"][1]: level id {BIG} is beyond 64 bits"),
    Case("scannet-tsv label id 2**64",
         lambda d: ["validate", write(d, "t.tsv", tsv(2).replace("\n2\t", f"\n{BIG}\t"))],
         2, f"t.tsv:3: label id {BIG} is beyond 64 bits"),
    Case("edit a class named by an odd digit",
         lambda d: ["edit", kitchen(d), "--move", "\u00b2", "Small/Tableware"],
         2, "\u00b2"),
    # tree rules
    Case("replica-json index gap", lambda d: ["validate", write(d, "r.json", replica({
        "1_wall": [(0, "G"), (0, "wall")], "2_floor": [(0, "G"), (2, "floor")]}))],
         2, "$[\"2_floor\"]: level id 2 under root/G: index 1 is missing"),
    Case("replica-json group index gap", lambda d: ["convert", write(d, "r.json", replica({
        "1_wall": [(1, "A"), (0, "wall")], "2_floor": [(2, "B"), (0, "floor")]})), str(d / "out.json")],
         2, "$[\"1_wall\"]: level id 1 under root: index 0 is missing"),
    Case("sibling groups differ by '_'", lambda d: ["validate", write(d, "r.json", replica({
        "1_wall": [(0, "Big_Items"), (0, "wall")], "2_floor": [(1, "BigItems"), (0, "floor")]}))],
         2, "group name 'BigItems' repeats sibling $.root.children[0] ('Big_Items') under root"),
    Case("sibling groups differ by space and case", lambda d: ["validate", tree_file(
        d, lambda t: t["root"]["children"][1]["children"][1].update(name="table ware"))],
         2, "group name 'table ware' repeats sibling $.root.children[1].children[0] ('Tableware') under "
            "group 'Small'"),
    Case("sibling groups differ by '-'",
         lambda d: ["edit", kitchen(d), "--rename-group", "Small/Lighting", "Table-ware"],
         2, "'Small' already has a group called 'Tableware'"),
    # not UTF-8: the file and the byte
    Case("class list not UTF-8",
         lambda d: ["build", "--classes", write(d, "c.txt", b"chair\ntab\xffle\n"), "--llm", "offline"],
         2, "c.txt:2: not valid UTF-8 (byte 0xff at byte 3 of the line, byte 9 of the file)"),
    Case("tree file not UTF-8",
         lambda d: ["show", write(d, "t.json", KITCHEN.read_bytes().replace(b'"wall"', b'"w\xe9ll"'))],
         2, "not valid UTF-8 (byte 0xe9 at byte"),
    Case("template not UTF-8",
         lambda d: ["convert", kitchen(d), str(d / "o.tsv"), "--template", write(d, "tpl.tsv", b"id\t\xc3(")],
         2, "tpl.tsv:1: not valid UTF-8 (byte 0xc3 at byte 3 of the line, byte 3 of the file)"),
]  # fmt: skip


@pytest.mark.parametrize("case", TREE_CASES, ids=lambda case: case.name)
def test_tree_inputs(case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    check(case, tmp_path, capsys)


# ------------------------------------------------------------------------------------- input sizes


@pytest.mark.parametrize(
    "name",
    [
        " ".join(f"word{i % 97}" for i in range(100_000)),  # 1 MB of words: phrase and head-noun rules
        "x" * 1_000_000,  # one 1 MB word: the compound rule
        "(" * 1_000_000,  # unclosed parentheses: the remark rule
    ],
    ids=["words", "one word", "parentheses"],
)
def test_a_megabyte_class_name_builds_in_linear_time(name: str, tmp_path: Path, capsys) -> None:
    """Name resolution used to take time cubic in the name (30 kB: 52 s); 1 MB now takes well under 1 s."""
    classes = write(tmp_path, "classes.txt", f"chair\ntable\n{name}\n")
    started = time.monotonic()
    code = treegen_main(["build", "--classes", classes, "--llm", "offline", "-o", str(tmp_path / "t.json")])
    assert code == 0, capsys.readouterr().err
    assert time.monotonic() - started < 60


# --------------------------------------------------------------------------------------- full disk


@pytest.mark.parametrize(
    "argv",
    [
        lambda d: build_argv(d, "-o", str(d / "out.json")),
        lambda d: ["convert", kitchen(d), str(d / "out.json")],
        lambda d: ["edit", kitchen(d), "--move", "lamp", "Small/Tableware"],
    ],
    ids=["build", "convert", "edit in place"],
)
def test_a_full_disk_is_one_line_and_changes_nothing(argv, tmp_path, capsys, monkeypatch) -> None:
    def no_room(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", no_room)  # what atomic_open calls before it renames the file in place
    case = Case("full disk", argv, 2, "cannot write: No space left on device (no room: free disk space")
    check(case, tmp_path, capsys)
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file is gone


def test_a_file_size_limit_is_one_line_and_changes_nothing(tmp_path: Path) -> None:
    """A real short write (`ulimit -f`): Python ignores SIGXFSZ, so the write fails with EFBIG."""
    out = write(tmp_path, "out.json", "my old tree\n")
    convert = f"{sys.executable} -m treegen.cli convert {KITCHEN} {out} --to tree --overwrite"
    command = f"ulimit -f 1; exec {convert}"
    done = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.splitlines()) == 1, done.stderr
    assert done.stderr.startswith("treegen convert: error: ") and "File too large" in done.stderr
    assert Path(out).read_text(encoding="utf-8") == "my old tree\n"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["out.json"]
