"""Train a procedure-planning system on curated CrossTask windows (DDN by default).

    python recipes/train.py                                  # DDN, T=3, default data, W&B offline
    python recipes/train.py model=ddn_no_p logger=csv        # the "w/o P" ablation
    python recipes/train.py epochs=200                       # the paper's schedule
    torchrun --nproc_per_node=2 recipes/train.py             # DistributedDataParallel (gloo on CPU)
    python recipes/train.py resume=outputs/train/ddn-T3/<run>/checkpoints/last.pt

The recipe reads top to bottom as the method, as TorchRL's sota-implementations do: the factories
(the data, the system, the logger), then :func:`train`, the optimiser, the update step and the
epoch loop (the checkpoints, the resume, the validation and the model selection are the steps of a
:class:`~ddn_rl.training.loop.TrainingRun`), and ``results.json`` (config, curation report, feature
source, validation metrics of the selected checkpoint, checkpoint paths) last, atomically, in the run
directory. See docs/training.md.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from pathlib import Path

# OpenMP threads that spin while waiting stall every parallel op when another process holds a core:
# on this 2-core machine a training step took 1.6 s with the default policy under load, 0.07 s with
# PASSIVE (docs/training.md). Set before torch is imported; an explicit OMP_WAIT_POLICY wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("train")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "train.yaml"


# ---- factories -------------------------------------------------------------------------------------
def set_threads(threads) -> None:
    """``threads``: torch's intra-op threads (null: torch's default, one per core)."""
    if threads is None:
        return
    import torch

    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads: expected null or an integer >= 1, got {threads!r}")
    torch.set_num_threads(threads)


def check_options(cfg: DictConfig) -> dict:
    """The top-level keys, integers and the resolved ``optim`` section, refused (naming the key) before the data.
    ``epochs=0`` is refused too: it would train nothing and write a results.json without a checkpoint."""
    from ddn_rl.training.optim import resolve_optim
    from ddn_rl.utils.config import ConfigError
    from ddn_rl.utils.recipe import check_recipe_config

    check_recipe_config(cfg, CONFIG_FILE)
    for key, least in (("seed", 0), ("batch_size", 1), ("epochs", 1)):
        if isinstance(cfg[key], bool) or not isinstance(cfg[key], int) or cfg[key] < least:
            raise ValueError(f"{key}: expected an integer >= {least}, got {cfg[key]!r}")
    optim = resolve_optim(cfg.optim)
    if optim["epochs"] != cfg.epochs:
        raise ConfigError(f"optim.epochs: {optim['epochs']} differs from epochs={cfg.epochs}; set epochs= (train.yaml's key) alone")
    return optim


def make_resume_path(resume):
    if resume in (None, ""):
        return None
    path = Path(hydra.utils.to_absolute_path(str(resume)))
    if path.is_dir():  # a run directory: its last.pt, or its best.pt when last.pt is damaged
        from ddn_rl.training.resume import resume_checkpoint

        path = resume_checkpoint(path / "checkpoints")
    if not path.is_file():
        raise FileNotFoundError(f"resume: no checkpoint at {path}")
    return path


def make_datasets(cfg: DictConfig, ctx):
    """The train split (this rank's shard) and the validation split; the test split is never opened."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.training.distributed import barrier
    from ddn_rl.utils.config import build_config

    curation = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
    root = cfg.data.get("cache_root")
    root = hydra.utils.to_absolute_path(root) if root else None
    if cfg.batch_size % ctx.world_size:
        raise ValueError(f"batch_size: {cfg.batch_size} is not divisible by the {ctx.world_size} ranks")
    local_batch = cfg.batch_size // ctx.world_size

    def build():
        frames = cfg.data.get("batch_frames", "all")
        train = CrossTaskPlanning("train", horizon=cfg.horizon, config=curation, root=root, batch_size=local_batch,
                                  shard=(ctx.rank, ctx.world_size), seed=cfg.seed, progress=cfg.progress and ctx.is_main,
                                  batch_frames=frames)
        val = CrossTaskPlanning("val", horizon=cfg.horizon, config=curation, root=root, batch_size=cfg.optim.val_batch_size,
                                batch_frames=frames)
        return train, val

    if ctx.is_main:  # rank 0 curates a cold cache once; the others then load it
        train, val = build()
        barrier()
    else:
        barrier()
        train, val = build()
    return train, val


def make_system(cfg: DictConfig, train, device):
    from ddn_rl.systems import build_system

    model = OmegaConf.to_container(cfg.model, resolve=True)
    name = model.pop("name", None)
    if not name:
        raise ValueError("model.name: missing (ddn_rl/conf/model/<name>.yaml must set it)")
    return build_system(name, train.obs_dim, train.num_actions, cfg.horizon, config=model).to(device)


def make_run_logger(cfg: DictConfig, system, train, run_dir: Path, resolved: dict):
    """The experiment logger (rank 0; None with logger=none), in this run's group (or its -m sweep's),
    with the curation report."""
    from ddn_rl.training.dashboard import log_curation_report
    from ddn_rl.training.logging import current_run_group, make_logger

    logger = make_logger(cfg.logger, run_dir, f"{system.system_name}_T{cfg.horizon}", config=resolved,
                         group=current_run_group(run_dir))  # this run, or its -m sweep
    log_curation_report(logger, train.report)
    return logger


# ---- the method ------------------------------------------------------------------------------------
def train(system, train_data, val_data, optim: dict, run_dir: Path, *, logger=None, resume=None, seed: int = 0,
          progress: bool = True):
    """Optimise the sum of the ``loss_*`` entries of ``system.loss(batch)`` (DDN: ``α·L_T + L_P``, docs/training.md)
    over epochs of batches, validating, selecting and checkpointing after each epoch."""
    import torch

    from ddn_rl.training.distributed import wrap_data_parallel
    from ddn_rl.training.loop import TrainingRun, loss_sum
    from ddn_rl.training.optim import make_optimizer, make_scheduler

    run = TrainingRun(system, train_data, val_data, optim, run_dir, logger=logger, resume=resume, seed=seed, progress=progress)
    if not system.trainable:  # e.g. retrieval: fitted, validated and checkpointed once
        return run.evaluate_untrained()
    optimizer = make_optimizer(system.parameters(), run.cfg)   # Adam (AdamW), lr 1e-4
    scheduler = make_scheduler(optimizer, run.cfg)             # ReduceLROnPlateau on the validation loss
    run.start(optimizer, scheduler)                            # sampling streams; a resumed run's state
    model = wrap_data_parallel(system, find_unused_parameters=run.cfg["find_unused_parameters"])
    grad_clip = run.cfg["grad_clip"]

    def update(batch):
        entries = model(batch)  # system.loss(batch): the loss_* entries and diagnostics
        loss = loss_sum(entries)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_([p for group in optimizer.param_groups for p in group["params"]], grad_clip)
        optimizer.step()
        entries["loss"] = loss
        return entries

    for _epoch in run.epochs():      # from a resumed run's next epoch; stops early after optim.early_stopping
        system.train()
        for batch in run.batches():  # one pass over the training windows (optim.steps_per_epoch)
            run.record(update(batch))
        run.end_epoch()              # validate (calibrate, plan every window, schedule, select); last.pt, best.pt
    return run.finish()


# ---- the run ---------------------------------------------------------------------------------------
def write_results(run_dir: Path, cfg: DictConfig, resolved: dict, system, train_data, result, timing: dict, ctx, device,
                  resume) -> Path:
    """``results.json``, last (its presence means "complete"), and the summary lines."""
    from ddn_rl.utils.io import atomic_write_json

    checkpoint = result.best_checkpoint or result.last_checkpoint
    results = {
        "config": resolved,
        "system": system.system_name,
        "horizon": int(cfg.horizon),
        "feature_source": train_data.feature_source,
        "data_report": train_data.report,
        "val_metrics": result.val_metrics,
        "best_epoch": result.best_epoch,
        "epochs_run": len(result.history),
        "checkpoint": str(checkpoint) if checkpoint else None,
        "last_checkpoint": str(result.last_checkpoint) if result.last_checkpoint else None,
        "history": result.history,
        "world_size": ctx.world_size,
        "device": str(device),
        "resumed_from": str(resume) if resume else None,
        "timing_s": timing,
    }
    path = atomic_write_json(run_dir / "results.json", results)
    m, nan = result.val_metrics, float("nan")
    if getattr(system, "supports_planning", True):
        scores = f"SR {m.get('success_rate', nan):.4f}  mAcc {m.get('mean_accuracy', nan):.4f}  mIoU {m.get('miou', nan):.4f}"
    else:  # walkthrough-only: validated by ordering shuffled clips
        scores = f"walkthrough Hamming {m.get('hamming_distance', nan):.4f}  pairwise acc {m.get('pairwise_accuracy', nan):.4f}"
    print(f"{system.system_name} T={cfg.horizon} ({train_data.feature_source} features), validation "
          f"(epoch {result.best_epoch}): {scores}")
    print(f"checkpoint: {checkpoint}")
    print(f"results: {path}")
    return path


def run(cfg: DictConfig) -> Path | None:
    from ddn_rl.training.distributed import init_distributed, shutdown_distributed
    from ddn_rl.training.logging import close_logger
    from ddn_rl.training.rundir import claim_run_dir
    from ddn_rl.training.seeding import seed_everything
    from ddn_rl.utils.recipe import make_device

    t_start = time.perf_counter()
    run_dir = Path(os.getcwd())  # hydra.job.chdir: the run directory
    set_threads(cfg.threads)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    device = make_device(cfg.device)
    ctx = init_distributed(device)
    lock = None
    try:
        resume = make_resume_path(cfg.resume)
        if ctx.is_main:  # this run owns its directory (already claimed by the hydra callback: a no-op then)
            lock = claim_run_dir(run_dir, resolved, resume=resume)
        optim = check_options(cfg)  # fail before the data
        seed_everything(int(cfg.seed))
        t0 = time.perf_counter()
        train_data, val_data = make_datasets(cfg, ctx)
        data_s = time.perf_counter() - t0
        system = make_system(cfg, train_data, device)
        logger = None
        if ctx.is_main:
            log.info("%s on %s: %d train / %d val windows, obs_dim %d, %d actions, features %s; run dir %s",
                     system.system_name, device, train_data.num_windows, val_data.num_windows, train_data.obs_dim,
                     train_data.num_actions, train_data.feature_source, run_dir)
            logger = make_run_logger(cfg, system, train_data, run_dir, resolved)
        try:
            t1 = time.perf_counter()
            result = train(system, train_data, val_data, optim, run_dir, logger=logger, resume=resume,
                           seed=int(cfg.seed), progress=bool(cfg.progress))
            train_s = time.perf_counter() - t1
        finally:
            close_logger(logger)
        if not ctx.is_main:
            return None
        timing = {"data": data_s, "train": train_s, "total": time.perf_counter() - t_start}
        return write_results(run_dir, cfg, resolved, system, train_data, result, timing, ctx, device, resume)
    finally:
        if lock is not None:
            lock.release()
        shutdown_distributed()


@hydra.main(config_path="../configs", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
