"""Feature sources: the real ``.npy`` reader (validation, errors naming the file) and the stand-in renderer."""

from __future__ import annotations

import numpy as np
import pytest

from ddn_rl.data.annotations import Segment, Task, VideoAnnotation, load_crosstask
from ddn_rl.data.features import BLOCKS, FeatureError, MissingFeaturesError, NpyFeatureSource
from ddn_rl.data.standin import StandinFeatureSource, StandinParameters, counter_normal

VIDEO = VideoAnnotation("1", "vidA", (Segment(1, 1.0, 3.5),))


def _write(tmp_path, arr, vid="vidA"):
    folder = tmp_path / "crosstask_features"
    folder.mkdir(exist_ok=True)
    np.save(folder / f"{vid}.npy", arr)
    return folder / f"{vid}.npy"


# ---- real features ------------------------------------------------------------------------------------------
def test_npy_source_reads_only_the_requested_rows(tmp_path):
    arr = np.random.default_rng(0).standard_normal((12, 3200), dtype=np.float32)
    _write(tmp_path, arr)
    source = NpyFeatureSource(tmp_path)
    assert source.name == "real" and source.num_seconds(VIDEO) == 12 and source.available(VIDEO)
    np.testing.assert_array_equal(source.read(VIDEO, np.array([3, 0, 11])), arr[[3, 0, 11]])
    assert source.fingerprint().startswith("real:")


def test_missing_feature_file_is_a_file_not_found_error_naming_it(tmp_path):
    _write(tmp_path, np.zeros((4, 3200), np.float32), vid="other")
    source = NpyFeatureSource(tmp_path)
    assert not source.available(VIDEO)
    with pytest.raises(FileNotFoundError, match="vidA.npy"):
        source.num_seconds(VIDEO)
    with pytest.raises(MissingFeaturesError, match="crosstask_features"):
        NpyFeatureSource(tmp_path / "nothing-here")


@pytest.mark.parametrize(
    "arr, message",
    [
        (np.zeros((5, 3199), np.float32), r"shape \(5, 3199\), expected \(seconds, 3200\)"),
        (np.zeros(3200, np.float32), r"shape \(3200,\)"),
        (np.zeros((5, 3200), np.float64), "dtype float64, expected float32"),
    ],
)
def test_wrong_shape_or_dtype_names_the_file(tmp_path, arr, message):
    path = _write(tmp_path, arr)
    with pytest.raises(FeatureError, match=message) as err:
        NpyFeatureSource(tmp_path).read(VIDEO, np.array([0]))
    assert str(path) in str(err.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_in_needed_seconds_are_an_error_but_elsewhere_not(tmp_path, bad):
    arr = np.ones((8, 3200), np.float32)
    arr[5, 17] = bad
    path = _write(tmp_path, arr)
    source = NpyFeatureSource(tmp_path)
    assert source.read(VIDEO, np.array([0, 1, 7])).shape == (3, 3200)  # second 5 is not needed
    with pytest.raises(FeatureError, match=r"NaN or inf in second\(s\) \[5\]") as err:
        source.read(VIDEO, np.array([4, 5]))
    assert str(path) in str(err.value)


def test_seconds_outside_the_file_are_an_error(tmp_path):
    _write(tmp_path, np.ones((4, 3200), np.float32))
    with pytest.raises(FeatureError, match="file has 4 rows"):
        NpyFeatureSource(tmp_path).read(VIDEO, np.array([4]))


# ---- stand-in features ------------------------------------------------------------------------------------------
TASKS = {"1": Task("1", "toy", ("pour water", "add sugar", "stir mixture", "pour milk"))}


def _video(steps, vid="v0", gap=2.0, dur=5.0):
    segs, t = [], 3.0
    for s in steps:
        segs.append(Segment(s, t, t + dur))
        t += dur + gap
    return VideoAnnotation("1", vid, tuple(segs))


def test_standin_is_deterministic_per_seed_and_renders_on_demand():
    video = _video([1, 2, 3])
    secs = np.arange(0, 20)
    a = StandinFeatureSource(TASKS, seed=3).read(video, secs)
    b = StandinFeatureSource(TASKS, seed=3).read(video, secs)
    c = StandinFeatureSource(TASKS, seed=4).read(video, secs)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).mean() > 0.1
    # any subset of seconds equals the same rows of a larger render (float32 rounding of matmuls aside)
    subset = StandinFeatureSource(TASKS, seed=3).read(video, np.array([17, 2, 9]))
    np.testing.assert_allclose(subset, a[[17, 2, 9]], atol=1e-5)
    # and a different video id gives different nuisance and noise
    other = StandinFeatureSource(TASKS, seed=3).read(_video([1, 2, 3], vid="v1"), secs)
    assert np.abs(a - other).mean() > 0.1


def test_standin_has_the_real_shape_dtype_and_block_statistics():
    source = StandinFeatureSource(TASKS, seed=0)
    video = _video([1, 2, 3, 4])
    x = source.read(video, np.arange(source.num_seconds(video)))
    assert x.dtype == np.float32 and x.shape == (source.num_seconds(video), 3200) and np.isfinite(x).all()
    i3d, resnet, audio = (x[:, lo:hi] for lo, hi in BLOCKS.values())
    assert (i3d >= 0).all() and (resnet >= 0).all()  # post-ReLU-like visual blocks
    assert (audio < 0).mean() > 0.3  # a signed embedding
    assert abs(i3d.mean() - resnet.mean()) > 0.02 and audio.std() > 2 * resnet.std()  # different statistics
    with pytest.raises(ValueError, match="requested"):
        source.read(video, np.array([source.num_seconds(video)]))


def test_observations_after_different_step_histories_differ():
    source = StandinFeatureSource(TASKS, seed=0)
    # the state update does not commute, and a repeat is not a no-op
    s0 = np.tanh(np.random.default_rng(0).standard_normal(source.params.state_dim))
    ab = source.transition(source.transition(s0, "1", 1), "1", 2)
    ba = source.transition(source.transition(s0, "1", 2), "1", 1)
    once = source.transition(s0, "1", 1)
    twice = source.transition(once, "1", 1)
    assert np.linalg.norm(ab - ba) > 0.1 and np.linalg.norm(twice - once) > 0.1
    # same video id (same nuisance, same noise), same last step, different history -> different features
    end = 3.0 + 3 * 5.0 + 2 * 2.0  # the last segment's end
    after = np.arange(int(end) + 1, int(end) + 4)
    features = {}
    for name, steps in {"1-2-4": [1, 2, 4], "2-1-4": [2, 1, 4], "1-1-4": [1, 1, 4]}.items():
        features[name] = source.read(_video(steps, vid="same"), after).mean(0)
    base = np.linalg.norm(features["1-2-4"])
    for other in ("2-1-4", "1-1-4"):
        assert np.linalg.norm(features["1-2-4"] - features[other]) > 0.02 * base
    # ... while the same history reproduces them exactly
    np.testing.assert_array_equal(features["1-2-4"], source.read(_video([1, 2, 4], vid="same"), after).mean(0))


def test_steps_are_visible_only_while_performed():
    source = StandinFeatureSource(TASKS, seed=0, params=StandinParameters(boundary_jitter=0.0, latent_noise=0.0))
    video = _video([1, 2], gap=6.0)
    lat = source.latent(video, np.arange(0, 25))
    p = source.params
    action = lat[:, p.scene_dim + p.state_dim : p.scene_dim + p.state_dim + p.action_dim]
    energy = np.linalg.norm(action, axis=1)
    inside = [4, 5, 6, 15, 16]  # seconds inside [3, 8) and [14, 19)
    background = [0, 1, 10, 11, 12, 22]
    assert energy[inside].min() > 1.0 and energy[background].max() == 0.0


def test_counter_normal_is_a_function_of_the_key_and_second():
    a = counter_normal(11, np.array([0, 1, 2]))
    assert a.shape == (3, 3200) and a.dtype == np.float32
    np.testing.assert_array_equal(a[2], counter_normal(11, np.array([2]))[0])
    assert np.abs(a[0] - counter_normal(12, np.array([0]))[0]).mean() > 0.5
    assert abs(float(np.corrcoef(a[0], a[1])[0, 1])) < 0.1


def test_standin_renders_every_real_annotation_task():
    release = load_crosstask()
    source = StandinFeatureSource(release.tasks, seed=0)
    for video in release.videos[::400]:
        x = source.read(video, np.array([0, source.num_seconds(video) - 1]))
        assert x.shape == (2, 3200) and np.isfinite(x).all()


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_a_cut_npy_file_says_its_header_wants_more_bytes(tmp_path, keep):
    path = _write(tmp_path, np.ones((12, 3200), np.float32))
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(FeatureError, match=r"truncated: its header says shape \(12, 3200\) float32 \(153,728 bytes with the header\), "
                                           rf"the file holds {int(len(data) * keep):,} bytes") as err:
        NpyFeatureSource(tmp_path).num_seconds(VIDEO)
    assert str(err.value).startswith(f"{path}: not a readable .npy array")


def test_features_that_end_before_a_step_starts_are_a_warning_naming_the_file(tmp_path, caplog):
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.toy import write_toy_features, write_toy_release

    root = write_toy_release(tmp_path / "release", num_tasks=2, videos_per_task=3, seed=0)
    write_toy_features(tmp_path / "features", load_crosstask(root))
    short = sorted((tmp_path / "features" / "crosstask_features").glob("*.npy"))[0]
    np.save(short, np.load(short)[:2].copy())  # 2 seconds left of a video annotated for longer
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, features="real",
                            features_root=str(tmp_path / "features"))
    with caplog.at_level("WARNING", logger="ddn_rl.data.curation"):
        data = CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache")
    (warning,) = [r.getMessage() for r in caplog.records if "start after their features end" in r.getMessage()]
    assert warning.startswith("1 video(s) have steps") and f"{short}: 2 s of features, a step starts at" in warning
    assert data.num_windows > 0  # still curated (clamped, as documented): the warning loses nothing
