"""Per-second video features behind one interface: real ``.npy`` files or the stand-in renderer.

A :class:`FeatureSource` answers, for an annotated video, how many seconds of features it has and
the features of any set of seconds, as float32 ``[len(seconds), 3200]`` in the CrossTask column
layout (:data:`BLOCKS`: I3D 0-1023, ResNet-152 1024-3071, VGG audio 3072-3199). Curation asks only
for the seconds its observation windows need, so neither source ever materialises a whole video
collection (the real one is 30 GB).

Examples:
    >>> import os, tempfile, numpy as np
    >>> from ddn_rl.data.annotations import Segment, VideoAnnotation
    >>> root = tempfile.mkdtemp(); os.makedirs(os.path.join(root, "crosstask_features"))
    >>> np.save(os.path.join(root, "crosstask_features", "abc.npy"),
    ...         np.arange(5 * 3200, dtype=np.float32).reshape(5, 3200))
    >>> video = VideoAnnotation("1", "abc", (Segment(1, 0.5, 2.0),))
    >>> source = NpyFeatureSource(root)
    >>> source.num_seconds(video), source.read(video, np.array([1, 3]))[:, 0].tolist()
    (5, [3200.0, 9600.0])
"""

from __future__ import annotations

import abc
import hashlib
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .annotations import VideoAnnotation

logger = logging.getLogger(__name__)

#: Width of a CrossTask per-second feature vector.
FEATURE_DIM = 3200
#: Column blocks of the CrossTask features: name -> (first column, end column).
BLOCKS = {"i3d": (0, 1024), "resnet": (1024, 3072), "audio": (3072, 3200)}



def npy_folder_stats(folder) -> tuple[int, int, int]:
    """``(count, total size, newest mtime in ns)`` of the ``.npy`` files directly in ``folder`` (a cache fingerprint)."""
    count = size = newest = 0
    with os.scandir(folder) as it:
        for entry in it:
            if entry.name.endswith(".npy") and entry.is_file():
                st = entry.stat()
                count, size, newest = count + 1, size + st.st_size, max(newest, st.st_mtime_ns)
    return count, size, newest

class FeatureError(ValueError):
    """A feature file is missing, of the wrong shape or dtype, or holds NaN/inf; names the file."""


class MissingFeaturesError(FeatureError, FileNotFoundError):
    """A video has no feature file."""


def _why_unreadable(path: Path, err: Exception) -> str:
    """Why ``np.load`` refused a ``.npy`` file, in words: empty, cut short (its header's shape needs more bytes
    than the file holds), or numpy's own message."""
    size = path.stat().st_size
    if size == 0:
        return "empty file (0 bytes)"
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}[version]
            shape, _, dtype = read_header(fh)
            offset = fh.tell()
    except Exception:  # noqa: BLE001 - no readable header: numpy's message says why
        return " ".join(str(err).split())[:200]
    needed = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if not dtype.hasobject and size < needed:
        return (f"truncated: its header says shape {tuple(shape)} {dtype} ({needed:,} bytes with the header), "
                f"the file holds {size:,} bytes")
    return " ".join(str(err).split())[:200]


class FeatureSource(abc.ABC):
    """Per-second features of annotated videos. ``name`` is ``'real'``, ``'standin'`` or ``'standin_v2'``."""

    name: str = ""

    @abc.abstractmethod
    def num_seconds(self, video: VideoAnnotation) -> int:
        """Number of feature rows (seconds) the video has."""

    @abc.abstractmethod
    def read(self, video: VideoAnnotation, seconds: np.ndarray) -> np.ndarray:
        """Features of the given seconds (int array, each in ``[0, num_seconds)``): float32 ``[n, 3200]``."""

    @abc.abstractmethod
    def fingerprint(self) -> str:
        """A string that changes whenever the features this source returns could change (cache key)."""

    def available(self, video: VideoAnnotation) -> bool:
        """Whether the video has features at all (a real source may lack files)."""
        return True

    def describe(self) -> str:
        """One line for logs and reports saying which features these are."""
        return self.name


class NpyFeatureSource(FeatureSource):
    """The real CrossTask features: ``<root>/crosstask_features/<vid>.npy``, float32 ``(seconds, 3200)``.

    Files are opened memory-mapped (``np.load(mmap_mode='r')``) and only the requested rows are read;
    those rows are checked for NaN/inf. The header (shape, dtype) is checked on every open.
    """

    name = "real"

    def __init__(self, root: str | os.PathLike):
        root = Path(root).expanduser()
        folder = root / "crosstask_features"
        if not folder.is_dir():
            raise MissingFeaturesError(f"{folder}: feature folder not found (expected <root>/crosstask_features/<vid>.npy)")
        self.root = root.resolve()
        self.folder = self.root / "crosstask_features"
        self._open: tuple[str, np.ndarray] | None = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = None  # never pickle an open memory map (workers reopen files)
        return state

    def path(self, video: VideoAnnotation) -> Path:
        return self.folder / f"{video.vid}.npy"

    def available(self, video: VideoAnnotation) -> bool:
        return self.path(video).is_file()

    def _array(self, video: VideoAnnotation) -> np.ndarray:
        path = self.path(video)
        if self._open is not None and self._open[0] == str(path):
            return self._open[1]
        if not path.is_file():
            raise MissingFeaturesError(f"{path}: no feature file for video {video.vid} (task {video.task})")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as err:  # noqa: BLE001 - OSError, ValueError, EOFError (empty or cut file), a bad header
            raise FeatureError(f"{path}: not a readable .npy array: {_why_unreadable(path, err)}") from None
        if arr.ndim != 2 or arr.shape[1] != FEATURE_DIM:
            raise FeatureError(f"{path}: shape {tuple(arr.shape)}, expected (seconds, {FEATURE_DIM})")
        if arr.dtype != np.float32:
            raise FeatureError(f"{path}: dtype {arr.dtype}, expected float32")
        if arr.shape[0] == 0:
            raise FeatureError(f"{path}: no rows")
        self._open = (str(path), arr)
        return arr

    def num_seconds(self, video: VideoAnnotation) -> int:
        return int(self._array(video).shape[0])

    def read(self, video: VideoAnnotation, seconds: np.ndarray) -> np.ndarray:
        arr = self._array(video)
        seconds = np.asarray(seconds, dtype=np.int64)
        if seconds.size and (seconds.min() < 0 or seconds.max() >= arr.shape[0]):
            raise FeatureError(
                f"{self.path(video)}: seconds {seconds.min()}..{seconds.max()} requested, file has {arr.shape[0]} rows"
            )
        rows = np.ascontiguousarray(arr[seconds], dtype=np.float32)
        bad = ~np.isfinite(rows).all(axis=1)
        if bad.any():
            raise FeatureError(f"{self.path(video)}: NaN or inf in second(s) {seconds[bad][:10].tolist()}")
        return rows

    def fingerprint(self) -> str:
        """The folder, and the count, total size and newest modification time of its ``.npy`` files."""
        count, size, newest = npy_folder_stats(self.folder)
        digest = hashlib.sha256(f"{self.folder}|{count}|{size}|{newest}".encode()).hexdigest()[:16]
        return f"real:{digest}"

    def describe(self) -> str:
        return f"real CrossTask features from {self.folder}"
