"""Build (on first use) and load the compiled CPU rasteriser in `csrc/`.

The extension is compiled with torch.utils.cpp_extension into a cache folder keyed by a hash of the
sources, the torch and Python versions, the compiler and the flags, so an edit or an upgrade rebuilds
instead of loading a stale library. Environment variables:

- ``HIERSLAM_CACHE_DIR``: cache root (default ``~/.cache/hierslam``);
- ``HIERSLAM_NATIVE=1``: add ``-march=native`` (off by default because cache folders may be shared by
  machines with different CPUs; the flag is part of the hash);
- ``CXX``: the compiler torch uses (default ``c++``).

torch runs whichever `ninja` is first on PATH, and two ninja versions disagree about the build log, so
processes with different PATHs (inside and outside a virtual environment) would rebuild the shared folder
in turn on every load. The ninja next to the interpreter (the `ninja` dependency) is preferred, and the
ninja used is part of the hash.

torch guards its build folder with a ``lock`` file that a killed build leaves behind, after which every
later build waits forever. Builds here are serialised by an ``fcntl`` lock (released by the OS when its
holder dies), and the torch lock file is removed while holding it, so a stale one cannot block.
A failed build raises KernelBuildError with the compiler's last lines; the failure is remembered for the
process (no retry), and the backend registry warns once when it falls back to the torch backend.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import platform
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import torch

EXTENSION_NAME = "hierslam_render_cpu"
SOURCES_DIR = Path(__file__).resolve().parent / "csrc"
ENV_CACHE_DIR = "HIERSLAM_CACHE_DIR"
ENV_NATIVE = "HIERSLAM_NATIVE"
BASE_FLAGS = ("-O3", "-fno-math-errno")
ERROR_TAIL_LINES = 15

_module: ModuleType | None = None
_built_in: Path | None = None
_failure: str | None = None


class KernelBuildError(RuntimeError):
    """The compiled CPU kernel could not be built or loaded; the message says why."""


def cache_root() -> Path:
    configured = os.environ.get(ENV_CACHE_DIR)
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "hierslam"


def compiler_flags() -> list[str]:
    flags = list(BASE_FLAGS)
    if os.environ.get(ENV_NATIVE, "") == "1":
        flags.append("-march=native")
    return flags


def source_files() -> list[Path]:
    return sorted(p for p in SOURCES_DIR.iterdir() if p.suffix in (".cpp", ".h"))


def compiler() -> str:
    return os.environ.get("CXX", "c++")


def ninja_path() -> str:
    """The ninja torch will run: the interpreter's own (pip's `ninja`) when present, else PATH's."""
    beside = Path(sys.executable).parent / "ninja"
    return str(beside) if beside.is_file() else (shutil.which("ninja") or "ninja")


@contextmanager
def ninja_first_on_path() -> Iterator[None]:
    """PATH with `ninja_path()`'s folder first while torch builds."""
    folder = str(Path(ninja_path()).parent)
    saved = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join([folder, saved]) if saved else folder
    try:
        yield
    finally:
        os.environ["PATH"] = saved


def build_key() -> str:
    """Hash of everything that changes the compiled library (and of the ninja that builds it)."""
    digest = hashlib.sha256()
    for path in source_files():
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    parts = (torch.__version__, sys.version, platform.machine(), compiler(), ninja_path(), *compiler_flags())
    for part in parts:
        digest.update(b"\0" + part.encode())
    return digest.hexdigest()[:16]


def build_directory() -> Path:
    return cache_root() / f"{EXTENSION_NAME}-{build_key()}"


@contextmanager
def exclusive_build(directory: Path) -> Iterator[None]:
    """Hold the build lock of `directory`; clears a torch `lock` file a killed build left behind."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / "build.flock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            # Every builder of this folder holds the flock, so a torch lock file seen now is stale.
            (directory / "lock").unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _compiler_tail(exc: BaseException) -> str:
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return "\n".join(lines[-ERROR_TAIL_LINES:]) or type(exc).__name__


def _build(directory: Path) -> ModuleType:
    from torch.utils import cpp_extension

    already_built = any(directory.glob(f"{EXTENSION_NAME}*.so"))
    if not already_built:
        print(f"slam: compiling the CPU rasteriser into {directory} (once, about a minute)", file=sys.stderr)
    with exclusive_build(directory), ninja_first_on_path():
        return cpp_extension.load(
            name=EXTENSION_NAME,
            sources=[str(p) for p in source_files() if p.suffix == ".cpp"],
            extra_cflags=compiler_flags(),
            build_directory=str(directory),
            verbose=False,
        )


def load_extension() -> ModuleType:
    """The compiled module (built on first use); raises KernelBuildError saying why it is unusable."""
    global _module, _built_in, _failure
    if _module is not None:
        return _module
    if _failure is not None:
        raise KernelBuildError(_failure)
    directory = build_directory()
    try:
        _module, _built_in = _build(directory), directory
    except Exception as exc:  # compiler missing or failing, ninja missing, unwritable cache, bad .so
        where = f"with {compiler()!r} in {directory}"
        _failure = f"building the CPU rasteriser {where} failed:\n{_compiler_tail(exc)}"
        raise KernelBuildError(_failure) from exc
    return _module


def extension_status() -> tuple[bool, str]:
    """(usable, where it was built or why not); builds the extension if needed."""
    try:
        load_extension()
    except KernelBuildError as exc:
        return False, str(exc)
    return True, f"compiled kernel in {_built_in}"
