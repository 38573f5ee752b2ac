"""T and P as TensorDict modules, so each can stand alone in a TorchRL pipeline.

:class:`LatentWorldModel` is T (with its action embedding g): ``state, action -> ("next", "state")``.
The action may be an integer id ``[...]``, or a one-hot / probability vector ``[..., A]`` (its
expected embedding is used, which is what a softmax-relaxed planner needs). It was called
``WorldModel`` until it clashed with :class:`torchrl.modules.WorldModel` (a different thing: a
``SafeSequential`` of a transition and a reward module); the old name still works, with a
``DeprecationWarning``.

:class:`ActionPrior` is P (with g) as a recurrent policy: ``state, prev_action, goal_state,
recurrent_state, is_init -> action_logits, ("next", "recurrent_state")`` and, if ``action_key`` is
set, the greedy (or sampled) action. ``recurrent_state`` is ``[..., num_layers, hidden]`` and is reset
to zeros where ``is_init`` is True; :meth:`ActionPrior.make_tensordict_primer` registers it with an env.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(obs_dim=16, num_actions=4, config=DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> td = TensorDict({"state": torch.randn(3, 8), "action": torch.tensor([0, 1, 3])}, [3])
    >>> ddn.world_model_module()(td)["next", "state"].shape
    torch.Size([3, 8])
    >>> td.update({"goal_state": torch.randn(3, 8), "prev_action": torch.full((3,), 4)})
    TensorDict(...)
    >>> out = ddn.action_prior_module(action_key="action")(td)
    >>> out["action_logits"].shape, out["next", "recurrent_state"].shape, out["action"].dtype
    (torch.Size([3, 4]), torch.Size([3, 2, 8]), torch.int64)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ddn_rl.modules.dynamics import ConjugateDynamics, ForwardDynamics
from ddn_rl.modules.encoders import ActionEmbedding


def embed_actions(embedding: ActionEmbedding, action: torch.Tensor) -> torch.Tensor:
    """Embed integer ids ``[...]`` or one-hot/probability vectors ``[..., A]`` (expected embedding)."""
    if action.is_floating_point() or action.dtype == torch.bool:
        probs = action.to(embedding.table.weight.dtype)
        if probs.shape[-1] != embedding.num_actions:
            raise ValueError(f"one-hot action width {probs.shape[-1]} != number of actions {embedding.num_actions}")
        return probs @ embedding.all_actions()
    return embedding(action)


class ActionEmbeddingView(torch.nn.Module):
    """g over ids or one-hot / probability vectors (:func:`embed_actions`), for ``action_embedding_module``."""

    def __init__(self, action_embedding: ActionEmbedding):
        super().__init__()
        self.action_embedding = action_embedding

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return embed_actions(self.action_embedding, action)


class LatentWorldModel(TensorDictModuleBase):
    """T with g: writes the predicted next state (and its log-variance when T learns one)."""

    def __init__(
        self,
        action_embedding: ActionEmbedding,
        forward_dynamics: ForwardDynamics,
        state_key="state",
        action_key="action",
        next_state_key=("next", "state"),
        log_var_key=("next", "state_log_var"),
    ):
        super().__init__()
        self.action_embedding = action_embedding
        self.forward_dynamics = forward_dynamics
        self.in_keys = [state_key, action_key]
        self.out_keys = [next_state_key] + ([log_var_key] if forward_dynamics.learned_variance else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.in_keys[0])
        emb = embed_actions(self.action_embedding, tensordict.get(self.in_keys[1]))
        pred = self.forward_dynamics(state, emb)
        tensordict.set(self.out_keys[0], pred.mean)
        if pred.log_var is not None:
            tensordict.set(self.out_keys[1], pred.log_var)
        return tensordict


class ActionPrior(TensorDictModuleBase):
    """P with g, as a recurrent TensorDict policy (see the module docstring for keys)."""

    def __init__(
        self,
        action_embedding: ActionEmbedding,
        conjugate_dynamics: ConjugateDynamics,
        state_key="state",
        prev_action_key="prev_action",
        goal_key="goal_state",
        recurrent_state_key="recurrent_state",
        is_init_key="is_init",
        logits_key="action_logits",
        action_key=None,
        sample: bool = False,
    ):
        super().__init__()
        self.action_embedding = action_embedding
        self.conjugate_dynamics = conjugate_dynamics
        self.recurrent_state_key = recurrent_state_key
        self.is_init_key = is_init_key
        self.sample = sample
        self.in_keys = [state_key, prev_action_key, goal_key, recurrent_state_key, is_init_key]
        self.out_keys = [logits_key, ("next", recurrent_state_key)] + ([action_key] if action_key else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state_key, prev_key, goal_key, rs_key, init_key = self.in_keys
        state = tensordict.get(state_key)
        hidden = tensordict.get(rs_key, None)
        if hidden is not None:
            is_init = tensordict.get(init_key, None)
            if is_init is not None:
                reset = is_init.reshape(*is_init.shape[: state.ndim - 1], 1, 1)
                hidden = hidden.masked_fill(reset, 0.0)
        prev = embed_actions(self.action_embedding, tensordict.get(prev_key))
        logits, next_hidden = self.conjugate_dynamics.step(state, prev, tensordict.get(goal_key, None), hidden)
        tensordict.set(self.out_keys[0], logits)
        tensordict.set(self.out_keys[1], next_hidden)
        if len(self.out_keys) > 2:
            if self.sample:
                action = torch.distributions.Categorical(logits=logits).sample()
            else:
                action = logits.argmax(-1)
            tensordict.set(self.out_keys[2], action)
        return tensordict

    def make_tensordict_primer(self):
        """A ``TensorDictPrimer`` that adds ``recurrent_state`` ``[num_layers, hidden]`` to an env's specs.

        The zeros are made for the batch shape of each reset, so batched resets of a non-batch-locked,
        batch-size-() env (such as :class:`~ddn_rl.envs.LatentPlanningEnv`) work too; a constant
        default would be built at the spec's shape and fail there.
        """
        import torch
        from tensordict import TensorDict
        from torchrl.data import Composite, Unbounded
        from torchrl.envs import TensorDictPrimer

        key = self.recurrent_state_key
        shape = (self.conjugate_dynamics.num_layers, self.conjugate_dynamics.hidden_size)

        def zeros(reset: torch.Tensor) -> TensorDict:
            return TensorDict({key: torch.zeros(*reset.shape, *shape, device=reset.device)}, reset.shape)

        return TensorDictPrimer(
            Composite({key: Unbounded(shape=shape)}), default_value=zeros, single_default_value=True, expand_specs=True
        )


def deprecated_world_model(stacklevel: int = 2) -> type:
    """:class:`LatentWorldModel`, warning that ``WorldModel`` is its deprecated name."""
    import warnings

    warnings.warn(
        "ddn_rl.modules.WorldModel is deprecated (it clashed with torchrl.modules.WorldModel); "
        "use ddn_rl.modules.LatentWorldModel", DeprecationWarning, stacklevel=stacklevel + 1,
    )
    return LatentWorldModel


def __getattr__(name: str):
    if name == "WorldModel":  # the old name, which clashed with torchrl.modules.WorldModel
        return deprecated_world_model()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
