"""Windows of several lengths as one training set: batches of one length at a time, in proportion.

A DDN is one model for every length (T is a one-step model, P a recurrent policy), but the curated
datasets (:class:`~ddn_rl.data.dataset.CrossTaskPlanning`) each hold the windows of **one** horizon, and
a batch is ``[B, T]``. :class:`MixedHorizonWindows` puts the datasets of several horizons (e.g. the
train splits curated at ``T = 3 … 6``) behind the dataset API the training loop uses (``sample()``,
``iter_windows``, ``num_windows``, ``set_rng``, ``obs_dim`` …):

- ``sample()`` returns one batch of **one** length, drawn from that length's dataset (its own sampler:
  without replacement over its windows). Which length comes next is the :class:`HorizonSchedule`: a
  round holds ``ceil(n_T / B)`` batches of each length ``T`` (``n_T`` its windows), shuffled with the
  generator of ``set_rng`` (the training loop's seeded sampling stream), so over a round every window of
  every length is drawn once and the lengths come in proportion to their windows;
- ``iter_windows(b)`` goes through every dataset in ascending length (batches of one length each);
  ``by_horizon`` is ``{T: dataset}``, which the validation (:func:`~ddn_rl.training.validation.evaluate_windows`)
  uses to plan each length with its own horizon (model selection on the validation windows of every length).

Examples:
    >>> import torch
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> data = MixedHorizonWindows({t: SyntheticWindows(num_windows=8 * t, horizon=t, obs_dim=4, num_actions=3,
    ...                                                 batch_size=4, sequence_length=6) for t in (2, 3)})
    >>> data.horizons, data.num_windows, data.schedule.batches_per_round
    ((2, 3), 40, {2: 4, 3: 6})
    >>> data.set_rng(torch.Generator().manual_seed(0))
    >>> sorted(set(data.sample().shape[1] for _ in range(10)))
    [2, 3]
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any, Iterator, Mapping

import torch

__all__ = ["HorizonSchedule", "MixedHorizonWindows", "check_train_horizons"]


def check_train_horizons(values, name: str = "train_horizons") -> tuple[int, ...]:
    """Training horizons: a non-empty list of distinct integers >= 1, returned ascending.

    Examples:
        >>> check_train_horizons([5, 3])
        (3, 5)
        >>> check_train_horizons([3, 3])
        Traceback (most recent call last):
        ...
        ValueError: train_horizons: 3 is repeated; expected distinct horizons, got [3, 3]
    """
    listed = list(values) if isinstance(values, (list, tuple)) else None
    if not listed:
        raise ValueError(f"{name}: expected a non-empty list of horizons (e.g. [3, 4, 5, 6]), got {values!r}")
    for v in listed:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: {v!r} is not an integer >= 1 (got {listed})")
        if listed.count(v) > 1:
            raise ValueError(f"{name}: {v} is repeated; expected distinct horizons, got {listed}")
    return tuple(sorted(listed))


def _digest(dataset) -> str:
    """One dataset's identity: its ``config_digest``, else its curated cache folder's name, else its report."""
    value = getattr(dataset, "config_digest", None)
    if isinstance(value, str) and value:
        return value
    cache_path = getattr(dataset, "cache_path", None)
    if cache_path is not None:
        from pathlib import Path

        return Path(cache_path).name
    return hashlib.sha256(json.dumps(getattr(dataset, "report", None), sort_keys=True, default=str).encode()).hexdigest()[:16]


class HorizonSchedule:
    """Which horizon each batch comes from: rounds of ``ceil(n_T / batch_size)`` batches of each ``T``, shuffled.

    The round is drawn with ``generator`` (None: torch's global one) when the previous round is used up;
    :meth:`state_dict` / :meth:`load_state_dict` hold the round and the position in it (a resumed
    training run continues the same sequence).

    Examples:
        >>> schedule = HorizonSchedule({3: 10, 4: 5}, batch_size=4)
        >>> schedule.batches_per_round
        {3: 3, 4: 2}
        >>> gen = torch.Generator().manual_seed(0)
        >>> sorted(schedule.next(gen) for _ in range(5))
        [3, 3, 3, 4, 4]
    """

    def __init__(self, windows: Mapping[int, int], batch_size: int):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
        empty = [t for t, n in windows.items() if int(n) < 1]
        if empty:
            raise ValueError(f"train_horizons: no windows of length {empty} (windows per length: {dict(windows)}); "
                             "drop those horizons or change the data options")
        self.horizons = tuple(sorted(int(t) for t in windows))
        self.batches_per_round = {t: math.ceil(int(windows[t]) / batch_size) for t in self.horizons}
        self._round: list[int] = []
        self._position = 0

    def next(self, generator: torch.Generator | None = None) -> int:
        """The horizon of the next batch."""
        if self._position >= len(self._round):
            labels = torch.tensor([t for t in self.horizons for _ in range(self.batches_per_round[t])])
            self._round = labels[torch.randperm(len(labels), generator=generator)].tolist()
            self._position = 0
        horizon = self._round[self._position]
        self._position += 1
        return int(horizon)

    def state_dict(self) -> dict[str, Any]:
        return {"round": list(self._round), "position": int(self._position)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._round = [int(t) for t in state.get("round", [])]
        self._position = int(state.get("position", 0))


class _MixedSampler:
    """The sampling state of a :class:`MixedHorizonWindows` (schedule and each dataset's sampler), for checkpoints."""

    def __init__(self, owner: "MixedHorizonWindows"):
        self.owner = owner

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"schedule": self.owner.schedule.state_dict(), "datasets": {}}
        for t, data in self.owner.by_horizon.items():
            sampler = getattr(data, "sampler", None)
            if hasattr(sampler, "state_dict"):
                out["datasets"][t] = dict(sampler.state_dict())
        return out

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.owner.schedule.load_state_dict(state.get("schedule", {}))
        for t, sampler_state in (state.get("datasets") or {}).items():
            sampler = getattr(self.owner.by_horizon.get(int(t)), "sampler", None)
            if hasattr(sampler, "load_state_dict"):
                sampler.load_state_dict(sampler_state)


class MixedHorizonWindows:
    """The window datasets of several horizons, ``{T: dataset}``, as one dataset (see the module doc).

    Args:
        datasets: ``{T: dataset}`` with the :class:`~ddn_rl.data.dataset.CrossTaskPlanning` API, each of
            ``T``-step windows, of the same features and actions (``obs_dim``, ``num_actions``).
        batch_size: windows per ``sample()`` (default: the first dataset's ``batch_size``).
    """

    def __init__(self, datasets: Mapping[int, Any], batch_size: int | None = None):
        if not isinstance(datasets, Mapping) or not datasets:
            raise ValueError(f"MixedHorizonWindows: expected a non-empty {{horizon: dataset}} mapping, got {datasets!r}")
        horizons = check_train_horizons(list(datasets), "train_horizons")
        self.by_horizon = {t: datasets[t] for t in horizons}
        for t, data in self.by_horizon.items():
            own = getattr(data, "horizon", t)
            if int(own) != t:
                raise ValueError(f"MixedHorizonWindows: the dataset for horizon {t} holds {own}-step windows")
        first = self.by_horizon[horizons[0]]
        for key in ("obs_dim", "num_actions"):
            values = {t: int(getattr(d, key)) for t, d in self.by_horizon.items()}
            if len(set(values.values())) != 1:
                raise ValueError(f"MixedHorizonWindows: the datasets differ in {key}: {values}")
        if batch_size is None:
            batch_size = int(getattr(first, "batch_size", None) or getattr(first, "_windows_per_batch", 256))
        self.batch_size = int(batch_size)
        self.schedule = HorizonSchedule({t: int(d.num_windows) for t, d in self.by_horizon.items()}, self.batch_size)
        self.sampler = _MixedSampler(self)
        self._rng: torch.Generator | None = None

    # ---- what the datasets share ---------------------------------------------------------------
    @property
    def horizons(self) -> tuple[int, ...]:
        return tuple(self.by_horizon)

    @property
    def horizon(self) -> int:
        """The longest horizon (a system built for the mixed windows plans it by default)."""
        return self.horizons[-1]

    def _first(self):
        return self.by_horizon[self.horizons[0]]

    @property
    def obs_dim(self) -> int:
        return int(self._first().obs_dim)

    @property
    def num_actions(self) -> int:
        return int(self._first().num_actions)

    @property
    def start_token(self) -> int:
        return self.num_actions

    @property
    def action_names(self) -> list[str]:
        return list(self._first().action_names)

    @property
    def feature_source(self) -> str:
        return str(getattr(self._first(), "feature_source", "unknown"))

    @property
    def split(self) -> str | None:
        return getattr(self._first(), "split", None)

    @property
    def num_windows(self) -> int:
        return sum(int(d.num_windows) for d in self.by_horizon.values())

    @property
    def windows_per_horizon(self) -> dict[int, int]:
        return {t: int(d.num_windows) for t, d in self.by_horizon.items()}

    @property
    def config_digest(self) -> str:
        """A digest of every dataset's digest and its horizon (what a checkpoint of a mixed training records)."""
        parts = {str(t): _digest(d) for t, d in self.by_horizon.items()}
        return "mixed-" + hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]

    @property
    def report(self) -> dict:
        return {"source": "MixedHorizonWindows", "windows": self.windows_per_horizon,
                "datasets": {t: getattr(d, "report", None) for t, d in self.by_horizon.items()}}

    # ---- sampling ------------------------------------------------------------------------------
    def set_rng(self, generator: torch.Generator | None) -> None:
        """Draw the schedule and every dataset's batches from ``generator``; the schedule starts a new round."""
        self._rng = generator
        self.schedule.load_state_dict({})
        for data in self.by_horizon.values():
            if hasattr(data, "set_rng"):
                data.set_rng(generator)

    def sample(self, batch_size: int | None = None):
        """One ``[B, T]`` batch of the horizon the schedule gives next."""
        horizon = self.schedule.next(self._rng)
        return self.by_horizon[horizon].sample(batch_size or self.batch_size)

    def iter_windows(self, batch_size: int | None = None, shard: tuple[int, int] | None = None) -> Iterator:
        """Every window of every dataset once, in ascending horizon; each batch of one horizon."""
        for data in self.by_horizon.values():
            yield from data.iter_windows(batch_size or self.batch_size, shard=shard)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(windows={self.windows_per_horizon}, batch_size={self.batch_size})"
