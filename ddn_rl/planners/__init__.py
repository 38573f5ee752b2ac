"""Planners: the batched beam planner (Algorithm 1), the paper's queue form, and walkthrough ordering (Algorithm 2).

- :class:`BeamPlanner`: batched beam search over queries and beams, a TorchRL ``MPCPlannerBase``.
- :class:`QueuePlanner`: the paper's priority-queue form (β = 20T pops, η = 20, ε = 1e-5).
- :func:`build_planner`: either, from a ``model.planner`` config mapping.
- :class:`WalkthroughPlanner`: Algorithm 2, clip scores ``R`` and the exact best ordering.
- :class:`DiffusionPlanner`: the diffusion planner's sampler (``model=diffusion``), a TensorDict policy.
- :class:`ReplanningPolicy`: any planning system as a receding-horizon (MPC) policy.
- :class:`VariableHorizonPlanner`: any planning system with an unknown horizon (:mod:`ddn_rl.planners.horizon`).
- :class:`LatentSearch`: the score and the ablation modes (``ddn``, ``no_t``, ``no_p``) they share.
- :mod:`ddn_rl.planners.ordering`: the ordering solvers (exact and greedy).

Examples:
    >>> from ddn_rl.planners import MODES, PLANNERS
    >>> sorted(PLANNERS), MODES
    (['beam', 'queue'], ('ddn', 'no_t', 'no_p'))
"""

from ddn_rl.planners.beam import BeamPlanner
from ddn_rl.planners.diffusion import DiffusionPlanner
from ddn_rl.planners.factory import PLANNERS, build_planner, planner_options
from ddn_rl.planners.horizon import LENGTH_RULES, VariableHorizonPlanner, choose_length, plan_every_length
from ddn_rl.planners.queue import QueuePlanner
from ddn_rl.planners.replanning import ReplanningPolicy
from ddn_rl.planners.search import MODES, LatentSearch, PlanningInputError
from ddn_rl.planners.walkthrough import WalkthroughPlanner

__all__ = [
    "BeamPlanner",
    "DiffusionPlanner",
    "LENGTH_RULES",
    "LatentSearch",
    "MODES",
    "PLANNERS",
    "PlanningInputError",
    "QueuePlanner",
    "ReplanningPolicy",
    "VariableHorizonPlanner",
    "WalkthroughPlanner",
    "build_planner",
    "choose_length",
    "plan_every_length",
    "planner_options",
]
