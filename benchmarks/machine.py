"""Where and on what a benchmark ran: machine, threads, renderer backend, commit and date.

info = environment()            # JSON-ready dict, recorded with every raw result
caption(info, "160x120")        # "Machine: ...; resolution 160x120; backend cpu; 1 thread; <date>; ..."
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import warnings
from pathlib import Path
from typing import Any

import torch

from slam import __version__
from slam.commands.info import cpu_name
from slam.render import resolve_backend

REPO = Path(__file__).resolve().parents[1]


def git_commit(repo: Path = REPO) -> dict[str, Any]:
    """{"commit": full hash or None, "dirty": uncommitted changes to tracked files (None outside git)}."""
    try:
        commit = _git(repo, "rev-parse", "HEAD").strip()
        dirty = bool(_git(repo, "status", "--porcelain", "--untracked-files=no").strip())
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True, timeout=30
    ).stdout


def machine_name() -> str:
    """ "AMD EPYC 7B13, 2 cores, Linux x86_64" (plus the CUDA device when there is one)."""
    name = f"{cpu_name()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"
    if torch.cuda.is_available():
        name += f", {torch.cuda.get_device_name(0)}"
    return name


def auto_backend(device: str = "cpu") -> str:
    """The renderer backend that `backend: auto` resolves to for `device` here."""
    with warnings.catch_warnings():  # the fallback warning is the renderer's business, not the report's
        warnings.simplefilter("ignore")
        return resolve_backend("auto", device)


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def environment() -> dict[str, Any]:
    """Everything a table caption and a raw result record need about this run's machine and code."""
    return {
        "machine": machine_name(),
        "threads": torch.get_num_threads(),
        "backend": auto_backend(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "hierslam": __version__,
        **git_commit(),
        "date": utc_now(),
    }


def short_commit(info: dict[str, Any]) -> str:
    commit = info.get("commit")
    if not commit:
        return "unknown commit"
    return commit[:10] + ("+local changes" if info.get("dirty") else "")


def caption(info: dict[str, Any], resolution: str, backend: str | None = None) -> str:
    """The line every table carries: machine, resolution, backend, thread count, date, commit."""
    threads = info["threads"]
    return (
        f"Machine: {info['machine']}; resolution {resolution}; backend {backend or info['backend']}; "
        f"{threads} thread{'s' if threads != 1 else ''}; {info['date'][:10]}; commit {short_commit(info)}"
    )
