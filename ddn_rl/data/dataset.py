"""``CrossTaskPlanning``: the curated planning windows (CrossTask, or COIN / NIV with ``config.dataset``) as a TorchRL offline dataset.

The dataset follows TorchRL's ``BaseDatasetExperienceReplay`` convention (like ``MinariExperienceReplay``):
a ``TensorStorage`` (:class:`~ddn_rl.data.storages.RowGatherStorage`, which gathers a batch's rows with
``index_select``) over a memory-mapped TensorDict in TED format, an ``ImmutableDatasetWriter``, and a
sampler. Each kept video's steps are stored once as one trajectory (``episode`` = video); a
``T``-step window is a slice of it. ``sample()`` returns windows as a ``[B, T]`` TensorDict with exactly
the keys of ``docs/architecture.md``:

``observation``, ``("next", "observation")``, ``goal_observation`` (the next-observation of the window's
last step, repeated over T), ``action``, ``prev_action`` (start token ``A`` at k = 0), ``task``,
``episode``, ``window``, ``step_count``, ``is_init`` ``[B, T, 1]``, ``("next", "done"|"terminated"|
"truncated")`` ``[B, T, 1]`` (True at k = T-1), plus ``observation_frames`` / ``("next",
"observation_frames")`` ``[B, T, F, D]`` with ``keep_frames`` (with ``batch_frames="start"`` instead only
``start_observation_frames``: the frames of the window's first observation, gathered once a window and
expanded over the steps, for a system that reads no other). For TorchRL's offline-RL losses a batch also carries
``("next", "reward")`` ``[B, T, 1]`` (-1 per step, 0 on the step that reaches the goal: the last) and
``("next", "goal_observation"|"prev_action"|"step_count")``, computed when a batch is cut, not cached
(:func:`~ddn_rl.data.queries.offline_rl_entries`).

Samplers: the default :class:`~ddn_rl.data.samplers.WindowSampler` (``SamplerWithoutReplacement`` over
window starts: uniform over windows, each once per epoch); ``SliceSampler(slice_len=T,
traj_key="episode")`` (uniform over videos, then over starts) works too; a plain
``SamplerWithoutReplacement``/``RandomSampler`` is turned into the equivalent ``WindowSampler``.
``iter_windows()`` yields every window of the split exactly once in a fixed order (evaluation).

Loading a cache entry never unpickles and never writes: the entry must hold exactly the files curation
writes (:func:`split_layout`, :func:`entry_files`), each listed in its manifest with the right size (and
checksums, see ``ddn_rl.data.cache``), and each ``.memmap`` file is opened read-only (copy-on-write) with
``numpy.memmap`` from the dtype and shape the layout prescribes. Anything else is a
:class:`~ddn_rl.data.cache.CacheIntegrityError` naming the file (``docs/data.md``, "Cache integrity").

The dataset is registered as ``"crosstask"``: ``torchrl.data.datasets.load_dataset("crosstask:train",
horizon=3, config=...)``.

Examples:
    >>> import tempfile
    >>> from ddn_rl.data.toy import write_toy_release
    >>> from ddn_rl.data.curation import CurationConfig
    >>> tmp = tempfile.mkdtemp()
    >>> config = CurationConfig(annotations_root=str(write_toy_release(tmp + "/release")), split="random",
    ...                         vocabulary=133)
    >>> ds = CrossTaskPlanning("train", horizon=3, config=config, root=tmp + "/cache", batch_size=4)
    >>> batch = ds.sample()
    >>> batch.batch_size, batch["observation"].shape, batch["is_init"].shape
    (torch.Size([4, 3]), torch.Size([4, 3, 3200]), torch.Size([4, 3, 1]))
    >>> bool((batch["prev_action"][:, 0] == ds.start_token).all()), ds.feature_source
    (True, 'standin')
    >>> sum(b.shape[0] for b in ds.iter_windows(batch_size=5)) == ds.num_windows
    True
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.datasets import register_dataset
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import (
    RandomSampler,
    Sampler,
    SamplerWithoutReplacement,
    SliceSampler,
)
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter, Writer

from ..utils.io import DiskSpaceError, atomic_write_json, is_no_space
from .annotations import AnnotatedRelease, CrossTaskRelease
from .cache import (
    META_FILE,
    REPORT_FILE,
    VERIFY_MODES,
    CacheIntegrityError,
    build_atomically,
    cache_key,
    check_file_set,
    is_complete,
    read_manifest,
    rebuild_hint,
    resolve_cache_root,
    verify_files,
)
from .curation import (
    CURATION_VERSION,
    DATASET_LABELS,
    SPLITS,
    ConfigError,
    CurationConfig,
    Vocabulary,
    curate,
    validate_horizon,
)
from .feature_sources import make_feature_source
from .features import FEATURE_DIM, FeatureSource
from .queries import OFFLINE_RL_KEYS, offline_rl_entries, start_entry
from .releases import load_release
from .samplers import WindowSampler
from .storages import RowGatherStorage

logger = logging.getLogger(__name__)

#: Version of the on-disk layout of an entry (part of the cache key: entries written before the manifest
#: and the layout record existed are never looked at, a new one is curated next to them).
CACHE_LAYOUT_VERSION = 2
#: ``$DDN_RL_CACHE_VERIFY`` picks the default checksum verification of a load (``sampled``).
VERIFY_ENV = "DDN_RL_CACHE_VERIFY"
_TD_META = "meta.json"  # tensordict's own description of a memmapped folder (plain JSON; never loaded by us)

#: What a window batch carries of the stored frames (``batch_frames``): every step's observation and next
#: observation frames, or the first observation's alone (``start_observation_frames``).
BATCH_FRAMES = ("all", "start")
#: The frame entries of the stored rows, and the batch entry of the window's start frames.
FRAME_KEYS = ("observation_frames", ("next", "observation_frames"))
START_FRAMES_KEY = start_entry(FRAME_KEYS[0])

#: The keys of a window batch (``docs/architecture.md``), besides the optional frames.
WINDOW_KEYS = (
    "observation", ("next", "observation"), "goal_observation", "action", "prev_action", "task", "episode",
    "window", "step_count", "is_init", ("next", "done"), ("next", "terminated"), ("next", "truncated"),
    *OFFLINE_RL_KEYS,
)


def ensure_curated(
    config: CurationConfig,
    horizon: int,
    root: str | os.PathLike | None = None,
    *,
    release: CrossTaskRelease | None = None,
    source: FeatureSource | None = None,
    progress: bool = False,
) -> Path:
    """The cache folder of ``(config, horizon)``, curating it first if no complete copy exists."""
    horizon = validate_horizon(horizon)
    release = release if release is not None else load_release(config)
    source = source if source is not None else make_feature_source(config, release)
    key_inputs = {
        "version": CURATION_VERSION,
        "horizon": horizon,
        "options": config.cache_options(),
        "release": release.fingerprint(),
        "features": source.fingerprint(),
        "layout": CACHE_LAYOUT_VERSION,
    }
    if config.segment_order == "file":  # the content then depends on the files' row order, which fingerprint() omits
        key_inputs["release_order"] = release.order_fingerprint()
    path = resolve_cache_root(root) / config.dataset / f"{source.name}-T{horizon}-{cache_key(key_inputs)}"
    label = DATASET_LABELS[config.dataset]
    if is_complete(path):
        logger.info("loading curated %s windows from the cache %s", label, path)
        return path
    logger.info("curating %s windows (T=%d, %s) into %s", label, horizon, source.describe(), path)

    def build(tmp: Path) -> dict[str, Any]:
        report = curate(release, config, horizon, source, tmp, progress=progress)
        report["cache_path"] = str(path)
        atomic_write_json(tmp / REPORT_FILE, report)
        vocab = Vocabulary.build(release, config.vocabulary)
        splits = {}
        for split in SPLITS:
            f = tmp / f"{split}.windows.npy"
            splits[split] = {"windows": int(np.load(f, allow_pickle=False).shape[0]) if f.exists() else 0,
                             "rows": report["splits"][split]["total"]["steps"]}
        meta = {
            "key_inputs": key_inputs,
            "horizon": horizon,
            "obs_dim": config.obs_dim,
            "num_actions": vocab.size,
            "action_names": vocab.names,
            "action_task_ids": vocab.task_ids,
            "task_ids": release.task_ids,
            "task_names": [t.name for t in release.tasks.values()],
            "features": source.name,
            "features_description": source.describe(),
            "keep_frames": config.keep_frames,
            "frames": config.window().frames,
            "feature_dim": config.window().feature_dim,
            "dataset": config.dataset,
            "splits": splits,
        }
        meta["layout"] = {split: split_layout(meta, split) for split in SPLITS}
        # what curation wrote must be exactly what the loader will accept (catches drift at build time)
        expected = entry_files(meta) - {META_FILE}
        present = {f.relative_to(tmp).as_posix() for f in tmp.rglob("*") if not f.is_dir()}
        if present != expected:
            raise RuntimeError(f"curation wrote {sorted(present - expected)} and not {sorted(expected - present)}: "
                               "the cache layout of ddn_rl.data.dataset.split_layout is out of date")
        for split in SPLITS:
            if meta["splits"][split]["rows"]:
                _check_tensordict_meta(tmp, split, meta["layout"][split])
        return meta

    try:
        return build_atomically(path, build)  # on any error the temporary build folder is removed
    except DiskSpaceError:
        raise
    except OSError as err:
        if not is_no_space(err):
            raise
        raise DiskSpaceError(f"{path.parent}: no space left while curating {path.name} ({err.strerror}"
                             f"{': ' + str(err.filename) if err.filename else ''}); nothing was kept; free some space "
                             "or set data.cache_root to another disk") from None


# ---- the cache layout and its safe, read-only loading --------------------------------------------------
def split_layout(meta: dict[str, Any], split: str) -> dict[str, dict[str, Any]]:
    """``{file under <split>/: {"dtype", "shape"}}`` of the tensors curation writes for ``split``."""
    rows, dim = meta["splits"][split]["rows"], meta["obs_dim"]
    layout = {
        "observation.memmap": ("float32", [rows, dim]),
        "next/observation.memmap": ("float32", [rows, dim]),
        "action.memmap": ("int64", [rows]),
        "task.memmap": ("int64", [rows]),
        "episode.memmap": ("int64", [rows]),
        "next/done.memmap": ("bool", [rows, 1]),
        "next/terminated.memmap": ("bool", [rows, 1]),
        "next/truncated.memmap": ("bool", [rows, 1]),
    }
    if meta["keep_frames"]:
        width = meta.get("feature_dim", FEATURE_DIM)  # entries written before S3D features existed: 3200
        layout["observation_frames.memmap"] = ("float32", [rows, meta["frames"], width])
        layout["next/observation_frames.memmap"] = ("float32", [rows, meta["frames"], width])
    return {name: {"dtype": dtype, "shape": shape} for name, (dtype, shape) in layout.items()}


def entry_files(meta: dict[str, Any]) -> set[str]:
    """Every file of a complete entry but ``manifest.json`` and ``COMPLETE``."""
    files = {META_FILE, REPORT_FILE}
    for split in SPLITS:
        if meta["splits"][split]["rows"]:
            files |= {f"{split}.windows.npy", f"{split}/{_TD_META}", f"{split}/next/{_TD_META}"}
            files |= {f"{split}/{name}" for name in split_layout(meta, split)}
    return files


def _check_tensordict_meta(entry: Path, split: str, layout: dict[str, dict[str, Any]]) -> None:
    """tensordict's ``meta.json`` files of ``split`` declare exactly the layout's tensors (no other key)."""
    for folder in ("", "next/"):
        path = entry / split / folder / _TD_META
        try:
            declared = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise CacheIntegrityError(f"{path}: unreadable ({err}); {rebuild_hint(entry)}") from None
        if not isinstance(declared, dict):
            raise CacheIntegrityError(f"{path}: not a JSON object; {rebuild_hint(entry)}")
        wanted = {n[len(folder):-len(".memmap")] for n in layout if n.startswith(folder) and "/" not in n[len(folder):]}
        if not folder:
            wanted.add("next")
        keys = {k for k, v in declared.items() if isinstance(v, dict)}
        for key in sorted(keys ^ wanted):
            why = "declares an unexpected entry" if key in keys else "lacks the entry"
            raise CacheIntegrityError(f"{path}: {why} {key!r}; {rebuild_hint(entry)}")
        for key in keys:
            rec, name = declared[key], f"{folder}{key}.memmap"
            if key == "next" and not folder:
                ok = rec.get("type") == "TensorDict"
            else:
                ok = rec.get("dtype") == f"torch.{layout[name]['dtype']}" and rec.get("shape") == layout[name]["shape"]
            if not ok:
                raise CacheIntegrityError(f"{path}: entry {key!r} is {rec}, not as curation writes it; {rebuild_hint(entry)}")


def _checked_meta(entry: Path, manifest: dict[str, Any], mode: str) -> dict[str, Any]:
    verify_files(entry, manifest, [META_FILE], mode)  # small: always checksummed in full
    path = entry / META_FILE
    try:
        meta = json.loads(path.read_text())
        ints = [meta["obs_dim"], meta["horizon"], meta["frames"]]
        ints += [meta["splits"][s][k] for s in SPLITS for k in ("rows", "windows")]
        ints += [meta["feature_dim"]] if "feature_dim" in meta else []
        ok = (all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in ints)
              and isinstance(meta["keep_frames"], bool) and isinstance(meta["layout"], dict))
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        ok = False
    if not ok:
        raise CacheIntegrityError(f"{path}: malformed (not as curation writes it); {rebuild_hint(entry)}")
    for split in SPLITS:
        if meta["layout"].get(split) != split_layout(meta, split) or set(meta["layout"]) != set(SPLITS):
            raise CacheIntegrityError(f"{path}: the recorded layout of {split!r} is not the one curation writes; "
                                      f"{rebuild_hint(entry)}")
    return meta


def _default_verify(verify: str | None) -> str:
    verify = verify if verify is not None else (os.environ.get(VERIFY_ENV) or "sampled")
    if verify not in VERIFY_MODES:
        raise ConfigError(f"verify: {verify!r} is not one of {', '.join(map(repr, VERIFY_MODES))} "
                          f"(argument or ${VERIFY_ENV})")
    return verify


def load_cached_split(
    entry: str | os.PathLike, split: str, horizon: int, verify: str | None = None,
) -> tuple[dict[str, Any], TensorDict, torch.Tensor]:
    """``(meta, rows, window_starts)`` of ``split`` from a complete entry: checked, without pickle, read-only.

    The entry must hold exactly :func:`entry_files` (no other file, each a regular file listed in the
    manifest with its size); ``meta.json``, ``report.json``, tensordict's ``meta.json`` files and the window
    index are checksummed in full, the split's ``.memmap`` files as ``verify`` says (``'sampled'``
    default, ``$DDN_RL_CACHE_VERIFY``; see ``ddn_rl.data.cache``). Every tensor is a copy-on-write
    ``numpy.memmap`` of its file (writes to it never reach the file). Raises
    :class:`~ddn_rl.data.cache.CacheIntegrityError` (one line naming the file) otherwise.
    """
    entry = Path(entry)
    mode = _default_verify(verify)
    t0 = time.perf_counter()
    manifest = read_manifest(entry)
    meta = _checked_meta(entry, manifest, mode)
    if meta["horizon"] != horizon:
        raise CacheIntegrityError(f"{entry / META_FILE}: horizon {meta['horizon']}, expected {horizon}; {rebuild_hint(entry)}")
    expected = entry_files(meta)
    check_file_set(entry, manifest, expected)
    # sizes of every file; checksums of this split's files (small ones in full)
    names = sorted(n for n in expected if n != META_FILE)
    mine = [n for n in names if n.startswith((f"{split}/", f"{split}.")) or n == REPORT_FILE]
    verify_files(entry, manifest, [n for n in names if n not in mine], "sizes")
    done = verify_files(entry, manifest, mine, mode)
    layout = meta["layout"][split]
    rows = meta["splits"][split]["rows"]
    if rows == 0:  # the split has no windows: no files (the dataset reports it)
        return meta, TensorDict({}, batch_size=[0]), torch.zeros(0, dtype=torch.int64)
    _check_tensordict_meta(entry, split, layout)
    starts_path = entry / f"{split}.windows.npy"
    try:
        starts = np.load(starts_path, allow_pickle=False)
    except ValueError as err:
        raise CacheIntegrityError(f"{starts_path}: unreadable ({err}); {rebuild_hint(entry)}") from None
    if (starts.dtype != np.int64 or starts.ndim != 1 or len(starts) != meta["splits"][split]["windows"]
            or (len(starts) and (starts[0] < 0 or starts[-1] > rows - horizon or (np.diff(starts) <= 0).any()))):
        raise CacheIntegrityError(f"{starts_path}: not {meta['splits'][split]['windows']} increasing int64 window "
                                  f"starts in [0, {rows - horizon}]; {rebuild_hint(entry)}")
    fields = {}
    for name, rec in layout.items():
        arr = np.memmap(entry / split / name, dtype=np.dtype(rec["dtype"]), mode="c", shape=tuple(rec["shape"]))
        fields[tuple(name[: -len(".memmap")].split("/"))] = torch.from_numpy(arr)
    data = TensorDict(fields, batch_size=[rows])
    if done["mtime_changed"]:
        logger.warning("%d file(s) of %s changed their modification time since curation (copied without -p, or "
                       "written to?); their full checksums match: %s", len(done["mtime_changed"]), entry,
                       ", ".join(done["mtime_changed"]))
    logger.debug("verified %s (%s, %.1f MB checksummed) in %.3f s", entry, mode, done["bytes_checksummed"] / 1e6,
                 time.perf_counter() - t0)
    return meta, data, torch.from_numpy(np.array(starts))


def verify_cache_entry(entry: str | os.PathLike, verify: str = "full") -> dict[str, Any]:
    """Check a whole entry (every split) as a load would, by default with full checksums; returns a summary."""
    entry = Path(entry)
    mode = _default_verify(verify)
    manifest = read_manifest(entry)
    meta = _checked_meta(entry, manifest, mode)
    expected = entry_files(meta)
    check_file_set(entry, manifest, expected)
    done = verify_files(entry, manifest, sorted(expected), mode)
    for split in SPLITS:
        if meta["splits"][split]["rows"]:
            load_cached_split(entry, split, meta["horizon"], "sizes")
    return {"entry": str(entry), "verify": mode, "files": done["files"], "bytes_checksummed": done["bytes_checksummed"]}


class CrossTaskPlanning(BaseDatasetExperienceReplay):
    """Procedure-planning windows of one CrossTask split (see the module doc).

    Args:
        split: ``'train'``, ``'val'`` or ``'test'``.
        horizon: ``T``, the number of steps per window (>= 1).
        config: every curation option (default: ``CurationConfig()``: PDPP split, 105 actions,
            stand-in features).
        root: cache root (default ``$DDN_RL_CACHE``, else the user cache dir ``~/.cache/ddn_rl``).
        batch_size: windows per ``sample()``.
        sampler: a TorchRL sampler (default: shuffled :class:`WindowSampler`); see the module doc.
        shard: ``(rank, world_size)``: this rank's part of the windows, for ``sample()`` and
            ``iter_windows()``.
        seed: seed of the default sampler's epoch permutations (needed for consistent shards).
        progress: show a progress bar if the split must be curated first.
        writer, transform, collate_fn, pin_memory, prefetch: as for any TorchRL replay buffer
            (``transform`` sees the flat rows, before they are cut into windows).
        verify: checksum verification of the cached files: ``'sampled'`` (default, or
            ``$DDN_RL_CACHE_VERIFY``), ``'full'`` or ``'sizes'``; see :func:`load_cached_split`.
        release: the parsed annotations of ``config`` (default: parsed here, see
            :func:`~ddn_rl.data.releases.load_release`); pass one to share a parse across the splits
            and storage variants of the same annotations (it is only read).
        batch_frames: with ``config.keep_frames``, what a batch carries of the frames: ``'all'`` (default:
            ``observation_frames`` and ``("next", "observation_frames")`` of every step) or ``'start'``
            (``start_observation_frames`` alone, the first observation's: a sixth of the frame rows at
            T = 3; the rest of the batch is the same, and ``transform`` sees rows without frames). Not a
            curation option: the cache entry is the same.
    """

    def __init__(
        self,
        split: str = "train",
        horizon: int = 3,
        config: CurationConfig | None = None,
        *,
        root: str | os.PathLike | None = None,
        batch_size: int = 256,
        sampler: Sampler | None = None,
        shard: tuple[int, int] | None = None,
        seed: int | None = None,
        progress: bool = False,
        writer: Writer | None = None,
        transform: Callable | None = None,
        collate_fn: Callable | None = None,
        pin_memory: bool = False,
        prefetch: int | None = None,
        verify: str | None = None,
        release: CrossTaskRelease | AnnotatedRelease | None = None,
        batch_frames: str = "all",
    ):
        if split not in SPLITS:
            raise ConfigError(f"split: {split!r} is not one of {', '.join(map(repr, SPLITS))}")
        self.split = split
        self._horizon = validate_horizon(horizon)
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ConfigError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
        self.config = config if config is not None else CurationConfig()
        if batch_frames not in BATCH_FRAMES:
            raise ConfigError(f"data.batch_frames: expected one of {', '.join(BATCH_FRAMES)}, got {batch_frames!r}")
        if batch_frames == "start" and not self.config.keep_frames:
            raise ConfigError("data.batch_frames: 'start' needs data.keep_frames=true (no frames are stored without it)")
        self.batch_frames = batch_frames
        self.root = resolve_cache_root(root)
        verify = _default_verify(verify)
        if release is not None and getattr(release, "dataset", self.config.dataset) != self.config.dataset:
            raise ConfigError(f"release: holds {release.dataset!r} annotations, but data.dataset is {self.config.dataset!r}")
        self._cache_path = ensure_curated(self.config, self._horizon, self.root, release=release, progress=progress)
        self._meta, data, self._window_starts = load_cached_split(self._cache_path, split, self._horizon, verify)
        info = self._meta["splits"][split]
        if info["windows"] == 0:
            raise ConfigError(
                f"split {split!r} has no {self._horizon}-step windows with these options "
                f"(split={self.config.split!r}, val_fraction={self.config.val_fraction}, "
                f"short_video={self.config.short_video!r}); see {self._cache_path / REPORT_FILE}"
            )
        self._row_window = torch.full((data.shape[0],), -1, dtype=torch.int64)
        self._row_window[self._window_starts] = torch.arange(len(self._window_starts))
        rank, world = shard if shard is not None else (0, 1)
        if not (isinstance(rank, int) and isinstance(world, int) and 0 <= rank < world):
            raise ConfigError(f"shard: expected (rank, world_size) with 0 <= rank < world_size, got {shard!r}")
        self.shard = (rank, world)
        self._windows_per_batch = batch_size
        self._start_frames = None
        if batch_frames == "start":  # the storage leaves the frames out; _to_windows gathers the start's alone
            self._start_frames = data.get(FRAME_KEYS[0])
            data = data.exclude(*FRAME_KEYS)
        sampler = self._window_sampler(sampler, seed)
        super().__init__(
            storage=RowGatherStorage(data),
            sampler=sampler,
            writer=writer if writer is not None else ImmutableDatasetWriter(),
            collate_fn=collate_fn,
            pin_memory=pin_memory,
            prefetch=prefetch,
            batch_size=batch_size * self._horizon,
            transform=transform,
        )

    def _window_sampler(self, sampler: Sampler | None, seed: int | None) -> Sampler:
        shard = self.shard if self.shard[1] > 1 else None
        if sampler is None:
            return WindowSampler(self._window_starts, self._horizon, shard=shard, seed=seed)
        if isinstance(sampler, WindowSampler):
            return sampler
        if isinstance(sampler, SliceSampler):
            if sampler.slice_len not in (None, self._horizon):
                raise ConfigError(f"sampler: SliceSampler slice_len={sampler.slice_len} must equal horizon={self._horizon}")
            return sampler
        if type(sampler) in (SamplerWithoutReplacement, RandomSampler):
            logger.info("using %s over windows (each sample is a whole %d-step window)", type(sampler).__name__, self._horizon)
            if type(sampler) is RandomSampler:
                return WindowSampler(self._window_starts, self._horizon, shard=shard, seed=seed)
            return WindowSampler(self._window_starts, self._horizon, shuffle=sampler.shuffle,
                                 drop_last=sampler.drop_last, shard=shard, seed=seed)
        return sampler

    # ---- BaseDatasetExperienceReplay -------------------------------------------------------------------
    @property
    def data_path_root(self) -> Path:
        return self.root / self.config.dataset

    @property
    def data_path(self) -> Path:
        return self._cache_path

    def _is_downloaded(self) -> bool:
        return is_complete(self._cache_path)

    # ---- what the models need ----------------------------------------------------------------------------
    @property
    def cache_path(self) -> Path:
        return self._cache_path

    @property
    def horizon(self) -> int:
        return self._horizon

    @property
    def obs_dim(self) -> int:
        return int(self._meta["obs_dim"])

    @property
    def num_actions(self) -> int:
        """``A``: 105 merged actions or 133 task steps."""
        return int(self._meta["num_actions"])

    @property
    def start_token(self) -> int:
        """The ``prev_action`` of a window's first step: ``A``."""
        return self.num_actions

    @property
    def action_names(self) -> list[str]:
        return list(self._meta["action_names"])

    @property
    def action_task_ids(self) -> list[list[str]]:
        """For each action, the ids of the tasks it occurs in."""
        return [list(t) for t in self._meta["action_task_ids"]]

    @property
    def task_ids(self) -> list[str]:
        """CrossTask task ids; the ``task`` entry of a batch indexes this list."""
        return list(self._meta["task_ids"])

    @property
    def task_names(self) -> list[str]:
        return list(self._meta["task_names"])

    @property
    def dataset(self) -> str:
        """``'crosstask'``, ``'coin'`` or ``'niv'``: whose annotations the windows come from."""
        return self._meta.get("dataset", "crosstask")

    @property
    def feature_source(self) -> str:
        """``'real'`` or ``'standin'``: which features every number from this dataset was computed on."""
        return self._meta["features"]

    @property
    def num_windows(self) -> int:
        """Windows in this split (all shards together)."""
        return int(len(self._window_starts))

    @property
    def window_starts(self) -> torch.Tensor:
        """The first storage row of every window, in window order."""
        return self._window_starts

    @property
    def report(self) -> dict[str, Any]:
        """The curation report of all splits (also ``cache_path / 'report.json'``)."""
        import json

        return json.loads((self._cache_path / REPORT_FILE).read_text())

    # ---- windows ------------------------------------------------------------------------------------------
    def _to_windows(self, flat: TensorDictBase, rows: torch.Tensor, windows: torch.Tensor | None = None) -> TensorDict:
        T = self._horizon
        if flat.shape[0] % T:
            raise RuntimeError(f"the sampler returned {flat.shape[0]} rows, not a multiple of horizon {T}")
        B = flat.shape[0] // T
        rows = rows.reshape(B, T)
        if windows is None:
            consecutive = (rows == rows[:, :1] + torch.arange(T)).all()
            windows = self._row_window[rows[:, 0]]
            if not consecutive or (windows < 0).any():
                raise RuntimeError(
                    f"the sampler returned rows that are not whole {T}-step windows of one video; use the default "
                    f"WindowSampler or SliceSampler(slice_len={T}, traj_key='episode', strict_length=True)"
                )
        flat = flat.reshape(B, T)
        action = flat["action"]
        prev = torch.cat([torch.full((B, 1), self.start_token, dtype=action.dtype), action[:, :-1]], dim=1)
        last = torch.zeros(B, T, 1, dtype=torch.bool)
        last[:, -1] = True
        first = torch.zeros(B, T, 1, dtype=torch.bool)
        first[:, 0] = True
        next_obs = flat["next", "observation"]
        # every step's goal is the window's last observation: one [B, 1, D] copy, expanded (not a [B, T, D] one;
        # an in-place op on the whole tensor fails, and a write to one step's goal is every step's)
        goal = next_obs[:, -1:].clone().expand_as(next_obs)
        steps = torch.arange(T).expand(B, T).clone()
        out = {
            "observation": flat["observation"],
            ("next", "observation"): next_obs,
            "goal_observation": goal,
            "action": action,
            "prev_action": prev,
            "task": flat["task"],
            "episode": flat["episode"],
            "window": windows.unsqueeze(1).expand(B, T).clone(),
            "step_count": steps,
            "is_init": first,
            ("next", "done"): last,
            ("next", "terminated"): last.clone(),
            ("next", "truncated"): last.clone(),
            **offline_rl_entries(goal, action, steps, last),
        }
        if self._start_frames is not None:
            # step 0 of a [B, T, F, D] buffer (the rest never written nor shown): the strides every step's frames
            # had, so a model sees the same input layout (Linear takes another kernel on a contiguous [B, F, D]
            # input, and its results would move in the last bit)
            src = self._start_frames
            start = torch.empty(B, T, *src.shape[1:], dtype=src.dtype)
            torch.index_select(src, 0, rows[:, 0], out=start[:, 0])
            out[START_FRAMES_KEY] = start[:, :1].expand_as(start)
        elif FRAME_KEYS[0] in flat.keys():
            for key in FRAME_KEYS:
                out[key] = flat[key]
        return TensorDict(out, batch_size=[B, T])

    def sample(self, batch_size: int | None = None, return_info: bool = False):
        """``batch_size`` windows (default: the constructor's) as a ``[B, T]`` TensorDict."""
        B = self._windows_per_batch if batch_size is None else int(batch_size)
        flat, info = super().sample(B * self._horizon, return_info=True)
        index = info["index"]
        if isinstance(index, tuple):
            index = index[0]
        out = self._to_windows(flat, torch.as_tensor(index).reshape(-1))
        return (out, info) if return_info else out

    def window_positions(self, shard: tuple[int, int] | None = None) -> range:
        """The window ids of ``shard`` (default: the dataset's): a contiguous block, in window order."""
        rank, world = shard if shard is not None else self.shard
        n = self.num_windows
        return range(rank * n // world, (rank + 1) * n // world)

    def iter_windows(self, batch_size: int | None = None, shard: tuple[int, int] | None = None) -> Iterator[TensorDict]:
        """Every window of the split (or of ``shard``) exactly once, in window order, as ``[b, T]`` batches.

        Shards are contiguous blocks, so concatenating the ranks' outputs in rank order gives the
        global order.
        """
        B = self._windows_per_batch if batch_size is None else int(batch_size)
        positions = self.window_positions(shard)
        offsets = torch.arange(self._horizon)
        storage = self._storage
        for lo in range(positions.start, positions.stop, B):
            windows = torch.arange(lo, min(lo + B, positions.stop))
            rows = (self._window_starts[windows].unsqueeze(-1) + offsets).reshape(-1)
            yield self._to_windows(storage[rows], rows, windows)

    def get_windows(self, windows: torch.Tensor) -> TensorDict:
        """The windows with the given ids as a ``[len(windows), T]`` batch."""
        windows = torch.as_tensor(windows, dtype=torch.int64).reshape(-1)
        rows = (self._window_starts[windows].unsqueeze(-1) + torch.arange(self._horizon)).reshape(-1)
        return self._to_windows(self._storage[rows], rows, windows)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(split={self.split!r}, horizon={self._horizon}, windows={self.num_windows}, "
                f"obs_dim={self.obs_dim}, num_actions={self.num_actions}, features={self.feature_source!r}, "
                f"sampler={self._sampler!r}, cache={str(self._cache_path)!r})")


register_dataset("crosstask", CrossTaskPlanning, replace=True)
