"""The Retrieval-Based baseline (RB): copy the plan of the nearest training window.

``fit(dataset)`` indexes every training window once: its start and goal observation, its actions and
its walkthrough clips. Features are standardised per dimension with the training statistics (so no
feature block dominates by scale), in the same observation space every model sees.

- ``plan``: the query key is ``[start, goal]`` (concatenated, standardised); the neighbour is the
  training window with the smallest distance (``model.distance``: ``l2``, squared Euclidean, the default;
  or ``cosine``); its actions are the plan. ``plan_score`` is minus the distance. Ties go to the
  first-indexed window. A shorter horizon ``h`` (``td["horizon"]``, closed-loop replanning) is planned
  from the last ``h`` steps of the training windows: the key of a window is then the clip before those
  steps and its goal, and the plan is its last ``h`` actions (needs ``walkthrough_index``). Distances are computed as one matrix per chunk of ``model.chunk_size`` index
  rows, so memory stays ``O(B · chunk_size)``. The plans of the ``model.num_plans`` nearest windows
  (nearest first) are ``plans`` [B, K, h], with ``plans_score`` minus their distances and
  ``plans_weight`` 1/K each: the K-nearest-neighbour plan distribution of the probabilistic metrics.
- ``order``: the nearest training window by its first and last clip (the walkthrough's fixed ends);
  the query's middle clips are then put in the order of the neighbour's middle clips they resemble
  most: the assignment of query clips to the neighbour's positions with the smallest total squared
  distance (exact over all ``(N-2)!`` assignments up to ``model.max_exact_clips`` middle clips, greedy
  beyond).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> obs = torch.eye(4)  # four training windows of horizon 2, window i starts at e_i
    >>> batch = TensorDict({"observation": obs[:, None].expand(4, 2, 4), "goal_observation": -obs[:, None].expand(4, 2, 4),
    ...     "action": torch.tensor([[0, 1], [1, 2], [2, 0], [1, 1]]), ("next", "observation"): obs[:, None].expand(4, 2, 4)}, [4, 2])
    >>> class Windows:
    ...     def iter_windows(self, batch_size):
    ...         yield batch
    >>> rb = RetrievalSystem(obs_dim=4, num_actions=3, horizon=2, config={"standardize": False})
    >>> rb.fit(Windows())
    >>> q = TensorDict({"observation": obs[[2, 0]] + 0.1, "goal_observation": -obs[[2, 0]]}, [2])
    >>> rb.plan(q)["plan"].tolist()
    [[2, 0], [0, 1]]
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass

import torch

from ddn_rl.baselines.common import (
    FeatureStandardizer,
    check_clips,
    planning_horizon,
    require_choice,
    require_positive,
    resolve_config,
    window_clips,
)
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["RetrievalSystem", "nearest_neighbours", "best_assignment"]

log = logging.getLogger(__name__)


def nearest_neighbours(
    query: torch.Tensor, keys: torch.Tensor, distance: str = "l2", chunk_size: int = 4096, k: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index and distance of each query row's nearest key row: ``query [B, K]``, ``keys [W, K]`` -> ``[B]``, ``[B]``.

    ``l2`` is the squared Euclidean distance, ``cosine`` is ``1 - cos``. Keys are processed in chunks of
    ``chunk_size`` rows; ties resolve to the smallest index. With ``k``: the ``k`` nearest rows, nearest
    first (``[B, k]`` each; ``k`` is capped at the number of keys).

    Examples:
        >>> keys = torch.tensor([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
        >>> idx, d = nearest_neighbours(torch.tensor([[0.9, 1.2], [0.1, 0.0]]), keys, chunk_size=2)
        >>> idx.tolist(), [round(v, 2) for v in d.tolist()]
        ([1, 0], [0.05, 0.01])
        >>> nearest_neighbours(torch.tensor([[0.9, 1.2], [0.1, 0.0]]), keys, chunk_size=2, k=2)[0].tolist()
        [[1, 2], [0, 1]]
    """
    if query.shape[-1] != keys.shape[-1]:
        raise ValueError(f"query width {query.shape[-1]} != key width {keys.shape[-1]}")
    if keys.shape[0] == 0:
        raise ValueError("the retrieval index is empty: call fit() on a non-empty training set")
    if k is not None and (int(k) != k or k < 1):
        raise ValueError(f"nearest_neighbours: k must be a positive integer, got {k!r}")
    query = query.to(torch.float32)
    if distance == "cosine":
        query = torch.nn.functional.normalize(query, dim=-1)
    else:
        q_sq = query.pow(2).sum(-1, keepdim=True)
    width = 1 if k is None else min(int(k), keys.shape[0])
    best_d = torch.full((query.shape[0], width), math.inf, device=query.device)
    best_i = torch.zeros(query.shape[0], width, dtype=torch.long, device=query.device)
    for start in range(0, keys.shape[0], chunk_size):
        chunk = keys[start : start + chunk_size].to(device=query.device, dtype=torch.float32)
        if distance == "cosine":
            d = 1.0 - query @ torch.nn.functional.normalize(chunk, dim=-1).T
        else:
            d = (q_sq + chunk.pow(2).sum(-1)[None] - 2.0 * query @ chunk.T).clamp_min(0.0)
        if k is None:
            d_min, i_min = d.min(dim=1)  # first minimum within the chunk
            better = d_min < best_d[:, 0]  # strict: earlier chunks win ties
            best_d[:, 0] = torch.where(better, d_min, best_d[:, 0])
            best_i[:, 0] = torch.where(better, i_min + start, best_i[:, 0])
            continue
        # the running k best (earlier indices) before this chunk's: a stable sort keeps ties in index order
        cand_d = torch.cat([best_d, d], dim=1)
        cand_i = torch.cat([best_i, torch.arange(start, start + chunk.shape[0], device=query.device).expand(d.shape[0], -1)], dim=1)
        order = torch.sort(cand_d, dim=1, stable=True).indices[:, :width]
        best_d, best_i = cand_d.gather(1, order), cand_i.gather(1, order)
    return (best_i[:, 0], best_d[:, 0]) if k is None else (best_i, best_d)


def best_assignment(cost: torch.Tensor, max_exact: int = 6) -> torch.Tensor:
    """For ``cost [B, n, n]`` (``cost[b, i, p]``: put item i at position p), the item at each position.

    Exact (all ``n!`` assignments) for ``n <= max_exact``, else greedy (cheapest remaining pair first).

    Examples:
        >>> cost = torch.tensor([[[0.0, 5.0, 9.0], [4.0, 1.0, 0.5], [3.0, 0.0, 2.0]]])
        >>> best_assignment(cost).tolist()  # positions 0, 1, 2 get items 0, 2, 1 (total 0 + 0 + 0.5)
        [[0, 2, 1]]
    """
    b, n, _ = cost.shape
    if n == 0:
        return torch.zeros(b, 0, dtype=torch.long, device=cost.device)
    if n <= max_exact:
        perms = torch.tensor(list(itertools.permutations(range(n))), dtype=torch.long, device=cost.device)  # [P, n]: item at position
        positions = torch.arange(n, device=cost.device)
        total = cost[:, perms, positions].sum(-1)  # [B, P]
        return perms[total.argmin(dim=1)]
    out = torch.full((b, n), -1, dtype=torch.long, device=cost.device)
    work = cost.clone()
    for _ in range(n):
        flat = work.reshape(b, -1).argmin(dim=1)
        item, pos = flat // n, flat % n
        out[torch.arange(b), pos] = item
        work[torch.arange(b), item, :] = math.inf
        work[torch.arange(b), :, pos] = math.inf
    return out


@dataclass
class RetrievalConfig:
    """The ``model`` section of ``model=retrieval`` (a structured config: keys and types checked, ``model.<key>``)."""

    distance: str = "l2"  # l2 (squared Euclidean) | cosine, on standardised features
    standardize: bool = True  # per-dimension z-scores with training statistics
    chunk_size: int = 4096  # index rows per distance matrix
    index_dtype: str = "float32"  # float32 | float16 (halves the index memory)
    walkthrough_index: bool = True  # also store the clips of each window (needed by order())
    max_exact_clips: int = 6  # exact clip assignment up to this many middle clips, greedy beyond
    num_plans: int = 20  # K: the plans of the K nearest windows (plans, weights 1/K) for the probabilistic metrics


@register_system("retrieval")
class RetrievalSystem(PlanningSystem):
    """Nearest-neighbour planner over the training windows (see the module docstring)."""

    trainable = False
    supports_walkthrough = True
    seed_invariant = True  # nearest neighbours of the training windows; ties to the first-indexed

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        self.cfg = resolve_config(self.system_name, self.config, RetrievalConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_choice(self.cfg, "distance", {"l2", "cosine"})
        require_choice(self.cfg, "index_dtype", {"float32", "float16"})
        require_positive(self.cfg, "chunk_size", "max_exact_clips", "num_plans")
        self.standardizer = FeatureStandardizer(obs_dim)
        dtype = getattr(torch, self.cfg["index_dtype"])
        # the index: sized by fit(); _load_from_state_dict resizes them before a checkpoint is loaded
        self.register_buffer("index_keys", torch.zeros(0, 2 * obs_dim, dtype=dtype))
        self.register_buffer("index_actions", torch.zeros(0, horizon, dtype=torch.long))
        self.register_buffer("index_clips", torch.zeros(0, horizon + 1, obs_dim, dtype=dtype))

    @property
    def num_indexed(self) -> int:
        return int(self.index_keys.shape[0])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("index_keys", "index_actions", "index_clips"):
            key = prefix + name
            if key in state_dict:
                setattr(self, name, torch.empty_like(state_dict[key]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _clip_ends(self) -> torch.Tensor:
        """``[W, 2D]``: first and last clip of every indexed window (cached until the index changes)."""
        cache = getattr(self, "_ends_cache", None)
        if cache is None or cache[0] is not self.index_clips:
            ends = torch.cat([self.index_clips[:, 0], self.index_clips[:, -1]], -1)
            self._ends_cache = (self.index_clips, ends)
        return self._ends_cache[1]

    def _suffix_keys(self, horizon: int) -> torch.Tensor:
        """``[W, 2D]`` keys of the last ``horizon`` steps of every indexed window: the clip before them and
        the goal (the whole windows' ``[start, goal]`` keys for the system's horizon; cached)."""
        if horizon == self.horizon:
            return self.index_keys
        if self.index_clips.shape[0] == 0:
            raise RuntimeError("retrieval: planning fewer steps than the indexed windows needs their clips; "
                               "fit() with model.walkthrough_index=true")
        cache = getattr(self, "_suffix_cache", None)
        if cache is None or cache[0] is not self.index_clips or cache[1] != horizon:
            keys = torch.cat([self.index_clips[:, self.horizon - horizon], self.index_keys[:, self.obs_dim :]], -1)
            self._suffix_cache = (self.index_clips, horizon, keys)
        return self._suffix_cache[2]

    def _standardize(self, x: torch.Tensor) -> torch.Tensor:
        return self.standardizer(x) if self.cfg["standardize"] else x

    @torch.no_grad()
    def fit(self, dataset) -> None:
        """Index every training window of ``dataset`` (two passes: statistics, then the standardised index)."""
        if self.cfg["standardize"]:
            self.standardizer.reset()
            for batch in dataset.iter_windows(self.cfg["chunk_size"]):
                self.standardizer.update(window_clips(batch))
                self.standardizer.update(batch["goal_observation"][:, 0])
            self.standardizer.finalize()
        dtype = getattr(torch, self.cfg["index_dtype"])
        keys, actions, clips = [], [], []
        for batch in dataset.iter_windows(self.cfg["chunk_size"]):
            if batch["action"].shape[1] != self.horizon:
                raise ValueError(f"retrieval: training windows have horizon {batch['action'].shape[1]}, the system was built for {self.horizon}")
            start = self._standardize(batch["observation"][:, 0].float())
            goal = self._standardize(batch["goal_observation"][:, 0].float())
            keys.append(torch.cat([start, goal], -1).to(dtype))
            actions.append(batch["action"].long())
            if self.cfg["walkthrough_index"]:
                clips.append(self._standardize(window_clips(batch).float()).to(dtype))
        if not keys:
            raise ValueError("retrieval: the training set has no windows to index")
        self.index_keys = torch.cat(keys)
        self.index_actions = torch.cat(actions)
        if clips:
            self.index_clips = torch.cat(clips)
        mib = sum(t.numel() * t.element_size() for t in (self.index_keys, self.index_clips)) / 2**20
        log.info("retrieval: indexed %d training windows (%.1f MiB)", self.num_indexed, mib)

    @torch.no_grad()
    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        if horizon > self.horizon:
            raise ValueError(f"retrieval copies training windows of horizon {self.horizon}; it cannot plan horizon {horizon}")
        if self.num_indexed == 0:
            raise RuntimeError("retrieval: the index is empty; call fit(train_dataset) first")
        query = torch.cat([self._standardize(td["observation"].float()), self._standardize(td["goal_observation"].float())], -1)
        k = self.cfg["num_plans"]
        idx, dist = nearest_neighbours(query, self._suffix_keys(horizon), self.cfg["distance"], self.cfg["chunk_size"], k=k)
        plans = self.index_actions[idx, self.horizon - horizon :].to(query.device)  # [B, K, h], nearest first
        td.set("plan", plans[:, 0])
        td.set("plan_score", -dist[:, 0])
        td.set("retrieved_index", idx[:, 0])
        td.set("plans", plans)
        td.set("plans_score", -dist)
        td.set("plans_weight", torch.full(dist.shape, 1.0 / dist.shape[1], device=dist.device))  # the K neighbours' plans, equally
        return td

    @torch.no_grad()
    def order(self, clips: torch.Tensor) -> torch.Tensor:
        check_clips(self, clips)
        b, n, _ = clips.shape
        if self.index_clips.shape[0] == 0:
            raise RuntimeError("retrieval: no clips are indexed; fit() with model.walkthrough_index=true first")
        if n != self.horizon + 1:
            raise ValueError(f"retrieval indexed windows of {self.horizon + 1} clips; got {n} clips")
        q = self._standardize(clips.float())
        query = torch.cat([q[:, 0], q[:, -1]], -1)
        idx, _ = nearest_neighbours(query, self._clip_ends(), self.cfg["distance"], self.cfg["chunk_size"])
        neighbour = self.index_clips[idx.to(self.index_clips.device)].to(q)  # [B, n, D]
        middle_q, middle_n = q[:, 1:-1], neighbour[:, 1:-1]
        cost = torch.cdist(middle_q, middle_n).pow(2)  # [B, i (query clip), p (neighbour position)]
        item_at = best_assignment(cost, self.cfg["max_exact_clips"])  # [B, n-2], query middle clip at each position
        first = torch.zeros(b, 1, dtype=torch.long, device=clips.device)
        last = torch.full((b, 1), n - 1, dtype=torch.long, device=clips.device)
        return torch.cat([first, item_at.to(clips.device) + 1, last], 1)
