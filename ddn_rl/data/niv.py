"""Parse the NIV annotations (narrated instructional videos, Alayrac et al., CVPR 2016) into an :class:`AnnotatedRelease`.

NIV has 5 tasks (changing a tire, making coffee, CPR, jumping a car, repotting a plant), 150 videos and
48 steps. The layout read is the one the peers' loaders read (P3IV's ``datasets/NIV_dataloader.py``,
SCHEMA's ``dataset/niv/``)::

    <root>/csvs/<task>_<NNNN>.csv     one row per step segment: <STEP NAME>,<start seconds>,<end seconds>
    <root>/niv_task.json              optional: {"<task name>": ["<step>", ...]}, each task's steps in order

The video id is the file's stem (``changing_tire_0001``), the task its prefix (``changing_tire``). Step
names are matched without regard to case or repeated spaces (the files write ``GET THINGS OUT``, the
task file ``get things out``). With ``niv_task.json`` each task's steps and their order are the file's
(its tasks are matched to the file prefixes by their steps), so the 48-action vocabulary (the tasks'
steps in task order) is SCHEMA's ``niv_action_idx.json``; without it, a task's steps are the names its
files use, sorted alphabetically, and the tasks are sorted by prefix. Rows are kept in file order too
(``segment_order: file``): 44 of the 148 files SCHEMA's repository holds list steps out of time order,
and 8 have overlapping steps. NIV's licence is not stated with its release, so nothing of it ships with ddn_rl.

The peers' split files, read from ``data.split_root`` (default: ``<root>``): PDPP's ``train70.json`` /
``test30.json`` (lists of ``{"feature": ".../<video>.npy", "task_id": k}``; split ``pdpp``), SCHEMA's
``niv_train.json`` / ``niv_valid.json`` (``{"<video>": {...}}``; split ``schema``), and P3IV's
``niv_t3_datasplit.pth`` (a pickle of ``{"train": [("<video>.csv", ...), ...], "test": [...]}``, read
without running code; split ``p3iv``; it lists the videos with more than 3 steps only).

Examples:
    >>> import tempfile
    >>> from ddn_rl.data.toy import write_toy_niv
    >>> release = load_niv(write_toy_niv(tempfile.mkdtemp(), videos_per_task=3))
    >>> len(release.tasks), len(release.videos), sum(t.num_steps for t in release.tasks.values())
    (5, 15, 48)
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections import defaultdict
from pathlib import Path

from ._pickle import load_plain_pickle
from .annotations import (
    AnnotatedRelease,
    AnnotationError,
    Segment,
    Task,
    VideoAnnotation,
    _csv_rows,
    _read_text,
    _sorted_with_order,
)

logger = logging.getLogger(__name__)

CSV_FOLDER = "csvs"
TASK_FILE = "niv_task.json"
#: split name -> the peer's (train, test) files, or its one file holding both
PEER_SPLIT_FILES = {"pdpp": ("train70.json", "test30.json"), "schema": ("niv_train.json", "niv_valid.json"),
                    "p3iv": ("niv_t3_datasplit.pth",)}
_WHERE = {"pdpp": "MCG-NJU/PDPP, dataset/NIV/", "schema": "WenliangGuo/SCHEMA, dataset/niv/",
          "p3iv": "WenliangGuo/SCHEMA, dataset/niv/ (P3IV's split)"}
_VIDEO = re.compile(r"^(?P<task>.+)_(?P<number>\d+)$")


def step_key(name: str) -> str:
    """How step names are compared: lower case, single spaces (``"GET  THINGS OUT"`` -> ``"get things out"``)."""
    return " ".join(name.split()).lower()


def _json(path: Path, what: str):
    text = _read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise AnnotationError(f"{path}:{err.lineno}:{err.colno}: not valid JSON ({err.msg}); the {what} is damaged") from None
    except (ValueError, RecursionError) as err:  # a number over Python's 4,300-digit limit, nesting too deep
        raise AnnotationError(f"{path}: not readable JSON ({' '.join(str(err).split())[:160] or type(err).__name__}); "
                              f"the {what} is damaged") from None


def parse_niv_csv(path: str | Path) -> list[tuple[str, float, float]]:
    """The ``(step name, start, end)`` rows of one NIV annotation file, in file order (every row checked)."""
    path = Path(path)
    rows = []
    for lineno, row in _csv_rows(path, "NIV annotation file"):
        if not row or not "".join(row).strip():
            continue
        where = f"{path}:{lineno}"
        if len(row) != 3 or not row[0].strip():
            raise AnnotationError(f"{where}: expected '<STEP NAME>,<start>,<end>', got {','.join(row)[:200]!r}")
        try:
            start, end = float(row[1]), float(row[2])
        except ValueError:
            raise AnnotationError(f"{where}: expected a step name and two numbers, got {','.join(row)[:200]!r}") from None
        if not (math.isfinite(start) and math.isfinite(end)):
            raise AnnotationError(f"{where}: times must be finite, got start={start} end={end}")
        if start < 0 or end < start:
            raise AnnotationError(f"{where}: expected 0 <= start <= end, got start={start} end={end}")
        rows.append((row[0].strip(), start, end))
    if not rows:
        raise AnnotationError(f"{path}: no segments")
    return rows


def parse_task_file(path: str | Path) -> dict[str, tuple[str, ...]]:
    """``niv_task.json``: ``{"<task name>": ["<step>", ...]}`` (SCHEMA's file), each task's steps in order."""
    path = Path(path)
    data = _json(path, "NIV task file")
    if not isinstance(data, dict) or not data:
        raise AnnotationError(f"{path}: expected {{\"<task name>\": [\"<step>\", ...]}}")
    out = {}
    for name, steps in data.items():
        if not isinstance(steps, list) or not steps or not all(isinstance(s, str) and s.strip() for s in steps):
            raise AnnotationError(f"{path}: task {name!r}: expected a non-empty list of step names")
        keys = [step_key(s) for s in steps]
        if len(set(keys)) != len(keys):
            raise AnnotationError(f"{path}: task {name!r} lists a step twice")
        out[str(name)] = tuple(" ".join(s.split()) for s in steps)
    return out


def _match_tasks(names_of: dict[str, set[str]], task_file: dict[str, tuple[str, ...]], path: Path,
                 first_file: dict[str, Path]) -> dict[str, str]:
    """File prefix -> task name of ``niv_task.json``: the one task whose steps hold every name the prefix's files use."""
    steps = {name: {step_key(s) for s in ss} for name, ss in task_file.items()}
    match, taken = {}, {}
    for prefix, used in sorted(names_of.items()):
        fits = [name for name, ss in steps.items() if used <= ss]
        if not fits:
            best = max(steps, key=lambda n: len(used & steps[n]))
            extra = sorted(used - steps[best])
            raise AnnotationError(f"{first_file[prefix]}: task {prefix!r} uses step(s) {extra[:3]} that no task of {path} "
                                  f"lists (closest: {best!r})")
        if len(fits) > 1:
            raise AnnotationError(f"{path}: the steps of task {prefix!r} fit several tasks ({', '.join(map(repr, fits))})")
        if fits[0] in taken:
            raise AnnotationError(f"{path}: tasks {taken[fits[0]]!r} and {prefix!r} both match {fits[0]!r}")
        taken[fits[0]] = prefix
        match[prefix] = fits[0]
    return match


def _vid_of(name: str, path: Path, what: str) -> str:
    stem = Path(str(name).replace("\\", "/")).name
    for ext in (".npy", ".csv"):
        stem = stem[: -len(ext)] if stem.endswith(ext) else stem
    if not _VIDEO.match(stem):
        raise AnnotationError(f"{path}: {what} {name!r} is not a NIV video ('<task>_<number>')")
    return stem


def _task_of(vid: str) -> str:
    return _VIDEO.match(vid).group("task")


def read_pdpp_list(path: Path) -> list[tuple[str, str]]:
    """PDPP's ``train70.json`` / ``test30.json``: ``[{"feature": ".../<video>.npy", "task_id": k}, ...]``."""
    data = _json(path, "NIV split file")
    if not isinstance(data, list) or not all(isinstance(e, dict) and isinstance(e.get("feature"), str) for e in data):
        raise AnnotationError(f"{path}: expected PDPP's list of {{\"feature\": \".../<video>.npy\", \"task_id\": k}}")
    return [(_task_of(v), v) for v in (_vid_of(e["feature"], path, "feature") for e in data)]


def read_schema_list(path: Path) -> list[tuple[str, str]]:
    """SCHEMA's ``niv_train.json`` / ``niv_valid.json``: ``{"<video>": {"task": ..., "steps": [...]}, ...}``."""
    data = _json(path, "NIV split file")
    if not isinstance(data, dict):
        raise AnnotationError(f"{path}: expected SCHEMA's {{\"<video>\": {{...}}}}")
    return [(_task_of(v), v) for v in (_vid_of(k, path, "video") for k in data)]


def read_p3iv_split(path: Path) -> dict[str, list[tuple[str, str]]]:
    """P3IV's ``niv_t3_datasplit.pth``: a pickle of ``{"train": [("<video>.csv", ...), ...], "test": [...]}``.

    Read without running code (plain values only, ``ddn_rl.data._pickle``); its entries are windows, so
    a video appears once per window and is listed once here.
    """
    try:
        data = load_plain_pickle(path.read_bytes())
    except Exception as err:  # noqa: BLE001 - a refused global, a damaged or cut pickle, an unreadable file
        raise AnnotationError(f"{path}: not P3IV's split pickle of plain values: {' '.join(str(err).split())[:200]}") from None
    if not isinstance(data, dict) or not {"train", "test"} <= set(data):
        raise AnnotationError(f"{path}: expected {{'train': [...], 'test': [...]}} (P3IV's split)")
    out = {}
    for part in ("train", "test"):
        entries = data[part]
        if not isinstance(entries, (list, tuple)) or not all(isinstance(e, (list, tuple)) and e and isinstance(e[0], str)
                                                             for e in entries):
            raise AnnotationError(f"{path}: {part!r}: expected a list of ('<video>.csv', ...) windows")
        vids = dict.fromkeys(_vid_of(e[0], path, "video") for e in entries)
        out[part] = [(_task_of(v), v) for v in vids]
    return out


def _read_lists(reader):
    def read(train: Path, test: Path) -> dict[str, list[tuple[str, str]]]:
        return {"train": reader(train), "test": reader(test)}
    return read


_READERS = {"pdpp": _read_lists(read_pdpp_list), "schema": _read_lists(read_schema_list), "p3iv": read_p3iv_split}


def load_niv(root: str | Path, split_root: str | Path | None = None) -> AnnotatedRelease:
    """Parse ``<root>/csvs/*.csv`` (and ``<root>/niv_task.json`` if present); see the module doc."""
    root = Path(root).expanduser().resolve()
    folder = root / CSV_FOLDER
    if not folder.is_dir():
        raise AnnotationError(f"{folder}: NIV annotation folder not found (data.annotations_root is the folder holding "
                              f"csvs/<task>_<NNNN>.csv)")
    files = sorted(folder.glob("*.csv"))
    if not files:
        raise AnnotationError(f"{folder}: no NIV annotation files (<task>_<NNNN>.csv)")
    rows_of, names_of, first_file = {}, defaultdict(set), {}
    for path in files:
        m = _VIDEO.match(path.stem)
        if m is None:
            raise AnnotationError(f"{path}: NIV annotation file name must be '<task>_<number>.csv'")
        rows_of[path.stem] = (m.group("task"), path, parse_niv_csv(path))
        names_of[m.group("task")].update(step_key(r[0]) for r in rows_of[path.stem][2])
        first_file.setdefault(m.group("task"), path)
    task_path = root / TASK_FILE
    if task_path.is_file():
        task_file = parse_task_file(task_path)
        match = _match_tasks(names_of, task_file, task_path, first_file)
        order = [p for name in task_file for p, n in match.items() if n == name]
        tasks = {p: Task(p, match[p], task_file[match[p]]) for p in order}
    else:
        tasks = {p: Task(p, p, tuple(sorted(names_of[p]))) for p in sorted(names_of)}
    position = {p: {step_key(s): k for k, s in enumerate(t.steps, start=1)} for p, t in tasks.items()}
    rank = {p: i for i, p in enumerate(tasks)}
    videos = []
    for vid, (task, path, rows) in rows_of.items():
        segments = [Segment(position[task][step_key(name)], start, end) for name, start, end in rows]
        videos.append(VideoAnnotation(task, vid, *_sorted_with_order(segments)))
    videos.sort(key=lambda v: (rank[v.task], v.vid))
    lists = Path(split_root).expanduser().resolve() if split_root is not None else root
    split_files, missing = {}, {}
    for name, pair in PEER_SPLIT_FILES.items():
        if all((lists / f).is_file() for f in pair):
            split_files[name] = tuple(lists / f for f in pair)
        else:
            missing[name] = f"(looked for {' + '.join(pair)} in {lists}: the peer's files, {_WHERE[name]}; set data.split_root)"
    release = AnnotatedRelease(
        dataset="niv", root=root, tasks=tasks, videos=videos, action_map={}, vocabulary_kinds={48: "steps"},
        split_files=split_files, split_readers={n: _READERS[n] for n in split_files}, missing_splits=missing,
    )
    logger.info("parsed NIV annotations %s: %d tasks, %d videos, %d segments%s", root, len(tasks), len(videos),
                release.num_segments, f" (steps from {task_path})" if task_path.is_file() else "")
    return release
