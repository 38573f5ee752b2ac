"""The device a recipe runs on: ``auto``, or a checked ``cpu`` / ``cuda`` / ``cuda:<i>``.

Examples:
    >>> make_device("cpu")
    device(type='cpu')
    >>> make_device("tpu")
    Traceback (most recent call last):
    ...
    ValueError: device: 'tpu' is not a device (auto, cpu, cuda, cuda:<i>)
"""

from __future__ import annotations

__all__ = ["make_device"]


def make_device(name):
    """``auto`` (or empty) -> CUDA when available, else CPU; anything else is checked and used.

    Under torchrun, ``cuda`` becomes ``cuda:LOCAL_RANK``.
    """
    import torch

    from ddn_rl.utils.distributed import local_device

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
