"""The DDN objective ``α·L_T + L_P`` as a TorchRL :class:`~torchrl.objectives.LossModule`.

On a ``[B, T]`` window batch (docs/architecture.md) the loss encodes the start observation, every
``("next", "observation")`` and the goal with ``f``, then rolls the two dynamics forward together
(paper Fig. 2c): at step ``t`` the action prior P reads the current state, the previous *true* action
and the goal and predicts ``a_t``; the world model T reads the current state and P's *predicted*
action and predicts ``x_{t+1}``, which becomes the current state of step ``t + 1``.

- ``L_T`` is the Gaussian negative log-likelihood of ``f(o_{t+1})`` under T: half the squared error
  in latent space with a fixed variance, the full Gaussian NLL when T learns its variance.
- ``L_P`` is the cross-entropy of the true action under P plus ``φ(h(g(a)), a)``, the cross-entropy
  of the action reconstructed through the embedding and its decoder.

Output entries (weights applied inside, as in TorchRL's ``WorldModelLoss``):

- ``loss_world_model`` = ``α·L_T`` (absent without T), ``loss_action_prior`` = the CE of P (absent
  without P), ``loss_action_reconstruction`` = ``φ``.
- diagnostics (detached, not minimised): ``action_accuracy`` and ``action_accuracy_per_step`` [T]
  (P's argmax on the training rollout), ``reconstruction_accuracy`` (argmax of ``h(g(a))``),
  ``latent_error`` (mean ``‖x̂_{t+1} − f(o_{t+1})‖²``) and ``latent_error_relative`` (the same divided
  by the mean squared distance between two targets of the batch: 1 means "no better than a constant"),
  and the statistics of the start states ``f(o_0)`` across the batch from :func:`latent_statistics`
  (``latent_std``, ``latent_pairwise_distance`` (RMS), ``latent_norm``). The paper's "w/o P" collapse shows
  as ``latent_std`` and ``latent_pairwise_distance`` falling towards 0 while ``latent_error`` falls
  with them (T predicts a constant perfectly); ``latent_error_relative`` stays near or above 1.

T and P are used only through their interface (:mod:`ddn_rl.modules.dynamics`): ``T(x, ā)`` returns a
Gaussian prediction and ``P.step(x, ā_prev, x_g, h)`` the logits and P's next state, so a user's own T
or P, or one given as a TensorDict module (``ddn.forward_dynamics = as_forward_dynamics(module)``), is
trained by this loss unchanged.

The ablations are configurations of the same loss: without T ("w/o T") P's state input is the start
state at every step and the loss is ``L_P``; without P ("w/o P") T is rolled out on the true actions
and the loss is ``α·L_T + φ``.

Training T for planning (each an option, off by default unless the model config turns it on; what
each is worth is measured in docs/results.md):

- ``loss_rollout`` (``rollout_weight``): T's NLL along its own open-loop rollout from ``x_0`` on the
  true actions, over the whole horizon (multi-step consistency: the planner scores exactly such rollouts).
- ``loss_goal_contrast`` (``goal_contrast_weight``, ``goal_contrast_negatives`` = K): the true plan must
  reach the goal better than K near misses (the true plan with one step replaced): cross-entropy over
  ``log N(x_g; x̂_T, I)`` of the ``1 + K`` rollouts. It is the goal term of the likelihood plan score,
  trained to rank plans, and it cannot be met by a collapsed latent space (every plan would tie).
  Diagnostic ``goal_contrast_accuracy``: how often the true plan ranks first.
- ``loss_action_contrast`` (``action_contrast_weight``, ``action_contrast_negatives`` = K, 0 = every
  action): one step at a time on the observed transitions ``f(o_t) -> f(o_{t+1})``, the true action's
  prediction must explain the next state better than the other actions': cross-entropy over
  ``log N(f(o_{t+1}); T(f(o_t), g(a)), I)`` of the true action and K others. It is T read as a
  classifier of what happened between two observations, which is how walkthrough planning (Algorithm 2)
  and the last step of a plan use it. Diagnostic ``action_contrast_accuracy``.
- ``loss_latent_reg`` (``latent_reg_weight``): :func:`variance_covariance_penalty` on the encoded
  states, an anti-collapse term that lets T's loss carry weight (``alpha``) without shrinking f.

Options where the paper is ambiguous (the defaults of ``ddn_rl/conf/model/ddn.yaml`` were measured on the
validation split: docs/results.md):

- ``action_input``: what T receives as the action: ``"soft"`` (the expected embedding under P's
  softmax, differentiable), ``"hard"`` (the embedding of P's argmax with a straight-through gradient),
  ``"teacher"`` (the embedding of the true action: teacher forcing of T's action).
- ``state_input``: the current state of steps ``t > 0`` for P and T: ``"observed_after"``
  (``f`` of the observation *after* step ``t − 1``, i.e. ``("next", "observation")`` of step ``t − 1``:
  the state T is trained to predict and the planner feeds back, teacher-forced), ``"predicted"``
  (T's own prediction, Fig. 2c) or ``"observed_start"`` (``f`` of the observation at the *start* of
  step ``t``, which already shows ``a_t``: what wave 1 called ``"observed"``, still accepted as a name).
- ``detach_target``: stop the gradient of ``L_T`` through the target ``f(o_{t+1})``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(obs_dim=6, num_actions=4, config=DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> B, T = 5, 3
    >>> action = torch.randint(0, 4, (B, T))
    >>> prev = torch.cat([torch.full((B, 1), 4), action[:, :-1]], 1)
    >>> obs = torch.randn(B, T + 1, 6)
    >>> batch = TensorDict({"observation": obs[:, :-1], ("next", "observation"): obs[:, 1:],
    ...     "goal_observation": obs[:, -1:].expand(B, T, 6), "action": action, "prev_action": prev}, [B, T])
    >>> loss = DDNLoss(ddn)
    >>> out = loss(batch)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_action_prior', 'loss_action_reconstruction', 'loss_world_model']
    >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    >>> out["action_accuracy_per_step"].shape
    torch.Size([3])
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey, unravel_key_list
from torchrl.objectives.common import LossModule

from ddn_rl.modules.ddn import DualDynamicsNetwork
from ddn_rl.modules.dynamics import GaussianPrediction
from ddn_rl.modules.transition_scores import transition_scores

ACTION_INPUTS = ("soft", "hard", "teacher")
STATE_INPUTS = ("observed_after", "predicted", "observed_start")
#: elements of one block of the action contrast's ``[states, candidates, latent]`` predictions
CONTRAST_BLOCK_ELEMENTS = 1 << 20
#: earlier name of ``"observed_start"`` (accepted, so older configs and checkpoints still load)
STATE_INPUT_ALIASES = {"observed": "observed_start"}


@dataclass
class DDNLossConfig:
    """The options of :class:`DDNLoss` as a structured config (the ``model.loss`` section of a DDN model
    config; the defaults are the constructor's, which ``ddn_rl/conf/model/ddn.yaml`` overrides). Keys and
    types are checked when a model config is built; the values by the loss itself."""

    alpha: float = 0.001
    prior_weight: float = 1.0
    reconstruction_weight: float = 1.0
    action_input: str = "hard"
    state_input: str = "observed_after"
    detach_target: bool = False
    rollout_weight: float = 0.0
    goal_contrast_weight: float = 0.0
    goal_contrast_negatives: int = 16
    latent_reg_weight: float = 0.0
    action_contrast_weight: float = 0.0
    action_contrast_negatives: int = 0
    diagnostics: bool = True


def latent_statistics(states: torch.Tensor) -> dict[str, torch.Tensor]:
    """Spread of a batch of latent states ``[B, L]``: detects a collapsed encoder.

    Returns ``latent_std`` (per-dimension std across the batch, averaged over dimensions),
    ``latent_pairwise_distance`` (the root-mean-square Euclidean distance between two different
    states of the batch, ``sqrt(2 Σ_d var_d)``) and ``latent_norm`` (mean norm). A collapsed ``f``
    maps everything to one point: std and distance -> 0.

    Examples:
        >>> stats = latent_statistics(torch.zeros(4, 3) + 2.0)
        >>> float(stats["latent_std"]), float(stats["latent_pairwise_distance"])
        (0.0, 0.0)
        >>> x = torch.randn(5, 3)
        >>> rms = torch.cdist(x, x).pow(2).sum() / (5 * 4)
        >>> bool(torch.isclose(latent_statistics(x)["latent_pairwise_distance"] ** 2, rms))
        True
    """
    with torch.no_grad():
        states = states.detach().reshape(-1, states.shape[-1]).float()
        if states.shape[0] < 2:
            zero = states.new_zeros(())
            return {"latent_std": zero, "latent_pairwise_distance": zero, "latent_norm": states.norm(dim=-1).mean()}
        var = states.var(0)  # unbiased: E||x_i - x_j||^2 over pairs i != j is 2 * sum of these
        return {
            "latent_std": var.sqrt().mean(),
            "latent_pairwise_distance": (2.0 * var.sum()).sqrt(),
            "latent_norm": states.norm(dim=-1).mean(),
        }


def variance_covariance_penalty(states: torch.Tensor, target_std: float = 1.0) -> torch.Tensor:
    """Anti-collapse penalty on a batch of latent states ``[N, L]`` (VICReg's variance and covariance terms).

    ``mean_d relu(target_std − std_d) + Σ_{d≠e} cov_de² / L``: zero when every dimension spreads by at
    least ``target_std`` across the batch and the dimensions are decorrelated; large for a collapsed f.

    Examples:
        >>> round(float(variance_covariance_penalty(torch.zeros(8, 4))), 2)  # collapsed: 1 - sqrt(1e-4)
        0.99
        >>> bool(variance_covariance_penalty(1.5 * torch.randn(4096, 4, generator=torch.Generator().manual_seed(0))) < 0.05)
        True
    """
    states = states.reshape(-1, states.shape[-1])
    centred = states - states.mean(0)
    n, dim = states.shape
    std = (centred.pow(2).sum(0) / max(n - 1, 1) + 1e-4).sqrt()
    cov = centred.t() @ centred / max(n - 1, 1)
    off = cov - torch.diag(torch.diagonal(cov))
    return F.relu(target_std - std).mean() + off.pow(2).sum() / dim


class DDNLoss(LossModule):
    """``α·L_T + L_P`` on ``[B, T]`` window batches (see the module docstring).

    Args:
        ddn: the :class:`~ddn_rl.modules.DualDynamicsNetwork` to train (its ``forward_dynamics`` or
            ``conjugate_dynamics`` may be None for the ablations).
        alpha: weight of ``L_T`` (paper: 0.001).

    Keyword Args:
        prior_weight: weight of P's cross-entropy (1).
        reconstruction_weight: weight of ``φ(h(g(a)), a)`` (1).
        action_input: ``"soft"`` | ``"hard"`` | ``"teacher"``: the action T receives.
        state_input: ``"observed_after"`` | ``"predicted"`` | ``"observed_start"``: the current state
            of the steps after the first (module docstring).
        detach_target: stop the gradient through the target ``f(o_{t+1})`` of ``L_T``.
        rollout_weight: weight of ``loss_rollout``, T's NLL along its own open-loop rollout from
            ``x_0`` on the true actions over the whole horizon (0: off).
        goal_contrast_weight: weight of ``loss_goal_contrast``, the plan-level contrast of T's
            rollout end against the goal (0: off).
        goal_contrast_negatives: negative plans per window for the goal contrast.
        latent_reg_weight: weight of ``loss_latent_reg``, the variance/covariance penalty on encoded
            states that keeps f from collapsing (0: off).
        action_contrast_weight: weight of ``loss_action_contrast``, the one-step contrast of the
            true action's prediction against other actions' on observed transitions (0: off).
        action_contrast_negatives: other actions per transition for the action contrast (0: all).
        diagnostics: compute the non-loss entries (accuracies, latent error and statistics).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``loss.set_keys(action="my_action")``).

        Attributes:
            observation: o_t of every step, ``[B, T, D]``. Defaults to ``"observation"``.
            next_observation: o_{t+1}, ``[B, T, D]``. Defaults to ``("next", "observation")``.
            goal_observation: o_g, ``[B, T, D]`` (repeated) or ``[B, D]``. Defaults to ``"goal_observation"``.
            action: the true actions ``[B, T]`` int64. Defaults to ``"action"``.
            prev_action: the previous true action ``[B, T]`` (the start token at step 0).
                Defaults to ``"prev_action"``.
        """

        observation: NestedKey = "observation"
        next_observation: NestedKey = ("next", "observation")
        goal_observation: NestedKey = "goal_observation"
        action: NestedKey = "action"
        prev_action: NestedKey = "prev_action"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    #: the constructor's options (the fields of :class:`DDNLossConfig`)
    OPTIONS = tuple(f.name for f in dataclasses.fields(DDNLossConfig))

    def __init__(
        self,
        ddn: DualDynamicsNetwork,
        alpha: float = 0.001,
        *,
        prior_weight: float = 1.0,
        reconstruction_weight: float = 1.0,
        action_input: str = "hard",
        state_input: str = "observed_after",
        detach_target: bool = False,
        rollout_weight: float = 0.0,
        goal_contrast_weight: float = 0.0,
        goal_contrast_negatives: int = 16,
        latent_reg_weight: float = 0.0,
        action_contrast_weight: float = 0.0,
        action_contrast_negatives: int = 0,
        diagnostics: bool = True,
    ) -> None:
        super().__init__()
        state_input = STATE_INPUT_ALIASES.get(state_input, state_input)
        weights = {
            "alpha": alpha, "prior_weight": prior_weight, "reconstruction_weight": reconstruction_weight,
            "rollout_weight": rollout_weight, "goal_contrast_weight": goal_contrast_weight,
            "latent_reg_weight": latent_reg_weight, "action_contrast_weight": action_contrast_weight,
        }
        for name, value in weights.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"model.loss.{name}: must be a non-negative number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"model.loss.{name}: must be finite, got {value!r}")
        if isinstance(goal_contrast_negatives, bool) or not isinstance(goal_contrast_negatives, int) or goal_contrast_negatives < 1:
            raise ValueError(f"model.loss.goal_contrast_negatives: must be an integer >= 1, got {goal_contrast_negatives!r}")
        if isinstance(action_contrast_negatives, bool) or not isinstance(action_contrast_negatives, int) or action_contrast_negatives < 0:
            raise ValueError(f"model.loss.action_contrast_negatives: must be an integer >= 0 (0: every action), got {action_contrast_negatives!r}")
        if action_input not in ACTION_INPUTS:
            raise ValueError(f"model.loss.action_input: {action_input!r} is not one of {list(ACTION_INPUTS)}")
        if state_input not in STATE_INPUTS:
            raise ValueError(f"model.loss.state_input: {state_input!r} is not one of {list(STATE_INPUTS)}")
        for name, value in (("detach_target", detach_target), ("diagnostics", diagnostics)):
            if not isinstance(value, bool):
                raise ValueError(f"model.loss.{name}: must be true or false, got {value!r}")
        self.ddn = ddn
        self.alpha = float(alpha)
        self.prior_weight = float(prior_weight)
        self.reconstruction_weight = float(reconstruction_weight)
        self.action_input = action_input
        self.state_input = state_input
        self.detach_target = detach_target
        self.rollout_weight = float(rollout_weight)
        self.goal_contrast_weight = float(goal_contrast_weight)
        self.goal_contrast_negatives = int(goal_contrast_negatives)
        self.latent_reg_weight = float(latent_reg_weight)
        self.action_contrast_weight = float(action_contrast_weight)
        self.action_contrast_negatives = int(action_contrast_negatives)
        self.diagnostics = diagnostics

    def options(self) -> dict[str, Any]:
        """The loss options as a plain dict (the :class:`DDNLossConfig` fields)."""
        return {name: getattr(self, name) for name in self.OPTIONS}

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.observation, k.next_observation, k.goal_observation, k.action, k.prev_action]

    @in_keys.setter
    def in_keys(self, values):  # LossModule's base class assigns it; the keys come from tensor_keys
        pass

    def loss_keys(self) -> list[str]:
        """The ``loss_*`` entries this configuration writes (what an optimiser sums)."""
        keys = ["loss_action_reconstruction"]
        if self.ddn.forward_dynamics is not None:
            keys.insert(0, "loss_world_model")
            if self.rollout_weight > 0:
                keys.append("loss_rollout")
            if self.goal_contrast_weight > 0:
                keys.append("loss_goal_contrast")
            if self.action_contrast_weight > 0:
                keys.append("loss_action_contrast")
        if self.ddn.conjugate_dynamics is not None:
            keys.insert(0, "loss_action_prior")
        if self.latent_reg_weight > 0:
            keys.append("loss_latent_reg")
        return keys

    def diagnostic_keys(self) -> list[str]:
        """The detached diagnostics this configuration writes (none with ``diagnostics=False``)."""
        if not self.diagnostics:
            return []
        has_t = self.ddn.forward_dynamics is not None
        keys = ["action_accuracy", "action_accuracy_per_step"] if self.ddn.conjugate_dynamics is not None else []
        keys.append("reconstruction_accuracy")
        if has_t:
            keys += ["latent_error", "latent_error_relative"]
        if has_t and self.goal_contrast_weight > 0:
            keys.append("goal_contrast_accuracy")
        if has_t and self.action_contrast_weight > 0:
            keys.append("action_contrast_accuracy")
        return keys + ["latent_std", "latent_pairwise_distance", "latent_norm"]

    @property
    def out_keys(self):
        """Every entry the loss writes (:meth:`loss_keys`, then :meth:`diagnostic_keys`), or the ones
        :meth:`select_out_keys` kept."""
        selected = self.__dict__.get("_out_keys_apparent")
        return list(selected) if selected is not None else self.loss_keys() + self.diagnostic_keys()

    @out_keys.setter
    def out_keys(self, values):  # select_out_keys / reset_out_keys: a subset of the entries, or all of them
        values = unravel_key_list(list(values))
        every = self.loss_keys() + self.diagnostic_keys()
        unknown = [key for key in values if key not in every]
        if unknown:
            raise ValueError(f"DDNLoss: {unknown} are not entries of this loss; its entries are {every}")
        self._out_keys_apparent = None if values == every else values

    @property
    def out_keys_source(self):
        return self.loss_keys() + self.diagnostic_keys()

    def _inputs(self, tensordict: TensorDictBase):
        k = self.tensor_keys
        values = []
        for key in (k.observation, k.next_observation, k.goal_observation, k.action, k.prev_action):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"DDNLoss: the batch has no {key!r} entry; it needs {self.in_keys}")
            values.append(value)
        obs, next_obs, goal, action, prev_action = values
        if action.ndim != 2:
            raise ValueError(f"DDNLoss expects a [B, T] window batch: {k.action!r} has shape {tuple(action.shape)}")
        if action.is_floating_point():
            raise ValueError(f"DDNLoss: {k.action!r} must hold integer action ids, got {action.dtype}")
        b, t = action.shape
        for key, value in ((k.observation, obs), (k.next_observation, next_obs)):
            if value.shape[:2] != (b, t) or value.ndim != 3:
                raise ValueError(f"DDNLoss: {key!r} has shape {tuple(value.shape)}, expected [{b}, {t}, D]")
        if goal.ndim == 3:
            goal = goal[:, 0]
        if goal.ndim != 2 or goal.shape[0] != b:
            raise ValueError(f"DDNLoss: {k.goal_observation!r} has shape {tuple(goal.shape)}, expected [{b}, {t}, D] or [{b}, D]")
        return obs, next_obs, goal, action, prev_action

    def _action_for_world_model(self, logits: torch.Tensor | None, action: torch.Tensor) -> torch.Tensor:
        ddn = self.ddn
        if logits is None or self.action_input == "teacher":
            return ddn.embed(action)
        probs = logits.softmax(-1)
        if self.action_input == "hard":
            one_hot = F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs.dtype)
            probs = one_hot + probs - probs.detach()  # straight-through estimator
        return probs @ ddn.action_embedding.all_actions()

    def _rollout(self, start: torch.Tensor, actions: torch.Tensor):
        """T's open-loop rollout from ``start [N, L]`` on integer ``actions [N, T]``: predictions per step."""
        world_model = self.ddn.forward_dynamics
        table = None
        if hasattr(world_model, "action_table") and not getattr(world_model, "learned_variance", True):
            # T's first layer split into its state and action halves (the action half a [A, H] table, no
            # [N, T, L_a] embeddings and a first layer half as wide); the same means up to fp32 rounding
            table = world_model.action_table(self.ddn.action_embedding.all_actions())
        if table is None:
            return self._plain_rollout(start, actions)
        state, preds = start, []
        for t in range(actions.shape[1]):
            state = world_model.successors(table, state, actions[:, t : t + 1])[:, 0]
            preds.append(GaussianPrediction(state, None))
        return preds

    def _plain_rollout(self, start: torch.Tensor, actions: torch.Tensor):
        """:meth:`_rollout` through T's own calls on the embedded actions (any T, a learned variance included)."""
        world_model, state, preds = self.ddn.forward_dynamics, start, []
        embedded = self.ddn.embed(actions)
        for t in range(actions.shape[1]):
            pred = world_model(state, embedded[:, t])
            preds.append(pred)
            state = pred.mean
        return preds

    def _rollout_nll(self, start: torch.Tensor, action: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Mean NLL of ``f(o_{t+1})`` under T rolled out from ``x_0`` on the true actions (multi-step)."""
        preds = self._rollout(start, action)
        return torch.stack([p.nll(targets[:, t]) for t, p in enumerate(preds)], 1).mean()

    def _goal_contrast(self, start: torch.Tensor, action: torch.Tensor, goal_state: torch.Tensor):
        """Which plan reaches the goal: cross-entropy of the true plan among ``1 + K`` candidates.

        Each candidate is scored by ``log N(x_g; x̂_T, I)`` = ``-½‖x̂_T − x_g‖²`` of T's open-loop rollout
        end (the goal term the likelihood planner uses); the ``K`` negatives are the true plan with
        one position replaced by another action (uniform position, uniform other action), i.e. the
        near misses a search must tell apart. Returns ``(loss, accuracy of the true plan ranking first)``.
        """
        b, horizon = action.shape
        k, num = self.goal_contrast_negatives, self.ddn.num_actions
        negatives = action[:, None].repeat(1, k, 1)  # [B, K, T]
        position = torch.randint(horizon, (b, k, 1), device=action.device)
        shift = torch.randint(1, num, (b, k, 1), device=action.device)
        replaced = (negatives.gather(-1, position) + shift) % num  # never the true action
        negatives.scatter_(-1, position, replaced)
        plans = torch.cat([action[:, None], negatives], 1)  # [B, 1 + K, T], the truth first
        starts = start[:, None].expand(b, k + 1, start.shape[-1]).reshape(b * (k + 1), -1)
        end = self._rollout(starts, plans.reshape(b * (k + 1), horizon))[-1].mean.view(b, k + 1, -1)
        logits = -0.5 * (end - goal_state[:, None]).pow(2).sum(-1)  # [B, 1 + K]
        target = torch.zeros(b, dtype=torch.long, device=action.device)
        loss = F.cross_entropy(logits, target)
        return loss, (logits.detach().argmax(-1) == 0).float().mean()

    def _action_contrast(self, start: torch.Tensor, action: torch.Tensor, targets: torch.Tensor):
        """Which action explains each observed transition: cross-entropy of the true action among ``1 + K``.

        The transitions are ``f(o_t) -> f(o_{t+1})`` (``x_0`` = the start state, then the targets); each
        action ``a`` is scored by ``log N(f(o_{t+1}); T(f(o_t), g(a)), I)`` = ``-½‖T(f(o_t), g(a)) − f(o_{t+1})‖²``.
        With K = 0 every action of the vocabulary competes; else K other actions drawn uniformly
        (never the true one). Returns ``(loss, accuracy of the true action ranking first)``.
        """
        ddn = self.ddn
        b, horizon = action.shape
        num, k = ddn.num_actions, self.action_contrast_negatives
        states = torch.cat([start[:, None], targets[:, :-1]], 1).reshape(b * horizon, -1)  # [N, L]
        true = action.reshape(-1)
        if k == 0 or k >= num - 1:
            candidates = torch.arange(num, device=action.device).expand(true.shape[0], num)
            target = true
        else:
            shift = torch.randint(1, num, (true.shape[0], k), device=action.device)
            candidates = torch.cat([true[:, None], (true[:, None] + shift) % num], 1)  # the truth first
            target = torch.zeros_like(true)
        world_model = ddn.forward_dynamics
        table = world_model.action_table(ddn.action_embedding.all_actions()) if hasattr(world_model, "action_table") else None
        targets = targets.reshape(b * horizon, -1)
        # T's usual form: the fused kernel with its written-out backward (the same logits up to fp32 rounding;
        # ddn_rl/modules/transition_scores.py)
        logits = None if table is None else transition_scores(world_model, table, states, candidates, targets)
        if logits is None:
            logits = self._plain_transition_scores(table, states, candidates, targets)
        loss = F.cross_entropy(logits, target)
        return loss, (logits.detach().argmax(-1) == target).float().mean()

    def _plain_transition_scores(self, table, states: torch.Tensor, candidates: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """``-½ ‖T(x, g(a)) − y‖²`` ``[N, C]`` through T's own calls (any T), in blocks of states."""
        ddn, world_model = self.ddn, self.ddn.forward_dynamics
        width = candidates.shape[1]
        # blocks of states whose [rows, C, L] intermediates stay in cache: ~2x faster than one pass on a CPU
        # (the elementwise passes over [N, C, L] are memory-bound), the same logits
        rows = max(1, CONTRAST_BLOCK_ELEMENTS // (width * states.shape[-1]))
        logits = []
        for lo in range(0, states.shape[0], rows):
            state, cand, target = states[lo : lo + rows], candidates[lo : lo + rows], targets[lo : lo + rows, None]
            if table is not None:  # T's first layer split into its state and action halves: W_x x once per state
                pred = world_model.successors(table, state, cand)  # [rows, C, L]
            else:  # any other T: one call per (state, action) pair
                pred = world_model(state[:, None].expand(-1, width, -1), ddn.embed(cand)).mean
            logits.append(-0.5 * (pred - target).pow(2).sum(-1))
        return torch.cat(logits)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the loss entries and diagnostics of a ``[B, T]`` window batch.

        As in TorchRL's losses, the inputs may also be given as keyword arguments named after
        :attr:`in_keys` (nested keys joined by ``_``: ``next_observation``); the call then returns
        the :attr:`out_keys` entries as a tuple (one tensor if one key is selected):
        ``loss.select_out_keys("loss_world_model"); loss(observation=..., next_observation=..., ...)``.
        """
        obs, next_obs, goal, action, prev_action = self._inputs(tensordict)
        ddn = self.ddn
        world_model, prior = ddn.forward_dynamics, ddn.conjugate_dynamics
        horizon = action.shape[1]

        start = ddn.encode(obs[:, 0])
        goal_state = ddn.encode(goal)
        observed_start = ddn.encode(obs) if self.state_input == "observed_start" and horizon > 1 else None
        targets = ddn.encode(next_obs) if (world_model is not None or self.state_input == "observed_after") else None
        if targets is not None and self.detach_target:
            targets = targets.detach()
        prev_emb = ddn.embed(prev_action) if prior is not None else None

        state, hidden = start, None
        logits_steps, nll_steps, pred_steps = [], [], []
        for t in range(horizon):
            if t == 0 or self.state_input == "predicted":
                current = state
            elif self.state_input == "observed_after":
                current = targets[:, t - 1]  # f(o after step t-1): what T predicts and the planner feeds back
            else:
                current = observed_start[:, t]  # f(o at the start of step t): it already shows a_t
            logits = None
            if prior is not None:
                p_state = current if world_model is not None else start  # w/o T: always the start state
                logits, hidden = prior.step(p_state, prev_emb[:, t], goal_state, hidden)
                logits_steps.append(logits)
            if world_model is not None:
                pred = world_model(current, self._action_for_world_model(logits, action[:, t]))
                nll_steps.append(pred.nll(targets[:, t]))
                pred_steps.append(pred.mean)
                state = pred.mean

        out: dict[str, torch.Tensor] = {}
        if prior is not None:
            logits_all = torch.stack(logits_steps, 1)  # [B, T, A]
            out["loss_action_prior"] = self.prior_weight * F.cross_entropy(logits_all.flatten(0, 1), action.flatten())
        if world_model is not None:
            nll = torch.stack(nll_steps, 1).mean()
            out["loss_world_model"] = self.alpha * nll
        if world_model is not None and self.rollout_weight > 0:
            out["loss_rollout"] = self.rollout_weight * self._rollout_nll(start, action, targets)
        if world_model is not None and self.goal_contrast_weight > 0:
            contrast, contrast_acc = self._goal_contrast(start, action, goal_state)
            out["loss_goal_contrast"] = self.goal_contrast_weight * contrast
        if world_model is not None and self.action_contrast_weight > 0:
            action_contrast, action_contrast_acc = self._action_contrast(start, action, targets)
            out["loss_action_contrast"] = self.action_contrast_weight * action_contrast
        if self.latent_reg_weight > 0:
            encoded = [start, goal_state] + ([targets.flatten(0, 1)] if targets is not None else [])
            out["loss_latent_reg"] = self.latent_reg_weight * variance_covariance_penalty(torch.cat(encoded))
        recon_logits = ddn.action_decoder(ddn.embed(action))
        out["loss_action_reconstruction"] = self.reconstruction_weight * F.cross_entropy(
            recon_logits.flatten(0, 1), action.flatten()
        )

        if self.diagnostics:
            with torch.no_grad():
                if prior is not None:
                    correct = (logits_all.argmax(-1) == action).float()
                    out["action_accuracy"] = correct.mean()
                    out["action_accuracy_per_step"] = correct.mean(0)
                out["reconstruction_accuracy"] = (recon_logits.argmax(-1) == action).float().mean()
                if world_model is not None:
                    if getattr(world_model, "learned_variance", True):  # a T of unknown form: measure it
                        err = (torch.stack(pred_steps, 1) - targets).pow(2).sum(-1).mean()
                    else:  # the fixed-variance NLL is half the squared error
                        err = 2.0 * nll.detach()
                    spread = 2.0 * targets.detach().flatten(0, 1).var(0).sum()  # E||y_i - y_j||^2, i != j
                    out["latent_error"] = err
                    out["latent_error_relative"] = err / spread.clamp_min(1e-12)
                if world_model is not None and self.goal_contrast_weight > 0:
                    out["goal_contrast_accuracy"] = contrast_acc
                if world_model is not None and self.action_contrast_weight > 0:
                    out["action_contrast_accuracy"] = action_contrast_acc
                out.update(latent_statistics(start))
        return TensorDict(out, batch_size=[])
