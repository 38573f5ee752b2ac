"""Read an offline W&B run as the tests need it: its records (the ``.wandb`` file) and its media files.

The ``.wandb`` file is a log of ``wandb_internal_pb2.Record`` protobufs in LevelDB's log format: a
7-byte header (``:W&B``, magic, version), then 32 KiB blocks of chunks, each with a 7-byte header
(CRC32C, length, type: 1 full, 2 first, 3 middle, 4 last); a block's tail shorter than a header is
padding.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

BLOCK = 32 * 1024
HEADER = 7


def read_records(path: str | Path) -> list:
    """Every record of a ``.wandb`` file, in order."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = Path(path).read_bytes()
    if data[:4] != b":W&B":
        raise ValueError(f"{path}: not a W&B run file (header {data[:7]!r})")
    pos, raw, pending = HEADER, [], b""
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # padding at the end of a block
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + HEADER])
        if length == 0 and kind == 0:  # zero padding
            pos += left
            continue
        chunk = data[pos + HEADER:pos + HEADER + length]
        pos += HEADER + length
        if kind == 1:
            raw.append(chunk)
        elif kind == 2:
            pending = chunk
        elif kind == 3:
            pending += chunk
        elif kind == 4:
            raw.append(pending + chunk)
            pending = b""
        else:
            raise ValueError(f"{path}: unknown chunk type {kind} at byte {pos}")
    records = []
    for blob in raw:
        record = pb.Record()
        record.ParseFromString(blob)
        records.append(record)
    return records


@dataclass
class OfflineRun:
    """What one ``offline-run-*`` folder holds: its group, history keys (with the ``_type`` of media
    values), logged and used artifacts, summary keys, and media files."""

    folder: Path
    group: str = ""
    rows: list = field(default_factory=list)  # history rows: {key: value decoded from JSON}
    logged_artifacts: list = field(default_factory=list)  # (name, type, digest)
    used_artifacts: list = field(default_factory=list)  # (name, type, digest): use_artifact of a draft
    summary: dict = field(default_factory=dict)

    def logged(self, key: str) -> list[tuple]:
        """``(step, value)`` of every history row holding ``key``, with the step TorchRL's WandbLogger logs
        next to it (``<prefix>/step`` for ``<prefix>/<name>``, else ``step``)."""
        prefix, sep, _ = key.rpartition("/")
        step_key = f"{prefix}{sep}step" if sep else "step"
        return [(row.get(step_key), row[key]) for row in self.rows if key in row]

    def media(self, kind: str) -> list[Path]:
        """Files under ``files/media/<kind>`` (``table``, ``images``)."""
        return sorted((self.folder / "files" / "media" / kind).rglob("*.*"))


def _key(item) -> str:
    return "/".join(item.nested_key) if len(item.nested_key) else item.key


def _nest(items: dict) -> dict:
    """A media value is logged as ``<key>/_type``, ``<key>/path`` ...: gather those under ``<key>``."""
    out: dict = {}
    for key, value in items.items():
        head, sep, tail = key.rpartition("/")
        if sep and tail in ("_type", "path", "sha256", "size", "ncols", "nrows", "format", "width", "height"):
            out.setdefault(head, {})[tail] = value
    return {**{k: v for k, v in items.items() if k.rpartition("/")[0] not in out}, **out}


def _finished_records(path: Path, wait_s: float) -> list:
    """The records once the run's ``exit`` record is there: ``run.finish()`` returns before W&B's service
    has written the whole file (measured: an empty file right after it, complete a second later)."""
    deadline = time.monotonic() + wait_s
    while True:
        records = read_records(path)
        if any(r.WhichOneof("record_type") == "exit" for r in records) or time.monotonic() > deadline:
            return records
        time.sleep(0.2)


def open_offline_run(folder: str | Path, wait_s: float = 30.0) -> OfflineRun:
    """Parse the ``.wandb`` file of an ``offline-run-*`` folder (waiting up to ``wait_s`` for it to be complete)."""
    folder = Path(folder)
    files = list(folder.glob("*.wandb"))
    if len(files) != 1:
        raise ValueError(f"{folder}: expected one .wandb file, found {files}")
    run = OfflineRun(folder)
    for record in _finished_records(files[0], wait_s):
        kind = record.WhichOneof("record_type")
        if kind == "run":  # the first run record states the group; later ones (updates) may leave it empty
            run.group = run.group or record.run.run_group
        elif kind == "history":
            run.rows.append(_nest({_key(i): json.loads(i.value_json) for i in record.history.item}))
        elif kind == "artifact":
            entry = (record.artifact.name, record.artifact.type, record.artifact.digest)
            (run.used_artifacts if record.artifact.use_after_commit else run.logged_artifacts).append(entry)
        elif kind == "summary":
            for item in record.summary.update:
                run.summary[_key(item)] = json.loads(item.value_json)
    return run


def offline_runs(run_dir: str | Path) -> list[OfflineRun]:
    """Every offline W&B run written under ``<run_dir>/wandb``."""
    return [open_offline_run(f) for f in sorted(Path(run_dir, "wandb").glob("offline-run-*"))]
