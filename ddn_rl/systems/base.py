"""What every procedure-planning system offers, and the registry that ``model=<name>`` selects from.

A *system* is DDN, one of its ablations, or a baseline. The training loop, the evaluation recipe and
the comparison recipe only talk to this interface:

- ``loss(batch)``: a TensorDict whose ``loss_*`` entries are summed and minimised (trainable systems);
  other entries are logged as diagnostics. ``batch`` is a ``[B, T]`` window batch (docs/architecture.md).
- ``fit(dataset)``: non-gradient fitting before or instead of training (e.g. the retrieval index).
- ``plan(td)``: ``td`` has batch ``[B]`` with ``observation`` and ``goal_observation`` ``[B, D]``;
  writes ``plan`` ``[B, T]`` (int64), and where available ``plan_states``, ``plan_score``, and K plans
  for the probabilistic metrics: ``plans [B, K, T]`` with ``plans_score [B, K]`` (higher is better) and
  optionally ``plans_weight [B, K]`` (the system's own distribution over them; without it the
  evaluation weighs them by the softmax of the scores).
- ``order(clips)``: walkthrough planning, ``clips [B, N, D] -> permutation [B, N]`` with the first and
  last clip fixed.

Examples:
    >>> import torch
    >>> @register_system("constant_demo")
    ... class Constant(PlanningSystem):
    ...     trainable = False
    ...     def plan(self, td):
    ...         td["plan"] = torch.zeros(td.shape[0], self.horizon, dtype=torch.long)
    ...         return td
    >>> system = build_system("constant_demo", obs_dim=4, num_actions=3, horizon=2)
    >>> from tensordict import TensorDict
    >>> system.plan(TensorDict({"observation": torch.zeros(5, 4)}, [5]))["plan"].shape
    torch.Size([5, 2])
    >>> _ = SYSTEMS.pop("constant_demo")
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping

import torch
from torch import nn

from ddn_rl.utils.finite import all_finite

SYSTEMS: dict[str, type["PlanningSystem"]] = {}


def register_system(name: str) -> Callable[[type], type]:
    """Class decorator: make a system available as ``model=<name>``."""

    def deco(cls):
        if name in SYSTEMS and SYSTEMS[name] is not cls:
            raise ValueError(f"a system named {name!r} is already registered ({SYSTEMS[name].__qualname__})")
        SYSTEMS[name] = cls
        cls.system_name = name
        return cls

    return deco


def available_systems() -> list[str]:
    """Names of every registered system (importing the built-in ones first)."""
    _import_builtin_systems()
    return sorted(SYSTEMS)


def build_system(name: str, obs_dim: int, num_actions: int, horizon: int, config: Mapping[str, Any] | None = None) -> "PlanningSystem":
    """Build the system registered as ``name`` for the given data shape and horizon."""
    if name not in SYSTEMS:
        _import_builtin_systems()
    if name not in SYSTEMS:
        raise ValueError(f"model.name: {name!r} is not one of {sorted(SYSTEMS)}")
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    return SYSTEMS[name](obs_dim=obs_dim, num_actions=num_actions, horizon=horizon, config=dict(config or {}))


def _import_builtin_systems() -> None:
    import importlib

    for module in ("ddn_rl.systems.ddn", "ddn_rl.baselines"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:  # a part not built yet must not hide the others
            if err.name not in (module, module.rsplit(".", 1)[0]):
                raise


class PlanningSystem(nn.Module):
    """Base class of every system. Subclasses set ``trainable`` and implement what they support."""

    system_name: ClassVar[str] = "?"
    trainable: ClassVar[bool] = True
    supports_walkthrough: ClassVar[bool] = False
    #: nothing random in fitting, planning or ordering: the results are the same for every seed (a comparison
    #: runs such a system once per horizon)
    seed_invariant: ClassVar[bool] = False

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config: Mapping[str, Any] | None = None):
        super().__init__()
        self.obs_dim = int(obs_dim)
        self.num_actions = int(num_actions)
        self.horizon = int(horizon)
        self.config = dict(config or {})

    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        for b in self.buffers():
            return b.device
        return torch.device("cpu")

    def loss(self, batch):
        raise NotImplementedError(f"{self.system_name} is not trained by gradient descent")

    def fit(self, dataset) -> None:
        """Non-gradient fitting on the training split (default: nothing to do)."""

    def plan(self, td):
        raise NotImplementedError

    def order(self, clips: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{self.system_name} does not do walkthrough planning")

    def check_inputs(self, td) -> None:
        """Clear errors for the usual bad planning inputs (width, NaN)."""
        for key in ("observation", "goal_observation"):
            if key not in td.keys():
                continue
            x = td.get(key)
            if x.shape[-1] != self.obs_dim:
                raise ValueError(f"{key} has width {x.shape[-1]}, but this {self.system_name} model was trained on width {self.obs_dim}")
            if not all_finite(x):
                raise ValueError(f"{key} contains NaN or inf values")
        if "observation" in td.keys() and "goal_observation" in td.keys():
            if td["observation"].shape != td["goal_observation"].shape:
                raise ValueError(
                    f"start and goal observations differ in shape: {tuple(td['observation'].shape)} vs {tuple(td['goal_observation'].shape)}"
                )
