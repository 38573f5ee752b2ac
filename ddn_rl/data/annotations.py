"""Parse a CrossTask annotation release into ``Task``, ``Segment`` and ``VideoAnnotation`` objects.

The official layout (Zhukov et al., CVPR 2019) is read from any root::

    <root>/crosstask_release/tasks_primary.txt    (or <root>/tasks_primary.txt directly)
                             tasks_related.txt
                             videos.csv
                             videos_val.csv
                             annotations/<task id>_<YouTube id>.csv
    <root>/actions_105.json                       (optional; the vendored copy is used if absent)
    <root>/splits/{pdpp,plate}.json               (optional; the vendored copies are used if absent)

``load_crosstask()`` with no root parses the copy vendored in ``ddn_rl/assets/crosstask`` (BSD-3).
Every malformed input raises :class:`AnnotationError` naming the file and line.

Examples:
    >>> import tempfile
    >>> from ddn_rl.data.toy import write_toy_release
    >>> root = write_toy_release(tempfile.mkdtemp(), num_tasks=2, videos_per_task=3)
    >>> release = load_crosstask(root)
    >>> len(release.tasks), len(release.videos)
    (2, 6)
    >>> video = release.videos[0]
    >>> len(video.segments) >= 3, video.segments[0].start <= video.segments[1].start
    (True, True)
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar

logger = logging.getLogger(__name__)

#: The vendored copy of the release (same layout as ``../shared/data/crosstask``).
VENDORED_ROOT = Path(__file__).resolve().parent.parent / "assets" / "crosstask"


class AnnotationError(ValueError):
    """An annotation file (CrossTask, COIN, NIV) is missing or malformed; the message names the file (and line or key)."""


@dataclass(frozen=True)
class Segment:
    """One annotated step segment: ``step`` is the 1-based step number within the task."""

    step: int
    start: float
    end: float


@dataclass(frozen=True)
class Task:
    """A CrossTask task: ``id`` (e.g. ``"23521"``), ``name``, ``url`` and its ordered ``steps`` (names)."""

    id: str
    name: str
    steps: tuple[str, ...]
    url: str = ""

    @property
    def num_steps(self) -> int:
        return len(self.steps)


@dataclass(frozen=True)
class VideoAnnotation:
    """The step segments of one video, sorted by start time (ties by end, then step).

    ``file_order``: the positions in ``segments`` of the annotation file's rows, in file order (``None``:
    the file lists them sorted). Some files hold two annotation passes back to back, which sorting
    interleaves; PDPP and SCHEMA read the rows in file order (``segments_in("file")``).
    """

    task: str
    vid: str
    segments: tuple[Segment, ...]
    file_order: tuple[int, ...] | None = None

    @property
    def steps(self) -> tuple[int, ...]:
        """The 1-based step numbers in time order."""
        return tuple(s.step for s in self.segments)

    def segments_in(self, order: str = "time") -> tuple[Segment, ...]:
        """The segments sorted by ``"time"`` or in the annotation file's row order (``"file"``)."""
        if order == "file" and self.file_order is not None:
            return tuple(self.segments[i] for i in self.file_order)
        return self.segments


@dataclass
class CrossTaskRelease:
    """A parsed release. ``videos`` are the annotated videos of the primary tasks, sorted by
    (task order in ``tasks_primary.txt``, YouTube id); their position is the stable ``episode`` id."""

    root: Path
    tasks: dict[str, Task]
    related_tasks: dict[str, Task]
    videos: list[VideoAnnotation]
    val_videos: list[tuple[str, str]]
    listed_videos: list[tuple[str, str, str]]
    actions_105: dict[str, int]
    split_files: dict[str, Path] = field(default_factory=dict)

    dataset: ClassVar[str] = "crosstask"
    #: ``vocabulary`` option -> how its ids are made: ``actions_105`` ("map") or the task steps in order ("steps")
    vocabulary_kinds: ClassVar[dict[int, str]] = {105: "map", 133: "steps"}

    @property
    def action_map(self) -> dict[str, int]:
        """The map of the ``'map'`` vocabulary (105): ``actions_105``."""
        return self.actions_105

    @property
    def num_segments(self) -> int:
        return sum(len(v.segments) for v in self.videos)

    @property
    def task_ids(self) -> list[str]:
        """Primary task ids in file order; ``task_ids.index(t)`` is the ``task`` index used in batches."""
        return list(self.tasks)

    def step_name(self, task: str, step: int) -> str:
        """The name of 1-based ``step`` of ``task``."""
        return self.tasks[task].steps[step - 1]

    def split_lists(self, name: str) -> dict[str, list[tuple[str, str]]]:
        """The ``train``/``test`` (task, vid) lists of a published split (``"pdpp"`` or ``"plate"``)."""
        if name not in self.split_files:
            raise AnnotationError(f"no split file for {name!r} (known: {sorted(self.split_files)})")
        path = self.split_files[name]
        try:
            data = json.loads(path.read_text())
            lists = {
                part: [(str(e["task"]), str(e["vid"])) for e in data[part]] for part in ("train", "test")
            }
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise AnnotationError(f"{path}: not a split file with 'train'/'test' lists of {{task, vid}}: {err}")
        both = set(lists["train"]) & set(lists["test"])
        if both:
            raise AnnotationError(f"{path}: {len(both)} videos are in both train and test, e.g. {sorted(both)[0]}")
        return lists

    def order_fingerprint(self) -> str:
        """A hash of the annotation files' row orders (part of the cache key of ``segment_order='file'``)."""
        h = hashlib.sha256()
        for v in self.videos:
            if v.file_order is not None:
                h.update(f"{v.task}|{v.vid}|{','.join(map(str, v.file_order))}\n".encode())
        return h.hexdigest()[:16]

    def fingerprint(self) -> str:
        """A hash of everything curation reads from the release (tasks, segments, action map, splits)."""
        h = hashlib.sha256()
        for t in self.tasks.values():
            h.update(f"T|{t.id}|{t.name}|{'|'.join(t.steps)}\n".encode())
        for v in self.videos:
            h.update(f"V|{v.task}|{v.vid}|".encode())
            h.update(";".join(f"{s.step},{s.start!r},{s.end!r}" for s in v.segments).encode() + b"\n")
        for task, vid in self.val_videos:
            h.update(f"L|{task}|{vid}\n".encode())
        h.update(json.dumps(self.actions_105, sort_keys=True).encode())
        for name in sorted(self.split_files):
            h.update(name.encode() + self.split_files[name].read_bytes())
        return h.hexdigest()[:16]


#: Reads a split's two list files (train, test) into ``{"train": [(task, vid)], "test": [...]}``.
SplitReader = Callable[[Path, Path], dict[str, list[tuple[str, str]]]]


@dataclass
class AnnotatedRelease:
    """A parsed COIN or NIV release: what curation reads from any release, as from :class:`CrossTaskRelease`.

    ``videos`` are sorted by (task order, video id); their position is the stable ``episode`` id.
    ``vocabulary_kinds``: ``{size: "steps" | "map"}`` (task steps in task order, or ``action_map``'s ids).
    ``split_files``: split name -> the files it is read from (train, test); ``split_readers`` parse them.
    ``notes``: counts of what parsing left out (e.g. videos without segments), added to the report.
    """

    dataset: str
    root: Path
    tasks: dict[str, Task]
    videos: list[VideoAnnotation]
    action_map: dict[str, int]
    vocabulary_kinds: dict[int, str]
    split_files: dict[str, tuple[Path, ...]] = field(default_factory=dict)
    split_readers: dict[str, SplitReader] = field(default_factory=dict)
    fixed_splits: dict[str, dict[str, list[tuple[str, str]]]] = field(default_factory=dict)
    missing_splits: dict[str, str] = field(default_factory=dict)
    notes: dict[str, int] = field(default_factory=dict)

    @property
    def num_segments(self) -> int:
        return sum(len(v.segments) for v in self.videos)

    @property
    def task_ids(self) -> list[str]:
        """Task ids in release order; ``task_ids.index(t)`` is the ``task`` index used in batches."""
        return list(self.tasks)

    def step_name(self, task: str, step: int) -> str:
        return self.tasks[task].steps[step - 1]

    def split_lists(self, name: str) -> dict[str, list[tuple[str, str]]]:
        """The ``train``/``test`` (task, vid) lists of split ``name`` (read from its files, or fixed by the release)."""
        if name in self.fixed_splits:
            lists = self.fixed_splits[name]
        elif name in self.split_files:
            lists = self.split_readers[name](*self.split_files[name])
        else:
            hint = self.missing_splits.get(name, "")
            raise AnnotationError(f"no split files for {name!r} of {self.dataset} {hint}".rstrip())
        both = set(lists["train"]) & set(lists["test"])
        if both:
            where = ", ".join(map(str, self.split_files.get(name, (self.root,))))
            raise AnnotationError(f"{where}: {len(both)} videos are in both train and test, e.g. {sorted(both)[0]}")
        return lists

    def order_fingerprint(self) -> str:
        """A hash of the annotation rows' file order (part of the cache key of ``segment_order='file'``)."""
        h = hashlib.sha256()
        for v in self.videos:
            if v.file_order is not None:
                h.update(f"{v.task}|{v.vid}|{','.join(map(str, v.file_order))}\n".encode())
        return h.hexdigest()[:16]

    def fingerprint(self) -> str:
        """A hash of everything curation reads from the release (tasks, segments, action map, split files)."""
        h = hashlib.sha256(f"dataset|{self.dataset}\n".encode())
        for t in self.tasks.values():
            h.update(f"T|{t.id}|{t.name}|{'|'.join(t.steps)}\n".encode())
        for v in self.videos:
            h.update(f"V|{v.task}|{v.vid}|".encode())
            h.update(";".join(f"{s.step},{s.start!r},{s.end!r}" for s in v.segments).encode() + b"\n")
        h.update(json.dumps(self.action_map, sort_keys=True).encode())
        for name in sorted(self.fixed_splits):
            h.update(f"F|{name}|".encode() + json.dumps(self.fixed_splits[name], sort_keys=True).encode())
        for name in sorted(self.split_files):
            for path in self.split_files[name]:
                h.update(name.encode() + path.read_bytes())
        return h.hexdigest()[:16]


def _read_text(path: Path, what: str) -> str:
    """The file as UTF-8 text; unreadable or non-UTF-8 content is an :class:`AnnotationError` naming the line."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise AnnotationError(f"{path}: cannot read {what}: {err.strerror or err}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise AnnotationError(f"{path}:{line}: not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start}); "
                              f"the {what} must be UTF-8") from None


def _csv_rows(path: Path, what: str):
    """``(line number, row)`` of a UTF-8 CSV file; one the csv module rejects (e.g. a field over its limit of
    131,072 characters) is an :class:`AnnotationError` naming the line."""
    reader = csv.reader(io.StringIO(_read_text(path, what), newline=""))
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as err:
            raise AnnotationError(f"{path}:{reader.line_num}: malformed {what}: {err}") from None
        yield reader.line_num, row


def _release_dir(root: Path) -> Path:
    if (root / "crosstask_release" / "tasks_primary.txt").is_file():
        return root / "crosstask_release"
    if (root / "tasks_primary.txt").is_file():
        return root
    raise AnnotationError(
        f"{root}: not a CrossTask release root (expected {root}/crosstask_release/tasks_primary.txt "
        f"or {root}/tasks_primary.txt)"
    )


def parse_tasks(path: Path) -> dict[str, Task]:
    """Parse ``tasks_primary.txt``/``tasks_related.txt``: blocks of id, name, url, #steps, steps, blank."""
    path = Path(path)
    lines = _read_text(path, "task file").splitlines()
    tasks: dict[str, Task] = {}
    i = 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        block = lines[i : i + 5]
        first = i + 1
        if len(block) < 5 or not all(x.strip() for x in block):
            raise AnnotationError(f"{path}:{first}: task block must have 5 non-empty lines (id, name, url, #steps, steps)")
        tid, name, url, n_steps, steps = (x.strip() for x in block)
        if not tid.isdigit():
            raise AnnotationError(f"{path}:{first}: task id {tid!r} is not a number")
        try:
            n = int(n_steps)
        except ValueError:
            raise AnnotationError(f"{path}:{first + 3}: number of steps {n_steps!r} is not an integer") from None
        names = tuple(s.strip() for s in steps.split(","))
        if n != len(names) or not all(names):
            raise AnnotationError(f"{path}:{first + 4}: task {tid} declares {n} steps but lists {len(names)}")
        if tid in tasks:
            raise AnnotationError(f"{path}:{first}: task {tid} defined twice")
        tasks[tid] = Task(id=tid, name=name, steps=names, url=url)
        i += 5
    return tasks


def parse_video_list(path: Path) -> list[tuple[str, str, str]]:
    """Parse ``videos.csv``/``videos_val.csv``: rows ``<task id>,<YouTube id>,<URL>``."""
    path = Path(path)
    rows = []
    for lineno, row in _csv_rows(path, "video list"):
        if not row or not "".join(row).strip():
            continue
        if len(row) != 3 or not row[0].strip().isdigit() or not row[1].strip():
            raise AnnotationError(f"{path}:{lineno}: expected '<task id>,<YouTube id>,<URL>', got {','.join(row)[:200]!r}")
        rows.append((row[0].strip(), row[1].strip(), row[2].strip()))
    return rows


def parse_annotation(path: Path, task: Task) -> tuple[Segment, ...]:
    """Parse one ``annotations/<task>_<vid>.csv`` (rows ``step,start,end``), checked against ``task``."""
    return _sorted_with_order(_parse_rows(path, task))[0]


def _sorted_with_order(segments: list[Segment]) -> tuple[tuple[Segment, ...], tuple[int, ...] | None]:
    """The segments sorted by (start, end, step), and the sorted positions of the file's rows (None: already sorted)."""
    keys = [(seg.start, seg.end, seg.step) for seg in segments]
    if all(a <= b for a, b in zip(keys, keys[1:])):
        return tuple(segments), None
    rank = sorted(range(len(segments)), key=keys.__getitem__)
    position = [0] * len(rank)
    for k, i in enumerate(rank):
        position[i] = k
    order = None if rank == list(range(len(rank))) else tuple(position)
    return tuple(segments[i] for i in rank), order


def _parse_rows(path: Path, task: Task) -> list[Segment]:
    """The segments of one annotation file in file order (every row checked)."""
    path = Path(path)
    segments = []
    for lineno, row in _csv_rows(path, "annotation file"):
        if not row or not "".join(row).strip():
            continue
        where = f"{path}:{lineno}"
        if len(row) != 3:
            raise AnnotationError(f"{where}: expected 'step,start,end', got {','.join(row)[:200]!r}")
        try:
            step = int(row[0])
            start, end = float(row[1]), float(row[2])
        except ValueError:
            raise AnnotationError(f"{where}: expected an integer step and two numbers, got {','.join(row)[:200]!r}") from None
        if not (math.isfinite(start) and math.isfinite(end)):
            raise AnnotationError(f"{where}: times must be finite, got start={start} end={end}")
        if not 1 <= step <= task.num_steps:
            raise AnnotationError(f"{where}: step {step} is outside task {task.id}'s steps 1..{task.num_steps}")
        if start < 0 or end < 0:
            raise AnnotationError(f"{where}: negative time (start={start}, end={end})")
        if end < start:
            raise AnnotationError(f"{where}: end {end} < start {start}")
        segments.append(Segment(step, start, end))
    if not segments:
        raise AnnotationError(f"{path}: no segments")
    return segments


def load_crosstask(root: str | Path | None = None) -> CrossTaskRelease:
    """Parse a CrossTask release (``root=None``: the vendored copy; see the module doc for the layout).

    Examples:
        >>> release = load_crosstask()
        >>> len(release.tasks), len(release.videos), len(release.actions_105)
        (18, 2750, 133)
    """
    root = VENDORED_ROOT if root is None else Path(root).expanduser().resolve()
    rel = _release_dir(root)
    tasks = parse_tasks(rel / "tasks_primary.txt")
    if not tasks:
        raise AnnotationError(f"{rel / 'tasks_primary.txt'}: no tasks (expected blocks of 5 lines: id, name, url, #steps, steps)")
    related_path = rel / "tasks_related.txt"
    related = parse_tasks(related_path) if related_path.is_file() else {}
    listed = parse_video_list(rel / "videos.csv") if (rel / "videos.csv").is_file() else []
    val = [(t, v) for t, v, _ in parse_video_list(rel / "videos_val.csv")] if (rel / "videos_val.csv").is_file() else []

    ann_dir = rel / "annotations"
    if not ann_dir.is_dir():
        raise AnnotationError(f"{ann_dir}: annotation folder not found")
    order = {t: i for i, t in enumerate(tasks)}
    videos = []
    for path in sorted(ann_dir.glob("*.csv")):
        task_id, sep, vid = path.stem.partition("_")
        if not sep or not task_id.isdigit() or not vid:
            raise AnnotationError(f"{path}: annotation file name must be '<task id>_<YouTube id>.csv'")
        if task_id not in tasks:
            raise AnnotationError(f"{path}: annotation for unknown task {task_id} (not in {rel / 'tasks_primary.txt'})")
        videos.append(VideoAnnotation(task_id, vid, *_sorted_with_order(_parse_rows(path, tasks[task_id]))))
    videos.sort(key=lambda v: (order[v.task], v.vid))

    actions_path = root / "actions_105.json"
    if not actions_path.is_file():
        actions_path = VENDORED_ROOT / "actions_105.json"
    try:
        actions = {str(k): int(v) for k, v in json.loads(actions_path.read_text())["map"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise AnnotationError(f"{actions_path}: expected {{'map': {{'<task>_<step>': id}}}}: {err}") from err

    split_files = {}
    for name in ("pdpp", "plate"):
        for base in (root, VENDORED_ROOT):
            if (base / "splits" / f"{name}.json").is_file():
                split_files[name] = base / "splits" / f"{name}.json"
                break
    release = CrossTaskRelease(root, tasks, related, videos, val, listed, actions, split_files)
    logger.info("parsed CrossTask release %s: %d tasks, %d videos, %d segments",
                root, len(tasks), len(videos), release.num_segments)
    return release
