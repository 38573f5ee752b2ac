"""Atomic writes: a file is either absent, the old version, or the complete new one.

Examples:
    >>> import json, os, tempfile
    >>> d = tempfile.mkdtemp()
    >>> p = atomic_write_json(os.path.join(d, "r.json"), {"a": 1})
    >>> json.load(open(p))
    {'a': 1}
    >>> atomic_write_text(os.path.join(d, "t.txt"), "hi") and open(os.path.join(d, "t.txt")).read()
    'hi'
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

#: errno values that mean "the disk (or this process's share of it) is full"
NO_SPACE = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


class DiskSpaceError(OSError):
    """Not enough disk space for a write (checked up front, or a write failed with ENOSPC); names the path."""

    def __init__(self, message: str):
        super().__init__(message)
        self.errno = errno.ENOSPC

    def __str__(self) -> str:
        return str(self.args[0])


def is_no_space(err: BaseException) -> bool:
    """Whether ``err`` is an ``OSError`` for a full disk (ENOSPC / EDQUOT / EFBIG)."""
    return isinstance(err, OSError) and err.errno in NO_SPACE


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` in one rename.

    On an exception (or a kill) the temporary file is removed and ``path`` keeps its old content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike, obj: Any, **dump_kwargs) -> Path:
    """Write ``obj`` as JSON (indent 2, sorted keys by default) atomically and return the path."""
    dump_kwargs.setdefault("indent", 2)
    dump_kwargs.setdefault("sort_keys", True)
    return atomic_write_text(path, json.dumps(obj, **dump_kwargs) + "\n")


def atomic_save(path: str | os.PathLike, save: Callable[[Path], None]) -> Path:
    """Call ``save(tmp_path)`` (e.g. ``lambda p: torch.save(obj, p)``) and move the result to ``path``."""
    with atomic_path(path) as tmp:
        save(tmp)
    return Path(path)
