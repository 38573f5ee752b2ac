"""Training checkpoints: atomic, self-describing, and loadable with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only (nothing that unpickles to
code): the system's name, its resolved config, ``obs_dim`` / ``num_actions`` / ``horizon``, the digest
of the data it was trained on, the format version, the weights, and for resuming the optimiser,
scheduler and RNG states, the epoch, the history and the model-selection state. Since format 2 it also
holds ``checksums``: a SHA-256 of the weights and one of everything else (epoch, optimiser, history ...).

- :func:`save_checkpoint` writes it atomically (temp file + rename: a kill leaves the old file).
- :func:`load_checkpoint` reads it and refuses, with a :class:`CheckpointError` naming the file, a
  truncated, foreign or malformed file, one from a newer format, and one whose weights or state do not
  match their recorded checksums (flipped bytes).
- :func:`check_best` checks that a run's ``best.pt`` holds the epoch the run recorded as its best.
- :func:`load_system` rebuilds the registered system and loads its weights.
- :func:`check_compatible` refuses to resume a checkpoint from another model, config or dataset.

Examples:
    >>> import tempfile, os
    >>> from ddn_rl.systems import build_system
    >>> system = build_system("ddn", obs_dim=6, num_actions=4, horizon=2,
    ...                       config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    >>> path = save_checkpoint(os.path.join(tempfile.mkdtemp(), "last.pt"), system, data_digest="abc")
    >>> rebuilt = load_system(path)
    >>> rebuilt.system_name, rebuilt.horizon, all(torch.equal(a, b) for a, b in
    ...     zip(system.state_dict().values(), rebuilt.state_dict().values()))
    ('ddn', 2, True)
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import shutil
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch

from ddn_rl.utils.io import DiskSpaceError, atomic_save

log = logging.getLogger(__name__)

#: bump when the layout changes; older readers refuse newer files (2: ``checksums`` of weights and state)
FORMAT_VERSION = 2
KIND = "ddn_rl.training.checkpoint"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: truncated, foreign, newer, or from another run."""


def system_identity(system) -> dict[str, Any]:
    """What identifies a system's architecture: name, resolved config, data shapes, horizon."""
    return {
        "name": str(system.system_name),
        "config": json.loads(json.dumps(system.config)),
        "obs_dim": int(system.obs_dim),
        "num_actions": int(system.num_actions),
        "horizon": int(system.horizon),
    }


def dataset_digest(dataset) -> str | None:
    """A short digest of the dataset's curation config (None when the dataset offers nothing to hash).

    Uses the dataset's own ``config_digest`` / ``digest`` when it has one, else the name of its
    curated cache folder (``<features>-T<horizon>-<hash of every curation input>``, the same wherever
    the cache root is), else a hash of its ``report``.
    """
    for attr in ("config_digest", "digest"):
        value = getattr(dataset, attr, None)
        if callable(value):
            value = value()
        if isinstance(value, str) and value:
            return value
    cache_path = getattr(dataset, "cache_path", None)
    if cache_path is not None:
        return Path(cache_path).name
    report = getattr(dataset, "report", None)
    if report is None:
        return None
    text = json.dumps(report, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _feed(h, obj) -> None:
    """Feed a canonical encoding of ``obj`` (what a checkpoint may hold) to the hash ``h``."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"t{t.dtype}{tuple(t.shape)}|".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())
    elif isinstance(obj, dict):
        h.update(f"d{len(obj)}|".encode())
        for key in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, key)
            _feed(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(f"l{len(obj)}|".encode())
        for item in obj:
            _feed(h, item)
    elif obj is None or isinstance(obj, bool):
        h.update(f"c{obj}|".encode())
    elif isinstance(obj, int):
        h.update(f"i{obj}|".encode())
    elif isinstance(obj, float):
        h.update(f"f{obj.hex()}|".encode())
    elif isinstance(obj, str):
        data = obj.encode("utf-8", "surrogatepass")
        h.update(f"s{len(data)}|".encode() + data)
    elif isinstance(obj, bytes):
        h.update(f"b{len(obj)}|".encode() + obj)
    else:  # anything else torch's weights-only loader lets through (e.g. torch.dtype, torch.Size)
        h.update(f"o{type(obj).__name__}:{obj!r}|".encode())


def training_config_digest(payload: Mapping[str, Any]) -> str:
    """A short digest of how a checkpoint's weights were trained: the system (name, resolved config, data
    shapes, horizon), the resolved ``optim`` config and the seed. Two checkpoints of one run share it.

    Examples:
        >>> a = {"system": {"name": "ddn"}, "train_config": {"lr": 1e-3}, "extra": {"seed": 0}}
        >>> training_config_digest(a) == training_config_digest({**a, "epoch": 7}), len(training_config_digest(a))
        (True, 16)
        >>> training_config_digest(a) == training_config_digest({**a, "extra": {"seed": 1}})
        False
    """
    identity = {"system": payload.get("system"), "train_config": payload.get("train_config"),
                "seed": (payload.get("extra") or {}).get("seed")}
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:16]


def payload_checksums(payload: Mapping[str, Any]) -> dict[str, str]:
    """SHA-256 of the weights (``payload['model']``) and of everything else but ``checksums``."""
    weights = hashlib.sha256()
    _feed(weights, payload.get("model"))
    state = hashlib.sha256()
    _feed(state, {k: v for k, v in payload.items() if k not in ("model", "checksums")})
    return {"weights": weights.hexdigest(), "state": state.hexdigest()}


def save_checkpoint(
    path: str | os.PathLike,
    system,
    *,
    data_digest: str | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    rng: Any = None,
    epoch: int = -1,
    train_config: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint of ``system`` (and the training state given) atomically; return its path."""
    payload = {
        "kind": KIND,
        "format_version": FORMAT_VERSION,
        "system": system_identity(system),
        "data_digest": data_digest,
        "model": {k: v.detach().cpu() for k, v in system.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": rng,
        "epoch": int(epoch),
        "train_config": json.loads(json.dumps(dict(train_config or {}))),
        "extra": dict(extra or {}),
    }
    payload["checksums"] = payload_checksums(payload)

    def write(tmp: Path) -> None:
        try:
            torch.save(payload, tmp)
        except (RuntimeError, OSError) as err:  # torch's writer hides ENOSPC ("unexpected pos ...")
            need = sum(t.numel() * t.element_size() for t in _tensors(payload)) + (1 << 20)
            free = shutil.disk_usage(tmp.parent).free + (tmp.stat().st_size if tmp.exists() else 0)  # tmp: removed next
            if free < need:
                raise DiskSpaceError(f"checkpoint {path}: no space left to write it (about {need / 2**20:.1f} MiB, "
                                     f"{free / 2**20:.1f} MiB free); the previous file is kept") from None
            raise OSError(f"checkpoint {path}: cannot be written: {_one_line(err)}") from None

    return atomic_save(path, write)


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for value in obj.values():
            yield from _tensors(value)
    elif isinstance(obj, (list, tuple)):
        for value in obj:
            yield from _tensors(value)


def _check_layout(path: Path, payload: Mapping[str, Any]) -> None:
    """The fields every reader uses must have the types :func:`save_checkpoint` writes."""
    def bad(what):
        raise CheckpointError(f"checkpoint {path}: malformed, {what}")

    ident = payload["system"]
    if not isinstance(ident, dict):
        bad(f"'system' is a {type(ident).__name__}, not a dict")
    for key, kind in (("name", str), ("config", dict), ("obs_dim", int), ("num_actions", int), ("horizon", int)):
        if not isinstance(ident.get(key), kind) or isinstance(ident.get(key), bool):
            bad(f"system.{key} is {ident.get(key)!r}")
    model = payload["model"]
    if not isinstance(model, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()):
        bad("'model' is not a dict of named tensors")
    if not isinstance(payload["epoch"], int) or isinstance(payload["epoch"], bool) or payload["epoch"] < -1:
        bad(f"epoch is {payload['epoch']!r}")
    for key, kind in (("extra", dict), ("train_config", dict), ("rng", dict)):
        if payload.get(key) is not None and not isinstance(payload[key], kind):
            bad(f"'{key}' is a {type(payload[key]).__name__}, not a {kind.__name__}")


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` and check that it is a complete, known-format one
    whose weights and state match their recorded checksums (format 2; format 1 files have none)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint {path}: cannot be read (truncated, corrupted, or not a ddn_rl checkpoint): {_one_line(err)}"
        ) from None
    except Exception as err:  # noqa: BLE001 - e.g. a text file: the legacy unpickler's KeyError on its first byte
        raise CheckpointError(
            f"checkpoint {path}: cannot be read (not a torch checkpoint: {type(err).__name__} {_one_line(err)})"
        ) from None
    if not isinstance(payload, dict) or payload.get("kind") != KIND:
        raise CheckpointError(f"checkpoint {path}: not a ddn_rl training checkpoint")
    version = payload.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {version!r} is newer than this ddn_rl reads ({FORMAT_VERSION}); "
            "upgrade ddn_rl to load it"
        )
    missing = [k for k in ("system", "model", "epoch") if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path}: incomplete, missing {missing}")
    _check_layout(path, payload)
    recorded = payload.get("checksums")
    if version < 2 and recorded is None:
        log.warning("checkpoint %s: format %d has no checksums; its weights are not verified", path, version)
    if version >= 2 or recorded is not None:
        if not (isinstance(recorded, dict) and isinstance(recorded.get("weights"), str) and isinstance(recorded.get("state"), str)):
            raise CheckpointError(f"checkpoint {path}: format {version} but no checksums of its weights and state")
        actual = payload_checksums(payload)
        for part, what in (("weights", "its weights"), ("state", "its training state (epoch, optimiser, history)")):
            if actual[part] != recorded[part]:
                raise CheckpointError(f"checkpoint {path}: checksum mismatch in {what} (the file is damaged); refusing it")
    return payload


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:300]


def held_epoch(payload: Mapping[str, Any]) -> int:
    """The 1-based epoch whose weights a checkpoint holds (``history[i]['epoch']``, ``best['epoch']``)."""
    return int(payload["epoch"]) + 1


def recorded_best(payload: Mapping[str, Any]) -> int | None:
    """The best epoch (1-based) a checkpoint's model-selection record names, or None."""
    best = (payload.get("extra") or {}).get("best")
    if isinstance(best, dict) and isinstance(best.get("epoch"), int) and not isinstance(best.get("epoch"), bool):
        return int(best["epoch"])
    return None


def check_best(best_path: str | os.PathLike, best_payload: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Load ``best_path`` (verified) and check it holds the best epoch its run recorded; return its payload.

    The record is the model-selection state of the run's ``last.pt`` next to it (verified too), when
    there is one. A ``best.pt`` that holds another epoch (e.g. the run was killed while copying the new
    best over it) is refused with a :class:`CheckpointError` saying which file holds the recorded
    epoch; ``resume=<run>`` repairs such a run.
    """
    best_path = Path(best_path)
    payload = dict(best_payload) if best_payload is not None else load_checkpoint(best_path)
    last_path = best_path.parent / "last.pt"
    if not last_path.is_file() or last_path.resolve() == best_path.resolve():
        return payload
    last = load_checkpoint(last_path)
    held, want = held_epoch(payload), recorded_best(last)
    if want is not None and want != held:
        where = f"; {last_path} holds epoch {want}" if held_epoch(last) == want else ""
        raise CheckpointError(f"checkpoint {best_path}: holds epoch {held} but {last_path} records best epoch {want}"
                              f"{where} (run killed while copying its best?); resume the run to repair it")
    return payload


def load_system(path: str | os.PathLike, map_location: str | torch.device = "cpu", payload: Mapping[str, Any] | None = None):
    """Rebuild the registered system a checkpoint was written from, with its weights (``payload``: the
    checkpoint already read by :func:`load_checkpoint`, not read again)."""
    from ddn_rl.systems.base import build_system

    if payload is None:
        payload = load_checkpoint(path, map_location=map_location)
    ident = payload["system"]
    try:
        system = build_system(ident["name"], ident["obs_dim"], ident["num_actions"], ident["horizon"], config=ident["config"])
    except (KeyError, ValueError, TypeError) as err:
        raise CheckpointError(f"checkpoint {path}: cannot rebuild its system: {_one_line(err)}") from None
    try:
        system.load_state_dict(payload["model"])
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path}: weights do not fit system {ident['name']!r}: {_one_line(err)}") from None
    return system.to(map_location)


def check_compatible(
    payload: Mapping[str, Any],
    system,
    data_digest: str | None,
    train_config: Mapping[str, Any] | None = None,
    *,
    path: str | os.PathLike = "<checkpoint>",
    ignore_train_keys: tuple[str, ...] = ("epochs",),
) -> None:
    """Raise :class:`CheckpointError` listing every difference between a checkpoint and this run."""
    diffs: list[str] = []
    saved, current = payload["system"], system_identity(system)
    for key in ("name", "obs_dim", "num_actions", "horizon"):
        if saved.get(key) != current[key]:
            diffs.append(f"{key}: checkpoint {saved.get(key)!r} vs this run {current[key]!r}")
    if saved.get("config") != current["config"]:
        sc, cc = saved.get("config") or {}, current["config"]
        keys = sorted(k for k in set(sc) | set(cc) if sc.get(k) != cc.get(k))
        diffs.append("model config differs in " + ", ".join(f"model.{k} ({sc.get(k)!r} vs {cc.get(k)!r})" for k in keys))
    if payload.get("data_digest") != data_digest:
        diffs.append(f"data digest: checkpoint {payload.get('data_digest')!r} vs this run {data_digest!r} (another dataset/curation)")
    if train_config is not None and payload.get("train_config") is not None:
        st, ct = payload["train_config"], json.loads(json.dumps(dict(train_config)))
        keys = sorted(k for k in set(st) | set(ct) if k not in ignore_train_keys and st.get(k) != ct.get(k))
        if keys:
            diffs.append("optim config differs in " + ", ".join(f"optim.{k} ({st.get(k)!r} vs {ct.get(k)!r})" for k in keys))
    if diffs:
        raise CheckpointError(f"checkpoint {path} is from another run; refusing to resume:\n  - " + "\n  - ".join(diffs))
