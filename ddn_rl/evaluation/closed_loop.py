"""Closed-loop (receding-horizon) evaluation on held-out windows, beside the open-loop plans.

:func:`collect_closed_loop` replays every window of a split in a
:class:`~ddn_rl.envs.replay.WindowReplayEnv` and lets the system act through a
:class:`~ddn_rl.planners.replanning.ReplanningPolicy`: at step ``k`` the system sees the real observation
after the true steps ``a_1 … a_{k−1}`` (the video's clip) and the goal, plans the ``T − k + 1`` steps left,
and its first action is scored against ``a_k``; then the true step happens whatever it said (the agent
is told when it was wrong and goes on from the real next state). :func:`evaluate_closed_loop` scores the
actions:

- ``step_accuracy``: the fraction of the ``N · T`` steps whose action was right;
- ``success_rate``: the fraction of windows with every step right;
- ``accuracy_by_step``: the accuracy at each step ``k``;

each per-window metric with a bootstrap interval over test videos (as :func:`~ddn_rl.evaluation.evaluate.evaluate_planning`),
and, given the open-loop plans of the same windows (:func:`~ddn_rl.evaluation.evaluate.collect_plans`), the
open-loop ``success_rate`` and ``mean_accuracy`` and the paired differences closed − open, with their
intervals (the same resampled videos for both).

Examples:
    >>> import torch
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> class Zeros:  # plans action 0 at every step
    ...     def plan(self, td):
    ...         h = int(td["horizon"].reshape(-1)[0])
    ...         return td.set("plan", torch.zeros(td.shape[0], h, dtype=torch.long))
    >>> data = SyntheticWindows(num_windows=6, horizon=3, obs_dim=4, num_actions=3)
    >>> outcome = collect_closed_loop(Zeros(), data, batch_size=4)
    >>> outcome.actions.shape, bool((outcome.actions == 0).all())
    ((6, 3), True)
    >>> result = evaluate_closed_loop(outcome, n_resamples=50)
    >>> bool(result["metrics"]["step_accuracy"] == (outcome.gt == 0).mean())  # the steps whose true action is 0
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ddn_rl.envs.replay import WindowReplayEnv
from ddn_rl.evaluation.evaluate import PlanningOutcome, _evaluating, interval_groups, interval_record
from ddn_rl.metrics.bootstrap import bootstrap_interval
from ddn_rl.planners.replanning import ReplanningPolicy

__all__ = ["ClosedLoopOutcome", "collect_closed_loop", "evaluate_closed_loop", "recurrent_state_primer_for"]


@dataclass
class ClosedLoopOutcome:
    """The actions taken in every window, in the dataset's window order."""

    gt: np.ndarray  # [N, T] the windows' true actions
    actions: np.ndarray  # [N, T] the action the system chose at each step (after the true earlier steps)
    video: np.ndarray | None = None  # [N] the window's video (``episode``), None if absent
    window: np.ndarray | None = None  # [N] window ids, None if absent


def recurrent_state_primer_for(system):
    """The ``TensorDictPrimer`` of P's recurrent state for a system with a DDN that has P, else ``None``."""
    ddn = getattr(system, "ddn", None)
    if ddn is None or getattr(ddn, "conjugate_dynamics", None) is None:
        return None
    from ddn_rl.envs.latent import recurrent_state_primer

    return recurrent_state_primer(ddn.action_prior_module())


def collect_closed_loop(system, dataset, batch_size: int = 1024, device=None, recurrent_state: str = "carry") -> ClosedLoopOutcome:
    """Replay every window of ``dataset`` once, replanning after each step (module docstring).

    Each batch of windows from ``dataset.iter_windows(batch_size)`` is one
    :class:`~ddn_rl.envs.replay.WindowReplayEnv`; ``env.rollout(T, policy)`` plays it, the system in eval
    mode and without gradients. ``recurrent_state``: ``"carry"`` P's state along the true steps (the env
    gets a primer of it, so the rollout passes it from step to step) or ``"reset"`` it before every replan
    (:class:`~ddn_rl.planners.replanning.ReplanningPolicy`).
    """
    policy = ReplanningPolicy(system, recurrent_state=recurrent_state)
    primer = recurrent_state_primer_for(system) if recurrent_state == "carry" else None
    if primer is not None:
        from torchrl.envs import TransformedEnv
    gts, actions, videos, windows = [], [], [], []
    with _evaluating(system):
        for batch in dataset.iter_windows(batch_size):
            env = WindowReplayEnv(batch if device is None else batch.to(device), int(dataset.num_actions))
            if primer is not None:
                env = TransformedEnv(env, primer.clone())
            rollout = env.rollout(env.horizon, policy=policy, break_when_any_done=False)
            if rollout.shape != batch.shape:
                raise RuntimeError(f"the closed-loop rollout has shape {tuple(rollout.shape)}, expected {tuple(batch.shape)}")
            actions.append(rollout["action"].to("cpu").long())
            gts.append(batch["action"].to("cpu").long())
            for key, values in (("episode", videos), ("window", windows)):
                if key in batch.keys():
                    values.append(batch[key][:, 0].to("cpu"))
    if not actions:
        raise ValueError("the dataset has no windows to evaluate")
    first = lambda xs: torch.cat(xs).numpy() if len(xs) == len(actions) else None  # noqa: E731
    return ClosedLoopOutcome(gt=torch.cat(gts).numpy(), actions=torch.cat(actions).numpy(), video=first(videos), window=first(windows))


def evaluate_closed_loop(
    outcome: ClosedLoopOutcome,
    open_loop: PlanningOutcome | None = None,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    seed: int = 0,
    interval: str = "videos",
    keep_per_window: bool = False,
) -> dict:
    """Step accuracy, whole-sequence success, accuracy by step (closed loop) and, with ``open_loop``, the
    open-loop success and accuracy of the same windows and the differences, each with a bootstrap interval.

    ``keep_per_window`` keeps the per-window values under ``"per_window"`` and the resampling groups under
    ``"video"`` (for intervals over seeds; not for results files).
    """
    gt, acts = np.asarray(outcome.gt), np.asarray(outcome.actions)
    if gt.shape != acts.shape or gt.ndim != 2:
        raise ValueError(f"closed-loop actions {acts.shape} and ground truth {gt.shape} must both be [N, T]")
    groups, method = interval_groups(outcome.video, interval)
    right = acts == gt
    per_window = {"step_accuracy": right.mean(1), "success_rate": right.all(1).astype(np.float64)}
    if open_loop is not None:
        if not np.array_equal(np.asarray(open_loop.gt), gt):
            raise ValueError("the open-loop outcome is not of the same windows (its ground truth differs)")
        open_right = np.asarray(open_loop.pred) == gt
        per_window["open_loop_success_rate"] = open_right.all(1).astype(np.float64)
        per_window["open_loop_mean_accuracy"] = open_right.mean(1)
        per_window["success_gain"] = per_window["success_rate"] - per_window["open_loop_success_rate"]
        per_window["accuracy_gain"] = per_window["step_accuracy"] - per_window["open_loop_mean_accuracy"]
    metrics = {key: float(values.mean()) for key, values in per_window.items()}
    intervals = {key: list(bootstrap_interval(values, confidence=confidence, n_resamples=n_resamples, seed=seed, groups=groups))
                 for key, values in per_window.items()}
    out = {
        "metrics": metrics,
        "intervals": intervals,
        "confidence": confidence,
        "interval": interval_record(method, confidence, n_resamples, groups, gt.shape[0]),
        "accuracy_by_step": right.mean(0).tolist(),
        "open_loop_accuracy_by_step": None if open_loop is None else (np.asarray(open_loop.pred) == gt).mean(0).tolist(),
        "num_windows": int(gt.shape[0]),
        "horizon": int(gt.shape[1]),
    }
    if keep_per_window:
        out["per_window"] = per_window
        out["video"] = groups
    return out
