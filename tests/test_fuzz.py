"""Fuzz suite (hypothesis): every generated input ends in a result or one of the project's own errors.

Inputs: annotation CSVs, task files, video lists and split files; ``.npy`` feature files; the ``optim``
and ``data`` configs (:func:`~ddn_rl.training.resolve_optim`, ``build_config(CurationConfig, ...)``);
checkpoints (random bytes, flipped bytes, cut files). Never another exception, never a multi-line message,
never a hang (each case runs under a watchdog). The number of cases is ``DDN_RL_FUZZ_EXAMPLES`` per test
(tests/conftest.py); every case run is counted and the counts are printed at the end of the module
(``pytest -s``), which is where docs/reliability.md's figures come from.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ddn_rl.data.annotations import AnnotationError, CrossTaskRelease, Task, parse_annotation, parse_tasks, parse_video_list  # noqa: E402
from ddn_rl.data.cache import CacheIntegrityError  # noqa: E402
from ddn_rl.data.curation import NON_CURATION_KEYS, ConfigError, CurationConfig  # noqa: E402
from ddn_rl.utils.config import build_config  # noqa: E402
from ddn_rl.data.features import FeatureError, NpyFeatureSource  # noqa: E402
from ddn_rl.training import resolve_optim  # noqa: E402
from ddn_rl.training.checkpoint import CheckpointError, load_checkpoint, load_system  # noqa: E402
from ddn_rl.training.rundir import RunDirError  # noqa: E402
from ddn_rl.utils.io import DiskSpaceError  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")  # torch, on fuzzed pickles

#: the project's own error types (each a ValueError, OSError or RuntimeError subclass with a one-line message)
PROJECT_ERRORS = (AnnotationError, FeatureError, ConfigError, CheckpointError, CacheIntegrityError, RunDirError,
                  DiskSpaceError)
#: seconds one case may take before it counts as a hang
HANG_S = 30
CASES: Counter = Counter()  # target -> cases run
OUTCOMES: Counter = Counter()  # (target, "ok" | error type) -> cases

if os.environ.get("DDN_RL_FUZZ_SEED"):
    _seed = hypothesis.seed(int(os.environ["DDN_RL_FUZZ_SEED"]))
else:
    def _seed(test):
        return test


@contextlib.contextmanager
def watchdog(seconds: float = HANG_S):
    def hang(signum, frame):
        raise TimeoutError(f"fuzz case still running after {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, hang)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(target: str, call):
    """Run ``call()``: its result, or None for one of the project's errors (one line); anything else fails."""
    CASES[target] += 1
    with watchdog():
        try:
            result = call()
        except PROJECT_ERRORS as err:
            assert "\n" not in str(err), f"multi-line message: {err}"
            OUTCOMES[target, type(err).__name__] += 1
            return None
    OUTCOMES[target, "ok"] += 1
    return result


@pytest.fixture(scope="module")
def workdir():
    with tempfile.TemporaryDirectory() as folder:
        yield Path(folder)


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    lines = [f"  {target}: {n} cases, " + ", ".join(f"{kind} {count}" for (t, kind), count in sorted(OUTCOMES.items()) if t == target)
             for target, n in sorted(CASES.items())]
    print(f"\nfuzz cases run: {sum(CASES.values())}\n" + "\n".join(lines))


# ---- text and CSV inputs ------------------------------------------------------------------------------------
_CELL = st.one_of(st.integers(-3, 12).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.text(max_size=6), st.sampled_from(["", " ", '"', '""', "1e999", "-0", "nan", "1,2", "\r", "9" * 5000]))
_ROWS = st.lists(st.lists(_CELL, min_size=0, max_size=5), max_size=12).map(
    lambda rows: "\n".join(",".join(row) for row in rows))
_SPECIAL = st.sampled_from([b"", b"\xff\xfe", b"\x00", b"\xe9t\xe9", "\u2028".encode(), b'"unterminated', b"\r\r\n",
                            b'1,"' + b"9" * 131_073 + b'",2\n'])


_SEGMENTS = st.lists(st.tuples(st.integers(0, 5), st.floats(-1, 200, allow_nan=False), st.floats(0, 30, allow_nan=False)),
                     min_size=1, max_size=8).map(
    lambda rows: "\n".join(f"{step},{start:.2f},{start + length:.2f}" for step, start, length in rows))
_VIDEO_ROWS = st.lists(st.tuples(st.sampled_from(["7", "10001", "x", ""]), st.text(max_size=6), st.text(max_size=6)),
                       min_size=1, max_size=6).map(lambda rows: "\n".join(",".join(r) for r in rows))


def _csv_bytes():
    return st.one_of(
        st.binary(max_size=400),
        _SEGMENTS.map(str.encode),
        _VIDEO_ROWS.map(lambda text: text.encode("utf-8", "surrogatepass")),
        st.tuples(_SEGMENTS, _SPECIAL, st.integers(0, 100)).map(
            lambda t: t[0].encode()[: t[2]] + t[1] + t[0].encode()[t[2]:]),
        _ROWS.map(lambda text: text.encode("utf-8", "surrogatepass")),
        st.tuples(_ROWS, _SPECIAL, st.integers(0, 400)).map(
            lambda t: t[0].encode("utf-8", "surrogatepass")[: t[2]] + t[1] + t[0].encode("utf-8", "surrogatepass")[t[2]:]),
    )


TASK = Task(id="7", name="toy", steps=("a", "b", "c", "d"))


@_seed
@given(data=_csv_bytes())
def test_fuzz_annotation_csv(workdir, data):
    path = workdir / "7_vid.csv"
    path.write_bytes(data)
    segments = outcome("annotation csv", lambda: parse_annotation(path, TASK))
    if segments is not None:
        assert segments and all(1 <= s.step <= 4 and 0 <= s.start <= s.end for s in segments)


@_seed
@given(data=_csv_bytes())
def test_fuzz_video_list(workdir, data):
    path = workdir / "videos.csv"
    path.write_bytes(data)
    rows = outcome("video list", lambda: parse_video_list(path))
    if rows is not None:
        assert all(len(r) == 3 and r[0].isdigit() for r in rows)


_LINE = st.one_of(st.text(max_size=20), st.integers(-2, 9).map(str), st.sampled_from(["", "a,b,c", "a,,b", " ", "12345"]))


@_seed
@given(blocks=st.lists(st.lists(_LINE, min_size=0, max_size=7), max_size=5), special=_SPECIAL, structured=st.booleans())
def test_fuzz_task_file(workdir, blocks, special, structured):
    if structured:  # mostly-valid blocks: id, name, url, #steps, steps
        text = "\n\n".join("\n".join([str(100 + i), *b[:1], "http://x", str(len(b)), ",".join(b)]) for i, b in enumerate(blocks))
    else:
        text = "\n".join("\n".join(b) for b in blocks)
    path = workdir / "tasks_primary.txt"
    path.write_bytes(text.encode("utf-8", "surrogatepass") + special)
    tasks = outcome("task file", lambda: parse_tasks(path))
    if tasks is not None:
        assert all(t.id.isdigit() and t.num_steps == len(t.steps) for t in tasks.values())


_JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
                     lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                     max_leaves=12)


@_seed
@given(value=st.one_of(_JSON, st.fixed_dictionaries({"train": _JSON, "test": _JSON})), raw=st.booleans(), junk=st.binary(max_size=40))
def test_fuzz_split_file(workdir, value, raw, junk):
    path = workdir / "pdpp.json"
    path.write_bytes(junk if raw else json.dumps(value).encode())
    release = CrossTaskRelease(workdir, {}, {}, [], [], [], {}, split_files={"pdpp": path})
    outcome("split file", lambda: release.split_lists("pdpp"))


# ---- feature files ------------------------------------------------------------------------------------------
def _npy_bytes():
    header = st.fixed_dictionaries({
        "descr": st.sampled_from(["<f4", ">f4", "<f8", "<i4", "|u1", "|O", "<f2", "V8", "<c8"]),
        "fortran_order": st.booleans(),
        "shape": st.lists(st.integers(0, 3300), min_size=0, max_size=3).map(tuple),
    })

    def encode(h, body, cut):
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, h)
        data = buf.getvalue() + body
        return data[:cut] if cut is not None else data

    return st.one_of(
        st.binary(max_size=300),
        st.builds(encode, header, st.binary(max_size=2000), st.one_of(st.none(), st.integers(0, 200))),
    )


def _valid_npy(rows: int, values: list[float], cut: int | None, flips: list[tuple[int, int]]) -> bytes:
    arr = np.zeros((rows, 3200), dtype=np.float32)
    arr.flat[: len(values)] = values
    buf = io.BytesIO()
    np.save(buf, arr)
    data = bytearray(buf.getvalue())
    for at, xor in flips:
        data[at % len(data)] ^= xor
    return bytes(data[:cut] if cut is not None else data)


@_seed
@given(data=st.one_of(_npy_bytes(), st.builds(_valid_npy, st.integers(0, 4), st.lists(st.floats(width=32), max_size=8),
                                              st.one_of(st.none(), st.integers(0, 60000)),
                                              st.lists(st.tuples(st.integers(0, 200), st.integers(1, 255)), max_size=3))),
       seconds=st.lists(st.integers(-2, 6), max_size=4))
def test_fuzz_feature_file(workdir, data, seconds):
    from ddn_rl.data.annotations import Segment, VideoAnnotation

    folder = workdir / "features" / "crosstask_features"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vid.npy").write_bytes(data)
    source = NpyFeatureSource(workdir / "features")  # a new source: nothing cached from the last case
    video = VideoAnnotation("7", "vid", (Segment(1, 0.0, 1.0),))
    n = outcome("feature file", lambda: source.num_seconds(video))
    if n is not None:
        rows = outcome("feature file rows", lambda: source.read(video, np.array(seconds, dtype=np.int64)))
        if rows is not None:
            assert rows.shape == (len(seconds), 3200) and rows.dtype == np.float32 and np.isfinite(rows).all()


# ---- configs ------------------------------------------------------------------------------------------------
_VALUE = st.one_of(st.none(), st.booleans(), st.integers(-3, 300), st.integers(), st.floats(),
                   st.text(max_size=8), st.lists(st.one_of(st.floats(), st.integers(-2, 2), st.text(max_size=4)), max_size=3))


_VALID_OPTIM = st.fixed_dictionaries({}, optional={
    "name": st.sampled_from(["adam", "adamw", "sgd"]), "lr": st.floats(1e-6, 1.0), "weight_decay": st.floats(0, 1),
    "betas": st.lists(st.floats(0, 0.9999), min_size=2, max_size=2), "epochs": st.integers(0, 5),
    "grad_clip": st.one_of(st.none(), st.floats(0.1, 10)), "val_every": st.integers(1, 3),
    "selection": st.sampled_from([["success_rate"], "-loss", [], "bogus"]),
    "scheduler": st.fixed_dictionaries({}, optional={"name": st.sampled_from(["plateau", "none"]), "factor": st.floats(0.01, 0.99),
                                                     "patience": st.integers(0, 5), "min_lr": st.floats(0, 1e-3)}),
})


@_seed
@given(optim=st.one_of(
    _VALID_OPTIM,
    st.dictionaries(st.sampled_from(["name", "lr", "weight_decay", "betas", "epochs", "steps_per_epoch", "grad_clip",
                                     "early_stopping", "val_every", "val_batch_size", "selection", "find_unused_parameters",
                                     "lr_rate"]), _VALUE, max_size=6),
    st.fixed_dictionaries({"scheduler": st.one_of(_VALUE, st.dictionaries(
        st.sampled_from(["name", "factor", "patience", "min_lr", "fctr"]), _VALUE, max_size=4))}),
    _VALUE))
def test_fuzz_optim_config(optim):
    cfg = outcome("optim config", lambda: resolve_optim(optim))
    if cfg is not None:
        import torch

        assert 0 < cfg["lr"] < float("inf") and 0 < cfg["scheduler"]["factor"] < 1
        from ddn_rl.training.optim import make_optimizer, make_scheduler

        opt = make_optimizer([torch.nn.Parameter(torch.zeros(2))], cfg)  # what training builds from it
        make_scheduler(opt, cfg)


_DATA_KEYS = ["split", "split_seed", "val_fraction", "vocabulary", "time_rounding", "observation", "frames", "anchor",
              "reduce", "short_video", "features", "features_root", "standin_seed", "missing_features", "keep_frames",
              "video_fraction", "max_videos", "segment_order", "annotations_root", "cache_root", "bogus"]
_DATA_VALUE = st.one_of(_VALUE, st.sampled_from(["pdpp", "plate", "random", "custom", "inside", "center", "outside", "mean",
                                                 "max", "concat", "drop", "pad", "standin", "real", "skip", "error", "file",
                                                 "time", "round", "floor", 105, 133, 0.5, 3]))


_VALID_DATA = st.fixed_dictionaries({}, optional={
    "split": st.sampled_from(["pdpp", "plate", "random"]), "vocabulary": st.sampled_from([105, 133]),
    "val_fraction": st.floats(0, 0.99), "video_fraction": st.floats(0.01, 1), "max_videos": st.one_of(st.none(), st.integers(1, 50)),
    "short_video": st.sampled_from(["drop", "pad"]), "keep_frames": st.booleans(), "standin_seed": st.integers(0, 9),
    "observation": st.sampled_from(["custom", "pdpp", "schema"]), "frames": st.integers(0, 4),
    "anchor": st.sampled_from(["inside", "center", "outside", None]), "reduce": st.sampled_from(["mean", "max", "concat", None]),
})


@_seed
@given(data=st.one_of(st.dictionaries(st.sampled_from(_DATA_KEYS), _DATA_VALUE, max_size=8), _VALID_DATA, _VALUE))
def test_fuzz_data_config(data):
    config = outcome("data config", lambda: build_config(CurationConfig, data, "data", ignore=NON_CURATION_KEYS))
    if config is not None:
        assert config.window().obs_dim >= 3200 and isinstance(config.cache_options(), dict)


# ---- checkpoints --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint_bytes(workdir):
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system
    from ddn_rl.training.synthetic import SyntheticWindows

    import torch

    torch.manual_seed(0)
    system = build_system("ddn", 6, 4, 2, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8, "planner": {"beam_width": 2}})
    train = SyntheticWindows(num_windows=8, horizon=2, obs_dim=6, num_actions=4, batch_size=8)
    val = SyntheticWindows(num_windows=4, horizon=2, obs_dim=6, num_actions=4, split="val")
    result = train_system(system, train, val, {"epochs": 1, "lr": 1e-3}, workdir / "run", progress=False)
    return result.last_checkpoint.read_bytes()


@_seed
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=6),
       cut=st.one_of(st.none(), st.floats(0, 1)), prefix=st.binary(max_size=8), random=st.one_of(st.none(), st.binary(max_size=200)))
def test_fuzz_checkpoint(workdir, checkpoint_bytes, flips, cut, prefix, random):
    data = bytearray(checkpoint_bytes)
    for where, xor in flips:
        data[int(where * len(data))] ^= xor
    if cut is not None:
        data = data[: int(cut * len(data))]
    data = bytes(random) if random is not None else prefix + bytes(data)
    path = workdir / "fuzzed.pt"
    path.write_bytes(data)
    payload = outcome("checkpoint", lambda: load_checkpoint(path))
    if payload is not None:
        system = outcome("checkpoint system", lambda: load_system(path, payload=payload))
        if system is not None and not flips and cut is None and not prefix:
            assert system.system_name == "ddn"
