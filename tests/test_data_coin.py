"""COIN (``data=coin``): COIN.json's layout and quirks, the peers' split files, stand-in curation, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ddn_rl.data.annotations import AnnotationError
from ddn_rl.data.coin import load_coin, parse_coin_database
from ddn_rl.data.curation import (NON_CURATION_KEYS, ConfigError, CurationConfig, Vocabulary, count_windows, describe_protocol,
                                  describe_windows)
from ddn_rl.utils.config import build_config
from ddn_rl.data.releases import load_release
from ddn_rl.data.toy import write_toy_coin

REPO = Path(__file__).resolve().parents[1]


def _compose(name: str, *overrides: str) -> CurationConfig:
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return build_config(CurationConfig, compose(config_name="curate", overrides=[f"data={name}", *overrides]).data, "data", ignore=NON_CURATION_KEYS)


@pytest.fixture
def coin_root(tmp_path):
    return write_toy_coin(tmp_path / "coin", num_tasks=3, videos_per_task=6, seed=1)


def _entries(root):
    return json.loads((root / "COIN.json").read_text())["database"]


def test_tasks_steps_and_segments_follow_coin_json(coin_root):
    release = load_coin(coin_root)
    db = _entries(coin_root)
    annotated = {v: e for v, e in db.items() if e["annotation"]}
    assert release.dataset == "coin" and len(release.videos) == len(annotated)
    assert release.notes == {"videos_without_segments": 1}  # the entry with an empty annotation list
    assert list(release.tasks) == sorted(release.tasks, key=int)  # tasks in recipe_type order
    for video in release.videos:
        entry = annotated[video.vid]
        task = release.tasks[video.task]
        assert video.task == str(entry["recipe_type"]) and task.name == entry["class"]
        rows = video.segments_in("file")
        assert [(s.start, s.end) for s in rows] == [tuple(a["segment"]) for a in entry["annotation"]]  # float seconds kept
        assert [task.steps[s.step - 1] for s in rows] == [a["label"] for a in entry["annotation"]]
    # a task's steps are its step ids in increasing order; the 778-kind vocabulary is COIN's id - 1
    vocab = Vocabulary.build(release, 778)
    for entry in annotated.values():
        video = next(v for v in release.videos if v.vid in annotated and annotated[v.vid] is entry)
        ids = [vocab.ids[(video.task, s.step)] for s in video.segments_in("file")]
        assert ids == [int(a["id"]) - 1 for a in entry["annotation"]]
    assert vocab.size == max(int(a["id"]) for e in annotated.values() for a in e["annotation"])


def test_quirks_float_seconds_overlaps_and_one_step_videos(coin_root):
    release = load_coin(coin_root)
    assert any(s.start != int(s.start) for v in release.videos for s in v.segments)
    assert any(a.end > b.start for v in release.videos for a, b in zip(v.segments, v.segments[1:]))  # overlapping steps
    one_step = [v for v in release.videos if len(v.segments) == 1]
    assert one_step
    config = CurationConfig(dataset="coin", annotations_root=str(coin_root), vocabulary=778, split="official")
    dropped = count_windows(release, config, 2)
    padded = count_windows(release, config.replace(short_video="pad"), 2)
    assert padded["train+val"] + padded["test"] - dropped["train+val"] - dropped["test"] == len(one_step)
    rows = describe_windows(release, config.replace(short_video="pad"), 2, "train")
    one = {v.vid for v in one_step}
    assert any(r["video"] in one and r["segments"] == [0, 0] for r in rows)  # padded with its first (only) step
    # floor start / ceil end (default) against int() (SCHEMA's time_rounding=floor)
    video = next(v for v in release.videos if any(s.end != int(s.end) for s in v.segments))
    rows = {r["video"]: r for r in describe_windows(release, config.replace(time_rounding="floor", split="random"), 1, "test")
            + describe_windows(release, config.replace(time_rounding="floor", split="random"), 1, "train")
            + describe_windows(release, config.replace(time_rounding="floor", split="random"), 1, "val")
            if r["segments"] == [0]}
    seg = video.segments[0]
    assert rows[video.vid]["seconds"] == [[int(np.floor(seg.start)), int(np.floor(seg.end))]]


def test_splits_official_pdpp_and_p3iv(coin_root):
    release = load_coin(coin_root)
    db = _entries(coin_root)
    official = release.split_lists("official")
    assert {v for _, v in official["test"]} == {v for v, e in db.items() if e["subset"] == "testing" and e["annotation"]}
    pdpp = release.split_lists("pdpp")
    listed = [next(iter(item)) for item in json.loads((coin_root / "coin_test_30.json").read_text())]
    assert [v for _, v in pdpp["test"]] == listed
    p3iv = release.split_lists("p3iv")
    assert set(p3iv["test"]) == set(official["test"])  # the toy P3IV lists are COIN's subsets
    for split in ("official", "pdpp", "p3iv", "random"):
        config = CurationConfig(dataset="coin", annotations_root=str(coin_root), vocabulary=778, split=split)
        counts = count_windows(release, config, 3)
        assert counts["test"] > 0 and counts["train"] > 0, split
    # the split files are looked for in data.split_root, apart from COIN.json
    elsewhere = coin_root.parent / "lists"
    elsewhere.mkdir()
    for name in ("coin_train_70.json", "coin_test_30.json"):
        (coin_root / name).rename(elsewhere / name)
    with pytest.raises(AnnotationError, match=r"no split files for 'pdpp' of coin \(looked for coin_train_70.json"):
        load_coin(coin_root).split_lists("pdpp")
    assert load_coin(coin_root, split_root=elsewhere).split_lists("pdpp") == pdpp


def test_presets_compose_and_refuse_what_coin_lacks(coin_root, monkeypatch):
    monkeypatch.delenv("COIN_ROOT", raising=False)
    with pytest.raises(ConfigError, match=r"data.annotations_root: required for dataset 'coin'.*COIN.json"):
        _compose("coin")
    monkeypatch.setenv("COIN_ROOT", str(coin_root))
    coin, pdpp, schema = _compose("coin"), _compose("coin_pdpp"), _compose("coin_schema")
    assert (coin.dataset, coin.split, coin.vocabulary, coin.annotations_root) == ("coin", "official", 778, str(coin_root))
    assert (pdpp.split, pdpp.segment_order, pdpp.short_video, pdpp.observation) == ("pdpp", "file", "pad", "pdpp_release")
    assert (schema.split, schema.time_rounding, schema.segment_order, schema.observation) == ("p3iv", "floor", "file", "schema")
    assert describe_protocol(schema)["split"].startswith("COIN, p3iv")
    with pytest.raises(ConfigError, match=r"data.vocabulary: 105 is not one of 778 for dataset 'coin'"):
        CurationConfig(dataset="coin", annotations_root=str(coin_root))
    with pytest.raises(ConfigError, match=r"data.split: 'plate' is not one of 'official', 'pdpp', 'p3iv', 'random'"):
        _compose("coin", "data.split=plate")
    with pytest.raises(ConfigError, match=r"data.features: 'real' reads CrossTask's"):
        _compose("coin", "data.features=real", "data.features_root=/x")
    assert load_release(coin).dataset == "coin"


def test_a_crosstask_config_keeps_its_cache_key_options():
    opts = CurationConfig().cache_options()
    assert not {"dataset", "split_root", "feature_dim"} & set(opts)  # keys written before COIN/NIV existed still hold
    assert CurationConfig(dataset="coin", annotations_root="/x", vocabulary=778, split="official").cache_options()["dataset"] == "coin"


def _cut(path: Path, at: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * at)])


@pytest.mark.parametrize("at", [0.0, 0.01, 0.3, 0.5, 0.77, 0.999])
def test_a_truncated_coin_json_is_one_line_naming_the_file(coin_root, at):
    path = coin_root / "COIN.json"
    _cut(path, at)
    with pytest.raises(AnnotationError) as err:
        load_coin(coin_root)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{path}:") and ("not valid JSON" in text), text
    if at > 0:
        assert "truncated" in text


def _with_entry(root: Path, change) -> Path:
    path = root / "COIN.json"
    data = json.loads(path.read_text())
    change(data["database"])
    path.write_text(json.dumps(data))
    return path


def _first(db):
    return next(e for e in db.values() if len(e["annotation"]) > 1)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda db: db.clear() or db.update({"a": []}), r"database\['a'\]: expected an object"),
        (lambda db: _first(db).update(recipe_type="soup"), r"\.recipe_type: expected the task's integer id, got 'soup'"),
        (lambda db: _first(db).update(subset="validation"), r"\.subset: 'validation' is not one of 'training', 'testing'"),
        (lambda db: _first(db).update(annotation={"id": 1}), r"\.annotation: expected a list of segments"),
        (lambda db: _first(db)["annotation"][1].update(segment=[3.5]), r"\.annotation\[1\]\.segment: expected \[start, end\]"),
        (lambda db: _first(db)["annotation"][1].update(segment=[9.0, 2.5]), r"expected 0 <= start <= end, got \[9.0, 2.5\]"),
        (lambda db: _first(db)["annotation"][1].update(segment=[-1.0, 2.5]), r"expected 0 <= start <= end"),
        (lambda db: _first(db)["annotation"][1].update(segment=["1", 2]), r"expected \[start, end\] in seconds"),
        (lambda db: _first(db)["annotation"][0].update(id="x7"), r"\.annotation\[0\]\.id: expected a step id >= 1, got 'x7'"),
        (lambda db: _first(db)["annotation"][0].update(label=""), r"\.annotation\[0\]\.label: expected the step's name"),
        (lambda db: _first(db)["annotation"][0].update(label="another name"), r"step \d+ is '[^']+' here and '[^']+' in video"),
        (lambda db: _first(db).update(recipe_type=_first(db)["recipe_type"] + 1000, **{"class": "Other"}),
         r"belongs to task \d+ .*COIN's steps are task-specific"),
        (lambda db: _first(db).update(**{"class": "Renamed"}), r"\.class: '\w+', but task \d+ is '\w+' in video '[^']+'"),
    ],
)
def test_malformed_entries_name_the_file_and_key(coin_root, change, message):
    path = _with_entry(coin_root, change)
    with pytest.raises(AnnotationError, match=message) as err:
        load_coin(coin_root)
    assert "\n" not in str(err.value) and str(err.value).startswith(str(path))


def test_non_finite_times_and_other_layouts_are_refused(coin_root, tmp_path):
    path = _with_entry(coin_root, lambda db: _first(db)["annotation"][0].update(segment=[float("nan"), 1.0]))
    assert "NaN" in path.read_text()  # Python's json writes (and reads) NaN
    with pytest.raises(AnnotationError, match=r"\.annotation\[0\]\.segment: times must be finite"):
        load_coin(coin_root)
    path.write_text(json.dumps([{"vid": {}}]))
    with pytest.raises(AnnotationError, match=r"expected \{\"database\": .*got list"):
        load_coin(coin_root)
    path.write_text(json.dumps({"database": {}}))
    with pytest.raises(AnnotationError, match="no annotated video"):
        load_coin(coin_root)
    with pytest.raises(AnnotationError, match=r"no COIN.json here"):
        load_coin(tmp_path / "empty")
    path.write_bytes(b'{"database": {"\xff": 1}}')
    with pytest.raises(AnnotationError, match=r"COIN.json:1: not UTF-8 text"):
        parse_coin_database(path)


def test_a_malformed_split_file_names_it(coin_root):
    bad = coin_root / "coin_test_30.json"
    bad.write_text(json.dumps({"not": "a list"}))
    with pytest.raises(AnnotationError, match=r"coin_test_30.json: expected a list of \{<video id>: <COIN entry>\}"):
        load_coin(coin_root).split_lists("pdpp")
    bad.write_text(json.dumps([{"a": {"recipe_type": 7}, "b": {}}]))
    with pytest.raises(AnnotationError, match=r"coin_test_30.json: item 0: expected \{<video id>: <COIN entry>\} with one key"):
        load_coin(coin_root).split_lists("pdpp")
    train = json.loads((coin_root / "coin_train_70.json").read_text())
    bad.write_text(json.dumps(train[:1]))
    with pytest.raises(AnnotationError, match=r"1 videos are in both train and test"):
        load_coin(coin_root).split_lists("pdpp")
    _cut(bad, 0.5)
    with pytest.raises(AnnotationError, match=r"coin_test_30.json:1:\d+: not valid JSON"):
        load_coin(coin_root).split_lists("pdpp")


def test_p3ivs_own_split_pickles_and_the_coin_p3iv_preset(coin_root, tmp_path, monkeypatch):
    """P3IV's train_split.pickle / test_split.pickle (pickled lists of YouTube ids) give split 'p3iv' as SCHEMA's
    json copies do; data=coin_p3iv is P3IV's COIN rule: int() times, list order, videos of more than T steps."""
    import os
    import pickle

    lists = tmp_path / "p3iv_lists"
    lists.mkdir()
    json_lists = load_coin(coin_root).split_lists("p3iv")
    for name, part in (("train_split.pickle", "train"), ("test_split.pickle", "test")):
        (lists / name).write_bytes(pickle.dumps([vid for _, vid in json_lists[part]] + (["gone1"] if part == "test" else [])))
    release = load_coin(coin_root, split_root=lists)
    assert release.split_files["p3iv"][0].name == "train_split.pickle"
    assert {k: [e for e in v if e[1] != "gone1"] for k, v in release.split_lists("p3iv").items()} == json_lists
    monkeypatch.setenv("COIN_ROOT", str(coin_root))
    config = _compose("coin_p3iv", f"data.split_root={lists}")
    assert (config.split, config.time_rounding, config.segment_order, config.short_video, config.observation) == (
        "p3iv", "floor", "file", "drop_at_most_t", "p3iv")
    windows = [w for s in ("train", "val", "test") for w in describe_windows(release, config, 2, s)]
    lengths = {v.vid: len(v.segments) for v in release.videos}
    assert windows and all(lengths[w["video"]] > 2 for w in windows)
    assert len(windows) == sum(n - 1 for n in lengths.values() if n > 2)
    # bad input: a pickle that would run code, a cut one, one that is not a list of ids
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.mkdir, (str(marker),))

    bad = lists / "test_split.pickle"
    for data, message in ((pickle.dumps([Payload()]), "not P3IV's COIN split pickle of plain values: refused to load"),
                          (pickle.dumps(["a", "b"])[:-2], "not P3IV's COIN split pickle of plain values"),
                          (pickle.dumps({"a": 1}), r"expected a list of YouTube ids \(P3IV's COIN split\)")):
        bad.write_bytes(data)
        with pytest.raises(AnnotationError, match=r"test_split.pickle: " + message):
            load_coin(coin_root, split_root=lists).split_lists("p3iv")
    assert not marker.exists()


def test_a_missing_class_names_both_videos(coin_root):
    path = coin_root / "COIN.json"
    data = json.loads(path.read_text())
    first, second = [vid for vid, e in data["database"].items() if e["recipe_type"] == data["database"][next(iter(data["database"]))]["recipe_type"]][:2]
    del data["database"][first]["class"]  # the task's id stands for its name there, its class elsewhere
    path.write_text(json.dumps(data))
    with pytest.raises(AnnotationError, match=rf"database\['{second}'\]\.class: .* in video '{first}' \(no 'class' key in video '{first}'"):
        load_coin(coin_root)


@pytest.mark.parametrize("database, says", [([], 'got a list under "database"'), ("x", 'got a str under "database"')])
def test_a_database_that_is_not_an_object_says_what_it_holds(coin_root, database, says):
    path = coin_root / "COIN.json"
    path.write_text(json.dumps({"database": database}))
    with pytest.raises(AnnotationError, match=says) as err:
        load_coin(coin_root)
    assert str(err.value).startswith(f"{path}: ")
