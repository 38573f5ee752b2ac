"""The diffusion planner's objective (PDPP) as a TorchRL :class:`~torchrl.objectives.LossModule`.

On a ``[B, T]`` window batch (docs/architecture.md) the clean sample is the one-hot plan
``x_0 = onehot(a_1 … a_T)``; a diffusion step ``t ~ U{0, …, N−1}`` and noise ``ε ~ N(0, I)`` per window
give ``x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε``; the U-Net, conditioned on the window's *true* task and its start
and goal observations (:class:`~ddn_rl.modules.plan_diffusion.PlanDiffusionModel`), estimates ``x_0``:

- ``loss_denoise``: ``Σ_k w_k ‖x̂_0[k] − x_0[k]‖² / Σ_k w_k``, averaged over the batch, with
  ``w = endpoint_weight`` (PDPP: 10) on the first and last step and 1 between: the first and last
  actions are the ones start and goal observations show;
- ``loss_task``: ``task_weight`` × the cross-entropy of the task classifier on ``[o_start, o_goal]``
  (it gives the task condition at test time; its gradient reaches only the classifier).

Diagnostics (detached): ``denoise_accuracy`` (the arg-max of ``x̂_0`` at each step against the true
action) and ``task_accuracy``.

``suffix_prob`` trains on shorter plans too: with that probability (per batch, in training mode) the batch
becomes the last ``h`` steps of its windows, ``h ~ U{1, …, T−1}``, started from the observation after step
``T − h`` (``("next", "observation")`` of the step before the suffix), which is what closed-loop
replanning gives the planner after each executed step (docs/closed_loop.md). 0 (PDPP) trains full
windows only.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
    >>> model = PlanDiffusionModel(obs_dim=6, num_actions=4, num_tasks=2, hidden_dim=8, dim_mults=(1,), task_hidden=8)
    >>> B, T = 5, 3
    >>> obs = torch.randn(B, T + 1, 6)
    >>> batch = TensorDict({"observation": obs[:, :-1], ("next", "observation"): obs[:, 1:],
    ...     "goal_observation": obs[:, -1:].expand(B, T, 6), "action": torch.randint(0, 4, (B, T)),
    ...     "task": torch.randint(0, 2, (B, 1)).expand(B, T)}, [B, T])
    >>> loss = PlanDiffusionLoss(model)
    >>> out = loss(batch)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_denoise', 'loss_task']
    >>> (out["loss_denoise"] + out["loss_task"]).backward()
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from ddn_rl.modules.plan_diffusion import PlanDiffusionModel

__all__ = ["PlanDiffusionLoss"]


class PlanDiffusionLoss(LossModule):
    """Denoising loss of the one-hot plan plus the task classifier's cross-entropy (module docstring).

    Args:
        model: the :class:`~ddn_rl.modules.plan_diffusion.PlanDiffusionModel` to train.

    Keyword Args:
        endpoint_weight: weight of the first and last step in ``loss_denoise`` (PDPP: 10).
        task_weight: weight of ``loss_task``.
        suffix_prob: probability that a training batch is cut to a random suffix of its windows.
        diagnostics: compute ``denoise_accuracy`` and ``task_accuracy``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``loss.set_keys(task="my_task")``).

        Attributes:
            observation: o_t of every step ``[B, T, D]`` (step 0's is the start). Defaults to ``"observation"``.
            next_observation: o after every step ``[B, T, D]`` (the starts of suffixes). Defaults to ``("next", "observation")``.
            goal_observation: o_g ``[B, T, D]`` (repeated) or ``[B, D]``. Defaults to ``"goal_observation"``.
            action: the true actions ``[B, T]`` int64. Defaults to ``"action"``.
            task: the window's task id ``[B, T]`` or ``[B]`` int64. Defaults to ``"task"``.
        """

        observation: NestedKey = "observation"
        next_observation: NestedKey = ("next", "observation")
        goal_observation: NestedKey = "goal_observation"
        action: NestedKey = "action"
        task: NestedKey = "task"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    OPTIONS = ("endpoint_weight", "task_weight", "suffix_prob", "diagnostics")

    def __init__(
        self,
        model: PlanDiffusionModel,
        *,
        endpoint_weight: float = 10.0,
        task_weight: float = 1.0,
        suffix_prob: float = 0.0,
        diagnostics: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (("endpoint_weight", endpoint_weight), ("task_weight", task_weight)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"model.{name}: must be a finite number >= 0, got {value!r}")
        if isinstance(suffix_prob, bool) or not isinstance(suffix_prob, (int, float)) or not 0.0 <= suffix_prob <= 1.0:
            raise ValueError(f"model.suffix_prob: must be a number in [0, 1], got {suffix_prob!r}")
        if not isinstance(diagnostics, bool):
            raise ValueError(f"diagnostics: must be true or false, got {diagnostics!r}")
        self.model = model
        self.endpoint_weight = float(endpoint_weight)
        self.task_weight = float(task_weight)
        self.suffix_prob = float(suffix_prob)
        self.diagnostics = diagnostics

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.observation, k.next_observation, k.goal_observation, k.action]
        return keys + ([k.task] if self.model.num_tasks else [])

    @in_keys.setter
    def in_keys(self, values):  # LossModule's base class assigns it; the keys come from tensor_keys
        pass

    @property
    def out_keys(self):
        keys = ["loss_denoise"] + (["loss_task"] if self.model.num_tasks else [])
        if self.diagnostics:
            keys += ["denoise_accuracy"] + (["task_accuracy"] if self.model.num_tasks else [])
        return keys

    @out_keys.setter
    def out_keys(self, values):
        pass

    def step_weights(self, horizon: int, device=None) -> torch.Tensor:
        """``w [T]``: ``endpoint_weight`` on the first and last step, 1 between.

        Examples:
            >>> from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
            >>> PlanDiffusionLoss(PlanDiffusionModel(4, 3, 0, hidden_dim=8, dim_mults=(1,))).step_weights(4).tolist()
            [10.0, 1.0, 1.0, 10.0]
        """
        w = torch.ones(horizon, device=device)
        w[0] = w[-1] = self.endpoint_weight
        return w

    def _inputs(self, tensordict: TensorDictBase):
        values = {}
        for name in ("observation", "next_observation", "goal_observation", "action") + (("task",) if self.model.num_tasks else ()):
            key = getattr(self.tensor_keys, name)
            value = tensordict.get(key, None)
            if value is None:
                hint = " (set model.num_tasks: 0 for data without task ids)" if name == "task" else ""
                raise KeyError(f"PlanDiffusionLoss: the batch has no {key!r} entry; it needs {self.in_keys}{hint}")
            values[name] = value
        action = values["action"]
        if action.ndim != 2 or action.is_floating_point():
            raise ValueError(f"PlanDiffusionLoss expects integer actions [B, T], got shape {tuple(action.shape)} ({action.dtype})")
        goal = values["goal_observation"]
        values["goal_observation"] = goal[:, 0] if goal.ndim == 3 else goal
        task = values.get("task")
        if task is not None:
            values["task"] = task[:, 0] if task.ndim == 2 else task.reshape(-1)
        return values

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The loss entries and diagnostics of a ``[B, T]`` window batch."""
        inputs = self._inputs(tensordict)
        model = self.model
        action, goal = inputs["action"], inputs["goal_observation"]
        b, horizon = action.shape
        start = inputs["observation"][:, 0]
        if self.training and horizon > 1 and self.suffix_prob > 0 and float(torch.rand(())) < self.suffix_prob:
            steps = int(torch.randint(1, horizon, ()))  # the last `steps` steps, from the observation before them
            start = inputs["next_observation"][:, horizon - steps - 1]
            action, horizon = action[:, horizon - steps :], steps
        x0 = F.one_hot(action.long(), model.num_actions).float().transpose(1, 2)  # [B, A, T]
        t = torch.randint(0, model.schedule.steps, (b,), device=x0.device)
        x_t = model.schedule.add_noise(x0, t, torch.randn_like(x0))
        task_logits = model.predict_task(start, goal)
        task = model.task_onehot(inputs.get("task"))
        features = model.condition_features(start, goal, task, horizon)
        x0_hat = model.denoise(x_t, t, features)
        w = self.step_weights(horizon, x0.device)
        per_step = (x0_hat - x0).pow(2).sum(1)  # [B, T]
        out = {"loss_denoise": (per_step * w).sum(-1).mean() / w.sum()}
        if task_logits is not None:
            out["loss_task"] = self.task_weight * F.cross_entropy(task_logits, inputs["task"].long())
        if self.diagnostics:
            with torch.no_grad():
                out["denoise_accuracy"] = (x0_hat.argmax(1) == action).float().mean()
                if task_logits is not None:
                    out["task_accuracy"] = (task_logits.argmax(-1) == inputs["task"]).float().mean()
        return TensorDict(out, batch_size=[])
