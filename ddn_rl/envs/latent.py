"""A TorchRL environment in DDN's latent space, whose world model is the forward dynamics T.

:class:`LatentPlanningEnv` is a :class:`~torchrl.envs.model_based.ModelBasedEnvBase` with
``batch_size ()`` that is **not batch-locked**: one instance steps a tensordict of any batch shape,
which is what :class:`~torchrl.modules.planners.MPCPlannerBase` planners need (they expand the
queries into beams or candidates and step them all at once). Its specs are written out explicitly
(DESIGN §5: ``WorldModelEnv`` forces a batch size and drops spec dimensions).

Observation (all carried from step to step, so they travel with beams):

=================  ==========  ========================================================
``state``          ``[L]``     the latent state ``x_t`` (``f(o_t)`` after a reset)
``goal_state``     ``[L]``     the goal latent ``x_g = f(o_g)``, constant over an episode
``prev_action``    ``[]``      the previous action, ``A`` (P's start token) after a reset
``step_count``     ``[1]``     the number of steps taken, int64 (TorchRL's ``StepCounter`` layout)
=================  ==========  ========================================================

The action (``action_mode=``) is

- ``"categorical"`` (default): an int64 id in ``[0, A)`` (a ``Categorical`` spec);
- ``"one_hot"``: a one-hot vector ``[A]`` (a ``OneHot`` spec, as DQN's ``QValueActor`` writes it);
- ``"logits"``: real scores ``[A]`` (an ``Unbounded`` float spec), the relaxed action that TorchRL's
  ``CEMPlanner`` / ``MPPIPlanner`` sample from a Gaussian: T steps on the expected embedding
  ``softmax(a) @ E`` (``relaxation="soft"``, E = g's table) or on ``g(argmax a)`` (``"argmax"``).

A step sets ``state <- T(state, g(action))`` (the mean prediction), ``prev_action <- the action's id``
(:meth:`LatentPlanningEnv.action_ids`: the argmax of a vector action), increments ``step_count`` and
gives the reward (``reward=``):

- ``"neg_sq_dist"`` (default): ``-||x_{t+1} - x_g||²``, the distance score the beam planner ranks the
  partial plan after the step by;
- ``"neg_dist"``: ``-||x_{t+1} - x_g||``;
- ``"success_bonus"``: ``-||x_{t+1} - x_g||² + success_bonus · [||x_{t+1} - x_g||² < success_threshold]``;
- ``"plan_score"``: the gain ``S_{t+1} - S_t`` of the planners' plan score ``plan_score=`` (a
  :class:`~ddn_rl.envs.score.PlanScore`, default the distance score; a planner's is
  ``planner.plan_score``), ``S_0 = 0``: an episode's return is the score ``S_T`` of the plan it took,
  what the planner reports as ``plan_score`` (:mod:`ddn_rl.envs.score`). TorchRL's ``CEMPlanner``,
  which ranks candidates by their return, then optimises the beam planner's objective. A score with
  ``Σ log P`` (``prior_weight ≠ 0``, the likelihood score, ``no_t``) steps P along the episode; its
  recurrent state is the env's ``score_hidden`` entry (zeros after a reset unless given).

``done`` (= ``terminated`` = ``truncated``, as in the offline windows) is set once ``step_count``
reaches ``horizon``. A model without forward dynamics (the "w/o T" ablation) gets an identity world
model: the state never moves, the assumption that ablation plans under.

Reset: pass a tensordict with start and goal as observations (``observation``,
``goal_observation``: encoded with f) or as latents (``state``, ``goal_state``); optionally
``prev_action`` and ``step_count``. A reset that gives neither form draws its queries from the env's
``reset_source`` (:mod:`ddn_rl.envs.sources`): a dataset split (start and goal observations of
uniformly drawn windows, encoded with f: collectors start from real queries), a TensorDict of
queries, or ``"normal"`` (``N(0, I)`` latents, for spec checks only: their norm is about ``sqrt(L)``,
11.3 at L = 128, against 1.84 for encoded stand-in features). Without a ``reset_source`` such a reset
raises :class:`LatentEnvInputError` rather than invent a query, except the automatic resets of a
rollout that goes on past ``done`` (``_reset`` set), which restart from ``N(0, I)`` latents: TorchRL's
MPC planners (``CEMPlanner``) roll out past the horizon and mask what follows ``done`` (a collector
cannot get there without a source: its first reset raises). As everywhere in TorchRL, the other
entries of the tensordict passed to ``reset`` stay in its output.

A ``TransformedEnv`` hands only the state entries (the four above) to the base env's reset: observations
given to ``TransformedEnv(env, ...).reset(td)`` never reach it. Without a ``reset_source`` that reset
raises (the message says why); with one, the source's queries are used, so through transforms give
latents (:meth:`LatentPlanningEnv.encode_queries`) or let the source draw.

Batches: with the default ``batch_size=()`` the env is not batch-locked (one instance steps any batch
shape: the planners' mode). TorchRL's transforms that build entries from the specs (``RewardSum``) and
collectors need the batch in the specs: ``LatentPlanningEnv(ddn, T, batch_size=[N], reset_source=...)``
is an env of ``N`` parallel episodes, reset, partially reset and collected like any batched TorchRL
env. ``StepCounter`` on top counts the same ``step_count`` entry the same way (its ``max_steps`` adds
truncation; the env still ends every episode at ``horizon``).

To run P as a policy, add its recurrent state to the env with a primer. ``ActionPrior``'s own
``make_tensordict_primer()`` (also reachable as :func:`recurrent_state_primer`) makes zeros of the
batch shape of each reset, so batched resets of this batch-size-() env work:

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.envs.utils import check_env_specs
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> env = LatentPlanningEnv(ddn, horizon=3)
    >>> check_env_specs(LatentPlanningEnv(ddn, horizon=3, reset_source="normal"))
    >>> policy = ddn.action_prior_module(action_key="action")
    >>> penv = TransformedEnv(env, recurrent_state_primer(policy))
    >>> start = TensorDict({"observation": torch.randn(4, 16), "goal_observation": torch.randn(4, 16)}, [4])
    >>> rollout = penv.rollout(3, policy, tensordict=penv.reset(env.encode_queries(start)), auto_reset=False)
    >>> rollout.shape, rollout["next", "done"][:, -1].all().item()
    (torch.Size([4, 3]), True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from ddn_rl.envs.score import PlanScore, plan_score
from ddn_rl.envs.sources import NormalQueries, as_query_source
from ddn_rl.utils.finite import all_finite

__all__ = [
    "ACTION_MODES", "LatentPlanningEnv", "REWARDS", "RELAXATIONS", "all_finite", "squared_distance",
    "recurrent_state_primer", "LatentEnvInputError",
]

#: the reward functions :class:`LatentPlanningEnv` offers
REWARDS = ("neg_sq_dist", "neg_dist", "success_bonus", "plan_score")
#: the action forms of :class:`LatentPlanningEnv` (``action_mode=``) and the relaxations of ``"logits"``
ACTION_MODES = ("categorical", "one_hot", "logits")
RELAXATIONS = ("soft", "argmax")


class LatentEnvInputError(ValueError):
    """A reset input the latent env cannot use (wrong width, NaN, missing goal...)."""


def squared_distance(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``||state - goal||²`` over the last dimension (broadcasting), the planners' ranking distance.

    Examples:
        >>> squared_distance(torch.tensor([[3.0, 4.0]]), torch.zeros(2)).tolist()
        [25.0]
    """
    return torch.linalg.vector_norm(state - goal, dim=-1).square()


def recurrent_state_primer(action_prior):
    """The ``TensorDictPrimer`` for P's recurrent state (``action_prior.make_tensordict_primer()``).

    ``action_prior`` is an :class:`~ddn_rl.modules.ActionPrior` (``ddn.action_prior_module()``); its
    primer makes zeros for the shape of each reset, so batched resets of this env work.
    """
    return action_prior.make_tensordict_primer()


class _IdentityWorldModel(TensorDictModuleBase):
    """The world model of a model without T: ``("next", "state") = state``."""

    def __init__(self, state_key="state", next_state_key=("next", "state")):
        super().__init__()
        self.in_keys = [state_key]
        self.out_keys = [next_state_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]))
        return tensordict


def check_features(name: str, value: torch.Tensor, width: int, what: str) -> None:
    """Raise :class:`LatentEnvInputError` unless ``value`` is finite with last dimension ``width``."""
    if value.ndim == 0 or value.shape[-1] != width:
        got = "a scalar" if value.ndim == 0 else f"width {value.shape[-1]}"
        raise LatentEnvInputError(f"{name} has {got}, but the model was built for {what} width {width}")
    if not value.is_floating_point():
        raise LatentEnvInputError(f"{name} must be floating point, got {value.dtype}")
    if not all_finite(value):
        raise LatentEnvInputError(f"{name} contains NaN or inf values")


class LatentPlanningEnv(ModelBasedEnvBase):
    """DDN's latent space as a TorchRL env: T is the world model, the goal latent is observed.

    Args:
        ddn: a :class:`~ddn_rl.modules.DualDynamicsNetwork` (f encodes resets, T steps).
        horizon: number of steps after which the episode is done (``T`` of the planning task).
        reward: one of :data:`REWARDS`.
        success_threshold: squared distance under which ``"success_bonus"`` pays the bonus
            (default 1e-5, the paper's ε).
        success_bonus: the bonus of ``"success_bonus"``.
        plan_score: the :class:`~ddn_rl.envs.score.PlanScore` of ``reward="plan_score"`` (default: the
            distance score; ``planner.plan_score`` for a planner's).
        device: device of the specs and outputs (default: the device of the model's parameters).
        reset_source: where a reset without start and goal draws them: a dataset split, a TensorDict
            of queries, ``"normal"`` or a :class:`~ddn_rl.envs.sources.QuerySource` (default None:
            such a reset raises).
        action_mode: one of :data:`ACTION_MODES`; ``relaxation``: one of :data:`RELAXATIONS` (``"logits"`` only).
        batch_size: ``()`` (default, not batch-locked) or ``[N]``: ``N`` parallel episodes in the specs.
        seed: seed of the reset source's draws (default: drawn from torch's global generator);
            ``env.set_seed`` reseeds it.

    The keys and semantics are in the module docstring.
    """

    def __init__(
        self,
        ddn,
        horizon: int,
        reward: str = "neg_sq_dist",
        success_threshold: float = 1e-5,
        success_bonus: float = 1.0,
        device=None,
        *,
        reset_source=None,
        action_mode: str = "categorical",
        relaxation: str = "soft",
        batch_size=(),
        seed: int | None = None,
        plan_score: PlanScore | None = None,
    ):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode: {action_mode!r} is not one of {list(ACTION_MODES)}")
        if relaxation not in RELAXATIONS:
            raise ValueError(f"relaxation: {relaxation!r} is not one of {list(RELAXATIONS)}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if reward not in REWARDS:
            raise ValueError(f"reward: {reward!r} is not one of {list(REWARDS)}")
        if not success_threshold >= 0:
            raise ValueError(f"success_threshold must be >= 0, got {success_threshold!r}")
        if plan_score is not None and reward != "plan_score":
            raise ValueError(f"plan_score= is the score of reward='plan_score', but the reward is {reward!r}")
        if reward == "plan_score":
            plan_score = PlanScore() if plan_score is None else plan_score
            if not isinstance(plan_score, PlanScore):
                raise ValueError(f"plan_score must be a ddn_rl.envs.score.PlanScore, got {type(plan_score).__name__}")
            if plan_score.uses_log_prior and ddn.conjugate_dynamics is None:
                raise ValueError(f"{plan_score!r} needs P's log-probabilities, but the model has no action prior (w/o P)")
            if plan_score.mode == "no_t" and ddn.forward_dynamics is not None:
                raise ValueError("a mode='no_t' plan score assumes the state never moves, but this env steps the "
                                 "model's forward dynamics T: build it from a model without T")
        if device is None:
            device = next(ddn.parameters()).device
        world_model = ddn.world_model_module() if ddn.forward_dynamics is not None else _IdentityWorldModel()
        super().__init__(world_model, device=device, batch_size=torch.Size(batch_size))
        self.ddn = ddn
        self.action_mode = action_mode
        self.relaxation = relaxation
        self.reset_source = as_query_source(reset_source, ddn.latent_dim)
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(int(torch.randint(0, 2**62, ())) if seed is None else int(seed))
        self.horizon = int(horizon)
        self.reward_type = reward
        self.success_threshold = float(success_threshold)
        self.success_bonus = float(success_bonus)
        self.plan_score = plan_score
        latent, actions = ddn.latent_dim, ddn.num_actions
        observation_spec = Composite(
            state=Unbounded(shape=(latent,), dtype=torch.float32, device=self.device),
            goal_state=Unbounded(shape=(latent,), dtype=torch.float32, device=self.device),
            prev_action=Categorical(actions + 1, shape=(), dtype=torch.int64, device=self.device),
            step_count=Bounded(0, self.horizon, shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
            device=self.device,
        )
        if self._steps_prior:  # P's recurrent state for the score's log P term
            prior = ddn.conjugate_dynamics
            observation_spec["score_hidden"] = Unbounded(
                shape=(prior.num_layers, prior.hidden_size), dtype=torch.float32, device=self.device
            )
        done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )
        if action_mode == "categorical":
            action_spec = Categorical(actions, shape=(), dtype=torch.int64, device=self.device)
        elif action_mode == "one_hot":
            action_spec = OneHot(actions, device=self.device)
        else:
            action_spec = Unbounded(shape=(actions,), dtype=torch.float32, device=self.device)
        batch = tuple(self.batch_size)

        def batched(spec):  # the specs of N parallel episodes (batch_size=[N]), or as they are
            return spec.expand(*batch, *spec.shape) if batch else spec

        self.observation_spec = batched(observation_spec)
        # the same entries are the env's state: what reset and step read (TransformedEnv passes only these on)
        self.state_spec = self.observation_spec.clone()
        self.action_spec = batched(action_spec)
        self.reward_spec = batched(Unbounded(shape=(1,), dtype=torch.float32, device=self.device))
        self.done_spec = batched(done_spec)

    # tensor-level pieces, shared with the planners ---------------------------------------------
    @property
    def _steps_prior(self) -> bool:
        return self.plan_score is not None and self.plan_score.uses_log_prior

    def reward_from_distance(self, sq_dist: torch.Tensor) -> torch.Tensor:
        """The configured reward for squared distances ``||x - x_g||²`` (any shape).

        ``neg_sq_dist`` is the planners' plan score (:func:`~ddn_rl.envs.score.plan_score`, ``w = 1``,
        ``λ = 0``) of the partial plan after the step; ``success_bonus`` adds its bonus to that score.
        ``plan_score`` is not a function of the distance after the step alone (:meth:`step_reward`).
        """
        if self.reward_type == "plan_score":
            raise ValueError("reward='plan_score' depends on the step and on P: use step_reward")
        if self.reward_type == "neg_dist":
            return -sq_dist.clamp_min(0).sqrt()
        score = plan_score(sq_dist)
        if self.reward_type == "neg_sq_dist":
            return score
        return score + self.success_bonus * (sq_dist < self.success_threshold).to(sq_dist.dtype)

    def step_reward(self, tensordict: TensorDictBase, next_state: torch.Tensor, action: torch.Tensor):
        """The reward of a step from ``tensordict`` (the env's state entries) to ``next_state`` with
        ``action``, and P's next ``score_hidden`` (None unless the plan score reads P)."""
        goal = tensordict.get("goal_state")
        sq_after = squared_distance(next_state, goal)
        if self.reward_type != "plan_score":
            return self.reward_from_distance(sq_after), None
        state, batch = tensordict.get("state"), tensordict.batch_size
        log_prior, hidden = None, None
        if self._steps_prior:
            logits, hidden = self.ddn.propose(state, tensordict.get("prev_action"), goal, tensordict.get("score_hidden"))
            ids = self.action_ids(action).unsqueeze(-1)
            log_prior = torch.log_softmax(logits, dim=-1).gather(-1, ids).squeeze(-1)
        steps = tensordict.get("step_count").reshape(batch)
        reward = self.plan_score.gain(squared_distance(state, goal), sq_after, log_prior, steps, self.horizon)
        return reward, hidden

    def action_ids(self, action: torch.Tensor) -> torch.Tensor:
        """The action ids ``[...]`` of actions of this env's ``action_mode`` (the argmax of a vector action).

        Examples:
            >>> import torch
            >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
            >>> ddn = DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
            >>> LatentPlanningEnv(ddn, 2, action_mode="logits").action_ids(torch.tensor([[0.1, 2.0, -1, 0, 0]])).tolist()
            [1]
        """
        if self.action_mode == "categorical":
            return action.to(torch.int64)
        if action.dtype == torch.bool:
            action = action.to(torch.uint8)
        return action.argmax(-1)

    def model_action(self, action: torch.Tensor) -> torch.Tensor:
        """What T is stepped with: ids, or the softmax probabilities of ``"logits"`` with ``relaxation="soft"``
        (their expected embedding, see :func:`~ddn_rl.modules.embed_actions`)."""
        if self.action_mode == "logits" and self.relaxation == "soft":
            return torch.softmax(action.to(torch.float32), dim=-1)
        return self.action_ids(action)

    def _set_seed(self, seed: int | None) -> None:
        """Seeds the reset source's draws."""
        self._generator.manual_seed(int(torch.randint(0, 2**62, ())) if seed is None else int(seed))

    def encode_queries(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``observation`` / ``goal_observation`` -> a new tensordict with ``state`` / ``goal_state`` (f).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
            >>> env = LatentPlanningEnv(DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8)), 2)
            >>> q = env.encode_queries(TensorDict({"observation": torch.randn(3, 16), "goal_observation": torch.randn(3, 16)}, [3]))
            >>> sorted(q.keys()), q["state"].shape
            (['goal_state', 'state'], torch.Size([3, 8]))
        """
        out = {}
        for latent_key, observation_key in (("state", "observation"), ("goal_state", "goal_observation")):
            value = self._latent(tensordict, latent_key, observation_key, tensordict.batch_size)
            if value is None:
                raise LatentEnvInputError(f"encode_queries: neither {latent_key!r} nor {observation_key!r} is given")
            out[latent_key] = value
        return TensorDict(out, batch_size=tensordict.batch_size, device=self.device)

    # EnvBase -------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        # a `_reset` mask (a rollout or collector past `done`, or a partial reset): the episodes it marks
        # restart from fresh queries (TorchRL keeps the others), whatever the running state entries say
        automatic = tensordict is not None and "_reset" in tensordict.keys()
        inputs = None if automatic else tensordict
        state = self._latent(inputs, "state", "observation", batch)
        goal = self._latent(inputs, "goal_state", "goal_observation", batch)
        if state is None and goal is None:
            state, goal = self._draw_queries(batch, automatic)
        elif state is None or goal is None:
            missing = "start (state or observation)" if state is None else "goal (goal_state or goal_observation)"
            raise LatentEnvInputError(f"reset: the {missing} is missing; give both start and goal, or neither")
        prev = None if inputs is None else inputs.get("prev_action", None)
        if prev is None:
            prev = torch.full(batch, self.ddn.start_token, dtype=torch.int64, device=self.device)
        steps = None if inputs is None else inputs.get("step_count", None)
        if steps is None:
            steps = torch.zeros(batch, dtype=torch.int64, device=self.device)
        steps = steps.reshape(*batch, 1)
        done = steps >= self.horizon
        out = TensorDict(
            {
                "state": state,
                "goal_state": goal,
                "prev_action": prev.to(device=self.device, dtype=torch.int64),
                "step_count": steps.to(device=self.device, dtype=torch.int64),
                "done": done,
                "terminated": done.clone(),
                "truncated": done.clone(),
            },
            batch_size=batch,
            device=self.device,
        )
        if self._steps_prior:
            hidden = None if inputs is None else inputs.get("score_hidden", None)
            if hidden is None:
                hidden = self.ddn.conjugate_dynamics.initial_hidden(batch, device=self.device)
            out.set("score_hidden", hidden.to(self.device))
        return out

    def _draw_queries(self, batch: torch.Size, automatic: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Start and goal latents ``[*batch, L]`` of queries drawn from the reset source.

        Without a source, an automatic reset (``_reset`` set: a rollout or collector going on past
        ``done``) restarts from ``N(0, I)`` latents: TorchRL's MPC planners roll out past the horizon
        and mask what comes after ``done``. Any other reset raises.
        """
        source = self.reset_source
        if source is None and automatic:
            source = NormalQueries(self.ddn.latent_dim)
        if source is None:
            raise LatentEnvInputError(
                "reset: no start and goal (state/goal_state or observation/goal_observation) were given and the env "
                "has no reset_source. Through a TransformedEnv only the env's state entries reach its reset: give "
                "latents there (env.encode_queries(td)). Or build the env with reset_source=<a dataset split, a "
                "TensorDict of queries, or 'normal' for N(0, I) latents>"
            )
        n = batch.numel()
        queries = source.sample(n, self._generator)
        state = self._latent(queries, "state", "observation", queries.batch_size)
        goal = self._latent(queries, "goal_state", "goal_observation", queries.batch_size)
        latent = self.ddn.latent_dim
        return state.reshape(*batch, latent), goal.reshape(*batch, latent)

    def _latent(self, tensordict, latent_key, observation_key, batch):
        if tensordict is None:
            return None
        value = tensordict.get(latent_key, None)
        if value is not None:
            check_features(latent_key, value, self.ddn.latent_dim, "latent")
            return value.to(self.device)
        value = tensordict.get(observation_key, None)
        if value is None:
            return None
        check_features(observation_key, value, self.ddn.obs_dim, "observation")
        with torch.no_grad():
            return self.ddn.encode(value.to(self.device))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select("state", "action").copy()
        action = inputs.get("action")
        inputs.set("action", self.model_action(action))
        next_state = self.world_model(inputs).get(("next", "state"))
        goal = tensordict.get("goal_state")
        steps = tensordict.get("step_count").reshape(*tensordict.batch_size, 1) + 1
        reward, hidden = self.step_reward(tensordict, next_state, action)
        reward = reward.unsqueeze(-1)
        done = steps >= self.horizon
        out = TensorDict(
            {
                "state": next_state,
                "goal_state": goal,
                "prev_action": self.action_ids(action),
                "step_count": steps,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
                "truncated": done.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )
        if hidden is not None:
            out.set("score_hidden", hidden)
        return out
