"""Stand-in renderer v2 (persistent object states, preconditions from order statistics): fast checks
on small generated tasks and videos, the wiring into CurationConfig / make_feature_source / the cache
key, and a tiny curation end to end."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ddn_rl.data.annotations import Segment, Task, VideoAnnotation, load_crosstask
from ddn_rl.data.curation import NON_CURATION_KEYS, ConfigError, CurationConfig, curate
from ddn_rl.utils.config import build_config
from ddn_rl.data.feature_sources import make_feature_source
from ddn_rl.data.features import BLOCKS, FEATURE_DIM
from ddn_rl.data.standin import StandinFeatureSource
from ddn_rl.data.standin_v2 import (
    RENDERER_VERSION,
    StandinV2FeatureSource,
    StandinV2Parameters,
    counter_logistic,
    derive_preconditions,
    transition_statistics,
)
from ddn_rl.data.toy import write_toy_release

TASKS = {
    "7": Task("7", "Make Toy Eggs", ("crack egg", "heat pan", "fry egg", "add salt")),
    "8": Task("8", "Fix Toy Shelf", ("cut shelf", "sand shelf", "paint shelf")),
}


def _video(task, vid, steps, gap=2.0, length=5.0, start=1.0):
    segs, t = [], start
    for s in steps:
        segs.append(Segment(s, t, t + length))
        t += length + gap
    return VideoAnnotation(task, vid, tuple(segs))


def _history():
    """Task 7: steps 1 -> 2 -> 3 in canonical order; step 4 (salt) before or after the others, 50/50."""
    vids = []
    for i in range(8):
        order = [1, 2, 3] if i != 7 else [2, 1, 3]
        order = [4] + order if i % 2 else order + [4]
        vids.append(_video("7", f"h7_{i}", order))
    vids += [_video("8", f"h8_{i}", [1, 2, 3]) for i in range(4)]
    return vids


@pytest.fixture(scope="module")
def source():
    return StandinV2FeatureSource(TASKS, _history(), seed=3)


VIDEO = _video("7", "vid_x", [1, 2, 2, 3, 4], gap=3.0, length=6.0)


# ---- shape, dtype, blocks ---------------------------------------------------------------------------------
def test_shape_dtype_blocks_and_relu_zeros(source):
    n = source.num_seconds(VIDEO)
    assert 2 <= n - int(np.ceil(VIDEO.segments[-1].end)) <= 12  # a few background seconds after the last step
    assert source.num_seconds(VIDEO) == StandinV2FeatureSource(TASKS, (), seed=3).num_seconds(VIDEO)
    x = source.read(VIDEO, np.arange(n))
    assert x.shape == (n, FEATURE_DIM) and x.dtype == np.float32 and np.isfinite(x).all()
    zeros = {}
    for block, (lo, hi) in BLOCKS.items():
        zeros[block] = float((x[:, lo:hi] == 0).mean())
    assert (x[:, :3072] >= 0).all()  # I3D and ResNet are post-ReLU: non-negative with exact zeros
    assert 0.6 < zeros["i3d"] < 0.95 and 0.35 < zeros["resnet"] < 0.8 and zeros["i3d"] > zeros["resnet"]
    audio = x[:, 3072:]
    assert zeros["audio"] < 0.01 and (audio < 0).mean() > 0.3 and np.abs(audio).max() < 2 * 3.0  # signed, soft-clipped
    with pytest.raises(ValueError, match="vid_x"):
        source.read(VIDEO, np.array([n]))


def test_on_demand_rows_equal_a_full_render(source):
    n = source.num_seconds(VIDEO)
    full = source.read(VIDEO, np.arange(n))
    rng = np.random.default_rng(0)
    for _ in range(3):
        secs = rng.choice(n, size=7, replace=True)  # any order, with repeats
        np.testing.assert_allclose(source.read(VIDEO, secs), full[secs], rtol=1e-5, atol=1e-5)
    other = StandinV2FeatureSource(TASKS, _history(), seed=3)  # a fresh instance (no cached video)
    np.testing.assert_allclose(other.read(VIDEO, np.array([n - 1, 3])), full[[n - 1, 3]], rtol=1e-5, atol=1e-5)


def test_the_camera_is_an_orthogonal_map(source):
    h = np.random.default_rng(1).standard_normal((5, source.params.visual_dim)).astype(np.float32)
    moved = source.camera(VIDEO, h)
    np.testing.assert_allclose(np.linalg.norm(moved, axis=1), np.linalg.norm(h, axis=1), rtol=1e-5)
    assert np.abs(moved - h).mean() > 0.01


def test_counter_noise_is_per_second():
    a = counter_logistic(11, np.arange(50), 3200)
    b = counter_logistic(11, np.array([49, 7, 7]), 3200)
    assert np.array_equal(b, a[[49, 7, 7]])
    assert not np.array_equal(counter_logistic(12, np.array([7]), 3200), a[[7]])
    assert abs(a.std() - 1) < 0.02 and np.abs(a).max() < 6.6


def test_determinism_per_seed_and_video(source):
    secs = np.arange(0, 30, 3)
    again = StandinV2FeatureSource(TASKS, _history(), seed=3).read(VIDEO, secs)
    assert np.array_equal(source.read(VIDEO, secs), again)
    other_seed = StandinV2FeatureSource(TASKS, _history(), seed=4).read(VIDEO, secs)
    assert np.abs(other_seed - again).mean() > 0.1
    other_vid = source.read(dataclasses.replace(VIDEO, vid="vid_y"), secs)
    assert np.abs(other_vid - again).mean() > 0.1
    assert source.fingerprint() != StandinV2FeatureSource(TASKS, _history(), seed=4).fingerprint()


# ---- the object-state world --------------------------------------------------------------------------------
def test_an_early_step_stays_visible_at_the_goal():
    """The difference a first step makes to the state does not fade with the steps after it."""
    p = StandinV2Parameters(shared_write_prob=0.0)  # only the steps' own variables change
    src = StandinV2FeatureSource(TASKS, (), seed=0, params=p)
    a = _video("7", "same_vid", [1, 3, 4, 3, 4, 3], gap=6.0)
    b = _video("7", "same_vid", [2, 3, 4, 3, 4, 3], gap=6.0)  # same video id: same nuisance and noise
    m = src.task_model("7")
    last = src.num_seconds(a) - 1
    values = src.state_values(a, np.array([last]))[0]
    assert values[m.own[0]].tolist() == [1.0, 1.0]  # set by step 1, still set at the goal
    assert values[m.own[1]].tolist() == [0.0, 0.0]
    state = slice(p.scene_dim, p.scene_dim + p.state_dim)
    right_after = int(a.segments[0].end) + 2  # a background second between step 1 and the next step
    diff_early = src.latent(a, np.array([right_after]))[0][0, state] - src.latent(b, np.array([right_after]))[0][0, state]
    diff_goal = src.latent(a, np.array([last]))[0][0, state] - src.latent(b, np.array([last]))[0][0, state]
    expected = (m.embedding[m.own[0]].sum(0) - m.embedding[m.own[1]].sum(0)).astype(np.float32)
    np.testing.assert_allclose(diff_goal, expected, atol=1e-5)  # linear in the variables: exactly E[set] - E[other]
    np.testing.assert_allclose(diff_goal, diff_early, atol=1e-5)
    # the features of the goal second differ accordingly (ResNet sees the state)
    lo, hi = BLOCKS["resnet"]
    fa, fb = src.read(a, np.array([last]))[0, lo:hi], src.read(b, np.array([last]))[0, lo:hi]
    assert np.abs(fa - fb).mean() > 0.05


def test_repeats_are_idempotent_and_shared_variables_persist(source):
    m = source.task_model("7")
    assert 8 <= m.num_vars <= 24 and len(m.shared) >= 2
    values, met = source.simulate("7", [1, 1, 2, 2])
    assert met.tolist() == [True, True, True, True]
    np.testing.assert_array_equal(values[1], values[2])  # repeating step 1 changes nothing
    np.testing.assert_array_equal(values[3], values[4])
    # a shared variable keeps the value its last writer assigned (or its initial value) to the end
    steps = [3, 1, 4, 2, 1]
    values, _ = source.simulate("7", steps)
    expected = dict(zip(m.shared.tolist(), m.shared_init.tolist()))
    for s in steps:
        expected.update(zip(*(a.tolist() for a in m.writes[s - 1])))
    assert {j: values[-1, j] for j in m.shared.tolist()} == expected
    assert sum(len(m.writes[s - 1][0]) for s in range(1, 5)) > 0  # the toy task has shared writes at all


def test_speed_sets_how_fast_the_after_state_appears():
    mid = np.array([3])  # the middle of the first step (1.0 .. 6.0), before boundary noise
    fast = StandinV2FeatureSource(TASKS, (), 0, StandinV2Parameters(speed_range=(3.0, 3.0), boundary_jitter=0.0, clock_shift=0.0))
    slow = StandinV2FeatureSource(TASKS, (), 0, StandinV2Parameters(speed_range=(0.5, 0.5), boundary_jitter=0.0, clock_shift=0.0))
    v = _video("7", "v", [1, 2])
    main = fast.task_model("7").own[0, 0]
    f, s = fast.state_values(v, mid)[0, main], slow.state_values(v, mid)[0, main]
    tau = (3.5 - 1.0) / 5.0
    assert f == pytest.approx(1 - (1 - tau) ** 3.0) and s == pytest.approx(1 - (1 - tau) ** 0.5) and f > s


# ---- preconditions from the order statistics ---------------------------------------------------------------
def test_preconditions_follow_the_order_statistics(source):
    stats = source.statistics["7"]
    assert stats.videos == 8 and stats.occurs.tolist() == [8, 8, 8, 8]
    assert stats.before[0, 1] == 7 and stats.before[1, 0] == 1 and stats.transitions[0, 1] == 7
    pre = source.preconditions["7"]
    # 1 precedes 2 in 7/8 videos (>= 0.75); 2 and 1 precede 3 always; salt (4) is first in half the videos
    assert pre == {1: (), 2: (1,), 3: (2, 1), 4: ()}
    assert source.preconditions["8"] == {1: (), 2: (1,), 3: (2, 1)}
    no_history = StandinV2FeatureSource(TASKS, (), seed=3)
    assert all(r == () for r in no_history.preconditions["7"].values())


def test_a_step_without_its_preconditions_is_weak_and_looks_different(source):
    p = source.params
    m = source.task_model("7")
    values, met = source.simulate("7", [2, 1, 2, 3])
    assert met.tolist() == [False, True, True, True]
    main2 = m.own[1, 0]
    assert values[1, main2] == p.weak_effect  # step 2 before step 1: a weak effect
    assert values[2, main2] == p.weak_effect  # ... that persists
    assert values[3, main2] == 1.0  # repeating step 2 with its precondition met completes it
    # weakness does not cascade: step 3 needs 2 and 1 performed, fully or weakly
    assert source.simulate("7", [2, 1, 3])[1].tolist() == [False, True, True]
    assert source.simulate("7", [3])[1].tolist() == [False]
    # appearance: a performance without its preconditions mixes in the step's fumble vector
    video = _video("7", "fumbler", [2, 1, 2, 3])
    assert source.met(video) == (False, True, True, True)
    calm = StandinV2FeatureSource(TASKS, _history(), seed=3, params=dataclasses.replace(p, fumble=0.0))
    look, look0 = source._video(video).appearance, calm._video(video).appearance
    np.testing.assert_allclose(look[1:], look0[1:])
    f = p.fumble
    np.testing.assert_allclose(look[0], (look0[0] + f * m.fumble[1]) / np.sqrt(1 + f * f))


def test_preconditions_never_form_a_cycle():
    vids = [_video("8", f"c{i}", pair) for i, pair in enumerate([(1, 2)] * 4 + [(2, 3)] * 4 + [(3, 1)] * 4)]
    pre = derive_preconditions(transition_statistics(vids, 3), StandinV2Parameters())
    edges = {(a, b) for b, req in pre.items() for a in req}
    assert len(edges) == 2 and edges < {(1, 2), (2, 3), (3, 1)}


# ---- wiring: config, source, cache key, curation -----------------------------------------------------------
def test_config_accepts_standin_v2_and_the_error_lists_it():
    assert build_config(CurationConfig, {"features": "standin_v2"}, "data", ignore=NON_CURATION_KEYS).features == "standin_v2"
    with pytest.raises(ConfigError, match="data.features: 'v3' is not one of 'standin', 'real', 'standin_v2'"):
        build_config(CurationConfig, {"features": "v3"}, "data", ignore=NON_CURATION_KEYS)


def test_make_feature_source_and_the_cache_key_separate_v1_and_v2():
    release = load_crosstask()
    v1_cfg, v2_cfg = CurationConfig(standin_seed=5), CurationConfig(features="standin_v2", standin_seed=5)
    v1, v2 = make_feature_source(v1_cfg, release), make_feature_source(v2_cfg, release)
    assert isinstance(v1, StandinFeatureSource) and isinstance(v2, StandinV2FeatureSource)
    assert v2.name == "standin_v2" and v2.seed == 5 and "not real" in v2.describe()
    assert v1_cfg.cache_options() != v2_cfg.cache_options()
    assert v2_cfg.cache_options()["standin_seed"] == 5  # the seed is part of v2's key too
    fp = v2.fingerprint()
    assert fp.startswith(f"standin_v2:renderer={RENDERER_VERSION}:seed=5:params={StandinV2Parameters().digest()}")
    assert fp != v1.fingerprint()
    changed = StandinV2FeatureSource(release.tasks, release.videos, seed=5, params=StandinV2Parameters(weak_effect=0.5))
    assert changed.fingerprint() != fp  # any parameter change changes the key
    assert StandinV2FeatureSource(release.tasks, (), seed=5).fingerprint() != fp  # so do the preconditions
    # preconditions on the real release: some steps require others, none requires itself
    pre = v2.preconditions
    assert sum(len(r) for t in pre.values() for r in t.values()) > 20
    assert all(b not in r for t in pre.values() for b, r in t.items())


def test_tiny_curation_end_to_end(tmp_path):
    from ddn_rl.data.dataset import ensure_curated

    root = write_toy_release(tmp_path / "release", num_tasks=2, videos_per_task=5, seed=2)
    release = load_crosstask(root)
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, features="standin_v2",
                            max_videos=6)
    source = make_feature_source(config, release)
    report = curate(release, config, 3, source, tmp_path / "out")
    assert report["features"] == "standin_v2" and "stand-in v2" in report["features_description"]
    windows = sum(report["splits"][s]["total"]["windows"] for s in report["splits"])
    assert windows > 0 and report["splits"]["train"]["total"]["windows"] > 0
    from tensordict import TensorDict

    td = TensorDict.load_memmap(tmp_path / "out" / "train")
    obs = td["observation"].numpy()
    assert obs.shape[1] == FEATURE_DIM and np.isfinite(obs).all() and (obs[:, :3072] >= 0).all()
    # the cache folders of v1 and v2 never coincide
    v2_path = ensure_curated(config, 3, tmp_path / "cache", release=release)
    v1_path = ensure_curated(config.replace(features="standin"), 3, tmp_path / "cache", release=release)
    assert v2_path != v1_path and v2_path.name.startswith("standin_v2-T3-") and v1_path.name.startswith("standin-T3-")
