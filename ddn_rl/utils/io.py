"""Atomic writes: a file is either absent, the old version, or the complete new one.

:func:`atomic_path` is the one primitive: a temporary file next to the target (same folder, so the
same filesystem; a unique name per process and call, ``.<name>.<pid>-<random>.tmp``) that the caller
writes, then flushed to disk (``fsync``), renamed over the target in one ``os.replace`` and the
folder's entry flushed too, so that neither a kill nor a crash of the machine leaves a torn or empty
file where a complete one was. On an error the temporary file is removed; a killed process leaves it
behind (``ddn_rl.training.rundir`` removes those of a run directory; a cache build's live in its
temporary folder). The new file gets the permissions a plain ``open(path, "w")`` would give it: those
of the file it replaces, else ``0o666`` less the umask.

:func:`append_lines` adds whole lines to a log-like file (JSON Lines results) under an exclusive lock,
after cutting a torn last line that a writer killed mid-append left.

Examples:
    >>> import json, os, tempfile
    >>> d = tempfile.mkdtemp()
    >>> p = atomic_write_json(os.path.join(d, "r.json"), {"a": 1})
    >>> json.load(open(p))
    {'a': 1}
    >>> atomic_write_text(os.path.join(d, "t.txt"), "hi") and open(os.path.join(d, "t.txt")).read()
    'hi'
    >>> _ = append_lines(os.path.join(d, "rows.jsonl"), ['{"x": 1}']); _ = append_lines(os.path.join(d, "rows.jsonl"), ['{"x": 2}'])
    >>> open(os.path.join(d, "rows.jsonl")).read().splitlines()
    ['{"x": 1}', '{"x": 2}']
    >>> sorted(os.listdir(d))  # no temporary file left
    ['r.json', 'rows.jsonl', 't.txt']
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import stat
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

logger = logging.getLogger(__name__)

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


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's (or a folder's entries') data to disk; a filesystem that cannot sync folders is let be."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        os.fsync(fd)
    except OSError as err:
        if not (stat.S_ISDIR(os.fstat(fd).st_mode) and err.errno in (errno.EINVAL, errno.ENOTSUP, errno.EBADF)):
            raise
    finally:
        os.close(fd)


def _temp_next_to(path: Path) -> Path:
    """Create an empty, uniquely named file next to ``path`` with the permissions ``open(path, 'w')`` gives."""
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)  # replacing a file: keep its permissions
    except FileNotFoundError:
        mode = None
    while True:
        tmp = path.parent / f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:12]}.tmp"
        try:  # O_EXCL: never another writer's file; 0o666 less the umask, as for a new file
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
        try:
            if mode is not None:
                os.fchmod(fd, mode)
        finally:
            os.close(fd)
        return tmp


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` in one rename.

    On an exception the temporary file is removed and ``path`` keeps its old content (a kill leaves the
    old content too, and the temporary file). ``durable`` (default): the file is ``fsync``-ed before the
    rename and the folder after it, so that a crash of the machine cannot leave an empty ``path`` either.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_next_to(path)
    try:
        yield tmp
        if durable:
            fsync_path(tmp)
        os.replace(tmp, path)
        if durable:
            fsync_path(path.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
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


def _cut_torn_tail(fd: int, path: Path) -> None:
    """Truncate the file after its last newline (a line without one was left by a writer killed mid-append)."""
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return
    end = size
    while end > 0:
        start = max(0, end - (1 << 16))
        cut = os.pread(fd, end - start, start).rfind(b"\n")
        if cut >= 0:
            end = start + cut + 1
            break
        end = start
    logger.warning("%s: dropped a torn last line (%d bytes without a newline, left by a writer killed mid-append)",
                   path, size - end)
    os.ftruncate(fd, end)


def append_lines(path: str | os.PathLike, lines: Iterable[str]) -> Path:
    """Append ``lines`` (each without its newline) to ``path`` as whole lines, ``fsync``-ed.

    An exclusive ``flock`` of the file serialises concurrent appenders (every one that uses this
    function); a torn last line (no newline) left by a writer killed mid-append is cut first, so the
    file stays a sequence of complete lines and the lines of earlier writers are kept.
    """
    path, lines = Path(path), list(lines)
    for line in lines:
        if "\n" in line:
            raise ValueError(f"append_lines: a line for {path} holds a newline: {line[:60]!r}")
    data = "".join(f"{line}\n" for line in lines).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        _cut_torn_tail(fd, path)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)  # releases the lock
    return path
