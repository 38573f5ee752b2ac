"""One run per directory: a lock file while a run works in it, and a record of which run it holds.

Two trainings started in the same second used to write into one hydra run directory, and a run started
with an explicit ``hydra.run.dir`` of another run overwrote its ``.hydra/config.yaml`` (which then named
seed 0 while the checkpoints were seed 1's). :func:`claim_run_dir` prevents both:

- ``run.lock`` is created with ``O_CREAT | O_EXCL`` and holds the owner's pid, host and start time;
  while it exists another run is refused. A lock whose pid is dead on this host (the run was killed)
  is stale and taken over (under an ``flock`` of the directory, so two processes cannot both take it).
- ``run.json`` records the settings of the run that owns the directory. A directory that holds
  training outputs (``checkpoints/*.pt``, ``results.json``) is refused to every run except one that
  resumes from a checkpoint inside it with the same settings (``epochs``, ``resume``, ``device``,
  ``threads``, ``progress``, ``logger`` and ``data.cache_root`` may change).
- A recipe that cannot resume (evaluate, compare, ...: ``RunDirCallback(resume_key=None)``) is refused
  every directory that holds such outputs.
- The temporary files of atomic writes a killed run left (``checkpoints/.last.pt.*.tmp`` ...) are
  removed once the lock is held.

``recipes/train.py`` claims its directory twice: from a hydra callback (:class:`RunDirCallback`, before
hydra writes ``.hydra/``), and again in ``run()`` (the same process: a no-op then; it protects in-process
calls and multirun jobs, which the callback does not see).

Examples:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> lock = claim_run_dir(d, {"seed": 0})
    >>> claim_run_dir(d, {"seed": 0}).owned          # the same process: re-entrant
    False
    >>> lock.release()
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import logging
import os
import socket
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ddn_rl.utils.io import atomic_write_json

log = logging.getLogger(__name__)

LOCK_FILE = "run.lock"
OWNER_FILE = "run.json"
#: config keys a resumed run may change (dotted paths; ``hydra`` is never part of a run's identity)
MAY_CHANGE_ON_RESUME = ("resume", "epochs", "progress", "threads", "device", "logger", "data.cache_root")
#: a lock file that is still empty this long after it was created belongs to a process killed while writing it
EMPTY_LOCK_GRACE_S = 5.0


class RunDirError(ValueError):
    """The run directory is in use by another run or holds another run's files; names the directory."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


@contextlib.contextmanager
def _dir_flock(folder: Path):
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the flock


@dataclass
class RunDirLock:
    """A claimed run directory; :meth:`release` removes ``run.lock`` if this process created it."""

    run_dir: Path
    token: str
    owned: bool

    def release(self) -> None:
        if not self.owned:
            return
        lock = self.run_dir / LOCK_FILE
        holder = _read_json(lock)
        if holder is not None and holder.get("token") == self.token:
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
        self.owned = False


def _describe(holder: Mapping[str, Any]) -> str:
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return f"pid {holder.get('pid')} on {holder.get('host')}, started {when}"


def acquire_lock(run_dir: str | os.PathLike, timeout_s: float = 10.0) -> RunDirLock:
    """Create ``run_dir/run.lock`` exclusively (taking over a stale one); :class:`RunDirError` if another
    live process holds it. Re-entrant within a process (the returned lock then does not own the file)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / LOCK_FILE
    host = socket.gethostname()
    me = {"pid": os.getpid(), "host": host, "token": uuid.uuid4().hex, "started": time.time(), "argv": sys.argv[:8]}
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(me, fh)
                fh.flush()
                os.fsync(fh.fileno())
            return RunDirLock(run_dir, me["token"], owned=True)
        holder = _read_json(lock)
        if holder is not None and holder.get("pid") == os.getpid() and holder.get("host") == host:
            return RunDirLock(run_dir, str(holder.get("token")), owned=False)
        if holder is None:  # being written, or its writer was killed between create and write
            try:
                age = time.time() - lock.stat().st_mtime
            except FileNotFoundError:
                continue
            if age < EMPTY_LOCK_GRACE_S and time.monotonic() < deadline:
                time.sleep(0.05)
                continue
            stale = True
        else:
            pid = holder.get("pid")
            stale = holder.get("host") == host and isinstance(pid, int) and not _pid_alive(pid)
        if not stale:
            raise RunDirError(f"{run_dir}: in use by another run ({_describe(holder)}); pick another hydra.run.dir "
                              f"(or remove {lock} if that run is gone)")
        with _dir_flock(run_dir):  # take over: only if the lock is still the stale one we looked at
            if _read_json(lock) == holder:
                with contextlib.suppress(FileNotFoundError):
                    lock.unlink()
                log.warning("%s: took over the stale lock of a run that is gone (%s)", run_dir,
                            _describe(holder) if holder else "empty lock file")


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for key, value in obj.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out or {prefix[:-1]: {}}
    return {prefix[:-1]: obj}


def run_identity(config: Mapping[str, Any]) -> dict[str, Any]:
    """The settings that make a run (dotted keys), without those a resume may change."""
    flat = _flatten({k: v for k, v in config.items() if k != "hydra"})
    return {k: v for k, v in flat.items()
            if not any(k == p or k.startswith(p + ".") for p in MAY_CHANGE_ON_RESUME)}


def _outputs(run_dir: Path) -> list[str]:
    found = sorted(p.name for p in (run_dir / "checkpoints").glob("*.pt")) if (run_dir / "checkpoints").is_dir() else []
    found = [f"checkpoints/{name}" for name in found]
    if (run_dir / "results.json").exists():
        found.append("results.json")
    return found


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def check_owner(run_dir: str | os.PathLike, identity: Mapping[str, Any] | None, resume: str | os.PathLike | None,
                resumable: bool = True) -> None:
    """Refuse (:class:`RunDirError`) a directory holding another run's outputs (see the module doc);
    ``resumable=False`` (a recipe that cannot resume, e.g. evaluate): refuse it whatever ``resume`` says."""
    run_dir = Path(run_dir)
    outputs = _outputs(run_dir)
    if not outputs:
        return
    hint = "leave hydra.run.dir at its default (a fresh directory per run)"
    if not resumable:
        raise RunDirError(f"{run_dir}: holds another run's files ({', '.join(outputs)}), which this run would overwrite; "
                          f"pick another hydra.run.dir, or {hint}")
    if resume is None or not _inside(Path(resume), run_dir):
        raise RunDirError(f"{run_dir}: holds another run's files ({', '.join(outputs)}); {hint}, or resume={run_dir} "
                          "to continue that run")
    owner = _read_json(run_dir / OWNER_FILE)
    if owner is None or identity is None or not isinstance(owner.get("identity"), dict):
        return  # a directory from before run.json existed: the checkpoint checks decide
    saved = owner["identity"]
    keys = sorted(k for k in set(saved) | set(identity) if saved.get(k, "<unset>") != identity.get(k, "<unset>"))
    if keys:
        diffs = ", ".join(f"{k} ({saved.get(k, '<unset>')!r} vs {identity.get(k, '<unset>')!r})" for k in keys[:6])
        more = f" and {len(keys) - 6} more" if len(keys) > 6 else ""
        raise RunDirError(f"{run_dir}: holds a run with other settings: {diffs}{more} (that run vs this one); "
                          f"resume it with its settings, or {hint}")


def claim_run_dir(run_dir: str | os.PathLike, config: Mapping[str, Any] | None = None,
                  resume: str | os.PathLike | None = None, resumable: bool = True) -> RunDirLock:
    """Lock ``run_dir`` for this process, check it holds no other run's outputs, record this run in
    ``run.json``; return the lock (call ``release()`` when the run ends; a kill leaves a stale lock).
    ``resumable=False``: a directory holding outputs is refused even to a resume (see :func:`check_owner`)."""
    run_dir = Path(run_dir)
    lock = acquire_lock(run_dir)
    try:
        identity = run_identity(config) if config is not None else None
        check_owner(run_dir, identity, resume, resumable)
        if lock.owned:  # temporary files of atomic writes a killed run left (its process is gone: we hold the lock)
            for tmp in [*run_dir.glob(".*.tmp"), *run_dir.glob("checkpoints/.*.tmp")]:
                log.info("removing %s, left by a killed run", tmp)
                with contextlib.suppress(OSError):
                    tmp.unlink()
        owner = _read_json(run_dir / OWNER_FILE)
        if identity is not None and (owner is None or owner.get("identity") != identity):
            atomic_write_json(run_dir / OWNER_FILE, {"identity": identity, "created": time.time(),
                                                     "host": socket.gethostname(), "pid": os.getpid()})
    except BaseException:
        lock.release()
        raise
    return lock


try:  # the hydra callback (hydra is a dependency; kept optional for library users without it)
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object


class RunDirCallback(_HydraCallback):
    """Claims the hydra run directory in ``on_run_start``, before hydra writes ``.hydra/`` or the log.

    Under torchrun only rank 0 claims it (the ranks share an explicit ``hydra.run.dir``). A refusal is one
    line on stderr and exit status 2, like the recipes' other bad inputs. ``resume_key=None`` (the recipes
    that cannot resume: evaluate, compare ...): a directory holding another run's outputs is always refused,
    so that e.g. ``evaluate.py hydra.run.dir=<a training run>`` cannot overwrite that run's
    ``.hydra/config.yaml`` and ``results.json``.
    """

    def __init__(self, resume_key: str | None = "resume"):
        self.resume_key = resume_key
        self.lock: RunDirLock | None = None

    def on_run_start(self, config, **kwargs) -> None:
        from omegaconf import OmegaConf

        if os.environ.get("RANK", "0") != "0":
            return
        try:
            run_dir = Path(str(OmegaConf.select(config, "hydra.run.dir"))).absolute()
            task = OmegaConf.to_container(OmegaConf.masked_copy(config, [k for k in config if k != "hydra"]), resolve=True)
        except Exception as err:  # noqa: BLE001 - leave bad configs to the recipe's own checks
            log.debug("run dir not claimed before the run: %s", err)
            return
        resume = task.get(self.resume_key) if self.resume_key else None
        if resume not in (None, ""):
            resume = Path(str(resume)).expanduser().absolute()
            if resume.is_dir():
                resume = resume / "checkpoints" / "last.pt"
        else:
            resume = None
        try:
            self.lock = claim_run_dir(run_dir, task, resume=resume, resumable=self.resume_key is not None)
        except RunDirError as err:
            # a hydra callback runs before the recipe's one-line error wrapper: the same line, the same exit code
            sys.stderr.write(f"error: {err}\n")
            sys.exit(2)
        atexit.register(self.lock.release)  # also when the job exits early (status 2 on bad input)

    def on_run_end(self, config, **kwargs) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None
