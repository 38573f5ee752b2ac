"""The Random baseline: every action uniform over the vocabulary, every walkthrough order uniform.

Both draw from a ``torch.Generator`` seeded with ``model.seed``, so a run is reproducible: the same seed
and the same sequence of calls give the same plans. ``plans`` holds ``model.num_plans`` uniform plans
per window (the first is ``plan``; the others come from a second generator, so ``plan`` is the same
whatever K), each weighted 1/K (``plans_weight``): the uniform plan distribution of the probabilistic
metrics.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> system = RandomSystem(obs_dim=4, num_actions=5, horizon=3, config={"seed": 1})
    >>> td = TensorDict({"observation": torch.zeros(2, 4), "goal_observation": torch.zeros(2, 4)}, [2])
    >>> plan = system.plan(td)["plan"]
    >>> plan.shape, plan.dtype, bool(((plan >= 0) & (plan < 5)).all())
    (torch.Size([2, 3]), torch.int64, True)
    >>> perm = system.order(torch.zeros(2, 4, 4))
    >>> perm[:, 0].tolist(), perm[:, -1].tolist()
    ([0, 0], [3, 3])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ddn_rl.baselines.common import check_clips, planning_horizon, require_positive, resolve_config
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["RandomSystem"]


@dataclass
class RandomConfig:
    """The ``model`` section of ``model=random`` (a structured config: keys and types checked, ``model.<key>``)."""

    seed: int = 0
    num_plans: int = 20  # K uniform plans per window (the first is the plan), 1/K each


@register_system("random")
class RandomSystem(PlanningSystem):
    """Uniform plans over the ``A`` actions and uniform orders of the middle clips (seeded)."""

    trainable = False
    supports_walkthrough = True
    #: offset of the second generator's seed (the K - 1 extra plans)
    EXTRA_SEED = 1_000_003

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        self.cfg = resolve_config(self.system_name, self.config, RandomConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(self.cfg, "num_plans")
        if int(self.cfg["num_plans"]) != self.cfg["num_plans"]:
            raise ValueError(f"model.num_plans: must be an integer, got {self.cfg['num_plans']!r}")
        self.generator = torch.Generator().manual_seed(self.cfg["seed"])
        self.extra_generator = torch.Generator().manual_seed(self.cfg["seed"] + self.EXTRA_SEED)

    def reset(self) -> None:
        """Restart the random streams from ``model.seed``."""
        self.generator.manual_seed(self.cfg["seed"])
        self.extra_generator.manual_seed(self.cfg["seed"] + self.EXTRA_SEED)

    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        b, k = td.shape[0], int(self.cfg["num_plans"])
        plan = torch.randint(0, self.num_actions, (b, horizon), generator=self.generator)
        extra = torch.randint(0, self.num_actions, (b, k - 1, horizon), generator=self.extra_generator)
        plans = torch.cat([plan[:, None], extra], dim=1)
        device = td.device
        move = (lambda x: x.to(device)) if device is not None else (lambda x: x)  # noqa: E731
        td.set("plan", move(plan))
        td.set("plans", move(plans))
        td.set("plans_score", move(torch.zeros(b, k)))
        td.set("plans_weight", move(torch.full((b, k), 1.0 / k)))
        return td

    def order(self, clips: torch.Tensor) -> torch.Tensor:
        check_clips(self, clips)
        b, n = clips.shape[:2]
        keys = torch.rand(b, max(n - 2, 0), generator=self.generator)
        middle = keys.argsort(dim=1) + 1
        perm = torch.cat([torch.zeros(b, 1, dtype=torch.long), middle, torch.full((b, 1), n - 1, dtype=torch.long)], 1)
        return perm.to(clips.device)
