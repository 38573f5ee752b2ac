"""A full disk during curation: refused up front, or one line naming the path, and nothing half-written."""

from __future__ import annotations

import collections
import errno
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ddn_rl.data.curation import CurationConfig, storage_bytes
from ddn_rl.data.dataset import CrossTaskPlanning
from ddn_rl.data.toy import write_toy_release
from ddn_rl.utils.io import DiskSpaceError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    release = write_toy_release(tmp_path_factory.mktemp("release"), num_tasks=2, videos_per_task=6, seed=0)
    return CurationConfig(annotations_root=str(release), split="random", vocabulary=133, val_fraction=0.2)


def leftovers(cache: Path) -> list[str]:
    folder = cache / "crosstask"
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def test_too_little_free_space_is_refused_before_writing(config, tmp_path, monkeypatch):
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr("shutil.disk_usage", lambda path: usage(1 << 30, (1 << 30) - 4096, 4096))
    with pytest.raises(DiskSpaceError, match=r"crosstask: not enough free disk space to curate T=3: needs [\d.]+ MiB "
                                             r"\(train [\d.]+.*\), 0.0 MiB free") as err:
        CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache")
    assert "\n" not in str(err.value) and err.value.errno == errno.ENOSPC
    assert leftovers(tmp_path / "cache") == []


def test_the_estimate_covers_what_curation_writes(config, tmp_path):
    ds = CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache")
    written = sum(f.stat().st_size for f in ds.cache_path.rglob("*.memmap"))
    rows = sum(ds.report["splits"][s]["total"]["steps"] for s in ds.report["splits"])
    assert written <= storage_bytes(rows, config.window(), False) <= written * 1.01 + 8 * rows


@pytest.mark.parametrize("where", ["reserve", "report"])
def test_no_space_while_writing_is_one_line_naming_the_path(config, tmp_path, monkeypatch, where):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if where == "reserve":  # the memory-mapped files' blocks are allocated up front: ENOSPC, not SIGBUS later
        monkeypatch.setattr(os, "posix_fallocate", full)
    else:
        import ddn_rl.data.dataset as dataset

        monkeypatch.setattr(dataset, "atomic_write_json", full)
    with pytest.raises(DiskSpaceError, match=r"crosstask: no space left while curating .*nothing was kept") as err:
        CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache")
    assert "\n" not in str(err.value)
    assert leftovers(tmp_path / "cache") == []  # the temporary build folder is gone


def _limit_file_size():  # a real write failure without root: files beyond 1 MiB fail with EFBIG
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))


@pytest.mark.slow  # recipe subprocess run
def test_the_curate_recipe_reports_a_failed_write_in_one_line(tmp_path):
    cache = tmp_path / "cache"
    cmd = [sys.executable, str(ROOT / "recipes" / "curate.py"), "data.max_videos=40", "progress=false",
           f"data.cache_root={cache}", f"hydra.run.dir={tmp_path / 'run'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT, preexec_fn=_limit_file_size)
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "no space left while curating" in lines[0] and str(cache) in lines[0], proc.stderr[-3000:]
    assert leftovers(cache) == []


def test_a_checkpoint_that_does_not_fit_keeps_the_previous_file(tmp_path, monkeypatch):
    import torch

    from ddn_rl.systems import build_system
    from ddn_rl.training.checkpoint import load_checkpoint, save_checkpoint

    system = build_system("ddn", 6, 4, 2, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    path = save_checkpoint(tmp_path / "last.pt", system, epoch=3)

    def full(*args, **kwargs):  # what torch's writer raises on a full disk
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598")

    monkeypatch.setattr(torch, "save", full)
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr("shutil.disk_usage", lambda p: usage(1 << 30, 1 << 30, 0))
    with pytest.raises(DiskSpaceError, match=r"last.pt: no space left to write it .*the previous file is kept") as err:
        save_checkpoint(path, system, epoch=4)
    assert "\n" not in str(err.value)
    monkeypatch.undo()
    assert load_checkpoint(path)["epoch"] == 3 and [p.name for p in tmp_path.iterdir()] == ["last.pt"]
