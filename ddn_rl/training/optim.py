"""The ``optim`` section: its structured config, and the optimiser and scheduler it describes.

:class:`OptimConfig` is the ``optim`` group of the recipes (``configs/optim/*.yaml`` extend hydra's
``optim/base``, :class:`TrainingConfig`); :class:`TrainingConfig` adds ``epochs`` (a top-level key of
``train.yaml``), which is what :func:`~ddn_rl.training.loop.train_system` takes. Keys and types are
checked by OmegaConf (:func:`~ddn_rl.utils.config.build_config`), ranges and choices by
``__post_init__``; every refusal names ``optim.<key>``.

Examples:
    >>> cfg = resolve_optim({"lr": 0.01, "scheduler": {"patience": 2}})
    >>> cfg["lr"], cfg["scheduler"]["patience"], cfg["epochs"]
    (0.01, 2, 200)
    >>> resolve_optim({"lr_rate": 0.01})
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: optim.lr_rate: unknown key; known keys are ['betas', 'early_stopping', ...]
    >>> resolve_optim({"scheduler": {"factor": 2}})
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: optim.scheduler.factor: must be in (0, 1), got 2.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from ddn_rl.utils.config import ConfigError, build_config, config_dict

__all__ = ["OPTIMIZERS", "SAVE_LAST", "SCHEDULERS", "OptimConfig", "SchedulerConfig", "TrainingConfig", "make_optimizer",
           "make_scheduler", "resolve_optim"]

OPTIMIZERS = ("adam", "adamw")
SCHEDULERS = ("plateau", "none")
#: ``optim.save_last``: ``last.pt`` after every epoch (a killed run resumes from its last epoch), or only
#: after an epoch that is the best so far and after the final one (fewer writes; resume then restarts from
#: the last of those)
SAVE_LAST = ("every_epoch", "best_and_final")


def _finite(x) -> bool:
    try:
        return math.isfinite(float(x))
    except OverflowError:  # an int beyond float's range
        return False


def _check_positive(key: str, value, *, allow_none: bool = False, allow_zero: bool = False) -> None:
    """``optim.<key>`` must be > 0 (>= 0 with ``allow_zero``) and finite; None only with ``allow_none``."""
    if value is None and allow_none:
        return
    if value is None or not _finite(value) or value < 0 or (value == 0 and not allow_zero):
        kind = "integer" if isinstance(value, int) else "finite number"
        raise ConfigError(f"optim.{key}: must be a {'non-negative' if allow_zero else 'positive'} {kind}, got {value!r}")


@dataclass
class SchedulerConfig:
    """``optim.scheduler``: ReduceLROnPlateau (mode min) on the validation loss, or ``none``."""

    name: str = "plateau"
    factor: float = 0.5
    patience: int = 5  # in validations
    min_lr: float = 0.0

    def __post_init__(self):
        if self.name not in SCHEDULERS:
            raise ConfigError(f"optim.scheduler.name: {self.name!r} is not one of {list(SCHEDULERS)}")
        if not (_finite(self.factor) and 0 < self.factor < 1):
            raise ConfigError(f"optim.scheduler.factor: must be in (0, 1), got {self.factor!r}")
        _check_positive("scheduler.patience", self.patience, allow_zero=True)
        _check_positive("scheduler.min_lr", self.min_lr, allow_zero=True)


@dataclass
class OptimConfig:
    """The ``optim`` group (paper defaults: Adam 1e-4, ReduceLROnPlateau 0.5 / 5); docs/training.md."""

    name: str = "adam"  # adam | adamw
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    grad_clip: float | None = None  # max global gradient norm
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    early_stopping: int | None = None  # stop after this many validations without a better selection score
    val_every: int = 1  # validate every k epochs, and after the last
    val_batch_size: int = 256
    #: the best checkpoint: lexicographic over validation metrics, "-name" = lower is better (a name
    #: alone is a list of one); systems that cannot plan default to WALKTHROUGH_SELECTION
    selection: Any = field(default_factory=lambda: ["success_rate", "mean_accuracy"])
    steps_per_epoch: int | None = None  # default: ceil(train windows / global batch), one pass
    find_unused_parameters: bool = False  # DDP only
    save_last: str = "every_epoch"  # every_epoch | best_and_final (see SAVE_LAST)

    def __post_init__(self):
        if self.name not in OPTIMIZERS:
            raise ConfigError(f"optim.name: {self.name!r} is not one of {list(OPTIMIZERS)}")
        if self.save_last not in SAVE_LAST:
            raise ConfigError(f"optim.save_last: {self.save_last!r} is not one of {list(SAVE_LAST)}")
        _check_positive("lr", self.lr)
        _check_positive("weight_decay", self.weight_decay, allow_zero=True)
        _check_positive("grad_clip", self.grad_clip, allow_none=True)
        for key in ("early_stopping", "steps_per_epoch"):
            _check_positive(key, getattr(self, key), allow_none=True)
        for key in ("val_every", "val_batch_size"):
            _check_positive(key, getattr(self, key))
        if len(self.betas) != 2 or not all(_finite(b) and 0 <= b < 1 for b in self.betas):
            raise ConfigError(f"optim.betas: must be two numbers in [0, 1), got {list(self.betas)!r}")
        selection = [self.selection] if isinstance(self.selection, str) else self.selection
        if not isinstance(selection, (list, tuple)) or not selection or not all(isinstance(k, str) and k.lstrip("-") for k in selection):
            raise ConfigError(f"optim.selection: must be a list of metric names, got {self.selection!r}")
        self.selection = list(selection)


@dataclass
class TrainingConfig(OptimConfig):
    """What the epoch loop takes: the ``optim`` group and ``epochs``."""

    epochs: int = 200

    def __post_init__(self):
        super().__post_init__()
        _check_positive("epochs", self.epochs, allow_zero=True)


def resolve_optim(optim: Mapping[str, Any] | None) -> dict[str, Any]:
    """``optim`` (a mapping or ``DictConfig`` of :class:`TrainingConfig` keys) with every default filled in,
    as a plain dict; unknown keys and bad values raise a :class:`~ddn_rl.utils.config.ConfigError`
    naming ``optim.<key>``."""
    return config_dict(build_config(TrainingConfig, optim, "optim"))


def make_optimizer(parameters, cfg: Mapping[str, Any]):
    """Adam or AdamW from a resolved ``optim`` config."""
    import torch

    cls = torch.optim.Adam if cfg["name"] == "adam" else torch.optim.AdamW
    return cls(parameters, lr=cfg["lr"], betas=tuple(cfg["betas"]), weight_decay=cfg["weight_decay"])


def make_scheduler(optimizer, cfg: Mapping[str, Any]):
    """ReduceLROnPlateau (mode min) from a resolved ``optim`` config, or None."""
    import torch

    s = cfg["scheduler"]
    if s["name"] == "none":
        return None
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=s["factor"], patience=s["patience"], min_lr=s["min_lr"]
    )
