"""``S3DFeatureSource``: the S3D ``processed_data`` features that P3IV, PDPP and SCHEMA distribute.

P3IV extracted them (``raw_data_process/encode_*.py``) with the S3D network trained on HowTo100M
(MIL-NCE): one 512-d ``video_embedding`` per 16 frames of video decoded at 16 fps, i.e. **one row per
second**, and saved one file per video: a *pickled dict* named ``.npy`` (the York archives
``CrossTask_s3d.zip``, ``COIN_s3d.zip``, ``NIV_s3d.zip``), with at least::

    frames_features  float (seconds, 512)   the per-second video embeddings (what this source reads)
    steps_features   float (steps, 512)     the text embeddings of the step names
    num_steps, steps_ids, steps_starts, steps_ends, name, cls, cls_name, duration, ...

PDPP's 1,536-d observation is three of these seconds concatenated (``data_load_mlp.py``, ``M = 3``):
here ``observation=custom frames=3 reduce=concat``; ``data.feature_dim`` reads files of another width.
The files are read **without running code** (``ddn_rl.data._pickle``: plain values and numpy arrays
only); ``.npz`` archives and plain ``.npy`` arrays (``(seconds, D)``) are read too.

Where a video's file is looked for, in ``<features_root>/processed_data/``, ``<features_root>/full_npy/``
or ``<features_root>`` itself (the first that exists):

* CrossTask: ``<task id>_<YouTube id>.npy`` (PDPP's and SCHEMA's loaders);
* COIN: ``<class>_<recipe_type>_<YouTube id>.npy`` as distributed, or ``<YouTube id>.npy`` (SCHEMA
  renames them, ``tools/rename_coin_feat.py``);
* NIV: ``<task>_<NNNN>.npy``.

Only ``frames_features`` is read; the steps come from the dataset's annotations (``data.annotations_root``).

Examples:
    >>> import tempfile
    >>> from ddn_rl.data.annotations import Segment, Task, VideoAnnotation
    >>> from ddn_rl.data.toy import write_toy_s3d_features
    >>> video = VideoAnnotation("7", "abc", (Segment(1, 0.5, 2.0),))
    >>> root = tempfile.mkdtemp()
    >>> _ = write_toy_s3d_features(root, [video], {"7": Task("7", "Toy", ("a",))}, dim=8)
    >>> source = S3DFeatureSource(root, dim=8)
    >>> source.num_seconds(video), source.read(video, np.array([1, 2])).shape
    (7, (2, 8))
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ._pickle import load_plain_pickle
from .features import FeatureError, FeatureSource, MissingFeaturesError

if TYPE_CHECKING:
    from .annotations import VideoAnnotation

#: The key of the per-second features in a processed_data dict.
FRAMES_KEY = "frames_features"
FOLDERS = ("processed_data", "full_npy")


def read_processed_file(path: str | os.PathLike) -> np.ndarray:
    """The ``frames_features`` array of one processed_data file (a pickled dict, an ``.npz`` or an ``.npy``).

    Raises :class:`~ddn_rl.data.features.FeatureError` naming the file if it cannot be read, names
    anything but plain values and numpy arrays, or has no ``frames_features``.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise FeatureError(f"{path}: cannot read the S3D feature file: {err.strerror or err}") from None
    if not data:
        raise FeatureError(f"{path}: empty file (0 bytes)")
    try:
        if data[:4] == b"PK\x03\x04":  # an .npz archive
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                if FRAMES_KEY not in archive.files:
                    raise FeatureError(f"{path}: no {FRAMES_KEY!r} in the archive (has {sorted(archive.files)[:8]})")
                return archive[FRAMES_KEY]
        if data[:6] == b"\x93NUMPY":
            buf = io.BytesIO(data)
            version = np.lib.format.read_magic(buf)
            header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in header:
                raise ValueError(f".npy format version {version} (only 1.0 and 2.0 are read)")
            _, _, dtype = header[version](buf)
            if not dtype.hasobject:
                return np.load(io.BytesIO(data), allow_pickle=False)  # a plain (seconds, D) array
            obj = load_plain_pickle(data[buf.tell():], arrays=True)  # np.save of a dict: a pickled object array
            obj = obj.item() if isinstance(obj, np.ndarray) and obj.shape == () else obj
        else:
            obj = load_plain_pickle(data, arrays=True)
    except FeatureError:
        raise
    except Exception as err:  # noqa: BLE001 - a refused global, a cut or damaged pickle/archive/header
        why = " ".join(str(err).split())[:200] or type(err).__name__
        raise FeatureError(f"{path}: not a readable S3D feature file (a pickled dict with {FRAMES_KEY!r}): {why}") from None
    if not isinstance(obj, dict):
        raise FeatureError(f"{path}: holds a {type(obj).__name__}, expected a dict with {FRAMES_KEY!r}")
    if FRAMES_KEY not in obj:
        raise FeatureError(f"{path}: no {FRAMES_KEY!r} key (has {sorted(map(str, obj))[:8]})")
    return obj[FRAMES_KEY]


class S3DFeatureSource(FeatureSource):
    """Per-second S3D features from processed_data files (see the module doc).

    Args:
        root: ``data.features_root``: the folder holding ``processed_data/`` (or ``full_npy/``), or the
            folder of files itself.
        dim: the width every file must have (512 unless ``data.feature_dim`` says otherwise).
        task_names: task id -> name (COIN's class names, for its ``<class>_<recipe_type>_<vid>.npy`` files).
    """

    name = "s3d"

    def __init__(self, root: str | os.PathLike, dim: int = 512, task_names: dict[str, str] | None = None):
        root = Path(root).expanduser()
        if not root.is_dir():
            raise MissingFeaturesError(f"{root}: S3D feature folder not found (data.features_root is the folder holding "
                                       "processed_data/ or full_npy/)")
        self.root = root.resolve()
        self.folder = next((self.root / f for f in FOLDERS if (self.root / f).is_dir()), self.root)
        self.dim = int(dim)
        self.task_names = dict(task_names or {})
        with os.scandir(self.folder) as it:
            self._files = {e.name for e in it if e.name.endswith(".npy") and e.is_file()}
        self._open: tuple[str, np.ndarray] | None = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = None
        return state

    def candidates(self, video: VideoAnnotation) -> list[str]:
        """The file names a video's features may have, in the order they are looked for."""
        names = [f"{video.task}_{video.vid}.npy", f"{video.vid}.npy"]
        if video.task in self.task_names:
            names.append(f"{self.task_names[video.task]}_{video.task}_{video.vid}.npy")
        return names

    def path(self, video: VideoAnnotation) -> Path:
        name = next((n for n in self.candidates(video) if n in self._files), self.candidates(video)[0])
        return self.folder / name

    def available(self, video: VideoAnnotation) -> bool:
        return any(n in self._files for n in self.candidates(video))

    def _array(self, video: VideoAnnotation) -> np.ndarray:
        path = self.path(video)
        if self._open is not None and self._open[0] == str(path):
            return self._open[1]
        if not self.available(video):
            raise MissingFeaturesError(f"{path}: no S3D feature file for video {video.vid} (task {video.task}; "
                                       f"looked for {', '.join(self.candidates(video))} in {self.folder})")
        arr = read_processed_file(path)
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != self.dim:
            shape = tuple(arr.shape) if isinstance(arr, np.ndarray) else type(arr).__name__
            raise FeatureError(f"{path}: {FRAMES_KEY} has shape {shape}, expected (seconds, {self.dim}); "
                               "data.feature_dim sets the width if every file has another")
        if arr.dtype.kind != "f":
            raise FeatureError(f"{path}: {FRAMES_KEY} has dtype {arr.dtype}, expected floats")
        if arr.shape[0] == 0:
            raise FeatureError(f"{path}: {FRAMES_KEY} has no rows")
        if arr.dtype.itemsize > 4:  # float64: a finite value past float32's range would become inf when cast
            big = np.abs(arr) > np.finfo(np.float32).max
            if big.any():
                rows = np.flatnonzero(big.any(axis=1))[:10].tolist()
                raise FeatureError(f"{path}: {FRAMES_KEY} holds values beyond float32's range (|x| > 3.4e38) "
                                   f"in second(s) {rows}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        self._open = (str(path), arr)
        return arr

    def num_seconds(self, video: VideoAnnotation) -> int:
        return int(self._array(video).shape[0])

    def read(self, video: VideoAnnotation, seconds: np.ndarray) -> np.ndarray:
        arr = self._array(video)
        seconds = np.asarray(seconds, dtype=np.int64)
        if seconds.size and (seconds.min() < 0 or seconds.max() >= arr.shape[0]):
            raise FeatureError(f"{self.path(video)}: seconds {seconds.min()}..{seconds.max()} requested, "
                               f"the file has {arr.shape[0]} rows")
        rows = arr[seconds]
        bad = ~np.isfinite(rows).all(axis=1)
        if bad.any():
            raise FeatureError(f"{self.path(video)}: NaN or inf in second(s) {seconds[bad][:10].tolist()}")
        return rows

    def fingerprint(self) -> str:
        """The folder, the width, and the count, total size and newest modification time of its ``.npy`` files."""
        from ddn_rl.data.features import npy_folder_stats

        count, size, newest = npy_folder_stats(self.folder)
        digest = hashlib.sha256(f"{self.folder}|{self.dim}|{count}|{size}|{newest}".encode()).hexdigest()[:16]
        return f"s3d:{digest}"

    def describe(self) -> str:
        return f"S3D processed_data features ({self.dim}-d per second) from {self.folder}"
