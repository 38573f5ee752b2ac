"""A run's checkpoints and how a resume restores them: ``last.pt`` after every epoch, ``best.pt`` a
copy of the selected epoch's, and everything a killed run needs to continue as if uninterrupted.

- :class:`RunState`: what the loop carries from epoch to epoch (history, the selected validation,
  validations since it, the last validation) and a checkpoint restores;
- :class:`RunCheckpoints`: where ``last.pt`` / ``best.pt`` live and the digest of the training data;
- :func:`rank_state` / :func:`restore_rank_state`: one rank's RNG states and its sampler's state
  (e.g. the epoch permutation of :class:`~ddn_rl.data.samplers.WindowSampler`);
- :func:`resume_from`: weights, optimiser, scheduler, each rank's RNG and sampler state and the
  selection state from a checkpoint, after :func:`~ddn_rl.training.checkpoint.check_compatible`;
- :func:`restore_best`: ``best.pt`` made to hold the best epoch the resumed checkpoint records (a run
  killed between writing ``last.pt`` and copying it to ``best.pt`` left the previous best there);
- :func:`resume_checkpoint`: which file of a run's ``checkpoints/`` a resume of the run starts from:
  ``last.pt``, or ``best.pt`` when ``last.pt`` is missing or damaged.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> src = Path(tempfile.mkdtemp()) / "last.pt"
    >>> _ = src.write_bytes(b"weights")
    >>> atomic_copy(src, src.with_name("best.pt"))
    >>> src.with_name("best.pt").read_bytes()
    b'weights'
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ddn_rl.training import distributed as ddist
from ddn_rl.training.checkpoint import CheckpointError, check_compatible, dataset_digest, held_epoch, load_checkpoint
from ddn_rl.training.seeding import capture_rng_state, restore_rng_state
from ddn_rl.utils.io import atomic_save

__all__ = ["RunCheckpoints", "RunState", "atomic_copy", "rank_state", "restore_best", "restore_rank_state", "resume_checkpoint",
           "resume_from"]

log = logging.getLogger(__name__)


@dataclass
class RunState:
    """What an epoch loop carries from epoch to epoch, and what a checkpoint restores of it."""

    history: list = field(default_factory=list)
    best: dict | None = None  # the selected validation: epoch, score, metrics, path
    stale: int = 0  # validations since the best one
    last_val: dict = field(default_factory=dict)
    start_epoch: int = 0
    resumed_batch: int | None = None  # the global batch size of the resumed run
    last_plans: dict = field(default_factory=dict)  # the last validation's plans (dashboards; not checkpointed)


@dataclass
class RunCheckpoints:
    """Where a run writes ``last.pt`` and ``best.pt``, and the digest of the data it trains on."""

    last: Path
    best: Path
    digest: str

    @classmethod
    def under(cls, run_dir, train_data) -> "RunCheckpoints":
        folder = Path(run_dir) / "checkpoints"
        return cls(folder / "last.pt", folder / "best.pt", dataset_digest(train_data))


def _sampler_of(data):
    """The dataset's TorchRL sampler when it has a state to checkpoint (e.g. an epoch permutation)."""
    sampler = getattr(data, "sampler", None)
    return sampler if hasattr(sampler, "state_dict") and hasattr(sampler, "load_state_dict") else None


def rank_state(generator, data) -> dict:
    """This rank's RNG states (its sampling ``generator`` included) and its dataset sampler's state."""
    state = capture_rng_state(generator)
    sampler = _sampler_of(data)
    state["sampler"] = dict(sampler.state_dict()) if sampler is not None else None
    return state


def restore_rank_state(state: dict, generator, data) -> None:
    """Undo :func:`rank_state`."""
    restore_rng_state(state, generator)
    sampler = _sampler_of(data)
    if sampler is not None and state.get("sampler") is not None:
        sampler.load_state_dict(state["sampler"])


def atomic_copy(src: Path, dst: Path) -> None:
    """Copy ``src`` over ``dst`` atomically (a kill leaves the old ``dst`` or the new one)."""
    atomic_save(dst, lambda tmp: shutil.copyfile(src, tmp))


def resume_checkpoint(folder: str | Path) -> Path:
    """The checkpoint a resume of the run whose checkpoints are in ``folder`` starts from.

    ``last.pt`` when it loads (checksums verified). When it is missing or damaged (it is written
    atomically and synced, so only a damaged disk or a torn copy leaves it so) and ``best.pt`` is a
    complete training checkpoint (it holds the optimiser state), ``best.pt``, with a warning: the run then
    repeats the epochs after the best one, from that epoch's RNG and sampler states. Otherwise
    ``last.pt``, whose load then says what is wrong with it.
    """
    folder = Path(folder)
    last, best = folder / "last.pt", folder / "best.pt"
    try:
        load_checkpoint(last)
        return last
    except (CheckpointError, FileNotFoundError) as err:
        problem = err
    try:
        payload = load_checkpoint(best)
    except (CheckpointError, FileNotFoundError):
        return last
    if payload.get("optimizer") is None:
        return last
    log.warning("%s; resuming from %s (epoch %d) instead: the epochs after it are trained again", problem, best,
                int(payload["epoch"]) + 1)
    return best


def resume_from(resume, system, optimizer, scheduler, generator, train_data, cfg, seed: int, paths: RunCheckpoints) -> RunState:
    """Restore weights, optimiser, scheduler, RNG and sampler states and the selection state from ``resume``."""
    ctx = ddist.current_context()
    payload = load_checkpoint(resume, map_location="cpu")
    check_compatible(payload, system, paths.digest, cfg, path=resume)
    if payload.get("optimizer") is None:
        raise CheckpointError(f"checkpoint {resume}: holds no optimiser state, cannot resume training")
    system.load_state_dict(payload["model"])
    optimizer.load_state_dict(payload["optimizer"])
    if scheduler is not None and payload.get("scheduler") is not None:
        scheduler.load_state_dict(payload["scheduler"])
    extra = payload.get("extra") or {}
    state = RunState(history=list(extra.get("history", [])), best=extra.get("best"), stale=int(extra.get("stale", 0)),
                     last_val=dict(extra.get("last_val", {})), start_epoch=int(payload["epoch"]) + 1,
                     resumed_batch=extra.get("global_batch"))
    ranks = (payload.get("rng") or {}).get("ranks", [])
    if len(ranks) == ctx.world_size:
        restore_rank_state(ranks[ctx.rank], generator, train_data)
    else:
        log.warning("checkpoint %s was written by %d rank(s), this run has %d: sampling streams restart",
                    resume, len(ranks), ctx.world_size)
        if ranks:
            restore_rng_state(ranks[0])
        generator.manual_seed(hash((seed, ctx.rank, payload["epoch"])) % 2**63)
    if ctx.is_main and state.best is not None:
        restore_best(state.best, paths.best, Path(resume), payload)
    if state.best is not None:
        state.best["path"] = str(paths.best)
    log.info("resumed from %s at epoch %d", resume, state.start_epoch)
    return state


def restore_best(best: Mapping[str, Any], best_path: Path, resume: Path, payload: Mapping[str, Any]) -> None:
    """Make ``best_path`` hold the best epoch a resumed checkpoint records, or raise :class:`CheckpointError`.

    A run killed between writing ``last.pt`` (which records the new best) and copying it over
    ``best.pt`` leaves the previous best there; the right weights are then in the resumed file itself
    (or in the recorded ``best.pt`` of another run directory). Every candidate is verified
    (checksums) before it is used or copied.
    """
    want = int(best["epoch"])
    seen: list[str] = []
    candidates = [(best_path, None)]
    if best.get("path"):
        candidates.append((Path(best["path"]), None))
    candidates.append((resume, payload))
    done: set[Path] = set()
    for path, loaded in candidates:
        if not path.is_file() or path.resolve() in done:
            continue
        done.add(path.resolve())
        try:
            held = held_epoch(loaded if loaded is not None else load_checkpoint(path))
        except CheckpointError as err:
            log.warning("%s", err)
            seen.append(f"{path} is damaged")
            continue
        if held != want:
            seen.append(f"{path} holds epoch {held}")
            continue
        if path.resolve() != best_path.resolve():
            if seen:
                log.warning("best checkpoint repaired: %s holds the recorded best epoch %d, copied to %s (%s)",
                            path, want, best_path, "; ".join(seen))
            atomic_copy(path, best_path)
        return
    raise CheckpointError(f"checkpoint {resume}: records best epoch {want}, but no file holds it ({'; '.join(seen) or 'no best.pt'}); "
                          "cannot resume with a best checkpoint that does not match its record")
