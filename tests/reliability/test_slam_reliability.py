"""Hostile inputs to the `slam` CLI, run in-process through `slam.cli.main`: each case gives exit code 2 and a
one-line message naming what and where, never a traceback, and changes no user file.

Classes (issue 17, slam side): the output-folder contract (a foreign non-empty --out, OUT/scene/ of user
files, --out a file or under one, resume after the tree was edited in place, a failed extension of a finished
run), preflight (device, backend, seed, resolution, a non-UTF-8 config, a full disk) and clear messages
(empty or corrupt checkpoints, a bad poses.txt).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import treegen.atomic
from slam.cli import main
from slam.mapping import MappingDivergedError
from slam.synth import SynthConfig, write_scene
from slam.system import SlamSystem
from treegen.resources import trees_dir

FAST = """\
backend: torch
tracking:
  lm_iterations: 4
mapping:
  iterations: 5
  first_frame_iterations: 20
  final_iterations: 10
run:
  checkpoint_every: 2
  concurrent: false
"""
CUDA = torch.cuda.is_available()


def snapshot(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file below `folder`."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def slam(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def assert_clean_error(code: int, err: str, fragment: str) -> None:
    assert code == 2, err
    assert fragment in err, err
    assert "Traceback" not in err and "weights_only=False" not in err


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reliability")
    write_scene(root / "scene", SynthConfig(seed=0, frames=4, resolution=(40, 30)), progress=False)
    (root / "fast.yaml").write_text(FAST, encoding="utf-8")
    (root / "user").mkdir()
    (root / "user" / "config.yaml").write_text("my own notes\n", encoding="utf-8")
    (root / "a_file").write_text("not a folder\n", encoding="utf-8")
    (root / "latin1.yaml").write_bytes("seed: 1  # caf\xe9\n".encode("latin-1"))
    shutil.copy(trees_dir() / "replica_v2.json", root / "tree.json")
    return root


def run_args(root: Path, out: Path, *extra: str | Path) -> list[str | Path]:
    return ["run", "--data", root / "scene", "--config", root / "fast.yaml", "--out", out, "--quiet", *extra]


# ----- preflight: refused before any data is read ----------------------------------------------------------
PREFLIGHT = [
    pytest.param(("--backend", "gsplat"), "--backend gsplat", marks=pytest.mark.skipif(CUDA, reason="CUDA")),
    pytest.param(
        ("--device", "cuda"), "CUDA is not available", marks=pytest.mark.skipif(CUDA, reason="CUDA")
    ),
    (("--device", "tpu"), "device must be cpu, cuda or cuda:N"),
    (("--device", "cuda:x"), "device must be cpu, cuda or cuda:N"),
    (("--seed", "-1"), "seed must be in 0..4294967295"),
    (("--seed", str(2**64)), "seed must be in 0..4294967295"),
    (("--resolution", "8x6"), "at least 16 pixels"),
    (("--resolution", "100000x100000"), "needs about"),
]


@pytest.mark.parametrize(("extra", "fragment"), PREFLIGHT)
def test_preflight_refuses_before_any_work(root: Path, tmp_path: Path, capsys, extra, fragment) -> None:
    code, err = slam(capsys, *run_args(root, tmp_path / "out", *extra))
    assert_clean_error(code, err, fragment)
    assert err.count("\n") == 1  # one line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (("--seed", "-1"), "--seed must be in 0..4294967295"),
        (("--resolution", "100000x100000"), "needs about"),
    ],
)
def test_synth_preflight_refuses_before_any_work(tmp_path: Path, capsys, extra, fragment) -> None:
    code, err = slam(capsys, "synth", "--out", tmp_path / "s", "--frames", "1", "--quiet", *extra)
    assert_clean_error(code, err, fragment)
    assert not (tmp_path / "s").exists()


def test_a_config_that_is_not_utf8_is_named(root: Path, tmp_path: Path, capsys) -> None:
    code, err = slam(capsys, "run", "--config", root / "latin1.yaml", "--out", tmp_path / "out", "--quiet")
    assert_clean_error(code, err, "latin1.yaml is not UTF-8 text")


# ----- the output-folder contract --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("out", "fragment"),
    [("user", "not made by `slam run`"), ("a_file", "is a file"), ("a_file/sub", "lies under")],
)
def test_run_refuses_an_out_it_did_not_make(root: Path, capsys, out: str, fragment: str) -> None:
    before = snapshot(root)
    code, err = slam(capsys, *run_args(root, root / out))
    assert_clean_error(code, err, fragment)
    assert snapshot(root) == before


@pytest.mark.parametrize("overwrite", [(), ("--overwrite",)])
def test_run_without_data_never_replaces_user_files_in_out_scene(tmp_path: Path, capsys, overwrite) -> None:
    out = tmp_path / "out"
    (out / "scene").mkdir(parents=True)
    (out / "scene" / "traj.txt").write_text("my trajectory\n", encoding="utf-8")
    (out / ".hierslam-run.json").write_text('{"command": "slam run"}\n', encoding="utf-8")
    before = snapshot(out / "scene")
    code, err = slam(capsys, "run", "--out", out, "--resolution", "40x30", "--quiet", *overwrite)
    assert_clean_error(code, err, "did not write")
    assert snapshot(out / "scene") == before


def test_synth_refuses_a_folder_of_user_files(root: Path, capsys) -> None:
    before = snapshot(root / "user")
    code, err = slam(capsys, "synth", "--out", root / "user", "--frames", "1", "--quiet")
    assert_clean_error(code, err, "not made by `slam synth`")
    assert snapshot(root / "user") == before


@pytest.fixture(scope="module")
def finished(root: Path) -> Path:
    """A finished 2-frame run whose tree is a copy the tests may edit."""
    out = root / "finished"
    assert main([str(a) for a in run_args(root, out, "--frames", "0:2", "--tree", root / "tree.json")]) == 0
    return out


def test_a_failed_extension_leaves_the_finished_run_unchanged(
    root: Path, finished: Path, capsys, monkeypatch
):
    before = snapshot(finished)
    original = SlamSystem.process

    def diverge_at_the_third_frame(self: SlamSystem, frame):  # noqa: ANN001, ANN202
        if self.frames_processed == 2:
            raise MappingDivergedError(f"frame {frame.index}: mapping loss is NaN")
        return original(self, frame)

    monkeypatch.setattr(SlamSystem, "process", diverge_at_the_third_frame)
    args = run_args(root, finished, "--frames", "0:4", "--tree", root / "tree.json", "--resume")
    code, err = slam(capsys, *args)
    assert_clean_error(code, err, "is unchanged")
    after = snapshot(finished)
    assert {name: after[name] for name in before} == before  # the extension's files are beside it


def test_resume_after_the_tree_was_edited_in_place_is_refused(root: Path, finished: Path, capsys) -> None:
    tree = root / "tree.json"
    original = tree.read_text(encoding="utf-8")
    before = snapshot(finished)
    tree.write_text(json.dumps(json.loads(original), indent=1), encoding="utf-8")  # same tree, other bytes
    try:
        code, err = slam(capsys, *run_args(root, finished, "--frames", "0:4", "--tree", tree, "--resume"))
    finally:
        tree.write_text(original, encoding="utf-8")
    assert_clean_error(code, err, "tree.json changed since the run started")
    assert snapshot(finished) == before


def test_a_run_of_its_own_is_not_replaced_without_overwrite(root: Path, finished: Path, capsys) -> None:
    before = snapshot(finished)
    code, err = slam(capsys, *run_args(root, finished, "--frames", "0:2", "--tree", root / "tree.json"))
    assert_clean_error(code, err, "--overwrite to replace it")
    assert snapshot(finished) == before


# ----- disk full -------------------------------------------------------------------------------------------
class _FullDisk:
    """A file object that accepts `room` bytes, then fails as a full disk does."""

    def __init__(self, f, room: int) -> None:  # noqa: ANN001
        self._f, self._room = f, room

    def write(self, data) -> int:  # noqa: ANN001
        if len(data) > self._room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._f, name)

    def __enter__(self) -> _FullDisk:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


def test_a_full_disk_during_the_checkpoint_save_is_a_clear_error(
    root: Path, tmp_path: Path, capsys, monkeypatch
):
    fdopen = os.fdopen
    monkeypatch.setattr(treegen.atomic.os, "fdopen", lambda *a, **k: _FullDisk(fdopen(*a, **k), 10_000))
    code, err = slam(capsys, *run_args(root, tmp_path / "out", "--frames", "0:2", "--codec", "none"))
    assert_clean_error(code, err, "No space left on device (no room")
    assert not list((tmp_path / "out").glob(".*.tmp"))


def test_synth_under_ulimit_f_is_a_clear_error(tmp_path: Path) -> None:
    command = (
        f"ulimit -f 16; exec {sys.executable} -m slam.cli synth --out {tmp_path / 's'} --frames 2 --quiet"
    )
    done = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=120)
    assert_clean_error(done.returncode, done.stderr, "File too large (no room")


# ----- messages --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("content", "fragment"),
    [(b"", "is empty (0 bytes)"), (b"PK\x03\x04 truncated", "is damaged or not a PyTorch file")],
)
def test_an_empty_or_corrupt_checkpoint_says_why(
    tmp_path: Path, capsys, content: bytes, fragment: str
) -> None:
    (tmp_path / "checkpoint.pt").write_bytes(content)
    for command in ("eval", "render"):
        code, err = slam(capsys, command, tmp_path)
        assert_clean_error(code, err, fragment)


def test_a_bad_poses_txt_names_the_file_and_the_line(root: Path, tmp_path: Path, capsys) -> None:
    data = tmp_path / "folder"
    (data / "rgb").mkdir(parents=True)
    shutil.copy(root / "scene" / "results" / "frame000000.jpg", data / "rgb" / "0.jpg")
    shutil.copy(root / "scene" / "results" / "frame000001.jpg", data / "rgb" / "1.jpg")
    (data / "intrinsics.txt").write_text("30 0 20\n0 30 15\n0 0 1\n", encoding="utf-8")
    (data / "poses.txt").write_text("# poses\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", encoding="utf-8")
    code, err = slam(capsys, "run", "--data", data, "--mode", "mono", "--out", tmp_path / "out", "--quiet")
    assert_clean_error(code, err, "poses.txt, line 3: 7 numbers")


@pytest.mark.parametrize(
    ("command", "flag", "name"), [("render", "-o", "view.png"), ("eval", "--out", "metrics.json")]
)
def test_render_and_eval_never_replace_a_user_file(
    finished: Path, tmp_path: Path, capsys, command: str, flag: str, name: str
) -> None:
    target = tmp_path / name
    target.write_bytes(b"the user's own file")
    code, err = slam(capsys, command, finished, flag, target)
    assert_clean_error(code, err, "already exists; pass --overwrite to replace it")
    assert target.read_bytes() == b"the user's own file"
    assert slam(capsys, command, finished, flag, target, "--overwrite")[0] == 0
    assert target.read_bytes() != b"the user's own file"
