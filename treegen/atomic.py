"""Atomic file output: a reader never sees a half-written file, a crash leaves the old file intact."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from treegen.errors import TreegenError


class OutputError(TreegenError, OSError):
    """An output file could not be written (a folder in its place, no permission, disk full).

    Also an OSError, so callers that handle OS errors keep working; the CLIs print it without a traceback.
    """


# What a write says when the disk, a quota or `ulimit -f` has no room for it.
_NO_ROOM = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _cannot_write(target: Path, exc: OSError) -> OutputError:
    hint = " (no room: free disk space or raise the limit, then run again)" if exc.errno in _NO_ROOM else ""
    return OutputError(f"{target}: cannot write: {exc.strerror or exc}{hint}")


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str], mode: str = "w", encoding: str | None = "utf-8"
) -> Iterator[IO]:
    """Open a temporary file next to `path`; on success fsync it and rename it over `path`."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except FileExistsError:  # what mkdir says when the parent is a file
        raise OutputError(f"{target}: cannot write: {target.parent} is a file, not a folder") from None
    except OSError as exc:
        raise _cannot_write(target, exc) from None
    binary = "b" in mode
    # mkstemp creates 0600 files; give the output the permissions a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    try:
        with os.fdopen(fd, mode, encoding=None if binary else encoding, newline=None if binary else "") as f:
            try:
                yield f
            except OSError as exc:  # a write of the caller's found the disk full
                if exc.errno not in _NO_ROOM:
                    raise
                with contextlib.suppress(OSError):  # closing flushes the rest, which fails the same way
                    f.close()
                raise _cannot_write(target, exc) from None
            try:
                f.flush()
                os.fsync(f.fileno())
            except OSError as exc:
                with contextlib.suppress(OSError):  # the close would fail the same way and replace this error
                    f.close()
                raise _cannot_write(target, exc) from None
        try:
            os.replace(tmp, target)
        except OSError as exc:  # e.g. a folder where the file should go
            raise _cannot_write(target, exc) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)
