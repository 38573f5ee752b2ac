"""The S3D processed_data features (``data.features=s3d``): every file layout and naming, curation, bad files."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from ddn_rl.data.annotations import Segment, Task, VideoAnnotation, load_crosstask
from ddn_rl.data.coin import load_coin
from ddn_rl.data.curation import ConfigError, CurationConfig, curate
from ddn_rl.data.dataset import CrossTaskPlanning
from ddn_rl.data.feature_sources import make_feature_source
from ddn_rl.data.features import FeatureError, MissingFeaturesError
from ddn_rl.data.niv import load_niv
from ddn_rl.data.s3d import S3DFeatureSource, read_processed_file
from ddn_rl.data.toy import write_toy_coin, write_toy_niv, write_toy_release, write_toy_s3d_features

VIDEO = VideoAnnotation("7", "a_b-c", (Segment(1, 0.5, 2.25), Segment(2, 3.0, 6.0)))
TASKS = {"7": Task("7", "MakeTea", ("boil", "pour"))}


@pytest.mark.parametrize("fmt", ["pickle", "npy", "npz"])
@pytest.mark.parametrize("naming, folder", [("task_vid", "processed_data"), ("vid", "full_npy"),
                                             ("class_task_vid", "full_npy"), ("vid", None)])
def test_every_layout_and_name_is_read(tmp_path, fmt, naming, folder):
    (path,) = write_toy_s3d_features(tmp_path, [VIDEO], TASKS, dim=16, folder=folder, naming=naming, fmt=fmt)
    source = S3DFeatureSource(tmp_path, dim=16, task_names={"7": "MakeTea"})
    assert source.available(VIDEO) and source.path(VIDEO) == path
    assert source.num_seconds(VIDEO) == 6 + 5  # ceil(last end) + the toy's 5 tail seconds
    rows = source.read(VIDEO, np.array([0, 3, 10]))
    assert rows.dtype == np.float32 and rows.shape == (3, 16) and rows[:, 0].tolist() == [0.0, 3.0, 10.0]
    assert read_processed_file(path).shape == (11, 16)


def test_a_plain_npy_array_is_its_own_frames(tmp_path):
    folder = tmp_path / "processed_data"
    folder.mkdir()
    np.save(folder / "7_a_b-c.npy", np.ones((4, 512), np.float64))
    source = S3DFeatureSource(tmp_path)
    assert source.read(VIDEO, np.array([3])).dtype == np.float32 and source.num_seconds(VIDEO) == 4


def test_curation_reads_the_seconds_of_each_observation(tmp_path):
    """On index-filled files an observation's value is the mean of the seconds it averaged."""
    release = load_crosstask(write_toy_release(tmp_path / "ct", num_tasks=2, videos_per_task=5))
    write_toy_s3d_features(tmp_path / "s3d", release.videos, dim=512)
    config = CurationConfig(annotations_root=str(release.root), split="random", vocabulary=133, features="s3d",
                            features_root=str(tmp_path / "s3d"), keep_frames=True)
    assert config.obs_dim == 512 and config.window().feature_dim == 512
    source = make_feature_source(config, release)
    report = curate(release, config, 3, source, tmp_path / "out")
    assert report["obs_dim"] == 512 and report["features"] == "s3d"
    ds = CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache", batch_size=4)
    batch = ds.get_windows(np.arange(4))
    assert batch["observation"].shape == (4, 3, 512) and batch["observation_frames"].shape == (4, 3, 3, 512)
    # the default 'pdpp' window: before = [floor(start), +2], mean of index-filled rows = floor(start) + 1
    from ddn_rl.data.curation import describe_windows

    info = describe_windows(release, config, 3, "train")
    for w in range(4):
        starts = [s for s, _ in info[w]["seconds"]]
        assert batch["observation"][w, :, 0].tolist() == pytest.approx([s + 1.0 for s in starts])
        assert batch["observation_frames"][w, 0, :, 0].tolist() == [starts[0], starts[0] + 1, starts[0] + 2]
    concat = config.replace(observation="custom", frames=3, anchor="pdpp", reduce="concat", keep_frames=False)
    assert concat.obs_dim == 1536  # PDPP's observation: three 512-d seconds concatenated
    wide = CrossTaskPlanning("train", horizon=3, config=concat, root=tmp_path / "cache", batch_size=4)
    assert wide.obs_dim == 1536 and wide.cache_path != ds.cache_path


def test_coin_and_niv_files_are_found_by_their_peers_names(tmp_path):
    coin = load_coin(write_toy_coin(tmp_path / "coin", num_tasks=2, videos_per_task=5))
    write_toy_s3d_features(tmp_path / "coin_s3d", coin.videos, coin.tasks, dim=512, folder="full_npy", naming="class_task_vid")
    config = CurationConfig(dataset="coin", annotations_root=str(coin.root), vocabulary=778, split="official",
                            features="s3d", features_root=str(tmp_path / "coin_s3d"))
    ds = CrossTaskPlanning("test", horizon=2, config=config, root=tmp_path / "cache", batch_size=2)
    assert ds.obs_dim == 512 and ds.feature_source == "s3d" and ds.cache_path.parent.name == "coin"
    niv = load_niv(write_toy_niv(tmp_path / "niv", videos_per_task=5))
    write_toy_s3d_features(tmp_path / "niv_s3d", niv.videos, dim=512, naming="vid")
    config = CurationConfig(dataset="niv", annotations_root=str(niv.root), vocabulary=48, split="schema",
                            features="s3d", features_root=str(tmp_path / "niv_s3d"))
    assert CrossTaskPlanning("test", horizon=2, config=config, root=tmp_path / "cache").num_windows > 0


def test_feature_dim_sets_the_width_and_files_must_agree(tmp_path):
    write_toy_s3d_features(tmp_path, [VIDEO], dim=1536)
    with pytest.raises(FeatureError, match=r"frames_features has shape \(11, 1536\), expected \(seconds, 512\); data.feature_dim"):
        S3DFeatureSource(tmp_path).num_seconds(VIDEO)
    assert S3DFeatureSource(tmp_path, dim=1536).num_seconds(VIDEO) == 11
    config = CurationConfig(features="s3d", features_root=str(tmp_path), feature_dim=1536)
    assert config.obs_dim == 1536 and "feature_dim" in config.cache_options()
    with pytest.raises(ConfigError, match=r"data.feature_dim: only used with features 's3d'"):
        CurationConfig(feature_dim=512)
    with pytest.raises(ConfigError, match=r"data.features_root: required when features is 's3d'"):
        CurationConfig(features="s3d")
    with pytest.raises(ConfigError, match=r"data.feature_dim: expected null or an integer >= 1"):
        CurationConfig(features="s3d", features_root="/x", feature_dim=0)


def _bad(tmp_path, data: bytes):
    folder = tmp_path / "processed_data"
    folder.mkdir(exist_ok=True)
    path = folder / "7_a_b-c.npy"
    path.write_bytes(data)
    return path, S3DFeatureSource(tmp_path)


def test_a_file_that_would_run_code_is_refused_before_anything_runs(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.mkdir, (str(marker),))

    for data in (pickle.dumps({"frames_features": Payload()}), pickle.dumps(Payload(), protocol=2)):
        path, source = _bad(tmp_path, data)
        with pytest.raises(FeatureError, match=r"7_a_b-c.npy: not a readable S3D feature file .*refused to load posix.mkdir"):
            source.num_seconds(VIDEO)
    # np.save of an object array holding a payload is refused the same way
    with open(tmp_path / "processed_data" / "7_a_b-c.npy", "wb") as f:
        np.save(f, np.array([Payload()], dtype=object), allow_pickle=True)
    with pytest.raises(FeatureError, match="refused to load"):
        S3DFeatureSource(tmp_path).num_seconds(VIDEO)
    assert not marker.exists()


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: b"", r"empty file \(0 bytes\)"),
        (lambda: pickle.dumps({"frames_features": np.zeros((5, 512), np.float32)})[:-40], r"not a readable S3D feature file"),
        (lambda: pickle.dumps({"steps_features": np.zeros((2, 512))}), r"no 'frames_features' key \(has \['steps_features'\]\)"),
        (lambda: pickle.dumps([1, 2]), r"holds a list, expected a dict"),
        (lambda: pickle.dumps({"frames_features": np.zeros((5,), np.float32)}), r"has shape \(5,\), expected \(seconds, 512\)"),
        (lambda: pickle.dumps({"frames_features": np.zeros((0, 512), np.float32)}), r"frames_features has no rows"),
        (lambda: pickle.dumps({"frames_features": np.zeros((3, 512), np.int32)}), r"dtype int32, expected floats"),
        (lambda: pickle.dumps({"frames_features": "text"}), r"has shape str"),
        (lambda: b"PK\x03\x04garbage", r"not a readable S3D feature file"),
        (lambda: b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f4',   \n", r"not a readable S3D feature file"),
    ],
)
def test_bad_files_name_the_file_in_one_line(tmp_path, make, message):
    path, source = _bad(tmp_path, make())
    with pytest.raises(FeatureError, match=message) as err:
        source.num_seconds(VIDEO)
    assert "\n" not in str(err.value) and str(err.value).startswith(str(path))


def test_nan_rows_missing_files_and_seconds_out_of_range(tmp_path):
    frames = np.zeros((8, 512), np.float32)
    frames[4, 7] = np.nan
    path, source = _bad(tmp_path, pickle.dumps({"frames_features": frames}))
    assert source.read(VIDEO, np.array([0, 3])).shape == (2, 512)
    with pytest.raises(FeatureError, match=r"NaN or inf in second\(s\) \[4\]"):
        source.read(VIDEO, np.array([3, 4]))
    with pytest.raises(FeatureError, match=r"seconds 0..8 requested, the file has 8 rows"):
        source.read(VIDEO, np.array([0, 8]))
    other = VideoAnnotation("7", "zzz", VIDEO.segments)
    assert not source.available(other)
    with pytest.raises(MissingFeaturesError, match=r"no S3D feature file for video zzz .*looked for 7_zzz.npy, zzz.npy"):
        source.num_seconds(other)
    with pytest.raises(MissingFeaturesError, match="S3D feature folder not found"):
        S3DFeatureSource(tmp_path / "nowhere")


def test_float64_values_beyond_float32_are_refused_not_turned_into_inf(tmp_path):
    folder = tmp_path / "processed_data"
    folder.mkdir()
    frames = np.zeros((9, 16), np.float64)
    frames[4, 3] = 1e300  # finite in float64, inf once cast to float32
    np.save(folder / "7_a_b-c.npy", {"frames_features": frames}, allow_pickle=True)
    with pytest.raises(FeatureError, match=r"7_a_b-c\.npy: frames_features holds values beyond float32's range .* second\(s\) \[4\]"):
        S3DFeatureSource(tmp_path, dim=16).num_seconds(VIDEO)
