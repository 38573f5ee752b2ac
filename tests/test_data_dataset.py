"""``CrossTaskPlanning``: the [B, T] window batches, TorchRL samplers, evaluation passes, the cache."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from ddn_rl.data.cache import COMPLETE_MARKER
from ddn_rl.data.curation import ConfigError, CurationConfig
from ddn_rl.data.dataset import WINDOW_KEYS, CrossTaskPlanning
from ddn_rl.data.samplers import WindowSampler
from ddn_rl.data.toy import write_toy_release

T = 3


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    root = write_toy_release(tmp / "release", num_tasks=3, videos_per_task=8, min_segments=2, max_segments=9, seed=1)
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, val_fraction=0.2)
    return config, tmp / "cache"


@pytest.fixture(scope="module")
def train(setup):
    config, cache = setup
    return CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=5, seed=0)


def _keys(td):
    return set(td.keys(include_nested=True, leaves_only=True))


def test_batches_have_exactly_the_contract_keys_and_semantics(train):
    batch = train.sample()
    B = batch.shape[0]
    assert batch.batch_size == torch.Size([B, T]) and B == 5
    assert _keys(batch) == set(WINDOW_KEYS)
    D, A = train.obs_dim, train.num_actions
    assert (D, A, train.start_token) == (3200, 15, 15)  # 3 toy tasks x 5 steps
    assert batch["observation"].shape == (B, T, D) and batch["observation"].dtype == torch.float32
    for key in ("action", "prev_action", "task", "episode", "window", "step_count"):
        assert batch[key].shape == (B, T) and batch[key].dtype == torch.int64, key
    for key in ("is_init", ("next", "done"), ("next", "terminated"), ("next", "truncated")):
        assert batch[key].shape == (B, T, 1) and batch[key].dtype == torch.bool, key
    assert torch.equal(batch["goal_observation"], batch["next", "observation"][:, -1:].expand(B, T, D))
    # the goal is one [B, 1, D] copy of its own, expanded: no alias of the next observations, and an in-place
    # write to it fails rather than silently changing every step's goal
    goal = batch["goal_observation"]
    assert goal.stride(1) == 0 and goal.untyped_storage().nbytes() == B * D * 4
    with pytest.raises(RuntimeError):
        goal.add_(1.0)
    assert (batch["prev_action"][:, 0] == A).all() and torch.equal(batch["prev_action"][:, 1:], batch["action"][:, :-1])
    assert torch.equal(batch["step_count"], torch.arange(T).expand(B, T))
    assert batch["is_init"][:, 0].all() and not batch["is_init"][:, 1:].any()
    assert batch["next", "done"][:, -1].all() and not batch["next", "done"][:, :-1].any()
    assert (batch["episode"] == batch["episode"][:, :1]).all() and (batch["task"] == batch["task"][:, :1]).all()
    assert (batch["action"] < A).all()
    # a window is addressable by its id
    again = train.get_windows(batch["window"][:, 0])
    assert torch.equal(again["observation"], batch["observation"]) and torch.equal(again["action"], batch["action"])
    assert train.feature_source == "standin" and len(train.action_names) == A and train.horizon == T
    assert train.report["splits"]["train"]["total"]["windows"] == train.num_windows


def test_default_sampler_visits_every_window_once_per_epoch(setup):
    config, cache = setup
    train = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=5, seed=0)
    epochs = [torch.cat([b["window"][:, 0] for b in train]) for _ in range(2)]  # iterating = one epoch
    for seen in epochs:
        assert sorted(seen.tolist()) == list(range(train.num_windows))
    assert not torch.equal(epochs[0], epochs[1])  # reshuffled each epoch


def test_restart_forgets_the_permutation_drawn_from_the_previous_generator(setup):
    """The last batch of an epoch draws the next permutation; restart() makes a reused dataset start afresh."""
    config, cache = setup

    def first_epoch(ds, seed):
        ds.set_rng(torch.Generator().manual_seed(seed))
        return torch.cat([ds.sample()["window"][:, 0] for _ in range(-(-ds.num_windows // 5))])

    fresh = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=5)
    reused = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=5)
    first_epoch(reused, 1)  # an earlier run, ended at an epoch boundary: epoch 2's order already drawn from seed 1
    stale = first_epoch(reused, 2)
    reused.sampler.restart()
    assert torch.equal(first_epoch(reused, 2), first_epoch(fresh, 2)) and not torch.equal(stale, first_epoch(fresh, 2))


def test_a_release_is_parsed_once_for_every_split_and_must_match_the_dataset(setup, monkeypatch):
    import ddn_rl.data.releases as releases
    from ddn_rl.pipeline import make_splits

    config, cache = setup
    release, calls = releases.load_release(config), []
    monkeypatch.setattr(releases, "load_release", lambda c: calls.append(c) or release)
    splits = make_splits({"annotations_root": config.annotations_root, "split": "random", "vocabulary": 133, "val_fraction": 0.2},
                         T, 5, cache_root=cache)
    assert len(calls) == 1 and set(splits) == {"train", "val", "test"}
    assert splits["train"].cache_path == CrossTaskPlanning("train", horizon=T, config=config, root=cache).cache_path
    with pytest.raises(ConfigError, match="release: holds 'crosstask' annotations, but data.dataset is 'coin'"):
        CrossTaskPlanning("train", horizon=T, config=config.replace(dataset="coin", vocabulary=778), root=cache, release=release)


def test_iter_windows_is_exhaustive_ordered_and_shardable(train):
    order = torch.cat([b["window"][:, 0] for b in train.iter_windows(batch_size=4)])
    assert order.tolist() == list(range(train.num_windows))
    assert torch.equal(torch.cat([b["window"][:, 0] for b in train.iter_windows(batch_size=7)]), order)
    shards = [torch.cat([b["window"][:, 0] for b in train.iter_windows(batch_size=3, shard=(r, 3))]) for r in range(3)]
    assert torch.equal(torch.cat(shards), order)  # contiguous blocks, in rank order
    first = next(iter(train.iter_windows(batch_size=2)))
    assert _keys(first) == set(WINDOW_KEYS) and first.batch_size == torch.Size([2, T])


def test_sharded_training_samples_split_each_epoch_between_ranks(setup):
    config, cache = setup
    ranks = [CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=2, shard=(r, 2), seed=7)
             for r in range(2)]
    epochs = [torch.cat([b["window"][:, 0] for b in ds]) for ds in ranks]
    assert not set(epochs[0].tolist()) & set(epochs[1].tolist())
    assert sorted(torch.cat(epochs).tolist()) == list(range(ranks[0].num_windows))


def test_torchrl_samplers(setup):
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement, SliceSampler

    config, cache = setup
    sliced = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=6,
                               sampler=SliceSampler(slice_len=T, traj_key="episode", strict_length=True))
    batch = sliced.sample()
    assert batch.batch_size == torch.Size([6, T]) and _keys(batch) == set(WINDOW_KEYS)
    ref = sliced.get_windows(batch["window"][:, 0])
    assert torch.equal(ref["observation"], batch["observation"]) and torch.equal(ref["action"], batch["action"])
    assert (batch["prev_action"][:, 0] == sliced.start_token).all()

    plain = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=4,
                              sampler=SamplerWithoutReplacement(shuffle=False))
    assert isinstance(plain.sampler, WindowSampler)
    assert torch.cat([b["window"][:, 0] for b in plain]).tolist() == list(range(plain.num_windows))
    with pytest.raises(ConfigError, match="slice_len=2 must equal horizon=3"):
        CrossTaskPlanning("train", horizon=T, config=config, root=cache, sampler=SliceSampler(slice_len=2))


@pytest.mark.parametrize("keep_frames", [False, True])
def test_row_gather_storage_gives_torchrl_storages_batches(setup, keep_frames, monkeypatch):
    """The dataset's storage gathers rows with index_select; its batches are TorchRL TensorStorage.get's, bit for bit."""
    from torchrl.data.replay_buffers.storages import TensorStorage

    from ddn_rl.data.storages import RowGatherStorage

    config, cache = setup
    config = config.replace(keep_frames=keep_frames)
    fast = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=7, seed=3)
    assert isinstance(fast._storage, RowGatherStorage) and isinstance(fast._storage, TensorStorage)
    batches = [fast.sample() for _ in range(3)]
    monkeypatch.setattr(RowGatherStorage, "get", TensorStorage.get)  # TorchRL's own path
    plain = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=7, seed=3)
    for a in batches:
        b = plain.sample()
        assert _keys(a) == _keys(b) and all(torch.equal(a[k], b[k]) for k in _keys(a))
    monkeypatch.undo()
    storage = fast._storage
    rows = torch.tensor([2, 0, 2])
    for index in (rows.to(torch.int32), slice(1, 4), [0, 2]):  # other index types: TorchRL's get
        got, ref = storage.get(index), TensorStorage.get(storage, index)
        assert all(torch.equal(got[k], ref[k]) for k in _keys(ref))
    with pytest.raises(IndexError):
        storage.get(torch.tensor([-1, 10**9]))  # out of range: refused as before, not read


def test_load_dataset_and_keep_frames(setup):
    from torchrl.data.datasets import load_dataset

    config, cache = setup
    ds = load_dataset("crosstask:val", horizon=2, config=config.replace(keep_frames=True), root=cache, batch_size=3)
    assert isinstance(ds, CrossTaskPlanning) and ds.split == "val" and ds.horizon == 2
    batch = ds.sample()
    assert batch["observation_frames"].shape == (3, 2, 3, 3200)
    assert set(_keys(batch)) == set(WINDOW_KEYS) | {"observation_frames", ("next", "observation_frames")}
    torch.testing.assert_close(batch["observation_frames"].mean(2), batch["observation"])


def test_batch_frames_start_carries_the_start_frames_alone(setup):
    """batch_frames='start': the same windows, every other entry bit for bit, and the first observation's frames
    alone, in the strides every step's frames had (a model's kernels see the same layout); planning queries and
    UAAA read them where they read step 0's frames."""
    from ddn_rl.baselines.common import frames_of_start
    from ddn_rl.baselines.uaaa import UAAASystem
    from ddn_rl.data.dataset import START_FRAMES_KEY
    from ddn_rl.data.queries import planning_query

    config, cache = setup
    config = config.replace(keep_frames=True)
    every = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=6, seed=2)
    start = CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_size=6, seed=2, batch_frames="start")
    assert start.cache_path == every.cache_path  # not a curation option: the same cache entry
    torch.manual_seed(0)
    uaaa = UAAASystem(every.obs_dim, every.num_actions, T, {"hidden_dim": 16, "recognizer_hidden": 8, "rnn_hidden": 8})
    for a, b in [(every.sample(), start.sample()) for _ in range(3)] + [(every.get_windows(torch.tensor([4, 1])),
                                                                          start.get_windows(torch.tensor([4, 1])))]:
        assert _keys(b) == set(WINDOW_KEYS) | {START_FRAMES_KEY}
        assert all(torch.equal(a[k], b[k]) for k in WINDOW_KEYS)
        frames = b[START_FRAMES_KEY]
        assert frames.shape == a["observation_frames"].shape and frames.stride(1) == 0
        assert torch.equal(frames[:, 0], a["observation_frames"][:, 0])
        assert frames[:, 0].stride() == a["observation_frames"][:, 0].stride()
        assert torch.equal(frames_of_start(b), frames_of_start(a))
        qa, qb = planning_query(a), planning_query(b)
        assert set(qb.keys()) == set(qa.keys()) and torch.equal(qb["observation_frames"], qa["observation_frames"])
        la, lb = uaaa.loss(a), uaaa.loss(b)
        assert all(torch.equal(la[k], lb[k]) for k in la.keys())  # bit for bit: the same values in the same layout
    for windows in start.iter_windows(4):
        assert START_FRAMES_KEY in windows.keys() and "observation_frames" not in windows.keys()
    with pytest.raises(ConfigError, match="data.batch_frames: 'start' needs data.keep_frames=true"):
        CrossTaskPlanning("train", horizon=T, config=config.replace(keep_frames=False), root=cache, batch_frames="start")
    with pytest.raises(ConfigError, match="data.batch_frames: expected one of all, start, got 'first'"):
        CrossTaskPlanning("train", horizon=T, config=config, root=cache, batch_frames="first")


def test_second_construction_loads_the_cache(setup, monkeypatch, caplog):
    config, cache = setup
    first = CrossTaskPlanning("test", horizon=T, config=config, root=cache)
    import ddn_rl.data.dataset as dataset_module

    def no_curation(*args, **kwargs):
        raise AssertionError("curated again")

    monkeypatch.setattr(dataset_module, "curate", no_curation)
    with caplog.at_level(logging.INFO, logger="ddn_rl.data.dataset"):
        second = CrossTaskPlanning("test", horizon=T, config=config, root=cache)
    assert second.cache_path == first.cache_path and "from the cache" in caplog.text
    # any option change is a different cache entry
    from ddn_rl.data.dataset import ensure_curated

    monkeypatch.undo()
    assert ensure_curated(config.replace(standin_seed=1, max_videos=5), T, cache) != first.cache_path


def test_dataset_errors(setup, monkeypatch, tmp_path):
    config, cache = setup
    with pytest.raises(ConfigError, match="split: 'dev' is not one of"):
        CrossTaskPlanning("dev", horizon=T, config=config, root=cache)
    with pytest.raises(ConfigError, match="horizon: expected an integer >= 1"):
        CrossTaskPlanning("train", horizon=0, config=config, root=cache)
    with pytest.raises(ConfigError, match="horizon: 12 is longer than any video allows"):
        CrossTaskPlanning("train", horizon=12, config=config, root=cache)
    with pytest.raises(ConfigError, match="split 'val' has no 3-step windows"):
        CrossTaskPlanning("val", horizon=T, config=config.replace(val_fraction=0.0), root=cache)
    with pytest.raises(ConfigError, match="shard"):
        CrossTaskPlanning("train", horizon=T, config=config, root=cache, shard=(2, 2))
    monkeypatch.setenv("DDN_RL_CACHE", str(tmp_path / "env-cache"))
    ds = CrossTaskPlanning("train", horizon=1, config=config.replace(max_videos=4))
    assert str(ds.cache_path).startswith(str(tmp_path / "env-cache"))


_SLOW_BUILD = textwrap.dedent(
    """
    import pathlib, sys, time
    from ddn_rl.data import standin
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import ensure_curated

    marker = pathlib.Path(sys.argv[3])
    original = standin.StandinFeatureSource.read

    def slow_read(self, video, seconds):
        marker.touch()  # curation has started writing
        time.sleep(0.2)
        return original(self, video, seconds)

    standin.StandinFeatureSource.read = slow_read
    ensure_curated(CurationConfig(annotations_root=sys.argv[1], split="random", vocabulary=133, val_fraction=0.2),
                   2, sys.argv[2])
    """
)


def test_an_interrupted_build_leaves_nothing_loadable(setup, tmp_path):
    config, _ = setup
    cache, marker = tmp_path / "cache", tmp_path / "started"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_BUILD, config.annotations_root, str(cache), str(marker)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "the build did not start"
            time.sleep(0.05)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    entries = list((cache / "crosstask").iterdir())
    assert entries and all(e.name.startswith(".") and ".tmp-" in e.name for e in entries)  # only the unfinished build
    assert not any((e / COMPLETE_MARKER).exists() for e in entries)
    ds = CrossTaskPlanning("train", horizon=2, config=config, root=cache)  # curates afresh, removes the leftover
    assert entries[0].name.startswith(f".{ds.cache_path.name}.tmp-")  # the killed build was this very entry
    assert (ds.cache_path / COMPLETE_MARKER).exists()
    assert [e.name for e in (cache / "crosstask").iterdir()] == [ds.cache_path.name]
