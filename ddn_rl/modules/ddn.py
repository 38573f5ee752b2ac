"""The Dual Dynamics Network: f, g, h, T and P together, built from one config.

:class:`DDNConfig` holds every architectural option (paper defaults: 128-d latents, 128 units, a
2-layer GRU prior). The ablations of the paper are configurations of the same model:
``use_conjugate_dynamics=False`` is "w/o P" (T alone) and ``use_forward_dynamics=False`` is "w/o T"
(P alone, a goal-conditioned RNN policy).

Examples:
    >>> import torch
    >>> cfg = DDNConfig(latent_dim=8, hidden_dim=16, prior_hidden=16)
    >>> ddn = DualDynamicsNetwork(obs_dim=32, num_actions=5, config=cfg)
    >>> x = ddn.encode(torch.randn(2, 32))
    >>> nxt = ddn.transition(x, torch.tensor([1, 3]))
    >>> logits, hidden = ddn.propose(x, torch.tensor([ddn.start_token] * 2), x)
    >>> nxt.shape, logits.shape
    (torch.Size([2, 8]), torch.Size([2, 5]))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ddn_rl.modules.dynamics import ConjugateDynamics, ForwardDynamics
from ddn_rl.modules.encoders import ActionDecoder, ActionEmbedding, StateEncoder, activation_class


@dataclass
class DDNConfig:
    """Architecture of a DDN. Field names are the hydra ``model.*`` keys (a structured config: a DDN
    system's ``model`` section is checked against :class:`~ddn_rl.systems.ddn.DDNSystemConfig`, this
    dataclass with ``loss`` and ``planner``)."""

    name: str = "ddn"
    latent_dim: int = 128
    hidden_dim: int = 128  # units of the hidden layers of f and T
    encoder_layers: int = 2  # linear layers of f
    forward_layers: int = 2  # linear layers of T
    activation: str = "relu"
    learned_variance: bool = False
    residual: bool = False
    prior_hidden: int = 128
    prior_layers: int = 2
    decoder_layers: int = 1  # linear layers of h
    use_forward_dynamics: bool = True
    use_conjugate_dynamics: bool = True
    #: P's output layer: "linear" (hidden -> logits) or "decoder" (hidden -> a latent action ā, decoded
    #: by h, the paper's form: P predicts ā_t and h maps it to an action)
    prior_head: str = "linear"

    def __post_init__(self):
        for key in ("latent_dim", "hidden_dim", "encoder_layers", "forward_layers", "prior_hidden", "prior_layers", "decoder_layers"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"model.{key}: must be a positive integer, got {value!r}")
        activation_class(self.activation)  # raises on unknown names
        if self.prior_head not in ("linear", "decoder"):
            raise ValueError(f"model.prior_head: {self.prior_head!r} is not one of ['linear', 'decoder']")
        if not (self.use_forward_dynamics or self.use_conjugate_dynamics):
            raise ValueError("model: at least one of use_forward_dynamics / use_conjugate_dynamics must be true")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: remaining-step counts whose goal variance the network stores (longer horizons reuse the last one)
MAX_CALIBRATED_STEPS = 16


class DualDynamicsNetwork(nn.Module):
    """f, g, h, T and P of one DDN, with tensor-level helpers used by the loss and the planners.

    ``forward_dynamics`` is None for "w/o T" and ``conjugate_dynamics`` is None for "w/o P".
    """

    def __init__(self, obs_dim: int, num_actions: int, config: DDNConfig | None = None):
        super().__init__()
        cfg = config or DDNConfig()
        self.config = cfg
        self.obs_dim = int(obs_dim)
        self.num_actions = int(num_actions)
        hid = [cfg.hidden_dim] * (cfg.encoder_layers - 1)
        self.state_encoder = StateEncoder(obs_dim, cfg.latent_dim, hid, cfg.activation)
        self.action_embedding = ActionEmbedding(num_actions, cfg.latent_dim)
        self.action_decoder = ActionDecoder(cfg.latent_dim, num_actions, [cfg.hidden_dim] * (cfg.decoder_layers - 1), cfg.activation)
        self.forward_dynamics = (
            ForwardDynamics(
                cfg.latent_dim,
                cfg.latent_dim,
                [cfg.hidden_dim] * (cfg.forward_layers - 1),
                cfg.activation,
                learned_variance=cfg.learned_variance,
                residual=cfg.residual,
            )
            if cfg.use_forward_dynamics
            else None
        )
        self.conjugate_dynamics = (
            ConjugateDynamics(cfg.latent_dim, cfg.latent_dim, num_actions, cfg.prior_hidden, cfg.prior_layers)
            if cfg.use_conjugate_dynamics
            else None
        )
        if self.conjugate_dynamics is not None and cfg.prior_head == "decoder":  # P's ā_t, decoded by h (shared)
            self.conjugate_dynamics.head = nn.Sequential(nn.Linear(cfg.prior_hidden, cfg.latent_dim), self.action_decoder)
        # T's per-dimension squared error to the goal with r steps still to go (index r), measured by
        # ddn_rl.planners.calibration on validation windows; 0 = not calibrated. Saved with the weights.
        self.register_buffer("goal_variance", torch.zeros(MAX_CALIBRATED_STEPS))

    def goal_variance_for(self, remaining: int) -> float | None:
        """T's calibrated per-dimension goal variance with ``remaining`` steps to go (None: not calibrated)."""
        values = self.goal_variance
        index = min(int(remaining), values.numel() - 1)
        value = float(values[index])
        if not value > 0:  # this count was not measured: the nearest measured one below it
            measured = [i for i in range(index) if float(values[i]) > 0]
            if not measured:
                return None
            value = float(values[measured[-1]])
        return value

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        key = prefix + "goal_variance"
        if key not in state_dict:  # checkpoints written before the calibration existed: uncalibrated
            state_dict = {**state_dict, key: torch.zeros_like(self.goal_variance)}
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    @property
    def start_token(self) -> int:
        return self.num_actions

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    def encode(self, observation: torch.Tensor) -> torch.Tensor:
        """f(o) -> x."""
        return self.state_encoder(observation)

    def embed(self, action: torch.Tensor) -> torch.Tensor:
        """g(a) -> ā (the start token has its own embedding)."""
        return self.action_embedding(action)

    def transition(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean of T(x' | x, g(a)) for integer actions (or pre-embedded actions of width latent_dim)."""
        if self.forward_dynamics is None:
            raise RuntimeError("this model has no forward dynamics (model.use_forward_dynamics=false)")
        emb = self.embed(action) if not action.is_floating_point() else action
        return self.forward_dynamics(state, emb).mean

    def propose(
        self, state: torch.Tensor, prev_action: torch.Tensor, goal_state: torch.Tensor, hidden: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """P's logits over the next action and its next hidden state."""
        if self.conjugate_dynamics is None:
            raise RuntimeError("this model has no action prior (model.use_conjugate_dynamics=false)")
        emb = self.embed(prev_action) if not prev_action.is_floating_point() else prev_action
        return self.conjugate_dynamics.step(state, emb, goal_state, hidden)

    def initial_hidden(self, batch_shape, device=None) -> torch.Tensor | None:
        if self.conjugate_dynamics is None:
            return None
        return self.conjugate_dynamics.initial_hidden(torch.Size(batch_shape), device=device)

    # TensorDict views, for TorchRL pipelines --------------------------------------------------
    def state_encoder_module(self, in_key="observation", out_key="state"):
        """f as a TensorDictModule ``in_key -> out_key``."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(self.state_encoder, in_keys=[in_key], out_keys=[out_key])

    def action_embedding_module(self, in_key="action", out_key="action_embedding"):
        """g as a TensorDictModule ``in_key -> out_key``: an id ``[...]`` (the start token included) or a
        one-hot / probability vector ``[..., A]`` (its expected embedding) -> ``ā`` ``[..., L]``."""
        from tensordict.nn import TensorDictModule

        from ddn_rl.modules.tensordict_modules import ActionEmbeddingView

        return TensorDictModule(ActionEmbeddingView(self.action_embedding), in_keys=[in_key], out_keys=[out_key])

    def action_decoder_module(self, in_key="action_embedding", out_key="action_logits"):
        """h as a TensorDictModule ``in_key -> out_key``: a latent action ``[..., L]`` -> logits ``[..., A]``."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(self.action_decoder, in_keys=[in_key], out_keys=[out_key])

    def world_model_module(self, **keys):
        """T (with g) as a TensorDictModule: ``state, action -> ("next", "state")``."""
        from ddn_rl.modules.tensordict_modules import LatentWorldModel

        if self.forward_dynamics is None:
            raise RuntimeError("this model has no forward dynamics (model.use_forward_dynamics=false)")
        return LatentWorldModel(self.action_embedding, self.forward_dynamics, **keys)

    def action_prior_module(self, **keys):
        """P (with g) as a recurrent TensorDictModule, see :class:`~ddn_rl.modules.ActionPrior`."""
        from ddn_rl.modules.tensordict_modules import ActionPrior

        if self.conjugate_dynamics is None:
            raise RuntimeError("this model has no action prior (model.use_conjugate_dynamics=false)")
        return ActionPrior(self.action_embedding, self.conjugate_dynamics, **keys)
