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
``step_count``     ``[]``      the number of steps taken, int64
=================  ==========  ========================================================

The action is an int64 id in ``[0, A)`` (a ``Categorical`` spec). A step sets
``state <- T(state, g(action))`` (the mean prediction), ``prev_action <- action``, increments
``step_count`` and gives the reward (``reward=``):

- ``"neg_sq_dist"`` (default): ``-||x_{t+1} - x_g||²``, the score DDN's planner ranks beams by;
- ``"neg_dist"``: ``-||x_{t+1} - x_g||``;
- ``"success_bonus"``: ``-||x_{t+1} - x_g||² + success_bonus · [||x_{t+1} - x_g||² < success_threshold]``.

``done`` (= ``terminated`` = ``truncated``, as in the offline windows) is set once ``step_count``
reaches ``horizon``. A model without forward dynamics (the "w/o T" ablation) gets an identity world
model: the state never moves, the assumption that ablation plans under.

Reset: pass a tensordict with start and goal as observations (``observation``,
``goal_observation``: encoded with f) or as latents (``state``, ``goal_state``); optionally
``prev_action`` and ``step_count``. With no tensordict (or neither form), ``x`` and ``x_g`` are drawn
from a standard normal — handy for spec checks and random exploration. As everywhere in TorchRL, the
other entries of the tensordict passed to ``reset`` stay in its output. A ``TransformedEnv`` hands
only the state entries (the four above) to the base env's reset, so through transforms give latents:
:meth:`LatentPlanningEnv.encode_queries` turns observations into them.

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
    >>> check_env_specs(env)
    >>> policy = ddn.action_prior_module(action_key="action")
    >>> penv = TransformedEnv(env, recurrent_state_primer(policy))
    >>> start = TensorDict({"observation": torch.randn(4, 16), "goal_observation": torch.randn(4, 16)}, [4])
    >>> rollout = penv.rollout(3, policy, tensordict=penv.reset(env.encode_queries(start)), auto_reset=False)
    >>> rollout.shape, rollout["next", "done"][:, -1].all().item()
    (torch.Size([4, 3]), True)
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

__all__ = ["LatentPlanningEnv", "REWARDS", "all_finite", "squared_distance", "recurrent_state_primer", "LatentEnvInputError"]

#: the reward functions :class:`LatentPlanningEnv` offers
REWARDS = ("neg_sq_dist", "neg_dist", "success_bonus")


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


def all_finite(value: torch.Tensor) -> bool:
    """True when ``value`` has no NaN or inf (one min/max pass: NaN propagates through both).

    Examples:
        >>> all_finite(torch.tensor([1.0, 2.0])), all_finite(torch.tensor([1.0, float("nan")]))
        (True, False)
    """
    if value.numel() == 0:
        return True
    low, high = torch.aminmax(value.detach())
    return math.isfinite(float(low)) and math.isfinite(float(high))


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
        device: device of the specs and outputs (default: the device of the model's parameters).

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
    ):
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if reward not in REWARDS:
            raise ValueError(f"reward: {reward!r} is not one of {list(REWARDS)}")
        if not success_threshold >= 0:
            raise ValueError(f"success_threshold must be >= 0, got {success_threshold!r}")
        if device is None:
            device = next(ddn.parameters()).device
        world_model = ddn.world_model_module() if ddn.forward_dynamics is not None else _IdentityWorldModel()
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        self.ddn = ddn
        self.horizon = int(horizon)
        self.reward_type = reward
        self.success_threshold = float(success_threshold)
        self.success_bonus = float(success_bonus)
        latent, actions = ddn.latent_dim, ddn.num_actions
        self.observation_spec = Composite(
            state=Unbounded(shape=(latent,), dtype=torch.float32, device=self.device),
            goal_state=Unbounded(shape=(latent,), dtype=torch.float32, device=self.device),
            prev_action=Categorical(actions + 1, shape=(), dtype=torch.int64, device=self.device),
            step_count=Bounded(0, self.horizon, shape=(), dtype=torch.int64, device=self.device),
            shape=(),
            device=self.device,
        )
        # the same entries are the env's state: what reset and step read (TransformedEnv passes only these on)
        self.state_spec = self.observation_spec.clone()
        self.action_spec = Categorical(actions, shape=(), dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )

    # tensor-level pieces, shared with the planners ---------------------------------------------
    def reward_from_distance(self, sq_dist: torch.Tensor) -> torch.Tensor:
        """The configured reward for squared distances ``||x - x_g||²`` (any shape)."""
        if self.reward_type == "neg_sq_dist":
            return -sq_dist
        if self.reward_type == "neg_dist":
            return -sq_dist.clamp_min(0).sqrt()
        return -sq_dist + self.success_bonus * (sq_dist < self.success_threshold).to(sq_dist.dtype)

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
        latent = self.ddn.latent_dim
        state = self._latent(tensordict, "state", "observation", batch)
        goal = self._latent(tensordict, "goal_state", "goal_observation", batch)
        if state is None and goal is None:
            state = torch.randn(*batch, latent, device=self.device)
            goal = torch.randn(*batch, latent, device=self.device)
        elif state is None or goal is None:
            missing = "start (state or observation)" if state is None else "goal (goal_state or goal_observation)"
            raise LatentEnvInputError(f"reset: the {missing} is missing; give both start and goal, or neither")
        prev = None if tensordict is None else tensordict.get("prev_action", None)
        if prev is None:
            prev = torch.full(batch, self.ddn.start_token, dtype=torch.int64, device=self.device)
        steps = None if tensordict is None else tensordict.get("step_count", None)
        if steps is None:
            steps = torch.zeros(batch, dtype=torch.int64, device=self.device)
        done = (steps >= self.horizon).reshape(*batch, 1)
        return TensorDict(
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
        next_state = self.world_model(inputs).get(("next", "state"))
        goal = tensordict.get("goal_state")
        steps = tensordict.get("step_count") + 1
        reward = self.reward_from_distance(squared_distance(next_state, goal)).unsqueeze(-1)
        done = (steps >= self.horizon).unsqueeze(-1)
        return TensorDict(
            {
                "state": next_state,
                "goal_state": goal,
                "prev_action": tensordict.get("action").to(torch.int64),
                "step_count": steps,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
                "truncated": done.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )
