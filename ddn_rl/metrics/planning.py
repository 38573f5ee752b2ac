"""Procedure-planning metrics on predicted and ground-truth plans (model-free).

Every function takes ``pred`` and ``gt`` as integer action ids of shape ``[N, T]`` (N windows, horizon
T): torch tensors (any device), numpy arrays or nested lists. Scalars come back as Python floats in
``[0, 1]``; ``per_sample=True`` returns a float ``np.ndarray`` of shape ``[N]`` (the input of the
bootstrap in :mod:`ddn_rl.metrics.bootstrap`) wherever the metric is a mean over windows.

Each variant that peers report under the same name has its own name here (DESIGN §4); see
``docs/metrics.md`` for who uses which, and why the defaults are what they are:

==================================  ==========================================================
key                                 definition
==================================  ==========================================================
``success_rate``                    the whole plan equals the ground truth
``mean_accuracy``                   per-step accuracy over all N·T positions (default)
``mean_accuracy/macro_precision``   P3IV's "accuracy": macro-averaged precision over positions
``miou``                            per-window set IoU, averaged over windows (default)
``miou/batch``                      one set IoU over all ids of a batch (PDPP's MIoU1);
                                    depends on the batch size (the evaluation records it)
``miou/cumulative``                 SCHEMA's non-Viterbi ``accuracy()``: in each batch, window i scores
                                    the set IoU of the ids pooled over windows 0…i; the mean over
                                    all windows (batch size recorded, as for ``miou/batch``)
``miou/bitwise``                    ``(pred & gt).sum() / (pred | gt).sum()`` per window, averaged
                                    (the formula of P3IV's and SCHEMA's headline numbers; *not* a set
                                    IoU, and its value depends on the id numbering)
``first_step_accuracy``             accuracy of the first action
``last_step_accuracy``              accuracy of the last action
==================================  ==========================================================

Examples:
    >>> pred, gt = [[1, 2, 3]], [[3, 2, 1]]
    >>> m = planning_metrics(pred, gt)
    >>> round(m["mean_accuracy"], 4), m["miou"], m["miou/bitwise"], m["success_rate"]
    (0.3333, 1.0, 0.5, 0.0)
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = [
    "MetricInputError",
    "PLANNING_METRIC_KEYS",
    "PER_SAMPLE_METRIC_KEYS",
    "as_plans",
    "check_plans",
    "success_rate",
    "mean_accuracy",
    "miou",
    "first_step_accuracy",
    "last_step_accuracy",
    "accuracy_by_step",
    "per_sample_metrics",
    "planning_metrics",
    "planning_metric",
]

MEAN_ACCURACY_VARIANTS = ("per_step", "macro_precision")
MIOU_VARIANTS = ("per_sample", "batch", "cumulative", "bitwise")

#: the keys of :func:`planning_metrics`, in reporting order
PLANNING_METRIC_KEYS = (
    "success_rate",
    "mean_accuracy",
    "mean_accuracy/macro_precision",
    "miou",
    "miou/batch",
    "miou/cumulative",
    "miou/bitwise",
    "first_step_accuracy",
    "last_step_accuracy",
)
#: the keys that are means over windows (and so have per-window values for the bootstrap)
PER_SAMPLE_METRIC_KEYS = (
    "success_rate",
    "mean_accuracy",
    "miou",
    "miou/bitwise",
    "first_step_accuracy",
    "last_step_accuracy",
)


class MetricInputError(ValueError):
    """Predictions or ground truth that a metric cannot score (shape, dtype, empty, negative ids)."""


def _to_numpy(x: Any, name: str) -> np.ndarray:
    """A numpy view of a torch tensor (without importing torch), array or nested list."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch.Tensor
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except ValueError as err:  # ragged nested lists
        raise MetricInputError(f"{name}: cannot be read as a rectangular array ({err})") from None


def as_plans(x: Any, name: str = "plans", ndim: int = 2) -> np.ndarray:
    """Validate integer action ids of ``ndim`` dimensions (``[N, T]`` by default) and return int64 numpy.

    Raises :class:`MetricInputError` on an empty input, a wrong number of dimensions, a non-integer
    dtype (floats and bools included) or a negative id.

    Examples:
        >>> as_plans([[0, 4, 2]]).dtype
        dtype('int64')
        >>> as_plans([[0.5, 1.0]], "pred")
        Traceback (most recent call last):
        ...
        ddn_rl.metrics.planning.MetricInputError: pred must hold integer action ids, got dtype float64
    """
    arr = _to_numpy(x, name)
    if arr.size == 0:
        raise MetricInputError(f"{name} is empty (shape {tuple(arr.shape)}); nothing to score")
    if arr.ndim != ndim:
        dims = "[N, T]" if ndim == 2 else "[N, K, T]" if ndim == 3 else f"{ndim} dims"
        raise MetricInputError(f"{name} must have shape {dims}, got shape {tuple(arr.shape)}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise MetricInputError(f"{name} must hold integer action ids, got dtype {arr.dtype}")
    if arr.min() < 0:
        raise MetricInputError(f"{name} holds negative action ids (min {int(arr.min())}); ids must be >= 0")
    return arr.astype(np.int64, copy=False)


def check_plans(pred: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validate a (prediction, ground truth) pair: both ``[N, T]`` integer ids of the same N and T.

    Examples:
        >>> check_plans([[1, 2]], [[1, 2], [3, 4]])
        Traceback (most recent call last):
        ...
        ddn_rl.metrics.planning.MetricInputError: pred has 1 windows but gt has 2
    """
    p = as_plans(pred, "pred")
    g = as_plans(gt, "gt")
    if p.shape[0] != g.shape[0]:
        raise MetricInputError(f"pred has {p.shape[0]} windows but gt has {g.shape[0]}")
    if p.shape[1] != g.shape[1]:
        raise MetricInputError(f"horizon mismatch: pred has T={p.shape[1]}, gt has T={g.shape[1]}")
    return p, g


def _reduce(values: np.ndarray, per_sample: bool) -> float | np.ndarray:
    values = values.astype(np.float64, copy=False)
    return values if per_sample else float(values.mean())


def success_rate(pred: Any, gt: Any, per_sample: bool = False) -> float | np.ndarray:
    """Fraction of windows whose whole plan equals the ground truth.

    Examples:
        >>> success_rate([[1, 2, 3], [4, 5, 6]], [[1, 2, 3], [4, 5, 0]])
        0.5
        >>> success_rate([[1, 2, 3]], [[3, 2, 1]], per_sample=True)
        array([0.])
    """
    p, g = check_plans(pred, gt)
    return _reduce((p == g).all(axis=1), per_sample)


def _macro_precision(p: np.ndarray, g: np.ndarray) -> float:
    # labels = every id present in gt or pred (sklearn's unique_labels); a label never predicted
    # has precision 0/0 := 0 (sklearn zero_division=0, and the value its default "warn" returns).
    p, g = p.ravel(), g.ravel()
    labels = np.union1d(p, g)
    pi = np.searchsorted(labels, p)
    predicted = np.bincount(pi, minlength=labels.size)
    true_pos = np.bincount(pi[p == g], minlength=labels.size)
    precision = np.divide(true_pos, predicted, out=np.zeros(labels.size), where=predicted > 0)
    return float(precision.mean())


def mean_accuracy(
    pred: Any, gt: Any, variant: str = "per_step", per_sample: bool = False
) -> float | np.ndarray:
    """Mean accuracy of the predicted actions.

    ``variant="per_step"`` (default): fraction of the N·T positions predicted right. Since T is fixed,
    this equals the mean of the per-window accuracies (``per_sample=True``), so windows weigh equally.

    ``variant="macro_precision"``: what P3IV calls accuracy, ``sklearn.metrics.precision_score(gt.ravel(),
    pred.ravel(), average="macro")``: for each label in ``gt ∪ pred`` the precision TP/(TP+FP) over the
    flattened positions, averaged over labels with equal weight; a label that is never predicted (it
    only occurs in gt) counts as precision 0. Not a mean over windows: ``per_sample`` is refused.

    Examples:
        >>> round(mean_accuracy([[1, 2, 3]], [[3, 2, 1]]), 4)
        0.3333
        >>> round(mean_accuracy([[1, 2, 3]], [[3, 2, 1]], variant="macro_precision"), 4)
        0.3333
        >>> # labels {0, 1, 2}: precision(0) = 1/1, precision(1) = 1/3, precision(2) = 0 (never predicted)
        >>> round(mean_accuracy([[0, 1, 1, 1]], [[0, 0, 1, 2]], variant="macro_precision"), 4)
        0.4444
    """
    if variant not in MEAN_ACCURACY_VARIANTS:
        raise ValueError(f"mean_accuracy: unknown variant {variant!r}; choose one of {MEAN_ACCURACY_VARIANTS}")
    p, g = check_plans(pred, gt)
    if variant == "per_step":
        return _reduce((p == g).mean(axis=1), per_sample)
    if per_sample:
        raise ValueError(
            "mean_accuracy(variant='macro_precision') is not a mean over windows; per_sample is not defined"
        )
    return _macro_precision(p, g)


def _set_iou_per_sample(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    # |set| via first occurrences: position t counts if its id does not occur earlier in the row.
    earlier = np.tri(p.shape[1], k=-1, dtype=bool)  # earlier[t, s] = s < t

    def first(x: np.ndarray) -> np.ndarray:
        return ~((x[:, :, None] == x[:, None, :]) & earlier).any(axis=2)

    p_first, g_first = first(p), first(g)
    p_in_g = (p[:, :, None] == g[:, None, :]).any(axis=2)
    inter = (p_first & p_in_g).sum(axis=1)
    union = p_first.sum(axis=1) + g_first.sum(axis=1) - inter
    return inter / union  # union >= 1: every row has at least one id


def _set_iou_batch(p: np.ndarray, g: np.ndarray) -> float:
    ps, gs = np.unique(p), np.unique(g)
    return np.intersect1d(ps, gs).size / np.union1d(ps, gs).size


def _first_windows(x: np.ndarray, batch: np.ndarray, top: int) -> tuple[np.ndarray, np.ndarray]:
    """``(keys, window)``: each (batch, id) pair of ``x`` once as ``batch * top + id``, sorted, and the
    first window of the batch that holds it."""
    keys = np.repeat(batch, x.shape[1]) * top + x.ravel()
    uniq, first = np.unique(keys, return_index=True)  # first position in row-major (= window) order
    return uniq, first // x.shape[1]


def _set_iou_cumulative(p: np.ndarray, g: np.ndarray, batch_size: int) -> np.ndarray:
    """Per window i: the set IoU of the ids pooled over the windows of its batch up to i (i included).

    An id enters the pooled predicted set at the first window of the batch that predicts it (``pw``),
    the pooled ground-truth set at the first that holds it (``gw``); it is in the intersection from
    ``max(pw, gw)`` on and in the union from ``min(pw, gw)`` on. Counting these entries per window and
    summing them within each batch gives both sizes for every window at once.
    """
    n = len(p)
    batch = np.arange(n) // batch_size
    top = int(max(p.max(), g.max())) + 1
    pk, pw = _first_windows(p, batch, top)
    gk, gw = _first_windows(g, batch, top)
    _, ip, ig = np.intersect1d(pk, gk, assume_unique=True, return_indices=True)
    later = np.maximum(pw[ip], gw[ig])  # ids on both sides: the window that completes the pair
    inter_add = np.bincount(later, minlength=n)
    union_add = np.bincount(pw, minlength=n) + np.bincount(gw, minlength=n) - inter_add  # both sides: once
    pad = (-n) % batch_size

    def running(add: np.ndarray) -> np.ndarray:  # a cumulative sum that restarts at every batch
        return np.concatenate([add, np.zeros(pad, add.dtype)]).reshape(-1, batch_size).cumsum(axis=1).ravel()[:n]

    return running(inter_add) / running(union_add)  # the union holds window i's ids: never 0


def miou(
    pred: Any,
    gt: Any,
    variant: str = "per_sample",
    per_sample: bool = False,
    batch_size: int | None = None,
    id_offset: int = 0,
) -> float | np.ndarray:
    """Intersection over union of predicted and ground-truth actions, in four named variants.

    ``variant="per_sample"`` (default): for each window ``|set(pred) ∩ set(gt)| / |set(pred) ∪ set(gt)|``,
    averaged over windows (PDPP's MIoU2). Order-free and repeat-free.

    ``variant="batch"``: one set IoU over *all* ids of a batch — the set of every action predicted
    anywhere in the batch against the set of every ground-truth action of the batch (PDPP's MIoU1;
    PDPP reuses code from PlaTe, whose own rule was not checked). It grows with the batch size. With ``batch_size=None`` the whole input is one batch;
    otherwise the windows are cut into consecutive batches of ``batch_size`` (the last may be smaller)
    and the per-batch values are averaged with weights = windows per batch, as PDPP's ``AverageMeter``
    does. No per-window value exists: ``per_sample`` is refused.

    ``variant="cumulative"``: SCHEMA's non-Viterbi ``accuracy()`` mIoU. Its loop adds each window's
    ids to two sets that are never cleared within a batch, so window i of a batch scores the set IoU
    of the ids pooled over windows 0…i of that batch; a batch scores the mean of these, and batches are
    averaged weighted by their size (its ``AverageMeter``), i.e. the mean over all windows of the
    running IoU. It depends on the batch size and on the window order: ``batch_size`` and the cut into
    consecutive batches as for ``"batch"`` (SCHEMA evaluates in dataset order, 256 per batch).
    ``per_sample`` is refused (a window's value depends on the windows before it).

    ``variant="bitwise"``: per window ``Σ_t (pred_t & gt_t) / Σ_t (pred_t | gt_t)`` with ``&``/``|`` the
    bitwise AND/OR of the integer ids, averaged over windows. This is ``acc_iou(pred, gt,
    aggregate=False).mean()`` of the P3IV and SCHEMA releases, the form behind their headline mIoU.
    It is **not** a set IoU: ``[1, 2, 3]`` vs ``[3, 2, 1]`` gives ``(1 + 2 + 1) / (3 + 2 + 3) = 0.5``
    although the sets are equal, and the value depends on how ids are numbered. ``id_offset`` is added to
    both sides first; it does **not** make the value comparable with P3IV's or SCHEMA's: their ids
    follow their own numberings (P3IV 1…105 in its own order, SCHEMA 0…132 over task steps from its
    ``crosstask_idices.json``), so reproducing their numbers needs their id map, not an offset.
    A window whose ids are all 0 on both sides has union 0 and scores 1 (the releases' ε gives 1 too).

    Examples:
        >>> miou([[1, 2, 3]], [[3, 2, 1]])
        1.0
        >>> miou([[1, 2, 3]], [[3, 2, 1]], variant="bitwise")
        0.5
        >>> miou([[1, 2, 3]], [[3, 2, 1]], variant="batch")
        1.0
        >>> miou([[1, 1, 2]], [[1, 3, 4]])  # {1, 2} vs {1, 3, 4}: 1 / 4
        0.25
        >>> miou([[1, 2], [3, 4]], [[1, 5], [4, 3]], variant="batch")  # {1,2,3,4} vs {1,3,4,5}: 3 / 5
        0.6
        >>> miou([[1, 2], [3, 4]], [[1, 5], [4, 3]], variant="batch", batch_size=1)  # (1/3 + 1) / 2
        0.6666666666666666
        >>> # window 0: {1,2} vs {1,5} = 1/3; window 1 pools {1,2,3,4} vs {1,3,4,5} = 3/5
        >>> round(miou([[1, 2], [3, 4]], [[1, 5], [4, 3]], variant="cumulative"), 4)  # (1/3 + 3/5) / 2
        0.4667
    """
    if variant not in MIOU_VARIANTS:
        raise ValueError(f"miou: unknown variant {variant!r}; choose one of {MIOU_VARIANTS}")
    p, g = check_plans(pred, gt)
    if variant == "per_sample":
        return _reduce(_set_iou_per_sample(p, g), per_sample)
    if variant == "bitwise":
        if int(id_offset) != id_offset or id_offset < 0:
            raise ValueError(f"miou: id_offset must be a non-negative integer, got {id_offset!r}")
        a, b = p + int(id_offset), g + int(id_offset)
        inter = (a & b).sum(axis=1)
        union = (a | b).sum(axis=1)
        iou = np.divide(inter, union, out=np.ones(len(a)), where=union > 0)
        return _reduce(iou, per_sample)
    if per_sample:
        raise ValueError(f"miou(variant={variant!r}) pools ids across windows; per_sample is not defined")
    n = len(p)
    if batch_size is not None and (int(batch_size) != batch_size or batch_size < 1):
        raise ValueError(f"miou: batch_size must be a positive integer or None, got {batch_size!r}")
    if variant == "cumulative":
        return float(_set_iou_cumulative(p, g, n if batch_size is None else int(batch_size)).mean())
    if batch_size is None:
        return float(_set_iou_batch(p, g))
    bs = int(batch_size)
    starts = range(0, n, bs)
    values = np.array([_set_iou_batch(p[s : s + bs], g[s : s + bs]) for s in starts])
    weights = np.array([min(bs, n - s) for s in starts], dtype=np.float64)
    return float((values * weights).sum() / weights.sum())


def first_step_accuracy(pred: Any, gt: Any, per_sample: bool = False) -> float | np.ndarray:
    """Fraction of windows whose first predicted action is right (PDPP's ``correct_a0``).

    Examples:
        >>> first_step_accuracy([[1, 2, 3]], [[3, 2, 1]])
        0.0
        >>> first_step_accuracy([[3, 0, 0], [4, 2, 1]], [[3, 2, 1], [3, 2, 1]])
        0.5
    """
    p, g = check_plans(pred, gt)
    return _reduce(p[:, 0] == g[:, 0], per_sample)


def last_step_accuracy(pred: Any, gt: Any, per_sample: bool = False) -> float | np.ndarray:
    """Fraction of windows whose last predicted action is right (PDPP's ``correct_aT``).

    Examples:
        >>> last_step_accuracy([[1, 2, 3]], [[3, 2, 1]])
        0.0
        >>> last_step_accuracy([[0, 0, 1], [4, 2, 1]], [[3, 2, 1], [3, 2, 1]])
        1.0
    """
    p, g = check_plans(pred, gt)
    return _reduce(p[:, -1] == g[:, -1], per_sample)


def accuracy_by_step(pred: Any, gt: Any) -> np.ndarray:
    """Accuracy at each step position, shape ``[T]`` (SCHEMA's ``step_accuracy``, as fractions).

    Examples:
        >>> accuracy_by_step([[1, 2, 3], [1, 0, 3]], [[3, 2, 1], [1, 2, 3]])
        array([0.5, 0.5, 0.5])
    """
    p, g = check_plans(pred, gt)
    return (p == g).mean(axis=0).astype(np.float64)


def per_sample_metrics(pred: Any, gt: Any, id_offset: int = 0) -> dict[str, np.ndarray]:
    """Per-window values (``[N]`` float arrays) of every metric that is a mean over windows.

    The keys are :data:`PER_SAMPLE_METRIC_KEYS`; the mean of each array is the metric.

    Examples:
        >>> v = per_sample_metrics([[1, 2, 3], [1, 2, 3]], [[3, 2, 1], [1, 2, 3]])
        >>> v["success_rate"], v["miou/bitwise"]
        (array([0., 1.]), array([0.5, 1. ]))
    """
    p, g = check_plans(pred, gt)
    return {
        "success_rate": success_rate(p, g, per_sample=True),
        "mean_accuracy": mean_accuracy(p, g, per_sample=True),
        "miou": miou(p, g, per_sample=True),
        "miou/bitwise": miou(p, g, variant="bitwise", per_sample=True, id_offset=id_offset),
        "first_step_accuracy": first_step_accuracy(p, g, per_sample=True),
        "last_step_accuracy": last_step_accuracy(p, g, per_sample=True),
    }


_METRICS: dict[str, Callable[..., float]] = {
    "success_rate": lambda p, g, **kw: success_rate(p, g),
    "mean_accuracy": lambda p, g, **kw: mean_accuracy(p, g),
    "mean_accuracy/macro_precision": lambda p, g, **kw: mean_accuracy(p, g, variant="macro_precision"),
    "miou": lambda p, g, **kw: miou(p, g),
    "miou/batch": lambda p, g, batch_size=None, **kw: miou(p, g, variant="batch", batch_size=batch_size),
    "miou/cumulative": lambda p, g, batch_size=None, **kw: miou(p, g, variant="cumulative", batch_size=batch_size),
    "miou/bitwise": lambda p, g, id_offset=0, **kw: miou(p, g, variant="bitwise", id_offset=id_offset),
    "first_step_accuracy": lambda p, g, **kw: first_step_accuracy(p, g),
    "last_step_accuracy": lambda p, g, **kw: last_step_accuracy(p, g),
}


def planning_metric(key: str, pred: Any, gt: Any, batch_size: int | None = None, id_offset: int = 0) -> float:
    """One metric by its key in :data:`PLANNING_METRIC_KEYS` (e.g. ``"miou/bitwise"``).

    Examples:
        >>> planning_metric("miou/bitwise", [[1, 2, 3]], [[3, 2, 1]])
        0.5
    """
    if key not in _METRICS:
        raise KeyError(f"unknown planning metric {key!r}; known: {PLANNING_METRIC_KEYS}")
    return _METRICS[key](pred, gt, batch_size=batch_size, id_offset=id_offset)


def planning_metrics(pred: Any, gt: Any, batch_size: int | None = None, id_offset: int = 0) -> dict[str, float]:
    """Every named variant, keyed as :data:`PLANNING_METRIC_KEYS` (values are fractions in [0, 1]).

    ``batch_size`` only affects ``"miou/batch"`` and ``"miou/cumulative"`` (None: the whole input is one
    batch); ``id_offset`` only affects ``"miou/bitwise"``.

    Examples:
        >>> m = planning_metrics([[1, 2, 3], [4, 5, 6]], [[1, 2, 3], [4, 5, 0]])
        >>> list(m) == list(PLANNING_METRIC_KEYS)
        True
        >>> m["success_rate"], round(m["mean_accuracy"], 4), m["last_step_accuracy"]
        (0.5, 0.8333, 0.5)
    """
    p, g = check_plans(pred, gt)
    return {key: planning_metric(key, p, g, batch_size=batch_size, id_offset=id_offset) for key in PLANNING_METRIC_KEYS}
