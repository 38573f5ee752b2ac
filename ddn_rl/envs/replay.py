"""A TorchRL environment that replays held-out planning windows: closed-loop evaluation on real videos.

:class:`WindowReplayEnv` holds ``N`` windows of ``T`` steps (a ``[N, T]`` window batch, docs/architecture.md)
and plays them as ``N`` parallel episodes (``batch_size=[N]``). The agent is an assistant watching someone
carry out the procedure: at each step it names the action it expects, then the person does the *true* step
of the video and the assistant sees the world again.

- **reset**: step 0 of every window: ``observation`` = the window's start observation,
  ``goal_observation`` = its goal, ``prev_action`` = ``A`` (the start token), ``step_count = 0``,
  ``horizon = T``, ``action_correct = False``. A partial reset (``_reset`` mask) restarts the marked windows.
- **step** with ``action [N]`` (int64 in ``[0, A)``) at step ``k``: the video's true step ``a_k`` happens
  whatever the agent said, so ``observation`` becomes the observation after it
  (``("next", "observation")[:, k]``, the video's next clip), ``prev_action`` becomes ``a_k``, and
  ``action_correct`` says whether the agent's action was ``a_k`` (also the ``reward``, 1.0 or 0.0).
  ``done`` (= ``terminated``) once ``step_count`` reaches ``horizon``.

A planner that replans from each new observation over the steps left (``horizon − step_count``) is
receding-horizon control (MPC) on real data; :class:`~ddn_rl.planners.replanning.ReplanningPolicy` makes
one out of any planning system, so ``env.rollout(T, policy=ReplanningPolicy(system))`` evaluates it (for
a system with P, on ``TransformedEnv(env, recurrent_state_primer_for(system))``, which carries P's state
from step to step: :mod:`ddn_rl.evaluation.closed_loop`).
The episode's return is the number of steps it got right; it got the whole sequence right when the
return is ``T``. Nothing is random: a reset always replays the same windows.

Examples:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> windows = SyntheticWindows(num_windows=4, horizon=3, obs_dim=6, num_actions=5).get_windows(torch.arange(4))
    >>> env = WindowReplayEnv(windows, num_actions=5)
    >>> check_env_specs(env)
    >>> oracle = lambda td: td.set("action", windows["action"][torch.arange(4), td["step_count"].squeeze(-1)])
    >>> rollout = env.rollout(3, policy=oracle)
    >>> rollout.shape, rollout["next", "reward"].sum(1).squeeze(-1).tolist()
    (torch.Size([4, 3]), [3.0, 3.0, 3.0, 3.0])
    >>> torch.equal(rollout["next", "observation"][:, -1], windows["goal_observation"][:, 0])  # the last step reaches the goal
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["ReplayInputError", "WindowReplayEnv"]

#: the entries of a window batch the env replays
WINDOW_KEYS = ("observation", ("next", "observation"), "goal_observation", "action")


class ReplayInputError(ValueError):
    """Windows or actions the replay env cannot use (missing entries, wrong shapes, out-of-range ids)."""


class WindowReplayEnv(EnvBase):
    """``N`` held-out windows replayed step by step (module docstring).

    Args:
        windows: a ``[N, T]`` window batch with ``observation``, ``("next", "observation")``,
            ``goal_observation`` and ``action`` (e.g. ``dataset.get_windows(ids)`` or one batch of
            ``dataset.iter_windows``).
        num_actions: ``A``, the size of the action vocabulary (``dataset.num_actions``).
        device: device of the specs and outputs (default: the windows').
    """

    batch_locked = True

    def __init__(self, windows: TensorDictBase, num_actions: int, device=None):
        if not isinstance(windows, TensorDictBase) or windows.batch_dims != 2:
            shape = tuple(windows.batch_size) if isinstance(windows, TensorDictBase) else type(windows).__name__
            raise ReplayInputError(f"windows must be a [N, T] window batch, got {shape}")
        missing = [key for key in WINDOW_KEYS if key not in windows.keys(True)]
        if missing:
            raise ReplayInputError(f"windows lack {missing}; a window batch has {list(WINDOW_KEYS)}")
        n, horizon = windows.batch_size
        if n == 0 or horizon == 0:
            raise ReplayInputError(f"windows must hold at least one step of one window, got batch size {(n, horizon)}")
        if isinstance(num_actions, bool) or not isinstance(num_actions, int) or num_actions < 1:
            raise ReplayInputError(f"num_actions must be an integer >= 1, got {num_actions!r}")
        action = windows["action"]
        if action.is_floating_point() or int(action.min()) < 0 or int(action.max()) >= num_actions:
            raise ReplayInputError(f"windows' actions must be integer ids in [0, {num_actions})")
        device = windows.device if device is None else device
        if device is None:
            device = windows["observation"].device
        super().__init__(device=device, batch_size=torch.Size([n]))
        self.windows = windows.select(*WINDOW_KEYS).to(self.device)
        self.num_actions = num_actions
        self.horizon = int(horizon)
        dim = windows["observation"].shape[-1]
        self.obs_dim = int(dim)
        batch = (n,)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*batch, dim), dtype=torch.float32, device=self.device),
            goal_observation=Unbounded(shape=(*batch, dim), dtype=torch.float32, device=self.device),
            prev_action=Categorical(num_actions + 1, shape=batch, dtype=torch.int64, device=self.device),
            step_count=Bounded(0, self.horizon, shape=(*batch, 1), dtype=torch.int64, device=self.device),
            horizon=Bounded(1, self.horizon, shape=(*batch, 1), dtype=torch.int64, device=self.device),
            action_correct=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            shape=batch,
            device=self.device,
        )
        self.action_spec = Categorical(num_actions, shape=batch, dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device),
            shape=batch,
            device=self.device,
        )

    @classmethod
    def from_dataset(cls, dataset, windows=None, device=None) -> "WindowReplayEnv":
        """The env of the windows with ids ``windows`` of ``dataset`` (default: all of them)."""
        ids = torch.arange(int(dataset.num_windows)) if windows is None else torch.as_tensor(windows, dtype=torch.int64).reshape(-1)
        return cls(dataset.get_windows(ids), int(dataset.num_actions), device=device)

    def _set_seed(self, seed: int | None) -> None:
        """Nothing is random: the env replays the same windows."""

    def _observe(self, steps: torch.Tensor) -> dict:
        """The observation entries after ``steps [N]`` steps (0: the start)."""
        rows = torch.arange(self.batch_size[0], device=self.device)
        before = (steps - 1).clamp_min(0)
        after = self.windows["next", "observation"][rows, before]
        observation = torch.where((steps > 0)[:, None], after, self.windows["observation"][:, 0])
        prev = torch.where(steps > 0, self.windows["action"][rows, before], torch.full_like(steps, self.num_actions))
        done = (steps >= self.horizon)[:, None]
        return {
            "observation": observation,
            "goal_observation": self.windows["goal_observation"][:, 0],
            "prev_action": prev,
            "step_count": steps[:, None],
            "horizon": torch.full_like(steps, self.horizon)[:, None],
            "done": done,
            "terminated": done.clone(),
            "truncated": torch.zeros_like(done),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        steps = torch.zeros(self.batch_size, dtype=torch.int64, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys() and "step_count" in tensordict.keys():
            keep = ~tensordict.get("_reset").reshape(-1).to(self.device)
            steps = torch.where(keep, tensordict.get("step_count").reshape(-1).to(self.device), steps)
        out = self._observe(steps)
        out["action_correct"] = torch.zeros_like(out["done"])
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != self.batch_size or action.is_floating_point():
            raise ReplayInputError(f"action must be integer ids of shape {tuple(self.batch_size)}, got {tuple(action.shape)} ({action.dtype})")
        steps = tensordict.get("step_count").reshape(-1).to(self.device)
        if bool((steps >= self.horizon).any()):
            raise ReplayInputError("step past the end of a window: reset the episodes that are done")
        rows = torch.arange(self.batch_size[0], device=self.device)
        correct = (action.to(self.device) == self.windows["action"][rows, steps])[:, None]
        out = self._observe(steps + 1)
        out["action_correct"] = correct
        out["reward"] = correct.to(torch.float32)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)
