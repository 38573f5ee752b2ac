"""TorchRL environments over DDN's latent space (the world model is the forward dynamics T), the
sources their resets draw queries from (:mod:`ddn_rl.envs.sources`), and the replay of held-out
windows for closed-loop evaluation (:mod:`ddn_rl.envs.replay`).

Examples:
    >>> from ddn_rl.envs import ACTION_MODES, REWARDS
    >>> ACTION_MODES, REWARDS
    (('categorical', 'one_hot', 'logits'), ('neg_sq_dist', 'neg_dist', 'success_bonus', 'plan_score'))
"""

from ddn_rl.envs.latent import (
    ACTION_MODES,
    RELAXATIONS,
    REWARDS,
    LatentEnvInputError,
    LatentPlanningEnv,
    recurrent_state_primer,
    squared_distance,
)
from ddn_rl.envs.replay import ReplayInputError, WindowReplayEnv
from ddn_rl.envs.sources import DatasetQueries, NormalQueries, QuerySource, TensorQueries, as_query_source

__all__ = [
    "ACTION_MODES",
    "DatasetQueries",
    "LatentEnvInputError",
    "LatentPlanningEnv",
    "NormalQueries",
    "QuerySource",
    "RELAXATIONS",
    "REWARDS",
    "ReplayInputError",
    "TensorQueries",
    "WindowReplayEnv",
    "as_query_source",
    "recurrent_state_primer",
    "squared_distance",
]
