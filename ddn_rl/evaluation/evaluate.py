"""Evaluate a planning system on every window of a split, exactly once.

:func:`collect_plans` plans each window (start = ``observation[:, 0]``, goal = ``goal_observation[:, 0]``)
with ``system.plan`` and gathers ground truth, plans and each window's video (``episode``);
:func:`evaluate_planning` scores them with every named metric of :mod:`ddn_rl.metrics.planning` and 90 %
bootstrap intervals over test **videos** (all windows of a resampled video together; ``docs/metrics.md``).
:func:`evaluate_walkthrough` shuffles the middle clips of each window with a seeded permutation, asks
``system.order`` to put them back, and scores the result with :mod:`ddn_rl.metrics.walkthrough`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> class Oracle:  # plans the ground truth it was told
    ...     horizon = 2
    ...     def plan(self, td):
    ...         td["plan"] = td["_gt"]
    ...         return td
    >>> class Windows:
    ...     def iter_windows(self, batch_size):
    ...         b = TensorDict({"observation": torch.zeros(3, 2, 4), "goal_observation": torch.zeros(3, 2, 4),
    ...                         "action": torch.tensor([[1, 2], [0, 0], [3, 1]]), "window": torch.arange(3)[:, None].expand(3, 2),
    ...                         "task": torch.zeros(3, 2, dtype=torch.long)}, [3, 2])
    ...         yield b
    >>> out = collect_plans(Oracle(), Windows(), batch_size=8, extra_keys=("_gt",))
    >>> out.pred.tolist() == out.gt.tolist(), out.window.tolist()
    (True, [0, 1, 2])
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from ddn_rl.data.queries import planning_query
from ddn_rl.metrics.bootstrap import INTERVAL_METHODS, bootstrap_interval, group_index
from ddn_rl.metrics.planning import PER_SAMPLE_METRIC_KEYS, accuracy_by_step, miou, per_sample_metrics, planning_metrics

#: PDPP's MIoU1 batch: its evaluation batch of 256 windows over 8 GPUs, i.e. 32 per GPU, in the
#: shuffled order of its DistributedSampler.
MIOU_BATCH_SIZE = 32
#: SCHEMA's evaluation batch (``scripts/eval_crosstask.sh``: 256, one GPU), taken in dataset order
#: (its test loader does not shuffle): the batches of ``miou/cumulative``.
MIOU_CUMULATIVE_BATCH_SIZE = 256
from ddn_rl.metrics.walkthrough import hamming_distance, pairwise_accuracy, walkthrough_metrics
from ddn_rl.utils.indexing import take_steps


@dataclass
class PlanningOutcome:
    """Ground truth and plans of every window, in the dataset's window order."""

    window: np.ndarray | None  # [N] window ids (None: the batches carry no ``window``)
    task: np.ndarray | None  # [N] (None: no ``task``)
    gt: np.ndarray  # [N, T]
    pred: np.ndarray  # [N, T]
    video: np.ndarray | None = None  # [N] the window's video (its ``episode``: index in the release); None if absent
    plans: np.ndarray | None = None  # [N, K, T] the system's K best plans, where it returns them (``plans``)
    plans_score: np.ndarray | None = None  # [N, K] their scores (higher is better)
    plans_weight: np.ndarray | None = None  # [N, K] the system's own weights of its K plans, where it gives them


@contextlib.contextmanager
def _evaluating(system):
    """``system`` in eval mode and without gradients for the block; its training mode restored after it."""
    was_training = getattr(system, "training", False)
    if hasattr(system, "eval"):
        system.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        if was_training:
            system.train()


def _windows(dataset, batch_size: int, shard):
    """The dataset's window batches (of ``shard=(rank, world_size)``: that rank's contiguous block)."""
    return dataset.iter_windows(batch_size) if shard is None else dataset.iter_windows(batch_size, shard=shard)


def _first_step(batches: list, count: int):
    """The collected ``batch[key][:, 0]`` of a key, concatenated (None unless every one of the ``count`` batches had it)."""
    return torch.cat(batches).numpy() if batches and len(batches) == count else None


def collect_plans(system, dataset, batch_size: int = 1024, device=None, extra_keys=(), shard=None, on_batch=None,
                  horizon: int | None = None) -> PlanningOutcome:
    """Plan every window of ``dataset`` once and return ground truth and plans.

    The one planning pass over a split: the recipes' evaluation and the training loop's validation
    both use it. ``shard=(rank, world_size)`` plans only that rank's block of windows (the caller
    gathers the ranks' outcomes; an empty block gives an empty outcome). ``on_batch(batch)`` is
    called with each window batch just before it is planned, in eval mode and without gradients (the
    validation adds up the loss there). ``horizon`` is written into each query (``td["horizon"]``) for a
    system that plans any length (the validation of windows of several lengths).
    """
    windows, tasks, gts, preds, videos, top, top_score, top_weight = [], [], [], [], [], [], [], []
    with _evaluating(system):
        for batch in _windows(dataset, batch_size, shard):
            if on_batch is not None:
                on_batch(batch)
            td = planning_query(batch, extra_keys)
            if horizon is not None:
                td.set("horizon", torch.full(td.batch_size, int(horizon), dtype=torch.long))
            if device is not None:
                td = td.to(device)
            planned = system.plan(td)
            plan = planned["plan"].to("cpu")
            if "plans" in planned.keys() and "plans_score" in planned.keys():
                top.append(planned["plans"].to("cpu").long())
                top_score.append(planned["plans_score"].to("cpu").double())
                if "plans_weight" in planned.keys():
                    top_weight.append(planned["plans_weight"].to("cpu").double())
            if plan.shape != batch["action"].shape:
                raise RuntimeError(
                    f"{type(system).__name__}.plan returned plans of shape {tuple(plan.shape)}, expected {tuple(batch['action'].shape)}"
                )
            preds.append(plan.long())
            gts.append(batch["action"].long())
            for key, values in (("window", windows), ("task", tasks), ("episode", videos)):
                if key in batch.keys():
                    values.append(batch[key][:, 0])
    if not preds:
        if shard is None:
            raise ValueError("the dataset has no windows to evaluate")
        empty = np.zeros((0, 0), dtype=np.int64)
        return PlanningOutcome(window=None, task=None, gt=empty, pred=empty)
    cat = lambda xs: torch.cat(xs).numpy()  # noqa: E731
    plans = plans_score = plans_weight = None
    if len(top) == len(preds) and len({t.shape[1] for t in top}) == 1:
        plans, plans_score = cat(top), cat(top_score)
        plans_weight = cat(top_weight) if len(top_weight) == len(preds) else None
    return PlanningOutcome(window=_first_step(windows, len(preds)), task=_first_step(tasks, len(preds)),
                           gt=cat(gts), pred=cat(preds), video=_first_step(videos, len(preds)),
                           plans=plans, plans_score=plans_score, plans_weight=plans_weight)


#: How a system's K plan scores become the weights of its plan distribution.
PLAN_WEIGHTS = {
    "auto": "the system's own weights of its K plans where it gives them (plans_weight: 1/K for retrieval's K nearest "
            "windows and random's K uniform plans), else the softmax of their scores",
    "softmax": "softmax of the K plan scores (the scores as log-weights: for score=likelihood, the "
               "likelihoods renormalised over the K plans); -inf scores weigh 0",
    "uniform": "1/K for each of the K plans",
}


def plan_weights(scores: np.ndarray, method: str = "softmax") -> np.ndarray:
    """``[N, K]`` weights (rows sum to 1) of K scored plans: ``softmax`` of the scores or ``uniform``.

    Examples:
        >>> plan_weights(np.array([[0.0, np.log(3.0)], [1.0, -np.inf]])).round(3).tolist()
        [[0.25, 0.75], [1.0, 0.0]]
    """
    if method not in PLAN_WEIGHTS or method == "auto":
        raise ValueError(f"plan_weights: {method!r} is not one of 'softmax', 'uniform'")
    s = np.asarray(scores, dtype=np.float64)
    if method == "uniform":
        return np.full(s.shape, 1.0 / s.shape[1])
    finite = np.isfinite(s)
    top = np.where(finite, s, -np.inf).max(axis=1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    w = np.where(finite, np.exp(np.where(finite, s, 0.0) - top), 0.0)
    total = w.sum(axis=1, keepdims=True)
    return np.where(total > 0, w / np.where(total > 0, total, 1.0), 1.0 / s.shape[1])


def evaluate_uncertainty(outcome: PlanningOutcome, num_actions: int, weights: str = "auto",
                         prior_weight: float = 1.0, confidence: float = 0.9, n_resamples: int = 1000, seed: int = 0,
                         interval: str = "videos", keep_resamples: bool = False) -> dict | None:
    """ModePrec, ModeRec, KL, NLL (and their variants, :mod:`ddn_rl.metrics.uncertainty`) of the
    system's K plans per window, weighted by ``weights``, with intervals; ``None`` when the system
    returned no K plans.

    ``weights`` (:data:`PLAN_WEIGHTS`): ``"auto"`` takes the system's ``plans_weight`` where it returned
    them and the softmax of ``plans_score`` otherwise; ``"softmax"`` or ``"uniform"`` force one rule.

    Every test window is a query; its reference distribution is the ground truth of the windows with
    the same first and last action (the releases' grouping). The intervals resample test videos
    (``interval='videos'``; ``'windows'``: windows i.i.d.) and recompute every metric on each resample,
    the references included (:mod:`ddn_rl.metrics.uncertainty_bootstrap`): ``value ± t_{V-1} · sd``.
    With ``keep_resamples`` the resampled values stay under ``"resamples"`` (``{metric: [R]}``, for the
    interval over training seeds; not for results files).
    """
    if outcome.plans is None:
        return None
    from ddn_rl.metrics.bootstrap import seed_resample_interval
    from ddn_rl.metrics.uncertainty import uncertainty_metrics
    from ddn_rl.metrics.uncertainty_bootstrap import RESAMPLED_UNCERTAINTY_KEYS, uncertainty_resamples

    if weights not in PLAN_WEIGHTS:
        raise ValueError(f"plan_weights: {weights!r} is not one of {', '.join(map(repr, PLAN_WEIGHTS))}")
    groups, method = interval_groups(outcome.video, interval)
    own = weights == "auto" and outcome.plans_weight is not None
    used = "system" if own else ("softmax" if weights == "auto" else weights)
    w = outcome.plans_weight if own else plan_weights(outcome.plans_score, used)
    metrics = uncertainty_metrics(outcome.plans, outcome.gt, num_actions=num_actions, weights=w, prior_weight=prior_weight)
    resamples = uncertainty_resamples(outcome.plans, outcome.gt, num_actions, units=groups, n_resamples=n_resamples,
                                      seed=seed, weights=w, prior_weight=prior_weight)
    record = interval_record(f"{method}/recomputed", confidence, n_resamples, groups, outcome.gt.shape[0])
    n_units = record["num_videos"] or record["num_windows"]
    intervals = {k: list(seed_resample_interval([metrics[k]], resamples[k][None], n_units, confidence)[1:])
                 for k in RESAMPLED_UNCERTAINTY_KEYS}
    out = {
        "metrics": metrics,
        "intervals": intervals,
        "interval": record,
        "k": int(outcome.plans.shape[1]),
        "weights": used,
        "weights_description": "the system's own weights (plans_weight)" if own else PLAN_WEIGHTS[used],
        "prior_weight": prior_weight,
        "groups": "windows with the same first and last ground-truth action (P3IV/PDPP/SCHEMA releases)",
        "num_windows": int(outcome.gt.shape[0]),
    }
    if keep_resamples:
        out["resamples"] = resamples
        out["video"] = groups
    return out


def interval_groups(video, interval: str):
    """``(groups, method)``: the bootstrap's resampling units for ``interval`` (``'videos'`` | ``'windows'``).

    ``'videos'`` without video ids falls back to windows, and says so in ``method``.
    """
    if interval not in ("videos", "windows"):
        raise ValueError(f"interval: {interval!r} is not one of 'videos', 'windows'")
    if interval == "videos" and video is not None:
        return np.asarray(video), "videos"
    return None, "windows"


def interval_record(method: str, confidence: float, n_resamples: int, groups, n: int) -> dict:
    """What results files say about an interval: its method in words, level, resamples, units."""
    return {
        "method": method,
        "description": INTERVAL_METHODS[method],
        "confidence": confidence,
        "n_resamples": int(n_resamples),
        "num_videos": None if groups is None else group_index(groups, n)[1],
        "num_windows": int(n),
    }


def metric_variants(miou_batch_size: int | None = MIOU_BATCH_SIZE, seed: int = 0,
                    cumulative_batch_size: int | None = MIOU_CUMULATIVE_BATCH_SIZE) -> dict:
    """How each named variant was computed (written next to the numbers; ``docs/metrics.md``)."""
    batch = ("the whole split as one batch" if miou_batch_size is None else
             f"batches of {miou_batch_size} windows in a random order (seed {seed}), averaged weighted by batch size "
             "(PDPP's MIoU1: 256 per evaluation step over 8 GPUs = 32 per GPU, shuffled)")
    cumulative = ("the whole split as one batch" if cumulative_batch_size is None else
                  f"batches of {cumulative_batch_size} consecutive windows in the split's order")
    return {
        "success_rate": "every step right, mean over windows",
        "mean_accuracy": "per-position accuracy over all N·T positions",
        "mean_accuracy/macro_precision": "P3IV's mAcc: macro precision over labels in gt ∪ pred",
        "miou": "set IoU per window, mean over windows (PDPP's MIoU2)",
        "miou/batch": "set IoU of all ids pooled over " + batch,
        "miou/batch_size": miou_batch_size,
        "miou/cumulative": "SCHEMA's non-Viterbi accuracy() mIoU: window i scores the set IoU of the ids pooled over "
                           "windows 0…i of its batch, mean over windows, over " + cumulative
                           + " (SCHEMA: 256 per batch, test loader not shuffled)",
        "miou/cumulative_batch_size": cumulative_batch_size,
        "miou/bitwise": "bitwise AND/OR of the ids per window, mean over windows, on this vocabulary's 0-based ids "
                        "(depends on the id numbering; not comparable with P3IV's or SCHEMA's numbers)",
        "first_step_accuracy": "first action right", "last_step_accuracy": "last action right",
    }


def evaluate_planning(
    outcome: PlanningOutcome,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
    interval: str = "videos",
    miou_batch_size: int | None = MIOU_BATCH_SIZE,
    keep_per_window: bool = False,
    cumulative_batch_size: int | None = MIOU_CUMULATIVE_BATCH_SIZE,
) -> dict:
    """Every named metric, a bootstrap interval for each per-window metric, and accuracy by step.

    ``interval='videos'`` (default) resamples test videos (all windows of a video together, from
    ``outcome.video``); ``'windows'`` resamples windows i.i.d. (understates the error). ``miou/batch`` is
    computed over batches of ``miou_batch_size`` windows in a seeded random order (``None``: the whole
    split as one batch), ``miou/cumulative`` over batches of ``cumulative_batch_size`` consecutive windows
    in the split's order (SCHEMA's). ``result["interval"]`` and ``result["metric_variants"]`` say how. With
    ``keep_per_window`` the per-window values and video ids are kept under ``"per_window"`` and
    ``"video"`` (numpy arrays; for aggregating over seeds, not for results files).
    """
    groups, method = interval_groups(outcome.video, interval)
    metrics = planning_metrics(outcome.pred, outcome.gt)
    order = np.random.default_rng(seed).permutation(len(outcome.gt))
    metrics["miou/batch"] = miou(outcome.pred[order], outcome.gt[order], variant="batch", batch_size=miou_batch_size)
    metrics["miou/cumulative"] = miou(outcome.pred, outcome.gt, variant="cumulative", batch_size=cumulative_batch_size)
    per_window = per_sample_metrics(outcome.pred, outcome.gt)
    intervals = {
        key: list(bootstrap_interval(per_window[key], confidence=confidence, n_resamples=n_resamples, seed=seed, groups=groups))
        for key in PER_SAMPLE_METRIC_KEYS
    }
    out = {
        "metrics": metrics,
        "intervals": intervals,
        "confidence": confidence,
        "interval": interval_record(method, confidence, n_resamples, groups, len(outcome.gt)),
        "metric_variants": metric_variants(miou_batch_size, seed, cumulative_batch_size),
        "accuracy_by_step": accuracy_by_step(outcome.pred, outcome.gt).tolist(),
        "num_windows": int(outcome.gt.shape[0]),
        "horizon": int(outcome.gt.shape[1]),
    }
    if keep_per_window:
        out["per_window"] = per_window
        out["video"] = groups
    return out


def walkthrough_clips(batch) -> torch.Tensor:
    """The T + 1 clips of each window: start, then the observation after each step ``[B, T+1, D]``."""
    return torch.cat([batch["observation"][:, :1], batch["next", "observation"]], dim=1)


def shuffle_middle(num: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """``num`` permutations of ``0 … n-1`` that keep the first and last element in place."""
    keys = torch.rand(num, n - 2, generator=generator)
    middle = keys.argsort(dim=1) + 1
    first = torch.zeros(num, 1, dtype=torch.long)
    last = torch.full((num, 1), n - 1, dtype=torch.long)
    return torch.cat([first, middle, last], dim=1)


def order_shuffled_clips(system, batch, generator: torch.Generator, device=None) -> torch.Tensor:
    """Shuffle the middle clips of each window of ``batch`` (``generator``) and let ``system.order``
    put them back; returns ``[B, T+1]``: the true index of the clip placed at each position."""
    clips = walkthrough_clips(batch).cpu()
    sigma = shuffle_middle(clips.shape[0], clips.shape[1], generator)
    shuffled = take_steps(clips, sigma)
    perm = system.order(shuffled if device is None else shuffled.to(device)).to("cpu").long()
    return torch.take_along_dim(sigma, perm, dim=1)


def collect_orders(system, dataset, batch_size: int = 1024, seed: int = 0, device=None, shard=None, on_batch=None):
    """Order the shuffled clips of every window once: ``(order [N, T+1], video [N] or None)``.

    Each window's middle clips are shuffled with a generator seeded by ``seed`` (the same shuffles on
    every call) and put back by ``system.order`` (:func:`order_shuffled_clips`); ``order[i, k]`` is the
    true index of the clip placed at position ``k``. ``shard`` and ``on_batch`` as in
    :func:`collect_plans` (an empty shard gives ``order`` of shape ``[0, 0]``).
    """
    gen = torch.Generator().manual_seed(seed)
    predicted, videos = [], []
    with _evaluating(system):
        for batch in _windows(dataset, batch_size, shard):
            if on_batch is not None:
                on_batch(batch)
            predicted.append(order_shuffled_clips(system, batch, gen, device))
            if "episode" in batch.keys():
                videos.append(batch["episode"][:, 0])
    if not predicted:
        if shard is None:
            raise ValueError("the dataset has no windows to evaluate")
        return np.zeros((0, 0), dtype=np.int64), None
    return torch.cat(predicted).numpy(), _first_step(videos, len(predicted))


def evaluate_walkthrough(
    system, dataset, batch_size: int = 1024, seed: int = 0, confidence: float = 0.9, n_resamples: int = 1000, device=None,
    interval: str = "videos", keep_per_window: bool = False,
) -> dict:
    """Order the shuffled clips of every window; Hamming distance and pairwise accuracy with intervals
    (over videos by default, as :func:`evaluate_planning`).

    The system sees the clips as ``shuffled = clips[:, sigma]`` and returns ``perm`` (positions into the
    shuffled clips); the clip it puts at position k is originally ``sigma[perm[k]]``, which is scored
    against the identity (:func:`collect_orders`).
    """
    pred, video = collect_orders(system, dataset, batch_size, seed, device)
    groups, method = interval_groups(video, interval)
    gt = np.broadcast_to(np.arange(pred.shape[1]), pred.shape)
    metrics = walkthrough_metrics(pred, gt)
    per_window = {
        "hamming_distance": hamming_distance(pred, gt, per_sample=True),
        "pairwise_accuracy": pairwise_accuracy(pred, gt, per_sample=True),
    }
    intervals = {
        k: list(bootstrap_interval(v, confidence=confidence, n_resamples=n_resamples, seed=seed, groups=groups))
        for k, v in per_window.items()
    }
    out = {"metrics": metrics, "intervals": intervals, "confidence": confidence, "num_windows": int(pred.shape[0]),
           "interval": interval_record(method, confidence, n_resamples, groups, pred.shape[0])}
    if keep_per_window:
        out["per_window"] = per_window
        out["video"] = groups
    return out
