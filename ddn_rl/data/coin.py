"""Parse COIN's annotation file (``COIN.json``, Tang et al., CVPR 2019) into an :class:`AnnotatedRelease`.

COIN's documented layout::

    {"database": {"<YouTube id>": {"recipe_type": 116, "class": "PractisePoleVault", "subset": "training",
                                   "annotation": [{"id": "373", "segment": [21.0, 22.5], "label": "begin to run up"},
                                                  ...],
                                   "start": ..., "end": ..., "duration": ..., "video_url": ...}, ...}}

``recipe_type`` is the task (180 of them), ``id`` the step (778, each belonging to one task), ``segment``
its start and end in seconds (floats), ``subset`` COIN's own split. ``data.annotations_root`` is the
folder holding ``COIN.json`` (or the file itself); COIN's annotations cannot be redistributed, so
nothing of it ships with ddn_rl. A task's steps are its step ids in increasing order; the 778-action
vocabulary is COIN's ``id - 1`` (what PDPP and SCHEMA train on).

The peers' split files, read from ``data.split_root`` (default: the annotations folder), are lists of
``{"<YouTube id>": <the COIN.json entry>}``: PDPP's ``coin_train_70.json`` / ``coin_test_30.json``
(split ``pdpp``) and P3IV's ``coin_train.json`` / ``coin_valid.json`` (SCHEMA's copies, also named
``p3iv_train_split.json`` / ``p3iv_test_split.json``; split ``p3iv``). P3IV's own files for that split,
``train_split.pickle`` / ``test_split.pickle`` (pickled lists of YouTube ids; SCHEMA's ``coin_valid.json``
lists the 2,797 ids of its ``test_split.pickle`` in the same order), are read too, without running code.
Only their video ids and tasks are read: the annotations always come from ``COIN.json``.

Every malformed input raises :class:`~ddn_rl.data.annotations.AnnotationError`, one line naming the
file and the key (a truncated or damaged file: the line and column where the JSON breaks).

Examples:
    >>> import tempfile
    >>> from ddn_rl.data.toy import write_toy_coin
    >>> release = load_coin(write_toy_coin(tempfile.mkdtemp(), num_tasks=2, videos_per_task=4))
    >>> len(release.tasks), len(release.videos), release.dataset
    (2, 8, 'coin')
    >>> task = release.tasks[release.videos[0].task]
    >>> len(release.split_lists("official")["test"]) > 0, task.num_steps >= 1
    (True, True)
"""

from __future__ import annotations

import json
import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from ._pickle import load_plain_pickle
from .annotations import (
    AnnotatedRelease,
    AnnotationError,
    Segment,
    Task,
    VideoAnnotation,
    _read_text,
    _sorted_with_order,
)

logger = logging.getLogger(__name__)

COIN_FILE = "COIN.json"
SUBSETS = {"training": "train", "testing": "test"}
#: split name -> the peers' (train, test) list files, in the order they are looked for
PEER_SPLIT_FILES = {
    "pdpp": [("coin_train_70.json", "coin_test_30.json")],
    "p3iv": [("coin_train.json", "coin_valid.json"), ("p3iv_train_split.json", "p3iv_test_split.json"),
             ("train_split.pickle", "test_split.pickle")],
}
_WHERE = {"pdpp": "MCG-NJU/PDPP, dataset/coin/",
          "p3iv": "WenliangGuo/SCHEMA, dataset/coin/, or P3IV's datasets/COIN_assets/"}


def _load_json(path: Path, what: str) -> Any:
    text = _read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        at_end = err.pos >= len(text.rstrip()) - 2 or err.msg.startswith("Unterminated string")  # the input ran out
        cut = " (the file ends there: truncated?)" if at_end else ""
        raise AnnotationError(f"{path}:{err.lineno}:{err.colno}: not valid JSON ({err.msg}){cut}; "
                              f"the {what} is damaged") from None
    except (ValueError, RecursionError) as err:  # a number over Python's 4,300-digit limit, nesting too deep
        raise AnnotationError(f"{path}: not readable JSON ({' '.join(str(err).split())[:160] or type(err).__name__}); "
                              f"the {what} is damaged") from None


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _step_id(value: Any) -> int | None:
    """COIN writes step ids as strings (``"373"``); an int is accepted too."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, str) and value.strip().isdigit():
        return int(value)
    return None


def _task_id(value: Any) -> str | None:
    step = _step_id(value)
    return None if step is None else str(step)


def parse_coin_database(path: str | Path):
    """``(tasks, videos, action_map, subsets, skipped)`` of a ``COIN.json`` (see the module doc).

    ``subsets``: ``(task, vid) -> "train" | "test"`` from each entry's ``subset``; ``skipped``: the
    number of entries with an empty ``annotation`` list (left out, as no window can come from them).
    """
    path = Path(path)
    data = _load_json(path, "COIN annotation file")
    if not isinstance(data, dict) or not isinstance(data.get("database"), dict):
        if isinstance(data, dict) and "database" in data:
            got = f"a {type(data['database']).__name__} under \"database\""
        else:
            got = f"keys {sorted(data)[:5]}" if isinstance(data, dict) else type(data).__name__
        raise AnnotationError(f"{path}: expected {{\"database\": {{<video id>: {{...}}}}}} (COIN's layout), got {got}")
    rows: list[tuple[str, str, list[tuple[int, float, float, str]]]] = []
    classes: dict[str, tuple[str, str]] = {}  # task -> (name, first video)
    subsets: dict[tuple[str, str], str] = {}
    labels: dict[int, tuple[str, str]] = {}  # step id -> (label, first video)
    owner: dict[int, tuple[str, str]] = {}  # step id -> (task, first video)
    skipped = 0
    for vid, entry in data["database"].items():
        where = f"{path}: database[{vid!r}]"
        if not isinstance(entry, dict):
            raise AnnotationError(f"{where}: expected an object, got {type(entry).__name__}")
        task = _task_id(entry.get("recipe_type"))
        if task is None:
            raise AnnotationError(f"{where}.recipe_type: expected the task's integer id, got {entry.get('recipe_type')!r}")
        name = entry.get("class", task)
        if not isinstance(name, str) or not name:
            raise AnnotationError(f"{where}.class: expected the task's name, got {name!r}")
        first_name, first_vid = classes.setdefault(task, (name, vid))
        if first_name != name:
            missing = [w for w, e in ((vid, entry), (first_vid, data["database"][first_vid])) if "class" not in e]
            hint = f" (no 'class' key in video {missing[0]!r}: the task's id stands for its name)" if missing else ""
            raise AnnotationError(f"{where}.class: {name!r}, but task {task} is {first_name!r} in video {first_vid!r}{hint}")
        subset = entry.get("subset")
        if not isinstance(subset, str) or subset not in SUBSETS:
            raise AnnotationError(f"{where}.subset: {subset!r} is not one of {', '.join(map(repr, SUBSETS))}")
        annotation = entry.get("annotation")
        if not isinstance(annotation, list):
            raise AnnotationError(f"{where}.annotation: expected a list of segments, got {type(annotation).__name__}")
        if not annotation:
            skipped += 1
            continue
        segs = []
        for i, seg in enumerate(annotation):
            at = f"{where}.annotation[{i}]"
            if not isinstance(seg, dict):
                raise AnnotationError(f"{at}: expected {{id, segment, label}}, got {type(seg).__name__}")
            step = _step_id(seg.get("id"))
            if step is None or step < 1:
                raise AnnotationError(f"{at}.id: expected a step id >= 1, got {seg.get('id')!r}")
            times = seg.get("segment")
            pair = [_number(t) for t in times] if isinstance(times, list) else []
            if len(pair) != 2 or None in pair:
                raise AnnotationError(f"{at}.segment: expected [start, end] in seconds, got {times!r}")
            start, end = pair
            if not (math.isfinite(start) and math.isfinite(end)):
                raise AnnotationError(f"{at}.segment: times must be finite, got {times!r}")
            if start < 0 or end < start:
                raise AnnotationError(f"{at}.segment: expected 0 <= start <= end, got {times!r}")
            label = seg.get("label")
            if not isinstance(label, str) or not label.strip():
                raise AnnotationError(f"{at}.label: expected the step's name, got {label!r}")
            first_label, first_vid = labels.setdefault(step, (label, vid))
            if first_label != label:
                raise AnnotationError(f"{at}.label: step {step} is {label!r} here and {first_label!r} in video {first_vid!r}")
            first_task, first_vid = owner.setdefault(step, (task, vid))
            if first_task != task:
                raise AnnotationError(f"{at}.id: step {step} belongs to task {first_task} (video {first_vid!r}), "
                                      f"not to task {task}: COIN's steps are task-specific")
            segs.append((step, start, end, label))
        rows.append((task, vid, segs))
        subsets[(task, vid)] = SUBSETS[subset]
    if not rows:
        raise AnnotationError(f"{path}: no annotated video in database")
    steps_of: dict[str, list[int]] = defaultdict(list)
    for step, (task, _) in sorted(owner.items()):
        steps_of[task].append(step)
    order = sorted(steps_of, key=int)
    tasks = {t: Task(t, classes[t][0], tuple(labels[s][0] for s in steps_of[t])) for t in order}
    position = {s: (t, k) for t in order for k, s in enumerate(steps_of[t], start=1)}
    action_map = {f"{t}_{k}": s - 1 for s, (t, k) in position.items()}
    rank = {t: i for i, t in enumerate(order)}
    videos = [VideoAnnotation(task, vid, *_sorted_with_order([Segment(position[s][1], a, b) for s, a, b, _ in segs]))
              for task, vid, segs in rows]
    videos.sort(key=lambda v: (rank[v.task], v.vid))
    return tasks, videos, action_map, subsets, skipped


def read_coin_list(path: str | Path) -> list[tuple[str, str]]:
    """The ``(task, vid)`` entries of a peer's COIN split file: a list of ``{"<video id>": {"recipe_type": ...}}``."""
    path = Path(path)
    data = _load_json(path, "COIN split file")
    if not isinstance(data, list):
        raise AnnotationError(f"{path}: expected a list of {{<video id>: <COIN entry>}} (the peers' split layout), "
                              f"got {type(data).__name__}")
    out = []
    for i, item in enumerate(data):
        if not isinstance(item, dict) or len(item) != 1:
            raise AnnotationError(f"{path}: item {i}: expected {{<video id>: <COIN entry>}} with one key, got {str(item)[:120]!r}")
        (vid, entry), = item.items()
        task = _task_id(entry.get("recipe_type")) if isinstance(entry, dict) else None
        if task is None:
            raise AnnotationError(f"{path}: item {i} ({vid!r}): expected an entry with an integer recipe_type")
        out.append((task, vid))
    return out


def read_p3iv_pickle(path: str | Path, task_of: dict[str, str]) -> list[tuple[str, str]]:
    """The ``(task, vid)`` entries of P3IV's ``train_split.pickle`` / ``test_split.pickle``: a pickled list of
    YouTube ids, read without running code (plain values only); the task of an id is COIN.json's
    (``task_of``; ``""`` for an id COIN.json lacks, counted as listed but not annotated)."""
    path = Path(path)
    try:
        data = load_plain_pickle(path.read_bytes())
    except Exception as err:  # noqa: BLE001 - a refused global, a damaged or cut pickle, an unreadable file
        raise AnnotationError(f"{path}: not P3IV's COIN split pickle of plain values: {' '.join(str(err).split())[:200]}") from None
    if not isinstance(data, (list, tuple)) or not all(isinstance(v, str) and v for v in data):
        raise AnnotationError(f"{path}: expected a list of YouTube ids (P3IV's COIN split)")
    return [(task_of.get(vid, ""), vid) for vid in data]


def _read_pair(train: Path, test: Path) -> dict[str, list[tuple[str, str]]]:
    return {"train": read_coin_list(train), "test": read_coin_list(test)}


def _pickle_reader(task_of: dict[str, str]):
    def read(train: Path, test: Path) -> dict[str, list[tuple[str, str]]]:
        return {"train": read_p3iv_pickle(train, task_of), "test": read_p3iv_pickle(test, task_of)}
    return read


def _find(root: Path) -> Path:
    if root.is_file():
        return root
    if (root / COIN_FILE).is_file():
        return root / COIN_FILE
    raise AnnotationError(f"{root}: no {COIN_FILE} here (data.annotations_root is the folder holding COIN's "
                          f"annotation file, or the file itself)")


def load_coin(root: str | Path, split_root: str | Path | None = None) -> AnnotatedRelease:
    """Parse ``<root>/COIN.json`` and find the peers' split files under ``split_root`` (default: its folder)."""
    path = _find(Path(root).expanduser().resolve())
    tasks, videos, action_map, subsets, skipped = parse_coin_database(path)
    folder = Path(split_root).expanduser().resolve() if split_root is not None else path.parent
    official = {"train": [], "test": []}
    for v in videos:
        official[subsets[(v.task, v.vid)]].append((v.task, v.vid))
    split_files, readers, missing = {}, {}, {}
    task_of = {v.vid: v.task for v in videos}
    for name, candidates in PEER_SPLIT_FILES.items():
        for pair in candidates:
            if all((folder / f).is_file() for f in pair):
                split_files[name] = tuple(folder / f for f in pair)
                readers[name] = _pickle_reader(task_of) if pair[0].endswith(".pickle") else _read_pair
                break
        else:
            looked = " or ".join(" + ".join(pair) for pair in candidates)
            missing[name] = f"(looked for {looked} in {folder}: the peer's files, {_WHERE[name]}; set data.split_root)"
    release = AnnotatedRelease(
        dataset="coin", root=path.parent, tasks=tasks, videos=videos, action_map=action_map,
        vocabulary_kinds={778: "map"}, split_files=split_files, split_readers=readers,
        fixed_splits={"official": official}, missing_splits=missing,
        notes={"videos_without_segments": skipped} if skipped else {},
    )
    logger.info("parsed COIN annotations %s: %d tasks, %d videos, %d segments (%d entries without segments)",
                path, len(tasks), len(videos), release.num_segments, skipped)
    return release
