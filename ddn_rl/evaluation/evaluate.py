"""Evaluate a planning system on every window of a split, exactly once.

:func:`collect_plans` plans each window (start = ``observation[:, 0]``, goal = ``goal_observation[:, 0]``)
with ``system.plan`` and gathers ground truth and plans; :func:`evaluate_planning` scores them with every
named metric of :mod:`ddn_rl.metrics.planning` and 90 % bootstrap intervals over windows.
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

from dataclasses import dataclass

import numpy as np
import torch

from ddn_rl.data.queries import planning_query
from ddn_rl.metrics.bootstrap import bootstrap_interval
from ddn_rl.metrics.planning import PER_SAMPLE_METRIC_KEYS, accuracy_by_step, per_sample_metrics, planning_metrics
from ddn_rl.metrics.walkthrough import hamming_distance, pairwise_accuracy, walkthrough_metrics


@dataclass
class PlanningOutcome:
    """Ground truth and plans of every window, in the dataset's window order."""

    window: np.ndarray  # [N] window ids
    task: np.ndarray  # [N]
    gt: np.ndarray  # [N, T]
    pred: np.ndarray  # [N, T]


@torch.no_grad()
def collect_plans(system, dataset, batch_size: int = 1024, device=None, extra_keys=()) -> PlanningOutcome:
    """Plan every window of ``dataset`` once and return ground truth and plans."""
    windows, tasks, gts, preds = [], [], [], []
    was_training = getattr(system, "training", False)
    if hasattr(system, "eval"):
        system.eval()
    try:
        for batch in dataset.iter_windows(batch_size):
            td = planning_query(batch, extra_keys)
            if device is not None:
                td = td.to(device)
            plan = system.plan(td)["plan"].to("cpu")
            if plan.shape != batch["action"].shape:
                raise RuntimeError(
                    f"{type(system).__name__}.plan returned plans of shape {tuple(plan.shape)}, expected {tuple(batch['action'].shape)}"
                )
            preds.append(plan.long())
            gts.append(batch["action"].long())
            windows.append(batch["window"][:, 0])
            tasks.append(batch["task"][:, 0])
    finally:
        if was_training:
            system.train()
    if not preds:
        raise ValueError("the dataset has no windows to evaluate")
    cat = lambda xs: torch.cat(xs).numpy()  # noqa: E731
    return PlanningOutcome(window=cat(windows), task=cat(tasks), gt=cat(gts), pred=cat(preds))


def evaluate_planning(outcome: PlanningOutcome, confidence: float = 0.9, n_resamples: int = 1000, seed: int = 0) -> dict:
    """Every named metric, a bootstrap interval for each per-window metric, and accuracy by step."""
    metrics = planning_metrics(outcome.pred, outcome.gt)
    per_window = per_sample_metrics(outcome.pred, outcome.gt)
    intervals = {
        key: list(bootstrap_interval(per_window[key], confidence=confidence, n_resamples=n_resamples, seed=seed))
        for key in PER_SAMPLE_METRIC_KEYS
    }
    return {
        "metrics": metrics,
        "intervals": intervals,
        "confidence": confidence,
        "accuracy_by_step": accuracy_by_step(outcome.pred, outcome.gt).tolist(),
        "num_windows": int(outcome.gt.shape[0]),
        "horizon": int(outcome.gt.shape[1]),
    }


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
    shuffled = torch.take_along_dim(clips, sigma[..., None], dim=1)
    perm = system.order(shuffled if device is None else shuffled.to(device)).to("cpu").long()
    return torch.take_along_dim(sigma, perm, dim=1)


@torch.no_grad()
def evaluate_walkthrough(
    system, dataset, batch_size: int = 1024, seed: int = 0, confidence: float = 0.9, n_resamples: int = 1000, device=None
) -> dict:
    """Order the shuffled clips of every window; Hamming distance and pairwise accuracy with intervals.

    The system sees the clips as ``shuffled = clips[:, sigma]`` and returns ``perm`` (positions into the
    shuffled clips); the clip it puts at position k is originally ``sigma[perm[k]]``, which is scored
    against the identity.
    """
    gen = torch.Generator().manual_seed(seed)
    if hasattr(system, "eval"):
        system.eval()
    predicted = [order_shuffled_clips(system, batch, gen, device) for batch in dataset.iter_windows(batch_size)]
    if not predicted:
        raise ValueError("the dataset has no windows to evaluate")
    pred = torch.cat(predicted).numpy()
    gt = np.broadcast_to(np.arange(pred.shape[1]), pred.shape)
    metrics = walkthrough_metrics(pred, gt)
    per_window = {
        "hamming_distance": hamming_distance(pred, gt, per_sample=True),
        "pairwise_accuracy": pairwise_accuracy(pred, gt, per_sample=True),
    }
    intervals = {
        k: list(bootstrap_interval(v, confidence=confidence, n_resamples=n_resamples, seed=seed)) for k, v in per_window.items()
    }
    return {"metrics": metrics, "intervals": intervals, "confidence": confidence, "num_windows": int(pred.shape[0])}
