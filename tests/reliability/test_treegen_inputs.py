"""treegen against hostile inputs: every case exits with the expected code and message, without a traceback,
and leaves every file of the user as it was.

Each case builds its inputs in a fresh folder, runs the CLI in-process, and compares the folder's bytes before
and after (a case that is meant to write lists the files it writes).
"""

from __future__ import annotations

import logging
import shutil
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from treegen.cli import main as treegen_main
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
    case = Case("credentials", lambda d: openai_argv(d, url), 2, f"LLM server http://***@{address}/v1/?key=***")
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
