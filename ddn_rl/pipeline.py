"""Train (or load) one system for one horizon and score it on the test split: the step that the
horizon sweep and the comparison recipes repeat over systems, horizons and seeds.

The top layer of the package: it uses :mod:`ddn_rl.training` and :mod:`ddn_rl.evaluation` (which do
not import it, nor evaluation training; docs/architecture.md).

Examples:
    >>> cfg = model_config("ddn", overrides={"latent_dim": 64})
    >>> cfg["latent_dim"], "name" in cfg
    (64, False)
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

from omegaconf import OmegaConf


def known_systems(config_dir: Path | None = None) -> list[str]:
    """The systems with a model config: the stems of ``ddn_rl/conf/model/*.yaml`` (or ``<config_dir>/model/``)."""
    from ddn_rl.conf import model_config_path

    folder = model_config_path("x").parent if config_dir is None else Path(config_dir) / "model"
    return sorted(p.stem for p in folder.glob("*.yaml"))


def check_system_names(names, key: str, config_dir: Path | None = None) -> list[str]:
    """``names`` as a list, refused (a ``ValueError`` naming ``key``) when empty, repeated, or naming a system
    without a model config.

    Examples:
        >>> check_system_names(["ddn", "retrieval"], "systems")
        ['ddn', 'retrieval']
        >>> check_system_names(["ddn", "dnn"], "systems")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: systems: 'dnn' is not a system (a model config ddn_rl/conf/model/<name>.yaml); known: ['causal_infogan', ...]
    """
    if OmegaConf.is_list(names):
        names = OmegaConf.to_container(names, resolve=True)
    if isinstance(names, str) or not isinstance(names, (list, tuple)):
        raise ValueError(f"{key}: expected a list of system names, got {names!r}")
    names = list(names)
    known = known_systems(config_dir)
    for name in names:
        if not isinstance(name, str) or name not in known:
            raise ValueError(f"{key}: {name!r} is not a system (a model config ddn_rl/conf/model/<name>.yaml); known: {known}")
    if len(set(names)) != len(names):
        raise ValueError(f"{key}: lists a system twice: {names}")
    return names


def model_config(name: str, overrides: Mapping[str, Any] | None = None, config_dir: Path | None = None) -> dict:
    """The packaged ``ddn_rl/conf/model/<name>.yaml`` (or ``<config_dir>/model/<name>.yaml``) without its
    ``name`` key, merged with ``overrides``."""
    from ddn_rl.conf import model_config_path

    path = model_config_path(name) if config_dir is None else Path(config_dir) / "model" / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no model config for system {name!r} (known: {known_systems(config_dir)})")
    base = OmegaConf.to_container(OmegaConf.load(path), resolve=True) or {}
    if base.pop("name", name) != name:
        raise ValueError(f"{path}: its name: does not match the file name {name!r}")
    return OmegaConf.to_container(OmegaConf.merge(base, dict(overrides or {})), resolve=True)


def make_splits(data_cfg: Mapping[str, Any], horizon: int, batch_size: int, cache_root=None, progress: bool = True,
                splits=("train", "val", "test"), release=None) -> dict:
    """The curated splits of one horizon (curated into the cache on first use).

    The annotations are parsed once for all the splits (or ``release``, already parsed, is used).
    """
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.releases import load_release
    from ddn_rl.utils.config import build_config

    curation = build_config(CurationConfig, data_cfg, "data", ignore=NON_CURATION_KEYS)
    release = release if release is not None else load_release(curation)
    return {
        split: CrossTaskPlanning(split, horizon=horizon, config=curation, root=cache_root, batch_size=batch_size, progress=progress,
                                 release=release, batch_frames=data_cfg.get("batch_frames", "all"))
        for split in splits
    }


def reusable_checkpoint(run_dirs, horizon: int, seed: int, name: str) -> Path | None:
    """The best checkpoint of ``(horizon, seed, name)`` in the first of ``run_dirs`` (earlier comparison or
    closed-loop run directories, ``runs/T<h>/seed<s>/<name>/checkpoints/best.pt``) that has one, else ``None``.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> best = root / "runs" / "T3" / "seed0" / "ddn" / "checkpoints" / "best.pt"
        >>> best.parent.mkdir(parents=True); _ = best.write_bytes(b"")
        >>> reusable_checkpoint([root], 3, 0, "ddn") == best, reusable_checkpoint([root], 4, 0, "ddn")
        (True, None)
    """
    for root in run_dirs or []:
        path = Path(root) / "runs" / f"T{horizon}" / f"seed{seed}" / name / "checkpoints" / "best.pt"
        if path.is_file():
            return path
    return None


def train_or_load(
    name: str,
    model_cfg: Mapping[str, Any],
    optim_cfg: Mapping[str, Any],
    splits: Mapping[str, Any],
    horizon: int,
    run_dir: Path,
    *,
    seed: int = 0,
    device="cpu",
    checkpoint: str | Path | None = None,
    logger=None,
    progress: bool = False,
    expect_config: bool = False,
):
    """``(system, record)``: ``name`` trained on ``splits["train"]`` (selected on ``splits["val"]``) or loaded
    from ``checkpoint`` (its non-gradient state, e.g. a retrieval index, refitted); seeded systems restarted.
    ``expect_config``: a loaded checkpoint must have been trained with ``model_cfg`` (else a ``ValueError``).

    ``record`` holds the system, horizon, seed, ``train_s`` and what training selected (best epoch,
    validation metrics, checkpoint) or the checkpoint loaded.
    """
    import torch

    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system
    from ddn_rl.training.checkpoint import load_checkpoint, load_system

    train, val = splits["train"], splits["val"]
    device = torch.device(device)
    record: dict[str, Any] = {"system": name, "horizon": int(horizon), "seed": int(seed)}
    t0 = time.perf_counter()
    if checkpoint is not None:
        system = load_system(checkpoint, map_location=device)
        if system.system_name != name or system.horizon != horizon:
            raise ValueError(f"checkpoint {checkpoint} holds {system.system_name} for T={system.horizon}, not {name} for T={horizon}")
        if expect_config:
            wanted = build_system(name, train.obs_dim, train.num_actions, horizon, dict(model_cfg)).config
            if system.config != wanted:
                raise ValueError(f"checkpoint {checkpoint} was trained with another model config for {name!r}")
        system.fit(train)  # non-gradient state (e.g. a retrieval index) is rebuilt, not stored
        record["checkpoint"] = str(checkpoint)
    else:
        system = build_system(name, train.obs_dim, train.num_actions, horizon, dict(model_cfg)).to(device)
        result = train_system(system, train, val, dict(optim_cfg), run_dir, logger=logger, seed=int(seed), progress=progress)
        if system.trainable and result.best_checkpoint is not None and result.best_checkpoint.is_file():
            system.load_state_dict(load_checkpoint(result.best_checkpoint, map_location=device)["model"])
        record.update(best_epoch=result.best_epoch, epochs_run=len(result.history), val_metrics=result.val_metrics,
                      checkpoint=str(result.best_checkpoint or result.last_checkpoint or ""))
    if hasattr(system, "reset"):
        system.reset()  # seeded systems restart their stream for the test split
    record["train_s"] = time.perf_counter() - t0
    return system, record


def train_and_evaluate(
    name: str,
    model_cfg: Mapping[str, Any],
    optim_cfg: Mapping[str, Any],
    splits: Mapping[str, Any],
    horizon: int,
    run_dir: Path,
    *,
    seed: int = 0,
    device="cpu",
    checkpoint: str | Path | None = None,
    walkthrough: bool = False,
    eval_batch_size: int = 1024,
    confidence: float = 0.9,
    n_resamples: int = 1000,
    eval_seed: int = 0,
    logger=None,
    progress: bool = False,
) -> dict:
    """Train ``name`` (or load ``checkpoint``) and return its record: planning results, the probabilistic
    metrics of its K plans where it returns them (``uncertainty``), and walkthrough results."""
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning, evaluate_uncertainty, evaluate_walkthrough

    system, record = train_or_load(name, model_cfg, optim_cfg, splits, horizon, run_dir, seed=seed, device=device,
                                   checkpoint=checkpoint, logger=logger, progress=progress)
    test = splits["test"]
    t1 = time.perf_counter()
    kwargs = dict(confidence=confidence, n_resamples=n_resamples, seed=eval_seed)
    if getattr(system, "supports_planning", True):
        outcome = collect_plans(system, test, batch_size=eval_batch_size, device=device)
        record["planning"] = evaluate_planning(outcome, **kwargs)
        uncertainty = evaluate_uncertainty(outcome, test.num_actions, **kwargs)  # None: no K plans
        if uncertainty is not None:
            record["uncertainty"] = uncertainty
    if walkthrough and system.supports_walkthrough:
        record["walkthrough"] = evaluate_walkthrough(system, test, batch_size=eval_batch_size, device=device, **kwargs)
    record["eval_s"] = time.perf_counter() - t1
    return record
