"""What every recipe checks first: its top-level keys and their types, and the device it runs on.

:func:`check_recipe_config` refuses a top-level key the recipe's YAML lacks (hydra adds one when told
``+key=value``, as its own error suggests for a typo: the run would silently ignore it) and a value whose
type is not that of the YAML's default (``count_only=maybe``, ``horizons=3``). :func:`make_device` turns
``auto``, ``cpu``, ``cuda`` or ``cuda:<i>`` into a checked device.

Examples:
    >>> import os, tempfile
    >>> from omegaconf import OmegaConf
    >>> path = os.path.join(tempfile.mkdtemp(), "toy.yaml")
    >>> OmegaConf.save({"defaults": [{"data": "default"}, "_self_"], "horizon": 3, "progress": True}, path)
    >>> check_recipe_config(OmegaConf.create({"horizon": 4, "progress": False, "data": {}}), path)
    >>> check_recipe_config(OmegaConf.create({"horizn": 4, "horizon": 3, "progress": True}), path)
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: horizn: unknown key of toy.yaml (added with +horizn=?); known keys are ['data', 'horizon', 'progress']
    >>> check_recipe_config(OmegaConf.create({"horizon": 3, "progress": "maybe"}), path)
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: progress: expected true or false, got 'maybe'
    >>> check_run_options(OmegaConf.create({"batch_size": 0, "confidence": 0.9}), {"batch_size": 1})
    Traceback (most recent call last):
    ...
    ValueError: batch_size: must be an integer >= 1, got 0
    >>> make_device("cpu")
    device(type='cpu')
    >>> make_device("tpu")
    Traceback (most recent call last):
    ...
    ValueError: device: 'tpu' is not a device (auto, cpu, cuda, cuda:<i>)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["check_recipe_config", "check_run_options", "make_device"]


def _recipe_keys(config_file: Path) -> tuple[set[str], dict[str, Any]]:
    """The top-level keys a recipe's YAML defines (its own keys and its defaults list's groups), and their defaults."""
    from omegaconf import OmegaConf

    raw = OmegaConf.to_container(OmegaConf.load(config_file), resolve=False)
    groups = set()
    for entry in raw.pop("defaults", None) or []:
        if isinstance(entry, dict):
            for key in entry:
                group = str(key).removeprefix("override ").strip().split("/")[0]
                if group != "hydra":
                    groups.add(group)
    raw.pop("hydra", None)
    return groups | set(raw), {k: v for k, v in raw.items() if k not in groups}


def _type_problem(value: Any, default: Any) -> str | None:
    """Why ``value`` cannot stand where the YAML has ``default`` (None: it can; null is always left to the recipe)."""
    if value is None or default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "expected true or false"
    if isinstance(default, int):
        return None if isinstance(value, int) and not isinstance(value, bool) else "expected an integer"
    if isinstance(default, float):
        return None if isinstance(value, (int, float)) and not isinstance(value, bool) else "expected a number"
    if isinstance(default, list):
        return None if isinstance(value, (list, tuple)) else "expected a list"
    if isinstance(default, dict):
        return None if isinstance(value, dict) else "expected a mapping"
    return None  # strings: each recipe checks its choices


def check_recipe_config(cfg, config_file: str | os.PathLike) -> None:
    """Refuse (:class:`~ddn_rl.utils.config.ConfigError`, naming the key) a top-level key of ``cfg`` that the
    recipe's YAML ``config_file`` does not define, and a value whose type is not that of the YAML's default
    (booleans, integers, numbers, lists and mappings are checked; null is left to the recipe)."""
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from ddn_rl.utils.config import ConfigError

    config_file = Path(config_file)
    known, defaults = _recipe_keys(config_file)
    try:
        values = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    except OmegaConfBaseException as err:  # an interpolation that cannot be resolved: name its key
        text = (getattr(err, "msg", None) or str(err)).strip().splitlines()
        raise ConfigError(f"{getattr(err, 'full_key', None) or 'config'}: {text[0] if text else type(err).__name__}") from None
    values.pop("hydra", None)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key of {config_file.name} (added with +{unknown[0]}=?); "
                          f"known keys are {sorted(known)}")
    for key, default in defaults.items():
        problem = _type_problem(values.get(key), default)
        if problem:
            raise ConfigError(f"{key}: {problem}, got {values[key]!r}")


def check_run_options(cfg, integers, nullable=(), confidence: bool = True) -> None:
    """Refuse (``ValueError`` naming the key) ``cfg[key]`` that is not an integer ``>= integers[key]``, a
    ``nullable`` key that is neither null nor an integer ``>= 1``, and (``confidence``) a ``cfg.confidence``
    outside ``(0, 1)``: the run options every evaluating recipe shares."""
    def integer(value, least):
        return not isinstance(value, bool) and isinstance(value, int) and value >= least

    for key, least in integers.items():
        if not integer(cfg.get(key), least):
            raise ValueError(f"{key}: must be an integer >= {least}, got {cfg.get(key)!r}")
    for key in nullable:
        if cfg.get(key) is not None and not integer(cfg.get(key), 1):
            raise ValueError(f"{key}: must be null or an integer >= 1, got {cfg.get(key)!r}")
    value = cfg.get("confidence")
    if confidence and (isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0):
        raise ValueError(f"confidence: must be a number in (0, 1), got {value!r}")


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
