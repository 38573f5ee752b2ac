"""Packages whose names load their module on first use (``import ddn_rl.data`` stays numpy-only,
``import ddn_rl.training`` torch-free): :func:`lazy_exports`.

Examples:
    >>> getattr_, dir_ = lazy_exports("ddn_rl.utils", {"atomic_save": "io"})
    >>> getattr_("atomic_save").__name__, dir_()
    ('atomic_save', ['atomic_save'])
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, names: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``: ``names`` maps each exported name
    to the submodule that defines it (imported when the name is first read)."""

    def __getattr__(name: str):
        if name in names:
            return getattr(importlib.import_module(f".{names[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(names)

    return __getattr__, __dir__
