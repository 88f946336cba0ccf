"""Files written whole or not at all, and never through a planted link.

Every output file is first written to a temporary file created exclusively
(``O_CREAT | O_EXCL``, so an existing file or symlink of that name is never opened)
with an unpredictable name beside the target, then renamed over the target
(``rename`` replaces a symlink there; it does not follow it). On any failure (a full
disk, Ctrl-C) the temporary file is removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


#: Mode of files this package writes: rw for everyone the process's umask allows (read
#: once at import; mkstemp's own 0600 would hide outputs from the user's group).
_UMASK = _umask()
FILE_MODE = 0o666 & ~_UMASK
#: Mode of folders it makes with tempfile (whose own 0700 would hide them likewise).
DIR_MODE = 0o777 & ~_UMASK


def temp_name(path: str | os.PathLike) -> Path:
    """Create an empty temporary file beside ``path`` exclusively; return its path.

    The name starts with ``.`` and the target's name, ends with ``.tmp`` and holds
    random characters in between (``tempfile.mkstemp``).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:100]}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary path to write (by any writer: ffmpeg, pyarrow, matplotlib),
    renamed over ``path`` when the block ends without an exception, removed otherwise.

    Example::

        with atomic_path(out / "results.parquet") as tmp:
            pq.write_table(table, tmp)
    """
    path = Path(path)
    tmp = temp_name(path)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """``open`` on a temporary file renamed over ``path`` at the end (see atomic_path).

    Text modes default to UTF-8; the data is flushed and fsync'ed before the rename,
    so a power cut leaves the old file or the new one.
    """
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file (UTF-8) atomically."""
    with atomic_open(path, "w") as fh:
        fh.write(text)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a binary file atomically."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
