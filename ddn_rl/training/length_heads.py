"""Fitting the length heads (:mod:`ddn_rl.modules.length_heads`) on windows of several lengths.

:func:`fit_stop_head` trains a :class:`~ddn_rl.modules.length_heads.StopHead` on a trained DDN whose
weights stay as they are (its :func:`~ddn_rl.modules.length_heads.stop_features` along each window's true
actions, computed without gradients), :func:`fit_length_head` a
:class:`~ddn_rl.modules.length_heads.LengthHead` on the windows' start and goal observations. Both:
Adam, ``epochs`` passes of ``ceil(num_windows / batch_size)`` batches drawn by the data's own
``sample()`` (a :class:`~ddn_rl.data.mixed_horizon.MixedHorizonWindows`: one length per batch, in
proportion to the windows of each length) from a generator seeded with ``seed``; after each epoch the
validation loss over every validation window, and the head of the best epoch (lowest validation loss)
is the one returned, with a record of the epochs.

Examples:
    >>> from ddn_rl.data.mixed_horizon import MixedHorizonWindows
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> def windows(split, n):
    ...     return MixedHorizonWindows({t: SyntheticWindows(num_windows=n, horizon=t, obs_dim=6, num_actions=4, batch_size=16,
    ...                                                     split=split, sequence_length=6) for t in (2, 3)})
    >>> ddn = DualDynamicsNetwork(6, 4, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> head, record = fit_stop_head(ddn, windows("train", 32), windows("val", 8), epochs=2)
    >>> len(record["epochs"]), record["best_epoch"] in (1, 2)
    (2, True)
    >>> head, record = fit_length_head(windows("train", 32), windows("val", 8), epochs=2)
    >>> head.lengths, 0.0 <= record["val_accuracy"] <= 1.0
    ([2, 3], True)
"""

from __future__ import annotations

import copy
import logging
import math
import time

import torch

from ddn_rl.modules.length_heads import LengthHead, StopHead, stop_features
from ddn_rl.objectives.length_heads import length_loss, stop_loss

__all__ = ["fit_length_head", "fit_stop_head"]

log = logging.getLogger(__name__)


def _check(train, val, what: str) -> None:
    for name, data in (("train", train), ("val", val)):
        if getattr(data, "by_horizon", None) is None:
            raise ValueError(f"{what}: the {name} data must be windows of several lengths (MixedHorizonWindows), got {type(data).__name__}")
        if len(data.by_horizon) < 2:
            raise ValueError(f"{what}: the {name} data hold windows of one length {list(data.by_horizon)}; a length needs several to learn")


def _fit(head, train, val, loss_of, epochs: int, lr: float, batch_size: int, seed: int, what: str) -> tuple[torch.nn.Module, dict]:
    """The shared loop: Adam on ``loss_of(batch)``, validation loss per epoch, the best epoch's head."""
    for key, value in (("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{what}.{key}: must be an integer >= 1, got {value!r}")
    if not (isinstance(lr, (int, float)) and lr > 0):
        raise ValueError(f"{what}.lr: must be > 0, got {lr!r}")
    generator = torch.Generator().manual_seed(int(seed))
    train.set_rng(generator)
    optimizer = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=float(lr))
    steps = max(1, math.ceil(int(train.num_windows) / batch_size))
    best, best_state, history = None, None, []
    for epoch in range(epochs):
        t0 = time.perf_counter()
        head.train()
        total = 0.0
        for _ in range(steps):
            loss, _ = loss_of(train.sample(batch_size))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach())
        head.eval()
        val_sum, val_right, val_n = 0.0, 0.0, 0
        with torch.no_grad():
            for batch in val.iter_windows(1024):
                loss, right = loss_of(batch)
                val_sum += float(loss) * batch.shape[0]
                val_right += float(right)
                val_n += batch.shape[0]
        record = {"epoch": epoch + 1, "train_loss": total / steps, "val_loss": val_sum / val_n, "val_accuracy": val_right / val_n,
                  "time_s": time.perf_counter() - t0}
        history.append(record)
        log.info("%s epoch %d: train %.4f val %.4f (accuracy %.4f)", what, epoch + 1, record["train_loss"], record["val_loss"],
                 record["val_accuracy"])
        if best is None or record["val_loss"] < best["val_loss"]:
            best, best_state = record, copy.deepcopy(head.state_dict())
    head.load_state_dict(best_state)
    head.eval()
    return head, {"epochs": history, "best_epoch": best["epoch"], "val_loss": best["val_loss"], "val_accuracy": best["val_accuracy"],
                  "windows": dict(train.windows_per_horizon), "val_windows": dict(val.windows_per_horizon)}


def fit_stop_head(ddn, train, val, *, epochs: int = 3, lr: float = 1e-3, batch_size: int = 256, hidden: int = 64,
                  seed: int = 0) -> tuple[StopHead, dict]:
    """A :class:`StopHead` for ``ddn`` (left as it is) fitted on ``train`` and selected on ``val``
    (both :class:`~ddn_rl.data.mixed_horizon.MixedHorizonWindows`); ``record["val_accuracy"]``: the share of
    validation windows whose stop probability is above 1/2 at the last step and below it before."""
    _check(train, val, "stop_head")
    if ddn.conjugate_dynamics is None:
        raise ValueError("stop_head: the model has no action prior P (DDN w/o P) to read a stop from")
    device = ddn.goal_variance.device
    ddn.eval()
    for p in ddn.parameters():
        p.requires_grad_(False)
    probe = torch.zeros(1, ddn.obs_dim, device=device)
    width = stop_features(ddn, probe, probe, torch.zeros(1, 1, dtype=torch.long, device=device)).shape[-1]
    torch.manual_seed(int(seed))  # the head's initial weights
    head = StopHead(width, max_steps=max(train.horizons), hidden=hidden).to(device)

    def loss_of(batch):
        obs, goal = batch["observation"][:, 0].to(device), batch["goal_observation"][:, 0].to(device)
        with torch.no_grad():
            features = stop_features(ddn, obs, goal, batch["action"].to(device))
        logits = head(features)
        steps = logits[:, 1:].detach()
        right = ((steps[:, -1] > 0) & (steps[:, :-1] <= 0).all(-1)).sum()
        return stop_loss(logits), right

    try:
        head, record = _fit(head, train, val, loss_of, epochs, lr, batch_size, seed, "stop_head")
    finally:
        for p in ddn.parameters():
            p.requires_grad_(True)
    return head, record


def fit_length_head(train, val, *, epochs: int = 5, lr: float = 1e-3, batch_size: int = 256, hidden: int = 128,
                    seed: int = 0, device="cpu") -> tuple[LengthHead, dict]:
    """A :class:`LengthHead` over ``train.horizons`` fitted on ``train``'s start and goal observations, selected
    on ``val``; its inputs standardised with the training windows' statistics. ``record["val_accuracy"]``:
    the share of validation windows whose most likely length is their length."""
    _check(train, val, "length_head")
    torch.manual_seed(int(seed))  # the head's initial weights
    head = LengthHead(train.obs_dim, train.horizons, hidden=hidden).to(device)
    sums = squares = None
    count = 0
    for batch in train.iter_windows(1024):  # the training windows' statistics, in float64
        x = head.inputs(batch["observation"][:, 0], batch["goal_observation"][:, 0]).double()
        sums = x.sum(0) if sums is None else sums + x.sum(0)
        squares = x.pow(2).sum(0) if squares is None else squares + x.pow(2).sum(0)
        count += x.shape[0]
    mean = sums / count
    std = (squares / count - mean.pow(2)).clamp_min(0).sqrt()
    head.mean.copy_(mean.float())
    head.std.copy_(std.float().clamp_min(1e-6))
    lengths = head.lengths

    def loss_of(batch):
        obs, goal = batch["observation"][:, 0].to(device), batch["goal_observation"][:, 0].to(device)
        horizon = torch.full((batch.shape[0],), batch["action"].shape[1], dtype=torch.long)
        logits = head(obs, goal)
        right = (torch.tensor(lengths, device=device)[logits.argmax(-1)] == horizon.to(device)).sum()
        return length_loss(logits, horizon, lengths), right

    return _fit(head, train, val, loss_of, epochs, lr, batch_size, seed, "length_head")
