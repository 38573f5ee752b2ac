"""Validation and model selection: every validation window planned (or ordered) and scored, and the
score that ranks validations by ``optim.selection``.

:func:`evaluate_windows` is the validation pass of the training loop: the evaluation's own
``collect_plans`` / ``collect_orders`` over the split (this rank's block under DDP, gathered), the
planning (or walkthrough) metrics, and the mean loss entries of the same batches.
:func:`check_selection` refuses an ``optim.selection`` that names no validation metric before the
first epoch; :func:`selection_score` ranks a validation.

Examples:
    >>> selection_score({"success_rate": 0.2, "loss": 1.5}, ["success_rate", "-loss"])
    (0.2, -1.5)
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch

from ddn_rl.training import distributed as ddist
from ddn_rl.training.logging import flatten_metrics
from ddn_rl.utils.config import ConfigError

__all__ = ["check_selection", "evaluate_windows", "selection_score", "validation_metric_names"]


def evaluate_windows(system, data, batch_size: int = 256, with_loss: bool = True, seed: int = 0,
                     keep_plans: dict | None = None) -> dict[str, Any]:
    """Plan every window of ``data`` with ``system.plan`` and score it; add the mean loss entries.

    The windows are planned by the evaluation's own pass (:func:`~ddn_rl.evaluation.evaluate.collect_plans`),
    which also hands each batch to the loss. Returns the :func:`~ddn_rl.metrics.planning_metrics`
    keys, ``windows``, and for trainable systems ``loss`` (the sum of the mean ``loss_*`` entries)
    and every loss entry and diagnostic averaged over windows. Under DDP each rank plans its block
    of windows and the results are gathered. A system that cannot plan (``supports_planning = False``:
    it only orders walkthrough clips) is scored on ordering instead
    (:func:`~ddn_rl.evaluation.evaluate.collect_orders`: each window's middle clips shuffled, seeded by
    ``seed``, so every validation sees the same shuffles) with :func:`~ddn_rl.metrics.walkthrough_metrics`.
    ``keep_plans`` (a dict) receives the gathered plans (``pred``, ``gt``, ``window``, ``task``, ``video``) of
    systems that plan, for the dashboards (:mod:`ddn_rl.training.dashboard`).

    Windows of several lengths (``data.by_horizon``: a :class:`~ddn_rl.data.mixed_horizon.MixedHorizonWindows`)
    are validated one length at a time, each planned with its own horizon (``td["horizon"]``); every metric
    is then the mean over all windows (each length weighted by its windows), ``horizon_<T>/success_rate`` and
    ``horizon_<T>/mean_accuracy`` are added, and ``keep_plans`` gets the shortest length's plans.
    """
    by_horizon = getattr(data, "by_horizon", None)
    if by_horizon is not None:
        return _evaluate_mixed(system, by_horizon, batch_size, with_loss, seed, keep_plans)
    return _evaluate_one(system, data, batch_size, with_loss, seed, keep_plans)


def _evaluate_mixed(system, by_horizon, batch_size, with_loss, seed, keep_plans) -> dict[str, Any]:
    """:func:`evaluate_windows` over ``{T: dataset}``: every length planned with its own horizon, window-weighted means."""
    if not getattr(system, "supports_planning", True):
        raise ValueError("validation on windows of several lengths plans each length; this system only orders walkthrough clips")
    parts = {}
    for i, (horizon, data) in enumerate(sorted(by_horizon.items())):
        parts[horizon] = _evaluate_one(system, data, batch_size, with_loss, seed, keep_plans if i == 0 else None, horizon=horizon)
    total = sum(p["windows"] for p in parts.values())
    shared = [k for k, v in parts[min(parts)].items() if isinstance(v, float) and all(k in p for p in parts.values())]
    metrics: dict[str, Any] = {k: sum(p[k] * p["windows"] for p in parts.values()) / total for k in shared}
    metrics["windows"] = int(total)
    for horizon, p in parts.items():
        metrics[f"horizon_{horizon}/success_rate"] = p["success_rate"]
        metrics[f"horizon_{horizon}/mean_accuracy"] = p["mean_accuracy"]
    return metrics


def _evaluate_one(system, data, batch_size, with_loss, seed, keep_plans, horizon: int | None = None) -> dict[str, Any]:
    import numpy as np

    from ddn_rl.evaluation.evaluate import collect_orders, collect_plans
    from ddn_rl.metrics import planning_metrics, walkthrough_metrics

    ctx = ddist.current_context()
    shard = (ctx.rank, ctx.world_size) if ctx.is_distributed else None
    device = system.device
    sums: dict[str, torch.Tensor] = {}
    count = [0]

    def add_loss(batch) -> None:
        count[0] += batch.shape[0]
        if with_loss and system.trainable:
            for key, value in system.loss(batch.to(device)).items():
                sums[key] = sums.get(key, 0.0) + value.detach().double().cpu() * batch.shape[0]

    plans = getattr(system, "supports_planning", True)
    if plans:
        outcome = collect_plans(system, data, batch_size, device=device, shard=shard, on_batch=add_loss, horizon=horizon)
        pred, gt = outcome.pred, outcome.gt
        ids = (outcome.window, outcome.task, outcome.video) if keep_plans is not None else None
    else:
        pred, _ = collect_orders(system, data, batch_size, seed=seed, device=device, shard=shard, on_batch=add_loss)
        gt = np.broadcast_to(np.arange(pred.shape[1]), pred.shape)
        ids = None
    parts = ddist.all_gather_objects((pred, gt, sums, count[0], ids))
    pred = np.concatenate([p[0] for p in parts if len(p[0])])
    gt = np.concatenate([p[1] for p in parts if len(p[1])])
    total = sum(p[3] for p in parts)
    metrics: dict[str, Any] = dict(planning_metrics(pred, gt) if plans else walkthrough_metrics(pred, gt))
    metrics["windows"] = int(total)
    if keep_plans is not None and plans:
        keep_plans.update(pred=pred, gt=gt, **{key: None if any(p[4][i] is None for p in parts if len(p[0])) else
                                               np.concatenate([p[4][i] for p in parts if len(p[0])])
                                               for i, key in enumerate(("window", "task", "video"))})
    if sums:
        merged: dict[str, torch.Tensor] = {}
        for p in parts:
            for key, value in p[2].items():
                merged[key] = merged.get(key, 0.0) + value
        means = {k: v / total for k, v in merged.items()}
        metrics["loss"] = float(sum(v for k, v in means.items() if k.startswith("loss_")))
        metrics.update(flatten_metrics({k: v.float() for k, v in means.items()}))
    return metrics


def validation_metric_names(system, val_data=None, batch_size: int = 8) -> set[str]:
    """The names :func:`evaluate_windows` returns for ``system`` (its loss entries from one ``val_data``
    batch, computed without gradients and without touching any random state)."""
    from ddn_rl.metrics import planning_metrics, walkthrough_metrics

    if getattr(system, "supports_planning", True):
        h = max(1, int(getattr(system, "horizon", 1) or 1))
        names = set(planning_metrics(torch.zeros(1, h, dtype=torch.long), torch.zeros(1, h, dtype=torch.long)))
    else:
        order = torch.arange(4).expand(2, 4).numpy()
        names = set(walkthrough_metrics(order, order))
    names.add("windows")
    if system.trainable and val_data is not None:
        names.add("loss")
        batch = next(iter(val_data.iter_windows(batch_size)), None)
        if batch is not None:
            was_training = system.training
            devices = [system.device] if system.device.type == "cuda" else []
            try:
                with torch.random.fork_rng(devices=devices), torch.no_grad():
                    system.eval()
                    names.update(flatten_metrics({k: v.float() for k, v in system.loss(batch.to(system.device)).items()}))
            finally:
                system.train(was_training)
    return names


def check_selection(system, val_data, cfg: Mapping[str, Any]) -> None:
    """``optim.selection`` must name validation metrics (checked before the first epoch, not after it)."""
    static = validation_metric_names(system)
    if all(key.lstrip("-") in static for key in cfg["selection"]):
        return
    names = validation_metric_names(system, val_data)
    unknown = [key for key in cfg["selection"] if key.lstrip("-") not in names]
    if unknown:
        raise ConfigError(f"optim.selection: {unknown} not validation metric(s); available: {sorted(names)}")


def selection_score(metrics: Mapping[str, Any], selection: list[str]) -> tuple[float, ...]:
    """The tuple that ranks a validation by ``optim.selection`` (higher is better; NaN is the worst)."""
    out = []
    for key in selection:
        name = key.lstrip("-")
        if name not in metrics:
            raise ConfigError(f"optim.selection: {name!r} is not a validation metric; available: {sorted(metrics)}")
        value = float(metrics[name])
        value = -value if key.startswith("-") else value
        out.append(-math.inf if math.isnan(value) else value)  # undefined (e.g. pairwise accuracy of N < 4 clips): worst
    return tuple(out)
