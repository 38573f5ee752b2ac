"""Training: the epoch loop shared by the recipes, checkpoints, logging, distributed helpers, seeding.

``from ddn_rl.training import train_system`` is the entry point (see :mod:`ddn_rl.training.loop`);
the ``optim`` section is :mod:`ddn_rl.training.optim`; checkpoints are in
:mod:`ddn_rl.training.checkpoint` (``save_checkpoint``, ``load_checkpoint``, ``load_system``).
Importing this package imports no torch: the names below load their module on first use (so the
``optim`` structured config registers with hydra without torch).

Examples:
    >>> from ddn_rl.training import resolve_optim
    >>> optim = resolve_optim({"lr": 1e-3})  # the defaults filled in and checked
    >>> optim["name"], optim["lr"], optim["scheduler"]["name"], optim["epochs"]
    ('adam', 0.001, 'plateau', 200)
"""

from __future__ import annotations

from ddn_rl.utils.lazy import lazy_exports

_LAZY = {
    "OPTIM_DEFAULTS": "loop",
    "TrainResult": "loop",
    "evaluate_windows": "loop",
    "train_system": "loop",
    "resolve_optim": "optim",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
