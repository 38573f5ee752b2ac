"""ddn_rl.utils.io: atomic writes (permissions, fsync order, cleanup, threads), whole-line appends, and
processes killed (SIGKILL) while writing a results file or appending to a JSON Lines file."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from ddn_rl.utils import io
from ddn_rl.utils.io import append_lines, atomic_path, atomic_save, atomic_write_json, atomic_write_text

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_new_file_gets_the_umask_permissions_and_a_replaced_one_keeps_its_own(tmp_path, umask_022):
    new = atomic_write_json(tmp_path / "results.json", {"a": 1})
    assert mode(new) == 0o644  # as open(path, "w") gives it (mkstemp's 0600 made shared caches unreadable)
    (tmp_path / "kept.txt").write_text("old")
    os.chmod(tmp_path / "kept.txt", 0o640)
    atomic_write_text(tmp_path / "kept.txt", "new")
    assert mode(tmp_path / "kept.txt") == 0o640 and (tmp_path / "kept.txt").read_text() == "new"
    atomic_save(tmp_path / "w.pt", lambda p: p.write_bytes(b"x"))
    assert mode(tmp_path / "w.pt") == 0o644


def test_the_file_is_synced_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(io.os, "fsync", lambda fd: (events.append(("fsync", os.fstat(fd).st_ino)), real_fsync(fd))[1])
    monkeypatch.setattr(io.os, "replace", lambda a, b: (events.append(("replace", os.stat(a).st_ino)), real_replace(a, b))[1])
    path = atomic_write_text(tmp_path / "r.json", "{}")
    file_ino, dir_ino = path.stat().st_ino, tmp_path.stat().st_ino
    assert events == [("fsync", file_ino), ("replace", file_ino), ("fsync", dir_ino)]
    events.clear()
    with atomic_path(tmp_path / "fast.txt", durable=False) as tmp:
        tmp.write_text("x")
    assert [e[0] for e in events] == ["replace"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    atomic_write_text(tmp_path / "r.json", "old")
    with pytest.raises(RuntimeError, match="half"):
        with atomic_path(tmp_path / "r.json") as tmp:
            tmp.write_text("ha")
            raise RuntimeError("half written")
    assert (tmp_path / "r.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_threads_writing_one_file_never_share_a_temporary(tmp_path):
    target, errors = tmp_path / "shared.json", []

    def write(i):
        try:
            for j in range(20):
                atomic_write_json(target, {"writer": i, "n": j, "pad": "x" * 5000})
        except Exception as err:  # noqa: BLE001
            errors.append(err)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert set(json.loads(target.read_text())) == {"writer", "n", "pad"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.json"]


def test_appends_cut_a_torn_last_line_and_keep_every_complete_one(tmp_path, caplog):
    path = tmp_path / "rows.jsonl"
    append_lines(path, [json.dumps({"run": 1})])
    with open(path, "ab") as fh:  # what a writer killed in the middle of its line leaves
        fh.write(b'{"run": 2, "sr"')
    append_lines(path, [json.dumps({"run": 3}), json.dumps({"run": 4})])
    assert [json.loads(line)["run"] for line in path.read_text().splitlines()] == [1, 3, 4]
    assert "dropped a torn last line (15 bytes" in caplog.text
    with pytest.raises(ValueError, match="holds a newline"):
        append_lines(path, ["a\nb"])
    (tmp_path / "torn_only.jsonl").write_bytes(b"x" * 70000)  # no newline at all: the whole file is the torn line
    append_lines(tmp_path / "torn_only.jsonl", ["ok"])
    assert (tmp_path / "torn_only.jsonl").read_text() == "ok\n"


KILLED_WRITER = textwrap.dedent("""
    import json, sys
    from ddn_rl.utils.io import append_lines, atomic_write_json
    kind, path = sys.argv[1], sys.argv[2]
    big = "x" * (4 << 20)  # a few MB per write: long enough for a kill to land inside one
    for n in range(1, 10**6):
        if kind == "results":
            atomic_write_json(path, {"n": n, "pad": big})
        else:
            append_lines(path, [json.dumps({"n": n, "pad": big})])
        print(n, flush=True)
""")


def _kill_while_writing(kind: str, path: Path, seed: int) -> int:
    """Start a process that writes ``path`` in a loop, SIGKILL it during its 2nd to 4th write; the writes it finished."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, kind, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "1"  # one complete write
        time.sleep(0.003 * (1 + seed % 7))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        done = [int(line) for line in proc.stdout.read().split()]
    finally:
        proc.kill()
        proc.stdout.close()
    return 1 + len(done)


@pytest.mark.slow  # subprocesses killed with SIGKILL
def test_a_results_file_killed_mid_write_holds_a_complete_version(tmp_path):
    for trial in range(4):
        path = tmp_path / f"t{trial}" / "results.json"
        finished = _kill_while_writing("results", path, trial)
        result = json.loads(path.read_text())  # never torn: the old or the new complete version
        assert finished <= result["n"] <= finished + 1 and len(result["pad"]) == 4 << 20
        assert all(p.name == "results.json" or (p.name.startswith(".results.json.") and p.name.endswith(".tmp"))
                   for p in path.parent.iterdir())
        atomic_write_json(path, {"n": 0})  # the rerun writes next to the killed one's temporary file
        assert json.loads(path.read_text()) == {"n": 0}


@pytest.mark.slow  # subprocesses killed with SIGKILL
def test_appending_after_a_killed_appender_keeps_every_complete_line(tmp_path):
    torn = 0
    for trial in range(4):
        path = tmp_path / f"rows{trial}.jsonl"
        finished = _kill_while_writing("append", path, trial)
        torn += not path.read_bytes().endswith(b"\n")
        append_lines(path, [json.dumps({"n": "rerun"})])
        rows = [json.loads(line)["n"] for line in path.read_text().splitlines()]  # every line parses
        assert rows[-1] == "rerun" and rows[:-1] == list(range(1, len(rows))) and finished <= len(rows) - 1 <= finished + 1
    print(f"{torn} of 4 kills left a torn line")


def test_a_cache_build_syncs_every_file_before_complete_and_the_rename_after(tmp_path, monkeypatch):
    from ddn_rl.data import cache

    events = []
    real_sync, real_write = cache.fsync_path, cache.atomic_write_json
    monkeypatch.setattr(cache, "fsync_path", lambda p: (events.append(("sync", Path(p).name)), real_sync(p))[1])
    monkeypatch.setattr(cache, "atomic_write_json", lambda p, *a, **k: (events.append(("write", Path(p).name)), real_write(p, *a, **k))[1])

    def build(tmp: Path) -> dict:
        (tmp / "train").mkdir()
        (tmp / "train" / "observation.memmap").write_bytes(b"\0" * 4096)
        (tmp / "train.windows.npy").write_bytes(b"npy")
        return {}

    final = cache.build_atomically(tmp_path / "crosstask" / "standin-T3-abc", build)
    complete = events.index(("write", cache.COMPLETE_MARKER))
    synced = {name for kind, name in events[:complete] if kind == "sync"}
    assert {"observation.memmap", "train.windows.npy", "train", cache.META_FILE, cache.MANIFEST_FILE} <= synced
    assert events[-1] == ("sync", "crosstask")  # the folder that holds the renamed entry
    assert cache.is_complete(final) and not list(final.parent.glob(".*.tmp-*"))
