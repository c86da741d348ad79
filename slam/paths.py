"""Where real datasets live (`$HIERSLAM_DATA`, else `<repository>/../shared/data`) and the contract of the
output folders the `slam` commands write (`claim_folder`, the MARKER file).

Tests and benchmarks read real data only through `data_root()`, so a user points them at their own copy with
`HIERSLAM_DATA=/path/to/data` and a machine without the data skips those tests.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from treegen.atomic import atomic_write_text
from treegen.errors import TreegenError

DATA_ENV_VAR = "HIERSLAM_DATA"

# slam/paths.py -> the repository root is two levels up (only meaningful in a source checkout).
_REPO_ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The real-data folder; it may not exist (callers check, tests skip)."""
    configured = os.environ.get(DATA_ENV_VAR, "").strip()
    if configured:
        return Path(configured).expanduser()
    return (_REPO_ROOT / ".." / "shared" / "data").resolve()


def data_path(*parts: str) -> Path:
    """A path inside the real-data folder, e.g. `data_path("trajectories", "fr2_desk_ORB.txt")`."""
    return data_root().joinpath(*parts)


# ----- output folders --------------------------------------------------------------------------------------
MARKER = ".hierslam-run.json"
"""The file in every folder a `slam` command made: which command, and for `slam run` which run (settings
hash, the tree's and class list's content hashes, the data's path and fingerprint)."""


class OutputFolderError(TreegenError):
    """An output folder that a command may not write into (a file, under a file, someone else's files)."""


def check_folder_location(folder: Path, option: str = "--out") -> None:
    """`folder` is a folder or can be made one: neither a file nor under a file."""
    for path in (folder, *folder.parents):
        if path.exists() or path.is_symlink():
            if not path.is_dir():
                where = "is a file" if path == folder else f"lies under {path}, which is a file"
                raise OutputFolderError(f"{option} {folder}: {where}, not a folder")
            return


def read_marker(folder: Path) -> dict[str, Any] | None:
    """The marker of `folder`, None without a readable one."""
    try:
        marker = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) and isinstance(marker.get("command"), str) else None


def write_marker(folder: Path, marker: dict[str, Any]) -> None:
    atomic_write_text(folder / MARKER, json.dumps(marker, indent=2, sort_keys=True) + "\n")


def claim_folder(folder: Path, command: str, *, overwrite: bool, option: str = "--out") -> dict | None:
    """Make `folder` the output folder of `command`: returns its marker when `command` made it before, None
    when it is new or empty (then it is created and marked). A non-empty folder that `command` did not make
    is refused unless `overwrite` (then it is marked as `command`'s; files are replaced only by name)."""
    check_folder_location(folder, option)
    marker = read_marker(folder)
    if marker is not None and marker["command"] == command:
        return marker
    if not overwrite and has_entries(folder):
        made = f"made by `{marker['command']}`" if marker else f"not made by `{command}` (no {MARKER})"
        raise OutputFolderError(
            f"{option} {folder}: the folder is not empty and {made}; choose another {option} or pass "
            "--overwrite to write into it (files of the same names are replaced)"
        )
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputFolderError(
            f"{option} {folder}: cannot create the folder: {exc.strerror or exc}"
        ) from None
    write_marker(folder, {"command": command})
    return None


def has_entries(folder: Path) -> bool:
    """`folder` holds anything besides a MARKER."""
    try:
        return folder.is_dir() and any(path.name != MARKER for path in folder.iterdir())
    except OSError as exc:
        raise OutputFolderError(f"{folder}: cannot read the folder: {exc.strerror or exc}") from None


def content_sha256(path: Path) -> str:
    """sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_fingerprint(path: Path) -> str:
    """A cheap identity of a dataset: sha256 over the relative name and size of every file below `path`
    (no file is read, so it costs one stat per file)."""
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        if file.name != MARKER:
            digest.update(f"{file.relative_to(path)}\t{file.stat().st_size}\n".encode())
    return digest.hexdigest()


def settings_sha256(settings: dict[str, Any]) -> str:
    """sha256 of a JSON-able settings dictionary (key order does not matter)."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()
