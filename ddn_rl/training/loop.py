"""The epoch loop shared by the recipes: :func:`train_system`.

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
loss entry is then its mean over the global batch, what one process gives on the same windows).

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
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from ddn_rl.training import distributed as ddist
from ddn_rl.training.checkpoint import (
    CheckpointError,
    check_compatible,
    dataset_digest,
    held_epoch,
    load_checkpoint,
    save_checkpoint,
)
from ddn_rl.training.dashboard import ValidationDashboard
from ddn_rl.training.logging import flatten_metrics, log_artifact, log_scalars
from ddn_rl.training.optim import TrainingConfig, make_optimizer, make_scheduler, resolve_optim
from ddn_rl.utils.config import ConfigError, config_dict
from ddn_rl.utils.io import atomic_save
from ddn_rl.training.seeding import capture_rng_state, restore_rng_state, sampling_generator, seed_everything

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


def evaluate_windows(system, data, batch_size: int = 256, with_loss: bool = True, seed: int = 0,
                     keep_plans: dict | None = None) -> dict[str, Any]:
    """Plan every window of ``data`` with ``system.plan`` and score it; add the mean loss entries.

    The windows are planned by the evaluation's own pass (:func:`~ddn_rl.evaluation.evaluate.collect_plans`),
    which also hands each batch to the loss. Returns the :func:`~ddn_rl.metrics.planning_metrics`
    keys, ``windows``, and for trainable systems ``loss`` (the sum of the mean ``loss_*`` entries)
    and every loss entry and diagnostic averaged over windows. Under DDP each rank plans its block
    of windows and the results are gathered. A system that cannot plan (``supports_planning = False``:
    it only orders walkthrough clips) is scored on ordering instead
    (:func:`~ddn_rl.evaluation.evaluate.collect_orders`: each window's middle clips shuffled, seeded by
    ``seed``, so every validation sees the same shuffles) with :func:`~ddn_rl.metrics.walkthrough_metrics`.
    ``keep_plans`` (a dict) receives the gathered plans (``pred``, ``gt``, ``window``, ``task``, ``video``) of
    systems that plan, for the dashboards (:mod:`ddn_rl.training.dashboard`).
    """
    import numpy as np

    from ddn_rl.evaluation.evaluate import collect_orders, collect_plans
    from ddn_rl.metrics import planning_metrics, walkthrough_metrics

    ctx = ddist.current_context()
    shard = (ctx.rank, ctx.world_size) if ctx.is_distributed else None
    device = system.device
    sums: dict[str, torch.Tensor] = {}
    count = [0]

    def add_loss(batch) -> None:
        count[0] += batch.shape[0]
        if with_loss and system.trainable:
            for key, value in system.loss(batch.to(device)).items():
                sums[key] = sums.get(key, 0.0) + value.detach().double().cpu() * batch.shape[0]

    plans = getattr(system, "supports_planning", True)
    if plans:
        outcome = collect_plans(system, data, batch_size, device=device, shard=shard, on_batch=add_loss)
        pred, gt = outcome.pred, outcome.gt
        ids = (outcome.window, outcome.task, outcome.video) if keep_plans is not None else None
    else:
        pred, _ = collect_orders(system, data, batch_size, seed=seed, device=device, shard=shard, on_batch=add_loss)
        gt = np.broadcast_to(np.arange(pred.shape[1]), pred.shape)
        ids = None
    parts = ddist.all_gather_objects((pred, gt, sums, count[0], ids))
    pred = np.concatenate([p[0] for p in parts if len(p[0])])
    gt = np.concatenate([p[1] for p in parts if len(p[1])])
    total = sum(p[3] for p in parts)
    metrics: dict[str, Any] = dict(planning_metrics(pred, gt) if plans else walkthrough_metrics(pred, gt))
    metrics["windows"] = int(total)
    if keep_plans is not None and plans:
        keep_plans.update(pred=pred, gt=gt, **{key: None if any(p[4][i] is None for p in parts if len(p[0])) else
                                               np.concatenate([p[4][i] for p in parts if len(p[0])])
                                               for i, key in enumerate(("window", "task", "video"))})
    if sums:
        merged: dict[str, torch.Tensor] = {}
        for p in parts:
            for key, value in p[2].items():
                merged[key] = merged.get(key, 0.0) + value
        means = {k: v / total for k, v in merged.items()}
        metrics["loss"] = float(sum(v for k, v in means.items() if k.startswith("loss_")))
        metrics.update(flatten_metrics({k: v.float() for k, v in means.items()}))
    return metrics


def validation_metric_names(system, val_data=None, batch_size: int = 8) -> set[str]:
    """The names :func:`evaluate_windows` returns for ``system`` (its loss entries from one ``val_data``
    batch, computed without gradients and without touching any random state)."""
    from ddn_rl.metrics import planning_metrics, walkthrough_metrics

    if getattr(system, "supports_planning", True):
        h = max(1, int(getattr(system, "horizon", 1) or 1))
        names = set(planning_metrics(torch.zeros(1, h, dtype=torch.long), torch.zeros(1, h, dtype=torch.long)))
    else:
        order = torch.arange(4).expand(2, 4).numpy()
        names = set(walkthrough_metrics(order, order))
    names.add("windows")
    if system.trainable and val_data is not None:
        names.add("loss")
        batch = next(iter(val_data.iter_windows(batch_size)), None)
        if batch is not None:
            was_training = system.training
            devices = [system.device] if system.device.type == "cuda" else []
            try:
                with torch.random.fork_rng(devices=devices), torch.no_grad():
                    system.eval()
                    names.update(flatten_metrics({k: v.float() for k, v in system.loss(batch.to(system.device)).items()}))
            finally:
                system.train(was_training)
    return names


def check_selection(system, val_data, cfg: Mapping[str, Any]) -> None:
    """``optim.selection`` must name validation metrics (checked before the first epoch, not after it)."""
    static = validation_metric_names(system)
    if all(key.lstrip("-") in static for key in cfg["selection"]):
        return
    names = validation_metric_names(system, val_data)
    unknown = [key for key in cfg["selection"] if key.lstrip("-") not in names]
    if unknown:
        raise ConfigError(f"optim.selection: {unknown} not validation metric(s); available: {sorted(names)}")


def _score(metrics: Mapping[str, Any], selection: list[str]) -> tuple[float, ...]:
    out = []
    for key in selection:
        name = key.lstrip("-")
        if name not in metrics:
            raise ConfigError(f"optim.selection: {name!r} is not a validation metric; available: {sorted(metrics)}")
        value = float(metrics[name])
        value = -value if key.startswith("-") else value
        out.append(-math.inf if math.isnan(value) else value)  # undefined (e.g. pairwise accuracy of N < 4 clips): worst
    return tuple(out)


def _sampler_of(data):
    """The dataset's TorchRL sampler when it has a state to checkpoint (e.g. an epoch permutation)."""
    sampler = getattr(data, "sampler", None)
    return sampler if hasattr(sampler, "state_dict") and hasattr(sampler, "load_state_dict") else None


def _rank_state(generator, data) -> dict:
    state = capture_rng_state(generator)
    sampler = _sampler_of(data)
    state["sampler"] = dict(sampler.state_dict()) if sampler is not None else None
    return state


def _restore_rank_state(state: dict, generator, data) -> None:
    restore_rng_state(state, generator)
    sampler = _sampler_of(data)
    if sampler is not None and state.get("sampler") is not None:
        sampler.load_state_dict(state["sampler"])


def _atomic_copy(src: Path, dst: Path) -> None:
    atomic_save(dst, lambda tmp: shutil.copyfile(src, tmp))


def _restore_best(best: Mapping[str, Any], best_path: Path, resume: Path, payload: Mapping[str, Any]) -> None:
    """Make ``best_path`` hold the best epoch a resumed checkpoint records, or raise :class:`CheckpointError`.

    A run killed between writing ``last.pt`` (which records the new best) and copying it over
    ``best.pt`` leaves the previous best there; the right weights are then in the resumed file itself
    (or in the recorded ``best.pt`` of another run directory). Every candidate is verified
    (checksums) before it is used or copied.
    """
    want = int(best["epoch"])
    seen: list[str] = []
    candidates = [(best_path, None)]
    if best.get("path"):
        candidates.append((Path(best["path"]), None))
    candidates.append((resume, payload))
    done: set[Path] = set()
    for path, loaded in candidates:
        if not path.is_file() or path.resolve() in done:
            continue
        done.add(path.resolve())
        try:
            held = held_epoch(loaded if loaded is not None else load_checkpoint(path))
        except CheckpointError as err:
            log.warning("%s", err)
            seen.append(f"{path} is damaged")
            continue
        if held != want:
            seen.append(f"{path} holds epoch {held}")
            continue
        if path.resolve() != best_path.resolve():
            if seen:
                log.warning("best checkpoint repaired: %s holds the recorded best epoch %d, copied to %s (%s)",
                            path, want, best_path, "; ".join(seen))
            _atomic_copy(path, best_path)
        return
    raise CheckpointError(f"checkpoint {resume}: records best epoch {want}, but no file holds it ({'; '.join(seen) or 'no best.pt'}); "
                          "cannot resume with a best checkpoint that does not match its record")


def _loss_sum(entries: Mapping[str, torch.Tensor]) -> torch.Tensor:
    losses = [v for k, v in entries.items() if k.startswith("loss_")]
    if not losses:
        raise ValueError("system.loss(batch) returned no loss_* entry to minimise")
    return sum(losses)


def train_step(model, optimizer: torch.optim.Optimizer, batch, grad_clip: float | None = None) -> dict[str, torch.Tensor]:
    """One optimisation step on ``batch``: ``model(batch)`` (a :func:`~ddn_rl.training.distributed.wrap_data_parallel`
    module), the sum of its ``loss_*`` entries, backward, optional clipping, optimiser step; returns the entries."""
    entries = model(batch)
    loss = _loss_sum(entries)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    entries["loss"] = loss
    return entries


@dataclass
class _RunState:
    """What an epoch loop carries from epoch to epoch, and what a checkpoint restores of it."""

    history: list = field(default_factory=list)
    best: dict | None = None  # the selected validation: epoch, score, metrics, path
    stale: int = 0  # validations since the best one
    last_val: dict = field(default_factory=dict)
    start_epoch: int = 0
    resumed_batch: int | None = None  # the global batch size of the resumed run
    last_plans: dict = field(default_factory=dict)  # the last validation's plans (dashboards; not checkpointed)


@dataclass
class _Checkpoints:
    """Where a run writes ``last.pt`` and ``best.pt``, and the digest of the data it trains on."""

    last: Path
    best: Path
    digest: str

    @classmethod
    def under(cls, run_dir, train_data) -> "_Checkpoints":
        folder = Path(run_dir) / "checkpoints"
        return cls(folder / "last.pt", folder / "best.pt", dataset_digest(train_data))


def _evaluate_untrained(system, val_data, cfg, paths: _Checkpoints, logger) -> TrainResult:
    """A system without gradient training: validate once, checkpoint it as epoch 0 (last = best)."""
    plans: dict = {}
    last_val = evaluate_windows(system, val_data, cfg["val_batch_size"], with_loss=False, keep_plans=plans) if val_data is not None else {}
    history = [{"epoch": 0, **flatten_metrics(last_val, prefix="val/")}]
    if ddist.current_context().is_main:
        save_checkpoint(paths.last, system, data_digest=paths.digest, epoch=0, train_config=cfg,
                        extra={"history": history, "best": None, "stale": 0})
        _atomic_copy(paths.last, paths.best)
        log_scalars(logger, history[0], step=0)
        dashboard = ValidationDashboard(logger, val_data)
        dashboard.validation(0, plans, best=True)
        dashboard.finish()
        log_artifact(logger, paths.best, f"{system.system_name}-checkpoint", metadata=last_val)
    ddist.barrier()
    return TrainResult(paths.best, paths.last, last_val, history, best_epoch=0)


def _resume_from(resume, system, optimizer, scheduler, generator, train_data, cfg, seed: int, paths: _Checkpoints) -> _RunState:
    """Restore weights, optimiser, scheduler, RNG and sampler states and the selection state from ``resume``."""
    ctx = ddist.current_context()
    payload = load_checkpoint(resume, map_location="cpu")
    check_compatible(payload, system, paths.digest, cfg, path=resume)
    if payload.get("optimizer") is None:
        raise CheckpointError(f"checkpoint {resume}: holds no optimiser state, cannot resume training")
    system.load_state_dict(payload["model"])
    optimizer.load_state_dict(payload["optimizer"])
    if scheduler is not None and payload.get("scheduler") is not None:
        scheduler.load_state_dict(payload["scheduler"])
    extra = payload.get("extra") or {}
    state = _RunState(history=list(extra.get("history", [])), best=extra.get("best"), stale=int(extra.get("stale", 0)),
                      last_val=dict(extra.get("last_val", {})), start_epoch=int(payload["epoch"]) + 1,
                      resumed_batch=extra.get("global_batch"))
    ranks = (payload.get("rng") or {}).get("ranks", [])
    if len(ranks) == ctx.world_size:
        _restore_rank_state(ranks[ctx.rank], generator, train_data)
    else:
        log.warning("checkpoint %s was written by %d rank(s), this run has %d: sampling streams restart",
                    resume, len(ranks), ctx.world_size)
        if ranks:
            restore_rng_state(ranks[0])
        generator.manual_seed(hash((seed, ctx.rank, payload["epoch"])) % 2**63)
    if ctx.is_main and state.best is not None:
        _restore_best(state.best, paths.best, Path(resume), payload)
    if state.best is not None:
        state.best["path"] = str(paths.best)
    log.info("resumed from %s at epoch %d", resume, state.start_epoch)
    return state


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


@dataclass
class _Epoch:
    """One pass of optimisation steps: the mean entries, windows seen, steps, seconds."""

    means: dict
    seen: int
    steps: int
    seconds: float


def _train_epoch(model, optimizer, train_data, cfg, run: dict, state: _RunState, bar: _Progress, epoch: int, resume) -> _Epoch:
    """``run['steps']`` optimisation steps (the first epoch fixes it from the batch size, and ``run['global_batch']``).

    ``run`` carries what the first step of a run measures; a resumed run must sample the global batch
    size it was trained with.
    """
    ctx = ddist.current_context()
    device, epochs = run["device"], cfg["epochs"]
    sums: dict[str, torch.Tensor] = {}
    seen, step = 0, 0
    t0 = time.perf_counter()
    while run["steps"] is None or step < run["steps"]:
        batch = train_data.sample()
        if batch.device != device:
            batch = batch.to(device, non_blocking=True)
        if run["steps"] is None:
            run["steps"] = max(1, math.ceil(int(train_data.num_windows) / (batch.shape[0] * ctx.world_size)))
        if run["global_batch"] is None:
            run["global_batch"] = int(batch.shape[0]) * ctx.world_size
            if state.resumed_batch is not None and int(state.resumed_batch) != run["global_batch"]:
                raise CheckpointError(
                    f"checkpoint {resume}: was trained with batch_size {state.resumed_batch}, this run samples {run['global_batch']} "
                    f"windows per step; resume with batch_size={state.resumed_batch} (the epoch length, the sampling order "
                    "and the schedule depend on it)")
        bar.start((epochs - state.start_epoch) * run["steps"])
        entries = train_step(model, optimizer, batch, cfg["grad_clip"])
        loss = entries.pop("loss")
        for key, value in entries.items():
            value = value.detach()
            sums[key] = sums[key] + value if key in sums else value.clone()
        seen += batch.shape[0]
        step += 1
        shown = step % 10 == 0 or step == run["steps"]
        bar.step((lambda: f"epoch {epoch + 1}/{epochs} loss {float(loss.detach()):.4f}" + _val_text(state.last_val)) if shown else None)
    means = ddist.mean_over_ranks({k: v / step for k, v in sums.items()})  # the global batch's, not this rank's shard
    return _Epoch(means, seen, step, time.perf_counter() - t0)


def _validate(system, val_data, cfg, scheduler, train_loss: float, state: _RunState, epoch: int, record: dict, paths: _Checkpoints) -> None:
    """Calibrate, validate, step the scheduler on the validation loss and update the selection (into ``state``, ``record``)."""
    t1 = time.perf_counter()
    if hasattr(system, "calibrate"):  # e.g. T's goal variance for DDN's likelihood score
        system.calibrate(val_data, cfg["val_batch_size"])
    state.last_plans = {}
    state.last_val = evaluate_windows(system, val_data, cfg["val_batch_size"], keep_plans=state.last_plans)
    record["time/val_s"] = time.perf_counter() - t1
    record.update(flatten_metrics(state.last_val, prefix="val/"))
    if scheduler is not None:
        scheduler.step(state.last_val.get("loss", train_loss))
    score = _score(state.last_val, cfg["selection"])
    if state.best is None or score > tuple(state.best["score"]):
        state.best = {"epoch": epoch + 1, "score": list(score), "metrics": dict(state.last_val), "path": str(paths.best)}
        state.stale = 0
    else:
        state.stale += 1


def _save_epoch(system, optimizer, scheduler, generator, train_data, cfg, state: _RunState, run: dict, epoch: int, seed: int,
                paths: _Checkpoints, record: dict, logger) -> None:
    """``last.pt`` after every epoch (every rank's sampling state gathered), copied to ``best.pt`` when this epoch is the best."""
    rng_states = ddist.all_gather_objects(_rank_state(generator, train_data))
    if ddist.current_context().is_main:
        extra = {"history": state.history, "best": state.best, "stale": state.stale, "last_val": state.last_val,
                 "global_batch": run["global_batch"], "seed": int(seed)}
        save_checkpoint(paths.last, system, data_digest=paths.digest, optimizer=optimizer, scheduler=scheduler,
                        rng={"ranks": rng_states}, epoch=epoch, train_config=cfg, extra=extra)
        if state.best is not None and state.best["epoch"] == epoch + 1:
            _atomic_copy(paths.last, paths.best)
        log_scalars(logger, record, step=epoch + 1)


def _finish(system, state: _RunState, paths: _Checkpoints, logger, epoch: int) -> TrainResult:
    """Log the final checkpoint as an artifact and say what the run selected."""
    ctx, best = ddist.current_context(), state.best
    if ctx.is_main and logger is not None and (paths.best.is_file() or paths.last.is_file()):
        final = paths.best if paths.best.is_file() else paths.last
        log_artifact(logger, final, f"{system.system_name}-checkpoint",
                     metadata={"epoch": best["epoch"] if best else epoch + 1, **flatten_metrics(best["metrics"] if best else state.last_val)})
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
    cfg = resolve_optim(optim)
    if not getattr(system, "supports_planning", True) and cfg["selection"] == OPTIM_DEFAULTS["selection"]:
        cfg["selection"] = list(WALKTHROUGH_SELECTION)
    if val_data is not None and system.trainable:
        check_selection(system, val_data, cfg)
    paths = _Checkpoints.under(run_dir, train_data)
    epochs = cfg["epochs"]
    if resume is None:
        seed_everything(seed)
    system.fit(train_data)
    if not system.trainable:
        return _evaluate_untrained(system, val_data, cfg, paths, logger)

    # factories: optimiser, scheduler, this rank's sampling stream, (resumed) run state, DDP wrapper
    optimizer = make_optimizer(system.parameters(), cfg)
    scheduler = make_scheduler(optimizer, cfg)
    generator = sampling_generator(seed, ddist.current_context().rank)
    if hasattr(train_data, "set_rng"):
        train_data.set_rng(generator)
    state = _RunState() if resume is None else _resume_from(resume, system, optimizer, scheduler, generator, train_data, cfg, seed, paths)
    model = ddist.wrap_data_parallel(system, find_unused_parameters=cfg["find_unused_parameters"])
    run = {"device": system.device, "steps": cfg["steps_per_epoch"], "global_batch": None}
    bar = _Progress(progress)
    dashboard = ValidationDashboard(logger, val_data)  # example plans, per-step accuracy, most-missed actions

    # the loop: train, validate (select, schedule), checkpoint
    epoch = state.start_epoch - 1
    for epoch in range(state.start_epoch, epochs):
        system.train()
        done = _train_epoch(model, optimizer, train_data, cfg, run, state, bar, epoch, resume)
        train_loss = float(_loss_sum(done.means))
        if not math.isfinite(train_loss):
            raise FloatingPointError(f"training diverged at epoch {epoch + 1}: loss {train_loss}")
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": optimizer.param_groups[0]["lr"],
            "train/loss": train_loss,
            **flatten_metrics(done.means, prefix="train/"),
            "throughput/samples_per_s": done.seen * ddist.current_context().world_size / max(done.seconds, 1e-9),
            "time/train_s": done.seconds,
        }
        if val_data is not None and ((epoch + 1) % cfg["val_every"] == 0 or epoch + 1 == epochs):
            _validate(system, val_data, cfg, scheduler, train_loss, state, epoch, record, paths)
            dashboard.validation(epoch + 1, state.last_plans, best=state.best is not None and state.best["epoch"] == epoch + 1)
        elif val_data is None and scheduler is not None:
            scheduler.step(train_loss)
        state.history.append(record)
        _save_epoch(system, optimizer, scheduler, generator, train_data, cfg, state, run, epoch, seed, paths, record, logger)
        bar.describe(f"epoch {epoch + 1}/{epochs} loss {train_loss:.4f}" + _val_text(state.last_val, with_sr=True))
        ddist.barrier()
        if on_epoch_end is not None:
            on_epoch_end(epoch, record)
        if cfg["early_stopping"] is not None and state.stale >= cfg["early_stopping"]:
            log.info("early stopping after epoch %d: no improvement in %d validations", epoch + 1, state.stale)
            break
    bar.close()
    dashboard.finish()
    return _finish(system, state, paths, logger, epoch)
