"""The epoch loop: :class:`TrainingRun`, the steps of one training run, and :func:`train_system`, the
loop written with them (``recipes/train.py`` writes the same loop out, with its update step).

It works for every :class:`~ddn_rl.systems.PlanningSystem`. It always calls ``system.fit(train_data)``
first; a ``trainable`` system is then optimised on the sum of the ``loss_*`` entries of
``system.loss(batch)`` (the other entries are logged as diagnostics):

- **epoch** = ``ceil(num_windows / global_batch)`` steps, each on a batch from ``train_data.sample()``.
  With :class:`~ddn_rl.data.dataset.CrossTaskPlanning`'s default sampler (windows without
  replacement) that is one pass over every window; under DDP each rank's dataset holds its shard
  (``shard=(rank, world_size)``) and samples ``global_batch / world_size`` windows per step.
  ``optim.steps_per_epoch`` overrides the count.
- **optimiser**: Adam (lr 1e-4) or AdamW; optional gradient-norm clipping (``optim.grad_clip``).
- **validation** every ``optim.val_every`` epochs and after the last one: the validation loss, then
  every validation window planned with ``system.plan`` and scored with
  :func:`ddn_rl.metrics.planning_metrics` (systems that only order walkthrough clips: the shuffled
  clips of every window ordered with ``system.order``, :func:`ddn_rl.metrics.walkthrough_metrics`).
  Under DDP the windows are split across ranks and gathered.
- **scheduler**: ReduceLROnPlateau (factor 0.5, patience 5) stepped on the validation loss at each
  validation (patience counts validations); on the training loss when there is no validation split.
- **model selection**: the best validation by ``optim.selection`` (default success rate, ties broken
  by mean accuracy, or for walkthrough-only systems pairwise accuracy, then lower Hamming distance;
  a leading ``-`` means lower is better, e.g. ``-loss``) is saved as ``best.pt``;
  ``last.pt`` after every epoch. Optional early stopping after ``optim.early_stopping`` validations
  without improvement.
- **resume**: ``resume=<checkpoint>`` restores weights, optimiser, scheduler, RNG states (Python,
  NumPy, torch, each rank's sampling generator), epoch, history and selection state, so that on CPU a
  killed and resumed run ends with the same weights as an uninterrupted one.

Checkpoints, logs and the progress bar come from rank 0 only; the ``train/*`` epoch means it logs are
averaged over the ranks first (:func:`~ddn_rl.training.distributed.mean_over_ranks`: with even shards, a
loss entry is then its mean over the global batch, what one process gives on the same windows). The
dashboard (:class:`~ddn_rl.training.dashboard.ValidationDashboard`: example plans, per-step accuracy,
most-missed actions) follows each validation. A loop written with a
:class:`TrainingRun` reads as the method::

    run = TrainingRun(system, train_data, val_data, optim, run_dir)   # checks, seeds, system.fit
    optimizer = make_optimizer(system.parameters(), run.cfg)
    scheduler = make_scheduler(optimizer, run.cfg)
    run.start(optimizer, scheduler)                                   # sampling streams; resume
    for epoch in run.epochs():                                        # to optim.epochs, or early stop
        for batch in run.batches():                                   # one pass over the windows
            run.record(train_step(system, optimizer, batch))          # the update step
        run.end_epoch()                                               # validate, select, checkpoint
    result = run.finish()

Examples:
    >>> import tempfile
    >>> from ddn_rl.systems import build_system
    >>> from ddn_rl.training.synthetic import SyntheticWindows
    >>> train = SyntheticWindows(num_windows=32, horizon=2, obs_dim=6, num_actions=4, batch_size=16)
    >>> val = SyntheticWindows(num_windows=8, horizon=2, obs_dim=6, num_actions=4, split="val")
    >>> system = build_system("ddn_no_t", obs_dim=6, num_actions=4, horizon=2,
    ...                       config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    >>> result = train_system(system, train, val, {"epochs": 2, "lr": 1e-3}, tempfile.mkdtemp(), progress=False)
    >>> len(result.history), result.best_checkpoint.name, "success_rate" in result.val_metrics
    (2, 'best.pt', True)
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch

from ddn_rl.training import distributed as ddist
from ddn_rl.training import resume as _resume
from ddn_rl.training.checkpoint import CheckpointError, save_checkpoint
from ddn_rl.training.dashboard import ValidationDashboard
from ddn_rl.training.logging import flatten_metrics, log_artifact, log_scalars
from ddn_rl.training.optim import TrainingConfig, make_optimizer, make_scheduler, resolve_optim
from ddn_rl.training.seeding import sampling_generator, seed_everything
from ddn_rl.training.validation import check_selection, evaluate_windows, selection_score, validation_metric_names
from ddn_rl.utils.config import config_dict

__all__ = ["OPTIM_DEFAULTS", "WALKTHROUGH_SELECTION", "TrainResult", "TrainingRun", "evaluate_windows", "loss_sum",
           "resolve_optim", "train_step", "train_system", "validation_metric_names"]

log = logging.getLogger(__name__)

#: every ``optim`` key and its default (paper: Adam 1e-4, ReduceLROnPlateau 0.5 / 5, 200 epochs)
OPTIM_DEFAULTS: dict[str, Any] = config_dict(TrainingConfig())
#: model selection for systems that only order walkthrough clips, when ``optim.selection`` is the default
WALKTHROUGH_SELECTION = ["pairwise_accuracy", "-hamming_distance"]


@dataclass
class TrainResult:
    """What :func:`train_system` returns.

    ``val_metrics`` are the validation metrics of the selected (best) epoch, or of the last
    validation when nothing was selected; ``history`` has one record per epoch.
    """

    best_checkpoint: Path | None
    last_checkpoint: Path | None
    val_metrics: dict
    history: list[dict] = field(default_factory=list)
    best_epoch: int | None = None


def loss_sum(entries: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """The sum of the ``loss_*`` entries of ``system.loss(batch)``: what the optimiser minimises."""
    losses = [v for k, v in entries.items() if k.startswith("loss_")]
    if not losses:
        raise ValueError("system.loss(batch) returned no loss_* entry to minimise")
    return sum(losses)


def train_step(model, optimizer: torch.optim.Optimizer, batch, grad_clip: float | None = None) -> dict[str, torch.Tensor]:
    """One optimisation step on ``batch``: ``model(batch)`` (a :func:`~ddn_rl.training.distributed.wrap_data_parallel`
    module), the sum of its ``loss_*`` entries, backward, optional clipping, optimiser step; returns the
    entries, ``loss`` (the sum) added."""
    entries = model(batch)
    loss = loss_sum(entries)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    entries["loss"] = loss
    return entries


class _Progress:
    """The tqdm bar of rank 0 (no-op elsewhere and with ``progress=False``)."""

    def __init__(self, enabled: bool):
        self.bar = None
        if enabled and ddist.current_context().is_main:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=None, desc="train", dynamic_ncols=True, leave=True)

    def start(self, total_steps: int) -> None:
        if self.bar is not None and self.bar.total is None:
            self.bar.reset(total=total_steps)

    def step(self, text) -> None:
        """One step done; ``text()`` (called only when shown) describes it."""
        if self.bar is not None:
            self.bar.update(1)
            if text is not None:
                self.bar.set_postfix_str(text(), refresh=False)

    def describe(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _val_text(last_val: Mapping[str, Any], with_sr: bool = False) -> str:
    if "mean_accuracy" not in last_val:
        return ""
    return f" val_acc {last_val['mean_accuracy']:.3f}" + (f" val_sr {last_val['success_rate']:.3f}" if with_sr else "")


class TrainingRun:
    """The steps of one training run of ``system``, between which the caller's loop makes its updates.

    Construction resolves ``optim`` (:func:`~ddn_rl.training.optim.resolve_optim`), checks
    ``optim.selection`` against the validation metrics, seeds everything (unless resuming) and calls
    ``system.fit(train_data)``. Then, for a ``trainable`` system:

    - :meth:`start` with the optimiser and scheduler: this rank's sampling stream, and the resumed
      state (weights, optimiser, scheduler, RNG and sampler states, history, selection) when ``resume``;
    - :meth:`epochs` yields the epoch indices still to run (stopping early after
      ``optim.early_stopping`` validations without improvement);
    - :meth:`batches` yields this epoch's batches (``steps_per_epoch``: one pass over the windows by
      default; the first batch of a run fixes it and the global batch, which a resumed run must match),
      and :meth:`record` takes each update's entries (the ``loss_*`` entries, diagnostics, ``loss``);
    - :meth:`end_epoch`: the epoch's record (means, learning rate, throughput), validation every
      ``optim.val_every`` epochs and after the last (calibrate, validate, step the scheduler, select),
      ``last.pt`` (and ``best.pt`` when this epoch is the best), the logged scalars;
    - :meth:`finish`: the final checkpoint as a logger artifact, and the :class:`TrainResult`.

    A system without gradient training is validated and checkpointed once by :meth:`evaluate_untrained`.
    """

    def __init__(self, system, train_data, val_data, optim: Mapping[str, Any], run_dir, *, logger=None, resume=None,
                 seed: int = 0, progress: bool = True):
        cfg = resolve_optim(optim)
        if not getattr(system, "supports_planning", True) and cfg["selection"] == OPTIM_DEFAULTS["selection"]:
            cfg["selection"] = list(WALKTHROUGH_SELECTION)
        if val_data is not None and system.trainable:
            check_selection(system, val_data, cfg)
        self.system, self.train_data, self.val_data, self.cfg = system, train_data, val_data, cfg
        self.logger, self.resume, self.seed, self.progress = logger, resume, int(seed), progress
        self.paths = _resume.RunCheckpoints.under(run_dir, train_data)
        if resume is None:
            seed_everything(self.seed)
        system.fit(train_data)
        self.state = _resume.RunState()
        self.epoch = -1
        self.steps: int | None = cfg["steps_per_epoch"]  # fixed by the first batch of the run when None
        self.global_batch: int | None = None

    # ---- systems without gradient training ------------------------------------------------------
    def evaluate_untrained(self) -> TrainResult:
        """Validate once, checkpoint the system as epoch 0 (last = best)."""
        system, paths, cfg = self.system, self.paths, self.cfg
        val_data = self.val_data
        plans: dict = {}
        last_val = (evaluate_windows(system, val_data, cfg["val_batch_size"], with_loss=False, keep_plans=plans)
                    if val_data is not None else {})
        history = [{"epoch": 0, **flatten_metrics(last_val, prefix="val/")}]
        if ddist.current_context().is_main:
            save_checkpoint(paths.last, system, data_digest=paths.digest, epoch=0, train_config=cfg,
                            extra={"history": history, "best": None, "stale": 0})
            _resume.atomic_copy(paths.last, paths.best)
            log_scalars(self.logger, history[0], step=0)
            dashboard = ValidationDashboard(self.logger, val_data)
            dashboard.validation(0, plans, best=True)
            dashboard.finish()
            log_artifact(self.logger, paths.best, f"{system.system_name}-checkpoint", metadata=last_val)
        ddist.barrier()
        return TrainResult(paths.best, paths.last, last_val, history, best_epoch=0)

    # ---- the loop -------------------------------------------------------------------------------
    def start(self, optimizer: torch.optim.Optimizer, scheduler=None) -> None:
        """This rank's sampling stream; with ``resume``, everything the checkpoint holds restored."""
        self.optimizer, self.scheduler = optimizer, scheduler
        self.generator = sampling_generator(self.seed, ddist.current_context().rank)
        sampler = getattr(self.train_data, "sampler", None)
        if hasattr(sampler, "restart"):  # a dataset reused from an earlier run: start at epoch 0 of this run's stream
            sampler.restart()
        if hasattr(self.train_data, "set_rng"):
            self.train_data.set_rng(self.generator)
        if self.resume is not None:
            self.state = _resume.resume_from(self.resume, self.system, optimizer, scheduler, self.generator,
                                             self.train_data, self.cfg, self.seed, self.paths)
        self.epoch = self.state.start_epoch - 1
        self.bar = _Progress(self.progress)
        self.dashboard = ValidationDashboard(self.logger, self.val_data)  # example plans, per-step accuracy, most-missed actions

    def epochs(self) -> Iterator[int]:
        """The epochs still to run; after each, stop early when ``optim.early_stopping`` says so."""
        patience = self.cfg["early_stopping"]
        for epoch in range(self.state.start_epoch, self.cfg["epochs"]):
            self.epoch = epoch
            self._begin_epoch()
            yield epoch
            if patience is not None and self.state.stale >= patience:
                log.info("early stopping after epoch %d: no improvement in %d validations", epoch + 1, self.state.stale)
                return

    def _begin_epoch(self) -> None:
        self._sums: dict[str, torch.Tensor] = {}
        self._ragged: set[str] = set()  # entries whose shape changes between batches (per-step vectors of several lengths)
        self._seen, self._step, self._loss = 0, 0, None
        self._t0 = time.perf_counter()

    def batches(self) -> Iterator:
        """This epoch's batches, on the system's device (:meth:`record` each update's entries)."""
        ctx = ddist.current_context()
        device, epochs, state = self.system.device, self.cfg["epochs"], self.state
        while self.steps is None or self._step < self.steps:
            batch = self.train_data.sample()
            if batch.device != device:
                batch = batch.to(device, non_blocking=True)
            if self.steps is None:
                self.steps = max(1, math.ceil(int(self.train_data.num_windows) / (batch.shape[0] * ctx.world_size)))
            if self.global_batch is None:
                self.global_batch = int(batch.shape[0]) * ctx.world_size
                if state.resumed_batch is not None and int(state.resumed_batch) != self.global_batch:
                    raise CheckpointError(
                        f"checkpoint {self.resume}: was trained with batch_size {state.resumed_batch}, this run samples "
                        f"{self.global_batch} windows per step; resume with batch_size={state.resumed_batch} (the epoch "
                        "length, the sampling order and the schedule depend on it)")
            self.bar.start((epochs - state.start_epoch) * self.steps)
            yield batch
            self._seen += batch.shape[0]
            self._step += 1
            shown = self._step % 10 == 0 or self._step == self.steps
            loss, epoch = self._loss, self.epoch
            self.bar.step((lambda: f"epoch {epoch + 1}/{epochs} loss {float(loss):.4f}" + _val_text(state.last_val)) if shown else None)

    def record(self, entries: Mapping[str, torch.Tensor]) -> None:
        """An update's entries (``loss`` and the ``loss_*`` entries and diagnostics), summed over the epoch."""
        entries = dict(entries)
        self._loss = entries.pop("loss").detach()
        for key, value in entries.items():
            if key in self._ragged:
                continue
            value = value.detach()
            if key in self._sums and self._sums[key].shape != value.shape:
                # a per-step diagnostic of batches of several lengths (MixedHorizonWindows): no epoch mean
                self._ragged.add(key)
                del self._sums[key]
                continue
            self._sums[key] = self._sums[key] + value if key in self._sums else value.clone()

    def end_epoch(self) -> dict[str, Any]:
        """The epoch's record; validation, scheduling and selection; ``last.pt`` / ``best.pt``; the logged scalars."""
        epoch, epochs, state, cfg = self.epoch, self.cfg["epochs"], self.state, self.cfg
        seconds = time.perf_counter() - self._t0
        means = ddist.mean_over_ranks({k: v / self._step for k, v in self._sums.items()})  # the global batch's, not this rank's shard
        train_loss = float(loss_sum(means))
        if not math.isfinite(train_loss):
            raise FloatingPointError(f"training diverged at epoch {epoch + 1}: loss {train_loss}")
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": self.optimizer.param_groups[0]["lr"],
            "train/loss": train_loss,
            **flatten_metrics(means, prefix="train/"),
            "throughput/samples_per_s": self._seen * ddist.current_context().world_size / max(seconds, 1e-9),
            "time/train_s": seconds,
        }
        if self.val_data is not None and ((epoch + 1) % cfg["val_every"] == 0 or epoch + 1 == epochs):
            self._validate(train_loss, record)
            self.dashboard.validation(epoch + 1, state.last_plans, best=state.best is not None and state.best["epoch"] == epoch + 1)
        elif self.val_data is None and self.scheduler is not None:
            self.scheduler.step(train_loss)
        state.history.append(record)
        self._save(record)
        self.bar.describe(f"epoch {epoch + 1}/{epochs} loss {train_loss:.4f}" + _val_text(state.last_val, with_sr=True))
        ddist.barrier()
        return record

    def _validate(self, train_loss: float, record: dict) -> None:
        """Calibrate, validate, step the scheduler on the validation loss and update the selection."""
        system, state, cfg = self.system, self.state, self.cfg
        t1 = time.perf_counter()
        if hasattr(system, "calibrate"):  # e.g. T's goal variance for DDN's likelihood score
            system.calibrate(self.val_data, cfg["val_batch_size"])
        state.last_plans = {}
        state.last_val = evaluate_windows(system, self.val_data, cfg["val_batch_size"], keep_plans=state.last_plans)
        record["time/val_s"] = time.perf_counter() - t1
        record.update(flatten_metrics(state.last_val, prefix="val/"))
        if self.scheduler is not None:
            self.scheduler.step(state.last_val.get("loss", train_loss))
        score = selection_score(state.last_val, cfg["selection"])
        if state.best is None or score > tuple(state.best["score"]):
            state.best = {"epoch": self.epoch + 1, "score": list(score), "metrics": dict(state.last_val), "path": str(self.paths.best)}
            state.stale = 0
        else:
            state.stale += 1

    def _save(self, record: dict) -> None:
        """``last.pt`` (every rank's sampling state gathered), copied to ``best.pt`` when this epoch is the best;
        with ``optim.save_last=best_and_final`` only after a best epoch and after the final one."""
        state, paths, epoch = self.state, self.paths, self.epoch
        is_best = state.best is not None and state.best["epoch"] == epoch + 1
        if self.cfg["save_last"] == "best_and_final" and not is_best and not self._is_final_epoch():
            if ddist.current_context().is_main:
                log_scalars(self.logger, record, step=epoch + 1)
            return
        rng_states = ddist.all_gather_objects(_resume.rank_state(self.generator, self.train_data))
        if ddist.current_context().is_main:
            extra = {"history": state.history, "best": state.best, "stale": state.stale, "last_val": state.last_val,
                     "global_batch": self.global_batch, "seed": self.seed}
            save_checkpoint(paths.last, self.system, data_digest=paths.digest, optimizer=self.optimizer,
                            scheduler=self.scheduler, rng={"ranks": rng_states}, epoch=epoch, train_config=self.cfg, extra=extra)
            if is_best:
                _resume.atomic_copy(paths.last, paths.best)
            log_scalars(self.logger, record, step=epoch + 1)

    def _is_final_epoch(self) -> bool:
        """Whether the loop ends after the current epoch (the last one, or early stopping's)."""
        patience = self.cfg["early_stopping"]
        return self.epoch + 1 >= self.cfg["epochs"] or (patience is not None and self.state.stale >= patience)

    def finish(self) -> TrainResult:
        """Log the final checkpoint as an artifact and say what the run selected."""
        self.bar.close()
        self.dashboard.finish()
        ctx, best, paths, state = ddist.current_context(), self.state.best, self.paths, self.state
        if ctx.is_main and self.logger is not None and (paths.best.is_file() or paths.last.is_file()):
            final = paths.best if paths.best.is_file() else paths.last
            log_artifact(self.logger, final, f"{self.system.system_name}-checkpoint",
                         metadata={"epoch": best["epoch"] if best else self.epoch + 1,
                                   **flatten_metrics(best["metrics"] if best else state.last_val)})
        ddist.barrier()
        return TrainResult(
            best_checkpoint=paths.best if best is not None else None,
            last_checkpoint=paths.last if (paths.last.is_file() or not ctx.is_main) else None,
            val_metrics=dict(best["metrics"]) if best is not None else dict(state.last_val),
            history=state.history,
            best_epoch=best["epoch"] if best is not None else None,
        )


def train_system(
    system,
    train_data,
    val_data,
    optim: Mapping[str, Any],
    run_dir,
    logger=None,
    resume=None,
    seed: int = 0,
    progress: bool = True,
    *,
    on_epoch_end: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """Fit and train ``system`` on ``train_data``, validate on ``val_data``, checkpoint under ``run_dir``.

    Args:
        system: a built :class:`~ddn_rl.systems.PlanningSystem`, already on its device.
        train_data, val_data: datasets with the ``CrossTaskPlanning`` API (``sample()``,
            ``iter_windows(b)``, ``num_windows``); ``val_data`` may be None.
        optim: the ``optim`` config (keys of :data:`OPTIM_DEFAULTS`, unknown keys rejected).
        run_dir: checkpoints go to ``run_dir/checkpoints/{last,best}.pt``.
        logger: a TorchRL logger or None.
        resume: a checkpoint to continue from (same system, config and data; see ``check_compatible``).
        seed: seeds Python, NumPy, torch and the sampling generators (a resumed run restores them).
        progress: show a tqdm bar (epoch, losses, validation accuracy).
        on_epoch_end: called as ``on_epoch_end(epoch, record)`` after each epoch's checkpoint.
    """
    run = TrainingRun(system, train_data, val_data, optim, run_dir, logger=logger, resume=resume, seed=seed, progress=progress)
    if not system.trainable:
        return run.evaluate_untrained()
    optimizer = make_optimizer(system.parameters(), run.cfg)
    scheduler = make_scheduler(optimizer, run.cfg)
    run.start(optimizer, scheduler)
    model = ddist.wrap_data_parallel(system, find_unused_parameters=run.cfg["find_unused_parameters"])
    for epoch in run.epochs():
        system.train()
        for batch in run.batches():
            run.record(train_step(model, optimizer, batch, run.cfg["grad_clip"]))
        record = run.end_epoch()
        if on_epoch_end is not None:
            on_epoch_end(epoch, record)
    return run.finish()
