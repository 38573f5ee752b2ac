"""Where curated datasets live, what names them, and how a build is made atomic.

A curated dataset is a folder ``<cache root>/crosstask/<features>-T<horizon>-<key>/`` whose ``key`` is
a hash of every curation option, the horizon, the annotation release's content and the feature
source's fingerprint. It is built in a temporary sibling folder; its files are flushed to disk
(``fsync``), ``COMPLETE`` is written last and the folder is then renamed into place, so an interrupted
build (even ``kill -9``, or a crash of the machine) leaves nothing that a later run would load as
complete; the next build removes the temporary folders of processes that are gone. The cache root is, in order: the ``root`` argument, ``$DDN_RL_CACHE``,
``$XDG_CACHE_HOME/ddn_rl``, ``~/.cache/ddn_rl``.

Integrity: just before ``COMPLETE``, the build writes ``manifest.json``: for every file of the entry its
size, its modification time and a CRC-32 of each 1 MiB block. :func:`verify_files` checks files against
it: sizes always; block checksums in full (``mode='full'``), or for the first, the last and
:data:`SAMPLED_BLOCKS` random blocks of each file (``'sampled'``: a file of at most ``2 +
SAMPLED_BLOCKS`` blocks is checked in full, and so is a file whose modification time differs from the
manifest's: it was written to, or copied without ``-p``), or not at all (``'sizes'``). A
mismatch is a :class:`CacheIntegrityError` whose one-line message names the file, what differs and how
to rebuild. The checksums detect damage (truncation, torn copies, flipped bits), not tampering: whoever
can write the cache can rewrite the manifest too; what keeps a tampered entry from running code is that
it is read without pickle (``ddn_rl.data.dataset``).

Examples:
    >>> import os, tempfile
    >>> os.environ["DDN_RL_CACHE"] = d = tempfile.mkdtemp()
    >>> str(default_cache_root()) == d
    True
    >>> del os.environ["DDN_RL_CACHE"]
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import shutil
import stat
import time
import uuid
import zlib
from pathlib import Path
from typing import Any, Callable, Iterable

from ..utils.io import atomic_write_json, fsync_path

logger = logging.getLogger(__name__)

COMPLETE_MARKER = "COMPLETE"
META_FILE = "meta.json"
REPORT_FILE = "report.json"
MANIFEST_FILE = "manifest.json"
#: Bumped when the manifest's format changes.
MANIFEST_VERSION = 1
#: The checksum granularity: one CRC-32 per block of this many bytes (the last block may be shorter).
BLOCK_SIZE = 1 << 20
#: Random blocks checked per large file by ``mode='sampled'``, besides its first and last block.
SAMPLED_BLOCKS = 4
#: Verification modes of :func:`verify_files`, cheapest first.
VERIFY_MODES = ("sizes", "sampled", "full")


class CacheIntegrityError(RuntimeError):
    """A cache entry is damaged or not laid out as curation writes it; the message names the file."""


def rebuild_hint(entry: Path) -> str:
    return f"remove the entry (rm -r {entry}) and run again to rebuild it"


def default_cache_root() -> Path:
    """``$DDN_RL_CACHE``, else ``$XDG_CACHE_HOME/ddn_rl``, else ``~/.cache/ddn_rl``."""
    if os.environ.get("DDN_RL_CACHE"):
        return Path(os.environ["DDN_RL_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ddn_rl"


def resolve_cache_root(root: str | os.PathLike | None) -> Path:
    """An explicit root (relative paths against the launch directory, as hydra sees it) or the default."""
    if root is None:
        return default_cache_root()
    try:
        from hydra.utils import to_absolute_path

        return Path(to_absolute_path(str(Path(root).expanduser())))
    except ImportError:  # pragma: no cover
        return Path(root).expanduser().resolve()


def cache_key(options: dict[str, Any]) -> str:
    """A short hash of a JSON-able description of everything that determines the content."""
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()[:16]


def is_complete(path: Path) -> bool:
    return (Path(path) / COMPLETE_MARKER).is_file()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_builds(final: Path) -> None:
    """Remove temporary build folders (of any entry next to ``final``) left by processes that are gone."""
    for tmp in final.parent.glob(".*.tmp-*"):
        try:
            pid = int(tmp.name.rsplit(".tmp-", 1)[1].split("-", 1)[0])
        except (IndexError, ValueError):
            continue
        if not _pid_alive(pid):
            logger.info("removing the unfinished build %s (its process %d is gone)", tmp, pid)
            shutil.rmtree(tmp, ignore_errors=True)


def sync_tree(folder: Path) -> None:
    """``fsync`` every file and folder under ``folder`` (the folders after their files)."""
    for dirpath, _dirnames, filenames in os.walk(folder, topdown=False, followlinks=False):
        for name in filenames:
            if not os.path.islink(os.path.join(dirpath, name)):
                fsync_path(os.path.join(dirpath, name))
        fsync_path(dirpath)


def build_atomically(final: Path, build: Callable[[Path], dict[str, Any]]) -> Path:
    """Run ``build(tmp_dir) -> meta`` and move ``tmp_dir`` to ``final`` with ``COMPLETE`` written last.

    If another process completed ``final`` meanwhile, its copy is kept and ours discarded.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_builds(final)
    if final.exists() and not is_complete(final):
        logger.warning("removing incomplete cache folder %s", final)
        shutil.rmtree(final, ignore_errors=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        t0 = time.perf_counter()
        meta = build(tmp)
        meta["build_seconds"] = round(time.perf_counter() - t0, 3)
        atomic_write_json(tmp / META_FILE, meta)
        write_manifest(tmp)  # after every other file, before COMPLETE
        sync_tree(tmp)  # every byte on disk before COMPLETE says so (a crash of the machine, not only a kill)
        atomic_write_json(tmp / COMPLETE_MARKER, {"key": final.name, "created": time.time()})
        try:
            os.rename(tmp, final)
        except OSError:
            if is_complete(final):
                logger.info("another process completed %s first; using it", final)
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
        else:
            fsync_path(final.parent)  # the rename itself
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_meta(path: Path) -> dict[str, Any]:
    return json.loads((Path(path) / META_FILE).read_text())


# ---- integrity -------------------------------------------------------------------------------------------
def _block_checksums(path: Path, blocks: Iterable[int] | None = None) -> dict[int, str]:
    """CRC-32 (8 hex digits) of the given 1 MiB blocks of ``path`` (default: all), read without mmap."""
    out: dict[int, str] = {}
    buf = bytearray(BLOCK_SIZE)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        if blocks is None:
            i = 0
            while True:
                n = f.readinto(buf)
                if not n:
                    break
                out[i] = f"{zlib.crc32(view[:n]):08x}"
                i += 1
        else:
            for i in sorted(set(blocks)):
                f.seek(i * BLOCK_SIZE)
                n = f.readinto(buf)
                out[i] = f"{zlib.crc32(view[:n]):08x}"
    return out


def _entry_files(folder: Path) -> list[str]:
    """Every path under ``folder`` (relative, ``/``-separated) that is not a folder, sorted."""
    names = []
    for dirpath, dirnames, filenames in os.walk(folder, followlinks=False):
        rel = Path(dirpath).relative_to(folder)
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            names.append((rel / name).as_posix())
    return sorted(names)


def write_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """Write ``folder/manifest.json``: size, mtime and block checksums of every file but ``COMPLETE``."""
    folder = Path(folder)
    files = {}
    for name in _entry_files(folder):
        if name in (MANIFEST_FILE, COMPLETE_MARKER):
            continue
        path = folder / name
        st = path.stat()
        sums = _block_checksums(path)
        files[name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "crc32": [sums[i] for i in range(len(sums))]}
    manifest = {"version": MANIFEST_VERSION, "checksum": "crc32", "block_size": BLOCK_SIZE, "files": files}
    atomic_write_json(folder / MANIFEST_FILE, manifest, indent=None)
    return manifest


def read_manifest(entry: str | os.PathLike) -> dict[str, Any]:
    """The entry's manifest (plain JSON), checked for shape; a :class:`CacheIntegrityError` if absent or malformed."""
    entry = Path(entry)
    path = entry / MANIFEST_FILE

    def fail(what: str):
        raise CacheIntegrityError(f"{path}: {what}; {rebuild_hint(entry)}")

    if path.is_symlink() or not path.is_file():
        fail("missing (the entry was written before cache manifests, or by something else)")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        fail(f"not valid JSON ({err})")
    if not isinstance(manifest, dict) or manifest.get("version") != MANIFEST_VERSION:
        fail(f"unknown manifest version (expected {MANIFEST_VERSION})")
    if manifest.get("checksum") != "crc32" or manifest.get("block_size") != BLOCK_SIZE:
        fail(f"unknown checksum scheme (expected crc32 over {BLOCK_SIZE}-byte blocks)")
    files = manifest.get("files")
    if not isinstance(files, dict):
        fail("no 'files' table")
    for name, rec in files.items():
        ok = (isinstance(rec, dict) and set(rec) == {"size", "mtime_ns", "crc32"}
              and all(isinstance(rec[k], int) and not isinstance(rec[k], bool) and rec[k] >= 0 for k in ("size", "mtime_ns"))
              and isinstance(rec["crc32"], list) and len(rec["crc32"]) == -(-rec["size"] // BLOCK_SIZE)
              and all(isinstance(c, str) and len(c) == 8 for c in rec["crc32"]))
        if not ok:
            fail(f"malformed record for {name!r}")
    return manifest


def check_file_set(entry: str | os.PathLike, manifest: dict[str, Any], expected: set[str]) -> None:
    """The entry holds exactly ``expected`` (plus the manifest and ``COMPLETE``), each a regular file, and the
    manifest lists exactly ``expected``."""
    entry = Path(entry)
    present = set(_entry_files(entry))
    wanted = set(expected) | {MANIFEST_FILE, COMPLETE_MARKER}
    for name in sorted(present - wanted):
        raise CacheIntegrityError(f"{entry / name}: unexpected file in the cache entry (curation never writes it); "
                                  f"{rebuild_hint(entry)}")
    for name in sorted(wanted - present):
        raise CacheIntegrityError(f"{entry / name}: missing from the cache entry; {rebuild_hint(entry)}")
    for name in sorted(present):
        mode = os.lstat(entry / name).st_mode
        if not stat.S_ISREG(mode):
            raise CacheIntegrityError(f"{entry / name}: not a regular file (a link or a device); {rebuild_hint(entry)}")
    listed = set(manifest["files"])
    for name in sorted(listed ^ set(expected)):
        where = "listed in the manifest but not part of the layout" if name in listed else "not listed in the manifest"
        raise CacheIntegrityError(f"{entry / name}: {where}; {rebuild_hint(entry)}")


def verify_files(
    entry: str | os.PathLike,
    manifest: dict[str, Any],
    names: Iterable[str],
    mode: str = "sampled",
    *,
    rng: random.Random | None = None,
) -> dict[str, Any]:
    """Check ``names`` (paths relative to ``entry``) against the manifest (see the module doc).

    Returns what was done: ``{"files", "bytes_checksummed", "full", "mtime_changed"}``.
    """
    if mode not in VERIFY_MODES:
        raise ValueError(f"verify: {mode!r} is not one of {', '.join(map(repr, VERIFY_MODES))}")
    entry = Path(entry)
    rng = rng if rng is not None else random.Random(int.from_bytes(os.urandom(8), "little"))
    done = {"files": 0, "bytes_checksummed": 0, "full": [], "mtime_changed": []}
    for name in names:
        rec = manifest["files"].get(name)
        path = entry / name
        if rec is None:
            raise CacheIntegrityError(f"{path}: not listed in the manifest; {rebuild_hint(entry)}")
        try:
            st = os.stat(path)
        except FileNotFoundError:
            raise CacheIntegrityError(f"{path}: missing from the cache entry; {rebuild_hint(entry)}") from None
        if st.st_size != rec["size"]:
            raise CacheIntegrityError(f"{path}: size {st.st_size} bytes, the manifest says {rec['size']} "
                                      f"({'truncated' if st.st_size < rec['size'] else 'grown'}); {rebuild_hint(entry)}")
        done["files"] += 1
        n_blocks = len(rec["crc32"])
        mtime_changed = st.st_mtime_ns != rec["mtime_ns"]
        if mtime_changed:
            done["mtime_changed"].append(name)
        if mode == "sizes":
            continue
        if mode == "full" or mtime_changed or n_blocks <= 2 + SAMPLED_BLOCKS:
            blocks = None
            done["full"].append(name)
        else:
            blocks = {0, n_blocks - 1, *rng.sample(range(1, n_blocks - 1), SAMPLED_BLOCKS)}
        sums = _block_checksums(path, blocks)
        done["bytes_checksummed"] += st.st_size if blocks is None else len(sums) * BLOCK_SIZE
        for i, crc in sums.items():
            if i >= n_blocks or crc != rec["crc32"][i]:
                lo = i * BLOCK_SIZE
                why = " (modified after curation: its mtime changed)" if mtime_changed else ""
                raise CacheIntegrityError(f"{path}: checksum mismatch in bytes {lo}-{min(lo + BLOCK_SIZE, rec['size'])}"
                                          f"{why}; {rebuild_hint(entry)}")
        if blocks is None and len(sums) != n_blocks:
            raise CacheIntegrityError(f"{path}: {len(sums)} blocks read, the manifest lists {n_blocks}; {rebuild_hint(entry)}")
    return done
