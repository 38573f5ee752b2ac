"""Fuzz the COIN, NIV and S3D readers (hypothesis, as tests/test_fuzz.py): every input ends in a result or one
line of the project's own errors, never another exception, never code run from a pickle."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from test_fuzz import _JSON, _csv_bytes, _seed, outcome, workdir  # noqa: E402,F401  (the fixture is used by name)

from ddn_rl.data.annotations import Segment, VideoAnnotation  # noqa: E402
from ddn_rl.data.coin import parse_coin_database, read_coin_list  # noqa: E402
from ddn_rl.data.niv import parse_niv_csv, parse_task_file, read_p3iv_split  # noqa: E402
from ddn_rl.data.s3d import S3DFeatureSource  # noqa: E402

_SEGMENT = st.fixed_dictionaries({"id": st.one_of(st.integers(-1, 9), st.sampled_from(["3", "x", "", "07"]), _JSON),
                                  "segment": st.one_of(st.lists(st.one_of(st.floats(-5, 50), st.integers(0, 9), _JSON),
                                                                max_size=3), _JSON),
                                  "label": st.one_of(st.sampled_from(["pour", "stir", ""]), _JSON)})
_ENTRY = st.fixed_dictionaries({"recipe_type": st.one_of(st.integers(0, 3), st.sampled_from(["1", "a"]), _JSON),
                                "class": st.one_of(st.sampled_from(["A", "B"]), _JSON),
                                "subset": st.one_of(st.sampled_from(["training", "testing", "val"]), _JSON),
                                "annotation": st.one_of(st.lists(_SEGMENT, max_size=3), _JSON)})


@_seed
@given(db=st.dictionaries(st.text(max_size=4), _ENTRY, max_size=3), wrap=st.booleans(), cut=st.one_of(st.none(), st.integers(0, 300)))
def test_fuzz_coin_json(workdir, db, wrap, cut):
    data = json.dumps({"database": db} if wrap else db).encode()
    path = workdir / "COIN.json"
    path.write_bytes(data[:cut] if cut is not None else data)
    parsed = outcome("COIN.json", lambda: parse_coin_database(path))
    if parsed is not None:
        tasks, videos, action_map, _, _ = parsed
        assert all(0 <= s.start <= s.end and 1 <= s.step <= tasks[v.task].num_steps for v in videos for s in v.segments)
    path.write_bytes(data[:cut] if cut is not None else data)
    outcome("COIN split file", lambda: read_coin_list(path))


@_seed
@given(data=_csv_bytes(), names=st.lists(st.sampled_from(["JACK UP", "jack  up", "", "Ω", "a,b"]), max_size=4))
def test_fuzz_niv_csv_and_task_file(workdir, data, names):
    path = workdir / "jump_car_0001.csv"
    path.write_bytes(data)
    rows = outcome("NIV csv", lambda: parse_niv_csv(path))
    if rows is not None:
        assert all(name and 0 <= start <= end for name, start, end in rows)
    task_file = workdir / "niv_task.json"
    task_file.write_text(json.dumps({"jump car": names}) if names else data.decode("latin-1"))
    outcome("NIV task file", lambda: parse_task_file(task_file))


class _Payload:  # a pickle that would create a file if it were ever run
    def __reduce__(self):
        import os

        return (os.mkdir, ("/tmp/ddn_rl_fuzz_must_not_exist",))


_PICKLED = st.one_of(
    st.binary(max_size=300),
    _JSON.map(pickle.dumps),
    st.builds(lambda rows, dim, proto: pickle.dumps({"frames_features": np.ones((rows, dim), np.float32)}, protocol=proto),
              st.integers(0, 4), st.sampled_from([0, 3, 512, 513]), st.integers(2, 5)),
    st.just(pickle.dumps({"frames_features": _Payload()})),
)


@_seed
@given(data=st.tuples(_PICKLED, st.one_of(st.none(), st.integers(0, 400))).map(lambda t: t[0][: t[1]] if t[1] is not None else t[0]),
       seconds=st.lists(st.integers(-2, 6), max_size=4))
def test_fuzz_s3d_file_and_p3iv_split(workdir, data, seconds):
    folder = workdir / "s3d" / "processed_data"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "7_vid.npy").write_bytes(data)
    source = S3DFeatureSource(workdir / "s3d")
    video = VideoAnnotation("7", "vid", (Segment(1, 0.0, 1.0),))
    if outcome("S3D file", lambda: source.num_seconds(video)) is not None:
        rows = outcome("S3D file rows", lambda: source.read(video, np.array(seconds, dtype=np.int64)))
        if rows is not None:
            assert rows.shape == (len(seconds), 512) and np.isfinite(rows).all()
    split = workdir / "niv_t3_datasplit.pth"
    split.write_bytes(data)
    outcome("P3IV split pickle", lambda: read_p3iv_split(split))
    from pathlib import Path

    assert not Path("/tmp/ddn_rl_fuzz_must_not_exist").exists()
