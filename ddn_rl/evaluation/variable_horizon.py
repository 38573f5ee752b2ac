"""Evaluation with an unknown horizon: test windows of several lengths, each planned without its length.

:func:`collect_length_candidates` plans every window of ``{T: dataset}`` (the test split curated at each
horizon ``T``: windows of several lengths of the same videos) once for every length of the range
(:func:`~ddn_rl.planners.horizon.plan_every_length`); every length rule is then scored on the same plans
(:func:`choose_plans`), and the known-length reference is the plan of each window's true length, from the
same search. :func:`evaluate_mixed_lengths` scores chosen plans with
:mod:`ddn_rl.metrics.variable_length` (length accuracy, SR, mAcc, mIoU over windows of mixed length),
bootstrap intervals over test videos, the metrics per true length and the confusion of true and
chosen lengths.

Examples:
    >>> import torch
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> class Zeros:  # plans action 0 for any length, and scores shorter plans higher
    ...     def plan(self, td):
    ...         h = int(td["horizon"][0])
    ...         td.set("plan_score", torch.full(td.shape, -float(h)))
    ...         return td.set("plan", torch.zeros(td.shape[0], h, dtype=torch.long))
    >>> data = {t: SyntheticWindows(num_windows=4, horizon=t, obs_dim=4, num_actions=3, sequence_length=6) for t in (2, 3)}
    >>> outcome = collect_length_candidates(Zeros(), data, batch_size=3)
    >>> outcome.gt_length.tolist(), tuple(outcome.candidates.plans.shape)
    ([2, 2, 2, 2, 3, 3, 3, 3], (8, 2, 3))
    >>> plan, length = choose_plans(outcome, "nearest")
    >>> result = evaluate_mixed_lengths(outcome, plan, length, n_resamples=50)
    >>> result["metrics"]["length_accuracy"], result["confusion"]
    (0.5, [[4, 0], [4, 0]])
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from ddn_rl.data.queries import planning_query
from ddn_rl.evaluation.evaluate import _evaluating, interval_groups, interval_record
from ddn_rl.metrics.bootstrap import bootstrap_interval
from ddn_rl.metrics.variable_length import MIXED_LENGTH_METRIC_KEYS, length_confusion, mixed_length_metrics
from ddn_rl.planners.horizon import LengthCandidates, check_lengths, choose_length, parse_rule, plan_every_length

__all__ = ["MixedLengthOutcome", "choose_plans", "collect_length_candidates", "evaluate_mixed_lengths", "length_diagnostics", "KNOWN"]

#: the reference rule: every window planned with its true length
KNOWN = "known"


@dataclass
class MixedLengthOutcome:
    """The windows of every length, their ground truth and the plans of every length for each."""

    gt: np.ndarray  # [N, t_max] true actions, -1 past each window's length
    gt_length: np.ndarray  # [N]
    candidates: LengthCandidates  # each window's best plan of every length (and its scores)
    video: np.ndarray | None = None  # [N] the window's video (``episode``: the same ids at every horizon)
    window: np.ndarray | None = None  # [N] the window's id in its horizon's dataset

    @property
    def lengths(self) -> tuple[int, ...]:
        return self.candidates.lengths


def _cat(parts: list) -> torch.Tensor | None:
    return None if not parts or any(p is None for p in parts) else torch.cat(parts)


def collect_length_candidates(systems, datasets: Mapping[int, Any], batch_size: int = 1024, device=None,
                              goal_variances: Mapping[int, torch.Tensor] | None = None, lengths=None, stop_head=None,
                              length_head=None) -> MixedLengthOutcome:
    """Plan every window of every dataset once for every length of ``lengths`` (default: the datasets' horizons).

    ``systems``, ``goal_variances``, ``stop_head`` and ``length_head`` as in
    :func:`~ddn_rl.planners.horizon.plan_every_length`; the systems are in eval mode and without gradients.
    """
    lengths = check_lengths(list(datasets) if lengths is None else list(lengths))
    outside = sorted(set(datasets) - set(lengths))
    if outside:
        raise ValueError(f"windows of lengths {outside} cannot be planned right: the lengths planned are {list(lengths)}")
    t_max = lengths[-1]
    gts, gt_lengths, videos, windows, parts = [], [], [], [], []
    with _evaluating_all(systems):
        for horizon in sorted(datasets):
            for batch in datasets[horizon].iter_windows(batch_size):
                if batch["action"].shape[1] != horizon:
                    raise ValueError(f"the dataset for length {horizon} holds windows of {batch['action'].shape[1]} steps")
                td = planning_query(batch)
                if device is not None:
                    td = td.to(device)
                parts.append(plan_every_length(systems, td, lengths, goal_variances, stop_head=stop_head, length_head=length_head))
                gt = torch.full((batch.shape[0], t_max), -1, dtype=torch.long)
                gt[:, :horizon] = batch["action"].to("cpu").long()
                gts.append(gt)
                gt_lengths.append(torch.full((batch.shape[0],), horizon, dtype=torch.long))
                videos.append(batch["episode"][:, 0].to("cpu") if "episode" in batch.keys() else None)
                windows.append(batch["window"][:, 0].to("cpu") if "window" in batch.keys() else None)
    if not parts:
        raise ValueError("the datasets have no windows to evaluate")
    candidates = LengthCandidates(lengths, torch.cat([p.plans for p in parts]), log_prob=_cat([p.log_prob for p in parts]),
                                  distance=_cat([p.distance for p in parts]), score=_cat([p.score for p in parts]),
                                  latent_dim=parts[0].latent_dim, stop_log_prob=_cat([p.stop_log_prob for p in parts]),
                                  length_log_prob=_cat([p.length_log_prob for p in parts]))
    as_numpy = lambda xs: None if _cat(xs) is None else _cat(xs).numpy()  # noqa: E731
    return MixedLengthOutcome(gt=torch.cat(gts).numpy(), gt_length=torch.cat(gt_lengths).numpy(), candidates=candidates,
                              video=as_numpy(videos), window=as_numpy(windows))


@contextlib.contextmanager
def _evaluating_all(systems):
    """Every system of ``systems`` (one, or ``{length: system}``) in eval mode, without gradients, for the block."""
    with contextlib.ExitStack() as stack:
        for system in (systems.values() if isinstance(systems, Mapping) else [systems]):
            stack.enter_context(_evaluating(system))
        yield


def choose_plans(outcome: MixedLengthOutcome, rule: str, *, goal_variances=None, epsilon: float | None = None,
                 log_prior: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(plans [N, t_max], lengths [N])`` chosen by ``rule`` (a rule of :mod:`ddn_rl.planners.horizon`,
    ``"+prior"`` with ``log_prior``) or :data:`KNOWN` (each window's true length)."""
    if rule == KNOWN:
        index = torch.as_tensor(np.searchsorted(np.asarray(outcome.lengths), outcome.gt_length))
    else:
        name, with_prior = parse_rule(rule)
        if with_prior and log_prior is None:
            raise ValueError(f"length rule {rule!r} needs the length prior (the training split's windows per length)")
        index = choose_length(outcome.candidates, name, goal_variances=goal_variances, epsilon=epsilon,
                              log_prior=log_prior if with_prior else None)
    plan, length = outcome.candidates.plan_at(index)
    return plan.numpy(), length.numpy()


def evaluate_mixed_lengths(outcome: MixedLengthOutcome, plan: np.ndarray, plan_length: np.ndarray, confidence: float = 0.9,
                           n_resamples: int = 1000, seed: int = 0, interval: str = "videos", keep_per_window: bool = False) -> dict:
    """The mixed-length metrics of ``plan`` with bootstrap intervals, the metrics per true length and the
    length confusion (rows: true length, columns: chosen, over ``outcome.lengths``).

    ``keep_per_window`` keeps the per-window values under ``"per_window"`` and the groups under ``"video"``
    (for intervals over seeds; not for results files).
    """
    per_window = mixed_length_metrics(plan, plan_length, outcome.gt, outcome.gt_length, per_sample=True)
    groups, method = interval_groups(outcome.video, interval)
    intervals = {k: list(bootstrap_interval(per_window[k], confidence=confidence, n_resamples=n_resamples, seed=seed, groups=groups))
                 for k in MIXED_LENGTH_METRIC_KEYS}
    by_length = {}
    for length in outcome.lengths:
        rows = outcome.gt_length == length
        if rows.any():
            by_length[int(length)] = {"num_windows": int(rows.sum()), **{k: float(per_window[k][rows].mean()) for k in MIXED_LENGTH_METRIC_KEYS}}
    out = {
        "metrics": {k: float(v.mean()) for k, v in per_window.items()},
        "intervals": intervals,
        "confidence": confidence,
        "interval": interval_record(method, confidence, n_resamples, groups, len(outcome.gt_length)),
        "by_true_length": by_length,
        "lengths": [int(t) for t in outcome.lengths],
        "confusion": length_confusion(plan_length, outcome.gt_length, outcome.lengths).tolist(),
        "chosen_length_share": {int(t): float((plan_length == t).mean()) for t in outcome.lengths},
        "num_windows": int(len(outcome.gt_length)),
    }
    if keep_per_window:
        out["per_window"] = per_window
        out["video"] = groups
    return out


def length_diagnostics(outcome: MixedLengthOutcome, goal_variances=None) -> dict:
    """What the length rules see, averaged per true length (rows) and planned length (columns, both
    ``outcome.lengths``): ``distance`` (the predicted end's per-dimension squared distance to the goal),
    ``relative_distance`` (the same over ``σ²_T`` of the planned length), ``log_prob`` (Σ log P) and
    ``score`` (the system's plan score); None where the system gives none.

    Examples:
        >>> from ddn_rl.planners.horizon import LengthCandidates
        >>> found = LengthCandidates((2, 3), torch.zeros(3, 2, 3, dtype=torch.long),
        ...                          distance=torch.tensor([[1.0, 0.5], [3.0, 1.0], [5.0, 2.0]]))
        >>> out = MixedLengthOutcome(gt=np.zeros((3, 3), dtype=np.int64), gt_length=np.array([2, 3, 3]), candidates=found)
        >>> d = length_diagnostics(out, {2: torch.tensor([0.5, 1.0]), 3: torch.tensor([1.0, 1.0, 1.0])})
        >>> d["distance"], d["relative_distance"], d["log_prob"]
        ([[1.0, 0.5], [4.0, 1.5]], [[2.0, 0.5], [8.0, 1.5]], None)
    """
    found = outcome.candidates
    rows = [outcome.gt_length == t for t in outcome.lengths]

    def table(values):
        if values is None:
            return None
        v = values.double().numpy()
        return [[float(v[r, j].mean()) if r.any() else float("nan") for j in range(v.shape[1])] for r in rows]

    relative = None
    if found.distance is not None and goal_variances is not None and all(t in goal_variances for t in found.lengths):
        variance = torch.tensor([float(torch.as_tensor(goal_variances[t]).reshape(-1)[0]) for t in found.lengths])
        relative = found.distance / variance
    return {"lengths": [int(t) for t in found.lengths], "distance": table(found.distance), "relative_distance": table(relative),
            "log_prob": table(found.log_prob), "score": table(found.score)}
