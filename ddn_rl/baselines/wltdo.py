"""WLTDO: a recurrent model from the two observations to the action sequence (Ehsani et al., CVPR 2018).

The planning model of "Who Let The Dogs Out?" embeds the start and the goal frame with one shared
(Siamese) encoder, concatenates the two embeddings and unrolls an LSTM for ``T`` steps; each step's
output goes through a softmax over the actions. As in the DDN paper's use of it, the two "frames" here
are the start and goal observation features. The pair embedding is the LSTM's input at every step (the
LSTM's own state tells the steps apart); with ``model.autoregressive=true`` the embedding of the
previously predicted (teacher-forced in training) action is appended to the input as well.

Trained with the cross-entropy of each step's softmax against the expert action; planned by taking
each step's most likely action (greedy decoding in the autoregressive variant).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = WLTDOSystem(obs_dim=6, num_actions=4, horizon=3, config={"latent_dim": 8, "hidden_dim": 8, "rnn_hidden": 8})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), "goal_observation": torch.randn(2, 3, 6),
    ...                     "action": torch.tensor([[0, 1, 2], [3, 3, 1]])}, [2, 3])
    >>> sorted(m.loss(batch).keys())
    ['accuracy', 'loss_action']
    >>> q = TensorDict({"observation": torch.randn(5, 6), "goal_observation": torch.randn(5, 6)}, [5])
    >>> m.plan(q)["plan"].shape
    torch.Size([5, 3])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from ddn_rl.baselines.common import planning_horizon, require_positive, resolve_config
from ddn_rl.modules import StateEncoder
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["WLTDOSystem"]


@dataclass
class WLTDOConfig:
    """The ``model`` section of ``model=wltdo`` (a structured config: keys and types checked, ``model.<key>``)."""

    latent_dim: int = 128  # width of each observation embedding
    hidden_dim: int = 128  # hidden units of the encoder
    encoder_layers: int = 2  # linear layers of the encoder
    rnn_hidden: int = 128
    rnn_layers: int = 1
    activation: str = "relu"
    dropout: float = 0.0  # on the pair embedding
    autoregressive: bool = False  # also feed the previous action (teacher forcing in training)


@register_system("wltdo")
class WLTDOSystem(PlanningSystem):
    """Siamese observation encoder + LSTM decoder with a softmax over actions at each step."""

    trainable = True

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, WLTDOConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "latent_dim", "hidden_dim", "encoder_layers", "rnn_hidden", "rnn_layers")
        if not 0.0 <= cfg["dropout"] < 1.0:
            raise ValueError(f"model.dropout: must be in [0, 1), got {cfg['dropout']}")
        self.encoder = StateEncoder(obs_dim, cfg["latent_dim"], [cfg["hidden_dim"]] * (cfg["encoder_layers"] - 1), cfg["activation"])
        self.dropout = nn.Dropout(cfg["dropout"])
        in_dim = 2 * cfg["latent_dim"]
        if cfg["autoregressive"]:
            self.action_embedding = nn.Embedding(num_actions + 1, cfg["latent_dim"])  # + start token
            in_dim += cfg["latent_dim"]
        self.lstm = nn.LSTM(in_dim, cfg["rnn_hidden"], num_layers=cfg["rnn_layers"], batch_first=True)
        self.head = nn.Linear(cfg["rnn_hidden"], num_actions)

    def pair_embedding(self, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.dropout(torch.cat([self.encoder(start), self.encoder(goal)], -1))

    def logits(self, start: torch.Tensor, goal: torch.Tensor, horizon: int, prev_actions: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, horizon, A]`` step logits; ``prev_actions [B, horizon]`` (start token first) for teacher forcing."""
        pair = self.pair_embedding(start, goal)
        inp = pair[:, None].expand(-1, horizon, -1)
        if not self.cfg["autoregressive"]:
            out, _ = self.lstm(inp)
            return self.head(out)
        if prev_actions is not None:
            out, _ = self.lstm(torch.cat([inp, self.action_embedding(prev_actions)], -1))
            return self.head(out)
        prev = torch.full((pair.shape[0],), self.num_actions, dtype=torch.long, device=pair.device)
        state, steps = None, []
        for _ in range(horizon):  # greedy decoding
            out, state = self.lstm(torch.cat([pair, self.action_embedding(prev)], -1)[:, None], state)
            step = self.head(out[:, 0])
            steps.append(step)
            prev = step.argmax(-1)
        return torch.stack(steps, 1)

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        actions = batch["action"]
        prev = batch["prev_action"] if self.cfg["autoregressive"] else None
        if prev is not None and prev.max() > self.num_actions:
            raise ValueError("prev_action holds ids beyond the start token")
        logits = self.logits(batch["observation"][:, 0], batch["goal_observation"][:, 0], actions.shape[1], prev)
        ce = nn.functional.cross_entropy(logits.reshape(-1, self.num_actions), actions.reshape(-1))
        acc = (logits.argmax(-1) == actions).float().mean()
        return TensorDict({"loss_action": ce, "accuracy": acc.detach()}, [])

    @torch.no_grad()
    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        logits = self.logits(td["observation"], td["goal_observation"], horizon)
        logp = logits.log_softmax(-1)
        plan = logp.argmax(-1)
        td.set("plan", plan)
        td.set("plan_score", logp.gather(-1, plan[..., None]).squeeze(-1).sum(-1))
        return td
