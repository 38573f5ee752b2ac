"""Visual Ordering: a learned "is clip j the one right after clip i?" score and greedy ordering.

The walkthrough baseline of the DDN paper's Table 2 that orders clips by appearance alone, with no model
of actions: a pairwise classifier ``s(o_i, o_j) = P(o_j follows o_i directly)`` over the clips of a
window. Training pairs come from the walkthrough clips ``c_0 … c_T`` of each training window: the T
consecutive pairs ``(c_k, c_{k+1})`` are positives, every other ordered pair of distinct clips of the
same window (reversed, skipping, ...) is a negative; binary cross-entropy with the positives weighted by
``#negatives / #positives`` so both classes count equally. Ordering: the score matrix
``R_ij = log s(o_i, o_j)`` and :func:`ddn_rl.planners.ordering.greedy_ordering` (from the first clip,
always go to the most likely next unvisited clip; the last clip is fixed).

It is not a procedure planner: :meth:`plan` raises ``NotImplementedError`` (``supports_planning`` is
False), so comparisons run it only in the walkthrough table.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = VisualOrderingSystem(obs_dim=6, num_actions=4, horizon=3, config={"latent_dim": 8, "hidden_dim": 8})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), ("next", "observation"): torch.randn(2, 3, 6)}, [2, 3])
    >>> sorted(m.loss(batch).keys())
    ['loss_next_clip', 'pair_accuracy']
    >>> perm = m.order(torch.randn(5, 4, 6))
    >>> perm[:, 0].tolist(), perm[:, -1].tolist()
    ([0, 0, 0, 0, 0], [3, 3, 3, 3, 3])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from ddn_rl.baselines.common import check_clips, require_positive, resolve_config, window_clips
from ddn_rl.modules import StateEncoder, mlp
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["VisualOrderingSystem"]


@dataclass
class VisualOrderingConfig:
    """The ``model`` section of ``model=visual_ordering`` (a structured config: keys and types checked, ``model.<key>``)."""

    latent_dim: int = 128  # clip embedding
    hidden_dim: int = 128
    encoder_layers: int = 2
    head_layers: int = 2  # layers of the pair classifier over [e_i, e_j, e_i * e_j]
    activation: str = "relu"
    balance_classes: bool = True  # weight positives by #negatives / #positives


@register_system("visual_ordering")
class VisualOrderingSystem(PlanningSystem):
    """Pairwise next-clip classifier over clip embeddings; greedy walkthrough ordering."""

    trainable = True
    supports_walkthrough = True
    supports_planning = False

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, VisualOrderingConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "latent_dim", "hidden_dim", "encoder_layers", "head_layers")
        L = cfg["latent_dim"]
        self.encoder = StateEncoder(obs_dim, L, [cfg["hidden_dim"]] * (cfg["encoder_layers"] - 1), cfg["activation"])
        self.pair_head = mlp(3 * L, [cfg["hidden_dim"]] * (cfg["head_layers"] - 1), 1, cfg["activation"])

    def pair_logits(self, clips: torch.Tensor) -> torch.Tensor:
        """``clips [B, N, D]`` -> logits ``[B, N, N]`` of "clip j comes right after clip i"."""
        e = self.encoder(clips)
        n = e.shape[1]
        ei = e[:, :, None].expand(-1, -1, n, -1)
        ej = e[:, None, :].expand(-1, n, -1, -1)
        return self.pair_head(torch.cat([ei, ej, ei * ej], -1)).squeeze(-1)

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        clips = window_clips(batch)
        n = clips.shape[1]
        logits = self.pair_logits(clips)
        idx = torch.arange(n, device=clips.device)
        target = (idx[None, :] == idx[:, None] + 1).float()  # [N, N]: j == i + 1
        off_diag = ~torch.eye(n, dtype=torch.bool, device=clips.device)
        logits, target = logits[:, off_diag], target[off_diag].expand(clips.shape[0], -1)
        n_pos = float(n - 1)
        n_neg = float(n * (n - 1) - (n - 1))
        pos_weight = torch.tensor(n_neg / n_pos if self.cfg["balance_classes"] and n_neg > 0 else 1.0, device=clips.device)
        bce = nn.functional.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight)
        acc = ((logits > 0).float() == target).float().mean()
        return TensorDict({"loss_next_clip": bce, "pair_accuracy": acc.detach()}, [])

    def plan(self, td):
        raise NotImplementedError("visual_ordering is a walkthrough baseline; it does not plan action sequences")

    @torch.no_grad()
    def scores(self, clips: torch.Tensor) -> torch.Tensor:
        """``R [B, N, N]`` = log P(clip j follows clip i)."""
        check_clips(self, clips)
        return nn.functional.logsigmoid(self.pair_logits(clips))

    @torch.no_grad()
    def order(self, clips: torch.Tensor) -> torch.Tensor:
        from ddn_rl.planners.ordering import greedy_ordering

        return greedy_ordering(self.scores(clips))
