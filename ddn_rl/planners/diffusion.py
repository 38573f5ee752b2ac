"""The diffusion planner as a TensorDict policy: ``K`` plans sampled by DDIM, the most frequent one kept.

:class:`DiffusionPlanner` reads ``observation`` and ``goal_observation`` ``[*B, D]`` and writes

- ``plans [*B, K, T]``: the ``K`` sampled plans (arg-max of each step's action channels after the last
  DDIM jump), ordered by how often each occurs among the ``K`` (most frequent first, ties by draw order);
- ``plans_score [*B, K]``: all 0. The ``K`` plans are *samples*, so their empirical distribution (each
  weighs ``1/K``, a plan drawn twice twice as much) is the model's plan distribution: equal scores give
  the uncertainty metrics exactly that (docs/metrics.md);
- ``plan [*B, T]``: ``plans[:, 0]`` (``selection="mode"``: the most frequent plan) or the first draw
  (``selection="first"``: one sample, PDPP's evaluation);
- ``plan_task [*B]``: the task the classifier predicted (the condition of every sample), when the
  model has tasks;
- ``action [*B]`` (``action_key``): the plan's first action, so the planner is an MPC policy.

The horizon is the constructor's, or ``horizon`` in the tensordict (one value for the batch; docs/architecture.md),
or, when the tensordict carries ``step_count`` and ``horizon`` is not given, the steps left to the
constructor's horizon. Draws come from the planner's own ``torch.Generator`` (``seed``; :meth:`reset`
restarts it), so a planner gives the same plans for the same calls.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
    >>> model = PlanDiffusionModel(obs_dim=6, num_actions=4, num_tasks=2, hidden_dim=8, dim_mults=(1,), task_hidden=8)
    >>> planner = DiffusionPlanner(model, horizon=3, num_samples=5, sampling_steps=4, seed=0)
    >>> td = planner(TensorDict({"observation": torch.randn(2, 6), "goal_observation": torch.randn(2, 6)}, [2]))
    >>> td["plan"].shape, td["plans"].shape, td["plans_score"].shape, td["action"].shape
    (torch.Size([2, 3]), torch.Size([2, 5, 3]), torch.Size([2, 5]), torch.Size([2]))
    >>> bool((td["plans"][:, 0] == td["plan"]).all())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
from ddn_rl.planners.search import PlanningInputError, positive_int

__all__ = ["DiffusionPlanner", "SELECTIONS", "order_by_frequency"]

#: how :class:`DiffusionPlanner` picks ``plan`` from its samples
SELECTIONS = ("mode", "first")


def order_by_frequency(plans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``plans [N, K, T]`` reordered by how often each plan occurs in its row (most first, ties by
    position), and those counts ``[N, K]``.

    Examples:
        >>> p = torch.tensor([[[1, 2], [0, 0], [0, 0], [1, 2], [0, 0]]])
        >>> ordered, counts = order_by_frequency(p)
        >>> ordered[0].tolist(), counts[0].tolist()
        ([[0, 0], [0, 0], [0, 0], [1, 2], [1, 2]], [3, 3, 3, 2, 2])
    """
    same = (plans[:, :, None, :] == plans[:, None, :, :]).all(-1)  # [N, K, K]
    counts = same.sum(-1)  # [N, K]
    k = plans.shape[1]
    position = torch.arange(k, device=plans.device)
    first = torch.where(same, position, k).min(-1).values  # [N, K]: where each plan first occurs
    order = (((k - counts) * k + first) * k + position).argsort(dim=1)  # most frequent, then first drawn
    return plans.gather(1, order[..., None].expand_as(plans)), counts.gather(1, order)


class DiffusionPlanner(TensorDictModuleBase):
    """Sample ``num_samples`` plans with ``sampling_steps`` DDIM jumps and keep one (module docstring).

    Args:
        model: a :class:`~ddn_rl.modules.plan_diffusion.PlanDiffusionModel`.
        horizon: the plan length when the tensordict gives none.
        num_samples: ``K``, plans sampled per query.
        sampling_steps: DDIM jumps (PDPP: 10 of its 200 steps).
        eta: DDIM's noise (0: deterministic given the starting noise).
        selection: one of :data:`SELECTIONS`.
        seed: seed of the planner's generator.
        action_key: where the first action is written.
    """

    def __init__(
        self,
        model: PlanDiffusionModel,
        horizon: int,
        num_samples: int = 10,
        sampling_steps: int = 10,
        eta: float = 0.0,
        selection: str = "mode",
        seed: int = 0,
        action_key="action",
    ):
        super().__init__()
        if selection not in SELECTIONS:
            raise PlanningInputError(f"selection: {selection!r} is not one of {list(SELECTIONS)}")
        if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not 0.0 <= eta <= 1.0:
            raise PlanningInputError(f"eta: must be a number in [0, 1], got {eta!r}")
        self.model = model
        self.horizon = positive_int("horizon", horizon)
        self.num_samples = positive_int("num_samples", num_samples)
        self.sampling_steps = positive_int("sampling_steps", sampling_steps)
        model.schedule.jump_times(self.sampling_steps)  # checks sampling_steps <= the diffusion steps
        self.eta = float(eta)
        self.selection = selection
        self.seed = int(seed)
        self._generators: dict[str, torch.Generator] = {}
        self.in_keys = ["observation", "goal_observation"]
        self.out_keys = ["plan", "plans", "plans_score", action_key] + (["plan_task"] if model.num_tasks else [])
        self.action_key = action_key

    def reset(self) -> None:
        """Restart the planner's random stream from ``seed``."""
        self._generators.clear()

    def _generator(self, device: torch.device) -> torch.Generator:
        key = str(device)
        if key not in self._generators:
            self._generators[key] = torch.Generator(device=device).manual_seed(self.seed)
        return self._generators[key]

    def planning_horizon(self, td: TensorDictBase) -> int:
        """The horizon of this call: ``td["horizon"]``, else the steps left after ``step_count``, else the planner's."""
        if "horizon" in td.keys():
            values = torch.as_tensor(td.get("horizon")).reshape(-1).unique()
            if values.numel() != 1:
                raise PlanningInputError(f"td['horizon'] must hold one horizon for the whole batch, got {values.tolist()}")
            return positive_int("td['horizon']", int(values.item()))
        steps = td.get("step_count", None)
        if steps is not None and steps.numel():
            left = (self.horizon - steps.reshape(-1)).unique()
            if left.numel() != 1:
                raise PlanningInputError("planning the steps left needs the same step_count for every query of a batch")
            return max(int(left.item()), 1)
        return self.horizon

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        model = self.model
        for key in self.in_keys:
            if key not in tensordict.keys():
                raise PlanningInputError(f"the diffusion planner needs {self.in_keys}; {key!r} is missing")
        shape = tensordict.batch_size
        if shape.numel() == 0:
            raise PlanningInputError(f"nothing to plan: the tensordict has batch size {tuple(shape)}")
        horizon = self.planning_horizon(tensordict)
        device = model.obs_mean.device
        start = tensordict.get("observation").reshape(-1, model.obs_dim).to(device).float()
        goal = tensordict.get("goal_observation").reshape(-1, model.obs_dim).to(device).float()
        task = None
        if model.num_tasks:
            predicted = model.predict_task(start, goal).argmax(-1)
            task = model.task_onehot(predicted)
        x0 = model.sample(start, goal, horizon, self.num_samples, self.sampling_steps, self.eta,
                          self._generator(device), task=task)
        sampled = x0.argmax(2)  # [N, K, T]
        plans, _ = order_by_frequency(sampled) if self.selection == "mode" else (sampled, None)
        plan = plans[:, 0]
        out = {"plan": plan, "plans": plans, "plans_score": torch.zeros(plans.shape[:2], device=device), self.action_key: plan[:, 0]}
        if task is not None:
            out["plan_task"] = predicted
        for key, value in out.items():
            tensordict.set(key, value.reshape(*shape, *value.shape[1:]))
        return tensordict
