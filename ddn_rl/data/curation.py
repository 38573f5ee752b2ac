"""Curation of annotated videos (CrossTask, COIN, NIV) into procedure-planning trajectories: every protocol option, named.

A planning *window* is ``T`` consecutive annotated steps of one video. Curation stores each kept
video's step sequence **once**, as a trajectory of rows ``k = 0 … n-1`` (``observation`` = the
features before step ``k``, ``("next", "observation")`` = after it, ``action``, ``task``, ``episode``),
and lists the first row of every window; the dataset cuts windows as slices of that storage.

:class:`CurationConfig` holds every choice peers disagree on (DESIGN §2), each with a documented
default (``docs/data.md``): the split, the validation carve-out, the vocabulary, time rounding, the
observation window, short videos, the feature source, missing features. :func:`curate` writes the
trajectories of all splits as memory-mapped TensorDicts and returns the report (videos and windows
kept, dropped, padded or clipped per split and task, and why).

Examples:
    >>> from ddn_rl.utils.config import build_config
    >>> config = build_config(CurationConfig, {"split": "random", "vocabulary": 133}, "data")
    >>> config.window()
    ObservationWindow(frames=3, anchor='inside', reduce='mean')
    >>> config.obs_dim
    3200
    >>> build_config(CurationConfig, {"split": "foo"}, "data")
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: data.split: 'foo' is not one of 'pdpp', 'plate', 'random', 'p3iv'
    >>> build_config(CurationConfig, {"vocabullary": 133}, "data")
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: data.vocabullary: unknown key; known keys are ['anchor', ...]
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import logging
import math
import os
import re
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ddn_rl.utils.config import ConfigError

from ._blas import single_threaded_blas
from .annotations import CrossTaskRelease, VideoAnnotation
from .features import FEATURE_DIM, FeatureSource, MissingFeaturesError

logger = logging.getLogger(__name__)

#: Bumped whenever curation logic changes what is stored (part of the cache key).
CURATION_VERSION = 1
SPLITS = ("train", "val", "test")
#: Fraction of videos (per task) that goes to test in the seeded ``random`` split.
RANDOM_TEST_FRACTION = 0.3


@dataclass(frozen=True)
class ObservationWindow:
    """Which seconds make an observation and how they are reduced to one vector.

    ``anchor``: ``'inside'`` — before-observation = the ``frames`` seconds from the step's start,
    after-observation = the last ``frames`` seconds before its (rounded) end, ``[end - frames, end - 1]``;
    ``'pdpp'`` — PDPP's release: the same before-observation, after-observation ``[end - frames + 1, end]``
    (it ends *at* the rounded end second), and a window that would leave the video is shifted inside it
    (PDPP's ``curate_dataset``) instead of clamped second by second; ``'center'`` — centred on
    the start / end boundary (SCHEMA's ±1 s for ``frames=3``); ``'p3iv'`` — centred as ``'center'``, and a
    window that would run past the video's end is shifted back inside it (P3IV's ``min(second, n - 2)``);
    ``'outside'`` — the ``frames`` seconds just before the start / just after the end. ``reduce``: ``'mean'`` or ``'max'`` over the frames
    (width 3200) or ``'concat'`` (width ``3200 * frames``).

    Examples:
        >>> w = ObservationWindow(3, "inside", "mean")
        >>> w.before_seconds(10).tolist(), w.after_seconds(20).tolist()
        ([10, 11, 12], [17, 18, 19])
        >>> ObservationWindow(3, "center", "concat").obs_dim
        9600
        >>> ObservationWindow(3, "pdpp", "mean").after_seconds(20).tolist()
        [18, 19, 20]
        >>> w = ObservationWindow(3, "p3iv", "mean")
        >>> w.fit(np.stack([w.before_seconds(np.array([0, 29])), w.after_seconds(np.array([5, 30]))], 1), 30).tolist()
        [[[0, 0, 1], [4, 5, 6]], [[27, 28, 29], [27, 28, 29]]]
    """

    frames: int
    anchor: str
    reduce: str
    #: width of one second of features (3200: CrossTask's; 512: the S3D embeddings of ``features='s3d'``)
    feature_dim: int = dataclasses.field(default=FEATURE_DIM, repr=False)

    @property
    def obs_dim(self) -> int:
        return self.feature_dim * (self.frames if self.reduce == "concat" else 1)

    def before_seconds(self, start: int | np.ndarray) -> np.ndarray:
        base = {"inside": 0, "pdpp": 0, "center": -(self.frames // 2), "p3iv": -(self.frames // 2),
                "outside": -self.frames}[self.anchor]
        return np.asarray(start)[..., None] + base + np.arange(self.frames)

    def after_seconds(self, end: int | np.ndarray) -> np.ndarray:
        base = {"inside": -self.frames, "pdpp": 1 - self.frames, "center": -(self.frames // 2),
                "p3iv": -(self.frames // 2), "outside": 0}[self.anchor]
        return np.asarray(end)[..., None] + base + np.arange(self.frames)

    def fit(self, secs: np.ndarray, num_seconds: int) -> np.ndarray:
        """The seconds ``[n, 2, frames]`` (before, after) that are read from a video of ``num_seconds``.

        ``'pdpp'`` shifts a window that leaves the video inside it (before: the last ``frames`` seconds
        when it would run past the end; after: the end is clipped to the last second and raised to at
        least ``frames - 1``), as PDPP's loader does; ``'p3iv'`` shifts a window that runs past the end back
        inside (its centre at most the second before the last, as P3IV's loaders do); every other anchor, and
        ``'p3iv'`` at the video's start, clamps each second to the video.
        """
        if self.anchor == "pdpp":
            f = self.frames
            first = np.clip(secs[:, 0, 0], 0, max(num_seconds - f, 0))
            last = np.clip(secs[:, 1, -1], min(f - 1, num_seconds - 1), num_seconds - 1)
            secs = np.stack([first[:, None] + np.arange(f), last[:, None] - f + 1 + np.arange(f)], axis=1)
        elif self.anchor == "p3iv":
            secs = secs - np.maximum(secs[..., -1:] - (num_seconds - 1), 0)
        return np.clip(secs, 0, num_seconds - 1)

    def reduce_frames(self, frames: np.ndarray) -> np.ndarray:
        """``[..., frames, feature_dim]`` -> ``[..., obs_dim]``."""
        if self.reduce == "mean":
            return frames.mean(axis=-2, dtype=np.float32)
        if self.reduce == "max":
            return frames.max(axis=-2)
        return frames.reshape(*frames.shape[:-2], -1)


#: Observation presets: name -> (frames, anchor, reduce).
OBSERVATION_PRESETS = {"pdpp": (3, "inside", "mean"), "pdpp_release": (3, "pdpp", "mean"), "schema": (3, "center", "mean"),
                       "p3iv": (3, "p3iv", "mean")}

#: The datasets curation reads (``docs/data.md``): their split names and vocabularies.
DATASETS = ("crosstask", "coin", "niv")
DATASET_LABELS = {"crosstask": "CrossTask", "coin": "COIN", "niv": "NIV"}
SPLIT_CHOICES = {
    "crosstask": ("pdpp", "plate", "random", "p3iv"),
    "coin": ("official", "pdpp", "p3iv", "random"),
    "niv": ("pdpp", "schema", "p3iv", "random"),
}
VOCABULARY_CHOICES = {"crosstask": (105, 133), "coin": (778,), "niv": (48,)}
#: Width of one second of the S3D video embeddings of ``features='s3d'`` unless ``feature_dim`` says otherwise.
S3D_DIM = 512

_CHOICES = {
    "dataset": DATASETS,
    "time_rounding": ("floor_ceil", "round", "round_half_even", "floor"),
    "segment_order": ("time", "file"),
    "observation": ("pdpp", "pdpp_release", "schema", "p3iv", "custom"),
    "anchor": ("inside", "pdpp", "center", "outside", "p3iv"),
    "reduce": ("mean", "concat", "max"),
    "short_video": ("drop", "pad", "drop_at_most_t"),
    "features": ("standin", "real", "standin_v2", "s3d"),
    "missing_features": ("error", "skip"),
}
#: Keys of a ``data:`` mapping that are not curation options (read by the dataset, ignored here).
NON_CURATION_KEYS = ("cache_root", "batch_frames")
_PATH_KEYS = ("annotations_root", "features_root", "split_root")


@dataclass
class CurationConfig:
    """Every protocol option of curation, with its default (``docs/data.md`` explains each).

    Attributes:
        dataset: ``'crosstask'`` (default), ``'coin'`` (COIN.json) or ``'niv'`` (the NIV ``csvs/`` layout).
        annotations_root: the annotations (CrossTask release root, the folder holding COIN.json, or the
            NIV folder holding ``csvs/``); ``None`` = the vendored CrossTask copy (COIN and NIV are not shipped).
        split: CrossTask: ``'pdpp'`` (PDPP's video lists, 1,943/805), ``'plate'`` (PlaTe/SCHEMA, 2,200/340,
            test ⊂ videos_val.csv), ``'random'`` (seeded 70/30 by video, stratified by task) or ``'p3iv'``
            (P3IV's seeded 70/30 split of the *windows*, :mod:`ddn_rl.data.p3iv`; needs ``segment_order='file'``
            and ``short_video='drop_at_most_t'``, and a video's windows fall in both train and test); COIN:
            ``'official'`` (COIN.json's ``subset``), ``'pdpp'``, ``'p3iv'`` (also SCHEMA's) or ``'random'``;
            NIV: ``'pdpp'``, ``'schema'``, ``'p3iv'`` or ``'random'`` (the peers' list files, read from ``split_root``).
        split_root: the folder holding the peers' split files of COIN / NIV (``None``: ``annotations_root``).
        split_seed: seed of the ``random`` split and of the validation carve-out.
        val_fraction: share of each task's *train* videos moved to ``val`` (by video; test untouched).
        vocabulary: CrossTask: ``105`` merged actions (``actions_105.json``) or the ``133`` task steps;
            COIN: ``778`` (COIN's step ids); NIV: ``48`` (its tasks' steps, in task order).
        time_rounding: ``'floor_ceil'`` (start = floor, end = ceil; PDPP, PlaTe), ``'round'`` (to the
            nearest second, halves up), ``'round_half_even'`` (``np.round``: halves to even; SCHEMA on
            CrossTask) or ``'floor'`` (both truncated, ``int()``: SCHEMA and P3IV on COIN and NIV).
        segment_order: a video's steps in ``'time'`` order (sorted by start) or in the annotation
            file's row order (``'file'``; PDPP, SCHEMA: some files hold two annotation passes back to back).
        observation: window preset ``'pdpp'`` (3 s inside the step from its start / up to its end,
            mean -> 3200-d), ``'pdpp_release'`` (PDPP's exact seconds: after = ``[end-2, end]``, shifted
            inside the video), ``'schema'`` (3 s centred on the boundary, mean), ``'p3iv'`` (centred, shifted
            inside the video at its end, mean) or ``'custom'``.
        frames, anchor, reduce: the window of ``'custom'`` (must be unset for a preset).
        short_video: a video with fewer than ``T`` steps is ``'drop'``-ped or ``'pad'``-ded by
            repeating its first step (PDPP); ``'drop_at_most_t'`` also drops a video of exactly ``T``
            steps (P3IV keeps videos with more than ``T`` steps).
        features: ``'standin'`` (the seeded renderer), ``'real'`` (``<features_root>/crosstask_features``),
            ``'standin_v2'`` (the object-state renderer, ``ddn_rl.data.standin_v2``) or ``'s3d'`` (the
            ``processed_data`` S3D files PDPP and SCHEMA distribute, ``ddn_rl.data.s3d``).
        features_root: root of the real or S3D features (required for ``features='real'`` and ``'s3d'``).
        feature_dim: width of one second of S3D features (``None``: 512); only with ``features='s3d'``.
        standin_seed: seed of the stand-in renderer (v1 or v2).
        missing_features: a video without a feature file is an ``'error'`` or is ``'skip'``-ped (reported).
        keep_frames: also store the un-reduced frames as ``observation_frames`` ``[frames, 3200]``.
        video_fraction: keep this share of each task's videos (a fixed, nested subset; benchmarks).
        min_videos_per_task: with ``video_fraction < 1``, keep at least this many of each task's videos (all of
            a task with fewer), so a subset of a small dataset (NIV: ~30 videos a task) still has validation windows.
        max_videos: keep at most this many videos (the same fixed order; tests, smoke runs).
    """

    annotations_root: str | None = None
    dataset: str = "crosstask"
    split_root: str | None = None
    split: str = "pdpp"
    split_seed: int = 0
    val_fraction: float = 0.1
    vocabulary: int = 105
    time_rounding: str = "floor_ceil"
    segment_order: str = "time"
    observation: str = "pdpp"
    frames: int | None = None
    anchor: str | None = None
    reduce: str | None = None
    short_video: str = "drop"
    features: str = "standin"
    features_root: str | None = None
    feature_dim: int | None = None
    standin_seed: int = 0
    missing_features: str = "error"
    keep_frames: bool = False
    video_fraction: float = 1.0
    min_videos_per_task: int = 0
    max_videos: int | None = None

    def __post_init__(self):
        self._validate("data")
        for key in _PATH_KEYS:  # relative to where the program was started (hydra's original cwd)
            if getattr(self, key) is not None:
                setattr(self, key, _absolute_path(getattr(self, key)))

    # ---- validation ----------------------------------------------------------------------------------
    def replace(self, **changes) -> CurationConfig:
        """A copy with some options changed (validated)."""
        return dataclasses.replace(self, **changes)

    def _validate(self, prefix: str) -> None:
        def fail(key, msg):
            raise ConfigError(f"{prefix}.{key}: {msg}")

        for key, choices in _CHOICES.items():
            value = getattr(self, key)
            if value is None and key in ("anchor", "reduce"):
                continue
            if isinstance(value, bool) or value not in choices:
                fail(key, f"{value!r} is not one of {', '.join(repr(c) for c in choices)}")
        for key, per_dataset in (("split", SPLIT_CHOICES), ("vocabulary", VOCABULARY_CHOICES)):
            value, choices = getattr(self, key), per_dataset[self.dataset]
            if isinstance(value, bool) or value not in choices:
                where = "" if self.dataset == "crosstask" else f" for dataset {self.dataset!r} (data={self.dataset} sets it)"
                fail(key, f"{value!r} is not one of {', '.join(repr(c) for c in choices)}{where}")
        if self.dataset != "crosstask":
            if self.features == "real":
                fail("features", f"'real' reads CrossTask's crosstask_features/<vid>.npy; {DATASET_LABELS[self.dataset]} "
                                 "features are the S3D processed_data files (features: s3d) or a stand-in")
            if self.annotations_root is None:
                fail("annotations_root", f"required for dataset {self.dataset!r}: the folder holding "
                                         f"{'COIN.json' if self.dataset == 'coin' else 'csvs/'} (its annotations are not shipped)")
        for key in ("split_seed", "standin_seed"):
            if not _is_int(getattr(self, key)):
                fail(key, f"expected an integer, got {getattr(self, key)!r}")
        if not _is_number(self.val_fraction) or not 0.0 <= self.val_fraction < 1.0:
            fail("val_fraction", f"expected a number in [0, 1), got {self.val_fraction!r}")
        if not _is_number(self.video_fraction) or not 0.0 < self.video_fraction <= 1.0:
            fail("video_fraction", f"expected a number in (0, 1], got {self.video_fraction!r}")
        if not _is_int(self.min_videos_per_task) or self.min_videos_per_task < 0:
            fail("min_videos_per_task", f"expected an integer >= 0, got {self.min_videos_per_task!r}")
        if self.max_videos is not None and (not _is_int(self.max_videos) or self.max_videos < 1):
            fail("max_videos", f"expected null or an integer >= 1, got {self.max_videos!r}")
        if not isinstance(self.keep_frames, bool):
            fail("keep_frames", f"expected true or false, got {self.keep_frames!r}")
        for key in _PATH_KEYS:
            if getattr(self, key) is not None and not isinstance(getattr(self, key), (str, os.PathLike)):
                fail(key, f"expected null or a path, got {getattr(self, key)!r}")
        if self.observation == "custom":
            if not _is_int(self.frames) or self.frames < 1:
                fail("frames", f"expected an integer >= 1 with observation 'custom', got {self.frames!r}")
            for key in ("anchor", "reduce"):
                if getattr(self, key) is None:
                    fail(key, f"required with observation 'custom' (one of {', '.join(map(repr, _CHOICES[key]))})")
        else:
            for key in ("frames", "anchor", "reduce"):
                if getattr(self, key) is not None:
                    fail(key, f"only used with observation 'custom' (preset {self.observation!r} fixes it); "
                              f"set {prefix}.observation=custom to choose the window yourself")
        if self.window_split:
            for key, value in (("segment_order", "file"), ("short_video", "drop_at_most_t")):
                if getattr(self, key) != value:
                    fail(key, f"{getattr(self, key)!r}, but split 'p3iv' of CrossTask is P3IV's split of its windows, "
                              f"which are the file's rows of videos with more than T steps: set {prefix}.{key}={value} "
                              f"(data=p3iv sets both)")
        if self.features == "real" and self.features_root is None:
            fail("features_root", "required when features is 'real' (the folder holding crosstask_features/)")
        if self.features == "s3d" and self.features_root is None:
            fail("features_root", "required when features is 's3d' (the folder holding processed_data/ or full_npy/)")
        if self.feature_dim is not None:
            if self.features != "s3d":
                fail("feature_dim", f"only used with features 's3d' (features {self.features!r} are {FEATURE_DIM}-d)")
            if not _is_int(self.feature_dim) or self.feature_dim < 1:
                fail("feature_dim", f"expected null or an integer >= 1, got {self.feature_dim!r}")

    # ---- derived values --------------------------------------------------------------------------------
    @property
    def window_split(self) -> bool:
        """Whether the split assigns windows rather than videos (CrossTask ``'p3iv'``: a video's windows may
        be in train and test)."""
        return self.dataset == "crosstask" and self.split == "p3iv"

    def window(self) -> ObservationWindow:
        """The resolved observation window."""
        dim = self.second_dim
        if self.observation == "custom":
            return ObservationWindow(int(self.frames), self.anchor, self.reduce, dim)
        return ObservationWindow(*OBSERVATION_PRESETS[self.observation], dim)

    @property
    def second_dim(self) -> int:
        """Width of one second of features: 3200, or the S3D width (``feature_dim``, default 512)."""
        if self.features == "s3d":
            return int(self.feature_dim) if self.feature_dim is not None else S3D_DIM
        return FEATURE_DIM

    @property
    def obs_dim(self) -> int:
        return self.window().obs_dim

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def cache_options(self) -> dict[str, Any]:
        """The options that determine the curated content (the feature source adds its fingerprint)."""
        opts = self.to_dict()
        opts.pop("annotations_root")  # the release enters the key through its content fingerprint
        opts.pop("features_root")  # the real source enters through its fingerprint
        opts.pop("split_root")  # the split files enter through the release's fingerprint
        if self.min_videos_per_task == 0 or self.video_fraction >= 1.0:
            opts.pop("min_videos_per_task")  # no effect then (and the default keeps the cache keys written before it)
        for key, default in (("dataset", "crosstask"), ("feature_dim", None)):
            if opts[key] == default:
                opts.pop(key)  # options added later: their defaults keep the cache keys written before them
        if self.segment_order == "time":
            opts.pop("segment_order")  # the default keeps the cache keys written before the option existed
        if self.features == "real":
            opts.pop("standin_seed")  # both stand-in renderers keep it (and add version + parameter digest)
        return opts


@dataclass
class DataConfig(CurationConfig):
    """The recipes' ``data`` section (``configs/data/*.yaml``, hydra's ``data/base``): every curation option,
    ``cache_root``, where the curated datasets are cached (``null``: ``$DDN_RL_CACHE`` or
    ``~/.cache/ddn_rl``), and ``batch_frames``, what a batch carries of the stored frames (``all`` | ``start``,
    ``CrossTaskPlanning``); neither is a curation option, so neither is part of the cache key. The library
    builds the curation options alone: ``build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)``."""

    cache_root: str | None = None
    batch_frames: str = "all"


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _absolute_path(value) -> str:
    try:
        from hydra.utils import to_absolute_path

        return to_absolute_path(str(value))
    except ImportError:  # pragma: no cover - hydra is a dependency
        return os.path.abspath(os.path.expanduser(str(value)))


def validate_horizon(horizon) -> int:
    """``horizon`` as an int >= 1, or a :class:`ConfigError` naming the key."""
    if not _is_int(horizon) or horizon < 1:
        raise ConfigError(f"horizon: expected an integer >= 1, got {horizon!r}")
    return int(horizon)


# ---- vocabulary --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Vocabulary:
    """Action ids of (task, 1-based step) and the names of the ids.

    Examples:
        >>> from ddn_rl.data.annotations import load_crosstask
        >>> vocab = Vocabulary.build(load_crosstask(), 105)
        >>> vocab.size, vocab.names[vocab.ids[("23521", 1)]]
        (105, 'pour water')
    """

    size: int
    ids: dict[tuple[str, int], int]
    names: list[str]
    task_ids: list[list[str]]  # the tasks in which each action occurs

    @classmethod
    def build(cls, release: CrossTaskRelease, vocabulary: int) -> Vocabulary:
        """The ids of ``vocabulary``: the release's task steps in task order (``'steps'``: CrossTask's 133,
        NIV's 48) or its map of task steps to shared ids (``'map'``: CrossTask's 105, COIN's 778 step ids)."""
        ids: dict[tuple[str, int], int] = {}
        kinds = getattr(release, "vocabulary_kinds", {105: "map", 133: "steps"})
        if kinds.get(vocabulary) == "steps":
            for task in release.tasks.values():
                for k in range(1, task.num_steps + 1):
                    ids[(task.id, k)] = len(ids)
            size = len(ids)
        elif kinds.get(vocabulary) == "map":
            action_map = getattr(release, "action_map", None)
            action_map = release.actions_105 if action_map is None else action_map
            for task in release.tasks.values():
                for k in range(1, task.num_steps + 1):
                    key = f"{task.id}_{k}"
                    if key not in action_map:
                        raise ConfigError(
                            f"data.vocabulary: {vocabulary} needs an action id for task step {key!r}, which "
                            f"{release.root}/actions_105.json (or the vendored map) lacks; use vocabulary 133"
                        )
                    ids[(task.id, k)] = action_map[key]
            size = max(ids.values()) + 1 if ids else 0
        else:
            raise ConfigError(f"data.vocabulary: {vocabulary!r} is not a vocabulary of this release "
                              f"({release.root}; known: {', '.join(map(str, kinds))})")
        names: list[str | None] = [None] * size
        tasks: list[list[str]] = [[] for _ in range(size)]
        for (task, k), a in ids.items():
            names[a] = names[a] or release.step_name(task, k)
            if task not in tasks[a]:
                tasks[a].append(task)
        return cls(size, ids, [n if n is not None else f"unused action {i}" for i, n in enumerate(names)], tasks)


# ---- splits --------------------------------------------------------------------------------------------
def _unit_hash(*parts) -> float:
    digest = hashlib.blake2b("|".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def select_videos(release: CrossTaskRelease, config: CurationConfig) -> list[VideoAnnotation]:
    """The videos curation uses: all, or the fixed, nested subset of ``video_fraction``/``max_videos``.

    The subset ranks videos by a hash of their id (not by a seed), so 25 % ⊂ 50 % ⊂ 100 %.
    """
    videos = release.videos
    if config.video_fraction < 1.0:
        by_task = defaultdict(list)
        for v in videos:
            by_task[v.task].append(v)
        keep = set()
        for vs in by_task.values():
            ranked = sorted(vs, key=lambda v: _unit_hash("subset", v.vid))
            count = max(math.ceil(config.video_fraction * len(vs)), min(config.min_videos_per_task, len(vs)))
            keep.update(id(v) for v in ranked[:count])
        videos = [v for v in videos if id(v) in keep]
    if config.max_videos is not None and len(videos) > config.max_videos:
        ranked = sorted(videos, key=lambda v: _unit_hash("subset", v.vid))[: config.max_videos]
        keep = {id(v) for v in ranked}
        videos = [v for v in videos if id(v) in keep]
    return videos


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def _task_seed(task: str) -> int:
    """A task's part of the split seeds: its id when numeric (CrossTask, COIN), else a stable hash (NIV)."""
    if task.isdigit():
        return int(task)
    return int.from_bytes(hashlib.blake2b(task.encode(), digest_size=4).digest(), "little")


def assign_splits(release: CrossTaskRelease, config: CurationConfig) -> tuple[dict[str, list[VideoAnnotation]], dict]:
    """Videos of ``train``/``val``/``test`` (by video, never by window) and a note of what was left out.

    CrossTask's ``'p3iv'`` split assigns windows, not videos: :func:`assign_windows` gives it.
    """
    if config.window_split:
        raise ConfigError(f"data.split: {config.split!r} of CrossTask splits windows, not videos; "
                          "use assign_windows(release, config, horizon)")
    videos = select_videos(release, config)
    notes: dict[str, Any] = {"annotated_videos": len(release.videos), "selected_videos": len(videos),
                             **getattr(release, "notes", {})}
    if config.split != "random":  # a published list (CrossTask's vendored ones, the peers' files of COIN / NIV)
        lists = release.split_lists(config.split)
        where = {}
        for part in ("train", "test"):
            for key in lists[part]:
                where[key] = part
        annotated = {(v.task, v.vid) for v in release.videos}
        files = release.split_files.get(config.split, ())  # COIN's 'official' split is in COIN.json itself
        notes["split_file"] = str(files) if isinstance(files, Path) else ", ".join(map(str, files)) or str(release.root)
        notes["listed_but_not_annotated"] = sum(1 for key in where if key not in annotated)
        notes["annotated_but_not_listed"] = sum(1 for key in annotated if key not in where)
        parts = {"train": [], "test": []}
        for v in videos:
            part = where.get((v.task, v.vid))
            if part is not None:
                parts[part].append(v)
    else:
        parts = {"train": [], "test": []}
        by_task = defaultdict(list)
        for v in videos:
            by_task[v.task].append(v)
        for task, vs in by_task.items():
            rng = np.random.default_rng([config.split_seed, _task_seed(task), 7301])
            order = rng.permutation(len(vs))
            n_test = _round_half_up(RANDOM_TEST_FRACTION * len(vs))
            test = {int(i) for i in order[:n_test]}
            for i, v in enumerate(vs):
                parts["test" if i in test else "train"].append(v)
    return _carve_validation(release, config, parts), notes


def _carve_validation(release, config: CurationConfig, parts: dict[str, list[VideoAnnotation]]) -> dict[str, list[VideoAnnotation]]:
    """``train``/``val``/``test``: a seeded share of each task's train videos moved to val (test untouched),
    each split in release order."""
    by_task = defaultdict(list)
    for v in parts["train"]:
        by_task[v.task].append(v)
    val_ids = set()
    for task, vs in by_task.items():
        rng = np.random.default_rng([config.split_seed, _task_seed(task), 1009])
        n_val = _round_half_up(config.val_fraction * len(vs))
        val_ids.update(id(vs[int(i)]) for i in rng.permutation(len(vs))[:n_val])
    order = {id(v): i for i, v in enumerate(release.videos)}
    result = {
        "train": [v for v in parts["train"] if id(v) not in val_ids],
        "val": [v for v in parts["train"] if id(v) in val_ids],
        "test": list(parts["test"]),
    }
    for part in result.values():
        part.sort(key=lambda v: order[id(v)])
    return result


def assign_windows(release: CrossTaskRelease, config: CurationConfig, horizon: int):
    """``(splits, notes, starts)``: the videos of each split, the notes of :func:`assign_splits`, and for a split
    of windows (CrossTask ``'p3iv'``) ``starts[split][(task, vid)]``, the start positions (in
    ``segment_order``) of the video's windows in that split; ``starts`` is empty for a split of videos
    (each video's every window is in its split).

    P3IV's split is computed over its whole pool, then restricted to the selected videos
    (``video_fraction`` / ``max_videos``), so a subset keeps P3IV's assignment of its windows. Validation
    takes a seeded share of each task's videos with train windows, and all their train windows, so train
    + val is P3IV's train; their test windows stay in test.
    """
    if not config.window_split:
        splits, notes = assign_splits(release, config)
        return splits, notes, {}
    from . import p3iv

    videos = select_videos(release, config)
    notes: dict[str, Any] = {"annotated_videos": len(release.videos), "selected_videos": len(videos)}
    windows = p3iv.split_windows(release, horizon)
    parts = {part: [v for v in videos if (v.task, v.vid) in windows[part]] for part in ("train", "test")}
    splits = _carve_validation(release, config, parts)
    starts = {"train": windows["train"], "val": windows["train"], "test": windows["test"]}
    listed = windows["train"].keys() | windows["test"].keys()
    notes["split_file"] = f"P3IV's rule (ddn_rl.data.p3iv, seed {p3iv.SEED}), no file"
    notes["annotated_but_not_listed"] = sum(1 for v in release.videos if (v.task, v.vid) not in listed)
    notes["videos_in_train_and_test"] = sum(1 for v in videos if (v.task, v.vid) in windows["train"]
                                            and (v.task, v.vid) in windows["test"])
    notes["videos_without_p3iv_features"] = len(p3iv.VIDEOS_WITHOUT_FEATURES & {(v.task, v.vid) for v in videos})
    return splits, notes, {split: starts[split] for split in SPLITS}


# ---- curation --------------------------------------------------------------------------------------------
def _boundaries(video: VideoAnnotation, rounding: str, order: str = "time") -> tuple[np.ndarray, np.ndarray]:
    """The rounded start and end second of each segment, in ``order``."""
    segments = video.segments_in(order)
    starts = np.array([s.start for s in segments])
    ends = np.array([s.end for s in segments])
    if rounding == "round":
        return np.floor(starts + 0.5).astype(np.int64), np.floor(ends + 0.5).astype(np.int64)
    if rounding == "floor":
        return np.floor(starts).astype(np.int64), np.floor(ends).astype(np.int64)
    if rounding == "round_half_even":
        return np.round(starts).astype(np.int64), np.round(ends).astype(np.int64)
    return np.floor(starts).astype(np.int64), np.ceil(ends).astype(np.int64)


def _new_counts() -> dict[str, Any]:
    return {
        "videos": 0, "videos_kept": 0, "videos_padded": 0, "videos_dropped": Counter(),
        "steps": 0, "windows": 0, "windows_padded": 0, "windows_clipped": 0, "windows_dropped": Counter(),
        "observations_clipped": Counter(), "segments_beyond_features": 0,
    }


def _sorted_counts(counts: dict[str, Any]) -> dict[str, Any]:
    """A video-count record with its Counters as sorted dicts (the report's JSON form)."""
    return {k: (dict(sorted(v.items())) if isinstance(v, Counter) else v) for k, v in counts.items()}


@dataclass
class _Plan:
    video: VideoAnnotation
    episode: int
    rows: int  # stored rows (steps, or T after padding)
    pad: int  # rows of padding in front
    starts: tuple[int, ...] | None = None  # the rows its windows start at (a split of windows); None: every row

    def window_starts(self, horizon: int) -> tuple[int, ...] | range:
        """The first row of each of its windows in this split."""
        return range(self.rows - horizon + 1) if self.starts is None else self.starts


@dataclass(frozen=True)
class _ObserveJob:
    """Computes one video's observations from the feature source."""

    source: FeatureSource
    window: ObservationWindow
    rounding: str
    keep_frames: bool
    order: str = "time"

    def __call__(self, video: VideoAnnotation):
        """-> (obs [n, 2, D], frames [n, 2, F, 3200] or None, clipped [n, 2, 2] bool, segments beyond end)."""
        n, window = len(video.segments), self.window
        n_sec = self.source.num_seconds(video)
        b_start, b_end = _boundaries(video, self.rounding, self.order)
        secs = np.stack([window.before_seconds(b_start), window.after_seconds(b_end)], axis=1)  # [n, 2, F]
        clipped = np.stack([(secs < 0).any(-1), (secs >= n_sec).any(-1)], axis=-1)
        beyond = int(sum(seg.end > n_sec for seg in video.segments))
        uniq, inverse = np.unique(window.fit(secs, n_sec), return_inverse=True)
        frames = self.source.read(video, uniq)[inverse.reshape(-1)].reshape(n, 2, window.frames, window.feature_dim)
        return window.reduce_frames(frames), (frames if self.keep_frames else None), clipped, beyond


def _plan_videos(release: CrossTaskRelease, config: CurationConfig, horizon: int, source: FeatureSource | None):
    """Which videos each split keeps and how many rows each stores: ``(splits, notes, plans, counts, longest)``.

    ``source=None`` treats every video as having features (counting from the annotations alone).
    """
    episode_of = {id(v): i for i, v in enumerate(release.videos)}
    splits, notes, listed_starts = assign_windows(release, config, horizon)
    counts = {s: defaultdict(_new_counts) for s in SPLITS}
    plans: dict[str, list[_Plan]] = {s: [] for s in SPLITS}
    longest = 0
    for split, videos in splits.items():
        for v in videos:
            c = counts[split][v.task]
            c["videos"] += 1
            n = len(v.segments)
            longest = max(longest, n)
            starts = listed_starts[split].get((v.task, v.vid)) if listed_starts else None
            too_short = n <= horizon if config.short_video == "drop_at_most_t" else n < horizon
            if starts is not None:  # a split of windows (P3IV's: of videos with more than T steps)
                n_windows = len(starts)
            elif too_short:
                n_windows = 1 if config.short_video == "pad" else 0
            else:
                n_windows = n - horizon + 1
            if source is not None and not source.available(v):
                if config.missing_features == "error":
                    path = getattr(source, "path", lambda _v: v.vid)(v)
                    raise MissingFeaturesError(
                        f"{path}: no feature file for video {v.vid} (task {v.task}); "
                        "set data.missing_features=skip to drop such videos (they are counted in the report)"
                    )
                c["videos_dropped"]["no_feature_file"] += 1
                if n_windows:
                    c["windows_dropped"]["no_feature_file"] += n_windows
                continue
            if starts is not None:
                plans[split].append(_Plan(v, episode_of[id(v)], n, 0, tuple(starts)))
            elif too_short:
                if config.short_video != "pad":
                    c["videos_dropped"]["at_most_horizon_steps" if config.short_video == "drop_at_most_t"
                                        else "fewer_steps_than_horizon"] += 1
                    continue
                plans[split].append(_Plan(v, episode_of[id(v)], horizon, horizon - n))
                c["videos_padded"] += 1
            else:
                plans[split].append(_Plan(v, episode_of[id(v)], n, 0))
            c["videos_kept"] += 1
    return splits, notes, plans, counts, longest


def count_windows(
    release: CrossTaskRelease, config: CurationConfig, horizon: int, source: FeatureSource | None = None
) -> dict[str, int]:
    """Windows per split (``train``, ``val``, ``test``, and ``train+val``) that :func:`curate` would store.

    Reads the annotations only (``source=None``: every video counts as having features), so a
    protocol's window counts can be checked in about a second without rendering or reading features.

    Examples:
        >>> from ddn_rl.data.annotations import load_crosstask
        >>> pdpp = CurationConfig(segment_order="file", short_video="pad")
        >>> counts = count_windows(load_crosstask(), pdpp, 3)
        >>> counts["train+val"], counts["test"]
        (11024, 4619)
    """
    horizon = validate_horizon(horizon)
    _, _, plans, _, _ = _plan_videos(release, config, horizon, source)
    out = {s: sum(len(p.window_starts(horizon)) for p in plans[s]) for s in SPLITS}
    out["train+val"] = out["train"] + out["val"]
    return out


def describe_windows(
    release: CrossTaskRelease, config: CurationConfig, horizon: int, split: str, source: FeatureSource | None = None
) -> list[dict[str, Any]]:
    """One record per window of ``split``, in window-id order: where in which video the window lies.

    ``task``, ``video`` (YouTube id), ``episode`` (the video's index in the release, the batches'
    ``episode``), ``segments`` (0-based positions of the window's steps in the video's step sequence,
    in ``segment_order``; padded windows repeat position 0), ``steps`` (the 1-based task step numbers)
    and ``seconds`` (``[start, end]`` of each step after ``time_rounding``). ``source`` must be the
    feature source curation used when ``missing_features='skip'`` dropped videos.

    Examples:
        >>> from ddn_rl.data.annotations import load_crosstask
        >>> rows = describe_windows(load_crosstask(), CurationConfig(max_videos=20), 3, "test")
        >>> sorted(rows[0]), rows[0]["segments"]
        (['episode', 'seconds', 'segments', 'steps', 'task', 'video'], [0, 1, 2])
    """
    horizon = validate_horizon(horizon)
    if split not in SPLITS:
        raise ConfigError(f"split: {split!r} is not one of {', '.join(map(repr, SPLITS))}")
    _, _, plans, _, _ = _plan_videos(release, config, horizon, source)
    out = []
    for plan in plans[split]:
        v = plan.video
        segments = v.segments_in(config.segment_order)
        starts, ends = _boundaries(v, config.time_rounding, config.segment_order)
        rows = [0] * plan.pad + list(range(len(segments)))
        for i in plan.window_starts(horizon):
            pos = rows[i : i + horizon]
            out.append({
                "task": v.task, "video": v.vid, "episode": plan.episode, "segments": pos,
                "steps": [segments[k].step for k in pos], "seconds": [[int(starts[k]), int(ends[k])] for k in pos],
            })
    return out


def storage_bytes(rows: int, window: ObservationWindow, keep_frames: bool) -> int:
    """Bytes of one split's memory-mapped trajectories (``rows`` steps) and its window list."""
    per_row = 2 * window.obs_dim * 4 + 3 * 8 + 3 + 8  # observations, action/task/episode, done flags, start
    if keep_frames:
        per_row += 2 * window.frames * window.feature_dim * 4
    return rows * per_row


def _check_free_space(out_dir: Path, plans, window: ObservationWindow, keep_frames: bool, horizon: int) -> None:
    """Refuse, before anything is written, a curation the disk under ``out_dir`` has no room for."""
    import shutil

    from ..utils.io import DiskSpaceError

    need = {s: storage_bytes(sum(p.rows for p in plans[s]), window, keep_frames) for s in SPLITS}
    total = sum(need.values()) + (1 << 20)  # + report, meta, manifest
    probe = out_dir.parent  # the cache folder (out_dir: the temporary build folder in it)
    free = shutil.disk_usage(out_dir if out_dir.exists() else probe).free
    if free < total:
        mib = 1 / (1 << 20)
        parts = ", ".join(f"{s} {need[s] * mib:.1f}" for s in SPLITS if need[s])
        raise DiskSpaceError(f"{probe}: not enough free disk space to curate T={horizon}: needs {total * mib:.1f} MiB "
                             f"({parts}), {free * mib:.1f} MiB free; free some space or set data.cache_root to another disk")


def _reserve(folder: Path) -> None:
    """Allocate the disk blocks of every memory-mapped file under ``folder`` (``posix_fallocate``)."""
    for path in folder.rglob("*.memmap"):
        size = path.stat().st_size
        if not size or not hasattr(os, "posix_fallocate"):
            continue
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise OSError(err.errno, err.strerror, str(path)) from None
        finally:
            os.close(fd)


def curate(
    release: CrossTaskRelease,
    config: CurationConfig,
    horizon: int,
    source: FeatureSource,
    out_dir: str | os.PathLike,
    progress: bool = False,
) -> dict[str, Any]:
    """Curate every split into ``out_dir/<split>`` (memory-mapped TensorDicts) and return the report.

    Each split folder holds one row per stored step (see the module doc) and ``out_dir/<split>.windows.npy``
    the first row of every ``horizon``-step window. Splits without windows get no folder. The steps: plan
    which videos are kept and how many rows each, refuse a curation with no window or without the disk
    space it needs, allocate the trajectories, read (or render) and write them one video at a time, and
    report what was kept, dropped, padded or clipped per split and task.
    """
    horizon = validate_horizon(horizon)
    out_dir = Path(out_dir)
    window = config.window()
    vocab = Vocabulary.build(release, config.vocabulary)
    splits, notes, plans, counts, longest = _plan_videos(release, config, horizon, source)
    _check_windows(plans, splits, counts, longest, horizon, config, source)
    _check_free_space(out_dir, plans, window, config.keep_frames, horizon)
    storages = _allocate_trajectories(out_dir, plans, window, config.keep_frames)
    starts = _write_trajectories(storages, plans, counts, release, config, vocab, source, horizon, progress)
    for split in storages:
        np.save(out_dir / f"{split}.windows.npy", np.asarray(starts[split], dtype=np.int64))
    return _curation_report(release, config, source, horizon, vocab, notes, counts)


def _check_windows(plans, splits, counts, longest: int, horizon: int, config: CurationConfig, source: FeatureSource) -> None:
    """Refuse a curation that would keep no window: every video lacks features, or all are shorter than ``horizon``."""
    total_windows = sum(len(p.window_starts(horizon)) for ps in plans.values() for p in ps)
    selected = sum(len(v) for v in splits.values())
    no_features = sum(c["videos_dropped"]["no_feature_file"] for per_task in counts.values() for c in per_task.values())
    if total_windows == 0 and selected and no_features == selected:
        raise MissingFeaturesError(
            f"{getattr(source, 'folder', None) or source.describe()}: no video had features: none of the {selected} "
            "selected videos has a feature file (data.missing_features=skip dropped every one); check data.features_root"
        )
    if config.short_video == "pad" and selected and horizon > longest:  # every window would be mostly its first step
        raise ConfigError(
            f"horizon: {horizon} is longer than every selected video (the longest has {longest} steps; {selected} videos "
            f"in the splits): with short_video='pad' each window would be that video padded with its first step; "
            f"use a horizon <= {longest}"
        )
    if total_windows == 0:
        raise ConfigError(
            f"horizon: {horizon} is longer than any video allows (the longest selected video has {longest} steps; "
            f"short_video={config.short_video!r}, {selected} videos in the splits"
            + (f", {no_features} of them skipped for missing features)" if no_features else ")")
        )


def _allocate_trajectories(out_dir: Path, plans, window: ObservationWindow, keep_frames: bool) -> dict:
    """One memory-mapped TensorDict per split with rows (``out_dir/<split>``), its space reserved on disk."""
    import torch
    from tensordict import TensorDict

    out_dir.mkdir(parents=True, exist_ok=True)
    storages = {}
    for split in SPLITS:
        rows = sum(p.rows for p in plans[split])
        if rows == 0:
            continue
        fields = {
            "observation": torch.zeros((), dtype=torch.float32).expand(rows, window.obs_dim),
            ("next", "observation"): torch.zeros((), dtype=torch.float32).expand(rows, window.obs_dim),
            "action": torch.zeros((), dtype=torch.int64).expand(rows),
            "task": torch.zeros((), dtype=torch.int64).expand(rows),
            "episode": torch.zeros((), dtype=torch.int64).expand(rows),
            ("next", "done"): torch.zeros((), dtype=torch.bool).expand(rows, 1),
            ("next", "terminated"): torch.zeros((), dtype=torch.bool).expand(rows, 1),
            ("next", "truncated"): torch.zeros((), dtype=torch.bool).expand(rows, 1),
        }
        if keep_frames:
            shape = (rows, window.frames, window.feature_dim)
            fields["observation_frames"] = torch.zeros((), dtype=torch.float32).expand(*shape)
            fields[("next", "observation_frames")] = torch.zeros((), dtype=torch.float32).expand(*shape)
        try:
            storages[split] = TensorDict(fields, batch_size=[rows]).memmap_like(out_dir / split)
        except RuntimeError as err:  # torch.from_file: "unable to resize file <f> ...: No space left on device (28)"
            code = re.search(r"\((\d+)\)\s*$", str(err))
            if code is None:
                raise
            raise OSError(int(code.group(1)), os.strerror(int(code.group(1))), str(out_dir / split)) from None
        _reserve(out_dir / split)  # a full disk fails here (ENOSPC), not later as SIGBUS in a memory-mapped write
    return storages


def _write_trajectories(storages, plans, counts, release: CrossTaskRelease, config: CurationConfig, vocab: Vocabulary,
                        source: FeatureSource, horizon: int, progress: bool) -> dict[str, list[int]]:
    """Read (or render) every kept video's observations and write its rows; returns each split's window starts."""
    from tqdm.auto import tqdm

    task_index = {t: i for i, t in enumerate(release.tasks)}
    total = sum(len(ps) for ps in plans.values())
    bar = tqdm(total=total, desc=f"curating T={horizon} ({source.name} features)", unit="video", disable=not progress)
    job = _ObserveJob(source, config.window(), config.time_rounding, config.keep_frames, config.segment_order)
    ordered = [(split, plan) for split in SPLITS if split in storages for plan in plans[split]]
    offsets = {split: 0 for split in SPLITS}
    starts = {split: [] for split in SPLITS}
    past_end = []  # (video, seconds of features, the first step start at or after them)
    with single_threaded_blas():
        results = map(job, (plan.video for _, plan in ordered))
        for (split, plan), (obs, frames, clipped, beyond) in zip(ordered, results):
            offset = offsets[split]
            rows = np.concatenate([np.zeros(plan.pad, dtype=np.int64), np.arange(len(plan.video.segments))])
            _write_rows(storages[split], offset, plan, rows, obs, frames, vocab, task_index[plan.video.task], config.segment_order)
            starts[split].extend(offset + i for i in plan.window_starts(horizon))
            _count_video(counts[split][plan.video.task], plan, rows, clipped, beyond, horizon)
            if beyond:
                n_sec = source.num_seconds(plan.video)  # the video just read (its file is still open)
                late = [seg.start for seg in plan.video.segments if seg.start >= n_sec]
                if late:
                    past_end.append((plan.video, n_sec, min(late)))
            offsets[split] += plan.rows
            bar.update(1)
    bar.close()
    if past_end:
        _warn_steps_past_features(source, past_end)
    return starts


def _warn_steps_past_features(source: FeatureSource, past_end: list) -> None:
    """One warning naming the feature files of videos with a whole step after their last feature second
    (a file cut short, or another video's): those steps are observed at the video's last second."""
    where = getattr(source, "path", None)
    examples = "; ".join(f"{where(v) if where else v.vid}: {n} s of features, a step starts at {t:g} s"
                         for v, n, t in past_end[:3])
    logger.warning("%d video(s) have steps that start after their features end (%s%s); those steps are observed at the "
                   "video's last second (counted in the report as segments_beyond_features): check these feature files",
                   len(past_end), examples, "; ..." if len(past_end) > 3 else "")


def _write_rows(td, offset: int, plan, rows: np.ndarray, obs, frames, vocab: Vocabulary, task: int, segment_order: str) -> None:
    """A video's rows ``offset : offset + plan.rows`` of a split's trajectories (``rows``: which step each row repeats)."""
    import torch

    v = plan.video
    sl = slice(offset, offset + plan.rows)
    actions = np.array([vocab.ids[(v.task, seg.step)] for seg in v.segments_in(segment_order)], dtype=np.int64)
    td["observation"][sl] = torch.from_numpy(np.ascontiguousarray(obs[rows, 0]))
    td["next", "observation"][sl] = torch.from_numpy(np.ascontiguousarray(obs[rows, 1]))
    if frames is not None:
        td["observation_frames"][sl] = torch.from_numpy(np.ascontiguousarray(frames[rows, 0]))
        td["next", "observation_frames"][sl] = torch.from_numpy(np.ascontiguousarray(frames[rows, 1]))
    td["action"][sl] = torch.from_numpy(actions[rows])
    td["task"][sl] = task
    td["episode"][sl] = plan.episode
    for key in ("done", "terminated", "truncated"):
        td["next", key][offset + plan.rows - 1] = True


def _count_video(c: dict, plan, rows: np.ndarray, clipped: np.ndarray, beyond: int, horizon: int) -> None:
    """Add a written video to its task's counts (``clipped``: ``[n, 2]`` before/after observation x reason)."""
    window_starts = np.asarray(plan.window_starts(horizon), dtype=np.int64)
    n_windows = len(window_starts)
    c["observations_clipped"]["before_video_start"] += int(clipped[..., 0].sum())
    c["observations_clipped"]["after_video_end"] += int(clipped[..., 1].sum())
    c["segments_beyond_features"] += beyond
    row_clipped = clipped.any(axis=(1, 2))[rows].astype(np.int64)
    c["windows_clipped"] += int((np.convolve(row_clipped, np.ones(horizon, dtype=np.int64), "valid")[window_starts] > 0).sum())
    c["steps"] += plan.rows
    c["windows"] += n_windows
    c["windows_padded"] += n_windows if plan.pad else 0


def _curation_report(release: CrossTaskRelease, config: CurationConfig, source: FeatureSource, horizon: int,
                     vocab: Vocabulary, notes, counts) -> dict[str, Any]:
    """What was curated: the options and protocol, the window, the release, and per split and task the counts."""
    window = config.window()
    report: dict[str, Any] = {
        "features": source.name,
        "features_description": source.describe(),
        "horizon": horizon,
        "options": config.to_dict(),
        "protocol": describe_protocol(config),
        "observation_window": dataclasses.asdict(window),
        "obs_dim": window.obs_dim,
        "num_actions": vocab.size,
        "task_names": {t.id: t.name for t in release.tasks.values()},
        "release": {"root": str(release.root), "videos": len(release.videos), "segments": release.num_segments},
        "videos": notes,
        "splits": {},
    }
    for split in SPLITS:
        per_task = {t: _sorted_counts(counts[split][t]) for t in release.tasks if t in counts[split]}
        totals = _new_counts()
        for t in counts[split].values():
            for k, val in t.items():
                totals[k] += val
        report["splits"][split] = {"total": _sorted_counts(totals), "per_task": per_task}
    return report


def describe_protocol(config: CurationConfig) -> dict[str, str]:
    """The curation protocol in words: split, vocabulary, rounding, step order, observation window,
    short-video rule and feature source (what every results file and table states).

    Examples:
        >>> describe_protocol(CurationConfig())["split"]
        "pdpp (PDPP's video lists: 1,943 train (val carved out by video) / 805 test)"
    """
    random = f"random (seeded 70/30 by video, stratified by task, seed {config.split_seed})"
    split = {
        "crosstask": {
            "pdpp": "pdpp (PDPP's video lists: 1,943 train (val carved out by video) / 805 test)",
            "plate": "plate (PlaTe/SCHEMA lists: 2,200 train (val carved out by video) / 340 test)",
            "p3iv": ("p3iv (P3IV's rule: a seeded 70/30 split of the windows, not of the videos (a video's windows "
                     "fall in train and test), random.sample seed 99999999, over the videos.csv videos not in "
                     "videos_val.csv, less the 22 P3IV had no features for; val carved out of train by video)"),
        },
        "coin": {
            "official": "official (COIN.json's subset: training (val carved out by video) / testing)",
            "pdpp": "pdpp (PDPP's lists coin_train_70.json / coin_test_30.json; val carved out of train by video)",
            "p3iv": "p3iv (P3IV's lists, also SCHEMA's: coin_train.json / coin_valid.json; val carved out of train by video)",
        },
        "niv": {
            "pdpp": "pdpp (PDPP's lists train70.json / test30.json; val carved out of train by video)",
            "schema": "schema (SCHEMA's lists niv_train.json / niv_valid.json; val carved out of train by video)",
            "p3iv": "p3iv (P3IV's niv_t3_datasplit.pth; val carved out of train by video)",
        },
    }[config.dataset].get(config.split, random)
    if config.dataset != "crosstask":
        split = f"{DATASET_LABELS[config.dataset]}, {split}"
    w = config.window()
    placement = {
        "inside": f"before = [start, start+{w.frames - 1}], after = [end-{w.frames}, end-1]",
        "pdpp": f"before = [start, start+{w.frames - 1}], after = [end-{w.frames - 1}, end], shifted inside the video",
        "center": f"{w.frames} s centred on the start / end second",
        "p3iv": f"{w.frames} s centred on the start / end second, shifted inside the video at its end",
        "outside": f"before = [start-{w.frames}, start-1], after = [end, end+{w.frames - 1}]",
    }[w.anchor]
    features = {"real": f"real CrossTask features ({config.features_root})", "standin": f"stand-in renderer (seed {config.standin_seed})",
                "standin_v2": f"stand-in v2 renderer (seed {config.standin_seed})",
                "s3d": f"S3D processed_data features, {config.second_dim}-d per second ({config.features_root})",
                }.get(config.features, config.features)
    subset = ""
    if config.video_fraction < 1.0 or config.max_videos is not None:
        floor = f" (at least {config.min_videos_per_task} a task)" if config.min_videos_per_task and config.video_fraction < 1.0 else ""
        subset = f"; subset: video_fraction={config.video_fraction}{floor}, max_videos={config.max_videos}"
    vocabulary = {105: "merged actions", 133: "task-specific steps", 778: "COIN's step ids", 48: "NIV's task steps"}
    return {
        "split": split + subset,
        "vocabulary": f"{config.vocabulary} ({vocabulary[config.vocabulary]})",
        "time_rounding": {"floor_ceil": "floor start / ceil end", "round": "round to nearest, halves up",
                          "round_half_even": "np.round (halves to even)", "floor": "floor start / floor end (int())",
                          }[config.time_rounding],
        "segment_order": {"time": "sorted by start time", "file": "annotation file row order"}[config.segment_order],
        "observation": f"{config.observation}: {placement}, {w.reduce} of {w.frames} s ({w.obs_dim}-d)",
        "short_video": {"drop": "videos with fewer than T steps dropped",
                        "pad": "videos with fewer than T steps padded with their first step",
                        "drop_at_most_t": "videos with at most T steps dropped (P3IV)"}[config.short_video],
        "features": features,
    }


def format_report(report: dict[str, Any]) -> str:
    """The report as a plain-text table (one block per split, one line per task, then the totals).

    Examples:
        >>> c = {"videos": 2, "videos_kept": 1, "videos_padded": 0, "videos_dropped": {"fewer_steps_than_horizon": 1},
        ...      "windows": 4, "windows_padded": 0, "windows_clipped": 0, "windows_dropped": {},
        ...      "observations_clipped": {}, "steps": 6, "segments_beyond_features": 0}
        >>> r = {"features_description": "stand-in", "horizon": 3, "splits": {"train": {"total": c, "per_task": {}}}}
        >>> print(format_report(r).splitlines()[0])
        Curation report: T=3, stand-in
    """
    def reasons(d):
        return ", ".join(f"{k}={v}" for k, v in d.items() if v) or "-"

    names = report.get("task_names", {})
    lines = [f"Curation report: T={report['horizon']}, {report['features_description']}"]
    header = (f"  {'task':<32} {'videos':>6} {'kept':>5} {'padded':>6} {'windows':>7} {'clipped':>7}"
              "  dropped videos (why); dropped windows; clipped observations")
    order = [s for s in SPLITS if s in report["splits"]] + [s for s in report["splits"] if s not in SPLITS]
    for split in order:
        block = report["splits"][split]
        lines += [f"[{split}]", header]
        for task, c in list(block["per_task"].items()) + [("all", block["total"])]:
            label = f"{task} {names.get(task, '')}".strip()[:32]
            lines.append(
                f"  {label:<32} {c['videos']:>6} {c['videos_kept']:>5} {c['videos_padded']:>6} {c['windows']:>7} "
                f"{c['windows_clipped']:>7}  {reasons(c['videos_dropped'])}; {reasons(c['windows_dropped'])}; "
                f"{reasons(c['observations_clipped'])}"
            )
    notes = report.get("videos")
    if notes:
        lines.append("videos: " + ", ".join(f"{k}={v}" for k, v in notes.items()))
    return "\n".join(lines)
