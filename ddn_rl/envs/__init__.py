"""TorchRL environments over DDN's latent space (the world model is the forward dynamics T), and the
sources their resets draw queries from (:mod:`ddn_rl.envs.sources`)."""

from ddn_rl.envs.latent import (
    ACTION_MODES,
    RELAXATIONS,
    REWARDS,
    LatentEnvInputError,
    LatentPlanningEnv,
    recurrent_state_primer,
    squared_distance,
)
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
    "TensorQueries",
    "as_query_source",
    "recurrent_state_primer",
    "squared_distance",
]
