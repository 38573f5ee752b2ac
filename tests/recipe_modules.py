"""Test helpers for the recipes: compose a recipe's hydra config, and import a recipe script as a module."""

from __future__ import annotations

import importlib.util
import sys
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def compose_recipe(config_name: str, *overrides: str, **options):
    """``configs/<config_name>.yaml`` composed with ``overrides``, as hydra gives it to the recipe
    (``options``: hydra's ``compose`` keywords, e.g. ``return_hydra_config=True``)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides), **options)


def import_recipe(script: str, name: str | None = None):
    """``recipes/<script>.py`` imported as a module named ``name`` (default ``<script>_recipe``), with ``recipes/``
    on the path while it is imported (recipes import their neighbours, compare.py and _cli.py)."""
    sys.path.insert(0, str(RECIPES))
    try:
        spec = importlib.util.spec_from_file_location(name or f"{script}_recipe", RECIPES / f"{script}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(RECIPES))


@contextmanager
def loaded_recipe(script: str):
    """:func:`import_recipe`, with ``recipes/`` on the path for as long as the module is used (for recipes
    that import their neighbours lazily), removed from the path afterwards."""
    sys.path.insert(0, str(RECIPES))
    try:
        yield import_recipe(script)
    finally:
        sys.path.remove(str(RECIPES))
