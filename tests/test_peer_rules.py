"""Every "equals peer X" claim of docs/metrics.md and docs/data.md, checked against X's rule.

Each reference below restates, in plain Python loops, the evaluation rule of a peer release as read in
its code (PDPP ``inference.py`` ``accuracy2`` and ``uncertain.py``; SCHEMA ``metrics.py`` ``accuracy``,
``acc_iou``, ``mean_category_acc`` and the ``AverageMeter`` of its ``main.py`` loop; P3IV uses the
same ``acc_iou``), or the data rule of a peer's loader (P3IV's CrossTask windows and split,
``datasets/CrossTask_dataloader.py`` / ``CrossTask_main.py``; PDPP's ``dataloader/data_load_mlp.py``;
SCHEMA's ``utils.parse_annotation`` and ``dataset/crosstask_dataloader.py``). They are written for these tests, not
copied: slow, literal, one window at a time. The project's vectorised metrics must give the same numbers
on small random data, and its presets the same windows on the vendored annotations.
"""

from __future__ import annotations

import hashlib
import math
import random
from pathlib import Path

import numpy as np
import pytest

from ddn_rl.metrics.planning import first_step_accuracy, last_step_accuracy, mean_accuracy, miou, success_rate
from ddn_rl.metrics.uncertainty import mode_precision, mode_recall, uncertainty_metrics


def _batches(n: int, batch_size: int):
    """Consecutive batches in dataset order, the last one smaller (a DataLoader with shuffle=False)."""
    return [range(s, min(s + batch_size, n)) for s in range(0, n, batch_size)]


def _average_meter(values, sizes) -> float:
    """The releases' AverageMeter: ``update(value, n)`` for each batch, then ``sum / count``."""
    total = count = 0.0
    for v, n in zip(values, sizes):
        total += v * n
        count += n
    return total / count


def _schema_accuracy_miou(pred, gt, batch_size: int) -> float:
    """SCHEMA ``metrics.accuracy``'s MIoU over a loader of ``batch_size``: two sets per batch, never
    cleared inside it; each window appends the IoU of the sets so far; the batch's value is their mean;
    batches are averaged by the AverageMeter (weight = batch size). In fractions, not percent."""
    values, sizes = [], []
    for rows in _batches(len(gt), batch_size):
        pred_set, target_set, ious = set(), set(), []
        for i in rows:
            pred_set.update(pred[i].tolist())
            target_set.update(gt[i].tolist())
            ious.append(len(pred_set & target_set) / len(pred_set | target_set))
        values.append(sum(ious) / len(ious))
        sizes.append(len(rows))
    return _average_meter(values, sizes)


def _pdpp_accuracy2(pred, gt, batch_size: int) -> dict:
    """PDPP ``inference.accuracy2`` per batch (``test``'s loop, AverageMeter over batches): acc1 over the
    batch's positions, SR, MIoU1 (one set of 1-tuples of ids over the whole batch), MIoU2 (per window,
    sets cleared after each), first / last action accuracy. Fractions."""
    out = {k: [] for k in ("acc1", "sr", "miou1", "miou2", "a0", "aT")}
    sizes = []
    for rows in _batches(len(gt), batch_size):
        p, g = pred[list(rows)], gt[list(rows)]
        flat_p, flat_g = p.reshape(-1), g.reshape(-1)
        out["acc1"].append(sum(int(a == b) for a, b in zip(flat_p, flat_g)) / len(flat_g))
        out["sr"].append(sum(all(a == b for a, b in zip(u, v)) for u, v in zip(p, g)) / len(g))
        pred_set = {(int(a),) for a in flat_p}
        target_set = {(int(a),) for a in flat_g}
        out["miou1"].append(len(pred_set & target_set) / len(pred_set | target_set))
        total = 0.0
        for u, v in zip(p, g):
            s_p, s_g = set(u.tolist()), set(v.tolist())
            total += len(s_p & s_g) / len(s_p | s_g)
        out["miou2"].append(total / len(g))
        out["a0"].append(float(np.mean([u[0] == v[0] for u, v in zip(p, g)])))
        out["aT"].append(float(np.mean([u[-1] == v[-1] for u, v in zip(p, g)])))
        sizes.append(len(rows))
    return {k: _average_meter(v, sizes) for k, v in out.items()}


def _acc_iou_per_window(pred, gt) -> np.ndarray:
    """``acc_iou(pred, gt, aggregate=False)`` of SCHEMA and P3IV: ``(Σ_t p & g + ε) / (Σ_t p | g + ε)``."""
    eps = 1e-6
    return np.array([(sum(int(a) & int(b) for a, b in zip(u, v)) + eps) / (sum(int(a) | int(b) for a, b in zip(u, v)) + eps)
                     for u, v in zip(pred, gt)])


def _random_plans(seed: int, n: int = 90, t: int = 3, a: int = 12):
    rng = np.random.default_rng(seed)
    gt = rng.integers(0, a, size=(n, t))
    pred = np.where(rng.random((n, t)) < 0.45, gt, rng.integers(0, a, size=(n, t)))
    return pred, gt


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("batch_size", [1, 7, 32, 256])
def test_cumulative_miou_is_schemas_accuracy_miou(seed, batch_size):
    pred, gt = _random_plans(seed, n=[90, 41, 200, 5][seed], t=[3, 4, 3, 1][seed])
    assert miou(pred, gt, variant="cumulative", batch_size=batch_size) == pytest.approx(
        _schema_accuracy_miou(pred, gt, batch_size), rel=1e-12)


def test_cumulative_miou_depends_on_order_and_batch_size():
    pred, gt = _random_plans(5, n=120)
    one = miou(pred, gt, variant="cumulative")  # the whole input as one batch
    assert one == pytest.approx(_schema_accuracy_miou(pred, gt, 120))
    assert miou(pred, gt, variant="cumulative", batch_size=1) == pytest.approx(miou(pred, gt))  # = per-window IoU
    order = np.random.default_rng(0).permutation(120)
    assert miou(pred[order], gt[order], variant="cumulative", batch_size=32) != pytest.approx(
        miou(pred, gt, variant="cumulative", batch_size=32))
    with pytest.raises(ValueError, match="per_sample"):
        miou(pred, gt, variant="cumulative", per_sample=True)
    with pytest.raises(ValueError, match="batch_size"):
        miou(pred, gt, variant="cumulative", batch_size=0)


@pytest.mark.parametrize("batch_size", [5, 32])
def test_pdpp_accuracy2_rules(batch_size):
    """acc1 = mean_accuracy, SR, MIoU1 = miou/batch, MIoU2 = miou, a0 / aT, all over PDPP's batches."""
    pred, gt = _random_plans(1, n=101)
    ref = _pdpp_accuracy2(pred, gt, batch_size)
    assert mean_accuracy(pred, gt) == pytest.approx(ref["acc1"])
    assert success_rate(pred, gt) == pytest.approx(ref["sr"])
    assert miou(pred, gt, variant="batch", batch_size=batch_size) == pytest.approx(ref["miou1"])
    assert miou(pred, gt) == pytest.approx(ref["miou2"])
    assert first_step_accuracy(pred, gt) == pytest.approx(ref["a0"])
    assert last_step_accuracy(pred, gt) == pytest.approx(ref["aT"])


def test_bitwise_miou_is_the_releases_acc_iou():
    pred, gt = _random_plans(2, n=80, a=40)
    pred[0], gt[0] = 0, 0  # union 0: ε / ε = 1
    assert miou(pred, gt, variant="bitwise") == pytest.approx(_acc_iou_per_window(pred, gt).mean(), abs=1e-6)
    # SCHEMA's mean_category_acc (its Viterbi accuracy) is the per-position accuracy
    assert mean_accuracy(pred, gt) == pytest.approx(float((gt == pred).mean()))


def _release_mode_metrics(samples, gt):
    """PDPP ``uncertain.test`` (SCHEMA ``eval_uncertain``): for each test window, the reference plans are
    every test plan with the same first and last action; ModePrec = share of the samples equal to one of
    them, ModeRec = share of the reference plans (duplicates kept) found among the samples, and the
    number of distinct reference plans ("len_unique"). Means over windows."""
    prec, rec, unique = [], [], []
    for i in range(len(gt)):
        ref = gt[(gt[:, [0, -1]] == gt[i, [0, -1]]).all(axis=1)]
        unique.append(len(np.unique(ref, axis=0)))
        prec.append(sum((s == ref).all(axis=1).any() for s in samples[i]) / len(samples[i]))
        rec.append(sum((r == samples[i]).all(axis=1).any() for r in ref) / len(ref))
    return np.mean(prec), np.mean(rec), np.mean(unique)


def test_mode_metrics_are_the_releases():
    rng = np.random.default_rng(4)
    gt = rng.integers(0, 4, size=(60, 3))
    samples = np.where(rng.random((60, 8, 3)) < 0.6, gt[rng.integers(0, 60, size=(60, 8))], rng.integers(0, 4, size=(60, 8, 3)))
    prec, rec, unique = _release_mode_metrics(samples, gt)
    assert mode_precision(samples, gt) == pytest.approx(prec)
    assert mode_recall(samples, gt, count_duplicates=True) == pytest.approx(rec)
    assert uncertainty_metrics(samples, gt, num_actions=4)["reference_modes"] == pytest.approx(unique)


# ---- P3IV's CrossTask data rule -----------------------------------------------------------------------------
#: sha256 of P3IV's published CrossTask_t3_datasplit.pth (SamsungLabs/procedure-planning checkpoints/, blob
#: a62ce5fe…; the copy in JoeHEZHAO/procedure-planing), as sorted lines "task,vid,first step,start-end,…" of
#: its windows (start, end: its floor()ed seconds); the file is not shipped (no licence is stated with it).
P3IV_T3_DIGESTS = {"train": "ba04cdf96041db09e9198182860b2c1d47d392e4e67c8a81cb224959fb029f3a",
                   "test": "86b83947c4cf7d24005cfdedb87774f50de9601edaad3ea31da24832076bccbc"}


def _p3iv_crosstask_videos(release_dir: Path, without_features) -> list:
    """P3IV's CrossTask videos, restated: videos.csv grouped by task in order of first appearance, less
    videos_val.csv, primary tasks only, with an annotation file, less the videos without features; each
    with its annotation rows in file order as (step, floor(start), floor(end))."""
    def listed(name):
        groups = {}
        for line in (release_dir / name).read_text().splitlines():
            if line.strip():
                task, vid, _ = line.strip().split(",")
                groups.setdefault(task, []).append(vid)
        return groups

    lines = (release_dir / "tasks_primary.txt").read_text().split("\n")
    primary = {lines[i].strip() for i in range(0, len(lines), 6) if lines[i].strip()}
    val = listed("videos_val.csv")
    videos = []
    for task, vids in listed("videos.csv").items():
        for vid in vids:
            path = release_dir / "annotations" / f"{task}_{vid}.csv"
            if task not in primary or vid in val.get(task, []) or not path.exists() or (task, vid) in without_features:
                continue
            rows = [line.strip().split(",") for line in path.read_text().splitlines() if line.strip()]
            videos.append((task, vid, [(int(k), int(math.floor(float(a))), int(math.floor(float(b)))) for k, a, b in rows]))
    return videos


def _p3iv_crosstask_windows(videos, horizon: int) -> dict:
    """P3IV's windows and split: a video with at most T rows gives nothing, else its windows W[i:i+T]; then
    random.seed(99999999), random.sample(windows, int(0.7 * n)) is train and the rest test."""
    windows = []
    for task, vid, rows in videos:
        if len(rows) <= horizon:
            continue
        for i in range(len(rows) - (horizon - 1)):
            part = rows[i:i + horizon]
            windows.append((task, vid, i, tuple(k for k, _, _ in part), tuple((a, b) for _, a, b in part)))
    random.seed(99999999)
    train = random.sample(windows, int(len(windows) * 0.7))
    chosen = set(train)
    return {"train": train, "test": [w for w in windows if w not in chosen]}


def _lines(windows) -> str:
    return "".join(f"{t},{v},{i}," + ",".join(f"{a}-{b}" for a, b in secs) + "\n" for t, v, i, _, secs in sorted(windows))


def _data_preset(name: str):
    from hydra import compose, initialize_config_dir

    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.utils.config import build_config

    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "configs"), version_base="1.3"):
        data = compose(config_name="curate", overrides=[f"data={name}"]).data
    return build_config(CurationConfig, data, "data", ignore=NON_CURATION_KEYS)


@pytest.fixture(scope="module")
def crosstask():
    from ddn_rl.data.annotations import load_crosstask
    from ddn_rl.data.p3iv import VIDEOS_WITHOUT_FEATURES

    release = load_crosstask()
    return release, _p3iv_crosstask_videos(release.root / "crosstask_release", VIDEOS_WITHOUT_FEATURES), _data_preset("p3iv")


@pytest.mark.parametrize("horizon", [3, 4])
def test_p3iv_preset_windows_are_p3ivs_rule(crosstask, horizon):
    """data=p3iv's windows (train + val, test) are those of P3IV's rule, step for step and second for second;
    at T = 3 they are P3IV's published split file itself."""
    from ddn_rl.data.curation import describe_windows

    release, videos, config = crosstask
    ref = _p3iv_crosstask_windows(videos, horizon)
    ours = {split: [(w["task"], w["video"], w["segments"][0], tuple(w["steps"]), tuple(map(tuple, w["seconds"])))
                    for w in describe_windows(release, config, horizon, split)] for split in ("train", "val", "test")}
    assert sorted(ours["train"] + ours["val"]) == sorted(ref["train"])
    assert sorted(ours["test"]) == sorted(ref["test"])
    val_videos = {w[:2] for w in ours["val"]}
    assert val_videos and not val_videos & {w[:2] for w in ours["train"]}  # val is carved out by video
    assert {w[:2] for w in ours["train"]} & {w[:2] for w in ours["test"]}  # P3IV splits windows: videos are shared
    if horizon == 3:
        for part in ("train", "test"):
            assert hashlib.sha256(_lines(ref[part]).encode()).hexdigest() == P3IV_T3_DIGESTS[part], part
        assert (len(ref["train"]), len(ref["test"])) == (9153, 3923)


# ---- PDPP's and SCHEMA's CrossTask data rules ---------------------------------------------------------------
def _primary_tasks(release_dir: Path) -> set:
    lines = (release_dir / "tasks_primary.txt").read_text().split("\n")
    return {lines[i].strip() for i in range(0, len(lines), 6) if lines[i].strip()}


def _annotation_rows(release_dir: Path, task: str, vid: str):
    """The annotation file's rows in file order, as (step, start, end) strings; None without a file."""
    path = release_dir / "annotations" / f"{task}_{vid}.csv"
    if not path.exists():
        return None
    return [line.strip().split(",") for line in path.read_text().splitlines() if line.strip()]


def _pdpp_crosstask_windows(release_dir: Path, lists: dict, horizon: int) -> dict:
    """PDPP's windows (``dataloader/data_load_mlp.py``, crosstask branch), restated: its train list less its
    test list, primary tasks only, each video's annotation rows in file order with floor(start) and
    ceil(end); a video with fewer than T rows is padded in front with copies of its first row; then every
    window ``legal_range[i:i+T]``. (Its feature-dependent skips cannot apply to stand-ins.)"""
    primary = _primary_tasks(release_dir)
    test = {(e["task"], e["vid"]) for e in lists["test"]}
    parts = {"train": [(e["task"], e["vid"]) for e in lists["train"] if (e["task"], e["vid"]) not in test],
             "test": [(e["task"], e["vid"]) for e in lists["test"]]}
    out = {}
    for part, videos in parts.items():
        windows = []
        for task, vid in videos:
            rows = _annotation_rows(release_dir, task, vid)
            if task not in primary or rows is None:
                continue
            legal = [(int(k), int(math.floor(float(a))), int(math.ceil(float(b)))) for k, a, b in rows]
            while len(legal) < horizon:
                legal.insert(0, legal[0])
            for i in range(len(legal) - horizon + 1):
                part_rows = legal[i:i + horizon]
                windows.append((task, vid, tuple(k for k, _, _ in part_rows), tuple((a, b) for _, a, b in part_rows)))
        out[part] = windows
    return out


def _schema_crosstask_windows(release_dir: Path, lists: dict, horizon: int) -> dict:
    """SCHEMA's windows (``utils.parse_annotation`` + ``dataset/crosstask_dataloader.py``), restated: every
    annotation file's rows in file order with ``int(np.round(float(·)))`` start and end, keyed by video;
    for each video of the PlaTe list, every window ``video_anot[i:i+T]`` (no padding: a video with fewer
    than T rows gives none). (Its feature-dependent drops cannot apply to stand-ins.)"""
    annotation = {}
    for path in sorted((release_dir / "annotations").glob("*.csv")):
        task, vid = path.stem.split("_", 1)
        rows = _annotation_rows(release_dir, task, vid)
        annotation[vid] = (task, [(int(k), int(np.round(float(a))), int(np.round(float(b)))) for k, a, b in rows])
    out = {}
    for part in ("train", "test"):
        windows = []
        for entry in lists[part]:
            task, anot = annotation[entry["vid"]]
            for i in range(len(anot) - horizon + 1):
                part_rows = anot[i:i + horizon]
                windows.append((task, entry["vid"], tuple(k for k, _, _ in part_rows), tuple((a, b) for _, a, b in part_rows)))
        out[part] = windows
    return out


@pytest.mark.parametrize("preset, horizon", [("pdpp", 3), ("pdpp", 4), ("schema", 3), ("schema", 4)])
def test_pdpp_and_schema_preset_windows_are_the_peers_rule(preset, horizon):
    """data=pdpp's and data=schema's windows (train + val, test) are those of PDPP's / SCHEMA's loader rule
    on the vendored annotations and split lists, step for step and second for second (docs/data.md)."""
    import json

    from ddn_rl.data.annotations import load_crosstask
    from ddn_rl.data.curation import describe_windows

    release = load_crosstask()
    release_dir = release.root / "crosstask_release"
    split_file = {"pdpp": "pdpp.json", "schema": "plate.json"}[preset]
    lists = json.loads((release.root / "splits" / split_file).read_text())
    rule = _pdpp_crosstask_windows if preset == "pdpp" else _schema_crosstask_windows
    ref = rule(release_dir, lists, horizon)
    config = _data_preset(preset)
    ours = {split: [(w["task"], w["video"], tuple(w["steps"]), tuple(map(tuple, w["seconds"])))
                    for w in describe_windows(release, config, horizon, split)] for split in ("train", "val", "test")}
    assert sorted(ours["train"] + ours["val"]) == sorted(ref["train"])
    assert sorted(ours["test"]) == sorted(ref["test"])
    val_videos = {w[:2] for w in ours["val"]}
    assert val_videos and not val_videos & {w[:2] for w in ours["train"]}  # val is carved out of train by video
    expected = {("pdpp", 3): (11024, 4619), ("pdpp", 4): (9336, 3929),  # the counts docs/data.md states
                ("schema", 3): (12293, 2030), ("schema", 4): (10233, 1716)}[preset, horizon]
    assert (len(ref["train"]), len(ref["test"])) == expected


#: sha256 of the partition of the 133 CrossTask task steps into P3IV's 105 actions (its cls_step.json, as
#: SCHEMA ships it: dataset/crosstask/crosstask_release/cls_step.json, blob of commit 44a2c7c), as the
#: sorted lines "<task>_<step>,<task>_<step>,..." of the steps sharing one P3IV id; the file is not shipped.
P3IV_ACTION_PARTITION_DIGEST = "0719a268226f67e3c043595bfbbdb46c228b3bd320502f5cd94e9daaf0b0ac4b"


def test_the_105_actions_are_p3ivs_merge_of_the_133_steps():
    """actions_105.json groups the 133 task steps exactly as P3IV's cls_step.json does (docs/data.md: P3IV's
    105 ids are a one-to-one relabelling of ours), so data=p3iv's vocabulary is P3IV's up to the numbering."""
    import json

    from ddn_rl.data.annotations import load_crosstask

    mapping = json.loads((load_crosstask().root / "actions_105.json").read_text())["map"]
    groups = {}
    for step, action in mapping.items():
        groups.setdefault(action, []).append(step)
    lines = sorted(",".join(sorted(g)) for g in groups.values())
    assert len(mapping) == 133 and len(lines) == 105
    assert hashlib.sha256("\n".join(lines).encode()).hexdigest() == P3IV_ACTION_PARTITION_DIGEST
