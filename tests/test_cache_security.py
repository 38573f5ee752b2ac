"""Cache safety and integrity: no pickle on load, an exact layout, sizes and checksums, read-only loads."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from ddn_rl.data.cache import MANIFEST_FILE, CacheIntegrityError, write_manifest
from ddn_rl.data.curation import ConfigError, CurationConfig
from ddn_rl.data.dataset import CrossTaskPlanning, verify_cache_entry
from ddn_rl.data.toy import write_toy_release

T = 3
SPLITS = ("train", "val", "test")


class Payload:
    """Unpickling this creates ``path`` (what a malicious ``os.system`` call would do, harmlessly)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cachesec")
    root = write_toy_release(tmp / "release", num_tasks=2, videos_per_task=6, min_segments=3, max_segments=8, seed=5)
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, val_fraction=0.2)
    CrossTaskPlanning("train", horizon=T, config=config, root=tmp / "cache")
    return config, tmp / "cache"


@pytest.fixture
def copy(pristine, tmp_path):
    """A copy (mtimes kept, as ``cp -a``) of the pristine cache root: ``(config, root, entry)``."""
    config, src = pristine
    root = tmp_path / "cache"
    shutil.copytree(src, root)
    (entry,) = (root / "crosstask").iterdir()
    return config, root, entry


def _load(config, root, split="train", **kw):
    return CrossTaskPlanning(split, horizon=T, config=config, root=root, batch_size=4, **kw)


def _refused(config, root, *fragments, **kw):
    with pytest.raises(CacheIntegrityError) as info:
        _load(config, root, **kw)
    msg = str(info.value)
    assert "\n" not in msg and "rm -r" in msg, msg
    for fragment in fragments:
        assert fragment in msg, msg
    return msg


def _snapshot(entry: Path) -> dict[str, tuple]:
    return {p.relative_to(entry).as_posix(): (p.stat().st_mtime_ns, p.stat().st_size,
                                             hashlib.blake2b(p.read_bytes()).hexdigest())
            for p in sorted(entry.rglob("*")) if p.is_file()}


# ---- (a) no pickle, ever ------------------------------------------------------------------------------------
def _add_pickled_field(entry: Path, marker: Path) -> None:
    from tensordict import NonTensorData, TensorDict

    td = TensorDict.load_memmap(entry / "train").clone()  # the pristine folder holds no pickle
    td["payload"] = NonTensorData(Payload(marker))
    shutil.rmtree(entry / "train")
    td.memmap(entry / "train")
    assert not marker.exists()


@pytest.mark.parametrize("forge_manifest", [False, True])
def test_a_pickled_non_tensor_field_is_refused_and_never_runs(copy, tmp_path, forge_manifest):
    config, root, entry = copy
    # the crafted entry is live: tensordict's loader runs the payload ...
    proof = tmp_path / "proof"
    shutil.copytree(root, tmp_path / "proof-cache")
    (proof_entry,) = (tmp_path / "proof-cache" / "crosstask").iterdir()
    _add_pickled_field(proof_entry, proof)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from tensordict import TensorDict

        TensorDict.load_memmap(proof_entry / "train")
    assert proof.exists()
    # ... ours refuses it, even with a manifest forged to match, and never unpickles
    marker = tmp_path / "marker"
    _add_pickled_field(entry, marker)
    if forge_manifest:
        write_manifest(entry)
    msg = _refused(config, root, str(entry / "train" / "payload"), "unexpected file")
    assert not marker.exists(), msg
    with pytest.raises(CacheIntegrityError):
        verify_cache_entry(entry)
    assert not marker.exists()


def test_a_pickle_in_the_window_index_is_refused(copy, tmp_path):
    config, root, entry = copy
    marker = tmp_path / "marker"
    np.save(entry / "train.windows.npy", np.array([Payload(marker)], dtype=object), allow_pickle=True)
    write_manifest(entry)
    _refused(config, root, "train.windows.npy")
    assert not marker.exists()


# ---- (b) exactly the layout curation writes -------------------------------------------------------------
def test_b_an_unknown_file_is_refused(copy):
    config, root, entry = copy
    (entry / "notes.txt").write_text("hello")
    _refused(config, root, str(entry / "notes.txt"), "unexpected file")
    write_manifest(entry)  # listing it in the manifest does not make it part of the layout
    _refused(config, root, str(entry / "notes.txt"), "unexpected file")


def test_b_an_unknown_tensor_key_is_refused(copy):
    config, root, entry = copy
    rows = json.loads((entry / "meta.json").read_text())["splits"]["train"]["rows"]
    np.zeros(rows, dtype=np.float32).tofile(entry / "train" / "reward.memmap")
    td_meta = json.loads((entry / "train" / "meta.json").read_text())
    td_meta["reward"] = {"device": "cpu", "shape": [rows], "dtype": "torch.float32", "is_nested": False}
    (entry / "train" / "meta.json").write_text(json.dumps(td_meta))
    write_manifest(entry)
    _refused(config, root, str(entry / "train" / "reward.memmap"), "unexpected file")
    # declared in tensordict's meta.json only (no file)
    (entry / "train" / "reward.memmap").unlink()
    write_manifest(entry)
    _refused(config, root, str(entry / "train" / "meta.json"), "unexpected entry 'reward'")


def test_b_wrong_dtype_or_shape_is_refused(copy, pristine, tmp_path):
    config, root, entry = copy
    meta = json.loads((entry / "meta.json").read_text())
    meta["layout"]["train"]["action.memmap"]["dtype"] = "int32"
    (entry / "meta.json").write_text(json.dumps(meta))
    write_manifest(entry)
    _refused(config, root, str(entry / "meta.json"), "layout of 'train'")
    # the tensor's own description disagrees with the layout
    shutil.rmtree(root)
    shutil.copytree(pristine[1], root)
    td_meta = json.loads((entry / "train" / "meta.json").read_text())
    td_meta["observation"]["shape"][1] = 7
    (entry / "train" / "meta.json").write_text(json.dumps(td_meta))
    write_manifest(entry)
    _refused(config, root, "entry 'observation'")


def test_b_a_symlink_or_a_missing_manifest_is_refused(copy, tmp_path):
    config, root, entry = copy
    target = tmp_path / "elsewhere.memmap"
    shutil.copy2(entry / "train" / "task.memmap", target)
    (entry / "train" / "task.memmap").unlink()
    (entry / "train" / "task.memmap").symlink_to(target)
    _refused(config, root, str(entry / "train" / "task.memmap"), "not a regular file")
    (entry / MANIFEST_FILE).unlink()
    _refused(config, root, str(entry / MANIFEST_FILE), "missing")


# ---- (c) sizes, (d) checksums ----------------------------------------------------------------------------------
def test_c_a_truncated_memmap_is_detected_by_size_and_left_alone(copy):
    config, root, entry = copy
    path = entry / "train" / "observation.memmap"
    full = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(full // 2)
    for verify in ("sizes", "sampled", "full"):
        _refused(config, root, str(path), f"size {full // 2} bytes", f"says {full}", "truncated", verify=verify)
    assert path.stat().st_size == full // 2  # never zero-filled or rewritten


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0xFF]))


def test_d_flipped_bytes_are_detected_by_checksum(copy):
    config, root, entry = copy
    path = entry / "train" / "next" / "observation.memmap"
    st = path.stat()
    _flip(path, st.st_size // 2 + 3)
    # the write changed the mtime: even the default (sampled) load checks the whole file
    _refused(config, root, str(path), "checksum mismatch", "mtime changed")
    # with the mtime put back (bit rot, a careful forger) a full verification still finds it
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    _refused(config, root, str(path), "checksum mismatch", verify="full")
    with pytest.raises(CacheIntegrityError, match="checksum mismatch"):
        verify_cache_entry(entry)
    # 'sizes' skips checksums by design
    assert _load(config, root, verify="sizes").num_windows > 0
    # small files (meta, report, window index) are always checksummed in full
    _flip(entry / "report.json", 10)
    _refused(config, root, str(entry / "report.json"), "checksum mismatch")


def test_d_verify_option_and_environment(copy, monkeypatch):
    config, root, entry = copy
    path = entry / "train" / "episode.memmap"
    st = path.stat()
    _flip(path, 0)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    monkeypatch.setenv("DDN_RL_CACHE_VERIFY", "full")
    _refused(config, root, str(path), "checksum mismatch in bytes 0-")
    monkeypatch.setenv("DDN_RL_CACHE_VERIFY", "everything")
    with pytest.raises(ConfigError, match="DDN_RL_CACHE_VERIFY"):
        _load(config, root)


def test_a_copy_without_preserved_mtimes_is_verified_in_full_and_loads(copy, tmp_path, caplog):
    config, root, entry = copy
    for p in entry.rglob("*.memmap"):
        os.utime(p)  # as `cp -r` would leave them
    with caplog.at_level("WARNING", logger="ddn_rl.data.dataset"):
        ds = _load(config, root)
    assert ds.num_windows > 0 and "their full checksums match" in caplog.text


# ---- (e) intact caches, (f) read-only loads -----------------------------------------------------------------
def test_e_an_intact_cache_gives_the_windows_of_a_fresh_curation(copy, tmp_path):
    config, root, entry = copy
    for split in SPLITS:
        cached = _load(config, root, split)
        fresh = _load(config, tmp_path / f"fresh-{split}", split)
        assert cached.cache_path == entry and fresh.cache_path != entry
        a, b = list(cached.iter_windows(batch_size=7)), list(fresh.iter_windows(batch_size=7))
        assert len(a) == len(b) > 0
        for x, y in zip(a, b):
            assert set(x.keys(True, True)) == set(y.keys(True, True))
            for key in x.keys(True, True):
                assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), (split, key)
    assert verify_cache_entry(entry)["files"] == len(_snapshot(entry)) - 2  # all but COMPLETE and the manifest


def test_f_loading_never_modifies_a_cache_file(copy):
    config, root, entry = copy
    before = _snapshot(entry)
    for split in SPLITS:
        for verify in ("sizes", "sampled", "full"):
            ds = _load(config, root, split, verify=verify)
            ds.sample()
            list(ds.iter_windows(batch_size=16))
    # even a write into the loaded tensors stays in memory (copy-on-write maps)
    storage = ds._storage._storage
    storage["observation"][:] = 7.0
    storage["next", "done"][:] = True
    assert bool((ds.get_windows(torch.tensor([0]))["observation"] == 7.0).all())
    del ds, storage
    verify_cache_entry(entry)
    assert _snapshot(entry) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_f_a_read_only_cache_loads(copy):
    config, root, entry = copy
    paths = sorted(entry.rglob("*"), reverse=True) + [entry]
    try:
        for p in paths:
            p.chmod(0o555 if p.is_dir() else 0o444)
        assert _load(config, root).num_windows > 0
    finally:
        for p in reversed(paths):
            p.chmod(0o755 if p.is_dir() else 0o644)
