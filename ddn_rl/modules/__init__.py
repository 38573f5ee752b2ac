"""Networks of DDN: f (StateEncoder), g (ActionEmbedding), h (ActionDecoder), T (ForwardDynamics),
P (ConjugateDynamics), their TensorDict views (LatentWorldModel, ActionPrior) and the container
DualDynamicsNetwork.

``WorldModel`` is the deprecated old name of :class:`LatentWorldModel` (it clashed with
:class:`torchrl.modules.WorldModel`): it still resolves, with a ``DeprecationWarning``.

Examples:
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(obs_dim=16, num_actions=5, config=DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> ddn.latent_dim, ddn.num_actions
    (8, 5)
"""

from ddn_rl.modules.ddn import DDNConfig, DualDynamicsNetwork
from ddn_rl.modules.dynamics import ConjugateDynamics, ForwardDynamics, GaussianPrediction
from ddn_rl.modules.encoders import ActionDecoder, ActionEmbedding, StateEncoder, mlp
from ddn_rl.modules.tensordict_modules import ActionPrior, LatentWorldModel, embed_actions

__all__ = [
    "ActionDecoder",
    "ActionEmbedding",
    "ActionPrior",
    "ConjugateDynamics",
    "DDNConfig",
    "DualDynamicsNetwork",
    "ForwardDynamics",
    "GaussianPrediction",
    "LatentWorldModel",
    "StateEncoder",
    "embed_actions",
    "mlp",
]


def __getattr__(name: str):
    if name == "WorldModel":  # the old name, which clashed with torchrl.modules.WorldModel
        from ddn_rl.modules.tensordict_modules import deprecated_world_model

        return deprecated_world_model()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
