"""Atomic file writes: the one way synthtraj, the predictor and bench/ put a file in place.

`atomic_write(path)` writes to a temp name in the same folder that is unique per writer
(`.NAME.PID.RANDOM.tmp`), fsyncs it, renames it over `path` and fsyncs the folder, so a reader sees the old
file or the whole new one, never a part, and two writers never share a temp file. Any failure (an exception,
Ctrl-C) removes the temp.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO

TMP_SUFFIX = ".tmp"


def temp_name(path: str | os.PathLike) -> Path:
    """A fresh temp path beside `path`, unique per process and call: .NAME.PID.RANDOM.tmp."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}")


def is_temp_of(name: str, final: str) -> bool:
    """Whether file name `name` is a temp name `temp_name` makes for a file called `final`."""
    return name.startswith(f".{final}.") and name.endswith(TMP_SUFFIX)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temp file beside `path` for writing (`mode` "wb" or "w"); on a clean exit it is flushed, fsynced
    and renamed over `path`; on any exception it is removed and the exception goes on."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    if path.exists() and not path.is_file():  # a rename would replace a folder, a device node, a FIFO
        raise OSError(errno.EEXIST, "exists and is not a regular file", str(path))
    tmp = temp_name(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # umask applies, as for open()
    except OSError as e:
        raise _named(e, tmp, path) from None
    try:
        with os.fdopen(fd, mode, encoding=None if "b" in mode else "utf-8") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise _named(e, tmp, path)
        raise
    _fsync_dir(path.parent)


def _named(e: OSError, tmp: Path, path: Path) -> OSError:
    """`e` naming the file the caller asked for (not its temp name), so `error: PATH: reason` says PATH."""
    if e.filename is None or e.filename == str(tmp):
        e.filename = str(path)
        if e.filename2 is not None:
            e.filename2 = None
    return e


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write `data` (bytes, or str as UTF-8) to `path` through `atomic_write`."""
    with atomic_write(path, "w" if isinstance(data, str) else "wb") as f:
        f.write(data)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in `directory` durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
