"""The Random baseline: every action uniform over the vocabulary, every walkthrough order uniform.

Both draw from a ``torch.Generator`` seeded with ``model.seed``, so a run is reproducible: the same seed
and the same sequence of calls give the same plans.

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

from ddn_rl.baselines.common import check_clips, planning_horizon, resolve_config
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["RandomSystem"]


@dataclass
class RandomConfig:
    """The ``model`` section of ``model=random`` (a structured config: keys and types checked, ``model.<key>``)."""

    seed: int = 0


@register_system("random")
class RandomSystem(PlanningSystem):
    """Uniform plans over the ``A`` actions and uniform orders of the middle clips (seeded)."""

    trainable = False
    supports_walkthrough = True

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        self.cfg = resolve_config(self.system_name, self.config, RandomConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        self.generator = torch.Generator().manual_seed(self.cfg["seed"])

    def reset(self) -> None:
        """Restart the random stream from ``model.seed``."""
        self.generator.manual_seed(self.cfg["seed"])

    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        plan = torch.randint(0, self.num_actions, (td.shape[0], horizon), generator=self.generator)
        td.set("plan", plan.to(td.device) if td.device is not None else plan)
        return td

    def order(self, clips: torch.Tensor) -> torch.Tensor:
        check_clips(self, clips)
        b, n = clips.shape[:2]
        keys = torch.rand(b, max(n - 2, 0), generator=self.generator)
        middle = keys.argsort(dim=1) + 1
        perm = torch.cat([torch.zeros(b, 1, dtype=torch.long), middle, torch.full((b, 1), n - 1, dtype=torch.long)], 1)
        return perm.to(clips.device)
