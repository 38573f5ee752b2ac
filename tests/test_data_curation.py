"""Curation: every option, the splits (by video), the windows, the report, and bad options / inputs."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from ddn_rl.data.annotations import load_crosstask
from ddn_rl.data.curation import (
    NON_CURATION_KEYS,
    ConfigError,
    CurationConfig,
    DataConfig,
    ObservationWindow,
    Vocabulary,
    assign_splits,
    curate,
    format_report,
    select_videos,
)
from ddn_rl.data.features import FeatureError, MissingFeaturesError, NpyFeatureSource
from ddn_rl.data.standin import StandinFeatureSource
from ddn_rl.data.toy import write_toy_features, write_toy_release
from ddn_rl.utils.config import build_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = write_toy_release(tmp_path_factory.mktemp("toy"), num_tasks=3, videos_per_task=8, min_segments=1,
                             max_segments=7, seed=3)
    return root, load_crosstask(root)


def _load(out, split):
    from tensordict import TensorDict

    return TensorDict.load_memmap(out / split), np.load(out / f"{split}.windows.npy")


# ---- options ---------------------------------------------------------------------------------------------
def test_default_yaml_lists_every_option_with_the_dataclass_defaults():
    data = yaml.safe_load((CONFIGS / "data" / "default.yaml").read_text())
    assert data.pop("defaults") == ["base", "_self_"]  # hydra's data/base: DataConfig, the structured config
    fields = {f.name: f.default for f in dataclasses.fields(CurationConfig)}
    every = {f.name: f.default for f in dataclasses.fields(DataConfig)}  # and the options that are not curation's
    assert set(every) - set(fields) == set(NON_CURATION_KEYS) == {"cache_root", "batch_frames"}
    assert data == every
    assert build_config(CurationConfig, data, "data", ignore=NON_CURATION_KEYS) == CurationConfig()


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("split", "foo", "data.split: 'foo' is not one of 'pdpp', 'plate', 'random'"),
        ("vocabulary", 100, "data.vocabulary: 100 is not one of 105, 133"),
        ("time_rounding", "ceil", "data.time_rounding: 'ceil' is not one of"),
        ("observation", "p4iv", "data.observation: 'p4iv' is not one of"),
        ("short_video", "keep", "data.short_video: 'keep' is not one of 'drop', 'pad'"),
        ("features", "i3d", "data.features: 'i3d' is not one of 'standin', 'real'"),
        ("missing_features", "warn", "data.missing_features: 'warn'"),
        ("split_seed", "zero", "data.split_seed: Value 'zero' of type 'str' could not be converted to Integer"),
        ("val_fraction", 1.0, r"data.val_fraction: expected a number in \[0, 1\)"),
        ("video_fraction", 0.0, r"data.video_fraction: expected a number in \(0, 1\]"),
        ("max_videos", 0, "data.max_videos: expected null or an integer >= 1"),
        ("min_videos_per_task", -1, "data.min_videos_per_task: expected an integer >= 0"),
        ("keep_frames", "maybe", "data.keep_frames: Value 'maybe' is not a valid bool"),
        ("frames", 5, "data.frames: only used with observation 'custom'"),
        ("colour", "red", "data.colour: unknown key; known keys are"),
    ],
)
def test_bad_options_name_the_key(key, value, message):
    with pytest.raises(ConfigError, match=message):
        build_config(CurationConfig, {key: value}, "data", ignore=NON_CURATION_KEYS)


def test_custom_window_and_real_features_need_their_options():
    with pytest.raises(ConfigError, match="data.frames: expected an integer >= 1"):
        build_config(CurationConfig, {"observation": "custom", "anchor": "inside", "reduce": "mean"}, "data", ignore=NON_CURATION_KEYS)
    with pytest.raises(ConfigError, match="data.anchor: required with observation 'custom'"):
        build_config(CurationConfig, {"observation": "custom", "frames": 2, "reduce": "mean"}, "data", ignore=NON_CURATION_KEYS)
    with pytest.raises(ConfigError, match="data.features_root: required when features is 'real'"):
        build_config(CurationConfig, {"features": "real"}, "data", ignore=NON_CURATION_KEYS)
    with pytest.raises(ConfigError, match="data.reduce"):
        CurationConfig(observation="custom", frames=2, anchor="inside", reduce="sum")
    c = build_config(CurationConfig, {"observation": "custom", "frames": 4, "anchor": "outside", "reduce": "concat"}, "data", ignore=NON_CURATION_KEYS)
    assert c.window() == ObservationWindow(4, "outside", "concat") and c.obs_dim == 4 * 3200


def test_build_config_accepts_an_omegaconf_node_and_resolves_relative_paths(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    monkeypatch.chdir(tmp_path)
    node = OmegaConf.create({"split": "random", "annotations_root": "rel/root", "cache_root": "ignored"})
    c = build_config(CurationConfig, node, "data", ignore=NON_CURATION_KEYS)
    assert c.split == "random" and c.annotations_root == str(tmp_path / "rel" / "root")


def test_observation_windows():
    pdpp = CurationConfig().window()
    assert pdpp.before_seconds(10).tolist() == [10, 11, 12] and pdpp.after_seconds(20).tolist() == [17, 18, 19]
    schema = CurationConfig(observation="schema").window()
    assert schema.before_seconds(10).tolist() == [9, 10, 11] and schema.after_seconds(20).tolist() == [19, 20, 21]
    out = ObservationWindow(2, "outside", "max")
    assert out.before_seconds(10).tolist() == [8, 9] and out.after_seconds(20).tolist() == [20, 21]
    frames = np.arange(2 * 3 * 3200, dtype=np.float32).reshape(2, 3, 3200)
    assert ObservationWindow(3, "inside", "mean").reduce_frames(frames).shape == (2, 3200)
    assert ObservationWindow(3, "inside", "concat").reduce_frames(frames).shape == (2, 9600)


def test_vocabularies():
    release = load_crosstask()
    v105, v133 = Vocabulary.build(release, 105), Vocabulary.build(release, 133)
    assert (v105.size, v133.size) == (105, 133) and len(v105.names) == 105
    assert set(v105.ids) == set(v133.ids) and sorted(set(v133.ids.values())) == list(range(133))
    # steps with the same name share a merged action, and only those
    for (task, k), a in v105.ids.items():
        assert v105.names[a] == release.step_name(task, k)


# ---- splits ----------------------------------------------------------------------------------------------
def test_published_splits_and_validation_carve_out():
    release = load_crosstask()
    parts, notes = assign_splits(release, CurationConfig(split="pdpp"))
    assert len(parts["train"]) + len(parts["val"]) == 1943 and len(parts["test"]) == 805
    assert notes["annotated_but_not_listed"] == 2
    parts0, _ = assign_splits(release, CurationConfig(split="pdpp", val_fraction=0.0))
    assert parts0["test"] == parts["test"]  # the test split is never touched by the carve-out
    assert {v.vid for v in parts["val"]} <= {v.vid for v in parts0["train"]}
    assert len(parts["val"]) == pytest.approx(0.1 * 1943, abs=18)  # rounded per task
    plate, _ = assign_splits(release, CurationConfig(split="plate"))
    assert len(plate["train"]) + len(plate["val"]) == 2200 and len(plate["test"]) == 340


def test_random_split_is_seeded_by_video_and_disjoint():
    release = load_crosstask()
    a, _ = assign_splits(release, CurationConfig(split="random", split_seed=1))
    b, _ = assign_splits(release, CurationConfig(split="random", split_seed=1))
    c, _ = assign_splits(release, CurationConfig(split="random", split_seed=2))
    ids = {s: {(v.task, v.vid) for v in vs} for s, vs in a.items()}
    assert ids == {s: {(v.task, v.vid) for v in vs} for s, vs in b.items()}
    assert ids["test"] != {(v.task, v.vid) for v in c["test"]}
    assert not (ids["train"] & ids["test"]) and not (ids["val"] & ids["test"]) and not (ids["train"] & ids["val"])
    assert sum(map(len, ids.values())) == 2750
    assert len(ids["test"]) / 2750 == pytest.approx(0.3, abs=0.01)


def test_video_subsets_are_nested():
    release = load_crosstask()
    quarter, _ = assign_splits(release, CurationConfig(video_fraction=0.25))
    half, _ = assign_splits(release, CurationConfig(video_fraction=0.5))
    q = {v.vid for vs in quarter.values() for v in vs}
    h = {v.vid for vs in half.values() for v in vs}
    assert q < h and len(h) == pytest.approx(2 * len(q), rel=0.05)


def test_a_floor_of_videos_per_task_keeps_small_tasks_and_leaves_large_ones():
    from collections import Counter

    release = load_crosstask()
    sizes = Counter(v.task for v in release.videos)
    kept = lambda config: Counter(v.task for v in select_videos(release, config))  # noqa: E731
    plain, floored = kept(CurationConfig(video_fraction=0.2)), kept(CurationConfig(video_fraction=0.2, min_videos_per_task=40))
    for task, n in sizes.items():
        assert plain[task] == math.ceil(0.2 * n) and floored[task] == max(math.ceil(0.2 * n), min(40, n))
    assert plain != floored and kept(CurationConfig(video_fraction=0.2, min_videos_per_task=15)) == plain  # every task has >= 86
    assert "min_videos_per_task" in CurationConfig(video_fraction=0.2, min_videos_per_task=15).cache_options()
    for config in (CurationConfig(), CurationConfig(min_videos_per_task=15), CurationConfig(video_fraction=0.2)):
        assert "min_videos_per_task" not in config.cache_options()  # no effect: the cache keys written before it hold


# ---- curation ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy", ["drop", "pad", "drop_at_most_t"])
def test_windows_report_and_short_video_policy(toy, tmp_path, policy):
    root, release = toy
    T = 3
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, short_video=policy)
    source = StandinFeatureSource(release.tasks, seed=0)
    report = curate(release, config, T, source, tmp_path)
    parts, _ = assign_splits(release, config)
    for split, videos in parts.items():
        lengths = [len(v.segments) for v in videos]
        kept = [n for n in lengths if n > T] if policy == "drop_at_most_t" else lengths
        expected = sum(max(n - T + 1, 0) for n in kept) + (sum(n < T for n in lengths) if policy == "pad" else 0)
        total = report["splits"][split]["total"]
        assert total["windows"] == expected and total["videos"] == len(videos)
        short = sum(n < T for n in lengths)
        if policy == "drop":
            assert total["videos_dropped"].get("fewer_steps_than_horizon", 0) == short and total["videos_padded"] == 0
        elif policy == "drop_at_most_t":  # P3IV's rule: a video of exactly T steps goes too
            assert total["videos_dropped"].get("at_most_horizon_steps", 0) == short + lengths.count(T)
            assert total["videos_padded"] == 0
        else:
            assert total["videos_padded"] == short and total["windows_padded"] == short
        if not expected:
            continue
        td, starts = _load(tmp_path, split)
        assert len(starts) == expected and td.shape[0] == total["steps"]
        assert td["observation"].shape[1] == 3200 and td["action"].max() < 133
        # every window lies inside one video
        ep = td["episode"].numpy()
        assert all(ep[s] == ep[s + T - 1] for s in starts)
    assert sum(report["splits"][s]["per_task"][t]["videos"] for s in report["splits"] for t in report["splits"][s]["per_task"]) == 24
    assert policy != "drop_at_most_t" or any(len(v.segments) == T for v in release.videos)  # the case is exercised
    text = format_report(report)
    assert "[train]" in text and "stand-in" in text


def test_horizon_errors(toy, tmp_path):
    root, release = toy
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133)
    source = StandinFeatureSource(release.tasks, seed=0)
    for bad in (0, -1, 2.5, "3"):
        with pytest.raises(ConfigError, match="horizon: expected an integer >= 1"):
            curate(release, config, bad, source, tmp_path)
    with pytest.raises(ConfigError, match="horizon: 8 is longer than any video allows .*longest selected video has 7 steps"):
        curate(release, config, 8, source, tmp_path)
    # padding: a horizon past every video would store nothing but padded copies (was: curated, e.g. 1,000 rows a video)
    padded = config.replace(short_video="pad")
    for bad in (8, 1000):
        with pytest.raises(ConfigError, match=rf"horizon: {bad} is longer than every selected video \(the longest has 7 steps.*"
                                              r"short_video='pad'.*use a horizon <= 7"):
            curate(release, padded, bad, source, tmp_path / "pad")
    assert not (tmp_path / "pad").exists()
    assert curate(release, padded, 7, source, tmp_path / "pad7")["splits"]["train"]["total"]["windows"] > 0


def _real(root, tmp_path, **options):
    release = load_crosstask(root)
    write_toy_features(tmp_path, release, fill="index")
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, features="real",
                            features_root=str(tmp_path), **options)
    return release, config, NpyFeatureSource(tmp_path)


@pytest.mark.parametrize("rounding", ["floor_ceil", "round"])
def test_observations_average_the_window_seconds_of_real_features(toy, tmp_path, rounding):
    root, _ = toy
    release, config, source = _real(root, tmp_path, time_rounding=rounding, val_fraction=0.0)
    curate(release, config, 1, source, tmp_path / "out")
    td, starts = _load(tmp_path / "out", "train")
    parts, _ = assign_splits(release, config)
    first = parts["train"][0]
    seg = first.segments[0]
    if rounding == "round":
        b, e = np.floor(seg.start + 0.5), np.floor(seg.end + 0.5)
    else:
        b, e = np.floor(seg.start), np.ceil(seg.end)
    # features hold the second index, so the stored value is the mean of the seconds used
    assert float(td["observation"][0, 0]) == pytest.approx(b + 1)  # mean of b, b+1, b+2
    assert float(td["next", "observation"][0, 5]) == pytest.approx(e - 2)  # mean of e-3, e-2, e-1


def test_clipped_observations_are_reported(tmp_path):
    root = write_toy_release(tmp_path / "r", num_tasks=1, videos_per_task=2, seed=0)
    ann = next((root / "crosstask_release" / "annotations").glob("*.csv"))
    lines = ann.read_text().splitlines()
    ann.write_text("\n".join(["1,0.20,1.10"] + lines) + "\n")  # a step at the very start of the video
    release, config, source = _real(root, tmp_path, observation="schema", val_fraction=0.0)
    report = curate(release, config, 1, source, tmp_path / "out")
    clipped = {k: sum(report["splits"][s]["total"]["observations_clipped"].get(k, 0) for s in report["splits"])
               for k in ("before_video_start", "after_video_end")}
    assert clipped["before_video_start"] >= 1  # second -1 requested around start 0
    assert sum(report["splits"][s]["total"]["windows_clipped"] for s in report["splits"]) >= 1


def test_missing_feature_files_error_by_default_or_are_skipped_and_reported(toy, tmp_path):
    root, _ = toy
    release, config, source = _real(root, tmp_path)
    missing = tmp_path / "crosstask_features" / f"{release.videos[4].vid}.npy"
    missing.unlink()
    with pytest.raises(MissingFeaturesError, match=str(missing)):
        curate(release, config, 2, source, tmp_path / "a")
    report = curate(release, config.replace(missing_features="skip"), 2, source, tmp_path / "b")
    dropped = sum(report["splits"][s]["total"]["videos_dropped"].get("no_feature_file", 0) for s in report["splits"])
    assert dropped == 1
    n = len(release.videos[4].segments)
    assert sum(report["splits"][s]["total"]["windows_dropped"].get("no_feature_file", 0)
               for s in report["splits"]) == max(n - 1, 0)


@pytest.mark.parametrize("corrupt", ["nan", "dtype", "shape"])
def test_bad_feature_files_stop_curation_naming_the_file(toy, tmp_path, corrupt):
    root, _ = toy
    release, config, source = _real(root, tmp_path, val_fraction=0.0)
    video = release.videos[0]
    path = tmp_path / "crosstask_features" / f"{video.vid}.npy"
    arr = np.load(path)
    if corrupt == "nan":
        arr[int(np.floor(video.segments[0].start)) + 1, 3] = np.nan  # a needed second
    elif corrupt == "dtype":
        arr = arr.astype(np.float16)
    else:
        arr = arr[:, :3000]
    np.save(path, arr)
    with pytest.raises(FeatureError, match=str(path)):
        curate(release, config, 1, source, tmp_path / "out")


def test_keep_frames_stores_the_unreduced_frames(toy, tmp_path):
    root, release = toy
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, keep_frames=True, max_videos=6)
    curate(release, config, 2, StandinFeatureSource(release.tasks, seed=0), tmp_path)
    td, _ = _load(tmp_path, "train")
    assert td["observation_frames"].shape[1:] == (3, 3200)
    np.testing.assert_allclose(td["observation_frames"].mean(1).numpy(), td["observation"].numpy(), atol=1e-5)
    np.testing.assert_allclose(td["next", "observation_frames"].mean(1).numpy(), td["next", "observation"].numpy(), atol=1e-5)
