"""Registers the ``crosstask`` dataset with TorchRL's ``load_dataset`` on ``import ddn_rl``, lazily.

TorchRL's registry lives in ``torchrl.data.datasets.utils``; importing it imports torch and torchrl
(12-18 s on the loaded 2-core machine, measured; ``import ddn_rl`` itself takes 0.5 s there, Python's
start included). So ``import ddn_rl`` does not import it: when that module is already loaded the
entry is added at once, otherwise a one-shot import hook adds it right after the module is first
imported (by ``from torchrl.data.datasets import load_dataset``, or by anything else). The entry is
TorchRL's lazy form, the import string ``"ddn_rl.data.dataset:CrossTaskPlanning"``: the dataset module
itself loads only when ``load_dataset("crosstask:<split>", ...)`` is called.

Examples:
    >>> import types
    >>> added = []
    >>> registry = types.SimpleNamespace(_DATASET_REGISTRY={}, register_dataset=lambda *entry: added.append(entry))
    >>> register(registry); added
    [('crosstask', 'ddn_rl.data.dataset:CrossTaskPlanning')]
    >>> registry._DATASET_REGISTRY["crosstask"] = added[0][1]; register(registry); len(added)  # present: left alone
    1
"""

from __future__ import annotations

import importlib.abc
import sys

REGISTRY_MODULE = "torchrl.data.datasets.utils"
DATASET_PREFIX = "crosstask"
DATASET_FACTORY = "ddn_rl.data.dataset:CrossTaskPlanning"


def register(module) -> None:
    """Add ``crosstask`` to the registry of ``module`` (``torchrl.data.datasets.utils``) unless present."""
    if DATASET_PREFIX not in getattr(module, "_DATASET_REGISTRY", {}):
        module.register_dataset(DATASET_PREFIX, DATASET_FACTORY)


class _Loader(importlib.abc.Loader):
    """Delegates to the module's own loader, then registers."""

    def __init__(self, loader):
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        self.loader.exec_module(module)
        register(module)


class _RegisterOnImport(importlib.abc.MetaPathFinder):
    """Finds ``torchrl.data.datasets.utils`` with the other finders and wraps its loader (one shot)."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != REGISTRY_MODULE:
            return None
        remove_hook()
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(fullname, path, target) if find is not None else None
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _Loader(spec.loader)
                return spec
        return None


def remove_hook() -> None:
    sys.meta_path[:] = [finder for finder in sys.meta_path if not isinstance(finder, _RegisterOnImport)]


def install() -> None:
    """Register now if TorchRL's registry is loaded, else once it is."""
    module = sys.modules.get(REGISTRY_MODULE)
    if module is not None:
        register(module)
    elif not any(isinstance(finder, _RegisterOnImport) for finder in sys.meta_path):
        sys.meta_path.insert(0, _RegisterOnImport())
