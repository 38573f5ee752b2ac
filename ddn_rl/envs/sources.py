"""Where :class:`~ddn_rl.envs.LatentPlanningEnv` draws the start and goal of a reset that gives none.

A reset that brings no start and goal (a collector's, ``env.reset()``, any reset through a
``TransformedEnv``, which hands the base env only its state entries) draws ``n`` queries from the
env's ``reset_source``:

- :class:`DatasetQueries`: the start and goal observations of windows of a dataset split
  (:class:`~ddn_rl.data.CrossTaskPlanning`, :class:`~ddn_rl.training.synthetic.SyntheticWindows`, or
  anything with ``num_windows`` and ``get_windows(ids)``), uniformly over windows; the env encodes
  them with f at each reset, so a DDN that is still training is always read as it is now;
- :class:`TensorQueries`: the rows of a ``[N]`` TensorDict of queries (``observation`` /
  ``goal_observation``, or latents ``state`` / ``goal_state``), uniformly;
- :class:`NormalQueries` (``reset_source="normal"``): ``x, x_g ~ N(0, I)`` latents. They are nothing
  like encoded data (norm about ``sqrt(L)``: 11.3 at ``L = 128``, against 1.84 for f of the
  stand-in features), so this is for spec checks and smoke tests only.

Examples:
    >>> import torch
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> source = as_query_source(SyntheticWindows(num_windows=10, horizon=3, obs_dim=6, num_actions=4))
    >>> q = source.sample(5, torch.Generator().manual_seed(0))
    >>> q.batch_size, q["observation"].shape, q["goal_observation"].shape
    (torch.Size([5]), torch.Size([5, 6]), torch.Size([5, 6]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["DatasetQueries", "NormalQueries", "QuerySource", "TensorQueries", "as_query_source"]


class QuerySource:
    """Draws reset queries: ``sample(n, generator) -> TensorDict [n]`` (see the module doc)."""

    def sample(self, n: int, generator: torch.Generator | None = None) -> TensorDictBase:
        raise NotImplementedError

    def __len__(self) -> int:
        raise NotImplementedError


class NormalQueries(QuerySource):
    """``state, goal_state ~ N(0, I)`` of width ``latent_dim`` (spec checks and smoke tests only)."""

    def __init__(self, latent_dim: int):
        self.latent_dim = int(latent_dim)

    def sample(self, n, generator=None):
        device = generator.device if generator is not None else torch.device("cpu")
        draw = torch.randn(2, n, self.latent_dim, generator=generator, device=device)
        return TensorDict({"state": draw[0], "goal_state": draw[1]}, [n], device=device)

    def __len__(self):
        return 0

    def __repr__(self):
        return f"NormalQueries(latent_dim={self.latent_dim})"


class TensorQueries(QuerySource):
    """Rows of a ``[N]`` TensorDict of queries, drawn uniformly with replacement."""

    def __init__(self, queries: TensorDictBase):
        if queries.batch_dims != 1 or queries.shape[0] == 0:
            raise ValueError(f"reset_source: a TensorDict of queries must have one non-empty batch dimension, "
                             f"got batch size {tuple(queries.batch_size)}")
        keys = set(queries.keys(True, True))
        if not ({"observation", "goal_observation"} <= keys or {"state", "goal_state"} <= keys):
            raise ValueError("reset_source: the queries need observation and goal_observation (or state and goal_state)")
        latent = {"state", "goal_state"} <= keys
        self.queries = queries.select(*(("state", "goal_state") if latent else ("observation", "goal_observation")))

    def sample(self, n, generator=None):
        idx = torch.randint(0, len(self), (n,), generator=generator, device=generator.device if generator is not None else "cpu")
        return self.queries[idx.to(self.queries.device)]

    def __len__(self):
        return int(self.queries.shape[0])

    def __repr__(self):
        return f"TensorQueries({len(self)} queries)"


class DatasetQueries(QuerySource):
    """The start (``observation[:, 0]``) and goal of uniformly drawn windows of a dataset split."""

    def __init__(self, dataset):
        if not hasattr(dataset, "get_windows") or not hasattr(dataset, "num_windows"):
            raise TypeError(f"reset_source: {type(dataset).__name__} has no get_windows/num_windows; give a "
                            "CrossTaskPlanning split, SyntheticWindows, or a TensorDict of queries")
        if int(dataset.num_windows) < 1:
            raise ValueError("reset_source: the dataset has no windows")
        self.dataset = dataset

    def sample(self, n, generator=None):
        windows = torch.randint(0, len(self), (n,), generator=generator, device=generator.device if generator is not None else "cpu")
        batch = self.dataset.get_windows(windows.cpu())
        return TensorDict({"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]}, [n])

    def __len__(self):
        return int(self.dataset.num_windows)

    def __repr__(self):
        return f"DatasetQueries({type(self.dataset).__name__}, {len(self)} windows)"


def as_query_source(source, latent_dim: int | None = None) -> QuerySource | None:
    """``None``, ``"normal"``, a :class:`QuerySource`, a TensorDict of queries or a dataset -> a source."""
    if source is None or isinstance(source, QuerySource):
        return source
    if isinstance(source, str):
        if source != "normal":
            raise ValueError(f"reset_source: {source!r} is not 'normal', a dataset, a TensorDict or a QuerySource")
        if latent_dim is None:
            raise ValueError("reset_source='normal' needs the latent width")
        return NormalQueries(latent_dim)
    if isinstance(source, TensorDictBase):
        return TensorQueries(source)
    return DatasetQueries(source)
