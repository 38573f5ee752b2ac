"""UAAA: recognise the observed action, then anticipate the rest (Abu Farha & Gall, 2019), goal-conditioned.

"Uncertainty-aware anticipation of activities" first infers the actions of the observed part of a video
with an RNN-HMM and then predicts the future actions with an autoregressive RNN. Following the DDN
paper's adaptation to procedure planning, the observed part is the start observation (it is taken at
the beginning of the window's first step, so its action is ``a_1``) and the anticipation RNN is also
conditioned on the goal observation.

- **Recogniser** (hybrid RNN-HMM): a GRU over the frames of the start observation gives per-frame
  posteriors ``p(a | frame)``; each frame is labelled with the window's first action and trained by
  cross-entropy. The HMM has one state per action; its emission scores are the scaled likelihoods
  ``log p(a | frame) - log p(a)`` (``p(a)`` the label frequency), its initial distribution is the
  frequency of first actions, and its transitions are ``stay`` on the diagonal plus
  ``(1 - stay) · Tr(a' | a)``, where ``Tr`` counts consecutive actions in the training windows
  (add-``transition_smoothing``). All counts are collected by ``fit(dataset)``. The recognised action is
  the last state of the max-product (Viterbi) path. Frames are ``observation_frames [F, D_frame]`` when
  the data keeps them (``keep_frames=true``); otherwise, the observation is split into
  ``obs_dim / frame_dim`` frames when ``model.frame_dim`` is set, or taken as a single frame.
- **Anticipation**: a GRU whose input at step k is ``[E(o_start), E(o_goal), emb(a_{k-1})]`` and whose
  softmax gives ``a_k``; teacher-forced cross-entropy on ``a_2 … a_T`` in training; greedy decoding from
  the recognised ``a_1`` when planning.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = UAAASystem(obs_dim=6, num_actions=4, horizon=3, config={"latent_dim": 8, "hidden_dim": 8, "rnn_hidden": 8})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), "goal_observation": torch.randn(2, 3, 6),
    ...                     "action": torch.tensor([[0, 1, 2], [3, 3, 1]])}, [2, 3])
    >>> sorted(m.loss(batch).keys())
    ['anticipation_accuracy', 'loss_anticipation', 'loss_recognition', 'recognition_accuracy']
    >>> q = TensorDict({"observation": torch.randn(5, 6), "goal_observation": torch.randn(5, 6)}, [5])
    >>> m.plan(q)["plan"].shape
    torch.Size([5, 3])
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from ddn_rl.baselines.common import frames_of_start, planning_horizon, require_positive, resolve_config
from ddn_rl.modules import StateEncoder, mlp
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["UAAASystem", "viterbi_last_state"]

log = logging.getLogger(__name__)


def viterbi_last_state(emission: torch.Tensor, log_initial: torch.Tensor, log_transition: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Max-product decoding of an HMM: the last state of the best path and its score.

    ``emission [B, F, S]`` per-frame log scores, ``log_initial [S]``, ``log_transition [S, S]``
    (``[from, to]``). Returns ``(state [B], score [B])``.

    Examples:
        >>> import math
        >>> em = torch.log(torch.tensor([[[0.9, 0.1], [0.4, 0.6], [0.4, 0.6]]]))
        >>> sticky = torch.log(torch.tensor([[0.95, 0.05], [0.05, 0.95]]))
        >>> viterbi_last_state(em, torch.log(torch.tensor([0.5, 0.5])), sticky)[0].tolist()  # stays in 0
        [0]
        >>> free = torch.log(torch.tensor([[0.5, 0.5], [0.5, 0.5]]))
        >>> viterbi_last_state(em, torch.log(torch.tensor([0.5, 0.5])), free)[0].tolist()
        [1]
    """
    delta = log_initial[None] + emission[:, 0]
    for f in range(1, emission.shape[1]):
        delta = (delta[:, :, None] + log_transition[None]).max(dim=1).values + emission[:, f]
    score, state = delta.max(dim=-1)
    return state, score


@dataclass
class UAAAConfig:
    """The ``model`` section of ``model=uaaa`` (a structured config: keys and types checked, ``model.<key>``)."""

    latent_dim: int = 128  # observation embedding of the anticipation model
    hidden_dim: int = 128  # hidden units of the encoders
    encoder_layers: int = 2
    rnn_hidden: int = 128  # anticipation GRU
    rnn_layers: int = 2
    recognizer_hidden: int = 128  # recogniser GRU
    frame_dim: int | None = None  # width of one frame; None = the frame width of the data (obs_dim without frames)
    stay_prob: float = 0.9  # HMM self-transition probability between frames
    transition_smoothing: float = 1.0  # add-k smoothing of the action transition counts
    activation: str = "relu"
    frames_key: str = "observation_frames"


@register_system("uaaa")
class UAAASystem(PlanningSystem):
    """RNN-HMM recogniser of the start's action + goal-conditioned autoregressive anticipation RNN."""

    trainable = True

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, UAAAConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "latent_dim", "hidden_dim", "encoder_layers", "rnn_hidden", "rnn_layers", "recognizer_hidden")
        if not 0.0 < cfg["stay_prob"] < 1.0:
            raise ValueError(f"model.stay_prob: must be in (0, 1), got {cfg['stay_prob']}")
        if cfg["transition_smoothing"] < 0:
            raise ValueError(f"model.transition_smoothing: must be >= 0, got {cfg['transition_smoothing']}")
        frame_dim = cfg["frame_dim"] if cfg["frame_dim"] is not None else obs_dim
        if not isinstance(frame_dim, int) or frame_dim < 1:
            raise ValueError(f"model.frame_dim: must be a positive integer or null, got {cfg['frame_dim']!r}")
        self.frame_dim = frame_dim
        hid = [cfg["hidden_dim"]] * (cfg["encoder_layers"] - 1)
        A = num_actions
        # recogniser
        self.frame_encoder = mlp(frame_dim, hid, cfg["hidden_dim"], cfg["activation"])
        self.recognizer = nn.GRU(cfg["hidden_dim"], cfg["recognizer_hidden"], batch_first=True)
        self.recognizer_head = nn.Linear(cfg["recognizer_hidden"], A)
        # HMM statistics (filled by fit; uniform until then)
        self.register_buffer("log_initial", torch.full((A,), -torch.log(torch.tensor(float(A)))))
        self.register_buffer("log_class_prior", torch.full((A,), -torch.log(torch.tensor(float(A)))))
        self.register_buffer("log_action_transition", torch.full((A, A), -torch.log(torch.tensor(float(A)))))
        # anticipation
        self.encoder = StateEncoder(obs_dim, cfg["latent_dim"], hid, cfg["activation"])
        self.action_embedding = nn.Embedding(A, cfg["latent_dim"])
        self.anticipator = nn.GRU(3 * cfg["latent_dim"], cfg["rnn_hidden"], num_layers=cfg["rnn_layers"], batch_first=True)
        self.anticipation_head = nn.Linear(cfg["rnn_hidden"], A)

    # -- statistics ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit(self, dataset) -> None:
        """Count first actions and consecutive-action transitions of the training windows (the HMM prior)."""
        A = self.num_actions
        first = torch.zeros(A, dtype=torch.float64)
        trans = torch.zeros(A, A, dtype=torch.float64)
        for batch in dataset.iter_windows(4096):
            a = batch["action"].long().cpu()
            first += torch.bincount(a[:, 0], minlength=A).double()
            if a.shape[1] > 1:
                pairs = a[:, :-1] * A + a[:, 1:]
                trans += torch.bincount(pairs.reshape(-1), minlength=A * A).double().reshape(A, A)
        if first.sum() == 0:
            raise ValueError("uaaa: the training set has no windows")
        k = self.cfg["transition_smoothing"]
        initial = (first + 1.0) / (first.sum() + A)  # the recogniser's labels are the first actions
        tr = (trans + k) / (trans + k).sum(1, keepdim=True).clamp_min(1e-12)
        tr = torch.where(torch.isfinite(tr), tr, torch.full_like(tr, 1.0 / A))
        self.log_initial.copy_(initial.log().float())
        self.log_class_prior.copy_(initial.log().float())
        self.log_action_transition.copy_(tr.clamp_min(1e-12).log().float())
        log.info("uaaa: HMM prior from %d windows", int(first.sum()))

    def frame_transition(self) -> torch.Tensor:
        """Frame-level HMM transitions ``[A, A]``: stay with ``stay_prob``, else move by ``Tr``."""
        stay = self.cfg["stay_prob"]
        eye = torch.eye(self.num_actions, device=self.log_action_transition.device)
        return (stay * eye + (1.0 - stay) * self.log_action_transition.exp()).log()

    # -- recogniser -----------------------------------------------------------------------------
    def _frames(self, td) -> torch.Tensor:
        frames = frames_of_start(td, self.cfg["frames_key"])
        width = frames.shape[-1]
        if width != self.frame_dim:
            if self.cfg["frames_key"] not in td.keys() and width % self.frame_dim == 0:
                return frames.reshape(frames.shape[0], -1, self.frame_dim)  # concatenated frames
            raise ValueError(
                f"uaaa: start frames have width {width}, the recogniser was built for {self.frame_dim} (set model.frame_dim)"
            )
        return frames

    def frame_logits(self, frames: torch.Tensor) -> torch.Tensor:
        out, _ = self.recognizer(self.frame_encoder(frames))
        return self.recognizer_head(out)

    def recognize(self, td) -> tuple[torch.Tensor, torch.Tensor]:
        """The start observation's action ``[B]`` (Viterbi over its frames) and the path score ``[B]``."""
        logp = self.frame_logits(self._frames(td)).log_softmax(-1)
        emission = logp - self.log_class_prior
        return viterbi_last_state(emission, self.log_initial, self.frame_transition())

    # -- anticipation ---------------------------------------------------------------------------
    def _context(self, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.encoder(start), self.encoder(goal)], -1)

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        actions = batch["action"].long()
        b, T = actions.shape
        frame_logits = self.frame_logits(self._frames(batch))
        first = actions[:, 0]
        rec = nn.functional.cross_entropy(frame_logits.reshape(-1, self.num_actions), first.repeat_interleave(frame_logits.shape[1]))
        rec_acc = (frame_logits[:, -1].argmax(-1) == first).float().mean()
        out = {"loss_recognition": rec, "recognition_accuracy": rec_acc.detach()}
        if T > 1:
            ctx = self._context(batch["observation"][:, 0], batch["goal_observation"][:, 0])
            inp = torch.cat([ctx[:, None].expand(-1, T - 1, -1), self.action_embedding(actions[:, :-1])], -1)
            hidden, _ = self.anticipator(inp)
            logits = self.anticipation_head(hidden)
            out["loss_anticipation"] = nn.functional.cross_entropy(logits.reshape(-1, self.num_actions), actions[:, 1:].reshape(-1))
            out["anticipation_accuracy"] = (logits.argmax(-1) == actions[:, 1:]).float().mean().detach()
        return TensorDict(out, [])

    @torch.no_grad()
    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        first, score = self.recognize(td)
        steps = [first]
        ctx = self._context(td["observation"], td["goal_observation"])
        state, prev = None, first
        for _ in range(horizon - 1):
            out, state = self.anticipator(torch.cat([ctx, self.action_embedding(prev)], -1)[:, None], state)
            logp = self.anticipation_head(out[:, 0]).log_softmax(-1)
            step_score, prev = logp.max(-1)
            score = score + step_score
            steps.append(prev)
        td.set("plan", torch.stack(steps, 1))
        td.set("plan_score", score)
        return td
