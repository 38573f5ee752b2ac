"""UPN: a gradient-descent planner in a learned latent space, trained by imitation through the planner.

Universal Planning Networks (Srinivas et al., ICML 2018) embed observations with an encoder
``x = f(o)``, roll a latent dynamics model ``x_{t+1} = x_t + g(x_t, a_t)`` forward over a sequence of
actions, and *plan* by gradient descent on the distance between the last predicted state and the
encoded goal, ``‖x_T − f(o_g)‖²``, with respect to the actions. The outer loss is imitation: the actions
the inner planner ends with must match the expert's, and it is backpropagated through the unrolled inner
updates (``create_graph=True``), so encoder and dynamics are shaped so that planning in them works.

Actions here are discrete, so (as the DDN paper does for UPN) the planner optimises action *logits*
``[B, T, A]``; the dynamics sees the softmax-relaxed action ``softmax(logits / τ) @ E`` (``E`` a
learned action embedding table). The inner loop starts from zero logits (uniform actions) and takes
``model.inner_steps`` steps of size ``model.inner_lr`` (learned, in log space, when
``model.learn_inner_lr``). Outer loss: cross-entropy of the final logits against the expert actions.
At test time the same inner loop runs (with gradients on, no graph kept) and each step's arg-max is the
plan.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = UPNSystem(obs_dim=6, num_actions=4, horizon=3, config={"latent_dim": 8, "hidden_dim": 8, "inner_steps": 2})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), "goal_observation": torch.randn(2, 3, 6),
    ...                     "action": torch.tensor([[0, 1, 2], [3, 3, 1]])}, [2, 3])
    >>> out = m.loss(batch)
    >>> out["loss_imitation"].backward()
    >>> m.encoder.net[0].weight.grad is not None  # the imitation loss reaches the encoder through the planner
    True
    >>> q = TensorDict({"observation": torch.randn(5, 6), "goal_observation": torch.randn(5, 6)}, [5])
    >>> with torch.no_grad():
    ...     m.plan(q)["plan"].shape
    torch.Size([5, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from ddn_rl.baselines.common import planning_horizon, require_positive, resolve_config
from ddn_rl.modules import StateEncoder, mlp
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["UPNSystem"]


@dataclass
class UPNConfig:
    """The ``model`` section of ``model=upn`` (a structured config: keys and types checked, ``model.<key>``)."""

    latent_dim: int = 128
    hidden_dim: int = 128
    encoder_layers: int = 2
    dynamics_layers: int = 2
    activation: str = "relu"
    inner_steps: int = 5  # gradient steps of the inner planner
    inner_lr: float = 1.0  # initial inner step size
    learn_inner_lr: bool = True
    temperature: float = 1.0  # softmax relaxation temperature
    plan_loss: str = "squared"  # squared (‖x_T - x_g‖²) | huber (UPN's choice)


@register_system("upn")
class UPNSystem(PlanningSystem):
    """Latent encoder + latent dynamics over relaxed actions, planned by unrolled gradient descent."""

    trainable = True

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, UPNConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "latent_dim", "hidden_dim", "encoder_layers", "dynamics_layers", "inner_steps", "inner_lr", "temperature")
        if cfg["plan_loss"] not in ("squared", "huber"):
            raise ValueError(f"model.plan_loss: {cfg['plan_loss']!r} is not one of ['huber', 'squared']")
        L = cfg["latent_dim"]
        self.encoder = StateEncoder(obs_dim, L, [cfg["hidden_dim"]] * (cfg["encoder_layers"] - 1), cfg["activation"])
        self.action_table = nn.Parameter(torch.randn(num_actions, L) / math.sqrt(L))
        self.dynamics = mlp(2 * L, [cfg["hidden_dim"]] * (cfg["dynamics_layers"] - 1), L, cfg["activation"])
        log_lr = torch.tensor(math.log(cfg["inner_lr"]))
        if cfg["learn_inner_lr"]:
            self.log_inner_lr = nn.Parameter(log_lr)
        else:
            self.register_buffer("log_inner_lr", log_lr)

    def rollout(self, state: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """Latent states ``[B, T+1, L]`` from ``state [B, L]`` under relaxed actions ``logits [B, T, A]``."""
        actions = (logits / self.cfg["temperature"]).softmax(-1) @ self.action_table
        states = [state]
        for t in range(logits.shape[1]):
            states.append(states[-1] + self.dynamics(torch.cat([states[-1], actions[:, t]], -1)))
        return torch.stack(states, 1)

    def plan_cost(self, final_state: torch.Tensor, goal_state: torch.Tensor) -> torch.Tensor:
        """Per-sample planning cost ``[B]`` between the last predicted and the goal state."""
        if self.cfg["plan_loss"] == "huber":
            return nn.functional.huber_loss(final_state, goal_state, reduction="none").sum(-1)
        return (final_state - goal_state).pow(2).sum(-1)

    def inner_plan(self, start: torch.Tensor, goal: torch.Tensor, horizon: int, create_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the gradient-descent planner; returns the final logits ``[B, T, A]`` and final cost ``[B]``."""
        x0, xg = self.encoder(start), self.encoder(goal)
        if not create_graph:  # planning: the encoder output is a constant of the inner problem
            x0, xg = x0.detach(), xg.detach()
        logits = torch.zeros(start.shape[0], horizon, self.num_actions, device=start.device, dtype=x0.dtype, requires_grad=True)
        lr = self.log_inner_lr.exp()
        for _ in range(self.cfg["inner_steps"]):
            cost = self.plan_cost(self.rollout(x0, logits)[:, -1], xg)
            (grad,) = torch.autograd.grad(cost.sum(), logits, create_graph=create_graph)
            logits = logits - lr * grad
            if not create_graph:
                logits = logits.detach().requires_grad_(True)
        final_cost = self.plan_cost(self.rollout(x0, logits)[:, -1], xg)
        return logits, final_cost

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        actions = batch["action"].long()
        with torch.enable_grad():
            logits, cost = self.inner_plan(batch["observation"][:, 0], batch["goal_observation"][:, 0], actions.shape[1], create_graph=True)
        ce = nn.functional.cross_entropy(logits.reshape(-1, self.num_actions), actions.reshape(-1))
        return TensorDict(
            {
                "loss_imitation": ce,
                "accuracy": (logits.argmax(-1) == actions).float().mean().detach(),
                "plan_cost": cost.mean().detach(),
                "inner_lr": self.log_inner_lr.exp().detach(),
            },
            [],
        )

    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        with torch.enable_grad():
            logits, cost = self.inner_plan(td["observation"], td["goal_observation"], horizon, create_graph=False)
        td.set("plan", logits.detach().argmax(-1))
        td.set("plan_score", -cost.detach())
        return td
