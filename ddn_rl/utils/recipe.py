"""What every recipe does the same way: pick the device, and turn bad input into one clear error line.

Examples:
    >>> make_device("cpu")
    device(type='cpu')
    >>> make_device("tpu")
    Traceback (most recent call last):
    ...
    ValueError: device: 'tpu' is not a device (auto, cpu, cuda, cuda:<i>)
"""

from __future__ import annotations

import logging
import sys

__all__ = ["make_device", "run_or_exit"]


def make_device(name):
    """``auto`` (or empty) -> CUDA when available, else CPU; anything else is checked and used.

    Under torchrun, ``cuda`` becomes ``cuda:LOCAL_RANK``.
    """
    import torch

    from ddn_rl.training.distributed import local_device

    if name in (None, "", "auto"):
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"device: {name!r} is not a device (auto, cpu, cuda, cuda:<i>)") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device: {name!r} is not supported (auto, cpu, cuda, cuda:<i>)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} was asked for but CUDA is not available (use device=auto or cpu)")
    return local_device(device)


def run_or_exit(run, cfg, logger: logging.Logger):
    """``run(cfg)``; bad input (a ``ValueError``, a missing file, a logger that cannot start) is
    reported as one line on stderr and exit status 2 instead of a traceback."""
    from ddn_rl.training.logging import LoggerSetupError

    try:
        return run(cfg)
    except (ValueError, FileNotFoundError, LoggerSetupError) as err:
        logger.error("%s", err)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
